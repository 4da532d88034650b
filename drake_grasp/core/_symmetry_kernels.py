"""Compiled (numba) passes over (query, known) pairs of a rotationally symmetric model.

The pair coefficients of :mod:`.symmetry` are bilinear in per-grasp factors
(:func:`.symmetry.bilinear_features`): numpy computes a block of them as small matrix products and
then works on the (queries x known) arrays. For a pass that only needs a few numbers per query, a loop
over the known grasps does the same arithmetic without the arrays. The products are summed left to
right (BLAS may group them otherwise, so values agree to the last bit or two, not bit for bit).

Reductions are accumulated in four independent lanes: a floating-point ``min``/``max`` carried through
a loop stops numba's loops from vectorising, and four lanes keep the scalar loop busy.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Rows of the query factors and the known factors: k0 (4), A2 (2), a (3), B2 (4), b (2), C2 (4).
FACTOR_ROWS = 19


@njit(cache=True, nogil=True)
def _max4(buf, n):
    """max of buf[:n] (n >= 1), four lanes."""
    a0 = a1 = a2 = a3 = buf[0]
    m = n - n % 4
    for j in range(0, m, 4):
        a0 = buf[j] if buf[j] > a0 else a0
        a1 = buf[j + 1] if buf[j + 1] > a1 else a1
        a2 = buf[j + 2] if buf[j + 2] > a2 else a2
        a3 = buf[j + 3] if buf[j + 3] > a3 else a3
    for j in range(m, n):
        a0 = buf[j] if buf[j] > a0 else a0
    return max(max(a0, a1), max(a2, a3))


@njit(cache=True, nogil=True)
def _log_sup_row(q, Kf, g, out):
    """log sup_delta N(g_q, R(delta) h) for one query against every known grasp, into ``out`` (M,).

    ``q`` (19,): the query's factors; ``Kf`` (19, M): the known grasps'. For each sign s = +-1 the
    branch maximum is (k0 + s g A2) + |(a + s g B2, b + s g C2)|; the supremum is the larger."""
    M = Kf.shape[1]
    gA0, gA1 = g * q[4], g * q[5]
    gB0, gB1, gB2, gB3 = g * q[9], g * q[10], g * q[11], g * q[12]
    gC0, gC1, gC2, gC3 = g * q[15], g * q[16], g * q[17], g * q[18]
    for j in range(M):
        k0 = q[0] * Kf[0, j] + q[1] * Kf[1, j] + q[2] * Kf[2, j] + q[3] * Kf[3, j]
        A2 = gA0 * Kf[4, j] + gA1 * Kf[5, j]
        a = q[6] * Kf[6, j] + q[7] * Kf[7, j] + q[8] * Kf[8, j]
        B2 = gB0 * Kf[9, j] + gB1 * Kf[10, j] + gB2 * Kf[11, j] + gB3 * Kf[12, j]
        b = q[13] * Kf[13, j] + q[14] * Kf[14, j]
        C2 = gC0 * Kf[15, j] + gC1 * Kf[16, j] + gC2 * Kf[17, j] + gC3 * Kf[18, j]
        pa, pb = a + B2, b + C2
        ma, mb = a - B2, b - C2
        up = (k0 + A2) + np.sqrt(pa * pa + pb * pb)
        down = (k0 - A2) + np.sqrt(ma * ma + mb * mb)
        out[j] = up if up > down else down


@njit(cache=True, nogil=True)
def sup_bounds(Qf, Kf, c, g, margin, log_floor, c_all):
    """The closed-form bound c_h* sup_delta N(g, R(delta) h*) of every query (see
    ``GraspRegressor._sup_bound``).

    Parameters
    ----------
    Qf : ndarray (n, 19)
        Query factors (rows of :data:`FACTOR_ROWS`).
    Kf : ndarray (19, M)
        Known factors, M >= 1.
    c : ndarray (M,)
        Known confidences.
    g : float
        kappa / 4.
    margin : float
        Rounding margin in log N: the confidence taken is the largest among the known grasps within
        ``margin`` of the best supremum, and the supremum is raised by it.
    log_floor : float
        Below this best log supremum (the truncation cutoff) the bound takes ``c_all``.
    c_all : float
        The largest confidence of all (at least 0).

    Returns
    -------
    ndarray (n,)
    """
    n, M = Qf.shape[0], Kf.shape[1]
    out = np.empty(n)
    row = np.empty(M)
    for i in range(n):
        _log_sup_row(Qf[i], Kf, g, row)
        top = _max4(row, M)
        if top >= log_floor:
            near = top - margin
            a0 = a1 = a2 = a3 = 0.0
            m = M - M % 4
            for j in range(0, m, 4):
                v0 = c[j] if row[j] >= near else 0.0
                v1 = c[j + 1] if row[j + 1] >= near else 0.0
                v2 = c[j + 2] if row[j + 2] >= near else 0.0
                v3 = c[j + 3] if row[j + 3] >= near else 0.0
                a0 = v0 if v0 > a0 else a0
                a1 = v1 if v1 > a1 else a1
                a2 = v2 if v2 > a2 else a2
                a3 = v3 if v3 > a3 else a3
            for j in range(m, M):
                v0 = c[j] if row[j] >= near else 0.0
                a0 = v0 if v0 > a0 else a0
            c_star = max(max(a0, a1), max(a2, a3))
        else:
            c_star = c_all
        out[i] = c_star * np.exp(top + margin)
    return out
