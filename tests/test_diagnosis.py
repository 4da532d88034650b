"""Telling "needs another view" from "no good grasp" when nothing is trusted (issue 14 item 2, the decision)."""

import numpy as np
import pytest

from drake_grasp.core import GraspSet
from drake_grasp.perception.segmentation import Cluster
from drake_grasp.planning.collaborative import CollaborativePlan
from drake_grasp.planning.cluster import ClusterPlan
from drake_grasp.planning.diagnosis import CONFIDENT, NEEDS_VIEW, NO_GOOD_GRASP, diagnose, touches_image_border

K = {"fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}


def _cluster(extents=(0.07, 0.07, 0.1), n=800):
    points = np.random.default_rng(0).normal([0.6, 0.0, 0.77], 0.02, (n, 3))
    X_WB = np.eye(4)
    X_WB[:3, 3] = [0.6, 0.0, 0.72]
    return Cluster(points, points.mean(0), X_WB, np.asarray(extents, float))


def _plan(confidence, components=None, weights=(1.0,), names=("cluster",), best_own=()):
    n = len(confidence)
    grasps = GraspSet(np.tile(np.eye(4), (n, 1, 1)), 0.06, confidence) if n else GraspSet.empty()
    comp = np.asarray(components, float) if components is not None else np.asarray(confidence, float)[:, None]
    return CollaborativePlan(grasps, tuple(names), np.asarray(weights, float), comp.reshape(n, len(weights)),
                             ClusterPlan.empty(""), n, best_own=tuple(best_own))


def _own(confidence, rates):
    """A representation's best own grasp (at the origin, this confidence) and an evaluator rating any grasp
    ``rates``."""
    grasp = GraspSet(np.eye(4)[None], 0.06, confidence)
    return grasp, (lambda X: np.full(len(np.reshape(X, (-1, 4, 4))), rates))


def test_a_trusted_grasp_is_confident():
    assert diagnose(_plan([0.8, 0.4]), _cluster()).kind == CONFIDENT


def test_a_cluster_at_the_image_edge_needs_another_view():
    X_WC = np.eye(4)  # the camera at the origin looking along +z
    inside = np.array([[0.0, 0.0, 1.0], [0.1, 0.05, 1.0]])
    at_edge = np.vstack([inside, [[0.64, 0.0, 1.0]]])  # u = 500 * 0.64 + 319.5 = 639.5: the last column
    assert not touches_image_border(inside, X_WC, K) and touches_image_border(at_edge, X_WC, K)
    d = diagnose(_plan([0.3]), _cluster(), touches_border=True)
    assert d.kind == NEEDS_VIEW and "image border" in d.reasons[0]


def test_thin_clusters_and_disagreeing_representations_need_another_view():
    assert diagnose(_plan([0.3]), _cluster(n=60)).kind == NEEDS_VIEW
    # The combine returned nothing (consensus 0.6 * 0 + 0.4 * 0.7 = 0.28 < 0.3), but the detected model's
    # best own grasp (0.7) is one the cluster, with a comparable weight, rejects (0.0).
    plan = _plan([], weights=(0.6, 0.4), names=("cluster", "mug_tall"),
                 best_own=[_own(0.2, 0.0), _own(0.7, 0.7)])
    d = diagnose(plan, _cluster())
    assert d.kind == NEEDS_VIEW and "mug_tall rates its best grasp 0.70, cluster 0.00" in d.reasons[0]
    # The same disagreement from a representation with almost no weight does not count.
    plan = _plan([], weights=(0.95, 0.05), names=("cluster", "mug_tall"), best_own=[_own(0.2, 0.0), _own(0.7, 0.7)])
    assert diagnose(plan, _cluster()).kind == NO_GOOD_GRASP


def test_an_object_wider_than_the_gripper_has_no_good_grasp():
    d = diagnose(_plan([]), _cluster(extents=(0.15, 0.12, 0.2)))
    assert d.kind == NO_GOOD_GRASP and "wider than the gripper" in d.reasons[0]
    # Both rate everything low, their own best grasps included: they agree that nothing works.
    plan = _plan([], weights=(0.5, 0.5), names=("cluster", "can_soup"), best_own=[_own(0.25, 0.1), _own(0.4, 0.1)])
    d = diagnose(plan, _cluster())
    assert d.kind == NO_GOOD_GRASP and "the representations agree" in d.reasons[0]


@pytest.mark.slow  # one look through the station (no execution: nothing fits the gripper)
def test_the_run_report_says_a_too_wide_object_has_no_good_grasp():
    from drake_grasp.scenario import ObjectPlacement, Scenario
    from drake_grasp.station import run_scenario

    report = run_scenario(Scenario(objects=[ObjectPlacement(model="box_large", x=0.66, y=-0.08, yaw=0.3)]))
    assert not report.success and not report.attempts
    (left,) = report.left
    assert left["diagnosis"]["kind"] == NO_GOOD_GRASP
    assert "wider than the gripper" in left["diagnosis"]["reasons"][0]


def test_the_combiner_keeps_what_the_diagnosis_cross_examines():
    """combine_plans hands each representation's best own proposal and evaluator to the plan (no extra work)."""
    from drake_grasp.planning.collaborative import combine_plans
    from drake_grasp.planning.cluster import plan_cluster_grasps
    from drake_grasp.perception.segmentation import TablePlane, principal_box

    table = TablePlane(np.array([0.0, 0.0, 1.0]), -0.72, np.zeros((0, 2)), 0)
    rng = np.random.default_rng(5)
    theta = rng.uniform(-1.2, 1.2, 1500)  # the camera-facing half of a 6.7 cm can, 10 cm tall
    points = np.column_stack([0.62 - 0.0335 * np.cos(theta), -0.0335 * np.sin(theta), rng.uniform(0.725, 0.82, 1500)])
    X_WB, extents = principal_box(points, table.normal, table.offset)
    cluster = Cluster(points, points.mean(0), X_WB, extents)
    cluster_plan = plan_cluster_grasps(cluster, table)
    plan = combine_plans(cluster, table, cluster_plan)
    ((best, evaluator),) = plan.best_own
    assert len(best) == 1 and best.confidence[0] == cluster_plan.grasps.confidence.max()
    np.testing.assert_allclose(evaluator(best.X), best.confidence, atol=1e-9)
