"""Grasp execution in hydroelastic physics: lifted, missed, too wide, deterministic.

Each execution simulates about 7-8 s (settle, transit, approach, close, lift, move, 1 s hold).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pydrake.systems.analysis import Simulator

from drake_grasp.execution import robot
from drake_grasp.execution.run import build_station, execute_grasps, judge_outcome, load_grasps, parse_grasp
from drake_grasp.scenario import ObjectPlacement, Scenario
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


def scenario() -> Scenario:
    # The object comes from object_sdf; the placement only gives its pose.
    return Scenario(objects=[ObjectPlacement(mesh="unused.obj", x=X_OBJ, y=Y_OBJ)])


@pytest.fixture(scope="module")
def can(tmp_path_factory):
    return can_sdf(tmp_path_factory.mktemp("can"))


@pytest.fixture(scope="module")
def lifted(can):
    """Ranked grasps on the can: unreachable best, then the side grasp, then a top grasp."""
    X = np.stack([
        side_grasp([-0.6, 0.3, 0.9], yaw=math.pi),  # behind the robot
        can_middle_side_grasp(),
        top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.1]),
    ])
    return execute_grasps(scenario(), X, np.full(3, CAN_WIDTH), confidence=[0.9, 0.8, 0.3],
                          object_sdf=can, seed=0)


def test_side_grasp_at_the_middle_of_a_can_lifts_it(lifted):
    r = lifted
    assert r["success"], r
    assert r["reason"] == ""
    assert r["tried"] == 2 and r["executed_index"] == 1
    assert [f["index"] for f in r["ik_failures"]] == [0]
    assert r["ik_failures"][0]["reason"].startswith("out of reach")
    assert r["held"] and not r["collision"]
    # Lifted by the planned 12 cm (at least 10), carried 25 cm to the side (at least 20), upright.
    assert r["lift_height"] >= 0.10
    assert r["final_pose"]["y"] - r["true_pose"]["y"] <= -0.20
    assert r["final_opening"] == pytest.approx(CAN_WIDTH, abs=0.004)
    assert r["true_pose"]["z"] == pytest.approx(TABLE_Z, abs=0.002)
    json.dumps(r)  # JSON-ready as returned
    t = r["timings"]
    assert t["sim_time_s"] >= r["phase_start"]["end"] - 1e-6
    assert r["phase_start"]["end"] - r["phase_start"]["hold"] >= 1.0


def test_the_same_grasp_five_centimetres_away_misses(can):
    r = execute_grasps(scenario(), can_middle_side_grasp(dx=0.05), CAN_WIDTH, object_sdf=can, seed=0)
    assert r["tried"] == 1 and r["executed_index"] == 0  # feasible for the arm...
    assert not r["success"] and r["reason"] == "missed"  # ...but closes on air
    assert r["final_opening"] < 0.005
    assert r["lift_height"] < 0.01 and not r["held"]


def test_an_object_wider_than_the_opening_is_not_grasped(tmp_path):
    sdf = box_sdf(tmp_path)
    centre = [X_OBJ, Y_OBJ, TABLE_Z + BOX_SIZE[2] / 2]
    top = top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.08])
    X = np.stack([side_grasp(centre), top, top])
    # The first two state the box's true width; the third claims 8 cm, but the open fingers would
    # have to straddle 12 cm of box.
    r = execute_grasps(scenario(), X, [0.12, 0.12, 0.08], object_sdf=sdf, seed=0)
    assert not r["success"] and r["reason"] == "no feasible grasp"
    assert r["tried"] == 3 and r["executed_index"] == -1
    reasons = [f["reason"] for f in r["ik_failures"]]
    assert reasons[0].startswith("wider than the gripper opening")
    assert reasons[1].startswith("wider than the gripper opening")
    assert reasons[2].startswith("approach collides")
    assert r["lift_height"] < 0.005


@pytest.mark.slow
def test_the_same_seed_gives_the_same_outcome(can, lifted):
    X = np.stack([
        side_grasp([-0.6, 0.3, 0.9], yaw=math.pi),
        can_middle_side_grasp(),
        top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.1]),
    ])
    again = execute_grasps(scenario(), X, np.full(3, CAN_WIDTH), confidence=[0.9, 0.8, 0.3],
                           object_sdf=can, seed=0)
    strip = lambda r: {k: v for k, v in r.items() if k != "timings"}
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
    station = build_station(scenario(), can, seed=0)
    simulator = Simulator(station.diagram)
    ctx = simulator.get_mutable_context()
    ex = station.executive
    ex_ctx = ex.GetMyMutableContextFromRoot(ctx)
    ex.grasps_input_port.FixValue(ex_ctx, (can_middle_side_grasp()[None], np.array([CAN_WIDTH])))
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
    assert status.mode == "executing" and status.tried == 1 and status.executed_index == 0
    schedule = status.schedule
    assert list(schedule.phase_start) == ["transit", "approach", "close", "settle", "lift", "side", "hold", "end"]
    # The commanded arm trajectory ends at the planned configurations.
    np.testing.assert_allclose(schedule.arm.value(schedule.phase_start["close"]).ravel(), schedule.plan.q["grasp"], atol=1e-9)
    np.testing.assert_allclose(schedule.arm.value(schedule.end_time).ravel(), schedule.plan.q["side"], atol=1e-9)
    assert schedule.finger.value(schedule.phase_start["approach"])[0, 0] == pytest.approx(schedule.plan.opening / 2)
    assert schedule.finger.value(schedule.phase_start["settle"])[0, 0] == pytest.approx(0.0)


def test_parse_and_load_grasps(tmp_path):
    X, w = parse_grasp("0.65 0 0.78 1 0 0 0 0.066")
    np.testing.assert_allclose(X, can_middle_side_grasp())
    assert w == pytest.approx(0.066)
    X, _ = parse_grasp("0 0 0 0 0 0 2 0.05")  # normalised: a half turn about z
    np.testing.assert_allclose(X[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    with pytest.raises(ValueError, match="8 numbers"):
        parse_grasp("1 2 3")
    with pytest.raises(ValueError, match="zero"):
        parse_grasp("0 0 0 0 0 0 0 0.05")
    path = tmp_path / "g.npz"
    np.savez(path, X=np.stack([can_middle_side_grasp()] * 2), width=[0.066, 0.07])
    X, w, c = load_grasps(path)
    assert X.shape == (2, 4, 4) and c is None
    np.testing.assert_allclose(w, [0.066, 0.07])
    from drake_grasp.core.grasp_set import GraspSet

    GraspSet(X, w, confidence=[0.1, 0.9], source="test").save(tmp_path / "set.npz")
    X2, w2, c2 = load_grasps(tmp_path / "set.npz")
    np.testing.assert_allclose(c2, [0.1, 0.9])


def _database_available() -> bool:
    try:
        from drake_grasp.objects.models import get_model

        return get_model("can_soup").sdf_path.is_file() and get_model("box_large").sdf_path.is_file()
    except Exception:
        return False


@pytest.mark.skipif(not _database_available(), reason="object database not generated")
def test_database_soup_can_is_lifted():
    from drake_grasp.objects.models import get_model

    can = get_model("can_soup")
    height, width = can.dimensions[2], can.max_horizontal_width
    sc = Scenario(objects=[ObjectPlacement(model="can_soup", x=X_OBJ, y=Y_OBJ, yaw=0.3)])
    r = execute_grasps(sc, side_grasp([X_OBJ, Y_OBJ, TABLE_Z + height / 2]), width, seed=1)
    assert r["object"] == "can_soup"
    assert r["success"], r
    assert r["true_pose"]["yaw"] == pytest.approx(0.3, abs=0.01)


@pytest.mark.skipif(not _database_available(), reason="object database not generated")
def test_database_large_box_is_not_grasped():
    from drake_grasp.objects.models import get_model

    box = get_model("box_large")  # 15 x 12 x 10 cm: no way across fits the 9 cm opening
    sc = Scenario(objects=[ObjectPlacement(model="box_large", x=X_OBJ, y=Y_OBJ)])
    centre = [X_OBJ, Y_OBJ, TABLE_Z + box.dimensions[2] / 2]
    X = np.stack([side_grasp(centre), side_grasp(centre, yaw=np.pi / 2), top_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.08])])
    r = execute_grasps(sc, X, [box.dimensions[1], box.dimensions[0], box.min_horizontal_width], seed=1)
    assert not r["success"] and r["reason"] == "no feasible grasp" and r["tried"] == 3
    assert all(f["reason"].startswith("wider than the gripper opening") for f in r["ik_failures"])
