"""Grasp execution through the station in hydroelastic physics: lifted, missed, too wide, deterministic.

Each execution simulates about 7-8 s (settle, look, transit, approach, close, lift, move, 1 s hold). The
robot plans with what its camera saw (the world model), the judge reads the true bodies.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from drake_grasp.cli.inputs import load_grasps, parse_grasp
from drake_grasp.core import GraspSet
from drake_grasp.execution import robot
from drake_grasp.execution.outcome import judge_outcome
from drake_grasp.scenario import ObjectPlacement, Scenario
from drake_grasp.station import build_station, execute_grasps
from test_robot_helpers import (
    BOX_SIZE,
    TABLE_Z,
    X_OBJ,
    Y_OBJ,
    box_sdf,
    can_middle_side_grasp,
    can_sdf,
    side_grasp,
    top_grasp,
)

CAN_WIDTH = 0.066


def scenario(mesh) -> Scenario:
    return Scenario(objects=[ObjectPlacement(mesh=str(mesh), x=X_OBJ, y=Y_OBJ)])


@pytest.fixture(scope="module")
def can(tmp_path_factory):
    return can_sdf(tmp_path_factory.mktemp("can")).with_suffix(".obj")


def ranked_can_grasps() -> GraspSet:
    """Unreachable best, then the side grasp, then a top grasp."""
    X = np.stack([
        side_grasp([-0.6, 0.3, 0.9], yaw=math.pi),  # behind the robot
        can_middle_side_grasp(),
        top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.1]),
    ])
    return GraspSet(X, CAN_WIDTH, [0.9, 0.8, 0.3], "test")


@pytest.fixture(scope="module")
def lifted(can):
    return execute_grasps(scenario(can), ranked_can_grasps())


def test_side_grasp_at_the_middle_of_a_can_lifts_it(lifted):
    r = lifted
    assert r.success, r
    assert r.reason == "" and r.stopped == "done" and r.n_lifted == 1
    (a,) = r.attempts
    assert a.tried == 2 and a.grasp["rank"] == 1
    assert [f["rank"] for f in a.ik_failures] == [0]
    assert a.ik_failures[0]["reason"].startswith("out of reach")
    assert a.held and not a.collision and a.object == "test_can"
    # Lifted by the planned 12 cm (at least 10), carried 25 cm to the side (at least 20), upright.
    assert a.lift_height >= 0.10
    (obj,) = r.objects
    assert obj["final_pose"]["y"] - obj["settled_pose"]["y"] <= -0.20
    assert a.final_opening == pytest.approx(CAN_WIDTH, abs=0.004)
    assert obj["settled_pose"]["z"] == pytest.approx(TABLE_Z, abs=0.002)
    json.dumps(r.to_dict())  # JSON-ready


def test_the_same_grasp_five_centimetres_away_misses(can):
    r = execute_grasps(scenario(can), GraspSet(can_middle_side_grasp(dx=0.05), CAN_WIDTH, 1.0))
    (a,) = r.attempts
    assert a.tried == 1 and a.grasp["rank"] == 0  # feasible for the arm...
    assert not r.success and a.reason == "missed" and r.reason == "missed"  # ...but closes on air
    assert a.final_opening < 0.005
    assert a.lift_height < 0.01 and not a.held


def test_an_object_wider_than_the_opening_is_not_grasped(tmp_path):
    box = box_sdf(tmp_path).with_suffix(".obj")
    centre = [X_OBJ, Y_OBJ, TABLE_Z + BOX_SIZE[2] / 2]
    top = top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.08])
    # The first two state the box's true width; the third claims 8 cm, but the open fingers would
    # have to straddle 12 cm of box (the camera sees its top and front).
    grasps = GraspSet(np.stack([side_grasp(centre), top, top]), [0.12, 0.12, 0.08], [0.9, 0.8, 0.7])
    r = execute_grasps(scenario(box), grasps)
    assert not r.success and r.attempts == [] and r.stopped == "no feasible grasp"
    assert r.reason.startswith("no feasible grasp")
    (left,) = r.left
    assert left["object"] == "test_box" and "3 checked" in left["reason"]
    assert r.objects[0]["on_table"]


@pytest.mark.slow
def test_the_same_seed_gives_the_same_outcome(can, lifted):
    again = execute_grasps(scenario(can), ranked_can_grasps())
    strip = lambda r: {k: v for k, v in r.to_dict().items() if k != "timings"} | {
        "attempts": [{k: v for k, v in a.to_dict().items() if k != "timings"} for a in r.attempts]}
    assert strip(again) == strip(lifted)


def test_judge_outcome():
    assert judge_outcome(False, 0.0, 0.0, False, False) == (False, "no feasible grasp")
    assert judge_outcome(True, 0.11, 0.12, True, False) == (True, "")
    assert judge_outcome(True, 0.11, 0.12, True, True) == (True, "")  # held despite a bump
    assert judge_outcome(True, 0.0, 0.08, False, False) == (False, "dropped")
    assert judge_outcome(True, 0.0, 0.0, False, False) == (False, "missed")
    assert judge_outcome(True, 0.0, 0.0, False, True) == (False, "collision")
    assert judge_outcome(True, 0.04, 0.04, True, False) == (False, "dropped")  # held too low


def test_executive_holds_then_plans_at_start_time(can):
    station = build_station(scenario(can), planner="given", grasps=GraspSet(can_middle_side_grasp(), CAN_WIDTH, 1.0))
    simulator = Simulator(station.diagram)
    ctx = simulator.get_mutable_context()
    ex = station.executive
    ex_ctx = ex.GetMyMutableContextFromRoot(ctx)
    simulator.Initialize()
    simulator.AdvanceTo(0.1)
    assert ex.status_output_port.Eval(ex_ctx).mode == "waiting"
    # Before the plan: hold the initial (home) configuration, gripper at its default opening.
    xd = ex.desired_state_output_port.Eval(ex_ctx)
    np.testing.assert_allclose(xd[:7], robot.HOME_Q_ARM)
    assert xd[7] == pytest.approx(robot.DEFAULT_OPEN / 2)
    np.testing.assert_allclose(xd[8:], 0.0)
    simulator.AdvanceTo(station.scenario.settle_time + 0.06)
    status = ex.status_output_port.Eval(ex_ctx)
    assert status.mode == "executing" and status.looks == 1 and len(status.attempts) == 1
    attempt = status.current
    assert attempt.choice.result.tried == 1 and attempt.grasp_index == 0 and attempt.object_id == 0
    schedule = status.schedule
    assert list(schedule.phase_start) == ["transit", "approach", "close", "settle", "lift", "side", "hold", "judge",
                                          "end"]
    # The commanded arm trajectory ends at the planned configurations.
    np.testing.assert_allclose(schedule.arm.value(schedule.phase_start["close"]).ravel(), schedule.plan.q["grasp"], atol=1e-9)
    np.testing.assert_allclose(schedule.arm.value(schedule.end_time).ravel(), schedule.plan.q["side"], atol=1e-9)
    assert schedule.finger.value(schedule.phase_start["approach"])[0, 0] == pytest.approx(schedule.plan.opening / 2)
    assert schedule.finger.value(schedule.phase_start["settle"])[0, 0] == pytest.approx(0.0)


def test_parse_and_load_grasps(tmp_path):
    g = parse_grasp("0.65 0 0.78 1 0 0 0 0.066")
    np.testing.assert_allclose(g.X[0], can_middle_side_grasp())
    assert g.width[0] == pytest.approx(0.066)
    g = parse_grasp("0 0 0 0 0 0 2 0.05")  # normalised: a half turn about z
    np.testing.assert_allclose(g.X[0][:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    with pytest.raises(ValueError, match="8 numbers"):
        parse_grasp("1 2 3")
    with pytest.raises(ValueError, match="zero"):
        parse_grasp("0 0 0 0 0 0 0 0.05")
    path = tmp_path / "g.npz"
    np.savez(path, X=np.stack([can_middle_side_grasp()] * 2), width=[0.066, 0.07])
    g = load_grasps(path)
    assert len(g) == 2 and g.confidence[0] > g.confidence[1]  # the file's order is kept
    np.testing.assert_allclose(g.width, [0.066, 0.07])
    GraspSet(np.stack([can_middle_side_grasp()] * 2), [0.066, 0.07], confidence=[0.1, 0.9], source="test").save(
        tmp_path / "set.npz")
    np.testing.assert_allclose(load_grasps(tmp_path / "set.npz").confidence, [0.1, 0.9])
    np.savez(tmp_path / "bad.npz", X=np.full((1, 4, 4), np.nan), width=[0.05])
    with pytest.raises(ValueError, match="bad.npz"):
        load_grasps(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        load_grasps(tmp_path / "missing.npz")


def test_database_soup_can_is_lifted():
    from drake_grasp.objects.models import get_model

    can = get_model("can_soup")
    height, width = can.dimensions[2], can.max_horizontal_width
    sc = Scenario(objects=[ObjectPlacement(model="can_soup", x=X_OBJ, y=Y_OBJ, yaw=0.3)], seed=1)
    r = execute_grasps(sc, GraspSet(side_grasp([X_OBJ, Y_OBJ, TABLE_Z + height / 2]), width, 1.0))
    assert r.objects[0]["name"] == "can_soup"
    assert r.success, r
    assert r.objects[0]["settled_pose"]["yaw"] == pytest.approx(0.3, abs=0.01)


def test_database_large_box_is_not_grasped():
    from drake_grasp.objects.models import get_model

    box = get_model("box_large")  # 15 x 12 x 10 cm: no way across fits the 9 cm opening
    sc = Scenario(objects=[ObjectPlacement(model="box_large", x=X_OBJ, y=Y_OBJ)], seed=1)
    centre = [X_OBJ, Y_OBJ, TABLE_Z + box.dimensions[2] / 2]
    X = np.stack([side_grasp(centre), side_grasp(centre, yaw=np.pi / 2), top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.08])])
    widths = [box.dimensions[1], box.dimensions[0], box.min_horizontal_width]
    r = execute_grasps(sc, GraspSet(X, widths, [0.9, 0.8, 0.7]))
    assert not r.success and r.stopped == "no feasible grasp" and not r.attempts
    assert "3 checked" in r.left[0]["reason"] and "wider than the gripper opening" in r.left[0]["reason"]
