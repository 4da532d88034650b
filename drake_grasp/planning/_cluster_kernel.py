"""The per-(grasp, point) pass of the fixed-pose cluster score, compiled (numba).

:func:`drake_grasp.planning.cluster._fixed_scores` judges thousands of pooled grasps on a cluster of a
few thousand points where they stand. Everything it needs from the points reduces, per grasp, to a few
counts and extremes of the points in gripper-frame boxes; numpy computes them on dense (grasp, point)
blocks of projected coordinates and masks (~25 ns per pair on the development VM), this loop in one
pass without the blocks (a few ns per pair), and stops at a grasp's first colliding point when any
collision rejects it.

The tests are those of the numpy pass, term by term (``tests/test_plan_fast_paths.py`` holds the
result to the planner's own scoring at zero travel). The coordinates are the same three-term dot
products, summed left to right, so they agree with the BLAS products to the last bit or two: a verdict
could only differ for a point within ~1e-17 m of a box face.
"""

from __future__ import annotations

import numpy as np
from numba import njit


#: Points per chunk of the pass (its three buffers stay in the first-level cache).
_CHUNK = 512


@njit(cache=True, nogil=True)
def _extremes_y_x(buf_y, buf_x, n, ylo, yhi, xlo):
    """min and max of the non-NaN ``buf_y[:n]`` and min of ``buf_x[:n]``, folded into the running ones."""
    a0 = a1 = a2 = a3 = ylo
    b0 = b1 = b2 = b3 = yhi
    c0 = c1 = c2 = c3 = xlo
    m = n - n % 4
    for j in range(0, m, 4):
        y0, y1, y2, y3 = buf_y[j], buf_y[j + 1], buf_y[j + 2], buf_y[j + 3]
        # (a NaN compares false: the accumulator stays)
        a0 = y0 if y0 < a0 else a0
        a1 = y1 if y1 < a1 else a1
        a2 = y2 if y2 < a2 else a2
        a3 = y3 if y3 < a3 else a3
        b0 = y0 if y0 > b0 else b0
        b1 = y1 if y1 > b1 else b1
        b2 = y2 if y2 > b2 else b2
        b3 = y3 if y3 > b3 else b3
        x0, x1, x2, x3 = buf_x[j], buf_x[j + 1], buf_x[j + 2], buf_x[j + 3]
        c0 = x0 if x0 < c0 else c0
        c1 = x1 if x1 < c1 else c1
        c2 = x2 if x2 < c2 else c2
        c3 = x3 if x3 < c3 else c3
    for j in range(m, n):
        y = buf_y[j]
        a0 = y if y < a0 else a0
        b0 = y if y > b0 else b0
        c0 = buf_x[j] if buf_x[j] < c0 else c0
    return min(min(a0, a1), min(a2, a3)), max(max(b0, b1), max(b2, b3)), min(min(c0, c1), min(c2, c3))


@njit(cache=True, nogil=True)
def _extremes_z(buf_z, n, zlo, zhi):
    """min and max of ``buf_z[:n]``, folded into the running ones."""
    a0 = a1 = a2 = a3 = zlo
    b0 = b1 = b2 = b3 = zhi
    m = n - n % 4
    for j in range(0, m, 4):
        z0, z1, z2, z3 = buf_z[j], buf_z[j + 1], buf_z[j + 2], buf_z[j + 3]
        a0 = z0 if z0 < a0 else a0
        a1 = z1 if z1 < a1 else a1
        a2 = z2 if z2 < a2 else a2
        a3 = z3 if z3 < a3 else a3
        b0 = z0 if z0 > b0 else b0
        b1 = z1 if z1 > b1 else b1
        b2 = z2 if z2 > b2 else b2
        b3 = z3 if z3 > b3 else b3
    for j in range(m, n):
        z = buf_z[j]
        a0 = z if z < a0 else a0
        b0 = z if z > b0 else b0
    return min(min(a0, a1), min(a2, a3)), max(max(b0, b1), max(b2, b3))


@njit(cache=True, nogil=True)
def fixed_pose_counts(points, R, offsets, half_open, y_reach, x_ahead_hi, palm_half_y, palm_half_z,
                      palm_x, finger_half_z, finger_thickness, finger_x, finger_span, edge_window, z_reach,
                      count_collisions, stride):
    """Counts and extremes of the cluster points in each grasp's boxes at its start pose.

    Parameters
    ----------
    points : ndarray (N, 3)
        Cluster points, relative to a reference point.
    R : ndarray (K, 3, 3)
        Grasp orientations (columns: approach x, closing y, z).
    offsets : ndarray (K, 3)
        ``R[k].T @ (p0[k] - reference)``: the grasp origins in their own frames.
    half_open, y_reach, x_ahead_hi : ndarray (K,)
        Half the opening; the y reach of the region ahead of the fingertips; its far end in x.
    palm_half_y, palm_half_z : float
        The palm box's half extents in y and z.
    palm_x, finger_x : tuple of float
        [above, below) depth thresholds of the palm's and the fingers' collision boxes.
    finger_half_z, finger_thickness : float
        The fingers' half height and thickness.
    finger_span : tuple of float
        [x0, x1]: the fingers' depth range (between the fingers, inclusive).
    edge_window, z_reach : float
        The edge slab's and the region's half heights.
    count_collisions : bool
        Count colliding points (else only whether there is one; the grasp's other results are then
        left at 0 once one is found).
    stride : int
        Without counting, every ``stride``-th point is checked for collisions first (colliding grasps
        hold many points, so most are found in a fraction of the pass).

    Returns
    -------
    n_col, n_between, n_ahead : ndarray (K,) of int64
        Points in the palm or a finger (a point in both counts twice; 0 or 1 without counting); between
        the fingers; ahead of the fingertips outside the opening.
    y_min, y_max, x_min : ndarray (K,)
        Extremes of the points between the fingers (0 where there are none).
    z_lo, z_hi : ndarray (K,)
        min(0, min z) and max(0, max z) of the points in the enclosed slab.
    """
    K, N = R.shape[0], points.shape[0]
    n_col = np.zeros(K, np.int64)
    n_between = np.zeros(K, np.int64)
    n_ahead = np.zeros(K, np.int64)
    y_min = np.zeros(K)
    y_max = np.zeros(K)
    x_min = np.zeros(K)
    z_lo = np.zeros(K)
    z_hi = np.zeros(K)
    palm_lo, palm_hi = palm_x
    fing_lo, fing_hi = finger_x
    fx0, fx1 = finger_span
    slab = edge_window < z_reach
    buf_y = np.empty(_CHUNK)
    buf_x = np.empty(_CHUNK)
    buf_z = np.empty(_CHUNK)
    xs = np.ascontiguousarray(points[:, 0])
    ys = np.ascontiguousarray(points[:, 1])
    zs = np.ascontiguousarray(points[:, 2])
    for k in range(K):
        r00, r01, r02 = R[k, 0, 0], R[k, 0, 1], R[k, 0, 2]
        r10, r11, r12 = R[k, 1, 0], R[k, 1, 1], R[k, 1, 2]
        r20, r21, r22 = R[k, 2, 0], R[k, 2, 1], R[k, 2, 2]
        ox, oy, oz = offsets[k, 0], offsets[k, 1], offsets[k, 2]
        h = half_open[k]
        h_out = h + finger_thickness
        yr = y_reach[k]
        xa = x_ahead_hi[k]
        if not count_collisions and N > stride:
            hit = False
            for j in range(0, N, stride):
                px, py, pz = xs[j], ys[j], zs[j]
                az = abs(r02 * px + r12 * py + r22 * pz - oz)
                ay = abs(r01 * px + r11 * py + r21 * pz - oy)
                x = r00 * px + r10 * py + r20 * pz - ox
                if ((az < palm_half_z and ay < palm_half_y and x >= palm_lo and x < palm_hi)
                        or (az < finger_half_z and ay > h and ay < h_out and x >= fing_lo and x < fing_hi)):
                    hit = True
                    break
            if hit:
                n_col[k] = 1
                continue
        # The points a chunk at a time, in two loops. The first is branch-free (so it vectorises; a
        # float min or max accumulated in it would stop that): every test as 0/1 arithmetic, the
        # coordinates of the selected points written to buffers (+-inf or 0 elsewhere). The second
        # reduces the buffers, four independent accumulators per extreme, and only runs where the
        # first found something.
        cols = 0
        between = 0
        ahead = 0
        ylo, yhi, xlo = np.inf, -np.inf, np.inf
        zlo, zhi = 0.0, 0.0
        for c0 in range(0, N, _CHUNK):
            c1 = min(N, c0 + _CHUNK)
            n_btw = 0
            n_slab = 0
            for j in range(c0, c1):
                px, py, pz = xs[j], ys[j], zs[j]
                z = r02 * px + r12 * py + r22 * pz - oz
                y = r01 * px + r11 * py + r21 * pz - oy
                x = r00 * px + r10 * py + r20 * pz - ox
                az, ay = abs(z), abs(y)
                in_fz = az < finger_half_z
                in_palm = (az < palm_half_z) & (ay < palm_half_y) & (x >= palm_lo) & (x < palm_hi)
                in_finger = in_fz & (ay > h) & (ay < h_out) & (x >= fing_lo) & (x < fing_hi)
                cols += np.int64(in_palm) + np.int64(in_finger)
                inside = ay < h
                enclosed = inside & (x >= fx0) & (x <= fx1)
                btw = enclosed & in_fz
                n_btw += np.int64(btw)
                slab_ok = enclosed & (az < z_reach) & ((not slab) | (az < edge_window))
                n_slab += np.int64(slab_ok)
                ahead += np.int64(in_fz & (not inside) & (x > fx1) & (x < xa) & (ay < yr))
                i = j - c0
                buf_y[i] = y if btw else np.nan
                buf_x[i] = x if btw else np.inf
                buf_z[i] = z if slab_ok else 0.0
            if cols and not count_collisions:
                break
            between += n_btw
            n = c1 - c0
            if n_btw:
                ylo, yhi, xlo = _extremes_y_x(buf_y, buf_x, n, ylo, yhi, xlo)
            if n_slab:
                zlo, zhi = _extremes_z(buf_z, n, zlo, zhi)
        if cols and not count_collisions:
            n_col[k] = 1
            continue
        n_col[k] = cols
        n_between[k] = between
        n_ahead[k] = ahead
        if between:
            y_min[k], y_max[k], x_min[k] = ylo, yhi, xlo
        z_lo[k], z_hi[k] = zlo, zhi
    return n_col, n_between, n_ahead, y_min, y_max, x_min, z_lo, z_hi
