"""Grasp quality -> probability of success (paper Fig. 5), measured in physics.

The original executed 490 GraspIt!-planned grasps on the real PR2 and mapped GraspIt!'s energy E to
``0.95 exp(-E^2 / (2 * 45^2))``. :func:`run_grasp_calibration` repeats the experiment in simulation:

* grasps come from the offline database (:mod:`drake_grasp.grasp_database`, planned on the fly if a
  model is not built yet) of the **training** models only (the test set stays unseen), stratified over
  the nominal quality so every part of the range is measured;
* each is executed by a **free-floating PR2 gripper**: the palm and finger bodies, their contact geometry
  (compliant hydroelastic pads) and the coupled finger motor are taken verbatim from
  ``models/pr2/pr2_right_arm.sdf``; six PD-controlled joints (three prismatic, three revolute about the
  grasp frame) replace the arm. The hand starts at the pregrasp (10 cm back along -x_G), approaches,
  closes with the grip-force limit, lifts 12 cm, moves 25 cm to the side and holds 1 s, like
  :class:`drake_grasp.executive.GraspExecutive`; the outcome is judged like
  :mod:`drake_grasp.execution` (object's lowest point >= 5 cm above the table and both fingers on it).
  Execution is exact (no pose error): the execution errors are Eq. 4's business;
* results are appended one JSON line per grasp to a work file, so an interrupted run resumes;
* the quality axis is binned, the success fraction per bin gets a 95% bootstrap interval, and the curve
  ``P(q) = a (1 - exp(-(q / s)^k))`` (``P(0) = 0``: a grasp the metric rejects is a failure) is
  fitted by maximum likelihood. ``models/calibration/grasps.json`` records the parameters, the raw data
  and how they were made; ``models/calibration/grasps.png`` is the plot.

Until that file exists :data:`PROVISIONAL` is used: the same curve with ``a = 0.9, s = 0.04, k = 1.5``,
chosen by hand so that the metric's typical good grasps (quality 0.05-0.1) map to 0.6-0.9 and
marginal ones (< 0.02) below 0.3. It is a placeholder, not a measurement.
"""

from __future__ import annotations

import dataclasses as dc
import functools
import hashlib
import json
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from drake_grasp import paths
from drake_grasp import robot as pr2_model

CALIBRATION_VERSION = 1


# ---------------------------------------------------------------------------------------------------
# The curve


@dc.dataclass(frozen=True)
class GraspCalibration:
    """Quality -> probability of success, ``P(q) = a (1 - exp(-(q / s)^k))`` for q > 0, 0 at q <= 0.

    Attributes
    ----------
    a, s, k : the curve's ceiling, quality scale and shape.
    source : where the parameters come from (a file path, or "provisional").
    """

    a: float
    s: float
    k: float
    source: str = ""

    def probability(self, quality) -> np.ndarray:
        """P(success) for qualities (any shape), in [0, a]."""
        q = np.asarray(quality, dtype=np.float64)
        p = self.a * (1.0 - np.exp(-np.power(np.maximum(q, 0.0) / self.s, self.k)))
        return np.where(q > 0, p, 0.0)

    __call__ = probability

    def digest(self) -> str:
        """Hash of the parameters (enters the database's confidence hash)."""
        text = json.dumps({"a": round(self.a, 9), "s": round(self.s, 9), "k": round(self.k, 9)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Hand-chosen placeholder until the physics calibration exists (see the module notes).
PROVISIONAL = GraspCalibration(0.9, 0.04, 1.5, "provisional")


def calibration_path() -> Path:
    """``models/calibration/grasps.json`` of the model database."""
    try:
        root = paths.models_dir()
    except FileNotFoundError:
        root = Path(paths.__file__).resolve().parent.parent / "models"
    return root / "calibration" / "grasps.json"


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, stamp: int) -> GraspCalibration:
    data = json.loads(Path(path).read_text())
    p = data["parameters"]
    return GraspCalibration(float(p["a"]), float(p["s"]), float(p["k"]), str(path))


def load_grasp_calibration(path: Path | None = None) -> GraspCalibration:
    """The committed calibration (``models/calibration/grasps.json``), else :data:`PROVISIONAL`."""
    path = Path(path) if path is not None else calibration_path()
    try:
        stamp = path.stat().st_mtime_ns
    except FileNotFoundError:
        return PROVISIONAL
    try:
        return _load_cached(str(path), stamp)
    except (OSError, ValueError, KeyError, TypeError):
        return PROVISIONAL


def success_probability(quality, calibration: GraspCalibration | None = None) -> np.ndarray:
    """P(success) of nominal qualities with the committed (or provisional) calibration."""
    return (calibration or load_grasp_calibration()).probability(quality)


def robust_probability(quality_perturbed, calibration: GraspCalibration | None = None) -> np.ndarray:
    """Eq. 4: ``sum_p P(q_p) w_p`` over the (N, 7) qualities of grasps and their perturbations."""
    from drake_grasp.core.perturbation import PERTURBATION_WEIGHTS

    q = np.asarray(quality_perturbed, dtype=np.float64).reshape(-1, 7)
    return success_probability(q, calibration) @ PERTURBATION_WEIGHTS


# ---------------------------------------------------------------------------------------------------
# The free-floating gripper


@dc.dataclass(frozen=True)
class FloatingGripperParams:
    """Motion, gains and timing of the free-floating gripper (SI units)."""

    grip_force: float = pr2_model.DEFAULT_GRIP_FORCE
    pregrasp_distance: float = 0.10
    lift_height: float = 0.12
    side_distance: float = 0.25
    side_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    approach_margin: float = 0.01
    kp_translation: float = 4000.0
    kd_translation: float = 150.0
    max_force: float = 200.0
    kp_rotation: float = 150.0
    kd_rotation: float = 5.0
    max_torque: float = 30.0
    settle: float = 0.3
    approach: float = 1.0
    close: float = 0.6
    grip_settle: float = 0.3
    lift: float = 1.0
    side: float = 1.5
    hold: float = 1.0
    time_step: float = 0.001


_GRIPPER_LINKS = ("r_wrist_roll_link", "r_gripper_palm_link", "r_gripper_l_finger_link", "r_gripper_r_finger_link")
_GRIPPER_JOINTS = ("r_gripper_palm_joint", "r_gripper_l_finger_joint", "r_gripper_r_finger_joint")
_DOFS = ("fg_x", "fg_y", "fg_z", "fg_rx", "fg_ry", "fg_rz")
_DRAKE_NS = "http://drake.mit.edu"
ET.register_namespace("drake", _DRAKE_NS)


@functools.lru_cache(maxsize=4)
def floating_gripper_sdf(params: FloatingGripperParams = FloatingGripperParams()) -> str:
    """SDFormat text of the free-floating gripper.

    The wrist roll link, palm and fingers (links, joints, collision geometry, contact properties, the
    grasp frame) are copied from the arm model; their poses are reset so that the wrist roll link frame
    is the model frame at zero joint positions. A chain of six PD-actuated joints (prismatic x, y, z,
    then revolute x, y, z about the grasp frame) carries the wrist.
    """
    arm = ET.parse(pr2_model.arm_sdf_path()).getroot().find("model")
    model = ET.Element("model", name="floating_gripper")
    for link in arm.findall("link"):
        if link.get("name") in _GRIPPER_LINKS:
            pose = link.find("pose")
            if pose is not None:
                pose.text = "0 0 0 0 0 0"
            model.append(link)
    for joint in arm.findall("joint"):
        if joint.get("name") in _GRIPPER_JOINTS:
            model.append(joint)
    for frame in arm.findall("frame"):
        if frame.get("name") == pr2_model.GRASP_FRAME:
            model.append(frame)
    group = ET.SubElement(model, f"{{{_DRAKE_NS}}}collision_filter_group", name="hand")
    for name in _GRIPPER_LINKS:
        ET.SubElement(group, f"{{{_DRAKE_NS}}}member").text = name
    ET.SubElement(group, f"{{{_DRAKE_NS}}}ignored_collision_filter_group").text = "hand"
    P = params
    parent = "fg_base"
    links = ["fg_base"] + [f"{d}_link" for d in _DOFS[:-1]]
    for name in links:
        link = ET.SubElement(model, "link", name=name)
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "mass").text = "0.05"
        inertia = ET.SubElement(inertial, "inertia")
        for tag in ("ixx", "iyy", "izz"):
            ET.SubElement(inertia, tag).text = "1e-5"
    for i, dof in enumerate(_DOFS):
        child = f"{dof}_link" if i < len(_DOFS) - 1 else "r_wrist_roll_link"
        prismatic = i < 3
        joint = ET.SubElement(model, "joint", name=dof, type="prismatic" if prismatic else "revolute")
        if not prismatic:  # rotate about the grasp frame, which the wrist frame carries 0.18 m ahead
            ET.SubElement(joint, "pose").text = f"{pr2_model.TOOL_OFFSET} 0 0 0 0 0"
        ET.SubElement(joint, "parent").text = parent
        ET.SubElement(joint, "child").text = child
        axis = ET.SubElement(joint, "axis")
        ET.SubElement(axis, "xyz").text = " ".join("1" if j == i % 3 else "0" for j in range(3))
        limit = ET.SubElement(axis, "limit")
        ET.SubElement(limit, "effort").text = str(P.max_force if prismatic else P.max_torque)
        kp, kd = (P.kp_translation, P.kd_translation) if prismatic else (P.kp_rotation, P.kd_rotation)
        ET.SubElement(joint, f"{{{_DRAKE_NS}}}controller_gains", p=str(kp), d=str(kd))
        parent = child
    root = ET.Element("sdf", version="1.9")
    root.append(model)
    return ET.tostring(root, encoding="unicode")


def _smooth(t, t0, t1, a, b):
    """Quintic blend from a to b over [t0, t1] (value and derivative), a, b (n,)."""
    from drake_grasp.control import smoothstep

    s, ds = smoothstep(np.clip((t - t0) / (t1 - t0), 0.0, 1.0))
    return a + s * (b - a), ds / (t1 - t0) * (b - a)


def simulate_grasp(model, X_OG, width: float, *, x: float = 0.65, y: float = 0.0, yaw: float = 0.0,
                   params: FloatingGripperParams = FloatingGripperParams(), meshcat=None) -> dict:
    """Execute one grasp with the free-floating gripper on a database model standing on the table.

    Parameters
    ----------
    model : ObjectModel or str
    X_OG : (4, 4) grasp in the model frame.
    width : opening the grasp needs (m); the approach opens ``params.approach_margin`` wider.
    x, y, yaw : the object's placement on the default scenario's table.

    Returns
    -------
    dict
        ``success``, ``reason`` ("" / "missed" / "dropped"), ``lift_height`` (m, lowest point above the
        table at the end), ``max_lift_height``, ``held`` (both fingers touch at the end), ``wall_s``.
    """
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial

    from drake_grasp.object_models import get_model
    from drake_grasp.scenario import load_scenario
    from drake_grasp.scene import add_table

    if isinstance(model, str):
        model = get_model(model)
    P = params
    start = time.perf_counter()
    scenario = load_scenario()
    table_z = scenario.table.height
    X_WO = RigidTransform(RollPitchYaw(0, 0, yaw), [x, y, table_z]).GetAsMatrix4()
    X_WG = X_WO @ np.asarray(X_OG, float)
    R_WG = X_WG[:3, :3]
    # The chain's base frame F is the wrist frame at the pregrasp (G 0.18 m ahead of it).
    p_WG_pre = X_WG[:3, 3] - P.pregrasp_distance * R_WG[:, 0]
    X_WF = np.eye(4)
    X_WF[:3, :3] = R_WG
    X_WF[:3, 3] = p_WG_pre - pr2_model.TOOL_OFFSET * R_WG[:, 0]

    builder = DiagramBuilder()
    config = MultibodyPlantConfig(time_step=P.time_step, contact_model="hydroelastic_with_fallback",
                                  discrete_contact_approximation="lagged")
    plant, scene_graph = AddMultibodyPlant(config, builder)
    parser = Parser(plant)
    (hand,) = parser.AddModelsFromString(floating_gripper_sdf(P), "sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("fg_base", hand), RigidTransform(X_WF))
    add_table(plant, scenario)
    (obj,) = parser.AddModels(str(model.sdf_path))
    body = plant.get_body(plant.GetBodyIndices(obj)[0])
    X_release = X_WO.copy()
    X_release[2, 3] += 0.001
    plant.SetDefaultFloatingBaseBodyPose(body, RigidTransform(X_release))
    left = plant.GetJointByName(pr2_model.LEFT_FINGER_JOINT, hand)
    right = plant.GetJointByName(pr2_model.RIGHT_FINGER_JOINT, hand)
    plant.AddCouplerConstraint(joint0=right, joint1=left, gear_ratio=1.0, offset=0.0)
    plant.GetJointActuatorByName(pr2_model.LEFT_FINGER_JOINT, hand).set_effort_limit(2.0 * P.grip_force)
    plant.set_gravity_enabled(hand, False)  # the arm carries the hand; the payload is left to the PD
    plant.Finalize()

    # Desired state of the actuated joints, in actuator order.
    names = [plant.get_joint_actuator(i).joint().name() for i in plant.GetJointActuatorIndices(hand)]
    open_half = min(width + P.approach_margin, pr2_model.MAX_OPENING) / 2
    t_app = P.settle
    t_close = t_app + P.approach
    t_lift = t_close + P.close + P.grip_settle
    t_side = t_lift + P.lift
    t_end = t_side + P.side + P.hold
    up_F = R_WG.T @ np.array([0.0, 0.0, P.lift_height])
    side_F = R_WG.T @ (np.asarray(P.side_direction, float) * P.side_distance)
    times = np.arange(0.0, t_end + 1e-9, 0.02)
    q_d = np.zeros((len(names), len(times)))
    v_d = np.zeros_like(q_d)
    for k, t in enumerate(times):
        p = np.zeros(3)
        v = np.zeros(3)
        a, da = _smooth(t, t_app, t_close, np.zeros(3), np.array([P.pregrasp_distance, 0, 0]))
        p, v = a, da
        b, db = _smooth(t, t_lift, t_side, np.zeros(3), up_F)
        c, dc_ = _smooth(t, t_side, t_side + P.side, np.zeros(3), side_F)
        p, v = p + b + c, v + db + dc_
        f, df = _smooth(t, t_close, t_close + P.close, np.array([open_half]), np.array([0.0]))
        for i, name in enumerate(names):
            if name in _DOFS[:3]:
                q_d[i, k], v_d[i, k] = p[_DOFS.index(name)], v[_DOFS.index(name)]
            elif name == pr2_model.LEFT_FINGER_JOINT:
                q_d[i, k], v_d[i, k] = f[0], df[0]
    state = PiecewisePolynomial.CubicHermite(times, np.vstack([q_d, v_d]), np.vstack([v_d, np.zeros_like(v_d)]))
    source = builder.AddSystem(TrajectorySource(state))
    builder.Connect(source.get_output_port(), plant.get_desired_state_input_port(hand))
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    left.set_translation(plant_context, open_half)
    right.set_translation(plant_context, open_half)

    vertices = np.asarray(model.load_mesh().vertices)
    pad_bodies = {plant.GetBodyByName(n, hand).index() for n in pr2_model.FINGER_BODIES}
    left_i, right_i = (plant.GetBodyByName(n, hand).index() for n in pr2_model.FINGER_BODIES)

    def lowest() -> float:
        X = plant.EvalBodyPoseInWorld(plant_context, body).GetAsMatrix4()
        return float(np.min(vertices @ X[:3, :3].T[:, 2] + X[2, 3]) - table_z)

    def fingers_touching() -> tuple[bool, bool]:
        results = plant.get_contact_results_output_port().Eval(plant_context)
        inspector = plant.get_geometry_query_input_port().Eval(plant_context).inspector()
        touching = set()
        o = body.index()
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pair = (info.bodyA_index(), info.bodyB_index())
            if o in pair:
                touching.update(set(pair) & pad_bodies)
        for i in range(results.num_hydroelastic_contacts()):
            s = results.hydroelastic_contact_info(i).contact_surface()
            pair = tuple(plant.GetBodyFromFrameId(inspector.GetFrameId(g)).index() for g in (s.id_M(), s.id_N()))
            if o in pair:
                touching.update(set(pair) & pad_bodies)
        return left_i in touching, right_i in touching

    if meshcat is not None:
        meshcat.StartRecording()
    simulator.Initialize()
    max_lift = 0.0
    t = t_lift
    simulator.AdvanceTo(t_lift)
    while t < t_end - 1e-9:
        t = min(t_end, t + 0.1)
        simulator.AdvanceTo(t)
        max_lift = max(max_lift, lowest())
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    lift = lowest()
    held = all(fingers_touching())
    success = bool(lift >= 0.05 and held)
    reason = "" if success else ("dropped" if max_lift >= 0.02 else "missed")
    return {"success": success, "reason": reason, "lift_height": round(lift, 5), "max_lift_height": round(max_lift, 5),
            "held": bool(held), "wall_s": round(time.perf_counter() - start, 3)}
