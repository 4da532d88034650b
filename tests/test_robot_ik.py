"""IK feasibility filter: reachable grasps get a checked joint path, unreachable ones a reason."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder

from drake_grasp.execution import robot
from drake_grasp.execution.control import polyline_samples
from drake_grasp.execution.ik_filter import (
    REASON_APPROACH,
    REASON_OUT_OF_REACH,
    REASON_TOO_WIDE,
    IkFeasibilityFilter,
    PlanningScene,
    first_feasible,
    grasp_arrays,
    plan_grasp,
    points_in_gripper,
    twin,
)
from drake_grasp.scenario import Scenario
from test_robot_helpers import (
    CAN_HEIGHT,
    CAN_RADIUS,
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


@pytest.fixture(scope="module")
def can_scene(tmp_path_factory):
    sdf = can_sdf(tmp_path_factory.mktemp("can"))
    return PlanningScene(Scenario(), sdf, RigidTransform([X_OBJ, Y_OBJ, TABLE_Z]))


@pytest.fixture(scope="module")
def box_scene(tmp_path_factory):
    sdf = box_sdf(tmp_path_factory.mktemp("box"))
    return PlanningScene(Scenario(), sdf, RigidTransform([X_OBJ, Y_OBJ, TABLE_Z]))


def pose_error(A, B):
    R = A[:3, :3].T @ B[:3, :3]
    return np.linalg.norm(A[:3, 3] - B[:3, 3]), math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))


REACHABLE = {
    "side_middle": (can_middle_side_grasp(), CAN_WIDTH),
    "side_yawed": (side_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.08], yaw=0.5), CAN_WIDTH),
    "top": (top_grasp([X_OBJ, Y_OBJ, TABLE_Z + CAN_HEIGHT - 0.02]), CAN_WIDTH),
}


@pytest.mark.parametrize("name", sorted(REACHABLE))
def test_reachable_grasp_gets_a_checked_joint_path(can_scene, name):
    X_WG, width = REACHABLE[name]
    plan = plan_grasp(can_scene, X_WG, width)
    assert plan.feasible, plan.reason
    assert plan.reason == ""
    p = can_scene.params
    np.testing.assert_allclose(plan.X_WG, twin(X_WG) if plan.flipped else X_WG)
    # Grasp and pregrasp poses within 2 mm and 2 degrees, inside the joint limits.
    X_pre = plan.X_WG.copy()
    X_pre[:3, 3] -= p.pregrasp_distance * plan.X_WG[:3, 0]
    for key, target in (("grasp", plan.X_WG), ("pregrasp", X_pre)):
        q = plan.q[key]
        assert np.all(q >= can_scene.q_lower - 1e-9) and np.all(q <= can_scene.q_upper + 1e-9)
        dp, angle = pose_error(can_scene.X_WG(q), target)
        assert dp <= 0.002 * 1.01 and angle <= math.radians(2) * 1.01, (key, dp, angle)
    # Segments chain: home -> pregrasp -> grasp -> lift -> side.
    seg = plan.segments
    np.testing.assert_allclose(seg["transit"][0], robot.HOME_Q_ARM)
    np.testing.assert_allclose(seg["transit"][-1], seg["approach"][0])
    np.testing.assert_allclose(seg["approach"][-1], seg["lift"][0])
    np.testing.assert_allclose(seg["lift"][-1], seg["side"][0])
    # Lift at least 10 cm up, then at least 20 cm to the side.
    X_lift, X_side = can_scene.X_WG(plan.q["lift"]), can_scene.X_WG(plan.q["side"])
    assert X_lift[2, 3] - plan.X_WG[2, 3] >= 0.10
    assert np.linalg.norm(X_side[:2, 3] - X_lift[:2, 3]) >= 0.20
    # The approach is a straight line along +x_G, and the executed (time-scaled) path is clear.
    t, q_path, _ = polyline_samples(seg["approach"], 1.0, dt=0.01)
    for q in q_path:
        X = can_scene.X_WG(q, plan.opening)
        offset = X[:3, 3] - plan.X_WG[:3, 3]
        lateral = offset - (offset @ plan.X_WG[:3, 0]) * plan.X_WG[:3, 0]
        assert np.linalg.norm(lateral) <= p.max_line_deviation
        assert not can_scene.collisions("grasp", q, plan.opening, 0.0)
        assert can_scene.object_points_in_gripper(X, plan.opening) == ""
    for q in polyline_samples(seg["transit"], 1.0, dt=0.01)[1]:
        assert not can_scene.collisions("full", q, plan.opening, 0.0)


UNREACHABLE = {
    "behind_the_robot": (side_grasp([-0.6, 0.3, 0.9], yaw=math.pi), "reach"),
    "beyond_reach": (side_grasp([1.5, 0.0, 0.9]), "reach"),
    "inside_the_table": (side_grasp([X_OBJ, 0.15, TABLE_Z - 0.05]), "table"),
}


@pytest.mark.parametrize("name", sorted(UNREACHABLE))
def test_unreachable_grasp_fails_with_a_reason(can_scene, name):
    X_WG, word = UNREACHABLE[name]
    plan = plan_grasp(can_scene, X_WG, CAN_WIDTH)
    assert not plan.feasible
    assert word in plan.reason
    assert plan.segments == {}
    if word == "reach":
        assert plan.reason.startswith(REASON_OUT_OF_REACH)


def test_grasp_wider_than_the_opening_is_infeasible(box_scene):
    X_WG = side_grasp([X_OBJ, Y_OBJ, TABLE_Z + 0.05])
    plan = plan_grasp(box_scene, X_WG, 0.12)
    assert not plan.feasible and plan.reason.startswith(REASON_TOO_WIDE)
    # Claiming a width that fits does not help: the open fingers run into the box on the approach.
    plan = plan_grasp(box_scene, X_WG, 0.08)
    assert not plan.feasible and plan.reason.startswith(REASON_APPROACH), plan.reason
    assert "finger" in plan.reason


def test_first_feasible_goes_down_the_ranking(can_scene):
    behind = UNREACHABLE["behind_the_robot"][0]
    X = np.stack([behind, REACHABLE["side_middle"][0], REACHABLE["top"][0]])
    result = first_feasible(can_scene, X, np.full(3, CAN_WIDTH), confidence=[0.9, 0.5, 0.7])
    assert result.index == 2  # behind (0.9) fails, top (0.7) is next
    assert result.tried == 2
    assert [i for i, _ in result.failures] == [0]
    assert result.failures[0][1].startswith(REASON_OUT_OF_REACH)
    assert result.plan.feasible
    none = first_feasible(can_scene, X[:1], [CAN_WIDTH])
    assert none.plan is None and none.index == -1 and none.tried == 1


def test_same_seed_same_plan_from_random_seeds_only(can_scene, monkeypatch):
    from drake_grasp.execution import ik_filter

    # Without the nominal postures the random seeds decide, and the same seed repeats bit for bit.
    monkeypatch.setattr(ik_filter, "NOMINAL_SEEDS", np.zeros((0, 7)))
    X_WG = REACHABLE["side_yawed"][0]
    a = plan_grasp(can_scene, X_WG, CAN_WIDTH, seed=3)
    b = plan_grasp(can_scene, X_WG, CAN_WIDTH, seed=3)
    assert a.feasible, a.reason
    assert a.reason == b.reason and a.flipped == b.flipped
    for key in a.segments:
        np.testing.assert_array_equal(a.segments[key], b.segments[key])
    rng = np.random.default_rng
    np.testing.assert_array_equal(can_scene.random_seeds(rng(3), 4), can_scene.random_seeds(rng(3), 4))
    assert not np.allclose(can_scene.random_seeds(rng(3), 4), can_scene.random_seeds(rng(4), 4))


def test_reach_test_is_conservative(can_scene):
    # Far beyond the arm: rejected before any IK, with the distance in the reason.
    far = UNREACHABLE["beyond_reach"][0]
    assert can_scene.reach_excess(far) > 0.2
    assert "beyond the arm" in plan_grasp(can_scene, far, CAN_WIDTH).reason
    # Every reachable grasp passes it.
    for X, _ in REACHABLE.values():
        assert can_scene.reach_excess(X) <= 0
    # Behind the robot the wrist is within the arm's length but the pan limits keep it away: IK says so.
    behind = UNREACHABLE["behind_the_robot"][0]
    assert can_scene.reach_excess(behind) <= 0
    assert "no arm configuration" in plan_grasp(can_scene, behind, CAN_WIDTH).reason


def test_twin_is_a_half_turn_about_the_approach_axis():
    X = REACHABLE["side_yawed"][0]
    T = twin(X)
    np.testing.assert_allclose(T[:3, 0], X[:3, 0])
    np.testing.assert_allclose(T[:3, 1], -X[:3, 1])
    np.testing.assert_allclose(T[:3, 3], X[:3, 3])
    np.testing.assert_allclose(twin(T), X)


def test_points_in_gripper():
    opening = 0.08
    assert points_in_gripper(np.array([[0.0, 0.0, 0.0], [0.0, 0.039, 0.0]]), opening) == ""
    assert points_in_gripper(np.array([[0.0, 0.045, 0.0]]), opening) == "left_finger"
    assert points_in_gripper(np.array([[0.0, -0.05, 0.005]]), opening) == "right_finger"
    assert points_in_gripper(np.array([[-0.08, 0.0, 0.0]]), opening) == "palm"
    # Within the tolerance of a face does not count.
    assert points_in_gripper(np.array([[0.0, 0.041, 0.0]]), opening, tolerance=0.002) == ""


def test_grasp_arrays_accepts_a_grasp_set():
    from drake_grasp.core.grasp_set import GraspSet

    X = np.stack([REACHABLE["top"][0], REACHABLE["side_middle"][0]])
    gs = GraspSet(X, [0.066, 0.07], confidence=[0.2, 0.8], source="test")
    X2, w, c = grasp_arrays(gs)
    np.testing.assert_allclose(X2, X)
    np.testing.assert_allclose(w, [0.066, 0.07])
    np.testing.assert_allclose(c, [0.2, 0.8])


def test_filter_leaf_system_plans_against_the_perceived_world():
    """The filter builds its planning scene from a world model (here a segmented synthetic can) and returns
    the first feasible grasp of the ranked set, with the object it is for."""
    from drake_grasp.core import GraspSet
    from drake_grasp.execution.world_model import estimate_world
    from drake_grasp.perception.segmentation import segment_cloud
    from drake_grasp.perception.synthetic_clouds import ShapeSpec, tabletop_cloud

    cloud = tabletop_cloud([ShapeSpec("cylinder", X_OBJ, Y_OBJ, (2 * CAN_RADIUS, 2 * CAN_RADIUS, CAN_HEIGHT))],
                           noise=0.001, seed=0)
    world = estimate_world(segment_cloud(cloud), trust="none")
    assert len(world.objects) == 1
    builder = DiagramBuilder()
    system = builder.AddSystem(IkFeasibilityFilter(Scenario().torso_height, seed=0))
    diagram = builder.Build()
    ctx = diagram.CreateDefaultContext()
    sub = system.GetMyMutableContextFromRoot(ctx)
    X = np.stack([UNREACHABLE["beyond_reach"][0], REACHABLE["side_middle"][0]])
    system.grasps_input_port.FixValue(sub, GraspSet(X, CAN_WIDTH, [0.9, 0.8]))
    system.world_model_input_port.FixValue(sub, world)
    system.arm_position_input_port.FixValue(sub, robot.HOME_Q_ARM)
    choice = system.choice_output_port.Eval(sub)
    result = choice.result
    assert result.index == 1 and result.tried == 2 and result.plan.feasible and result.target == 0
    assert result.failures[0][1].startswith("out of reach")
    assert choice.object_reasons() == [""]
    # Nothing perceived: nothing to plan against, and no error.
    from drake_grasp.execution.world_model import WorldModel

    system.world_model_input_port.FixValue(sub, WorldModel(None, (), "no table"))
    assert system.choice_output_port.Eval(sub).result.plan is None