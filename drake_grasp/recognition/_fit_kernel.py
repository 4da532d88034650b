"""The recogniser's inner loop, compiled (numba): the normal equations of every hypothesis' fit.

Each Levenberg-Marquardt step of :func:`drake_grasp.recognition.recognizer._levenberg_marquardt`
needs, per hypothesis (a model at a planar pose), the sum of squared truncated distances of the
cluster's points and the 3 x 3 normal equations J^T J, J^T d of their derivatives by (x, y, yaw).
numpy builds (hypotheses x points) arrays of coordinates, cell corners, distances and derivatives and
then reduces them; this loop computes the same float32 values point by point and accumulates the sums
in float64, without the arrays.

The arithmetic is the float32 trilinear interpolation of
:meth:`drake_grasp.recognition.distance_field.FieldBank.lookup_xyz` at the points of
``recognizer._model_points``, operation for operation (numba keeps float32 when every operand is
float32; the constants are passed as float32), with the derivatives scaled in float32. The float64
sums are added point by point, not in numpy's order, so a fitted pose agrees with a numpy evaluation
to rounding (on the 50 recorded clusters: the same detections, poses within 1.4e-14 m);
``tests/test_recognition.py`` holds the sums to ``recognizer._evaluate``'s arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _field(offsets, shapes, origins, f):
    """Field f's grid: its start in the bank, its shape, the strides of y and x, and its origin."""
    nx, ny, nz = shapes[f, 0], shapes[f, 1], shapes[f, 2]
    return offsets[f], nx, ny, nz, ny * nz, nz, origins[f, 0], origins[f, 1], origins[f, 2]


@njit(cache=True, nogil=True, inline="always")
def _cell_coords(qx, qy, qz, m, c, s, t0, t1, ox, oy, oz, inv_h):
    """Point m seen from a hypothesis (x, y, cos and sin of its yaw) in its model frame, p_O = Rz(-yaw)
    (q - t), and in its grid's cell units: (px, py, ux, uy, uz), float32 as ``recognizer._model_points``
    and the lookups compute them."""
    dx = qx[m] - t0
    dy = qy[m] - t1
    px = c * dx + s * dy
    py = c * dy - s * dx
    return px, py, (px - ox) * inv_h, (py - oy) * inv_h, (qz[m] - oz) * inv_h


@njit(cache=True, nogil=True, inline="always")
def _trilinear(data, base, sy, sz, tx, ty, tz):
    """The cell's corners interpolated along z, then y: (c00, c01, c10, c11, c0, c1), float32 as
    ``FieldBank.lookup_xyz``; the value is c0 + (c1 - c0) tx."""
    c000 = np.float32(data[base])
    c010 = np.float32(data[base + sz])
    c100 = np.float32(data[base + sy])
    c110 = np.float32(data[base + sy + sz])
    c00 = c000 + (np.float32(data[base + 1]) - c000) * tz
    c01 = c010 + (np.float32(data[base + sz + 1]) - c010) * tz
    c10 = c100 + (np.float32(data[base + sy + 1]) - c100) * tz
    c11 = c110 + (np.float32(data[base + sy + sz + 1]) - c110) * tz
    return c00, c01, c10, c11, c00 + (c01 - c00) * ty, c10 + (c11 - c10) * ty


@njit(cache=True, nogil=True)
def normal_equations(data, offsets, shapes, origins, inv_h, scale, gscale, truncation, fid, qx, qy, qz,
                     tx_, ty_, cos_, sin_, free):
    """Per hypothesis: sum d^2, the six entries of J^T J and J^T d.

    Parameters
    ----------
    data, offsets, shapes : the :class:`~drake_grasp.recognition.distance_field.FieldBank`'s uint8 grids,
        (F,) grid starts and (F, 3) shapes.
    origins : ndarray (F, 3) float32
        Cell (0, 0, 0) centres.
    inv_h, scale, gscale, truncation : float32
        1 / cell size; metres per quantisation step; the same per cell size; the truncation distance.
    fid : ndarray (H,) of int
        Field of each hypothesis.
    qx, qy, qz : ndarray (M,) float32
        The points in the table frame T.
    tx_, ty_, cos_, sin_ : ndarray (H,) float32
        Each hypothesis' position and the cosine and sine of its yaw.
    free : ndarray (H,) float32
        1 where the yaw is fitted, 0 where it is fixed (symmetric models).

    Returns
    -------
    cost : ndarray (H,)
        sum_m d_m^2.
    A : ndarray (H, 3, 3)
        J^T J (columns of J: dd/dx, dd/dy, dd/dyaw).
    b : ndarray (H, 3)
        J^T d.
    """
    H, M = fid.shape[0], qx.shape[0]
    cost = np.zeros(H)
    A = np.zeros((H, 3, 3))
    b = np.zeros((H, 3))
    two = np.int64(2)
    d_out = np.float32(truncation)
    for h in range(H):
        off, nx, ny, nz, sy, sz, ox, oy, oz = _field(offsets, shapes, origins, fid[h])
        c, s, t0, t1, fr = cos_[h], sin_[h], tx_[h], ty_[h], free[h]
        e = a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
        for m in range(M):
            px, py, ux, uy, uz = _cell_coords(qx, qy, qz, m, c, s, t0, t1, ox, oy, oz, inv_h)
            fx, fy, fz = np.floor(ux), np.floor(uy), np.floor(uz)
            ix, iy, iz = np.int64(fx), np.int64(fy), np.int64(fz)
            if 0 <= ix <= nx - two and 0 <= iy <= ny - two and 0 <= iz <= nz - two:
                tx, ty, tz = ux - fx, uy - fy, uz - fz
                c00, c01, c10, c11, c0, c1 = _trilinear(data, off + ix * sy + iy * sz + iz, sy, sz, tx, ty, tz)
                d = (c0 + (c1 - c0) * tx) * scale
                gx = (c1 - c0) * gscale
                gy = ((c01 - c00) + ((c11 - c10) - (c01 - c00)) * tx) * gscale
                jx = gy * s - gx * c  # d p_O / dx = -Rz(-yaw) e_x
                jy = -(gx * s + gy * c)  # d p_O / dy = -Rz(-yaw) e_y
                jyaw = (gx * py - gy * px) * fr  # d p_O / dyaw = (p_Oy, -p_Ox, 0)
                d64, jx64, jy64, jw64 = np.float64(d), np.float64(jx), np.float64(jy), np.float64(jyaw)
                e += d64 * d64
                a00 += jx64 * jx64
                a01 += jx64 * jy64
                a02 += jx64 * jw64
                a11 += jy64 * jy64
                a12 += jy64 * jw64
                a22 += jw64 * jw64
                b0 += jx64 * d64
                b1 += jy64 * d64
                b2 += jw64 * d64
            else:  # beyond the grid: the truncation distance, no gradient
                d64 = np.float64(d_out)
                e += d64 * d64
        cost[h] = e
        A[h, 0, 0], A[h, 1, 1], A[h, 2, 2] = a00, a11, a22
        A[h, 0, 1] = A[h, 1, 0] = a01
        A[h, 0, 2] = A[h, 2, 0] = a02
        A[h, 1, 2] = A[h, 2, 1] = a12
        b[h, 0], b[h, 1], b[h, 2] = b0, b1, b2
    return cost, A, b


@njit(cache=True, nogil=True)
def distances(data, offsets, shapes, origins, inv_h, scale, truncation, fid, qx, qy, qz, tx_, ty_, cos_, sin_,
              nearest):
    """The truncated distances (H, M) of the points under each hypothesis: trilinear (``nearest`` False,
    the values of :meth:`~drake_grasp.recognition.distance_field.FieldBank.lookup_xyz`) or at the nearest
    cell centre (those of ``nearest_xyz``).

    Arguments as :func:`normal_equations` (``scale``: metres per quantisation step, float64 here, as
    the lookups apply it; ``truncation`` float64). The caller takes the means with numpy, so they are
    the numpy path's to the bit (the scores rank hypotheses, and quantised distances tie often).
    """
    H, M = fid.shape[0], qx.shape[0]
    out = np.empty((H, M))
    for h in range(H):
        off, nx, ny, nz, sy, sz, ox, oy, oz = _field(offsets, shapes, origins, fid[h])
        c, s, t0, t1 = cos_[h], sin_[h], tx_[h], ty_[h]
        for m in range(M):
            _, _, ux, uy, uz = _cell_coords(qx, qy, qz, m, c, s, t0, t1, ox, oy, oz, inv_h)
            if nearest:
                ix, iy, iz = np.int64(np.rint(ux)), np.int64(np.rint(uy)), np.int64(np.rint(uz))
                if 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz:
                    out[h, m] = data[off + (ix * ny + iy) * nz + iz] * scale
                else:
                    out[h, m] = truncation
                continue
            fx, fy, fz = np.floor(ux), np.floor(uy), np.floor(uz)
            ix, iy, iz = np.int64(fx), np.int64(fy), np.int64(fz)
            if 0 <= ix <= nx - 2 and 0 <= iy <= ny - 2 and 0 <= iz <= nz - 2:
                tx, ty, tz = ux - fx, uy - fy, uz - fz
                _, _, _, _, c0, c1 = _trilinear(data, off + ix * sy + iy * sz + iz, sy, sz, tx, ty, tz)
                out[h, m] = np.float64(c0 + (c1 - c0) * tx) * scale
            else:
                out[h, m] = truncation
    return out
