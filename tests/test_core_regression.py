"""Regression of grasp confidence (Eq. 2-3): hand values, truncated vs dense, symmetry."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drake_grasp.core import GraspRegressor, GraspSet, regress, robust, similarity


def pose(p=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)):
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X[:3, 3] = p
    return X


def object_data(n_known, n_query, side, seed):
    """Known grasps in a cube of the given side, random orientations; queries near them."""
    rng = np.random.default_rng(seed)
    Xk = np.tile(np.eye(4), (n_known, 1, 1))
    Xk[:, :3, :3] = Rotation.random(n_known, random_state=rng).as_matrix()
    Xk[:, :3, 3] = rng.uniform(0, side, (n_known, 3))
    c = rng.uniform(0, 1, n_known)
    src = rng.integers(0, n_known, n_query)
    Xq = Xk[src].copy()
    Xq[:, :3, 3] += rng.normal(0, 0.01, (n_query, 3))
    tilt = Rotation.from_rotvec(rng.normal(0, 0.3, (n_query, 3)))
    Xq[:, :3, :3] = (Rotation.from_matrix(Xq[:, :3, :3]) * tilt).as_matrix()
    return Xk, c, Xq


METHODS = [dict(method="dense"), dict(index="kdtree"), dict(index="grid"), dict(index="auto")]


@pytest.mark.parametrize("kw", METHODS)
def test_hand_computed_two_grasp_line(kw):
    # Known: h1 at x = 0 with c = 1, h2 at x = 2 cm with c = 0, same orientation.
    Xk = np.stack([pose((0, 0, 0)), pose((0.02, 0, 0))])
    c = np.array([1.0, 0.0])
    Xq = np.stack([pose((0.0, 0, 0)), pose((0.01, 0, 0)), pose((-0.015, 0, 0))])
    out = regress(Xq, Xk, c, **kw)
    # x = 0:     N = (1, e^-2);         L = 1 / (1 + e^-2) = 0.880797; c*N* = 1      -> 0.880797
    # x = 1 cm:  N = (e^-1/2, e^-1/2);  L = 0.5; h* = h1 (tie, lowest index), c*N* = 0.6065 -> 0.5
    # x = -1.5:  N = (e^-1.125, e^-6.125); L = 0.993307; c*N* = e^-1.125 = 0.324652 -> 0.324652
    np.testing.assert_allclose(out, [1 / (1 + np.exp(-2)), 0.5, np.exp(-1.125)], atol=1e-12)


@pytest.mark.parametrize("kw", METHODS)
def test_isolated_known_grasps_return_their_confidence(kw):
    # Known grasps 1 m apart: each query at a known grasp sees only that grasp (N = 1).
    Xk = np.stack([pose((i * 1.0, 0, 0), rotvec=(0, 0.3 * i, 0)) for i in range(4)])
    c = np.array([0.9, 0.2, 0.55, 0.0])
    np.testing.assert_allclose(regress(Xk, Xk, c, **kw), c, atol=1e-12)
    # A half-turned copy about the approach axis is the same grasp.
    np.testing.assert_allclose(regress(Xk @ pose(rotvec=(np.pi, 0, 0)), Xk, c, **kw), c,
                               atol=1e-12)


@pytest.mark.parametrize("kw", METHODS)
def test_far_from_every_known_grasp_is_zero(kw):
    Xk, c, _ = object_data(200, 1, 0.2, seed=1)
    far = np.stack([pose((2.0, 2.0, 2.0)), pose((-1.0, 0.1, 0.1))])
    np.testing.assert_array_equal(regress(far, Xk, c, **kw), [0.0, 0.0])
    assert regress(far, Xk[:0], c[:0], **kw).tolist() == [0.0, 0.0]  # no known grasps
    assert regress(far[:0], Xk, c, **kw).shape == (0,)


def test_dense_matches_the_formula_with_explicit_similarity():
    Xk, c, Xq = object_data(300, 50, 0.1, seed=2)
    N = similarity(Xq, Xk)
    L = (N @ c) / N.sum(1)
    h = N.argmax(1)
    ref = np.minimum(L, c[h] * N[np.arange(len(N)), h])
    np.testing.assert_allclose(regress(Xq, Xk, c, method="dense"), ref, atol=1e-12)


def truncation_bound(Xq, Xk, cutoff=4.0):
    """Per-query bound on |truncated - dense|: (sum of kernels a truncation may skip) / (the
    rest), valid where the most similar known grasp is kept (c in [0, 1]; min is 1-Lipschitz)."""
    N = similarity(Xq, Xk)
    small = N < np.exp(-cutoff ** 2 / 2)  # every skipped pair is in here
    dropped = np.where(small, N, 0).sum(1)
    kept = np.where(small, 0, N).sum(1)
    valid = N.max(1) >= np.exp(-cutoff ** 2 / 2)
    return np.where(valid, dropped / np.where(valid, kept, 1.0), np.inf)


@pytest.mark.parametrize("index", ["kdtree", "grid", "auto"])
@pytest.mark.parametrize("seed", [0, 1, 3])
def test_truncated_equals_dense_at_object_density(index, seed):
    # 1000 known grasps over a 0.2 m object: about twice the paper's 539 per model.
    Xk, c, Xq = object_data(1000, 1000, 0.2, seed=seed)
    dense = GraspRegressor(Xk, c)(Xq, method="dense")
    # With a 6-sigma cutoff every skipped pair has N < e^-18: within 1e-6 everywhere.
    wide = GraspRegressor(Xk, c, index=index, cutoff_sigmas=6.0)(Xq)
    np.testing.assert_allclose(wide, dense, atol=1e-6)
    # The default 4-sigma cutoff skips pairs with N < e^-8 = 3.4e-4: nearly every query agrees
    # to 1e-6, and every query stays within the truncation bound (a query with a skipped
    # pair just below e^-8 can differ by ~1e-4).
    err = np.abs(GraspRegressor(Xk, c, index=index)(Xq) - dense)
    assert np.mean(err <= 1e-6) >= 0.99
    assert np.median(err) < 1e-12
    assert np.all(err <= truncation_bound(Xq, Xk) + 1e-12)


def test_truncation_error_within_its_bound_on_a_very_dense_set():
    # 3000 grasps in a 0.1 m cube: ~40x the paper's density, where truncation shows.
    Xk, c, Xq = object_data(3000, 300, 0.1, seed=4)
    dense = regress(Xq, Xk, c, method="dense")
    err = np.abs(regress(Xq, Xk, c) - dense)
    assert np.all(err <= truncation_bound(Xq, Xk) + 1e-12)
    assert err.max() > 1e-8  # the test data does exercise the truncation
    # A wider cutoff makes the truncated path as accurate as asked.
    wide = regress(Xq, Xk, c, cutoff_sigmas=6.0)
    np.testing.assert_allclose(wide, dense, atol=1e-6)


def test_indexes_agree_on_dense_and_sparse_sets():
    for n, side in ((3000, 0.1), (30000, 1.2)):
        Xk, c, Xq = object_data(n, 500, side, seed=5)
        a = GraspRegressor(Xk, c, index="grid")(Xq)
        b = GraspRegressor(Xk, c, index="kdtree")(Xq)
        np.testing.assert_allclose(a, b, atol=1e-12)
        reg = GraspRegressor(Xk, c, index="kdtree")
        i, k, v2 = reg.pairs(Xq)
        assert np.all(v2 <= 16.0 + 1e-9) and len(i) == len(k)


def test_regressor_accepts_grasp_sets_and_validates():
    Xk, c, Xq = object_data(100, 10, 0.1, seed=6)
    known = GraspSet(Xk, 0.05, c, "model")
    np.testing.assert_allclose(GraspRegressor(known)(GraspSet(Xq, 0.05)), regress(Xq, Xk, c))
    with pytest.raises(ValueError, match="method"):
        regress(Xq, Xk, c, method="exact")
    with pytest.raises(ValueError, match="index"):
        GraspRegressor(Xk, c, index="octree")
    with pytest.raises(ValueError, match="length"):
        GraspRegressor(Xk, c[:-1])
    with pytest.raises(ValueError, match="c_known"):
        GraspRegressor(Xk)
    with pytest.raises(ValueError, match="symmetry_axis"):
        GraspRegressor(Xk, c, symmetry_axis=[0, 0, 0])


def test_regressor_is_an_evaluator_for_robust():
    Xk, c, Xq = object_data(200, 20, 0.1, seed=7)
    reg = GraspRegressor(Xk, c)
    out = robust(reg)(Xq)
    assert out.shape == (20,) and np.all((out >= 0) & (out <= 1))


# -- rotationally symmetric models ----------------------------------------------------------
def rotation_about(axis, angles):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    T = np.tile(np.eye(4), (len(angles), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(angles, axis)).as_matrix()
    return T


def symmetric_data(axis, seed, n_known=40, n_query=40):
    """Known grasps around a symmetry axis through the origin (a can-like object)."""
    rng = np.random.default_rng(seed)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    rho = rng.uniform(0.0, 0.06, n_known)
    phi = rng.uniform(-np.pi, np.pi, n_known)
    h = rng.uniform(0.0, 0.12, n_known)
    Xk = np.tile(np.eye(4), (n_known, 1, 1))
    Xk[:, :3, 3] = (rho * np.cos(phi))[:, None] * e1 + (rho * np.sin(phi))[:, None] * e2 \
        + h[:, None] * axis
    Xk[:, :3, :3] = Rotation.random(n_known, random_state=rng).as_matrix()
    c = rng.uniform(0, 1, n_known)
    src = rng.integers(0, n_known, n_query)
    Xq = Xk[src].copy()
    Xq[:, :3, 3] += rng.normal(0, 0.01, (n_query, 3))
    Xq[:, :3, :3] = (Rotation.from_matrix(Xq[:, :3, :3])
                     * Rotation.from_rotvec(rng.normal(0, 0.4, (n_query, 3)))).as_matrix()
    Xq = rotation_about(axis, rng.uniform(-np.pi, np.pi, n_query)) @ Xq  # other azimuths
    return Xk, c, Xq


@pytest.mark.parametrize("axis", [(0, 0, 1), (0.3, -0.2, 1.0)])
def test_symmetric_regression_is_invariant_to_rotating_the_query(axis):
    Xk, c, Xq = symmetric_data(axis, seed=8)
    reg = GraspRegressor(Xk, c, symmetry_axis=axis)
    base = reg(Xq)
    assert base.max() > 0.1  # the queries do see the known grasps
    rng = np.random.default_rng(9)
    for _ in range(3):
        turned = rotation_about(axis, rng.uniform(-np.pi, np.pi, len(Xq))) @ Xq
        np.testing.assert_allclose(reg(turned), base, atol=1e-9)
        np.testing.assert_allclose(reg(turned, method="dense"), reg(Xq, method="dense"),
                                   atol=1e-9)
    # Without the symmetry the sparse known set does not cover the rotated queries.
    plain = regress(Xq, Xk, c)
    assert np.abs(plain - base).max() > 0.1


@pytest.mark.parametrize("axis", [(0, 0, 1), (0.3, -0.2, 1.0)])
def test_symmetric_regression_equals_dense_regression_on_a_rotated_copy(axis):
    Xk, c, Xq = symmetric_data(axis, seed=10)
    K = 2880  # copies 0.125 deg apart: at most 0.07 mm between neighbouring copies
    copies = (rotation_about(axis, np.arange(K) * 2 * np.pi / K)[:, None] @ Xk[None])
    reference = regress(Xq, copies.reshape(-1, 4, 4), np.tile(c, K), method="dense")
    reg = GraspRegressor(Xk, c, symmetry_axis=axis)
    np.testing.assert_allclose(reg(Xq, method="dense"), reference, atol=5e-5)
    np.testing.assert_allclose(reg(Xq), reference, atol=3e-4)  # plus the e^-8 truncation
    assert reference.max() > 0.1


def test_symmetric_regression_on_the_axis_and_far_away():
    # A single known grasp on the axis: L = c and the best rotated copy is the grasp itself.
    Xk = np.stack([pose((0, 0, 0.05), rotvec=(0, -np.pi / 2, 0))])  # approach along z
    c = np.array([0.7])
    out = regress(Xk, Xk, c, symmetry_axis=(0, 0, 1))
    np.testing.assert_allclose(out, [0.7], atol=1e-9)
    assert regress(pose((0.0, 0, 1.0)), Xk, c, symmetry_axis=(0, 0, 1))[0] == 0.0


# -- symmetric kernel: closed forms and quadrature against brute force --------------------------
def brute_force_pair_integrals(terms, kappa, panels=48, order=10):
    """Integral over the circle and max of log N for pair terms (k0, a, b, A2, B2, C2), by
    composite Gauss-Legendre on the arcs between the kinks (where the kernel is smooth)."""
    k0, a, b, A2, B2, C2 = (np.asarray(t)[:, None] for t in terms)
    g = kappa / 4
    rw = np.hypot(B2, C2)
    nu = np.arctan2(C2, B2)
    th = np.where(np.abs(A2) < rw, np.arccos(np.clip(-A2 / np.where(rw > 0, rw, 1), -1, 1)),
                  np.pi)  # no kink: one arc, the whole circle
    x, w = np.polynomial.legendre.leggauss(order)
    total = np.zeros(len(k0))
    for lo, hi in ((nu - th, nu + th), (nu + th, nu - th + 2 * np.pi)):
        edges = lo + (hi - lo) * np.linspace(0, 1, panels + 1)[None, :]
        mid, half = 0.5 * (edges[:, 1:] + edges[:, :-1]), 0.5 * (edges[:, 1:] - edges[:, :-1])
        d = (mid[:, :, None] + half[:, :, None] * x).reshape(len(k0), -1)
        ww = (half[:, :, None] * w).reshape(len(k0), -1)
        E = k0 + a * np.cos(d) + b * np.sin(d) + g * np.abs(A2 + B2 * np.cos(d) + C2 * np.sin(d))
        total += (np.exp(E) * ww).sum(1)
    grid = np.linspace(-np.pi, np.pi, 6001)[None, :]
    E = k0 + a * np.cos(grid) + b * np.sin(grid) + g * np.abs(A2 + B2 * np.cos(grid)
                                                              + C2 * np.sin(grid))
    return total, E.max(1), grid[0, 1] - grid[0, 0]


def symmetric_pair_terms(Xk, Xq, kappa, n_pairs, seed):
    """Pair terms of random (query, known) pairs whose best rotated copy has N >= e^-8."""
    from drake_grasp.core import symmetry as sym
    R = sym.axis_frame((0, 0, 1))
    Fk = sym.features(*sym.reduce_poses(Xk, R), 0.01)
    Fq = sym.features(*sym.reduce_poses(Xq, R), 0.01)
    rng = np.random.default_rng(seed)
    i = rng.integers(0, len(Xq), 20 * n_pairs)
    j = rng.integers(0, len(Xk), 20 * n_pairs)
    terms = sym.pair_terms(Fq[:, i], Fk[:, j], kappa)
    keep = np.flatnonzero(sym.log_sup(*terms, kappa) >= -8.0)[:n_pairs]
    return tuple(t[keep] for t in terms)


@pytest.mark.parametrize("kappa", [3.0, 10.0])
@pytest.mark.parametrize("model", ["can", "random", "wide"])
def test_symmetric_pair_integrals_match_brute_force_quadrature(model, kappa):
    from drake_grasp.core import bench, symmetry as sym
    if model == "can":
        Xk, _, Xq = bench.make_symmetric_data(539, 400, np.random.default_rng(21))
    else:
        Xk, _, Xq = symmetric_data((0, 0, 1), 22, n_known=300, n_query=300)
        if model == "wide":  # a 15 cm radius bowl-like model: sharp azimuthal kernels
            Xk[:, :2, 3] *= 2.5
            Xq[:, :2, 3] *= 2.5
    terms = symmetric_pair_terms(Xk, Xq, kappa, 800, seed=23)
    assert len(terms[0]) == 800
    integral, log_sup = sym.pair_integrals(*terms, kappa)
    ref, grid_max, step = brute_force_pair_integrals(terms, kappa)
    np.testing.assert_allclose(integral, ref, rtol=1e-7, atol=0)
    # The supremum is the closed form: never below the fine grid's maximum, and above it by at
    # most the grid's curvature error (|d^2 log N / d delta^2| <= R on each branch).
    g = kappa / 4
    R = np.hypot(np.abs(terms[1]) + g * np.abs(terms[4]), np.abs(terms[2]) + g * np.abs(terms[5]))
    assert np.all(log_sup >= grid_max - 1e-12)
    assert np.all(log_sup - grid_max <= 0.5 * R * (step / 2) ** 2 + 1e-12)


def test_symmetric_index_modes_agree():
    from drake_grasp.core import bench
    Xk, c, Xq = bench.make_symmetric_data(539, 300, np.random.default_rng(24))
    outs = [GraspRegressor(Xk, c, symmetry_axis=(0, 0, 1), index=ix)(Xq)
            for ix in ("auto", "grid", "kdtree")]
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-12)
    np.testing.assert_allclose(outs[2], outs[0], atol=1e-12)
    assert outs[0].max() > 0.3


@pytest.mark.parametrize("index", ["auto", "grid"])
def test_symmetric_tolerance_stays_within_its_bound(index):
    """tolerance=t: every value within t of the computed one (the brackets' midpoint is used only
    where they pin C to 2 t), most of the quadrature skipped; t=0 is the computed value itself."""
    from drake_grasp.core import bench, symmetry as sym
    Xk, c, Xq = bench.make_symmetric_data(539, 400, np.random.default_rng(31))
    reg = GraspRegressor(Xk, c, symmetry_axis=(0, 0, 1), index=index, reuse_known=False)
    exact = reg(Xq)
    np.testing.assert_array_equal(reg(Xq, tolerance=0.0), exact)
    integrated = []
    real = sym.PairIntegrals.add
    for t in (0.001, 0.005, 0.02):
        calls = []
        sym.PairIntegrals.add = lambda self, *a: calls.append(len(a[0])) or real(self, *a)
        try:
            approx = reg(Xq, tolerance=t)
        finally:
            sym.PairIntegrals.add = real
        diff = np.abs(approx - exact)
        assert diff.max() <= t + 1e-12
        assert diff.max() > 0.05 * t  # some values did take the midpoint
        integrated.append(sum(calls))
    assert integrated[0] >= integrated[1] >= integrated[2] and integrated[2] < 0.5 * integrated[0]
    assert exact.max() > 0.3


def test_symmetric_truncation_only_drops_pairs_below_the_cutoff():
    # Truncated = dense restricted to the pairs within the cutoff in the reduced embedding
    # (whose distance lower-bounds sqrt(-2 log sup N)): every dropped pair has N < e^-8 under
    # every rotation, and the difference is within (dropped integrals) / (kept integrals).
    from drake_grasp.core import bench, symmetry as sym
    Xk, c, Xq = bench.make_symmetric_data(539, 200, np.random.default_rng(25))
    reg = GraspRegressor(Xk, c, symmetry_axis=(0, 0, 1))
    trunc, dense = reg(Xq), reg(Xq, method="dense")
    R = sym.axis_frame((0, 0, 1))
    rk, rq = sym.reduce_poses(Xk, R), sym.reduce_poses(Xq, R)
    Fk, Fq = sym.features(*rk, 0.01), sym.features(*rq, 0.01)
    ek, eq = sym.index_embedding(*rk, 0.01, 10.0), sym.index_embedding(*rq, 0.01, 10.0)
    i, j = np.repeat(np.arange(len(Xq)), len(Xk)), np.tile(np.arange(len(Xk)), len(Xq))
    integral, log_sup = sym.pair_integrals(*sym.pair_terms(Fq[:, i], Fk[:, j], 10.0), 10.0)
    dropped = ((eq[i] - ek[j]) ** 2).sum(axis=1) > 16.0
    assert 0 < dropped.mean() < 1 and np.all(log_sup[dropped] < -8.0)
    bound = (np.bincount(i, np.where(dropped, integral, 0), len(Xq))
             / np.bincount(i, np.where(dropped, 0, integral), len(Xq)))
    err = np.abs(trunc - dense)
    assert np.all(err <= bound + 1e-12)
    assert err.max() > 0  # some pairs were dropped
    assert reg.last_pairs == len(Xq) * len(Xk)  # the dense call
    reg(Xq)
    assert reg.last_pairs == np.count_nonzero(~dropped)


# -- the optional max_neighbors cap ---------------------------------------------------------------
def test_capped_regression_is_exact_with_few_neighbours_and_bounded_otherwise():
    Xk, c, Xq = object_data(1000, 400, 0.2, seed=26)  # ~9 pairs per query
    exact = GraspRegressor(Xk, c)(Xq)
    out, bound = GraspRegressor(Xk, c, max_neighbors=64)(Xq, return_bound=True)
    np.testing.assert_array_equal(bound, 0.0)
    np.testing.assert_allclose(out, exact, atol=1e-14)
    # 20x the density: many queries have more than K known grasps within the cutoff.
    Xk, c, Xq = object_data(20000, 400, 0.2, seed=27)
    exact = GraspRegressor(Xk, c)(Xq)
    for K in (8, 32):
        reg = GraspRegressor(Xk, c, max_neighbors=K)
        out, bound = reg(Xq, return_bound=True)
        assert reg.last_pairs <= K * len(Xq)
        err = np.abs(out - exact)
        assert np.all(err <= bound + 1e-12)
        assert np.all(err[bound == 0] <= 1e-14)
        assert np.mean(bound > 0) > 0.5 and err.max() > 1e-6  # the cap does bite here
    assert regress(Xq, Xk, c, max_neighbors=32).shape == (400,)


def test_max_neighbors_validation_and_exact_paths_report_zero_bounds():
    Xk, c, Xq = object_data(100, 10, 0.1, seed=28)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="max_neighbors"):
            GraspRegressor(Xk, c, max_neighbors=bad)
    with pytest.raises(ValueError, match="max_neighbors"):
        GraspRegressor(Xk, c, symmetry_axis=(0, 0, 1), max_neighbors=8)
    for kw, method in ((dict(), "truncated"), (dict(), "dense"),
                       (dict(symmetry_axis=(0, 0, 1)), "truncated")):
        out, bound = GraspRegressor(Xk, c, **kw)(Xq, method=method, return_bound=True)
        assert out.shape == bound.shape == (10,) and not bound.any()


def test_fast_i0e_matches_scipy():
    from scipy.special import i0e
    from drake_grasp.core.symmetry import fast_i0e
    x = np.concatenate([np.linspace(0.0, 80.0, 400001), np.geomspace(1e-9, 1e6, 20001)])
    np.testing.assert_allclose(fast_i0e(x), i0e(x), rtol=1e-10, atol=0)
