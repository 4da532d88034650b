"""Representation weights (Eq. 5, 6), consensus ranking (Eq. 1) and the naive baseline."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from drake_grasp.core import (
    CombinedGrasps,
    GraspSet,
    combine,
    in_model_frame,
    merge_near_duplicates,
    naive_select,
    representation_weights,
)


def pose(p=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)):
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X[:3, 3] = p
    return X


# -- Eq. 5 and 6 ----------------------------------------------------------------------------
def test_representation_weights_by_hand():
    # P = (0.2, 0.6): max 0.6 -> cluster 0.4; detections 0.2/0.8*0.6 = 0.15, 0.6/0.8*0.6 = 0.45.
    wc, wd = representation_weights([0.2, 0.6])
    assert wc == pytest.approx(0.4)
    np.testing.assert_allclose(wd, [0.15, 0.45])
    assert wc + wd.sum() == pytest.approx(1.0)


def test_representation_weights_edge_cases():
    wc, wd = representation_weights([])
    assert wc == 1.0 and wd.shape == (0,)
    wc, wd = representation_weights([0.0, 0.0])
    assert wc == 1.0 and wd.tolist() == [0.0, 0.0]
    wc, wd = representation_weights([1.0])
    assert wc == 0.0 and wd.tolist() == [1.0]
    for bad in ([1.2], [-0.1, 0.5], [np.nan], [[0.5]]):
        with pytest.raises(ValueError):
            representation_weights(bad)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_nan=False), max_size=8))
def test_representation_weights_sum_to_one(p):
    wc, wd = representation_weights(p)
    assert wc + wd.sum() == pytest.approx(1.0, abs=1e-12)
    assert 0.0 <= wc <= 1.0 and np.all(wd >= 0)


# -- Eq. 1 with post-processing --------------------------------------------------------------
def table_evaluator(values):
    """Confidence looked up by the grasp's x position (grasps are 10 cm apart on x)."""
    def evaluate(X):
        keys = np.round(X[:, 0, 3], 4)
        return np.array([values[k] for k in keys])
    return evaluate


def worked_example():
    # Grasps on a line: A (x=0) and B (x=0.1) from the cluster, C (x=0.2), D (x=0.3) and
    # E (x=0.205, 5 mm from C, same orientation) from the detection. F (x=0.5) comes from a
    # detection with negligible weight.
    xs = dict(A=0.0, B=0.1, C=0.2, D=0.3, E=0.205, F=0.5)
    cluster = dict(A=0.9, B=0.2, C=0.5, D=0.1, E=0.45, F=0.0)
    model = dict(A=0.3, B=0.9, C=0.8, D=0.4, E=0.85, F=1.0)
    sets = [["A", "B"], ["C", "D", "E"], ["F"]]
    names = ["cluster", "model", "unlikely_model"]
    proposals = [GraspSet(np.stack([pose((xs[g], 0, 0)) for g in gs]), 0.05, 0.0, name)
                 for gs, name in zip(sets, names)]

    def unlikely(X):
        raise AssertionError("a representation below min_weight must not be evaluated")

    evaluators = [table_evaluator({xs[g]: v for g, v in cluster.items()}),
                  table_evaluator({xs[g]: v for g, v in model.items()}), unlikely]
    return proposals, evaluators, [0.4, 0.6, 0.0005], xs


def test_combiner_ranking_worked_by_hand():
    proposals, evaluators, weights, xs = worked_example()
    out = combine(proposals, evaluators, weights)
    # Eq. 1 with weights 0.4 (cluster) and 0.6 (model); F is not pooled (0.0005 <= 0.001):
    #   A: 0.4*0.9  + 0.6*0.3  = 0.54
    #   B: 0.4*0.2  + 0.6*0.9  = 0.62
    #   C: 0.4*0.5  + 0.6*0.8  = 0.68
    #   D: 0.4*0.1  + 0.6*0.4  = 0.28  -> below 0.3, dropped
    #   E: 0.4*0.45 + 0.6*0.85 = 0.69
    # Greedy merge in decreasing confidence: E kept; C is 5 mm and 0 deg from E -> merged.
    # Result: E (0.69), B (0.62), A (0.54).
    np.testing.assert_allclose(out.positions[:, 0], [xs["E"], xs["B"], xs["A"]])
    np.testing.assert_allclose(out.confidence, [0.69, 0.62, 0.54], atol=1e-12)
    assert out.source.tolist() == ["model", "cluster", "cluster"]
    assert len(combine(proposals, evaluators, weights, max_grasps=2)) == 2
    # With min_confidence 0.65 only E (0.69) and C (0.68) qualify, and C merges into E.
    assert combine(proposals, evaluators, weights, min_confidence=0.65).positions[:, 0].tolist() \
        == [xs["E"]]
    # Without merging, C comes back between E and B.
    unmerged = combine(proposals, evaluators, weights, merge_distance=0.0)
    np.testing.assert_allclose(unmerged.confidence, [0.69, 0.68, 0.62, 0.54], atol=1e-12)


def test_combiner_components():
    proposals, evaluators, weights, xs = worked_example()
    res = combine(proposals, evaluators, weights, return_components=True)
    assert isinstance(res, CombinedGrasps)
    assert res.components.shape == (3, 3)
    np.testing.assert_allclose(res.components[:, :2], [[0.45, 0.85], [0.2, 0.9], [0.9, 0.3]])
    assert np.all(np.isnan(res.components[:, 2]))  # skipped representation
    assert res.evaluated.tolist() == [True, True, False]
    np.testing.assert_allclose(res.components[:, :2] @ res.weights[:2], res.grasps.confidence)


def test_combiner_evaluates_everything_with_min_weight_zero():
    proposals, evaluators, weights, xs = worked_example()
    evaluators[2] = table_evaluator({x: 1.0 for x in xs.values()})
    res = combine(proposals, evaluators, weights, min_weight=0.0, return_components=True)
    assert res.evaluated.tolist() == [True, True, True]
    # F is pooled now: 0.4 * 0 + 0.6 * 1 + 0.0005 * 1 = 0.6005
    assert xs["F"] in res.grasps.positions[:, 0].tolist()
    assert res.grasps.confidence[res.grasps.positions[:, 0] == xs["F"]][0] == pytest.approx(0.6005)


def test_combiner_empty_and_invalid_inputs():
    proposals, evaluators, weights, _ = worked_example()
    empty = combine([GraspSet.empty()], [lambda X: np.zeros(len(X))], [1.0])
    assert isinstance(empty, GraspSet) and len(empty) == 0
    res = combine([GraspSet.empty()], [lambda X: np.zeros(len(X))], [1.0],
                  return_components=True)
    assert res.components.shape == (0, 1)
    with pytest.raises(ValueError):
        combine(proposals, evaluators[:2], weights)
    with pytest.raises(ValueError):
        combine(proposals, evaluators, [0.4, 0.6])
    with pytest.raises(ValueError, match="shape"):
        combine(proposals[:1], [lambda X: np.zeros(1)], [1.0])
    with pytest.raises(ValueError, match="non-finite"):
        combine(proposals[:1], [lambda X: np.full(len(X), np.nan)], [1.0])


def test_merge_respects_distance_angle_and_half_turn():
    X = np.stack([
        pose((0, 0, 0)),
        pose((0.005, 0, 0), rotvec=(np.pi, 0, 0)),  # half turn: duplicate of 0
        pose((0.0, 0.005, 0), rotvec=(0, 0, np.deg2rad(20))),  # 20 deg: kept
        pose((0.015, 0, 0)),  # 1.5 cm from 0, 1 cm from 1 (dropped) -> kept
        pose((0.0, 0, 0.008), rotvec=(0, np.deg2rad(14), 0)),  # 14 deg, 8 mm: duplicate of 0
    ])
    g = GraspSet(X, 0.05, [0.9, 0.8, 0.7, 0.6, 0.5])
    assert merge_near_duplicates(g).tolist() == [0, 2, 3]
    assert merge_near_duplicates(g, max_grasps=2).tolist() == [0, 2]
    # With a zero angle only identical orientations merge, and the half turn is one of them.
    assert merge_near_duplicates(g, merge_angle=0.0).tolist() == [0, 2, 3, 4]
    assert merge_near_duplicates(g, merge_distance=0.0).tolist() == [0, 1, 2, 3, 4]


def test_naive_select():
    X = np.stack([pose((0.1 * i, 0, 0)) for i in range(5)])
    g = GraspSet(X, 0.05, [0.95, 0.5, 0.9, 0.99, 0.91], "model")
    out = naive_select(g)
    np.testing.assert_allclose(out.confidence, [0.99, 0.95, 0.91])  # 0.9 does not exceed 0.9
    assert len(naive_select(g, threshold=0.995)) == 0
    assert len(naive_select(GraspSet.empty())) == 0


def test_in_model_frame():
    X_WO = pose((1.0, 2.0, 0.5), rotvec=(0, 0, 0.7))
    X_OG = np.stack([pose((0.05, 0, 0.1)), pose((0, 0.03, 0.02), rotvec=(0.1, 0.2, 0.3))])
    seen = []
    f = in_model_frame(lambda X: (seen.append(X), np.ones(len(X)))[1], X_WO)
    f(X_WO @ X_OG)
    np.testing.assert_allclose(seen[0], X_OG, atol=1e-12)


def test_merge_refuses_negative_distances_and_angles():
    g = GraspSet(np.stack([pose((0, 0, 0)), pose((0.005, 0, 0))]), 0.05, [0.9, 0.8])
    with pytest.raises(ValueError, match="merge_distance"):
        merge_near_duplicates(g, merge_distance=-0.01)
    with pytest.raises(ValueError, match="merge_angle"):
        merge_near_duplicates(g, merge_angle=-0.1)
