"""The database-driven planner: stored grasps, proposals, regression and explicit evaluation, the system."""

import numpy as np
import pytest

from drake_grasp.planning import database as dp
from drake_grasp.planning import grasp_database as gdb
from drake_grasp.core import GraspSet
from drake_grasp.experiments import database_bench
from drake_grasp.recognition.oracle import oracle_detection

#: A rotationally symmetric and a non-symmetric test model.
SYMMETRIC, ASYMMETRIC = "can_soup", "box_tea"


def built(name):
    status = gdb.database_status([name])[0]
    if not status["grasps"]:
        pytest.skip(f"{name} is not in the grasp database (drake-grasp db build)")
    return status


def pose(x=0.64, y=-0.05, yaw=0.4, z=0.72):
    X = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    X[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    X[:3, 3] = [x, y, z]
    return X


@pytest.mark.parametrize("name", [SYMMETRIC, ASYMMETRIC, "mug_classic", "wine_glass_white"])
def test_built_model_has_at_least_300_grasps(name):
    status = built(name)
    assert status["up_to_date"], status
    assert status["positive"] >= 300
    grasps = dp.model_grasps(name)
    assert len(grasps) == status["grasps"]
    stored = gdb.load_model_grasps(name)
    assert np.all(np.diff(stored.robust_quality) <= 0)  # ordered by robust quality (stable under relabelling)
    assert 0 <= grasps.confidence.min() and grasps.confidence.max() <= 1


def test_stored_confidences_match_the_explicit_evaluator():
    built(SYMMETRIC)
    g = gdb.load_model_grasps(SYMMETRIC)
    X_WO = pose()
    sel = np.arange(0, len(g), max(1, len(g) // 40))
    world = GraspSet(X_WO @ g.X_OG[sel], g.width[sel])
    explicit = dp.evaluate_explicit(world, SYMMETRIC, X_WO)
    # The same metric at another pose of the object (float32 storage, ray casting in float32).
    assert np.mean(np.abs(explicit - g.confidence[sel])) < 0.02


def test_proposals_are_the_stored_grasps_in_the_world():
    built(ASYMMETRIC)
    X_WO = pose()
    props = dp.proposals(ASYMMETRIC, X_WO)
    stored = dp.model_grasps(ASYMMETRIC)
    np.testing.assert_allclose(props.X, X_WO @ stored.X, atol=1e-12)
    np.testing.assert_array_equal(props.confidence, stored.confidence)
    assert set(props.source) == {ASYMMETRIC}
    # Regression is frame-independent: the world proposals score like the model-frame grasps.
    np.testing.assert_allclose(dp.evaluate_on_model(props[:50], ASYMMETRIC, X_WO),
                               dp.evaluate_on_model(stored[:50], ASYMMETRIC, np.eye(4)), atol=1e-9)


def test_symmetric_regression_ignores_rotation_about_the_axis():
    built(SYMMETRIC)
    g = dp.model_grasps(SYMMETRIC)[:40]
    a = dp.evaluate_on_model(g, SYMMETRIC, np.eye(4))
    b = dp.evaluate_on_model(g, SYMMETRIC, pose(0, 0, 1.3, 0))  # model turned: queries fixed in W
    np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("name", [SYMMETRIC, ASYMMETRIC])
def test_regression_agrees_with_explicit_evaluation_on_held_out_grasps(name):
    built(name)
    report = database_bench.compare_regression_explicit([name], holdout=0.2, jitter=40, seed=0)
    held = report["models"][name]["heldout"]
    assert held["n"] >= 50
    # Kernel regression at the paper's 1 cm / 26 degree bandwidth smooths a metric with sharp collision
    # boundaries: it must rank like the explicit metric and beat a constant, not match it exactly.
    assert held["spearman"] > 0.5, held
    assert held["mae"] < 0.8 * held["baseline_mae"], held
    jittered = report["models"][name]["jittered"]
    assert jittered["spearman"] > 0.4, jittered
    assert jittered["mae"] < jittered["baseline_mae"], jittered


def test_far_away_grasps_get_zero():
    built(ASYMMETRIC)
    g = dp.model_grasps(ASYMMETRIC)[:5]
    X = g.X.copy()
    X[:, :3, 3] += [0.5, 0.0, 0.0]
    assert np.all(dp.evaluate_on_model(X, ASYMMETRIC, np.eye(4)) == 0)
    assert np.all(dp.evaluate_explicit(X, ASYMMETRIC, np.eye(4), g.width) == 0)


def test_oracle_detection_and_plan():
    built(SYMMETRIC)
    X_WO = pose()
    det = oracle_detection(SYMMETRIC, X_WO)
    assert det.model == SYMMETRIC and det.probability == 1.0 and det.yaw == 0.0
    grasps = dp.plan_database([det], max_grasps=50)
    assert 0 < len(grasps) <= 50
    assert np.all(np.diff(grasps.confidence) <= 1e-9)
    # The proposals are the stored grasps moved by X_WO (near-duplicates merged).
    stored_world = dp.proposals(SYMMETRIC, X_WO)
    assert np.isin(grasps.confidence, stored_world.confidence).all()


def test_leaf_system_outputs_proposals_and_representations_per_object():
    built(SYMMETRIC)
    built(ASYMMETRIC)
    from drake_grasp.planning.systems import DatabaseGraspPlanner
    from drake_grasp.recognition.recognizer import RecognitionResult, SceneDetections

    system = DatabaseGraspPlanner()
    context = system.CreateDefaultContext()
    # Two objects: the first seen as the can (and, less likely, the box), the second as the box.
    first = (oracle_detection(SYMMETRIC, pose()), oracle_detection(ASYMMETRIC, pose()))
    second = (oracle_detection(ASYMMETRIC, pose(y=0.1)),)
    scene = SceneDetections((RecognitionResult(first, 0, ""), RecognitionResult(second, 1, "")))
    system.GetInputPort("detections").FixValue(context, scene)
    grasps = system.GetOutputPort("grasps").Eval(context)
    assert isinstance(grasps, GraspSet) and np.all(np.diff(grasps.confidence) <= 0)
    # The database planner proposes each object's top detection only.
    assert set(grasps.source[grasps.object_id == 0]) == {SYMMETRIC}
    assert set(grasps.source[grasps.object_id == 1]) == {ASYMMETRIC}
    assert set(grasps.object_id) == {0, 1}
    reps = system.GetOutputPort("representations").Eval(context)
    assert [[r.model for r in object_reps] for object_reps in reps] == [[SYMMETRIC, ASYMMETRIC], [ASYMMETRIC]]
    scores = reps[0][0].evaluator(reps[0][0].proposals.X[:10])
    assert scores.shape == (10,) and np.all((0 <= scores) & (scores <= 1))
    assert len(reps[0][0].proposals) == len(dp.model_grasps(SYMMETRIC))
    # Nothing connected: no grasps, with the reason.
    unconnected = DatabaseGraspPlanner()
    plan = unconnected.GetOutputPort("plan").Eval(unconnected.CreateDefaultContext())
    assert len(plan.grasps) == 0 and plan.reason


def test_plan_with_the_oracle_through_the_station():
    built(SYMMETRIC)
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import plan_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=SYMMETRIC, x=0.64, y=-0.05, yaw=0.4)]
    report, plan = plan_scenario(scenario, planner="database", condition="oracle", max_grasps=5)
    assert report.objects[0]["detections"][0] == {"model": SYMMETRIC, "probability": 1.0, "score_mm": 0.0}
    assert report.n_grasps > 0 and len(report.grasps) == 5 and set(plan.grasps.source) == {SYMMETRIC}


def test_an_object_without_grasps_is_reported_not_executed():
    # box_large is wider than the gripper's opening in every direction: nothing to execute.
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import run_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="box_large", x=0.64, y=-0.05, yaw=0.4)]
    report = run_scenario(scenario, planner="database", condition="oracle")
    assert not report.success and report.attempts == [] and report.stopped == "no feasible grasp"
    assert report.left == [{"object": "box_large", "reason": "the top detection (box_large) has no grasps"}]
    assert report.plan["n_grasps"] == 0
