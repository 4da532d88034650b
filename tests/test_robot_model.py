"""The PR2 model (models/pr2) and its controllers: the PR2's published facts, contact, PD + force limit."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
from pydrake.geometry import Box, Role
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from drake_grasp.execution import robot
from drake_grasp.execution.control import add_desired_state_input, add_gravity_compensation, polyline_samples

PUBLISHED_JOINTS = {  # name: (axis, limits or None, effort)
    "r_shoulder_pan_joint": ((0, 0, 1), (-2.2854, 0.7146), 30),
    "r_shoulder_lift_joint": ((0, 1, 0), (-0.5236, 1.3963), 30),
    "r_upper_arm_roll_joint": ((1, 0, 0), (-3.9, 0.8), 30),
    "r_elbow_flex_joint": ((0, 1, 0), (-2.3213, 0.0), 30),
    "r_forearm_roll_joint": ((1, 0, 0), None, 30),
    "r_wrist_flex_joint": ((0, 1, 0), (-2.18, 0.0), 10),
    "r_wrist_roll_joint": ((1, 0, 0), None, 10),
}
PUBLISHED_MASSES = {
    "r_shoulder_pan_link": 25.8, "r_shoulder_lift_link": 2.75, "r_upper_arm_roll_link": 6.02,
    "r_elbow_flex_link": 1.90, "r_forearm_roll_link": 2.58, "r_wrist_flex_link": 0.61,
    "r_gripper_palm_link": 0.58, "r_gripper_l_finger_link": 0.214, "r_gripper_r_finger_link": 0.214,
}


def make_plant(torso=0.25, time_step=0.001, **kw):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=time_step, discrete_contact_approximation="lagged",
                             contact_model="hydroelastic_with_fallback"), builder)
    pr2 = robot.add_pr2(plant, torso, **kw)
    return builder, plant, scene_graph, pr2


@pytest.fixture(scope="module")
def finalized():
    builder, plant, scene_graph, pr2 = make_plant()
    plant.Finalize()
    diagram = builder.Build()
    return diagram, plant, scene_graph, pr2


def test_committed_sdf_matches_generator(tmp_path):
    spec = importlib.util.spec_from_file_location("gen", robot.model_dir() / "generate_pr2_sdf.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.main(tmp_path)
    for name in ("pr2_right_arm.sdf", "pr2_base.sdf"):
        assert (tmp_path / name).read_text() == (robot.model_dir() / name).read_text(), name


def test_model_digest_follows_the_model_not_its_comments(tmp_path, monkeypatch):
    """Physics results are keyed by the digest: a changed comment keeps it, a changed value changes it."""
    base, arm = tmp_path / "base.sdf", tmp_path / "arm.sdf"
    base.write_bytes(robot.base_sdf_path().read_bytes())
    arm.write_bytes(robot.arm_sdf_path().read_bytes())
    monkeypatch.setattr(robot, "base_sdf_path", lambda: base)
    monkeypatch.setattr(robot, "arm_sdf_path", lambda: arm)
    committed = robot.model_digest()
    text = arm.read_text()
    arm.write_text(text.replace("<!-- Generated", "<!-- A reworded\n header. Generated", 1))
    assert robot.model_digest() == committed
    arm.write_text(text.replace("<mass>", "<mass>1", 1))  # a heavier first link
    assert robot.model_digest() != committed


def test_joints_limits_efforts_and_masses_follow_design(finalized):
    _, plant, _, pr2 = finalized
    assert tuple(robot.ARM_JOINTS) == tuple(PUBLISHED_JOINTS)
    for name, (axis, limits, effort) in PUBLISHED_JOINTS.items():
        joint = pr2.joint(name)
        np.testing.assert_allclose(joint.revolute_axis(), axis)
        if limits is None:
            assert math.isinf(joint.position_lower_limits()[0]) and math.isinf(joint.position_upper_limits()[0])
        else:
            np.testing.assert_allclose([joint.position_lower_limits()[0], joint.position_upper_limits()[0]], limits)
        assert plant.GetJointActuatorByName(name, pr2.instance).effort_limit() == effort
    ctx = plant.CreateDefaultContext()
    for name, mass in PUBLISHED_MASSES.items():
        assert plant.GetBodyByName(name, pr2.instance).get_mass(ctx) == pytest.approx(mass)


@pytest.mark.parametrize("torso", [0.0, 0.25, 0.33])
def test_shoulder_and_grasp_frame_positions(torso):
    builder, plant, _, pr2 = make_plant(torso)
    plant.Finalize()
    ctx = plant.CreateDefaultContext()
    pr2.set_configuration(ctx, np.zeros(7))
    p_pan = plant.GetFrameByName("r_shoulder_pan_link").CalcPoseInWorld(ctx).translation()
    np.testing.assert_allclose(p_pan, [-0.05, -0.188, 0.7907 + torso], atol=1e-12)
    X_WR = plant.GetFrameByName(robot.WRIST_ROLL_LINK).CalcPoseInWorld(ctx)
    X_WG = pr2.grasp_frame.CalcPoseInWorld(ctx)
    # At q = 0 the arm points along +x: 0.1 + 0.4 + 0.321 m of links, then 0.18 m to G.
    np.testing.assert_allclose(X_WR.translation(), p_pan + [0.821, 0, 0], atol=1e-12)
    np.testing.assert_allclose(X_WR.inverse().multiply(X_WG).translation(), [0.18, 0, 0], atol=1e-12)


def test_torso_out_of_range_is_rejected():
    with pytest.raises(ValueError, match="torso"):
        make_plant(0.4)


def test_pads_are_compliant_hydroelastic_with_friction_and_sit_at_half_opening(finalized):
    diagram, plant, scene_graph, pr2 = finalized
    inspector = scene_graph.model_inspector()
    ctx = plant.CreateDefaultContext()
    opening = 0.06
    pr2.set_configuration(ctx, np.zeros(7), opening)
    X_GW = pr2.grasp_frame.CalcPoseInWorld(ctx).inverse()
    pads = 0
    for gid in inspector.GetAllGeometryIds(Role.kProximity):
        if not inspector.GetName(gid).endswith("pad_collision"):
            continue
        pads += 1
        props = inspector.GetProximityProperties(gid)
        assert props.HasProperty("hydroelastic", "compliance_type")
        assert 1e6 <= props.GetProperty("hydroelastic", "hydroelastic_modulus") <= 5e6
        assert props.GetProperty("material", "coulomb_friction").static_friction() == pytest.approx(1.0)
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        X_GP = X_GW.multiply(plant.EvalBodyPoseInWorld(ctx, body)).multiply(inspector.GetPoseInFrame(gid))
        box = inspector.GetShape(gid)
        assert isinstance(box, Box)
        # The inner face of each pad is at |y| = opening / 2, and the pad is centred on x_G = 0.
        inner = abs(X_GP.translation()[1]) - box.depth() / 2
        assert inner == pytest.approx(opening / 2, abs=1e-9)
        assert X_GP.translation()[0] == pytest.approx(0.0, abs=1e-9)
    assert pads == 2


def test_adjacent_links_filtered_but_hand_against_arm_checked(finalized):
    diagram, plant, scene_graph, pr2 = finalized
    inspector = scene_graph.model_inspector()
    names = {gid: inspector.GetName(gid) for gid in inspector.GetAllGeometryIds(Role.kProximity)}
    pairs = {frozenset((names[a].split("::")[-1], names[b].split("::")[-1]))
             for a, b in inspector.GetCollisionCandidates()}
    assert frozenset(("upper_arm_collision", "shoulder_lift_collision")) not in pairs
    assert frozenset(("forearm_housing_collision", "elbow_flex_collision")) not in pairs
    assert frozenset(("palm_collision", "wrist_flex_collision")) not in pairs
    assert frozenset(("l_pad_collision", "r_pad_collision")) not in pairs
    # Self-collisions that can really happen stay checked.
    assert frozenset(("palm_collision", "upper_arm_collision")) in pairs
    assert frozenset(("l_fingertip_collision", "torso_collision")) in pairs
    ctx = plant.CreateDefaultContext()
    query = plant.get_geometry_query_input_port()
    diag_ctx = diagram.CreateDefaultContext()
    plant_ctx = plant.GetMyMutableContextFromRoot(diag_ctx)
    for q in (np.zeros(7), robot.HOME_Q_ARM):
        pr2.set_configuration(plant_ctx, q)
        assert not query.Eval(plant_ctx).HasCollisions(), q


def test_gripper_boxes_match_design():
    boxes = {name: (lo, hi) for name, lo, hi in robot.gripper_boxes(0.085)}
    lo, hi = boxes["palm"]
    np.testing.assert_allclose(lo + robot.TOOL_OFFSET * np.array([1, 0, 0]), [0.04, -0.0755, -0.026])
    np.testing.assert_allclose(hi + robot.TOOL_OFFSET * np.array([1, 0, 0]), [0.138, 0.0755, 0.026])
    lo, hi = boxes["left_finger"]
    assert lo[1] == pytest.approx(0.0425) and hi[1] == pytest.approx(0.0755)
    assert boxes["right_finger"][1][1] == pytest.approx(-0.0425)


def test_polyline_samples_follow_the_polyline_with_smooth_ends():
    knots = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    t, q, v = polyline_samples(knots, 2.0, dt=0.001)
    np.testing.assert_allclose(q[0], knots[0])
    np.testing.assert_allclose(q[-1], knots[-1])
    np.testing.assert_allclose(v[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-12)
    # Every sample lies on one of the two edges.
    on_first = (np.abs(q[:, 1]) < 1e-12) & (q[:, 0] <= 1 + 1e-12)
    on_second = np.abs(q[:, 0] - 1.0) < 1e-12
    assert np.all(on_first | on_second)
    # Velocities integrate to the positions.
    np.testing.assert_allclose(np.cumsum(v[:-1] * np.diff(t)[:, None], axis=0)[-1], knots[-1], atol=5e-3)


def _hold_station(grip_force=robot.DEFAULT_GRIP_FORCE, box_width=None):
    """PR2 at home holding its pose by PD + counterbalance; optionally a fixed box between the pads."""
    builder, plant, scene_graph, pr2 = make_plant(grip_force=grip_force)
    if box_width is not None:
        tmp_builder, tmp_plant, _, tmp_pr2 = make_plant()
        tmp_plant.Finalize()
        tmp_ctx = tmp_plant.CreateDefaultContext()
        X_WG = tmp_pr2.grasp_frame.CalcPoseInWorld(tmp_ctx)
        from pydrake.geometry import AddRigidHydroelasticProperties, ProximityProperties

        props = ProximityProperties()
        AddRigidHydroelasticProperties(0.01, props)
        props.AddProperty("material", "coulomb_friction", CoulombFriction(0.6, 0.6))
        plant.RegisterCollisionGeometry(plant.world_body(), X_WG, Box(0.03, box_width, 0.06), "block", props)
    plant.Finalize()
    add_gravity_compensation(builder, plant, pr2)
    layout = add_desired_state_input(builder, plant, pr2)
    # Hold home; command the fingers fully closed.
    xd = np.concatenate([robot.HOME_Q_ARM, np.zeros(7), [0.0, 0.0]])
    source = builder.AddSystem(ConstantVectorSource(xd))
    builder.Connect(source.get_output_port(), layout.get_input_port())
    diagram = builder.Build()
    return diagram, plant, pr2


def test_arm_holds_its_pose_and_gripper_closes_fully_on_nothing():
    diagram, plant, pr2 = _hold_station()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(1.0)
    ctx = plant.GetMyContextFromRoot(simulator.get_context())
    # The counterbalance carries the arm, so the PD loop holds it to within a fraction of a degree.
    assert np.max(np.abs(pr2.arm_configuration(ctx) - robot.HOME_Q_ARM)) < math.radians(0.2)
    assert pr2.opening(ctx) < 1e-3
    q = plant.GetPositions(ctx)[pr2.finger_position_indices()]
    assert q[0] == pytest.approx(q[1], abs=1e-4)  # the coupler keeps the fingers symmetric


@pytest.mark.parametrize("grip_force", [20.0, 40.0])
def test_gripper_squeezes_with_the_configured_force(grip_force):
    diagram, plant, pr2 = _hold_station(grip_force=grip_force, box_width=0.05)
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.8)
    ctx = plant.GetMyContextFromRoot(simulator.get_context())
    assert pr2.opening(ctx) == pytest.approx(0.05, abs=0.002)  # stopped by the block
    results = plant.get_contact_results_output_port().Eval(ctx)
    squeeze = [abs(results.hydroelastic_contact_info(i).F_Ac_W().translational() @
                   plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName(robot.FINGER_BODIES[0])).rotation().col(1))
               for i in range(results.num_hydroelastic_contacts())]
    assert len(squeeze) == 2  # one compliant patch per pad
    for f in squeeze:
        assert f == pytest.approx(grip_force, rel=0.1)


def test_home_arm_is_out_of_the_head_cameras_view():
    from drake_grasp.scenario import Scenario, camera_pose

    scenario = Scenario()
    builder, plant, scene_graph, pr2 = make_plant(scenario.torso_height)
    plant.Finalize()
    ctx = plant.CreateDefaultContext()  # the default configuration is home
    np.testing.assert_allclose(pr2.arm_configuration(ctx), robot.HOME_Q_ARM)
    X_CW = np.linalg.inv(camera_pose(scenario))
    cam = scenario.camera
    inspector = scene_graph.model_inspector()
    arm_bodies = {plant.GetBodyByName(n, pr2.instance).index() for n in
                  ("r_upper_arm_roll_link", "r_elbow_flex_link", "r_forearm_roll_link", "r_wrist_flex_link",
                   "r_gripper_palm_link", "r_gripper_l_finger_link", "r_gripper_r_finger_link")}
    checked = 0
    for gid in inspector.GetAllGeometryIds(Role.kIllustration):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if body.index() not in arm_bodies:
            continue
        shape = inspector.GetShape(gid)
        half = (np.array([shape.width(), shape.depth(), shape.height()]) / 2 if isinstance(shape, Box)
                else np.array([shape.radius(), shape.radius(), shape.length() / 2]))
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        X_WS = plant.EvalBodyPoseInWorld(ctx, body).multiply(inspector.GetPoseInFrame(gid))
        p_C = (X_CW @ np.vstack([X_WS.multiply(corners.T), np.ones(8)]))[:3].T
        in_front = p_C[:, 2] > 0
        u = cam.focal_length_px * p_C[in_front, 0] / p_C[in_front, 2] + cam.width / 2
        v = cam.focal_length_px * p_C[in_front, 1] / p_C[in_front, 2] + cam.height / 2
        # No corner projects into the image (conservative enough for these small convex shapes).
        assert not np.any((u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)), inspector.GetName(gid)
        checked += 1
    assert checked >= 7
