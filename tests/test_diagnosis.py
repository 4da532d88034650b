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


def _plan(confidence, components=None, weights=(1.0,), names=("cluster",)):
    n = len(confidence)
    grasps = GraspSet(np.tile(np.eye(4), (n, 1, 1)), 0.06, confidence) if n else GraspSet.empty()
    comp = np.asarray(components, float) if components is not None else np.asarray(confidence, float)[:, None]
    return CollaborativePlan(grasps, tuple(names), np.asarray(weights, float), comp.reshape(n, len(weights)),
                             ClusterPlan.empty(""), n)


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
    # The detected model finds a grasp good (0.7) that the cluster, of similar weight, rejects (0.1).
    plan = _plan([0.4], components=[[0.1, 0.7]], weights=(0.45, 0.55), names=("cluster", "mug_tall"))
    d = diagnose(plan, _cluster())
    assert d.kind == NEEDS_VIEW and "mug_tall rates 1 grasp(s)" in d.reasons[0]
    # The same disagreement from a representation with almost no weight does not count.
    plan = _plan([0.4], components=[[0.1, 0.7]], weights=(0.95, 0.05), names=("cluster", "mug_tall"))
    assert diagnose(plan, _cluster()).kind == NO_GOOD_GRASP


def test_an_object_wider_than_the_gripper_has_no_good_grasp():
    d = diagnose(_plan([]), _cluster(extents=(0.15, 0.12, 0.2)))
    assert d.kind == NO_GOOD_GRASP and "wider than the gripper" in d.reasons[0]
    d = diagnose(_plan([0.2], components=[[0.2, 0.1]], weights=(0.5, 0.5), names=("cluster", "can_soup")),
                 _cluster())
    assert d.kind == NO_GOOD_GRASP and "agree" in d.reasons[0]


@pytest.mark.slow  # one look through the station (no execution: nothing fits the gripper)
def test_the_run_report_says_a_too_wide_object_has_no_good_grasp():
    from drake_grasp.scenario import ObjectPlacement, Scenario
    from drake_grasp.station import run_scenario

    report = run_scenario(Scenario(objects=[ObjectPlacement(model="box_large", x=0.66, y=-0.08, yaw=0.3)]))
    assert not report.success and not report.attempts
    (left,) = report.left
    assert left["diagnosis"]["kind"] == NO_GOOD_GRASP
    assert "wider than the gripper" in left["diagnosis"]["reasons"][0]
