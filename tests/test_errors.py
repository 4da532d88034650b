"""The error model (issue 15): reproducible draws, and each error applied in the station as derived.

* draws: the same seed draws the same errors, bit for bit; magnitudes scale a fixed direction; each error
  has its own stream; the statistics are the model's;
* the camera calibration error moves the perceived cluster by exactly the rigid motion it implies;
* arm encoder offsets: the robot measures q - offset and the arm goes to the commanded q + offset, so the
  executed gripper pose is the forward kinematics of the true configuration, not of the planned one;
* friction and mass are the drawn ones in the plant;
* all-zero errors are the exact world; the same seed gives the same run (slow: full executions).
"""

from __future__ import annotations

import dataclasses as dc
import json
import math

import numpy as np
import pytest

from drake_grasp import errors as E
from drake_grasp.errors import DrawnErrors, draw_errors
from drake_grasp.scenario import ErrorModel, ObjectPlacement, load_scenario, validate_scenario

PR2 = E.preset("pr2")


def _scenario(model="can_soup", x=0.65, y=-0.05, yaw=0.4, seed=0, errors=None):
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=model, x=x, y=y, yaw=yaw)]
    scenario.seed = seed
    if errors is not None:
        scenario.errors = errors
    return scenario


def _same(a: DrawnErrors, b: DrawnErrors) -> bool:
    return (np.array_equal(a.camera_translation, b.camera_translation)
            and np.array_equal(a.camera_rotation, b.camera_rotation)
            and np.array_equal(a.joint_offsets, b.joint_offsets) and a.friction == b.friction
            and a.mass_scale == b.mass_scale)


# ---------------------------------------------------------------------------------------------------
# Draws (no Drake)


def test_the_same_seed_draws_the_same_errors():
    a, b = draw_errors(PR2, 7, 3), draw_errors(E.preset("pr2"), 7, 3)
    assert _same(a, b) and not a.is_zero
    assert a.to_dict() == b.to_dict()
    assert not _same(a, draw_errors(PR2, 8, 3))  # another trial
    assert not _same(a, draw_errors(dc.replace(PR2, seed=1), 7, 3))  # the model's own salt
    assert len(a.friction) == len(a.mass_scale) == 3 and len(set(a.friction)) == 3
    # Magnitudes scale one direction: the same trial at twice the calibration error is twice as far off.
    twice = draw_errors(E.scaled(PR2, 2.0), 7, 3)
    np.testing.assert_allclose(twice.camera_translation, 2 * a.camera_translation, rtol=1e-15)
    np.testing.assert_allclose(twice.camera_rotation, 2 * a.camera_rotation, rtol=1e-15)
    np.testing.assert_allclose(twice.joint_offsets, 2 * a.joint_offsets, rtol=1e-15)
    assert twice.friction == a.friction and twice.mass_scale == a.mass_scale
    # Each error has its own stream: enabling one changes no other's draw.
    camera_only = draw_errors(ErrorModel(camera_translation_sd=PR2.camera_translation_sd,
                                         camera_rotation_sd=PR2.camera_rotation_sd), 7, 3)
    np.testing.assert_array_equal(camera_only.camera_translation, a.camera_translation)
    np.testing.assert_array_equal(camera_only.camera_rotation, a.camera_rotation)
    assert not camera_only.has_joint_offsets and not camera_only.has_object_variation
    # The default model draws nothing, whatever the seeds.
    for seed in (0, 5):
        zero = draw_errors(ErrorModel(seed=seed), 123, 2)
        assert zero.is_zero and zero.friction == () and zero.mass_scale == ()
        np.testing.assert_array_equal(zero.X_CC, np.eye(4))


def test_draws_follow_the_model():
    model = ErrorModel(camera_translation_sd=0.005, camera_rotation_sd=0.01, joint_offset_sd=0.002,
                       friction_range=[0.3, 0.9], mass_scale_range=[0.75, 1.5])
    draws = [draw_errors(model, seed, 2) for seed in range(2000)]
    t = np.array([d.camera_translation for d in draws])
    r = np.array([d.camera_rotation for d in draws])
    q = np.array([d.joint_offsets for d in draws])
    np.testing.assert_allclose(t.std(axis=0), 0.005, rtol=0.06)
    np.testing.assert_allclose(r.std(axis=0), 0.01, rtol=0.06)
    np.testing.assert_allclose(q.std(axis=0), 0.002, rtol=0.06)
    assert np.abs(t.mean(axis=0)).max() < 0.0004
    f = np.array([d.friction for d in draws])
    m = np.array([d.mass_scale for d in draws])
    assert f.min() >= 0.3 and f.max() < 0.9 and abs(f.mean() - 0.6) < 0.01
    assert m.min() >= 0.75 and m.max() < 1.5 and abs(m.mean() - 1.125) < 0.015
    # The sensor's pose error is the rigid motion of the drawn vectors.
    d = draws[0]
    X = d.X_CC
    np.testing.assert_allclose(X[:3, :3].T @ X[:3, :3], np.eye(3), atol=1e-14)
    np.testing.assert_allclose(X[:3, 3], d.camera_translation)
    from pydrake.common.eigen_geometry import AngleAxis
    from pydrake.math import RotationMatrix

    angle = np.linalg.norm(d.camera_rotation)
    drake_R = RotationMatrix(AngleAxis(angle, d.camera_rotation / angle)).matrix()
    np.testing.assert_allclose(X[:3, :3], drake_R, atol=1e-14)


def test_the_error_model_is_part_of_the_scenario(tmp_path):
    from drake_grasp.scenario import save_scenario

    scenario = load_scenario(data="""
objects: [{model: can_soup}]
errors: {camera_translation_sd: 0.005, joint_offset_sd: 0.001, friction_range: [0.3, 0.9], seed: 4}
""")
    e = scenario.errors
    assert (e.camera_translation_sd, e.camera_rotation_sd, e.joint_offset_sd) == (0.005, 0.0, 0.001)
    assert e.friction_range == [0.3, 0.9] and e.mass_scale_range == [] and e.seed == 4
    path = tmp_path / "s.yaml"
    save_scenario(scenario, path)
    assert load_scenario(path) == scenario
    assert load_scenario().errors == ErrorModel() == E.PRESETS["exact"]
    assert PR2.camera_translation_sd == 0.003 and PR2.camera_rotation_sd == pytest.approx(math.radians(0.25))
    with pytest.raises(ValueError, match="unknown error preset"):
        E.preset("perfect")
    for bad, message in [("{camera_translation_sd: -0.001}", "non-negative"),
                         ("{joint_offset_sd: .nan}", "non-negative"),
                         ("{camera_rotation_sd: 0.5}", "broken"),
                         ("{friction_range: [0.5]}", r"\[low, high\]"),
                         ("{friction_range: [0.9, 0.3]}", "low <= high"),
                         ("{friction_range: [0.3, 2.5]}", "< 2.0"),
                         ("{mass_scale_range: [0, 1]}", "0 < low"),
                         ("{seed: -1}", "non-negative")]:
        with pytest.raises(ValueError, match=message):
            load_scenario(data=f"errors: {bad}")


def test_friction_is_drakes_combination_with_the_pads():
    from pydrake.multibody.plant import CalcContactFrictionFromSurfaceProperties, CoulombFriction

    for effective, pad in [(0.3, 1.0), (0.57, 1.0), (0.9, 1.0), (0.5, 0.6)]:
        mu = E.object_friction_for(effective, pad)
        combined = CalcContactFrictionFromSurfaceProperties(CoulombFriction(mu, mu), CoulombFriction(pad, pad))
        assert combined.dynamic_friction() == pytest.approx(effective, rel=1e-12)
        assert E.combined_friction(mu, pad) == pytest.approx(effective, rel=1e-12)
    with pytest.raises(ValueError):
        E.object_friction_for(2.0, 1.0)


def test_drawn_friction_and_mass_are_the_plants():
    """Two objects (one a user mesh) with drawn friction and mass: the plant's bodies and contact
    properties are the drawn ones; without variation the objects are world.add_objects' own."""
    from pydrake.multibody.plant import AddMultibodyPlant, CalcContactFrictionFromSurfaceProperties, \
        MultibodyPlantConfig
    from pydrake.systems.framework import DiagramBuilder

    from drake_grasp.execution import robot
    from drake_grasp.objects.models import get_model

    scenario = _scenario()
    scenario.objects.append(ObjectPlacement(model="bottle_water", x=0.7, y=0.1, yaw=-0.3))
    drawn = DrawnErrors(friction=(0.35, 0.85), mass_scale=(1.4, 0.8))

    def build(drawn):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.001), builder)
        robot.add_pr2(plant, scenario.torso_height)
        objects = E.add_objects(plant, scene_graph, scenario, drawn)
        plant.Finalize()
        return plant, scene_graph, objects

    plant, scene_graph, objects = build(drawn)
    nominal, _, _ = build(DrawnErrors())
    inspector = scene_graph.model_inspector()
    pad = next(inspector.GetProximityProperties(g).GetProperty("material", "coulomb_friction")
               for g in plant.GetCollisionGeometriesForBody(plant.GetBodyByName(robot.FINGER_BODIES[0]))
               if "pad" in inspector.GetName(g))
    assert [o.name for o in objects] == ["can_soup", "bottle_water"]
    for k, o in enumerate(objects):
        body = plant.GetBodyByName(o.body_name, o.instance)
        model = get_model(o.name)
        assert body.default_mass() == pytest.approx(model.mass * drawn.mass_scale[k], rel=1e-9)
        nominal_body = nominal.GetBodyByName(o.body_name, nominal.GetModelInstanceByName(o.name))
        assert nominal_body.default_mass() == pytest.approx(model.mass, rel=1e-9)
        np.testing.assert_allclose(body.default_rotational_inertia().CopyToFullMatrix3(),
                                   nominal_body.default_rotational_inertia().CopyToFullMatrix3() * drawn.mass_scale[k],
                                   rtol=1e-9)
        np.testing.assert_allclose(body.default_spatial_inertia().get_com(),
                                   nominal_body.default_spatial_inertia().get_com(), atol=1e-12)
        (gid,) = plant.GetCollisionGeometriesForBody(body)
        props = inspector.GetProximityProperties(gid)
        own = props.GetProperty("material", "coulomb_friction")
        assert own.static_friction() >= own.dynamic_friction()
        against_pad = CalcContactFrictionFromSurfaceProperties(own, pad)
        assert against_pad.dynamic_friction() == pytest.approx(drawn.friction[k], rel=1e-9)
        assert props.HasGroup("hydroelastic")  # still rigid hydroelastic
        assert plant.GetDefaultFloatingBaseBodyPose(body).translation()[0] == pytest.approx(scenario.objects[k].x)


# ---------------------------------------------------------------------------------------------------
# In the station


def _look(scenario, drawn):
    from drake_grasp.station import build_station, observe

    station = build_station(scenario, planner="cluster", errors=drawn)
    _, context = observe(station)
    return station, context, station.segmentation(context)


@pytest.mark.parametrize("drawn", [
    DrawnErrors(camera_translation=[0.01, 0.0, 0.0]),
    DrawnErrors(camera_rotation=[0.0, math.radians(0.5), 0.0]),
], ids=["1cm-along-camera-x", "half-degree-pan"])
def test_a_camera_offset_moves_the_perceived_cluster(drawn):
    """The sensor renders from X_WC X_CC, the cloud is expressed with X_WC: a point p is perceived at
    X_WC X_CC^-1 X_WC^-1 p. For a pure translation t that is p - R_WC t: 1 cm along the camera's x (image
    right, the world's -y) moves the cluster 1 cm along the world's +y."""
    scenario = _scenario()
    exact_station, _, exact = _look(scenario, DrawnErrors())
    station, _, moved = _look(scenario, drawn)
    assert exact.ok and moved.ok and len(exact.clusters) == len(moved.clusters) == 1
    from drake_grasp.scenario import camera_pose

    # The believed pose is the same in both stations.

    X_WC = camera_pose(scenario)
    np.testing.assert_allclose(exact_station.camera.X_PC.GetAsMatrix4(), station.camera.X_PC.GetAsMatrix4())
    M = X_WC @ np.linalg.inv(drawn.X_CC) @ np.linalg.inv(X_WC)  # how the world appears to move
    c0 = exact.clusters[0].centroid
    expected = M[:3, :3] @ c0 + M[:3, 3] - c0
    shift = moved.clusters[0].centroid - c0
    assert np.linalg.norm(expected) > 0.007  # a real move
    np.testing.assert_allclose(shift, expected, atol=0.002)
    if not np.any(drawn.camera_rotation):
        np.testing.assert_allclose(expected, [0.0, 0.01, 0.0], atol=1e-6)  # the derivation above
        assert moved.table.height == pytest.approx(exact.table.height, abs=0.001)


def test_joint_offsets_are_between_the_plant_and_the_robot():
    """The IK filter and the executive read q - offset; the plant's PD set points are the executive's plus
    the offset; holding still, the arm stays where it is (no jump at the start)."""
    from pydrake.systems.analysis import Simulator

    from drake_grasp.execution import robot
    from drake_grasp.station import build_station

    offsets = np.array([0.01, -0.02, 0.015, 0.005, -0.01, 0.02, -0.005])
    station = build_station(_scenario(), planner="cluster", errors=DrawnErrors(joint_offsets=offsets))
    simulator = Simulator(station.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(0.2)  # before the look: the executive holds
    context = simulator.get_context()
    plant, pr2 = station.plant, station.pr2
    plant_context = plant.GetMyContextFromRoot(context)
    q_true = pr2.arm_configuration(plant_context)
    np.testing.assert_allclose(q_true, robot.HOME_Q_ARM, atol=1e-4)
    measured = station.ik_filter.arm_position_input_port.Eval(station.ik_filter.GetMyContextFromRoot(context))
    np.testing.assert_allclose(measured, q_true - offsets, atol=1e-12)
    ex_context = station.executive.GetMyContextFromRoot(context)
    x = station.executive.robot_state_input_port.Eval(ex_context)
    np.testing.assert_allclose(x[pr2.arm_position_indices() - pr2.arm_position_indices().min()], q_true - offsets,
                               atol=1e-12)
    commanded = station.executive.desired_state_output_port.Eval(ex_context)
    into_plant = plant.get_desired_state_input_port(pr2.instance).Eval(plant_context)
    order = pr2.actuator_order()
    for row, name in enumerate(order):
        d = offsets[robot.ARM_JOINTS.index(name)] if name in robot.ARM_JOINTS else 0.0
        assert into_plant[row] == pytest.approx(commanded[row] + d, abs=1e-12)
        assert into_plant[len(order) + row] == commanded[len(order) + row]  # velocities unchanged
    assert station.errors.has_joint_offsets and "arm_encoder_offsets" in station.graphviz()


def test_a_joint_offset_moves_the_executed_gripper_pose():
    """A side grasp on a soup can, executed with a shoulder-lift offset: when the approach ends, the true
    gripper is at the forward kinematics of the planned configuration plus the offset, millimetres from
    where the robot planned (and believes) it to be."""
    from pydrake.systems.analysis import Simulator

    from drake_grasp.core import GraspSet
    from drake_grasp.objects.models import get_model
    from drake_grasp.station import build_station
    from test_robot_helpers import TABLE_Z, side_grasp

    can = get_model("can_soup")
    scenario = _scenario(x=0.65, y=0.0, yaw=0.3, seed=1)
    grasps = GraspSet(side_grasp([0.65, 0.0, TABLE_Z + can.dimensions[2] / 2]), can.max_horizontal_width, 1.0)
    offsets = np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0])  # 0.57 degree on the shoulder lift
    station = build_station(scenario, planner="given", grasps=grasps, errors=DrawnErrors(joint_offsets=offsets))
    simulator = Simulator(station.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(scenario.settle_time + 0.06)
    context = simulator.get_mutable_context()
    status = station.status(context)
    assert status.mode == "executing", status.reason
    schedule = status.schedule
    simulator.AdvanceTo(schedule.phase_start["close"] - 0.01)  # the approach is over, the fingers still open
    plant, pr2 = station.plant, station.pr2
    plant_context = plant.GetMyContextFromRoot(context)
    q_plan = schedule.plan.q["grasp"]
    # The PD set point is the plan plus the offset; the arm tracks it to within ~1 mrad (the exact world's
    # own tracking error at this instant, the same with or without offsets).
    np.testing.assert_allclose(pr2.arm_configuration(plant_context), q_plan + offsets, atol=1.5e-3)
    X_true = pr2.grasp_frame.CalcPoseInWorld(plant_context).GetAsMatrix4()

    fk_context = plant.CreateDefaultContext()

    def fk(q):
        pr2.set_configuration(fk_context, q)
        return pr2.grasp_frame.CalcPoseInWorld(fk_context).GetAsMatrix4()

    believed, predicted = fk(q_plan), fk(q_plan + offsets)
    np.testing.assert_allclose(X_true[:3, 3], predicted[:3, 3], atol=1e-3)  # where the offset puts it
    miss = np.linalg.norm(X_true[:3, 3] - believed[:3, 3])
    assert 0.004 < miss == pytest.approx(np.linalg.norm(predicted[:3, 3] - believed[:3, 3]), abs=1e-3)
    # The robot's own belief is (up to tracking) the plan: it measures q - offset.
    measured = station.ik_filter.arm_position_input_port.Eval(station.ik_filter.GetMyContextFromRoot(context))
    np.testing.assert_allclose(measured, pr2.arm_configuration(plant_context) - offsets, atol=1e-12)
    np.testing.assert_allclose(measured, q_plan, atol=1.5e-3)


def _strip(report) -> dict:
    d = report.to_dict()
    d.pop("timings")
    for a in d["attempts"]:
        a.pop("timings")
    return d


@pytest.fixture(scope="module")
def exact_run():
    from drake_grasp.station import run_scenario

    return run_scenario(_scenario(seed=2), planner="cluster")


@pytest.mark.slow  # two PR2 executions in physics (~40 s)
def test_all_zero_errors_reproduce_the_exact_world(exact_run):
    from drake_grasp.station import run_scenario

    zero = ErrorModel(camera_translation_sd=0.0, camera_rotation_sd=0.0, joint_offset_sd=0.0, friction_range=[],
                      mass_scale_range=[], seed=9)
    explicit = run_scenario(_scenario(seed=2, errors=zero), planner="cluster")
    assert _strip(explicit) == _strip(exact_run)
    assert exact_run.attempts and exact_run.errors == DrawnErrors().to_dict()


@pytest.mark.slow  # two PR2 executions in physics (~40 s)
def test_the_same_seed_gives_the_same_outcome(exact_run):
    from drake_grasp.station import run_scenario

    scenario = _scenario(seed=2, errors=E.preset("pr2"))
    first = run_scenario(scenario, planner="cluster")
    again = run_scenario(_scenario(seed=2, errors=E.preset("pr2")), planner="cluster")
    assert _strip(first) == _strip(again)
    drawn = E.scenario_errors(scenario)
    assert first.errors == drawn.to_dict() and not drawn.is_zero
    # The errors act: the robot saw the can elsewhere and tried another grasp than in the exact world.
    assert first.attempts and exact_run.attempts
    assert first.attempts[0].grasp != exact_run.attempts[0].grasp
    validate_scenario(scenario)


# ---------------------------------------------------------------------------------------------------
# The experiments (drake_grasp.experiments.reality): statistics and jobs; one tiny resumable sweep (slow)


def test_reality_statistics_and_jobs():
    from drake_grasp.experiments import reality

    low, high = reality.wilson_interval(21, 25)
    assert (low, high) == (pytest.approx(0.6535, abs=1e-4), pytest.approx(0.9360, abs=1e-4))
    assert reality.wilson_interval(0, 0) == (0.0, 1.0) and reality.wilson_interval(25, 25)[1] == pytest.approx(1.0)
    test = reality.mcnemar_exact([True] * 7 + [False] + [True] * 10, [False] * 7 + [True] + [True] * 10)
    assert test == {"only_a": 7, "only_b": 1, "p_value": pytest.approx(18 / 256)}
    assert reality.mcnemar_exact([True, False], [True, False])["p_value"] == 1.0
    with pytest.raises(ValueError):
        reality.mcnemar_exact([True], [])
    # Jobs: random scenes, each with the error model; more poses per object extend fewer (cells reused).
    jobs = reality.make_reality_jobs(["can_soup", "mug_tall"], 4, PR2, seed=3, salt="x", tag="pr2")
    fewer = reality.make_reality_jobs(["can_soup", "mug_tall"], 2, PR2, seed=3, salt="x", tag="pr2")
    assert fewer == jobs[:2] + jobs[4:6] and len({j.key for j in jobs}) == 8 and jobs[0].key.endswith("/pr2")
    assert len({(j.x, j.y, j.yaw, j.seed) for j in jobs}) == 8
    assert all(0.58 <= j.x <= 0.75 and abs(j.y) <= 0.15 for j in jobs)
    assert reality.make_reality_jobs(["can_soup"], 1, PR2, seed=3, salt="y")[0].seed != jobs[0].seed  # salted
    scenario = jobs[1].scenario()
    assert scenario.errors == PR2 and scenario.seed == jobs[1].seed and scenario.objects[0].model == "can_soup"
    assert reality.reality_key(PR2) != reality.reality_key(E.scaled(PR2, 2.0))
    # Summaries and Table I's Markdown from rows.
    rows = [{"key": f"k{i}", "object": "o", "results": {
        "database/collaborative": {"success": i < 9, "reason": "" if i < 9 else "dropped"},
        "database/naive": {"success": i < 6, "reason": "" if i < 6 else "missed"}}} for i in range(10)]
    summary = reality.summarize(rows, ["database/collaborative", "database/naive"])
    assert summary["database/naive"]["successes"] == 6 and len(summary["database/naive"]["failures"]) == 4
    result = {"cells": summary, "mcnemar": {"database": reality.mcnemar_exact(
        [r["results"]["database/collaborative"]["success"] for r in rows],
        [r["results"]["database/naive"]["success"] for r in rows])}}
    text = reality.table_markdown(result, ["collaborative", "naive"], ["database"])
    assert "| collaborative | 9/10 (90 %" in text and "3 trials only collaborative, 0 only naive, p = 0.25" in text
    # An extended collaborative planner is compared with the plain one.
    result["mcnemar_variants"] = {"database": {"collaborative+primitives": reality.mcnemar_exact(
        [True] * 10, [r["results"]["database/collaborative"]["success"] for r in rows])}}
    text = reality.table_markdown(result, ["collaborative", "naive"], ["database"])
    assert ("collaborative+primitives vs collaborative: 1 trials only collaborative+primitives, 0 only "
            "collaborative, p = 1") in text
    # The failures, by category and per object (from the rows).
    assert reality.failure_category("no feasible grasp: no proposals: object wider than the gripper opening") == "too wide"
    assert reality.failure_category("no feasible grasp: no grasp of box_large above 0.9 (success ...)") == "no naive grasp"
    assert reality.failure_category("no feasible grasp: no feasible grasp (20 checked: 19x out of reach)") == "none feasible"
    assert reality.failure_category("something new") == "something new"
    rows[0]["object"] = "p"
    rows[0]["results"]["database/naive"] = {"success": False, "reason": "collision"}
    result["rows"] = rows
    result["cells"] = reality.summarize(rows, ["database/collaborative", "database/naive"])
    text = reality.table_markdown(result, ["collaborative", "naive"], ["database"])
    assert "| database/naive | 5 | 4 missed, 1 collision |" in text and "| database/collaborative | 1 | 1 dropped |" in text
    assert "| o | 1/9 dropped | 4/9 missed |" in text and "| p |  | 1/1 collision |" in text
    assert "bootstrap over the objects" in text  # summarize's object-level intervals, shown


def test_object_bootstrap_and_paired_level_tests():
    from drake_grasp.experiments import reality

    # Trials grouped by object: an object that always fails widens the interval beyond Wilson's.
    objects = [f"o{i // 4}" for i in range(100)]
    outcomes = [i // 4 != 0 for i in range(100)]  # o0 fails its 4 trials, the 24 others succeed
    low, high = reality.object_bootstrap_interval(objects, outcomes, seed=1)
    assert low < reality.wilson_interval(96, 100)[0] and high == 1.0
    assert reality.object_bootstrap_interval(objects, outcomes, seed=1) == (low, high)  # seeded
    spread = [(i % 4 != 0) for i in range(100)]  # one failure per object: no object-level spread
    assert reality.object_bootstrap_interval(objects, spread) == (pytest.approx(0.75), pytest.approx(0.75))
    assert reality.object_bootstrap_interval([], []) == (0.0, 1.0)
    with pytest.raises(ValueError):
        reality.object_bootstrap_interval(["a"], [])
    # The ratio bootstrap underneath: whole groups drawn, resamples without a denominator left out.
    assert reality.grouped_ratio_bootstrap([0], [0], ["a"]) == (pytest.approx(float("nan"), nan_ok=True),) * 2
    low_r, high_r = reality.grouped_ratio_bootstrap([1, 0, 2], [1, 1, 0], ["a", "b", "b"], resamples=400)
    assert (low_r, high_r) == (1.0, 2.0)  # "a" twice: 2 / 2; "b" twice: 4 / 2; one of each: 3 / 2
    with pytest.raises(ValueError, match="one numerator"):
        reality.grouped_ratio_bootstrap([1], [1, 1], ["a"])
    rows = [{"key": f"{o}/{i % 4}/{i}/t0mm", "object": o,
             "results": {"database/naive": {"success": ok, "reason": "" if ok else "missed"}}}
            for i, (o, ok) in enumerate(zip(objects, outcomes))]
    cell = reality.summarize(rows, ["database/naive"])["database/naive"]
    assert cell["object_bootstrap95"] == list(reality.object_bootstrap_interval(objects, outcomes))
    assert cell["object_bootstrap95"][0] < cell["wilson95"][0]
    # Levels of a sweep pair trial by trial.
    worse = [dict(r, key=r["key"].replace("t0mm", "t15mm"),
                  results={"database/naive": {"success": r["results"]["database/naive"]["success"] and i % 10,
                                              "reason": ""}}) for i, r in enumerate(rows)]
    tests = reality.level_tests({"0": rows, "15": worse}, ["database/naive"])
    assert tests["15"]["database/naive"] == {"only_a": 9, "only_b": 0, "p_value": pytest.approx(2 / 2 ** 9)}
    with pytest.raises(ValueError, match="does not pair"):
        reality.level_tests({"0": rows, "5": rows[::-1]}, ["database/naive"])
    other_poses = [dict(r, key=f"{r['object']}/{(i + 1) % 4}/{i}/t5mm") for i, r in enumerate(rows)]
    with pytest.raises(ValueError, match="does not pair"):  # same objects, other trials
        reality.level_tests({"0": rows, "5": other_poses}, ["database/naive"])
    # Planners at one level pair by their failed trials' keys, equal to the test on the rows' outcomes.
    both = [dict(r, results={"database/naive": r["results"]["database/naive"],
                             "database/collaborative": {"success": i % 7 != 3, "reason": "" if i % 7 != 3 else "missed"}})
            for i, r in enumerate(rows)]
    summary = reality.summarize(both, ["database/collaborative", "database/naive"])
    between = reality.planner_tests(summary, "database/collaborative")
    expected = reality.mcnemar_exact([bool(r["results"]["database/collaborative"]["success"]) for r in both],
                                     [bool(r["results"]["database/naive"]["success"]) for r in both])
    assert between == {"database/naive": expected} and expected["only_a"] == 3 and expected["only_b"] == 13
    with pytest.raises(ValueError, match="no cell"):
        reality.planner_tests(summary, "database/cluster")
    twice = {**summary, "database/naive": dict(summary["database/naive"],
                                               failures=summary["database/naive"]["failures"] * 2)}
    with pytest.raises(ValueError, match="twice"):
        reality.planner_tests(twice, "database/collaborative")
    with pytest.raises(ValueError, match="not the same trials"):
        reality.planner_tests({**summary, "database/naive": reality.summarize(both[:50], ["database/naive"])[
            "database/naive"]}, "database/collaborative")


@pytest.mark.slow  # one PR2 execution in physics (~20 s)
def test_a_robustness_sweep_runs_and_resumes(tmp_path, monkeypatch):
    from drake_grasp.experiments import reality

    options = dict(names=["can_soup"], poses_per_object=1, planners=("cluster",), work_dir=tmp_path / "work",
                   out_dir=tmp_path / "out", progress=False)
    first = reality.robustness_sweep((5.0,), **options)
    cell = first["levels"]["5"]["database/cluster"]
    assert cell["trials"] == 1 and (tmp_path / "out" / "robustness.png").is_file()
    (rows_file,) = (tmp_path / "work").glob("robustness-*.jsonl")
    row = json.loads(rows_file.read_text().splitlines()[0])
    assert row["errors"]["camera_offset_mm"] > 0 and row["errors"]["friction"]  # the drawn errors, recorded
    # Resumed: nothing runs again (a trial that ran would be an error here) and the result is the same.
    def must_not_run(*args, **kwargs):
        raise AssertionError("the resumed sweep ran a trial again")

    monkeypatch.setattr(reality, "run_reality_cell", must_not_run)
    again = reality.robustness_sweep((5.0,), **options)
    assert again["levels"] == first["levels"]


def test_table_one_runs_cell_by_cell_and_an_extended_table_reuses_the_cells(tmp_path, monkeypatch):
    """Each (scene, planner) cell is its own job: adding a planner runs only the new cells, and the paired
    rows keep every cell of a scene together (the McNemar pairing)."""
    from drake_grasp.experiments import reality

    calls = []

    def fake_cell(job):
        calls.append(job.key)
        success = (job.planner == "collaborative") or (job.scene.seed % 3 == 0)
        return {"key": job.key, "scene": job.scene.key, "cell": job.cell, "errors": {"seed": job.scene.seed},
                "result": {"success": success, "reason": "" if success else "missed"}}

    monkeypatch.setattr(reality, "run_reality_cell", fake_cell)
    options = dict(names=["can_soup", "mug_tall"], poses_per_object=2, conditions=("database",),
                   work_dir=tmp_path, out_dir=tmp_path, progress=False)
    first = reality.table_one(PR2, planners=("naive",), **options)
    assert len(calls) == 4 and first["cells"]["database/naive"]["trials"] == 4
    calls.clear()
    both = reality.table_one(PR2, planners=("collaborative", "naive"), **options)
    assert len(calls) == 4 and all(k.endswith("|database/collaborative") for k in calls)  # the new cells only
    assert both["cells"]["database/naive"] == first["cells"]["database/naive"]
    for row in both["rows"]:
        assert set(row["results"]) == {"database/collaborative", "database/naive"}
        assert row["errors"] == {"seed": row["seed"]}  # each scene's cells are its own
    test = both["mcnemar"]["database"]
    assert test["only_b"] == 0 and test["only_a"] == 4 - both["cells"]["database/naive"]["successes"]
    assert "| naive | " in (tmp_path / "table_one.md").read_text()
