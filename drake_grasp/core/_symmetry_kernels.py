"""Compiled (numba) passes over (query, known) pairs of a rotationally symmetric model.

The pair coefficients of :mod:`.symmetry` are bilinear in per-grasp factors
(:func:`.symmetry.bilinear_features`): numpy computes a block of them as small matrix products and
then works on the (queries x known) arrays. For a pass that only needs a few numbers per query, a loop
over the known grasps does the same arithmetic without the arrays. The products are summed left to
right (BLAS may group them otherwise, so values agree to the last bit or two, not bit for bit).

The maxima of :func:`sup_bounds` are taken over a row buffer in four independent lanes (a
floating-point ``max`` carried through a loop stops LLVM from vectorising it, and four lanes keep the
scalar loop busy); :func:`symmetric_brackets` adds its sums in known-index order, the order of the numpy
path's ``bincount``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Rows of the query factors and the known factors: k0 (4), A2 (2), a (3), B2 (4), b (2), C2 (4).
FACTOR_ROWS = 19


def stack_factors(factors) -> np.ndarray:
    """(n, 19) the passes' layout of :func:`.symmetry.bilinear_features`' six (n, k) factors (given in its
    order k0, a, b, A2, B2, C2): k0, A2, a, B2, b, C2 side by side, C-contiguous."""
    k0, a, b, A2, B2, C2 = factors
    return np.ascontiguousarray(np.hstack([k0, A2, a, B2, b, C2]))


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
            # max over the known grasps of (c if near else 0), as numpy's max(where(near, c, 0)): the
            # lanes start below any value, so negative confidences that are all near stay negative
            a0 = a1 = a2 = a3 = -np.inf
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


@njit(cache=True, nogil=True, inline="always")
def _i0e(x, step, table_f, table_d, x_max, asym):
    """exp(-x) I0(x) for x >= 0, as :func:`.symmetry.fast_i0e`: the same table, and the same series
    but for its last step, a multiplication by sqrt(1 / (2 pi x)) instead of a division by
    sqrt(2 pi x) (values within 1-2 ulp).

    Both are computed and one is selected (no branch: whether x is past the table varies from pair
    to pair, and a mispredicted branch costs more than the series)."""
    u = min(x, x_max) * (1.0 / step)
    j = int(u)
    s = u - j
    s2 = s * s
    s3 = s2 * s
    h01 = 3.0 * s2 - 2.0 * s3
    h11 = s3 - s2
    h10 = h11 - s2 + s
    f0 = table_f[j]
    tab = (table_f[j + 1] - f0) * h01 + f0 + h10 * table_d[j] + h11 * table_d[j + 1]
    inv = 1.0 / max(x, x_max)
    acc = asym[6]
    acc = acc * inv + asym[5]
    acc = acc * inv + asym[4]
    acc = acc * inv + asym[3]
    acc = acc * inv + asym[2]
    acc = acc * inv + asym[1]
    acc = acc * inv + asym[0]
    ser = acc * np.sqrt(inv * (0.5 / np.pi))
    return ser if x > x_max else tab


@njit(cache=True, nogil=True, inline="always")
def _within_cutoff(e, emb, emb_sq, cutoff2, kept):
    """Known indices within the embedding cutoff of one query embedding ``e`` (4,), written to
    ``kept``; their count."""
    e0, e1, e2, e3 = e[0], e[1], e[2], e[3]
    e_sq = e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3
    m = 0
    for j in range(emb.shape[0]):
        d2 = (e_sq + emb_sq[j]) - 2.0 * (e0 * emb[j, 0] + e1 * emb[j, 1] + e2 * emb[j, 2] + e3 * emb[j, 3])
        kept[m] = j
        m += d2 <= cutoff2
    return m


@njit(cache=True, nogil=True)
def symmetric_brackets(Qf, Kf, eq, emb, emb_sq, cutoff2, c, tie_order, g, step, table_f, table_d, x_max, asym):
    """Per query, the sums of the closed-form pair brackets of the truncated symmetric regression
    (``GraspRegressor._sym_solve``'s shortcut), over the known grasps within the embedding cutoff.

    For each pair the two branches' maxima top_a, top_b (log) and full-circle integrals
    F = 2 pi e^top i0e(R) bracket the pair integral, max(F_a, F_b) <= I <= F_a + F_b.

    Parameters
    ----------
    Qf, Kf : ndarray (n, 19), (19, M)
        Query and known factors (see :func:`sup_bounds`).
    eq, emb : ndarray (n, 4), (M, 4)
        Index embeddings of the queries and the known grasps; emb_sq (M,) the known ones' squared
        norms. A pair is kept when ``|eq|^2 + emb_sq - 2 eq . emb <= cutoff2``.
    c, tie_order : ndarray (M,)
        Known confidences and original indices (h* among equal suprema: the lowest).
    g : float
        kappa / 4.
    step, table_f, table_d, x_max, asym
        The i0e table of :func:`.symmetry.fast_i0e`.

    Returns
    -------
    second : ndarray (n,)
        c_h* sup N(g, h*) (0 without pairs).
    a_lo, s_hi, a_hi, s_lo : ndarray (n,)
        sum c_h lower_h, sum upper_h, sum c_h upper_h, sum lower_h.
    pairs : int
        Pairs kept.
    """
    n, M = Qf.shape[0], Kf.shape[1]
    second = np.zeros(n)
    a_lo = np.zeros(n)
    s_hi = np.zeros(n)
    a_hi = np.zeros(n)
    s_lo = np.zeros(n)
    kept = np.empty(M, np.int64)
    pairs = 0
    two_pi = 2.0 * np.pi
    for i in range(n):
        q = Qf[i]
        m = _within_cutoff(eq[i], emb, emb_sq, cutoff2, kept)
        pairs += m
        best_w, best_rank, best_c = -1.0, M + 1, 0.0
        alo = shi = ahi = slo = 0.0
        for t in range(m):
            j = kept[t]
            k0 = q[0] * Kf[0, j] + q[1] * Kf[1, j] + q[2] * Kf[2, j] + q[3] * Kf[3, j]
            A2 = q[4] * Kf[4, j] + q[5] * Kf[5, j]
            a = q[6] * Kf[6, j] + q[7] * Kf[7, j] + q[8] * Kf[8, j]
            B2 = q[9] * Kf[9, j] + q[10] * Kf[10, j] + q[11] * Kf[11, j] + q[12] * Kf[12, j]
            b = q[13] * Kf[13, j] + q[14] * Kf[14, j]
            C2 = q[15] * Kf[15, j] + q[16] * Kf[16, j] + q[17] * Kf[17, j] + q[18] * Kf[18, j]
            # Branch b (the larger one on the short arc) has (a, b) + s (B2, C2), s = +g for A2 < 0,
            # else -g; branch a has (a, b) - s (B2, C2).
            sg = g if A2 < 0 else -g
            sB, sC = sg * B2, sg * C2
            ab_, bb_ = a + sB, b + sC
            aa_, ba_ = a - sB, b - sC
            Ra = np.sqrt(aa_ * aa_ + ba_ * ba_)
            Rb = np.sqrt(ab_ * ab_ + bb_ * bb_)
            gA = abs(A2) * g
            top_a = (k0 + gA) + Ra
            top_b = (k0 - gA) + Rb
            ea, eb = np.exp(top_a), np.exp(top_b)
            Fa = ea * _i0e(Ra, step, table_f, table_d, x_max, asym) * two_pi
            Fb = eb * _i0e(Rb, step, table_f, table_d, x_max, asym) * two_pi
            lower = Fa if Fa > Fb else Fb
            upper = Fa + Fb
            ck = c[j]
            alo += lower * ck
            shi += upper
            ahi += upper * ck
            slo += lower
            w = ea if top_a >= top_b else eb  # exp(log sup)
            r = tie_order[j]
            if w > best_w or (w == best_w and r < best_rank):
                best_w, best_rank, best_c = w, r, ck
        if best_w >= 0.0:
            second[i] = best_c * best_w
        a_lo[i], s_hi[i], a_hi[i], s_lo[i] = alo, shi, ahi, slo
    return second, a_lo, s_hi, a_hi, s_lo, pairs


@njit(cache=True, nogil=True)
def symmetric_pair_terms(Qf, Kf, eq, emb, emb_sq, cutoff2):
    """The pairs within the cutoff of every query (as :func:`symmetric_brackets` keeps them) and
    their branch coefficients, for the pair integrals.

    Returns
    -------
    i, k : ndarray (P,) of int64
        Query row and known index of each pair, grouped by query, known indices increasing.
    terms : ndarray (6, P)
        k0, a, b, A2, B2, C2 of each pair (:func:`.symmetry.pair_terms`).
    """
    n, M = Qf.shape[0], Kf.shape[1]
    kept = np.empty(M, np.int64)
    counts = np.empty(n, np.int64)
    for r in range(n):
        counts[r] = _within_cutoff(eq[r], emb, emb_sq, cutoff2, kept)
    P = counts.sum()
    i = np.empty(P, np.int64)
    k = np.empty(P, np.int64)
    terms = np.empty((6, P))
    p = 0
    for r in range(n):
        m = _within_cutoff(eq[r], emb, emb_sq, cutoff2, kept)
        q = Qf[r]
        for t in range(m):
            j = kept[t]
            i[p] = r
            k[p] = j
            terms[0, p] = q[0] * Kf[0, j] + q[1] * Kf[1, j] + q[2] * Kf[2, j] + q[3] * Kf[3, j]
            terms[1, p] = q[6] * Kf[6, j] + q[7] * Kf[7, j] + q[8] * Kf[8, j]
            terms[2, p] = q[13] * Kf[13, j] + q[14] * Kf[14, j]
            terms[3, p] = q[4] * Kf[4, j] + q[5] * Kf[5, j]
            terms[4, p] = q[9] * Kf[9, j] + q[10] * Kf[10, j] + q[11] * Kf[11, j] + q[12] * Kf[12, j]
            terms[5, p] = q[15] * Kf[15, j] + q[16] * Kf[16, j] + q[17] * Kf[17, j] + q[18] * Kf[18, j]
            p += 1
    return i, k, terms
