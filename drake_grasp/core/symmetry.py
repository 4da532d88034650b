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

The integral is a midpoint rule over the window of delta where the kernel can exceed the
cutoff, with spacing at most half the kernel's angular width sigma_p / sqrt(rho_g rho_h) (and
at most pi / 16 for the orientation factor); the midpoint rule is spectrally accurate for a
smooth periodic or Gaussian-like integrand. The supremum starts at the best node and takes a
few safeguarded Newton steps on the analytic log-kernel.
"""

from __future__ import annotations

import numpy as np

#: Upper bound on the number of elements of one (pairs x nodes) work array.
_CHUNK_ELEMENTS = 1 << 21
#: Largest node spacing in delta (radians): resolves the orientation factor (26 deg bandwidth).
_MAX_NODE_SPACING = np.pi / 16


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


def _coeffs(Rg: np.ndarray, Rh: np.ndarray) -> np.ndarray:
    """(P, 6) coefficients (A, B, C) of the x-column term then of the summed y, z terms."""
    out = np.empty((len(Rg), 6))
    for k, cols in enumerate(((0,), (1, 2))):
        u = Rg[:, :, cols]
        v = Rh[:, :, cols]
        out[:, 3 * k] = (u[:, 2] * v[:, 2]).sum(-1)
        out[:, 3 * k + 1] = (u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1]).sum(-1)
        out[:, 3 * k + 2] = (u[:, 1] * v[:, 0] - u[:, 0] * v[:, 1]).sum(-1)
    return out


def _log_kernel(delta, base, rr, co, kappa):
    """log N at angles delta (P, Q); base = (drho^2 + dz^2)/sigma^2, rr = rho_g rho_h/sigma^2."""
    c, s = np.cos(delta), np.sin(delta)
    b = base[:, None]
    r = rr[:, None]
    xx = co[:, 0, None] + co[:, 1, None] * c + co[:, 2, None] * s
    w = co[:, 3, None] + co[:, 4, None] * c + co[:, 5, None] * s
    overlap = np.clip((1.0 + xx + np.abs(w)) * 0.25, 0.0, 1.0)
    return -0.5 * (b + 2.0 * r * (1.0 - c)) + kappa * (overlap - 1.0)


def _refine_sup(delta, logn, base, rr, co, kappa, step_max, iterations=4):
    """Safeguarded Newton ascent on log N(delta) from the best node; returns the best log N."""
    d = delta.copy()
    best = logn.copy()
    for _ in range(iterations):
        c, s = np.cos(d), np.sin(d)
        w = co[:, 3] + co[:, 4] * c + co[:, 5] * s
        sg = np.where(w < 0, -1.0, 1.0)  # branch of |w| at the current point
        g1 = -rr * s + 0.25 * kappa * (-co[:, 1] * s + co[:, 2] * c
                                       + sg * (-co[:, 4] * s + co[:, 5] * c))
        g2 = -rr * c + 0.25 * kappa * (-co[:, 1] * c - co[:, 2] * s
                                       + sg * (-co[:, 4] * c - co[:, 5] * s))
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(g2 < 0, -g1 / g2, np.sign(g1) * step_max)
        step = np.clip(np.nan_to_num(step), -step_max, step_max)
        trial = d + step
        lt = _log_kernel(trial[:, None], base, rr, co, kappa)[:, 0]
        better = lt > best
        d = np.where(better, trial, d)
        best = np.where(better, lt, best)
    return best


def pair_integrals(rho_g, z_g, Rc_g, rho_h, z_h, Rc_h, i, j, budget, sigma_p, kappa):
    """Kernel integral over rotations and its supremum for query/known pairs (i, j).

    Parameters
    ----------
    rho_g, z_g, Rc_g : reduced query coordinates, shapes (N,), (N,), (N, 3, 3)
    rho_h, z_h, Rc_h : reduced known coordinates, shapes (M,), (M,), (M, 3, 3)
    i, j : ndarray (P,)
        Query and known index of each pair.
    budget : ndarray (P,) or None
        Remaining squared-distance budget (in sigma_p units) for the angular term: the window
        of delta is where 2 rho_g rho_h (1 - cos delta) / sigma_p^2 <= budget. None means the
        whole circle (exact, used by the dense path).

    Returns
    -------
    integral : ndarray (P,)
        integral of N(g, R(delta) h) d delta over the window (radians).
    log_sup : ndarray (P,)
        log of sup_delta N(g, R(delta) h).
    """
    P = len(i)
    integral = np.zeros(P)
    log_sup = np.full(P, -np.inf)
    if P == 0:
        return integral, log_sup
    inv_s2 = 1.0 / (sigma_p * sigma_p)
    base = ((rho_g[i] - rho_h[j]) ** 2 + (z_g[i] - z_h[j]) ** 2) * inv_s2
    rr = rho_g[i] * rho_h[j] * inv_s2
    if budget is None:
        W = np.full(P, np.pi)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            cosw = 1.0 - np.maximum(budget, 0.0) / (2.0 * rr)
        W = np.where(cosw <= -1.0, np.pi, np.arccos(np.clip(cosw, -1.0, 1.0)))
        W = np.nan_to_num(W, nan=np.pi)  # rr == 0: the position term does not depend on delta
    with np.errstate(divide="ignore"):
        spacing = np.minimum(0.5 / np.sqrt(rr), _MAX_NODE_SPACING)
    Q = np.maximum(np.ceil(2.0 * W / spacing - 1e-9), 1).astype(np.int64)
    # Pairs are grouped by node count so each group is one vectorised (pairs x Q) evaluation.
    order = np.argsort(Q, kind="stable")
    Qs = Q[order]
    starts = np.flatnonzero(np.r_[True, Qs[1:] != Qs[:-1]])
    ends = np.r_[starts[1:], P]
    for a, b in zip(starts, ends):
        q = int(Qs[a])
        t = (np.arange(q) + 0.5) * (2.0 / q) - 1.0
        step_rows = max(1, _CHUNK_ELEMENTS // q)
        for c0 in range(a, b, step_rows):
            sel = order[c0:min(b, c0 + step_rows)]
            co = _coeffs(Rc_g[i[sel]], Rc_h[j[sel]])
            Wsel = W[sel]
            delta = Wsel[:, None] * t[None, :]
            logn = _log_kernel(delta, base[sel], rr[sel], co, kappa)
            integral[sel] = np.exp(logn).sum(axis=1) * (2.0 * Wsel / q)
            k = np.argmax(logn, axis=1)
            rows = np.arange(len(sel))
            log_sup[sel] = _refine_sup(delta[rows, k], logn[rows, k], base[sel], rr[sel], co,
                                       kappa, step_max=2.0 * Wsel / q)
    return integral, log_sup
