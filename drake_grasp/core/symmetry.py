"""Symmetry-reduced coordinates and kernel integrals for rotationally symmetric models.

On a model that is symmetric about an axis a through its origin, a grasp h and every copy
R_a(psi) h are the same grasp. Regressing against a *densely rotated copy* of the known set is
the reference behaviour; this module computes that limit without materialising the copies.

Each grasp is expressed in the frame whose z axis is a and whose x axis points from the axis to
the grasp position (the azimuthal frame at the grasp): position (rho, 0, z) and a canonical
rotation R_c. For a query g and a known h, rotating h's canonical copy by delta about the axis
gives

    |p_g - p_h(delta)|^2 = (rho_g - rho_h)^2 + (z_g - z_h)^2 + 2 rho_g rho_h (1 - cos delta)
    u_g . R_z(delta) v_h = A + B cos delta + C sin delta          (for any pair of columns)

so log N(g, R(delta) h) is an explicit function of delta. Summing a kernel over K copies
spaced 2 pi / K apart tends to (K / 2 pi) * integral of N over delta, and the most similar
copy tends to the supremum over delta. Hence, with I(g, h) = integral_{-pi}^{pi} N d delta:

    L(g)  = sum_h c_h I(g, h) / sum_h I(g, h)
    C(g)  = min(L(g), c_h* sup_delta N(g, R(delta) h*))

which is what a regression against a dense copy of the known set converges to, and which is
unchanged when the query is rotated about the axis (its reduced coordinates do not change).

Closed forms
------------
With g = kappa / 4, the x columns giving (A1, B1, C1) and the summed y and z columns
(A2, B2, C2), and rr = rho_g rho_h / sigma_p^2:

    log N(delta) = k0 + a cos delta + b sin delta + g |w(delta)|,   w = A2 + B2 cos + C2 sin
    k0 = -(drho^2 + dz^2) / (2 sigma_p^2) - rr + g (1 + A1) - kappa,  a = rr + g B1,  b = g C1

Because |w| = max(w, -w), N = max(N+, N-) with the two *branches*

    log N+-(delta) = K+- + R+- cos(delta - mu+-),   K+- = k0 +- g A2,
    R+- = |(a +- g B2, b +- g C2)|,                  mu+- = atan2(b +- g C2, a +- g B2)

so the supremum is exact and free: ``log sup N = max(K+ + R+, K- + R-)``; and each branch
integrates over the whole circle to the Bessel function 2 pi e^K I0(R). The branches meet
where w = 0: at most two kinks, bounding a *short arc* S (at most a half circle) on which one
branch (b) is the larger and its complement on which the other (a) is. Hence, exactly,

    I = 2 pi e^{K_a} I0(R_a) + integral over S of (N_b - N_a) d delta,

with 0 <= first term <= I (no cancellation). The remaining integrand is smooth on S and
vanishes at its ends; it is integrated by Gauss-Legendre in u = tan((delta - m) / 2) (no
trigonometric function per node), on S clipped to where either branch can exceed
exp(-_CLIP_LOG) times its peak, with a node count chosen per pair from an a-priori error model
(calibrated so that the relative error of I stays below ~1e-8; the tests check 1e-7 against
brute-force quadrature). The Gauss-Legendre nodes come in pairs +-u, and on the unclipped
arc N_a / N_b is even in u, so each node pair costs three exponentials. Pairs are grouped by
node count so each group is one vectorised (nodes x pairs) evaluation.

Pair coefficients are bilinear in per-grasp features (:func:`bilinear_features`), so a block
of queries against a whole model-sized known set is six small matrix products; larger sets
gather them per candidate pair (:func:`pair_terms`).
"""

from __future__ import annotations

import numpy as np
from scipy.special import i0e, i1e

#: Pairs processed per vectorised block: small enough for the work arrays to stay in cache.
_PAIR_BLOCK = 4096
#: Branch values below exp(-_CLIP_LOG) times the branch's peak are dropped from the arc
#: correction (relative error < 1e-10 * sqrt(R) of the integral).
_CLIP_LOG = 23.0
#: Gauss-Legendre node counts of the arc correction, and the largest a-priori difficulty
#: (:func:`_node_demand`) each count is used for. Calibrated (with a 5 % margin) so that the
#: relative error of every pair integral stayed below 1e-8 on 35,790 arc pairs from six can-,
#: bowl- and random-like known sets with kappa = 3, 10 and 20 (the tests check 1e-7 against
#: brute-force quadrature on other pairs).
_GL_Z_TOL = 1e-9
_GL_COUNTS = np.array([4, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64, 96])
_GL_DEMAND = 0.95 * np.array([0.224, 0.369, 0.684, 1.026, 3.107, 6.822, 10.629, 14.363,
                              22.351, 35.0, 50.0, np.inf])
#: Positive halves of the Gauss-Legendre rules, built on first use.
_GL_RULES: dict = {}
#: Elements of one (pairs x nodes) work array of the arc correction.
_NODE_BLOCK = 1 << 15


def _norm2(x, y):
    """sqrt(x^2 + y^2) (np.hypot guards against overflow the coefficients here cannot reach,
    at ten times the cost)."""
    out = x * x
    out += y * y
    return np.sqrt(out, out=out)


#: Table of i0e(x) = exp(-x) I0(x) and of _I0E_STEP d/dx i0e on [0, _I0E_MAX] for cubic Hermite
#: interpolation (relative error < 1e-10, checked in the tests); scipy's i0e costs ~70 times a
#: multiplication per element.
_I0E_STEP = 1.0 / 128.0
_I0E_MAX = 64.0
_I0E_X = np.arange(0.0, _I0E_MAX + 2 * _I0E_STEP, _I0E_STEP)
_I0E_F = i0e(_I0E_X)
_I0E_D = _I0E_STEP * (i1e(_I0E_X) - _I0E_F)
#: Asymptotic series of sqrt(2 pi x) i0e(x): sum_k ((2k - 1)!!)^2 / (k! 8^k) x^-k.
_I0E_ASYM = np.array([1.0, 1 / 8, 9 / 128, 225 / 3072, 11025 / 98304, 893025 / 3932160,
                      108056025 / 188743680])
#: The table and series as the compiled passes take them (``._symmetry_kernels``): step, values,
#: scaled derivatives, largest tabulated x, series coefficients.
I0E_TABLE = (_I0E_STEP, _I0E_F, _I0E_D, _I0E_MAX, _I0E_ASYM)


def fast_i0e(x: np.ndarray) -> np.ndarray:
    """exp(-x) I0(x) for x >= 0: cubic Hermite table up to 64, asymptotic series beyond."""
    u = x * (1.0 / _I0E_STEP)
    np.minimum(u, _I0E_MAX / _I0E_STEP, out=u)
    j = u.astype(np.intp)
    s = u - j
    s2 = s * s
    s3 = s2 * s
    h01 = 3.0 * s2 - 2.0 * s3  # Hermite basis: h00 = 1 - h01
    h11 = s3 - s2
    h10 = h11 - s2 + s  # s^3 - 2 s^2 + s
    f0, f1 = _I0E_F[j], _I0E_F[j + 1]
    out = f1 - f0
    out *= h01
    out += f0
    out += h10 * _I0E_D[j]
    out += h11 * _I0E_D[j + 1]
    big = np.flatnonzero(x > _I0E_MAX)
    if len(big):
        xb = x[big]
        inv = 1.0 / xb
        acc = np.full(len(big), _I0E_ASYM[-1])
        for a in _I0E_ASYM[-2::-1]:
            acc *= inv
            acc += a
        out[big] = acc / np.sqrt(2.0 * np.pi * xb)
    return out


def axis_frame(axis) -> np.ndarray:
    """Rotation R_MA (3, 3) whose third column is the unit symmetry axis (given in frame M).

    The completion of the first two columns is deterministic; any completion gives the same
    regression because only rotations about the axis are integrated over.
    """
    a = np.asarray(axis, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"symmetry_axis must be a finite 3-vector, got {axis!r}")
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise ValueError("symmetry_axis must be non-zero")
    a = a / n
    # Helper vector: the world axis least aligned with a, for a well-conditioned cross product.
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = np.cross(helper, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return np.column_stack([e1, e2, a])


def reduce_poses(X: np.ndarray, R_MA: np.ndarray):
    """Symmetry-reduced coordinates of poses X_MG (N, 4, 4).

    Returns
    -------
    rho : ndarray (N,)
        Distance of the grasp origin from the axis.
    z : ndarray (N,)
        Height of the grasp origin along the axis.
    R_c : ndarray (N, 3, 3)
        Orientation in the azimuthal frame at the grasp (z = axis, x = radial direction).
        On the axis itself the azimuth is taken as 0; the integral over all rotations makes
        that choice irrelevant.
    """
    p = X[:, :3, 3] @ R_MA  # rows are R_MA^T p
    phi = np.arctan2(p[:, 1], p[:, 0])
    rho = np.hypot(p[:, 0], p[:, 1])
    c, s = np.cos(phi), np.sin(phi)
    Rz_inv = np.zeros((len(X), 3, 3))
    Rz_inv[:, 0, 0] = c
    Rz_inv[:, 0, 1] = s
    Rz_inv[:, 1, 0] = -s
    Rz_inv[:, 1, 1] = c
    Rz_inv[:, 2, 2] = 1.0
    R_c = Rz_inv @ (R_MA.T @ X[:, :3, :3])
    return rho, p[:, 2].copy(), R_c


def index_embedding(rho, z, R_c, sigma_p: float, kappa: float) -> np.ndarray:
    """Points (N, 4) whose Euclidean distance lower-bounds sqrt(-2 log sup_delta N).

    (rho, z) / sigma_p bounds the positional term; (|x_perp|, x_z) * sqrt(kappa / 2) bounds the
    orientation term, because kappa sin^2(theta / 2) >= kappa / 4 |x_g - x_h|^2 and the closest
    two approach directions can come under a rotation about the axis is their distance in
    cylindrical coordinates. A ball query of radius ``cutoff`` therefore finds every pair whose
    kernel can exceed exp(-cutoff^2 / 2) for some rotation.
    """
    x = R_c[:, :, 0]
    a = np.sqrt(kappa / 2.0)
    return np.column_stack([rho / sigma_p, z / sigma_p, a * np.hypot(x[:, 0], x[:, 1]),
                            a * x[:, 2]])


def features(rho, z, R_c, sigma_p: float) -> np.ndarray:
    """Struct-of-arrays rows (11, N): rho / sigma_p, z / sigma_p, then R_c column by column."""
    out = np.empty((11, len(rho)))
    out[0] = rho / sigma_p
    out[1] = z / sigma_p
    out[2:] = R_c.transpose(2, 1, 0).reshape(9, -1)  # rows: x0 x1 x2 y0 y1 y2 z0 z1 z2
    return out


def pair_terms(Fg: np.ndarray, Fh: np.ndarray, kappa: float):
    """Branch parameters of gathered pairs.

    Parameters
    ----------
    Fg, Fh : ndarray (11, P)
        :func:`features` of the query and of the known grasp of each pair.

    Returns
    -------
    k0, a, b, A2, B2, C2 : ndarray (P,)
        ``log N(delta) = k0 + a cos delta + b sin delta + (kappa / 4) |A2 + B2 cos + C2 sin|``.
    """
    g = 0.25 * kappa
    A1 = Fg[4] * Fh[4]
    B1 = Fg[2] * Fh[2]
    B1 += Fg[3] * Fh[3]
    C1 = Fg[3] * Fh[2]
    C1 -= Fg[2] * Fh[3]
    A2 = Fg[7] * Fh[7]
    A2 += Fg[10] * Fh[10]
    B2 = Fg[5] * Fh[5]
    B2 += Fg[6] * Fh[6]
    B2 += Fg[8] * Fh[8]
    B2 += Fg[9] * Fh[9]
    C2 = Fg[6] * Fh[5]
    C2 -= Fg[5] * Fh[6]
    C2 += Fg[9] * Fh[8]
    C2 -= Fg[8] * Fh[9]
    rr = Fg[0] * Fh[0]
    d = Fg[0] - Fh[0]
    d *= d
    dz = Fg[1] - Fh[1]
    dz *= dz
    d += dz
    d *= -0.5
    # k0 = g (1 + A1) - kappa - rr - (drho^2 + dz^2) / 2
    A1 *= g
    A1 += g - kappa
    A1 -= rr
    A1 += d
    B1 *= g
    B1 += rr
    C1 *= g
    return A1, B1, C1, A2, B2, C2


def bilinear_features(F: np.ndarray, kappa: float, side: str):
    """Per-grasp factors of the six pair coefficients, which are bilinear in the two grasps.

    For queries (``side="query"``) and known grasps (``side="known"``) with features
    :func:`features` F, ``coefficient_c = Q_c @ K_c.T`` for c in (k0, a, b, A2, B2, C2), so a
    block of queries against a whole known set is six small matrix products. (The rr terms of
    k0 cancel: -rr - (drho^2 + dz^2) / 2 = z_g z_h - |p_g|^2 / 2 - |p_h|^2 / 2 in sigma units.)
    """
    g = 0.25 * kappa
    rho, z = F[0], F[1]
    half_sq = 0.5 * (rho * rho + z * z)
    one = np.ones_like(rho)
    if side == "query":
        cols = ([g * F[4], z, (g - kappa) - half_sq, one],
                [rho, g * F[2], g * F[3]],
                [g * F[3], -g * F[2]],
                [F[7], F[10]],
                [F[5], F[6], F[8], F[9]],
                [F[6], -F[5], F[9], -F[8]])
    elif side == "known":
        cols = ([F[4], z, one, -half_sq],
                [rho, F[2], F[3]],
                [F[2], F[3]],
                [F[7], F[10]],
                [F[5], F[6], F[8], F[9]],
                [F[5], F[6], F[8], F[9]])
    else:
        raise ValueError(side)
    return [np.ascontiguousarray(np.stack(c, axis=1)) for c in cols]


def _branches(k0, a, b, A2, B2, C2, kappa):
    """The two branches: a (constant k0 + g|A2|) and b (k0 - g|A2|, the larger one on S)."""
    g = 0.25 * kappa
    # With sgn = +1 for A2 < 0 (S is where w > 0) and -1 otherwise, branch b is log N with
    # |w| -> sgn * w, so its cosine and sine coefficients are a + sgn g B2 and b + sgn g C2.
    sgn = np.where(A2 < 0, g, -g)
    sB = sgn * B2
    sC = sgn * C2
    gA = np.abs(A2)
    gA *= g
    Ka = k0 + gA
    Kb = k0 - gA
    ab_, bb_ = a + sB, b + sC
    aa_, ba_ = a - sB, b - sC
    Ra = _norm2(aa_, ba_)
    Rb = _norm2(ab_, bb_)
    return sgn, Ka, Kb, aa_, ba_, ab_, bb_, Ra, Rb


def log_sup(k0, a, b, A2, B2, C2, kappa: float) -> np.ndarray:
    """log sup_delta N(g, R(delta) h): the larger of the two branch maxima, exactly."""
    _, Ka, Kb, _, _, _, _, Ra, Rb = _branches(k0, a, b, A2, B2, C2, kappa)
    return np.maximum(Ka + Ra, Kb + Rb)


def pair_integrals(k0, a, b, A2, B2, C2, kappa: float, nodes: int | None = None):
    """Integral of N(g, R(delta) h) over delta in [-pi, pi] and log of its supremum.

    Parameters are those returned by :func:`pair_terms` (shape (P,) each). ``nodes`` forces
    the (even) Gauss-Legendre node count of the arc correction (a convergence reference).

    Returns
    -------
    integral : ndarray (P,)
    log_sup : ndarray (P,)
    """
    acc = PairIntegrals(kappa)
    for s in range(0, len(k0), _PAIR_BLOCK):
        sl = slice(s, s + _PAIR_BLOCK)
        acc.add(k0[sl], a[sl], b[sl], A2[sl], B2[sl], C2[sl])
    return acc.solve(nodes)


def _branch_tops(k0, a, b, A2, B2, C2, g):
    """The two branches of each pair: (sgn, sB, sC, ab_, bb_, aa_, ba_, Ra, Rb, top_a, top_b, lsup).

    Branch b (constant Kb = k0 - g|A2|, the larger one on S) has cosine and sine coefficients
    (a, b) + s (B2, C2) with s = +g for A2 < 0 (S is where w > 0), else -g; branch a
    (Ka = k0 + g|A2|) has (a, b) - s (B2, C2). top_a, top_b are their maxima (log), lsup the
    larger one."""
    sgn = np.where(A2 < 0, g, -g)
    sB = sgn * B2
    sC = sgn * C2
    ab_, bb_ = a + sB, b + sC
    aa_ = a - sB
    ba_ = b - sC
    Ra = _norm2(aa_, ba_)
    Rb = _norm2(ab_, bb_)
    gA = np.abs(A2)
    gA *= g
    top_a = k0 + gA
    top_a += Ra  # max of branch a
    top_b = k0 - gA
    top_b += Rb  # max of branch b
    lsup = np.maximum(top_a, top_b)
    return sgn, sB, sC, ab_, bb_, aa_, ba_, Ra, Rb, top_a, top_b, lsup


def _full_branch(top, R):
    """Integral of one branch over the whole circle, 2 pi e^(top - R) I0(R) = 2 pi e^top i0e(R)."""
    out = np.exp(top)
    out *= fast_i0e(R)
    out *= 2.0 * np.pi
    return out


def branch_brackets(k0, a, b, A2, B2, C2, kappa: float):
    """(log_sup, lower, upper) per pair, with lower <= integral <= upper in closed form.

    N = max(N_a, N_b) over the circle, so its integral is at least either branch's full-circle
    integral and at most their sum: lower = max(F_a, F_b), upper = F_a + F_b with
    F = 2 pi e^K I0(R) (the same arithmetic as :class:`PairIntegrals` for F_a and log_sup)."""
    g = 0.25 * float(kappa)
    *_, Ra, Rb, top_a, top_b, lsup = _branch_tops(k0, a, b, A2, B2, C2, g)
    Fa = _full_branch(top_a, Ra)
    Fb = _full_branch(top_b, Rb)
    return lsup, np.maximum(Fa, Fb), Fa + Fb


class PairIntegrals:
    """Accumulates pairs block by block (:meth:`add`), then integrates every short-arc
    correction at once, grouped by node count (:meth:`solve`)."""

    def __init__(self, kappa: float):
        self.kappa = float(kappa)
        self.n = 0
        self.base, self.lsup, self.arc_pos, self.arc_par = [], [], [], []

    def add(self, k0, a, b, A2, B2, C2):
        """Add pairs (arrays of :func:`pair_terms`)."""
        g = 0.25 * self.kappa
        sgn, sB, sC, ab_, bb_, aa_, ba_, Ra, Rb, top_a, top_b, lsup = _branch_tops(k0, a, b, A2, B2, C2, g)
        if len(lsup) == 0:
            return
        offset = self.n
        self.n += len(lsup)
        base = _full_branch(top_a, Ra)
        self.base.append(base)
        self.lsup.append(lsup)
        absA = np.abs(A2)
        rw = _norm2(B2, C2)
        kink = absA < rw
        idx = None
        if not kink.all():
            idx = np.flatnonzero(kink)
            if len(idx) == 0:
                return
            absA, rw, sgn, B2, C2, aa_, ba_, ab_, bb_, Ra, Rb, top_a, top_b, base = (
                x[idx] for x in (absA, rw, sgn, B2, C2, aa_, ba_, ab_, bb_, Ra, Rb, top_a,
                                 top_b, base))
        # S is centred on m with (cos m, sin m) = sign(s) (B2, C2) / |(B2, C2)| and has
        # half-width h with cos h = |A2| / |(B2, C2)|, so tan(h / 2) = sqrt((rw - |A2|) /
        # (rw + |A2|)).
        inv = np.sign(sgn)
        inv /= rw
        cm = B2 * inv
        sm = C2 * inv
        t = rw - absA
        t /= rw + absA
        np.sqrt(t, out=t)
        # Branch coefficients relative to m: log N = K + P cos(delta - m) + Q sin(delta - m).
        # The branches differ by 2 g |w|, which is even about m, so Qa = Qb (unclipped).
        Pa = aa_ * cm
        Pa += ba_ * sm
        Pb = ab_ * cm
        Pb += bb_ * sm
        Qb = bb_ * cm
        Qb -= ab_ * sm
        Qa = Qb
        clip = np.flatnonzero(np.minimum(Ra, Rb) >= _CLIP_LOG)
        cos_h = None
        if len(clip):
            # Clip S to the branches' windows |delta - mu| <= W, R (1 - cos W) = _CLIP_LOG,
            # when both are at most a quarter turn wide (each then meets S in one interval).
            Qa = Qb.copy()
            cos_h = absA / rw
            half = np.arccos(np.minimum(cos_h[clip], 1.0))
            lo, hi = np.full(len(clip), np.inf), np.full(len(clip), -np.inf)
            for Pc, Qc, Rc in ((Pa[clip], Qa[clip], Ra[clip]), (Pb[clip], Qb[clip], Rb[clip])):
                d = np.arctan2(Qc, Pc)  # the branch's peak, relative to m
                W = np.arccos(1.0 - _CLIP_LOG / Rc)
                lb, ub_ = np.maximum(-half, d - W), np.minimum(half, d + W)
                ok = lb < ub_
                lo = np.where(ok, np.minimum(lo, lb), lo)
                hi = np.where(ok, np.maximum(hi, ub_), hi)
            empty = ~(lo < hi)
            lo[empty] = hi[empty] = 0.0
            off = 0.5 * (lo + hi)  # re-centre on the clipped interval
            co, so = np.cos(off), np.sin(off)
            for Pv, Qv in ((Pa, Qa), (Pb, Qb)):
                p_, q_ = Pv[clip], Qv[clip]
                Pv[clip] = p_ * co + q_ * so
                Qv[clip] = q_ * co - p_ * so
            t[clip] = np.tan(0.25 * (hi - lo))
            cos_h[clip] = np.cos(0.5 * (hi - lo))
        demand = _node_demand(t, cos_h, np.log(base), top_b - Rb, Pb, Qb, Rb)
        clipped = np.zeros(len(t), bool)
        clipped[clip] = True
        pos = np.arange(offset, offset + len(kink)) if idx is None else offset + idx
        ca = top_a - Ra
        ca -= Pa
        cb = top_b - Rb
        cb -= Pb
        self.arc_pos.append(pos)
        self.arc_par.append((t, ca, Pa, Qa, cb, Pb, Qb, demand, clipped))

    def solve(self, nodes: int | None = None):
        """Returns (integral, log_sup) of every pair added, in order."""
        integral = np.concatenate(self.base) if self.base else np.zeros(0)
        lsup = np.concatenate(self.lsup) if self.lsup else np.zeros(0)
        if not self.arc_pos:
            return integral, lsup
        pos = np.concatenate(self.arc_pos)
        t, ca, pa, qa, cb, pb, qb, demand, clipped = (
            np.concatenate([p[c] for p in self.arc_par]) for c in range(9))
        if nodes is None:
            level = np.zeros(len(t), np.intp)
            for thr in _GL_DEMAND[:-1]:
                level += demand > thr  # the smallest count whose demand limit exceeds it
            level[~(demand > 0)] = -1  # negligible correction
        else:
            level = np.zeros(len(t), np.intp)
        level[~(t > 0)] = -1  # empty interval
        level[clipped & (level >= 0)] += len(_GL_COUNTS)  # clipped arcs: the general loop
        corr = np.zeros(len(t))
        n_levels = 2 * len(_GL_COUNTS)
        counts = np.bincount(level + 1, minlength=n_levels + 1)
        for L in np.flatnonzero(counts[1:]):
            group = np.flatnonzero(level == L)
            general = L >= len(_GL_COUNTS)
            q = int(nodes) if nodes is not None else int(_GL_COUNTS[L % len(_GL_COUNTS)])
            if q not in _GL_RULES:
                _GL_RULES[q] = _half_rule(q)
            xk, wk = _GL_RULES[q]  # positive half of the symmetric rule
            step = max(1, _NODE_BLOCK // len(xk))
            for b0 in range(0, len(group), step):
                sel = group[b0:b0 + step]
                corr[sel] = _arc_sum(t[sel], xk, wk, ca[sel], pa[sel], qa[sel], cb[sel],
                                     pb[sel], qb[sel], general)
        np.maximum(corr, 0.0, out=corr)
        integral[pos] += corr
        return integral, lsup


def _half_rule(n: int):
    """Positive nodes and weights of the n-point (even n) Gauss-Legendre rule."""
    if n % 2:
        raise ValueError("the arc correction uses even Gauss-Legendre rules")
    x, w = np.polynomial.legendre.leggauss(n)
    return x[n // 2:].copy(), w[n // 2:].copy()


def _arc_sum(t, xk, wk, ca, pa, qa, cb, pb, qb, general):
    """Gauss-Legendre sum of (N_b - N_a) d delta over [-t, t] in u = tan((delta - m') / 2),
    using the node pairs +-u: log N = (K - P) + P r2 +- Q ru, r2 = 2 / (1 + u^2), ru = r2 u.

    Work arrays are (nodes / 2, pairs): the inner loops run over the pairs, contiguously.
    """
    x = xk[:, None]
    r2 = (x * x) * (t * t)  # (n / 2, p)
    r2 += 1.0
    np.divide(2.0, r2, out=r2)  # 1 + cos(delta - m') = d delta / du
    xr = r2 * x  # ru / t
    Lb = r2 * pb
    Lb += cb
    qr = xr * (t * qb)
    e1 = Lb + qr
    Lb -= qr
    np.exp(e1, out=e1)
    np.exp(Lb, out=Lb)
    e1 += Lb  # N_b(+u) + N_b(-u)
    if not general:
        # Unclipped arc: Qa = Qb, so N_a(+-u) = N_b(+-u) exp(-Delta(u)) with Delta even in u.
        F = r2 * (pa - pb)
        F += ca - cb
        np.exp(F, out=F)
        np.subtract(1.0, F, out=F)
        e1 *= F
    else:
        La = r2 * pa
        La += ca
        np.multiply(xr, t * qa, out=qr)
        f1 = La + qr
        La -= qr
        np.exp(f1, out=f1)
        np.exp(La, out=La)
        e1 -= f1
        e1 -= La
    e1 *= r2
    out = wk @ e1
    out *= t
    return out


def _node_demand(t, cos_h, log_base, Kb, Pb, Qb, Rb):
    """A-priori difficulty of the short-arc correction (input of the node-count table).

    sqrt(R_b) tan(h / 2) (width of branch b's bump against the interval, in the integration
    variable) times sqrt(z), z = log(max of branch b on S x arc length / (_GL_Z_TOL x base
    term)): how many orders of magnitude of the bump matter. ``cos_h`` may be None (then
    derived from t).
    """
    t2 = t * t
    t2 += 1.0
    if cos_h is None:
        cos_h = 2.0 / t2 - 1.0
    sin_h = 2.0 * t / t2
    # max over |s| <= h of P cos s + Q sin s: R if the peak is inside, else the nearer end.
    top = Pb * cos_h
    top += np.abs(Qb) * sin_h
    np.copyto(top, Rb, where=Pb >= Rb * cos_h)
    top += Kb
    top -= log_base
    with np.errstate(divide="ignore"):
        top += np.log(4.0 / _GL_Z_TOL * t)  # 4 t >= the interval length 2h
    np.maximum(top, 0.0, out=top)
    top *= Rb
    np.sqrt(top, out=top)
    top *= t
    return top
