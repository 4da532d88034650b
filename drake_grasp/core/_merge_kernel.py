"""The greedy near-duplicate merge of :func:`drake_grasp.core.combiner.merge_near_duplicates`, compiled
(numba).

The walk visits grasps by decreasing confidence and keeps one unless it is close (position and
half-turn-symmetric orientation) to a grasp kept before it, until ``limit`` are kept. The kept grasps
are filed in a grid of cells at least the merge distance wide, so each visit tests only the kept grasps
in the 27 cells around it: the same verdicts as testing every kept grasp, in time that grows with the
grasps visited, not with visited x kept.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def greedy_merge(P, X, YZ, order, r2, s_min, cell, limit):
    """Indices (in ``order``'s order) of the grasps the greedy walk keeps.

    Parameters
    ----------
    P : ndarray (n, 3)
        Positions.
    X, YZ : ndarray (n, 3), (n, 6)
        Each grasp's approach axis, and its y and z axes side by side.
    order : ndarray (n,) of int
        The visiting order (decreasing confidence).
    r2 : float
        Squared merge distance; a pair is close when its squared distance is at most this ...
    s_min : float
        ... and its overlap clip((1 + x_a . x_b + |y_a . y_b + z_a . z_b|) / 4, 0, 1) is at least
        ``s_min`` (less 1e-12).
    cell : float
        Grid cell size, > 0 and at least sqrt(r2) (then every close pair lies in neighbouring cells).
    limit : int
        Stop when this many are kept.
    """
    n = order.shape[0]
    kept = np.empty(min(limit, n), np.int64)
    if n == 0:
        return kept
    lo0, lo1, lo2 = P[0, 0], P[0, 1], P[0, 2]
    hi0, hi1, hi2 = lo0, lo1, lo2
    for i in range(P.shape[0]):
        lo0, lo1, lo2 = min(lo0, P[i, 0]), min(lo1, P[i, 1]), min(lo2, P[i, 2])
        hi0, hi1, hi2 = max(hi0, P[i, 0]), max(hi1, P[i, 1]), max(hi2, P[i, 2])
    inv = 1.0 / cell
    nx = np.int64((hi0 - lo0) * inv) + 1
    ny = np.int64((hi1 - lo1) * inv) + 1
    nz = np.int64((hi2 - lo2) * inv) + 1
    head = np.full(nx * ny * nz, -1, np.int64)  # last kept grasp filed in each cell
    nxt = np.full(P.shape[0], -1, np.int64)  # the kept grasp filed before it in its cell
    m = 0
    s_tol = s_min - 1e-12
    for t in range(n):
        if m >= limit:
            break
        i = order[t]
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        cx = np.int64((p0 - lo0) * inv)
        cy = np.int64((p1 - lo1) * inv)
        cz = np.int64((p2 - lo2) * inv)
        blocked = False
        for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
            for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                for gz in range(max(cz - 1, 0), min(cz + 2, nz)):
                    k = head[(gx * ny + gy) * nz + gz]
                    while k >= 0 and not blocked:
                        d0, d1, d2 = p0 - P[k, 0], p1 - P[k, 1], p2 - P[k, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 <= r2:
                            xx = X[i, 0] * X[k, 0] + X[i, 1] * X[k, 1] + X[i, 2] * X[k, 2]
                            w = (YZ[i, 0] * YZ[k, 0] + YZ[i, 1] * YZ[k, 1] + YZ[i, 2] * YZ[k, 2]
                                 + YZ[i, 3] * YZ[k, 3] + YZ[i, 4] * YZ[k, 4] + YZ[i, 5] * YZ[k, 5])
                            blocked = min(max((1.0 + xx + abs(w)) * 0.25, 0.0), 1.0) >= s_tol
                        k = nxt[k]
                    if blocked:
                        break
                if blocked:
                    break
            if blocked:
                break
        if not blocked:
            kept[m] = i
            m += 1
            c = (cx * ny + cy) * nz + cz
            nxt[i] = head[c]
            head[c] = i
    return kept[:m].copy()
