"""Execute ranked grasps with the simulated PR2 in hydroelastic physics and judge the outcome.

:func:`execute_grasps` is the API behind ``drake-grasp execute``: it builds the station (table,
object, PR2 with its PD motors and counterbalance, the :class:`~drake_grasp.execution.executive.GraspExecutive`),
lets the object settle, runs the executive, and judges the result from the physics:

* **success**: at the end (after the 1 s hold) the object's lowest point is at least 5 cm above the
  table and both fingers touch it;
* otherwise the **reason**: ``"no feasible grasp"``, ``"collision"`` (the robot touched the table,
  or the arm, not the hand, touched the object), ``"dropped"`` (it was lifted at some point, at
  least 2 cm, but is not held at the end), or ``"missed"``.
"""

from __future__ import annotations

import dataclasses as dc
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder

from drake_grasp.execution import robot as pr2_model
from drake_grasp.execution.control import add_gravity_compensation
from drake_grasp.execution.executive import ExecutionTiming, GraspExecutive
from drake_grasp.execution.ik_filter import IkParams, PlanningScene
from drake_grasp.scenario import Scenario, validate_scenario

#: Success thresholds (m).
MIN_LIFT = 0.05
DROPPED_LIFT = 0.02
#: How often the physics is inspected for contacts and the object's height (s).
MONITOR_PERIOD = 0.05
#: Objects are released this far above the table (as in :mod:`drake_grasp.perception.scene`).
DROP_CLEARANCE = 0.001


@dc.dataclass
class Station:
    """The execution diagram and handles to its parts."""

    scenario: Scenario
    diagram: Diagram
    plant: MultibodyPlant
    pr2: pr2_model.Pr2
    object_body: object
    executive: GraspExecutive
    planning_scene: PlanningScene
    X_WO_nominal: RigidTransform
    meshcat: Meshcat | None = None


def build_station(
    scenario: Scenario,
    object_sdf: str | Path,
    X_WO: RigidTransform | None = None,
    *,
    grip_force: float = pr2_model.DEFAULT_GRIP_FORCE,
    timing: ExecutionTiming = ExecutionTiming(),
    ik_params: IkParams = IkParams(),
    seed: int = 0,
    meshcat: Meshcat | None = None,
) -> Station:
    """Build the PR2 execution diagram with one object.

    Parameters
    ----------
    scenario : Scenario
        Table, torso height, time step; its first object's placement gives the default ``X_WO``.
    object_sdf : str or Path
        SDFormat model with one link.
    X_WO : RigidTransform, optional
        Where the object frame is released (default: the scenario's first placement on the table).
        The planner assumes the object stays there.
    """
    from drake_grasp.perception.scene import add_table  # the scene module pulls in the camera stack

    validate_scenario(scenario)
    if X_WO is None:
        if not scenario.objects:
            raise ValueError("the scenario has no objects and no X_WO was given")
        pl = scenario.objects[0]
        X_WO = RigidTransform(RollPitchYaw(0, 0, pl.yaw), [pl.x, pl.y, scenario.table.height])
    X_release = RigidTransform(X_WO.rotation(), X_WO.translation() + [0, 0, DROP_CLEARANCE])

    builder = DiagramBuilder()
    config = MultibodyPlantConfig(
        time_step=scenario.time_step, contact_model="hydroelastic_with_fallback",
        discrete_contact_approximation="lagged",
    )
    plant, scene_graph = AddMultibodyPlant(config, builder)
    pr2 = pr2_model.add_pr2(plant, scenario.torso_height, grip_force=grip_force)
    add_table(plant, scenario)
    parser = Parser(plant)
    parser.SetAutoRenaming(True)
    (instance,) = parser.AddModels(str(object_sdf))
    bodies = plant.GetBodyIndices(instance)
    if len(bodies) != 1:
        raise ValueError(f"object model {object_sdf} must have exactly one link, has {len(bodies)}")
    body = plant.get_body(bodies[0])
    plant.SetDefaultFloatingBaseBodyPose(body, X_release)
    plant.Finalize()

    add_gravity_compensation(builder, plant, pr2)
    planning = PlanningScene(scenario, object_sdf, X_WO, params=ik_params)
    executive = builder.AddNamedSystem(
        "grasp_executive", GraspExecutive(planning, pr2, start_time=scenario.settle_time, timing=timing, seed=seed)
    )
    builder.Connect(plant.get_state_output_port(pr2.instance), executive.robot_state_input_port)
    builder.Connect(executive.desired_state_output_port, plant.get_desired_state_input_port(pr2.instance))
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration)
        )
    diagram = builder.Build()
    diagram.set_name("pr2_execution_station")
    return Station(scenario, diagram, plant, pr2, body, executive, planning, X_WO, meshcat)


@dc.dataclass
class _Contacts:
    robot_table: bool = False
    arm_object: bool = False
    left_finger_object: bool = False
    right_finger_object: bool = False


def _contacts(station: Station, plant_context) -> _Contacts:
    """Which bodies touch, from the plant's contact results."""
    plant = station.plant
    results = plant.get_contact_results_output_port().Eval(plant_context)
    inspector = plant.get_geometry_query_input_port().Eval(plant_context).inspector()
    pairs = []
    for i in range(results.num_point_pair_contacts()):
        info = results.point_pair_contact_info(i)
        pairs.append((info.bodyA_index(), info.bodyB_index()))
    for i in range(results.num_hydroelastic_contacts()):
        surface = results.hydroelastic_contact_info(i).contact_surface()
        pairs.append(tuple(plant.GetBodyFromFrameId(inspector.GetFrameId(g)).index()
                           for g in (surface.id_M(), surface.id_N())))
    robot = set(station.pr2.robot_bodies())
    hand = set(station.pr2.gripper_bodies())
    left = plant.GetBodyByName(pr2_model.FINGER_BODIES[0], station.pr2.instance).index()
    right = plant.GetBodyByName(pr2_model.FINGER_BODIES[1], station.pr2.instance).index()
    world, obj = plant.world_body().index(), station.object_body.index()
    out = _Contacts()
    for a, b in pairs:
        for r, o in ((a, b), (b, a)):
            if r in robot and o == world:
                out.robot_table = True
            if r in robot and o == obj:
                if r == left:
                    out.left_finger_object = True
                elif r == right:
                    out.right_finger_object = True
                elif r not in hand:
                    out.arm_object = True
    return out


def judge_outcome(planned: bool, lift_end: float, max_lift: float, held_end: bool, collision: bool) -> tuple[bool, str]:
    """Success and reason from what the physics showed.

    Parameters
    ----------
    planned : bool
        Whether a feasible grasp was executed.
    lift_end, max_lift : float
        Height of the object's lowest point above the table at the end, and its maximum during the
        lift and the move (m).
    held_end : bool
        Both fingers touch the object at the end.
    collision : bool
        The robot touched the table, or the arm touched the object.
    """
    if not planned:
        return False, "no feasible grasp"
    if lift_end >= MIN_LIFT and held_end:
        return True, ""
    if collision:
        return False, "collision"
    if max_lift >= DROPPED_LIFT:
        return False, "dropped"
    return False, "missed"


def run_station(station: Station, X_WG: np.ndarray, widths: np.ndarray, confidence: np.ndarray | None = None) -> dict:
    """Simulate a station with the given grasps; return the outcome dict (see :func:`execute_grasps`)."""
    X_WG = np.asarray(X_WG, float).reshape(-1, 4, 4)
    widths = np.broadcast_to(np.asarray(widths, float), (len(X_WG),)).copy()
    grasps = (X_WG, widths) if confidence is None else (X_WG, widths, np.asarray(confidence, float))
    plant, pr2 = station.plant, station.pr2
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.executive.grasps_input_port.FixValue(station.executive.GetMyMutableContextFromRoot(context), grasps)
    plant_context = plant.GetMyContextFromRoot(context)
    table_z = station.scenario.table.height
    points_O = (station.planning_scene.object_points_W - station.X_WO_nominal.translation()) @ \
        station.X_WO_nominal.rotation().matrix()

    def lowest_point() -> float:
        X = plant.EvalBodyPoseInWorld(plant_context, station.object_body)
        return float(np.min(points_O @ X.rotation().matrix().T[:, 2] + X.translation()[2]) - table_z)

    start = time.perf_counter()
    simulator.Initialize()
    # Settle, then the executive plans at its first update after start_time.
    t_plan = station.scenario.settle_time
    simulator.AdvanceTo(t_plan + 1e-3)
    while station.executive.status_output_port.Eval(station.executive.GetMyContextFromRoot(context)).mode == "waiting":
        simulator.AdvanceTo(context.get_time() + MONITOR_PERIOD)
    status = station.executive.status_output_port.Eval(station.executive.GetMyContextFromRoot(context))
    X_WO_settled = plant.EvalBodyPoseInWorld(plant_context, station.object_body)
    t_planned = context.get_time()
    plan_wall = time.perf_counter() - start
    ik_s = status.result.ik_s if status.result is not None else 0.0
    contacts = _Contacts()
    max_lift = 0.0
    if status.schedule is not None:
        end = status.schedule.end_time
        lift_start = status.schedule.phase_start["lift"]
        while context.get_time() < end - 1e-9:
            simulator.AdvanceTo(min(end, context.get_time() + MONITOR_PERIOD))
            c = _contacts(station, plant_context)
            contacts.robot_table |= c.robot_table
            contacts.arm_object |= c.arm_object
            if context.get_time() >= lift_start:
                max_lift = max(max_lift, lowest_point())
    sim_wall = time.perf_counter() - start - plan_wall
    final = _contacts(station, plant_context)
    lift_end = lowest_point()
    held = final.left_finger_object and final.right_finger_object
    collision = contacts.robot_table or contacts.arm_object
    success, reason = judge_outcome(status.schedule is not None, lift_end, max_lift, held, collision)
    if not success and status.schedule is None:
        reason = status.reason or reason
    from drake_grasp.reports import pose_summary

    result = status.result
    plan = status.schedule.plan if status.schedule is not None else None
    return {
        "true_pose": pose_summary(X_WO_settled),
        "final_pose": pose_summary(plant.EvalBodyPoseInWorld(plant_context, station.object_body)),
        "table_height": table_z,
        "n_grasps": int(len(X_WG)),
        "tried": status.tried,
        "ik_failures": [{"index": i, "reason": r} for i, r in (result.failures if result else [])],
        "executed_index": status.executed_index,
        "flipped": bool(plan.flipped) if plan is not None else False,
        "success": bool(success),
        "reason": reason,
        "lift_height": round(lift_end, 6),
        "max_lift_height": round(max_lift, 6),
        "held": bool(held),
        "collision": bool(collision),
        "final_opening": round(pr2.opening(plant_context), 6),
        "phase_start": {k: round(v, 4) for k, v in status.schedule.phase_start.items()} if plan else {},
        "timings": {
            "ik_s": round(ik_s, 4),
            "execute_s": round(sim_wall, 4),
            "sim_time_s": round(context.get_time(), 4),
            # Simulated seconds per wall-clock second while the arm moved (after planning).
            "realtime_factor": round((context.get_time() - t_planned) / sim_wall, 4) if sim_wall > 0 else None,
            "total_s": round(time.perf_counter() - start, 4),
        },
    }


def parse_grasp(text: str) -> tuple[np.ndarray, float]:
    """One grasp from ``"x y z qw qx qy qz width"`` (world frame, metres): (X_WG (4, 4), width).

    The quaternion is normalised; a zero quaternion is an error.
    """
    values = [float(v) for v in text.replace(",", " ").split()]
    if len(values) != 8:
        raise ValueError(f"a grasp is 'x y z qw qx qy qz width' (8 numbers), got {len(values)}: {text!r}")
    if not all(np.isfinite(values)):
        raise ValueError(f"grasp values must be finite: {text!r}")
    q = np.array(values[3:7])
    if np.linalg.norm(q) < 1e-9:
        raise ValueError(f"the grasp quaternion is zero: {text!r}")
    from pydrake.common.eigen_geometry import Quaternion

    X = RigidTransform(Quaternion(q / np.linalg.norm(q)), values[:3]).GetAsMatrix4()
    if values[7] < 0:
        raise ValueError(f"the grasp width must be >= 0: {text!r}")
    return X, values[7]


def load_grasps(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Grasps from an ``.npz``: a saved ``GraspSet`` or arrays ``X`` (N,4,4), ``width`` (N,) and
    optionally ``confidence`` (N,), all in the world frame.

    Returns
    -------
    X (N, 4, 4), width (N,), confidence (N,) or None
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"grasp file not found: {path}")
    with np.load(path, allow_pickle=False) as z:
        if "X" not in z.files or "width" not in z.files:
            raise ValueError(f"{path}: expected arrays 'X' (N,4,4) and 'width' (N,), found {z.files}")
        X = np.asarray(z["X"], float).reshape(-1, 4, 4)
        width = np.broadcast_to(np.asarray(z["width"], float), (len(X),)).copy()
        confidence = np.asarray(z["confidence"], float) if "confidence" in z.files else None
    if confidence is not None and confidence.shape != (len(X),):
        raise ValueError(f"{path}: confidence has shape {confidence.shape}, expected ({len(X)},)")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(width))):
        raise ValueError(f"{path}: grasps must be finite")
    return X, width, confidence


def nothing_to_try(object_name: str, reason: str) -> dict:
    """The execution report (same keys as :func:`execute_grasps`' outcome) when a planner gave no grasp:
    nothing is simulated, and ``reason`` says why."""
    return {"object": object_name, "success": False, "reason": reason, "n_grasps": 0, "tried": 0,
            "ik_failures": [], "executed_index": -1, "flipped": False, "lift_height": None,
            "max_lift_height": None, "held": False, "collision": False, "timings": {}}


def execute_grasps(
    scenario: Scenario,
    X_WG: np.ndarray,
    widths: np.ndarray,
    *,
    confidence: np.ndarray | None = None,
    seed: int = 0,
    meshcat: Meshcat | None = None,
    object_sdf: str | Path | None = None,
    grip_force: float = pr2_model.DEFAULT_GRIP_FORCE,
    timing: ExecutionTiming = ExecutionTiming(),
    ik_params: IkParams = IkParams(),
) -> dict:
    """Try ranked grasps on the scenario's first object with the PR2 and report the outcome.

    Parameters
    ----------
    scenario : Scenario
        Its first object (database model or user mesh) is placed at its (x, y, yaw) on the table.
    X_WG : ndarray, shape (N, 4, 4) or (4, 4)
        Grasp frames in the world, best first unless ``confidence`` is given.
    widths : ndarray, shape (N,) or scalar
        Opening each grasp needs (m).
    confidence : ndarray, shape (N,), optional
        Grasps are tried in decreasing confidence (stable for ties).
    seed : int
        IK seeds; the same seed gives the same outcome.
    meshcat : Meshcat, optional
        Visualise the execution.
    object_sdf : str or Path, optional
        Use this SDF instead of resolving the scenario's object (its placement still gives the pose).

    Returns
    -------
    dict
        JSON-ready: ``object``, ``true_pose`` {x, y, z, yaw} (after settling), ``final_pose`` (at the
        end), ``table_height``,
        ``n_grasps``, ``tried``, ``ik_failures`` [{index, reason}], ``executed_index`` (-1 if none),
        ``flipped``, ``success``, ``reason``, ``lift_height`` (object's lowest point above the table
        at the end, m), ``max_lift_height``, ``held``, ``collision``, ``final_opening``,
        ``phase_start``, ``timings`` {ik_s, execute_s, sim_time_s, realtime_factor, total_s}.
    """
    if not scenario.objects:
        raise ValueError("the scenario has no objects")
    if object_sdf is None:
        from drake_grasp.perception.scene import resolve_object

        model = resolve_object(scenario.objects[0])
        object_sdf, name = model.sdf_path, model.name
    else:
        name = Path(object_sdf).stem
    station = build_station(scenario, object_sdf, grip_force=grip_force, timing=timing,
                            ik_params=ik_params, seed=seed, meshcat=meshcat)
    if meshcat is not None:
        meshcat.StartRecording()
    report = run_station(station, X_WG, widths, confidence)
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    return {"object": name, **report}
