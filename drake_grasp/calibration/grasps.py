"""Grasp quality -> probability of success (paper Fig. 5), measured in physics.

The original executed 490 GraspIt!-planned grasps on the real PR2 and mapped GraspIt!'s energy E to
``0.95 exp(-E^2 / (2 * 45^2))``. :func:`run_grasp_calibration` repeats the experiment in simulation:

* grasps come from the offline database (:mod:`drake_grasp.planning.grasp_database`, planned on the fly if a
  model is not built yet) of the **training** models only (the test set stays unseen), stratified over
  the nominal quality so every part of the range is measured;
* each is executed, as ``drake-grasp calibrate grasps`` does by default (``executor="station"``,
  ``errors="pr2"``; the committed curve), by the **PR2 arm through the station** in the error model's world (:mod:`drake_grasp.errors`): the object is placed at a known pose,
  turned so the approach points away from the right shoulder (:func:`station_yaw`), the grasp is commanded
  at that true pose (the experimenter's placement, so the camera error changes only the perceived scene,
  while the encoder offsets, friction and mass draws apply), the IK filter decides feasibility (infeasible
  grasps are recorded apart, never fitted) and the executive runs it. ``executor="floating"`` uses a
  **free-floating PR2 gripper** instead: the palm and finger bodies, their contact geometry (compliant
  hydroelastic pads) and the coupled finger motor are taken verbatim from ``models/pr2/pr2_right_arm.sdf``;
  six PD-controlled joints (three prismatic, three revolute about the grasp frame) replace the arm. The
  hand starts at the pregrasp (10 cm back along -x_G), approaches, closes with the grip-force limit, lifts
  12 cm, moves 25 cm to the side and holds, like :class:`drake_grasp.execution.executive.GraspExecutive`
  (faster, at a 2 ms step: :data:`CALIBRATION_GRIPPER`), with exact execution. Either way the outcome is
  judged like :mod:`drake_grasp.execution.run` (object's lowest point >= 5 cm above the table and both
  fingers on it), and Eq. 4's perturbations stay the model of the execution error on top of the curve;
* results are appended one JSON line per grasp to a work file, so an interrupted run resumes;
* the quality axis is binned, the success fraction per bin gets a 95% bootstrap interval, and the logistic
  ``P(q) = a / (1 + exp(-(q - m) / s))`` over q > 0 is fitted by maximum likelihood; ``P(q <= 0) = 0`` by
  definition (a grasp the metric rejects counts as a failure: a miss must score 0, and Eq. 4 relies on it to
  prefer grasps whose perturbations stay valid; the measured success rate of rejected grasps is reported
  alongside). ``models/calibration/grasps.json`` records the parameters, the raw data
  and how they were made; ``models/calibration/grasps.png`` is the plot.

Until that file exists :data:`PROVISIONAL` is used: the same curve with ``a = 0.95, m = 0.03, s = 0.01``,
chosen by hand (the ceiling is the original curve's 0.95) so that the metric's typical good grasps (quality
0.05-0.1) map to 0.84-0.95 and marginal ones (< 0.01) below 0.12. It is a placeholder, not a measurement.
"""

from __future__ import annotations

import dataclasses as dc
import functools
import hashlib
import json
import math
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from drake_grasp import paths
from drake_grasp.curves import GraspCalibration, grasp_calibration_path as calibration_path
from drake_grasp.execution import robot as pr2_model

CALIBRATION_VERSION = 2  # 2: the station's object faces its grasp to the arm (station_yaw)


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


#: The calibration's gripper: the same motions, faster, at a 2 ms step (4-6x fewer wall seconds; on the
#: grasps compared the outcome and the final lift height agreed with the 1 ms executive timing).
CALIBRATION_GRIPPER = FloatingGripperParams(time_step=0.002, settle=0.2, approach=0.6, close=0.5, grip_settle=0.2,
                                            lift=0.8, side=1.0, hold=0.5)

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
    from drake_grasp.execution.control import smoothstep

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

    from drake_grasp.objects.models import get_model
    from drake_grasp.scenario import load_scenario
    from drake_grasp.world import add_table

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


# ---------------------------------------------------------------------------------------------------
# The experiment


def calibration_grasps(models: list[str] | None = None, n_grasps: int = 440, n_bins: int = 10,
                       zero_fraction: float = 0.08, seed: int = 0) -> list[dict]:
    """Database grasps of the training models to execute, stratified over the nominal quality.

    The positive qualities of the pooled grasps are cut into ``n_bins`` quantile bins and the same
    number of grasps is drawn from each (round robin over the models, so every model contributes);
    ``zero_fraction`` of the grasps have quality 0 (rejected by the metric for anything but the table,
    whose pregrasp would start the hand inside it).

    Returns
    -------
    list of dict
        ``id`` ("model:index"), ``model``, ``index`` (row in the model's database file), ``quality``,
        ``robust_quality``, ``width``, ``X_OG`` (16 floats, row-major).
    """
    from drake_grasp.planning.grasp_database import load_model_grasps
    from drake_grasp.planning.grasp_quality import GraspQualityEvaluator, TABLE
    from drake_grasp.objects.models import get_model, train_set

    rng = np.random.default_rng(seed)
    names = sorted(models) if models is not None else train_set()
    pool = []
    for name in names:
        g = load_model_grasps(name)
        for i in range(len(g)):
            pool.append((name, i, float(g.quality[i]), float(g.robust_quality[i]), float(g.width[i]), g.X_OG[i]))
    if not pool:
        raise ValueError("no database grasps for the calibration models; build the database first")
    q = np.array([p[2] for p in pool])
    positive = np.flatnonzero(q > 0)
    zero = np.flatnonzero(q <= 0)
    if len(zero):  # no grasp whose pregrasp is in the table: the simulation would start in collision
        keep = []
        for name in sorted({pool[i][0] for i in zero}):
            idx = [i for i in zero if pool[i][0] == name]
            ev = GraspQualityEvaluator.from_model(get_model(name))
            _, d = ev.evaluate(np.array([pool[i][5] for i in idx]), np.array([pool[i][4] for i in idx]),
                               return_details=True)
            keep += [i for i, r in zip(idx, d["reason"]) if r != TABLE]
        zero = np.array(sorted(keep), dtype=int)
    n_zero = min(len(zero), int(round(zero_fraction * n_grasps)))
    n_pos = n_grasps - n_zero
    edges = np.quantile(q[positive], np.linspace(0, 1, n_bins + 1))
    which = np.clip(np.searchsorted(edges, q[positive], side="right") - 1, 0, n_bins - 1)
    chosen = []
    per_bin = [n_pos // n_bins + (1 if b < n_pos % n_bins else 0) for b in range(n_bins)]
    for b in range(n_bins):
        members = positive[which == b]
        by_model: dict[str, list[int]] = {}
        for i in rng.permutation(members):
            by_model.setdefault(pool[i][0], []).append(int(i))
        order = sorted(by_model)
        rng.shuffle(order)
        picked = []
        while len(picked) < per_bin[b] and any(by_model[m] for m in order):
            for m in order:
                if by_model[m] and len(picked) < per_bin[b]:
                    picked.append(by_model[m].pop())
        chosen += picked
    chosen += [int(i) for i in rng.choice(zero, n_zero, replace=False)] if n_zero else []
    out = []
    for i in sorted(chosen, key=lambda i: (pool[i][0], pool[i][1])):
        name, idx, qual, rob, width, X = pool[i]
        out.append({"id": f"{name}:{idx}", "model": name, "index": idx, "quality": qual, "robust_quality": rob,
                    "width": width, "X_OG": [float(v) for v in np.asarray(X).reshape(-1)]})
    return out


def _execute(item: dict, params: FloatingGripperParams) -> dict:
    """Run one calibration grasp (the unit of work of a dask worker)."""
    X = np.asarray(item["X_OG"], float).reshape(4, 4)
    try:
        result = simulate_grasp(item["model"], X, item["width"], params=params)
    except Exception as exc:  # a simulation failure is recorded, not fatal for the whole run
        result = {"success": False, "reason": f"error: {type(exc).__name__}: {exc}", "lift_height": 0.0,
                  "max_lift_height": 0.0, "held": False, "wall_s": 0.0}
    return {"id": item["id"], "model": item["model"], "index": item["index"], "quality": item["quality"],
            "robust_quality": item["robust_quality"], **result}


#: Where the station places a calibration object (in front of the right arm, as the floating gripper does).
STATION_POSE = (0.65, -0.05)
#: The right shoulder's pan axis on the table plane (robot base = world): the PR2's shoulder pan joint at
#: (-0.05, -0.188) in the base footprint (``robot.p_BT_TORSO_DOWN`` and its note).
SHOULDER_XY = (-0.05, -0.188)
#: Random turn of the object about the yaw that faces its grasp to the arm (rad): the approaches vary
#: over the arm's comfortable range instead of all coming straight from the shoulder.
YAW_JITTER = np.radians(35.0)


def station_yaw(X_OG, seed: int) -> float:
    """The object's yaw at :data:`STATION_POSE` for one calibration grasp: turned so that the grasp's
    approach (``+x_G``), seen from above, points away from the right shoulder -- as an experimenter places
    an object so that the grasp under test is one the arm can make -- plus a jitter drawn from ``seed``
    within +-:data:`YAW_JITTER`. A top grasp (approach within 15 degrees of vertical) gets a uniform yaw.

    A uniform yaw leaves over half the grasps unreachable (approached from behind the object), so the
    executions would be the reachable half only, biased towards easy side grasps.

    Parameters
    ----------
    X_OG : (4, 4) or (16,) array, the grasp in the object frame.
    seed : the jitter's seed (the calibration uses a hash of the grasp's id).

    Returns
    -------
    float: the yaw (rad) in (-pi, pi].
    """
    rng = np.random.default_rng(seed)
    approach = np.asarray(X_OG, float).reshape(4, 4)[:3, 0]
    horizontal = float(np.hypot(approach[0], approach[1]))
    if horizontal < np.sin(np.radians(15.0)):
        return float(rng.uniform(-np.pi, np.pi))
    away = np.arctan2(STATION_POSE[1] - SHOULDER_XY[1], STATION_POSE[0] - SHOULDER_XY[0])
    yaw = away - np.arctan2(approach[1], approach[0]) + rng.uniform(-YAW_JITTER, YAW_JITTER)
    return float(np.arctan2(np.sin(yaw), np.cos(yaw)))


def _execute_in_station(item: dict, errors: dict | None = None) -> dict:
    """Run one calibration grasp with the PR2 arm through the station: the model at :data:`STATION_POSE`
    turned by :func:`station_yaw`, the grasp given in the world, under the error model ``errors`` (a
    :class:`~drake_grasp.scenario.ErrorModel` as a dict; exact when None). A grasp the arm cannot reach is
    recorded as ``feasible: False`` and left out of the fit."""
    import zlib

    from drake_grasp.core import GraspSet
    from drake_grasp.scenario import ErrorModel, ObjectPlacement, load_scenario
    from drake_grasp.station import execute_grasps

    seed = zlib.crc32(item["id"].encode())
    yaw = station_yaw(item["X_OG"], seed)
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=item["model"], x=STATION_POSE[0], y=STATION_POSE[1], yaw=yaw)]
    scenario.seed = int(seed % (2**31 - 1))
    if errors:
        scenario.errors = ErrorModel(**errors)
    c, s = np.cos(yaw), np.sin(yaw)
    X_WO = np.eye(4)
    X_WO[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    X_WO[:3, 3] = [STATION_POSE[0], STATION_POSE[1], scenario.table.height]
    X_WG = X_WO @ np.asarray(item["X_OG"], float).reshape(4, 4)
    report = execute_grasps(scenario, GraspSet(X_WG, item["width"], 1.0, item["model"]))
    attempt = report.attempts[0] if report.attempts else None
    return {"id": item["id"], "model": item["model"], "index": item["index"], "quality": item["quality"],
            "robust_quality": item["robust_quality"], "feasible": attempt is not None,
            "success": bool(report.success), "reason": report.reason,
            "lift_height": attempt.lift_height if attempt else 0.0, "held": attempt.held if attempt else False,
            "wall_s": report.timings["wall_s"], "errors": report.errors}


def default_work_file(tag: str) -> Path:
    path = paths.cache_dir() / "grasp_calibration"
    path.mkdir(parents=True, exist_ok=True)
    return path / f"{tag}.jsonl"


def fit_curve(quality, success, start: GraspCalibration | None = None) -> GraspCalibration:
    """Maximum-likelihood fit of the logistic ``P(q) = a / (1 + exp(-(q - m) / s))`` to the outcomes of the
    grasps with q > 0 (bounded: ``a`` in [0.05, 0.999], ``m`` in [-0.2, 0.3], ``s`` in [1e-4, 0.2]), from
    nine starting points, or from ``start`` alone (a refit near a known fit, e.g. of a bootstrap resample)."""
    from scipy.optimize import minimize

    q = np.asarray(quality, float)
    y = np.asarray(success, float)
    m = q > 0
    q, y = q[m], y[m]

    def nll(theta):
        a, mid, s = theta[0], theta[1], np.exp(theta[2])
        with np.errstate(over="ignore"):  # exp -> inf far below the midpoint: P -> 0, as it should
            p = np.clip(a / (1.0 + np.exp(-(q - mid) / s)), 1e-9, 1 - 1e-9)
        return -np.sum(y * np.log(p) + (1 - y) * np.log(1 - p))

    bounds = [(0.05, 0.999), (-0.2, 0.3), (np.log(1e-4), np.log(0.2))]
    if start is not None:
        starts = [[float(np.clip(start.a, 0.05, 0.999)), float(np.clip(start.m, -0.2, 0.3)),
                   float(np.log(np.clip(start.s, 1e-4, 0.2)))]]
    else:
        starts = [[min(0.99, max(0.1, y.mean())), float(np.clip(m0, -0.2, 0.3)), np.log(s0)]
                  for m0 in np.quantile(q, [0.1, 0.5]).tolist() + [-0.02] for s0 in (0.003, 0.01, 0.03)]
    best = None
    for x0 in starts:
        r = minimize(nll, x0, method="L-BFGS-B", bounds=bounds)
        if best is None or r.fun < best.fun:
            best = r
    return GraspCalibration(float(best.x[0]), float(best.x[1]), float(np.exp(best.x[2])), "fit")


def binned(quality, success, n_bins: int = 10, n_boot: int = 2000, seed: int = 0) -> list[dict]:
    """Success fraction per quality bin (q = 0 alone, then quantile bins of q > 0) with 95% bootstrap CIs."""
    rng = np.random.default_rng(seed)
    q = np.asarray(quality, float)
    y = np.asarray(success, float)
    rows = []
    groups = [np.flatnonzero(q <= 0)]
    pos = np.flatnonzero(q > 0)
    if len(pos):
        edges = np.quantile(q[pos], np.linspace(0, 1, n_bins + 1))
        which = np.clip(np.searchsorted(edges, q[pos], side="right") - 1, 0, n_bins - 1)
        groups += [pos[which == b] for b in range(n_bins)]
    for g in groups:
        if len(g) == 0:
            continue
        boot = rng.choice(y[g], (n_boot, len(g)), replace=True).mean(axis=1)
        rows.append({"q_low": float(q[g].min()), "q_high": float(q[g].max()), "q_mean": float(q[g].mean()),
                     "n": int(len(g)), "success_rate": float(y[g].mean()),
                     "ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))]})
    return rows


def curve_band(quality, success, q_grid, *, resamples: int = 200, seed: int = 0,
               level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise bootstrap band of the fitted curve: the executions are resampled with replacement, the
    logistic refitted (:func:`fit_curve`, started at the fit to all executions) on each resample, and the
    band is the central ``level`` of the refitted curves at each of ``q_grid`` (shape (G,)). Returns
    (low, high), each (G,)."""
    q = np.asarray(quality, float)
    y = np.asarray(success, bool)
    grid = np.asarray(q_grid, float)
    rng = np.random.default_rng(seed)
    full = fit_curve(q, y)
    curves_ = np.empty((resamples, len(grid)))
    for i in range(resamples):
        pick = rng.integers(0, len(q), len(q))
        curves_[i] = fit_curve(q[pick], y[pick], start=full).probability(grid)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(curves_, [tail, 100 - tail], axis=0)
    return low, high


def flatness_test(quality, success, calibration: GraspCalibration) -> dict:
    """Likelihood-ratio test of the fitted curve against a constant success rate, on the executions with
    q > 0 (where the curve is fitted): ``deviance`` = 2 (log L_fit - log L_const), chi-square with 2 degrees
    of freedom (the curve's 3 parameters against the constant's 1), its ``p_value``, and both log losses."""
    from scipy.stats import chi2

    q = np.asarray(quality, float)
    y = np.asarray(success, bool)
    keep = q > 0
    q, y = q[keep], y[keep]
    if not len(q):
        raise ValueError("no execution with q > 0 to test")
    p_fit = np.clip(calibration.probability(q), 1e-12, 1 - 1e-12)
    rate = float(np.clip(y.mean(), 1e-12, 1 - 1e-12))
    ll_fit = float(np.sum(np.where(y, np.log(p_fit), np.log1p(-p_fit))))
    ll_const = float(np.sum(np.where(y, np.log(rate), np.log1p(-rate))))
    deviance = max(0.0, 2.0 * (ll_fit - ll_const))
    return {"n": int(len(q)), "log_loss_fit": -ll_fit / len(q), "log_loss_constant": -ll_const / len(q),
            "deviance": deviance, "p_value": float(chi2.sf(deviance, 2))}


#: How many qualities, evenly spaced in (0, largest executed quality], the stored band (``band95`` in
#: ``grasps.json``) is evaluated at.
BAND_GRID = 40


def fit_checks(raw: list[dict], calibration: GraspCalibration, *, resamples: int = 200, seed: int = 0) -> dict:
    """What ``grasps.json`` stores beside the fit: the refit bootstrap band (:func:`curve_band`) on
    :data:`BAND_GRID` qualities in (0, max q] and the likelihood-ratio test against a constant
    (:func:`flatness_test`), both from the executed rows ``raw`` (``quality``, ``success``; rows with
    ``feasible`` false are left out) as stored, so the file's own rows reproduce them."""
    rows = [r for r in raw if r.get("feasible", True)]
    if not rows:
        raise ValueError("no executed row to check the fit on")
    q = np.array([r["quality"] for r in rows], float)
    y = np.array([bool(r["success"]) for r in rows])
    grid = np.linspace(0.0, max(float(q.max()), 1e-3), BAND_GRID + 1)[1:]
    low, high = curve_band(q, y, grid, resamples=resamples, seed=seed)
    return {"band95": {"quality": [_stored(v) for v in grid], "low": [_stored(v) for v in low],
                       "high": [_stored(v) for v in high], "resamples": resamples, "seed": seed},
            "flatness": {k: (_stored(v) if isinstance(v, float) else v)
                         for k, v in flatness_test(q, y, calibration).items()}}


def _stored(v: float) -> float:
    """A float as stored: at least 6 decimals and 7 significant digits (epsilons of 1e-5 keep theirs)."""
    if v == 0 or not math.isfinite(v):
        return v
    return round(v, max(6, 6 - math.floor(math.log10(abs(v)))))


def plot_calibration(result: dict, path: Path) -> None:
    """Fig. 5-style plot: binned success rates with 95% bootstrap bars, the fitted curve with a refit
    bootstrap band (:func:`curve_band`) and its likelihood-ratio test against a constant
    (:func:`flatness_test`), both from ``result["raw"]`` when present."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = result["bins"]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for group, colour, label in ((True, "tab:red", "q = 0, rejected by the metric (95% bootstrap CI)"),
                                 (False, "tab:blue", "q > 0 (95% bootstrap CI)")):
        sel = [b for b in bins if (b["q_high"] <= 0) == group]
        if not sel:
            continue
        x = np.array([b["q_mean"] for b in sel])
        r = np.array([b["success_rate"] for b in sel])
        lo = np.array([b["ci95"][0] for b in sel])
        hi = np.array([b["ci95"][1] for b in sel])
        ax.errorbar(x, r, yerr=[r - lo, hi - r], fmt="o" if group else "o-", color=colour, capsize=3,
                    label="simulated success, " + label)
    p = result["parameters"]
    cal = GraspCalibration(p["a"], p["m"], p["s"])
    q_max = max(b["q_high"] for b in bins)
    qq = np.linspace(0, max(q_max, 1e-3) * 1.05, 300)[1:]
    sign = "-" if p["m"] >= 0 else "+"
    fit_label = f"fit: P = {p['a']:.3f} / (1 + exp(-(q {sign} {abs(p['m']):.4f}) / {p['s']:.4f})), q > 0"
    checks = {k: result[k] for k in ("band95", "flatness") if k in result}
    if len(checks) < 2:  # both stored, or both from the rows (none without an executed row)
        feasible = any(r.get("feasible", True) for r in result.get("raw", []))
        checks = fit_checks(result["raw"], cal) if feasible else {}
    if checks:
        band = checks["band95"]
        ax.fill_between(band["quality"], band["low"], band["high"], color="0.8",
                        label="fit: 95% bootstrap band (refitted)")
        fit_label += f"; against a constant: p = {checks['flatness']['p_value']:.2g}"
    ax.plot(qq, cal.probability(qq), "k-", label=fit_label)
    ax.plot([0], [0], "ks", label="model: P(0) = 0 by definition")
    ax.set_xlabel("grasp quality q (Ferrari-Canny epsilon with penalties)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Grasp quality -> success ({result['n_grasps']} executions, {len(result['models'])} models)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_grasp_calibration(models: list[str] | None = None, n_grasps: int = 440, *, workers: int = 1,
                          scheduler: str | None = None, progress: bool = True, seed: int = 0,
                          params: FloatingGripperParams = CALIBRATION_GRIPPER, n_bins: int = 10,
                          work_file: Path | None = None, out_dir: Path | None = None, write: bool = True,
                          executor: str = "floating", errors=None, min_executions: int = 0) -> dict:
    """Execute database grasps of the training models in physics and fit quality -> success (Fig. 5).

    Parameters
    ----------
    models : default :func:`~drake_grasp.objects.models.train_set` (never the test set).
    n_grasps : grasps sampled. Every one is executed by the floating gripper; through the station those the
        arm cannot reach are recorded apart (about 30 %), so 700 give about the paper's 490 executions.
    workers : parallel simulations (a dask LocalCluster when > 1); ``scheduler`` uses an existing cluster.
    work_file : JSON lines of finished executions; an interrupted run resumes from it. Default under the
        cache directory, named after the grasp sample and the gripper parameters.
    out_dir : where ``grasps.json`` and ``grasps.png`` go (default ``models/calibration``).
    write : write the JSON and the plot.
    executor : ``"floating"`` (the free-floating gripper, exact; this function's default, kept for the API)
        or ``"station"`` (the PR2 arm through the station, the ``calibrate grasps`` command's default, in the
        ``pr2`` errors' world; as the paper executed on the real robot, grasps the arm cannot reach are
        recorded apart and left out of the fit).
    errors : with the station, the world's :class:`~drake_grasp.scenario.ErrorModel` (default exact).
    min_executions : when fewer of the sampled grasps could be executed (the arm could not reach the rest),
        further stratified samples (the next seeds, grasps not yet drawn) are executed until this many were
        (at most five rounds): the paper's 490 is a count of executions, not of samples.

    Returns
    -------
    dict
        What ``grasps.json`` holds: ``kind``, ``parameters`` {a, m, s}, ``bins``, ``raw``, ``method``, ...
    """
    from drake_grasp.jobs import run_jobs
    from drake_grasp.planning.grasp_quality import QualityParams

    if executor not in ("floating", "station"):
        raise ValueError(f"executor must be 'floating' or 'station', got {executor!r}")
    items = calibration_grasps(models, n_grasps, n_bins, seed=seed)
    # Keyed by the grasps themselves (not only their ids: a rebuilt database reuses "model:index"), the
    # gripper parameters and the PR2 model files, so a resumed run never mixes in stale executions.
    identity = {"grasps": items, "params": dc.asdict(params), "robot": pr2_model.model_digest(),
                "version": CALIBRATION_VERSION}
    if executor == "station":
        from drake_grasp.experiments.trials import execution_key

        errors = dc.asdict(errors) if errors is not None else None
        identity = {"grasps": items, "station": execution_key(), "errors": errors, "version": CALIBRATION_VERSION,
                    "placement": [STATION_POSE, SHOULDER_XY, float(YAW_JITTER)]}
    tag = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]
    work = Path(work_file) if work_file is not None else default_work_file(f"{executor}-{tag}")
    function, kwargs = (_execute, {"params": params}) if executor == "floating" else \
        (_execute_in_station, {"errors": errors})
    executed = run_jobs(function, items, work, key=lambda item: item["id"], key_field="id", kwargs=kwargs,
                        workers=workers, scheduler=scheduler, progress=progress, desc="grasp calibration")
    for round_ in range(1, 6):
        n_feasible = sum(1 for r in executed if r.get("feasible", True))
        if n_feasible >= min_executions:
            break
        # Top up with a fresh stratified sample, sized by the feasible fraction so far (with a margin).
        fraction = max(n_feasible / max(len(executed), 1), 0.2)
        n_more = max(2 * n_bins, int(np.ceil(1.2 * (min_executions - n_feasible) / fraction)))
        drawn = {item["id"] for item in items}
        more = [i for i in calibration_grasps(models, n_more, n_bins, seed=seed + round_) if i["id"] not in drawn]
        items += more
        executed += run_jobs(function, more, work, key=lambda item: item["id"], key_field="id", kwargs=kwargs,
                             workers=workers, scheduler=scheduler, progress=progress,
                             desc=f"grasp calibration, top-up {round_}")
    raw = [r for r in executed if r.get("feasible", True)]
    if not raw:
        raise ValueError("none of the calibration grasps could be executed")
    q = np.array([r["quality"] for r in raw])
    y = np.array([bool(r["success"]) for r in raw])
    cal = fit_curve(q, y)
    result = {
        "kind": "logistic: a / (1 + exp(-(q - m) / s)) for q > 0, 0 for q <= 0",
        "version": CALIBRATION_VERSION,
        "parameters": {"a": cal.a, "m": cal.m, "s": cal.s},
        "n_grasps": len(raw),
        "n_infeasible": len(executed) - len(raw),
        "n_sampled": len(executed),
        "success_rate": float(y.mean()),
        "success_rate_q0": float(y[q <= 0].mean()) if (q <= 0).any() else None,
        "models": sorted({r["model"] for r in raw}),
        "bins": binned(q, y, n_bins, seed=seed),
        "method": {
            "grasps": "offline database grasps of the training models, stratified over the nominal quality "
                      f"({n_bins} quantile bins of q > 0, plus grasps with q = 0), seed {seed}"
                      + (f"; topped up with further samples (seeds {seed + 1}, ...) until at least {min_executions} "
                         "were executed" if min_executions else ""),
            "execution": ("free-floating PR2 gripper (palm, fingers, pads and finger motor from "
                          "models/pr2/pr2_right_arm.sdf) on six PD joints; pregrasp 10 cm back, approach, close "
                          "with the grip-force limit, lift 12 cm, move 25 cm to the side, hold; exact "
                          "execution (perturbations are Eq. 4's part); timing and step in gripper_params")
                         if executor == "floating" else
                         ("the PR2 arm through the station (drake_grasp.station.execute_grasps): the model at "
                          f"{STATION_POSE} turned by station_yaw (the grasp's approach away from the right shoulder "
                          f"at {SHOULDER_XY}, +-{np.degrees(YAW_JITTER):.0f} degrees; top grasps any yaw), the grasp "
                          "given in the world, IK "
                          f"filter against the perceived world, PR2 executive; errors: {errors or 'exact'}; grasps "
                          "the arm cannot reach recorded apart (n_infeasible) and not fitted"),
            "success": "object's lowest point >= 5 cm above the table and both fingers on it at the end",
            "fit": "maximum likelihood over the grasps with q > 0 (L-BFGS-B, bounded, several starts)",
            "bootstrap": "2000 resamples per bin, 2.5/97.5 percentiles",
            "gripper_params": dc.asdict(params),
            "quality_params_digest": QualityParams().digest(),
            "robot_model_digest": pr2_model.model_digest(),
        },
        "raw": [{k: (_stored(v) if isinstance(v, float) else v) for k, v in r.items()} for r in raw],
    }
    result |= fit_checks(result["raw"], cal)
    if write:
        out = Path(out_dir) if out_dir is not None else calibration_path().parent
        out.mkdir(parents=True, exist_ok=True)
        (out / "grasps.json").write_text(json.dumps(result, sort_keys=True, indent=1) + "\n")
        plot_calibration(result, out / "grasps.png")
    return result
