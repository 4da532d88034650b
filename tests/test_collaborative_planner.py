"""The collaborative planner (Eq. 1, 5, 6 over the cluster and the detections) and the naive baseline."""

import dataclasses as dc

import numpy as np
import pytest

from drake_grasp.planning import database as database_planner
from drake_grasp.planning.cluster import cluster_evaluator
from drake_grasp.curves import CLUSTER_FALLBACK as FALLBACK_CALIBRATION
from drake_grasp.planning.collaborative import plan_collaborative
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


def _naive_plan(detections, **options):
    """The station's NaiveGraspPlanner system on the representations of one object's detections."""
    from drake_grasp.planning.systems import NaiveGraspPlanner

    system = NaiveGraspPlanner(**options)
    context = system.CreateDefaultContext()
    system.representations_input_port.FixValue(context, (tuple(database_planner.representations(detections)),))
    return system.plan_output_port.Eval(context)


def test_naive_planner_trusts_the_top_detection(mug):
    from drake_grasp.curves import GraspCalibration, load_grasp_calibration
    from drake_grasp.planning.grasp_database import load_model_grasps

    _, _, X_WO, _ = mug
    wrong = dc.replace(oracle_detection("bottle_wine", X_WO), probability=0.7)
    right = dc.replace(oracle_detection("mug_tall", X_WO), probability=0.6)
    stored = load_model_grasps("bottle_wine")  # X_OG, the nominal quality, the Eq. 4 confidence
    # The paper's definition: the top detection's grasps whose success probability from their own quality
    # (the Fig. 5 curve, no perturbation) exceeds 0.9, with that probability as the confidence, best first.
    for calibration in (load_grasp_calibration(), GraspCalibration(0.97, 0.01, 0.005, "graded, for the test")):
        p = calibration.probability(stored.quality)
        expected = np.flatnonzero(p > 0.9)
        expected = expected[np.argsort(-p[expected], kind="stable")]
        plan = _naive_plan([wrong, right], calibration=calibration)
        naive = plan.grasps
        assert len(naive) == len(expected) > 0 and plan.reason == ""
        assert set(naive.source) == {"bottle_wine"} and np.all(naive.object_id == 0)
        np.testing.assert_allclose(naive.X, X_WO @ stored.X_OG[expected], atol=1e-12)  # exactly those grasps
        np.testing.assert_array_equal(naive.confidence, p[expected])  # their probability, nothing else
        assert np.all(naive.confidence > 0.9) and np.all(np.diff(naive.confidence) <= 0)
    # Not the stored Eq. 4 confidences: those select another set (the old, wrong definition).
    assert len(naive) != int((stored.confidence > 0.9).sum())
    # The committed curve (the pr2 world's Fig. 5) stays above 0.95 for every q > 0: every positive-quality
    # grasp passes.
    assert load_grasp_calibration().probability(np.array([1e-12]))[0] > 0.9
    assert len(_naive_plan([wrong, right]).grasps) == int((stored.quality > 0).sum())
    assert len(_naive_plan([]).grasps) == 0


def test_naive_grasp_counts_are_what_the_naive_planner_returns(mug):
    """Table I's per-model report counts exactly the grasps the naive planner returns for that top detection."""
    from drake_grasp.curves import GraspCalibration
    from drake_grasp.experiments.reality import naive_grasp_counts

    _, _, X_WO, _ = mug
    graded = GraspCalibration(0.97, 0.01, 0.005, "graded, for the test")
    counts = naive_grasp_counts(["bottle_wine", "mug_tall"], calibration=graded)
    for name, count in counts.items():
        plan = _naive_plan([oracle_detection(name, X_WO)], calibration=graded)
        assert count["naive"] == len(plan.grasps) > 0
        assert count["max_probability"] == pytest.approx(float(plan.grasps.confidence[0]), abs=1e-4)
    low = naive_grasp_counts(["bottle_wine"], calibration=GraspCalibration(0.85, 0.01, 0.005, "ceiling below 0.9"))
    assert low["bottle_wine"]["naive"] == 0 and low["bottle_wine"]["grasps"] == counts["bottle_wine"]["grasps"]


def test_planner_systems_read_each_others_ports(mug):
    """Segmenter -> ClusterGraspPlanner + DatabaseGraspPlanner -> CollaborativeGraspPlanner: the combiner uses
    the cluster planner's plan and the detections' representations from their ports (the same objects, not
    recomputed), and equals the plain function."""
    from pydrake.common.value import AbstractValue
    from pydrake.perception import BaseField, Fields, PointCloud
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantValueSource

    from drake_grasp.perception.segmentation import PointCloudSegmenter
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
    from drake_grasp.curves import GraspCalibration, load_grasp_calibration
    from drake_grasp.planning.grasp_database import load_model_grasps
    from drake_grasp.station import plan_scenario

    # Through the station, the oracle detection of mug_tall: its grasps above 0.9 of the quality curve
    # (none of its stored Eq. 4 confidences reaches 0.9, which left the old definition with nothing).
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="mug_tall", x=0.66, y=-0.04, yaw=0.5)]
    stored = load_model_grasps("mug_tall")
    assert stored.confidence.max() <= 0.9
    p = load_grasp_calibration().probability(stored.quality)
    naive, plan = plan_scenario(scenario, condition="oracle", planner="naive")
    assert len(plan.grasps) == naive.n_grasps == int((p > 0.9).sum()) > 0
    # A world whose curve never reaches 0.9: the top model has no confident grasp, and the planner says so.
    X_WO = plan.per_object[0][0].X_WO
    low = _naive_plan([oracle_detection("mug_tall", X_WO)], calibration=GraspCalibration(0.85, 0.0, 0.01, "test"))
    assert len(plan.grasps) > 0 and len(low.grasps) == 0
    assert "above 0.9" in low.reasons[0] and "mug_tall" in low.reasons[0] and "above 0.9" in low.reason
    # A model without database grasps at all (too wide for the gripper) as the top detection.
    scenario.objects = [ObjectPlacement(model="box_large", x=0.66, y=-0.04, yaw=0.5)]
    naive, plan = plan_scenario(scenario, condition="oracle", planner="naive")
    assert len(plan.grasps) == 0 and naive.n_grasps == 0 and "above 0.9" in naive.objects[0]["reason"]
    scenario.objects = [ObjectPlacement(model="mug_tall", x=0.66, y=-0.04, yaw=0.5)]
    collaborative, plan = plan_scenario(scenario, condition="oracle")
    assert len(plan.grasps) > 0 and plan.per_object[0].representations == ("cluster", "mug_tall")
