"""The collaborative planner (Eq. 1, 5, 6 over the cluster and the detections) and the naive baseline."""

import dataclasses as dc

import numpy as np
import pytest

from drake_grasp.planning import database as database_planner
from drake_grasp.planning.cluster import cluster_evaluator
from drake_grasp.curves import CLUSTER_FALLBACK as FALLBACK_CALIBRATION
from drake_grasp.planning.collaborative import plan_collaborative, plan_naive
from drake_grasp.core import GraspSet
from drake_grasp.recognition.oracle import oracle_detection
from drake_grasp.scenario import ObjectPlacement, load_scenario
from drake_grasp.station import look

CAL = FALLBACK_CALIBRATION


@pytest.fixture(scope="module")
def mug():
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="mug_tall", x=0.66, y=-0.04, yaw=0.5)]
    obs, _, _ = look(scenario)
    seg = obs.segmentation
    X_WO = obs.true_poses[0].GetAsMatrix4()
    return seg.clusters[0], seg.table, X_WO, obs.points


def test_consensus_is_the_weighted_sum_of_the_representations(mug):
    cluster, table, X_WO, _ = mug
    right = oracle_detection("mug_tall", X_WO)
    wrong = dc.replace(oracle_detection("vase_cylinder", X_WO), probability=0.4)
    right = dc.replace(right, probability=0.6)
    plan = plan_collaborative(cluster, table, [right, wrong], cluster_calibration=CAL)
    assert plan.representations == ("cluster", "mug_tall", "vase_cylinder")
    np.testing.assert_allclose(plan.weights, [0.4, 0.36, 0.24])  # Eq. 5, 6 with P = (0.6, 0.4)
    assert len(plan.grasps) > 0 and plan.reason == ""
    c = plan.grasps.confidence
    assert np.all(np.diff(c) <= 0) and c.min() >= 0.3
    # Eq. 1, recomputed from the representations' own evaluators.
    X = plan.grasps.X
    evaluators = [cluster_evaluator(cluster, table, calibration=CAL)]
    evaluators += [r.evaluator for r in database_planner.representations([right, wrong])]
    own = np.stack([f(X) for f in evaluators], axis=1)
    np.testing.assert_allclose(plan.components, own, atol=1e-12)
    np.testing.assert_allclose(c, own @ plan.weights, atol=1e-12)
    assert set(plan.grasps.source) <= {"cluster", "mug_tall", "vase_cylinder"}


def test_without_detections_the_cluster_decides(mug):
    cluster, table, _, _ = mug
    plan = plan_collaborative(cluster, table, [], cluster_calibration=CAL)
    assert plan.representations == ("cluster",) and np.allclose(plan.weights, [1.0])
    assert len(plan.grasps) > 0 and set(plan.grasps.source) == {"cluster"}
    np.testing.assert_allclose(plan.grasps.confidence,
                               cluster_evaluator(cluster, table, calibration=CAL)(plan.grasps.X), atol=1e-12)


def test_nothing_above_the_threshold_is_an_empty_set_with_the_reason(mug):
    cluster, table, _, _ = mug
    plan = plan_collaborative(cluster, table, [], cluster_calibration=CAL, min_confidence=1.01)
    assert len(plan.grasps) == 0 and isinstance(plan.grasps, GraspSet)
    assert "reached the confidence threshold" in plan.reason


def test_naive_planner_trusts_the_top_detection(mug):
    _, _, X_WO, _ = mug
    wrong = dc.replace(oracle_detection("bottle_wine", X_WO), probability=0.7)
    right = dc.replace(oracle_detection("mug_tall", X_WO), probability=0.6)
    naive = plan_naive([wrong, right])
    stored = database_planner.model_grasps("bottle_wine")
    assert len(naive) == int((stored.confidence > 0.9).sum()) > 0
    assert set(naive.source) == {"bottle_wine"} and np.all(naive.confidence > 0.9)
    assert np.all(np.diff(naive.confidence) <= 0)
    assert len(plan_naive([])) == 0


def test_planner_systems_read_each_others_ports(mug):
    """Segmenter -> ClusterGraspPlanner + DatabaseGraspPlanner -> CollaborativeGraspPlanner: the combiner uses
    the cluster planner's plan and the detections' representations from their ports (the same objects, not
    recomputed), and equals the plain function."""
    from pydrake.common.value import AbstractValue
    from pydrake.perception import BaseField, Fields, PointCloud
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantValueSource

    from drake_grasp.perception.segmentation import PointCloudSegmenter, SegmentationResult
    from drake_grasp.planning.systems import ClusterGraspPlanner, CollaborativeGraspPlanner, DatabaseGraspPlanner
    from drake_grasp.recognition.recognizer import RecognitionResult, SceneDetections

    cluster, table, X_WO, points = mug
    detection = dc.replace(oracle_detection("mug_tall", X_WO), probability=0.7)
    cloud = PointCloud(len(points), Fields(BaseField.kXYZs))
    cloud.mutable_xyzs()[:] = points.T

    def build(with_detections):
        builder = DiagramBuilder()
        segmenter = builder.AddSystem(PointCloudSegmenter())
        clusters = builder.AddSystem(ClusterGraspPlanner(calibration=CAL))
        combiner = builder.AddSystem(CollaborativeGraspPlanner(cluster_calibration=CAL))
        builder.Connect(segmenter.segmentation_output_port, clusters.segmentation_input_port)
        builder.Connect(segmenter.segmentation_output_port, combiner.segmentation_input_port)
        builder.Connect(clusters.plan_output_port, combiner.cluster_plan_input_port)
        database = None
        if with_detections:
            scene = SceneDetections((RecognitionResult((detection,), 0),))
            source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(scene)))
            database = builder.AddSystem(DatabaseGraspPlanner())
            builder.Connect(source.get_output_port(), database.detections_input_port)
            builder.Connect(database.representations_output_port, combiner.representations_input_port)
        builder.ExportInput(segmenter.point_cloud_input_port, "point_cloud")
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        diagram.GetInputPort("point_cloud").FixValue(context, cloud)

        def out(system, port):
            return system.GetOutputPort(port).Eval(system.GetMyContextFromRoot(context))

        reps = out(database, "representations") if database is not None else None
        return out(combiner, "plan"), out(combiner, "grasps"), out(clusters, "plan"), reps

    plan, grasps, cluster_plan, reps = build(True)
    (collab,) = plan.per_object
    assert collab.representations == ("cluster", "mug_tall") and len(grasps) == len(collab.grasps) > 0
    np.testing.assert_allclose(collab.weights, [0.3, 0.7])
    assert collab.cluster_plan is cluster_plan.per_object[0]  # read from the port, not planned again
    assert collab.cluster_plan.grasps is cluster_plan.per_object[0].grasps
    assert reps[0][0].model == "mug_tall" and len(reps[0][0].proposals) > 0
    assert np.all(grasps.object_id == 0) and np.all(np.diff(grasps.confidence) <= 0)
    direct = plan_collaborative(cluster, table, [detection], cluster_calibration=CAL)
    np.testing.assert_allclose(direct.grasps.confidence, collab.grasps.confidence, atol=1e-12)
    alone, _, _, _ = build(False)
    assert alone.per_object[0].representations == ("cluster",) and np.allclose(alone.per_object[0].weights, [1.0])


def test_an_empty_segmentation_is_an_empty_plan_with_the_reason():
    from pydrake.systems.framework import DiagramBuilder

    from drake_grasp.perception.segmentation import SegmentationResult
    from drake_grasp.planning.systems import ClusterGraspPlanner, CollaborativeGraspPlanner

    builder = DiagramBuilder()
    clusters = builder.AddSystem(ClusterGraspPlanner(calibration=CAL))
    combiner = builder.AddSystem(CollaborativeGraspPlanner(cluster_calibration=CAL))
    builder.Connect(clusters.plan_output_port, combiner.cluster_plan_input_port)
    builder.ExportInput(clusters.segmentation_input_port, "a")
    builder.ExportInput(combiner.segmentation_input_port, "b")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    empty = SegmentationResult(None, [], "empty cloud")
    diagram.GetInputPort("a").FixValue(context, empty)
    diagram.GetInputPort("b").FixValue(context, empty)
    plan = combiner.plan_output_port.Eval(combiner.GetMyContextFromRoot(context))
    assert len(plan.grasps) == 0 and "empty cloud" in plan.reason


@pytest.mark.slow  # one PR2 execution in physics
def test_station_grasps_the_object_in_the_novel_condition():
    from drake_grasp.station import run_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="can_soup", x=0.65, y=0.0, yaw=0.0)]
    report = run_scenario(scenario, planner="collaborative", condition="novel")
    (attempt,) = report.attempts
    assert "can_soup" not in [d["model"] for d in attempt.detections]
    assert report.success, report.reason
    assert attempt.grasp["confidence"] >= 0.3


def test_naive_planner_reports_a_top_model_without_confident_grasps():
    from drake_grasp.station import plan_scenario

    # The oracle detection of a model whose stored grasps all stay below 0.9: the naive planner has
    # nothing to offer, and says so; the collaborative one still plans.
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="mug_tall", x=0.66, y=-0.04, yaw=0.5)]
    stored = database_planner.model_grasps("mug_tall")
    assert stored.confidence.max() <= 0.9
    naive, plan = plan_scenario(scenario, condition="oracle", planner="naive")
    assert len(plan.grasps) == 0 and naive.n_grasps == 0 and "above 0.9" in naive.objects[0]["reason"]
    collaborative, plan = plan_scenario(scenario, condition="oracle")
    assert len(plan.grasps) > 0 and plan.per_object[0].representations == ("cluster", "mug_tall")
