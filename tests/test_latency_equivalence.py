"""The speed-ups of issue 13 give the same answers as the paths they replace.

* the lazy combine (bounds, certified greedy merge) returns what the eager one returns;
* the compiled greedy merge equals a brute-force greedy merge (numpy);
* the cluster evaluator's fixed-pose score equals ``score_on_cluster``;
* the regressor's reuse of its known grasps' values, its closed-form shortcut for symmetric models and
  its tight bound agree with the direct computation (the bound from above);
* ``skip_bound`` lowers the consensus by at most its value, and the planner's regression tolerance on
  symmetric models moves each detection's value by at most its value;
* the latency benchmark's stage breakdown reproduces ``plan_collaborative`` and summarises rows.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drake_grasp.core import GraspRegressor, GraspSet, combine, merge_near_duplicates
from drake_grasp.core.combiner import pair_overlap

sys.path.insert(0, str(Path(__file__).parent))
from test_collaborative_record import inputs  # noqa: E402  (the recorded planner inputs)


def random_poses(rng, n, side=0.05, spread=0.4):
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, spread, (n, 3))).as_matrix()
    X[:, :3, 3] = rng.uniform(0.0, side, (n, 3))
    return X


def brute_merge(grasps, d=0.01, angle=np.deg2rad(15), max_grasps=None):
    """The greedy merge, literally: walk by decreasing confidence, keep unless close to a kept one."""
    order = np.argsort(-grasps.confidence, kind="stable")
    s_min = np.cos(0.5 * min(angle, np.pi)) ** 2
    kept = []
    for g in order:
        if max_grasps is not None and len(kept) == max_grasps:
            break
        if kept:
            close = np.linalg.norm(grasps.positions[kept] - grasps.positions[g], axis=1) <= d
            R = grasps.rotations
            ov = pair_overlap(R[kept], np.repeat(R[g:g + 1], len(kept), axis=0)) >= s_min - 1e-12
            if np.any(close & ov):
                continue
        kept.append(int(g))
    return np.array(kept, dtype=np.intp)


@pytest.mark.parametrize("seed", range(12))
def test_merge_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 900))
    X = random_poses(rng, n, side=rng.choice([0.02, 0.05, 0.2]), spread=rng.choice([0.2, 1.0, 3.0]))
    conf = rng.choice(np.linspace(0, 1, 7), n) if seed % 3 == 0 else rng.random(n)  # ties too
    g = GraspSet(X, 0.05, conf)
    for limit in (None, 100, 5):
        assert np.array_equal(merge_near_duplicates(g, max_grasps=limit), brute_merge(g, max_grasps=limit))


class TableEvaluator:
    """A representation with known values on a fixed pool: looked up by row, with bounds."""

    def __init__(self, X, values, slack, rng, tight=True, honest=True):
        self.keys = {row.tobytes(): i for i, row in enumerate(np.ascontiguousarray(X).reshape(len(X), 16))}
        self.values = values
        self.loose = values + slack * rng.random(len(values))  # cheap bound
        self.tight = values + 0.2 * slack * rng.random(len(values))
        if not honest:
            self.loose = values * 0.5  # a wrong bound
            self.tight = values * 0.5
        self.max_confidence = float(self.loose.max(initial=0.0)) + 0.05
        self.tight_bound = tight
        self.calls = 0

    def _rows(self, X):
        return np.array([self.keys[row.tobytes()] for row in np.ascontiguousarray(X).reshape(len(X), 16)],
                        dtype=np.intp)

    def __call__(self, X):
        self.calls += len(X)
        return self.values[self._rows(X)]

    def upper_bound(self, X, tight=False):
        rows = self._rows(X)
        return (self.tight if tight else self.loose)[rows]


def synthetic_problem(seed, n_reps=4, honest=True):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(50, 500, n_reps)
    sets = [GraspSet(random_poses(rng, int(k), side=0.06), 0.05, 0.0, f"r{r}") for r, k in enumerate(sizes)]
    pool = GraspSet.concatenate(sets)
    weights = rng.dirichlet(np.ones(n_reps))
    evaluators = []
    for r in range(n_reps):
        v = np.clip(rng.beta(2, 2, len(pool)) + rng.choice([0.0, 0.0, -1.0], len(pool)), 0.0, 1.0)
        if seed % 4 == 0:
            v = np.round(v, 1)  # ties
        evaluators.append(TableEvaluator(pool.X, v, 0.3, rng, tight=bool(r % 2), honest=honest or r > 0))
    return sets, evaluators, weights


@pytest.mark.parametrize("seed", range(16))
def test_lazy_combine_equals_eager(seed):
    sets, evaluators, weights = synthetic_problem(seed)
    kw = dict(return_components=True, skip_bound=0.0, max_grasps=[100, 20, 1000][seed % 3])
    eager = combine(sets, evaluators, weights, lazy=False, **kw)
    lazy = combine(sets, evaluators, weights, lazy=True, **kw)
    assert len(lazy.grasps) == len(eager.grasps)
    np.testing.assert_array_equal(lazy.grasps.X, eager.grasps.X)
    np.testing.assert_allclose(lazy.grasps.confidence, eager.grasps.confidence, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lazy.components, eager.components, rtol=0, atol=1e-12)


def test_lazy_combine_evaluates_less_and_survives_a_wrong_bound():
    sets, evaluators, weights = synthetic_problem(3)
    combine(sets, evaluators, weights, skip_bound=0.0)
    assert sum(e.calls for e in evaluators) < sum(len(s) for s in sets) * len(sets)
    sets, evaluators, weights = synthetic_problem(5, honest=False)  # representation 0 lies
    eager = combine(sets, evaluators, weights, lazy=False, skip_bound=0.0)
    lazy = combine(sets, evaluators, weights, lazy=True, skip_bound=0.0)  # detects it, evaluates eagerly
    np.testing.assert_array_equal(lazy.X, eager.X)


def test_skip_bound_lowers_the_consensus_by_at_most_its_value():
    sets, evaluators, weights = synthetic_problem(7, n_reps=5)
    weights = np.array([0.6, 0.397, 0.002, 0.0008, 0.0002])
    exact = combine(sets, evaluators, weights, skip_bound=0.0, return_components=True, max_grasps=10**6,
                    min_confidence=0.0, merge_distance=0.0, merge_angle=0.0)
    approx = combine(sets, evaluators, weights, skip_bound=0.005, return_components=True, max_grasps=10**6,
                     min_confidence=0.0, merge_distance=0.0, merge_angle=0.0)
    assert approx.evaluated.tolist() == [True, True, False, False, False]
    assert approx.pooled[:4].tolist() == [True, True, True, False]  # weight 0.0008 < min_weight 0.001
    assert np.all(np.isnan(approx.components[:, 2]))
    keyed = {x.tobytes(): c for x, c in zip(exact.grasps.X, exact.grasps.confidence)}
    diff = np.array([keyed[x.tobytes()] - c for x, c in zip(approx.grasps.X, approx.grasps.confidence)])
    bound = sum(w * e.max_confidence for w, e in zip(weights[2:4], evaluators[2:4]))
    assert np.all(diff >= -1e-12) and diff.max() <= bound + 1e-12 and bound <= 0.005


@pytest.fixture(scope="module")
def mug():
    """The recorded mug_tall database case: its cluster, table and detections."""
    return inputs("mug_tall", "database")


def pooled_grasps(dets, k=2000, seed=0):
    from drake_grasp.planning import database as database_planner

    reps = database_planner.representations(dets)
    X = np.concatenate([r.proposals.X for r in reps])
    rng = np.random.default_rng(seed)
    return reps, X[rng.choice(len(X), min(k, len(X)), replace=False)]


def test_fixed_pose_cluster_score_equals_score_on_cluster(mug):
    from drake_grasp.curves import CLUSTER_FALLBACK
    from drake_grasp.planning import cluster as cp

    cluster, table, dets = mug
    _, X = pooled_grasps(dets)
    rng = np.random.default_rng(1)
    Xr = X.copy()
    Xr[:, :3, 3] += rng.normal(0.0, 0.01, (len(X), 3))  # off the models too
    X = np.concatenate([X, Xr])
    for widths in (None, 0.07, rng.uniform(0.0, 0.09, len(X))):
        want = cp.score_on_cluster(X, cluster, table, widths=widths, calibration=CLUSTER_FALLBACK).confidence
        got = cp.evaluate_on_cluster(X, cluster, table, widths=widths, calibration=CLUSTER_FALLBACK)
        # Bit for bit: both are compiled passes with the same coordinate arithmetic (the fixed-pose one
        # and the advance one at zero travel).
        np.testing.assert_array_equal(got, want)
        assert np.count_nonzero(want) > 50
    ev = cp.cluster_evaluator(cluster, table, calibration=CLUSTER_FALLBACK)
    np.testing.assert_array_equal(ev(X[:300]), cp.score_on_cluster(X[:300], cluster, table,
                                                                    calibration=CLUSTER_FALLBACK).confidence)
    assert np.all(ev.upper_bound(X[:300]) >= ev(X[:300])) and np.all(ev.upper_bound(X[:300], tight=True) == ev(X[:300]))


def test_regressor_reuse_shortcut_and_bound(mug):
    from drake_grasp.planning import database as database_planner

    _, _, dets = mug
    reps, X = pooled_grasps(dets, k=1500)
    for rep in reps[:4]:
        reg = database_planner.model_regressor(rep.model)
        X_OG = np.linalg.inv(rep.X_WO) @ X
        direct = GraspRegressor(reg.X_known, reg.c_known, symmetry_axis=reg.symmetry_axis,
                                reuse_known=False).build_index()
        # Known grasps moved to the world and back take the cached values.
        own = np.linalg.inv(rep.X_WO) @ rep.proposals.X[:200]
        np.testing.assert_allclose(reg(own), direct(own), rtol=0, atol=1e-9)
        values = direct(X_OG)
        np.testing.assert_allclose(reg(X_OG), values, rtol=0, atol=1e-9)
        bound = reg.upper_bound(X_OG, tight=True)
        assert np.all(bound >= values - 1e-12)
        if reg.symmetric:
            # The closed-form shortcut against integrating every pair.
            reg.build_index()
            saved = reg._sym_c_nonneg
            try:
                reg._sym_c_nonneg = False  # the shortcut off: every query integrated
                integrated, _ = reg._evaluate(X_OG, "truncated")
            finally:
                reg._sym_c_nonneg = saved
            shortcut, _ = reg._evaluate(X_OG, "truncated")
            # (to rounding: the shortcut's compiled pass forms each pair's coefficients in its own
            # order, the integrated path through BLAS products)
            np.testing.assert_allclose(shortcut, integrated, rtol=1e-12, atol=1e-15)
            assert np.median(bound - values) < 0.01  # tight: the second term of Eq. 3


def test_detection_evaluators_stay_within_the_regression_tolerance(mug):
    """The planner's ModelEvaluators (REGRESSION_TOLERANCE on symmetric models) against exact ones
    (tolerance 0) on the recorded mug_tall pool, moved off the models too: each value within the
    tolerance, hence the consensus within it times the detections' total weight (<= 1)."""
    from drake_grasp.core import representation_weights
    from drake_grasp.planning import database as database_planner

    _, _, dets = mug
    reps, X = pooled_grasps(dets, k=1500, seed=2)
    Xr = X.copy()
    Xr[:, :3, 3] += np.random.default_rng(3).normal(0.0, 0.005, (len(X), 3))
    X = np.concatenate([X, Xr])
    tol = database_planner.REGRESSION_TOLERANCE
    _, w = representation_weights([r.probability for r in reps])
    diffs = []
    for rep in reps:
        assert rep.evaluator.tolerance == tol
        exact = database_planner.ModelEvaluator(rep.model, rep.X_WO, tolerance=0.0)(X)
        diffs.append(rep.evaluator(X) - exact)
    diffs = np.array(diffs)
    assert np.abs(diffs).max() <= tol + 1e-12 and np.abs(diffs).max() > 0.1 * tol  # used, and bounded
    assert np.abs(w @ diffs).max() <= tol * w.sum() + 1e-12


def test_benchmark_stages_reproduce_the_plan_and_summaries(mug):
    from drake_grasp.experiments import latency
    from drake_grasp.planning.collaborative import plan_collaborative

    cluster, table, dets = mug
    stages = latency.plan_stages(cluster, table, dets)
    plan = plan_collaborative(cluster, table, dets)
    assert latency._same_grasps(stages["grasps"], plan.grasps)
    assert stages["eval/total"] == pytest.approx(stages["eval/cluster"] + stages["eval/detections"])
    rows = []
    for i, cond in enumerate(["database", "novel"] * 3):
        rows.append({"object": f"o{i}", "condition": cond, "load1": 0.5, "render": 0.05, "segment": 0.08,
                     "recognize": 0.04, "plan": 0.02 * (i + 1), "total": 0.14 + 0.02 * i, "weights": [0.4, 0.6],
                     "n_pool": 500, "explicit_plan_s": 30.0, "explicit_ratio": 30.0 / (0.02 * (i + 1)),
                     "same_grasps": True})
    summary = latency.summarize(rows)
    assert summary["database"]["plan"]["max"] == pytest.approx(0.10)
    assert summary["all"]["explicit_ratio"]["n"] == 6
    assert set(summary["targets"]) >= {"database: plan median <= 50 ms (wall)", "novel: plan max <= 150 ms (wall)"}
