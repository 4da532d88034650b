"""Compiled (numba) passes of the segmenter over the whole cloud: the workspace crop and the table
plane's least-squares refinement.

The crop is one pass (numpy's column tests and gather cost ~9 ms on a 300k-point head-camera cloud).

:func:`drake_grasp.perception.segmentation._converge_plane` refits the plane to the points within a
band of it until that set stops changing: a fixed point that depends only on the set (so wherever
Open3D's multithreaded RANSAC landed, nearby starts give the same plane, bit for bit). Each step is
one pass over the cloud (the band test, the mean and the 3 x 3 scatter of the points in the band) and
an eigen-decomposition; in numpy every step also gathered the band's points and built temporaries the
size of the cloud.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _band(points, normal, offset, band, out):
    """out[i] = |points[i] . normal + offset| < band; the number of True."""
    n0, n1, n2 = normal[0], normal[1], normal[2]
    k = 0
    for i in range(points.shape[0]):
        inside = abs(points[i, 0] * n0 + points[i, 1] * n1 + points[i, 2] * n2 + offset) < band
        out[i] = inside
        k += inside
    return k


@njit(cache=True, nogil=True)
def _fit(points, near, count):
    """Least-squares plane through the ``near`` points: (unit normal pointing up, offset). The normal is
    the smallest principal direction of their scatter about their mean (sums in point order, so the
    plane depends on the set and the cloud's order only)."""
    c0 = c1 = c2 = 0.0
    for i in range(points.shape[0]):
        if near[i]:
            c0 += points[i, 0]
            c1 += points[i, 1]
            c2 += points[i, 2]
    c0, c1, c2 = c0 / count, c1 / count, c2 / count
    s00 = s01 = s02 = s11 = s12 = s22 = 0.0
    for i in range(points.shape[0]):
        if near[i]:
            d0, d1, d2 = points[i, 0] - c0, points[i, 1] - c1, points[i, 2] - c2
            s00 += d0 * d0
            s01 += d0 * d1
            s02 += d0 * d2
            s11 += d1 * d1
            s12 += d1 * d2
            s22 += d2 * d2
    S = np.array([[s00, s01, s02], [s01, s11, s12], [s02, s12, s22]])
    normal = np.linalg.eigh(S)[1][:, 0].copy()
    if normal[2] < 0:
        normal = -normal
    return normal, -(normal[0] * c0 + normal[1] * c1 + normal[2] * c2)


@njit(cache=True, nogil=True)
def converge_plane(points, normal, offset, band, max_iterations):
    """Refit (normal, offset) to the points within ``band`` of the plane until that set stops changing
    (at most ``max_iterations`` refits; fewer than 3 points in the band end it)."""
    N = points.shape[0]
    near = np.empty(N, np.bool_)
    again = np.empty(N, np.bool_)
    count = _band(points, normal, offset, band, near)
    for _ in range(max_iterations):
        if count < 3:
            break
        normal, offset = _fit(points, near, count)
        count = _band(points, normal, offset, band, again)
        same = True
        for i in range(N):
            if again[i] != near[i]:
                same = False
                break
        if same:
            break
        near, again = again, near
    return normal, offset


@njit(cache=True, nogil=True)
def crop_box(points, lo, hi):
    """The rows of ``points`` (N, 3) inside the box [lo, hi] (bounds included), in their order; rows with
    a NaN are outside (every comparison with NaN is false)."""
    N = points.shape[0]
    keep = np.empty(N, np.bool_)
    k = 0
    for i in range(N):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])
        keep[i] = inside
        k += inside
    out = np.empty((k, 3))
    j = 0
    for i in range(N):
        if keep[i]:
            out[j, 0], out[j, 1], out[j, 2] = points[i, 0], points[i, 1], points[i, 2]
            j += 1
    return out
