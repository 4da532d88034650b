"""The third round of issue 13's speed-ups against the plain computations they replace.

Bit for bit on the development VM's OpenBLAS; the products in pieces are compared to 1e-12 relative,
since another CPU's BLAS kernels may round the last bit of a k-term dot product differently for
different row counts (the record test's tolerance covers that); the logic (outcomes, masks, orders,
arguments) is compared exactly.

* ``matmul_rows`` (products in pieces of rows) against the whole product, and ``row_pieces``' partition;
* the fixed-pose cluster score (compiled) against ``_score_candidates`` (the advance's compiled pass)
  at zero travel, with and without tolerated colliding points;
* the symmetric regression and its closed-form bound with the pieces against the same code with whole
  products;
* ``ModelEvaluator`` (its regressor and X_OW kept, ``checked=True`` skipping the pose check) against
  ``evaluate_on_model`` and the regressor called plainly; the checks still run when not told otherwise;
* the combiner passes ``checked=True`` only to evaluators that accept it, and its in-place term matrix
  gives the eager answer;
* ``representations`` (one database read per detection) against ``model_grasps`` and the loader.

The inputs are the recorded mug_tall and tumbler_water cases (symmetric models, thousands of pooled
grasps on a real cluster), where a wrong row, piece boundary or mask would show.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from drake_grasp.core import GraspRegressor, GraspSet, combine
from drake_grasp.core import _products
from drake_grasp.core._products import MIN_PIECE_ROWS, PIECE_ROWS, matmul_rows, row_pieces

sys.path.insert(0, str(Path(__file__).parent))
from test_collaborative_record import inputs  # noqa: E402  (the recorded planner inputs)


def plain_matmul(A, B):
    return A @ B


# ---------------------------------------------------------------------------------------------------
# Products in pieces of rows


@pytest.mark.parametrize("m", [1, 2, 4, 5, 16, 17, 24, 26, 33, 81, 257, 430])
def test_row_pieces_partition(m):
    pieces = row_pieces(7, 7 + m)
    assert pieces[0][0] == 7 and pieces[-1][1] == 7 + m
    assert all(b0 == a1 for (_, b0), (a1, _) in zip(pieces[:-1], pieces[1:]))  # consecutive
    lengths = [b - a for a, b in pieces]
    if len(pieces) > 1:
        assert min(lengths) >= MIN_PIECE_ROWS and max(lengths) <= PIECE_ROWS
    else:
        assert m < 2 * PIECE_ROWS + 1  # only short ranges stay whole


@pytest.mark.parametrize("k", [2, 3, 4, 6, 7])
def test_matmul_rows_equals_the_whole_product(k):
    """For contiguous and transposed right-hand sides, at row counts with and without pieces (bit for
    bit on the development VM's OpenBLAS; to rounding on any BLAS)."""
    rng = np.random.default_rng(k)
    for m in (5, 8, 17, 24, 26, 40, 81, 256, 431):
        for n in (150, 800, 2436):
            A = np.ascontiguousarray(rng.normal(0.0, 0.05, (m, k)))
            Bc = np.ascontiguousarray(rng.normal(0.0, 0.05, (k, n)))
            Bt = np.ascontiguousarray(rng.normal(0.0, 0.05, (n, k))).T
            for B in (Bc, Bt):
                np.testing.assert_allclose(matmul_rows(A, B), A @ B, rtol=1e-12, atol=1e-18)


# ---------------------------------------------------------------------------------------------------
# The cluster: fixed-pose score and the planner


@pytest.fixture(scope="module", params=["mug_tall", "tumbler_water"])
def case(request):
    from drake_grasp.planning import database as database_planner

    cluster, table, dets = inputs(request.param, "database")
    reps = database_planner.representations(dets)
    X = np.concatenate([r.proposals.X for r in reps])
    rng = np.random.default_rng(0)
    X = X[rng.choice(len(X), min(2500, len(X)), replace=False)]
    Xr = X.copy()
    Xr[:, :3, 3] += rng.normal(0.0, 0.01, (len(X), 3))  # off the models too
    return cluster, table, dets, reps, np.concatenate([X, Xr])


@pytest.mark.parametrize("max_colliding", [0, 3])
def test_fixed_scores_equal_score_candidates_at_zero_travel(case, max_colliding):
    """The dense fixed-pose score against the planner's own scoring at zero travel: every outcome and
    score. ``max_colliding_points=3`` takes the counting branch (and no collision sub-pass)."""
    import dataclasses as dc

    from drake_grasp.planning import cluster as cp

    cluster, table, _, _, X = case
    params = dc.replace(cp.ClusterPlannerParams(), max_colliding_points=max_colliding)
    centre, axes = cp._box_geometry(cluster, table)
    pts = np.asarray(cluster.points, float)
    R, p = X[:, :3, :3], X[:, :3, 3]
    rng = np.random.default_rng(2)
    for opening in (np.full(len(X), params.openings[0]), rng.uniform(0.02, 0.09, len(X))):
        out, score = cp._fixed_scores(pts, table, centre, axes, cluster.extents, R, p, opening, params)
        cand = cp._Candidates(R, p, np.zeros(len(X)), np.full(len(X), 3))
        ref = cp._score_candidates(pts, table, centre, axes, cluster.extents, cand, opening, params)
        np.testing.assert_array_equal(out, ref["outcome"])
        np.testing.assert_array_equal(score, ref["score"])  # the two passes' arithmetic is the same
        assert np.count_nonzero(out == cp.OK) > 100 and np.count_nonzero(out == cp.REJECT_COLLISION) > 100


# ---------------------------------------------------------------------------------------------------
# Regression: pieces, checked inputs, the evaluator's kept regressor


def test_symmetric_regression_and_bound_with_pieces_equal_whole_products(case, monkeypatch):
    from drake_grasp.core import regression
    from drake_grasp.planning import database as database_planner

    _, _, _, reps, X = case
    sym = [r for r in reps if database_planner.model_regressor(r.model).symmetric][:2]
    assert sym
    for rep in sym:
        reg = database_planner.model_regressor(rep.model)
        X_OG = np.linalg.inv(rep.X_WO) @ X
        fast = [reg._evaluate(X_OG, "truncated", t)[0] for t in (0.0, 0.005)] + [reg._sup_bound(X_OG)]
        with monkeypatch.context() as mp:
            mp.setattr(regression, "matmul_rows", plain_matmul)
            plain = [reg._evaluate(X_OG, "truncated", t)[0] for t in (0.0, 0.005)] + [reg._sup_bound(X_OG)]
        for a, b in zip(fast, plain):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
        assert np.count_nonzero(fast[0]) > 100


def test_regressor_checked_equals_validated(case):
    from drake_grasp.planning import database as database_planner

    _, _, _, reps, X = case
    for rep in reps[:3]:
        reg = database_planner.model_regressor(rep.model)
        X_OG = np.linalg.inv(rep.X_WO) @ X
        own = np.linalg.inv(rep.X_WO) @ rep.proposals.X[:300]  # known grasps: the reuse path
        for Q in (X_OG, own, np.concatenate([own, X_OG[:300]])):
            np.testing.assert_array_equal(reg(Q, checked=True), reg(Q))
            for tight in (False, True):
                np.testing.assert_array_equal(reg.upper_bound(Q, tight=tight, checked=True),
                                              reg.upper_bound(Q, tight=tight))
    bad = X_OG[:5].copy()
    bad[2, :3, :3] *= 1.01  # not a rotation: still refused unless the caller vouches for it
    with pytest.raises(ValueError, match="orthonormal"):
        reg(bad)
    with pytest.raises(ValueError, match="orthonormal"):
        reg.upper_bound(bad, tight=True)


def test_model_evaluator_keeps_its_regressor_and_equals_evaluate_on_model(case, monkeypatch):
    from drake_grasp.planning import database as database_planner

    _, _, _, reps, X = case
    calls = []
    real = database_planner.model_regressor

    def counting(name):
        calls.append(name)
        return real(name)

    monkeypatch.setattr(database_planner, "model_regressor", counting)
    for rep in reps[:3]:
        calls.clear()
        ev = database_planner.ModelEvaluator(rep.model, rep.X_WO)
        got = [ev(X), ev(X, checked=True), ev.upper_bound(X), ev.upper_bound(X, tight=True, checked=True),
               ev.max_confidence, ev.cost, ev.tight_bound]
        assert calls == [rep.model]  # looked up once, then kept
        want = database_planner.evaluate_on_model(X, rep.model, rep.X_WO, ev.tolerance)
        np.testing.assert_array_equal(got[0], want)
        np.testing.assert_array_equal(got[1], want)
        reg = real(rep.model)
        X_OG = database_planner._inverse(rep.X_WO) @ X
        np.testing.assert_array_equal(got[2], reg.upper_bound(X_OG))
        np.testing.assert_array_equal(got[3], reg.upper_bound(X_OG, tight=True))
    bad = X[:4].copy()
    bad[1, 3, :] = [0.0, 0.0, 0.1, 1.0]
    with pytest.raises(ValueError, match="bottom row"):
        database_planner.ModelEvaluator(reps[0].model, reps[0].X_WO)(bad)  # unchecked: still validated
    skew = np.eye(4)
    skew[0, 1] = 0.5  # an X_WO that is not rigid is refused on the checked path too
    with pytest.raises(ValueError, match="X_WO"):
        database_planner.ModelEvaluator(reps[0].model, skew)(X[:4], checked=True)


def test_representations_read_each_entry_once(case):
    from drake_grasp.planning import database as database_planner
    from drake_grasp.planning.grasp_database import load_model_grasps

    _, _, dets, reps, _ = case
    for rep in reps:
        own = database_planner.model_grasps(rep.model)
        np.testing.assert_array_equal(rep.quality, load_model_grasps(rep.model).quality)
        np.testing.assert_array_equal(rep.proposals.X, own.transform(rep.X_WO).X)
        np.testing.assert_array_equal(rep.proposals.confidence, own.confidence)


# ---------------------------------------------------------------------------------------------------
# The combiner


class _Recording:
    """A table-lookup evaluator (values by pose) with bounds; records the keyword arguments it got."""

    def __init__(self, X, values, accepts):
        self.keys = {row.tobytes(): i for i, row in enumerate(np.ascontiguousarray(X).reshape(len(X), 16))}
        self.values = values
        self.max_confidence = float(values.max()) + 0.01
        self.tight_bound = True
        if accepts:
            self.accepts_checked = True
        self.kwargs = []

    def _rows(self, X):
        return np.array([self.keys[r.tobytes()] for r in np.ascontiguousarray(X).reshape(len(X), 16)], int)

    def __call__(self, X, **kw):
        self.kwargs.append(kw)
        return self.values[self._rows(X)]

    def upper_bound(self, X, tight=False, **kw):
        self.kwargs.append(kw)
        v = self.values[self._rows(X)]
        return v + (0.01 if tight else 0.2) * (v > 0)


def test_combine_passes_checked_only_to_evaluators_that_accept_it():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    n = 900
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, 1.0, (n, 3))).as_matrix()
    X[:, :3, 3] = rng.uniform(0.0, 0.1, (n, 3))
    parts = [GraspSet(X[:300], 0.05, 0.5), GraspSet(X[300:600], 0.05, 0.5), GraspSet(X[600:], 0.05, 0.5)]
    vals = [np.where(rng.random(n) < 0.3, 0.0, rng.random(n)) for _ in range(3)]
    weights = [0.5, 0.3, 0.2]
    # 100 grasps (the list ends well above the threshold) and 1000 (it ends at the threshold, where
    # the bounds of grasps near 0.3 decide what is returned).
    for max_grasps in (100, 1000):
        results = {}
        for lazy in (True, False):
            evs = [_Recording(X, vals[0], True), _Recording(X, vals[1], False), _Recording(X, vals[2], True)]
            results[lazy] = combine(parts, evs, weights, lazy=lazy, skip_bound=0, return_components=True,
                                    max_grasps=max_grasps)
            assert all(kw == {"checked": True} for kw in evs[0].kwargs + evs[2].kwargs) and evs[0].kwargs
            assert all(kw == {} for kw in evs[1].kwargs) and evs[1].kwargs
        a, b = results[True], results[False]
        assert len(a.grasps) == 100 if max_grasps == 100 else a.grasps.confidence.min() < 0.35
        np.testing.assert_array_equal(a.grasps.X, b.grasps.X)
        np.testing.assert_array_equal(a.grasps.confidence, b.grasps.confidence)
        np.testing.assert_array_equal(a.components, b.components)


def test_collaborative_plan_lazy_equals_eager_on_a_recorded_case():
    """The whole plan through the in-place lazy bookkeeping against the eager path (exact Eq. 1)."""
    from drake_grasp.planning.collaborative import plan_collaborative

    cluster, table, dets = inputs("cup_paper", "database")
    for max_grasps in (100, 400):  # 400: down to the threshold
        lazy = plan_collaborative(cluster, table, dets, skip_bound=0, max_grasps=max_grasps)
        eager = plan_collaborative(cluster, table, dets, skip_bound=0, lazy=False, max_grasps=max_grasps)
        np.testing.assert_array_equal(lazy.grasps.X, eager.grasps.X)
        np.testing.assert_allclose(lazy.grasps.confidence, eager.grasps.confidence, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lazy.components, eager.components, rtol=0, atol=1e-12)
        assert len(lazy.grasps) >= 50
