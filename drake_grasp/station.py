"""The station: one Drake diagram from the PR2's head camera to a lifted object.

:func:`build_station` builds, from a :class:`~drake_grasp.scenario.Scenario`, one ``MultibodyPlant`` and
``SceneGraph`` holding the PR2 (arm, gripper, and the head stereo camera mounted on its torso), the table,
the floor beside it (the drop zone) and every object of the scenario, in hydroelastic contact, and wires
the whole pipeline by named ports::

    RgbdSensor -> StereoNoise -> DepthImageToPointCloud -> PointCloudSegmenter
      -> ObjectRecognizer (or OracleRecognizer) -> DatabaseGraspPlanner ─┐
      -> ClusterGraspPlanner ─────────────────────────────────────────────┴> CollaborativeGraspPlanner
      -> WorldModelEstimator ─┐                                             (or Naive / Cluster / Database)
                              └─> IkFeasibilityFilter (decreasing confidence) -> GraspExecutive
      -> PR2 PD motors + counterbalance -> plant;   plant -> OutcomeMonitor (the judge)

Perception and planning are pulled: the executive evaluates its ``choice`` input when it looks, which
renders the camera and runs every stage at the current state. One ``Simulator`` runs look, plan, execute
and judge (:func:`run_station`). The planner (``collaborative``, ``naive``, ``cluster``, ``database``, or
``given`` grasps) and the detection condition (``database``, ``novel``: the scenario's objects left out of
the recognizer's database, ``oracle``: the true model at its true pose) are options of the builder.

The robot plans only with what it perceived (the world model: the estimated table, the segmented
clusters, trusted detections); the true bodies are read by the judge alone.
"""

from __future__ import annotations

import dataclasses as dc
import time
from typing import TYPE_CHECKING

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role, SceneGraph
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import MatrixGain

from drake_grasp.core import GraspSet
from drake_grasp.curves import ScoreCalibration
from drake_grasp.errors import DrawnErrors
from drake_grasp.execution import robot as pr2_model
from drake_grasp.execution.control import add_gravity_compensation
from drake_grasp.execution.executive import ExecutionTiming, ExecutiveStatus, GraspExecutive
from drake_grasp.execution.ik_filter import IkFeasibilityFilter, IkParams
from drake_grasp.execution.outcome import OutcomeMonitor
from drake_grasp.execution.world_model import TRUST, WorldModelEstimator
from drake_grasp.perception.camera import HeadCamera, add_head_camera, intrinsics_dict
from drake_grasp.perception.segmentation import PointCloudSegmenter, SegmentationResult, SegmenterParams, \
    point_cloud_to_numpy
from drake_grasp.planning.systems import (COLLABORATIVE_PLANNERS, PLANNERS, ClusterGraspPlanner,
                                          CollaborativeGraspPlanner, DatabaseGraspPlanner, GivenGrasps,
                                          NaiveGraspPlanner, PrimitiveFitter)
from drake_grasp.scenario import Scenario, validate_scenario
from drake_grasp.world import PlacedObject, add_floor, add_table

if TYPE_CHECKING:
    from drake_grasp.planning.systems import ScenePlan
    from drake_grasp.reports import PlanReport

#: Detection conditions: the recognizer with the whole database, without the scenario's own models (the
#: paper's novel-object condition), or the true model at its true pose.
CONDITIONS = ("database", "novel", "oracle")


@dc.dataclass
class Station:
    """A built station diagram and the systems it added (named as in the diagram)."""

    scenario: Scenario
    planner_name: str
    condition: str
    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    pr2: pr2_model.Pr2
    objects: list[PlacedObject]
    camera: HeadCamera
    segmenter: PointCloudSegmenter
    recognizer: LeafSystem | None
    cluster_planner: ClusterGraspPlanner | None
    database_planner: DatabaseGraspPlanner | None
    planner: LeafSystem
    world_model: WorldModelEstimator
    ik_filter: IkFeasibilityFilter
    executive: GraspExecutive
    monitor: OutcomeMonitor
    meshcat: Meshcat | None = None
    build_s: float = 0.0
    #: The trial's drawn errors (the judge's side: no system of the robot reads them).
    errors: "DrawnErrors | None" = None

    # -- evaluating parts of the pipeline in a root context (without running the executive) --

    def point_cloud(self, context: Context) -> np.ndarray:
        """(N, 3) world-frame points of the noisy stereo cloud (invalid pixels are non-finite)."""
        port = self.camera.to_point_cloud.GetOutputPort("point_cloud")
        return point_cloud_to_numpy(port.Eval(self.camera.to_point_cloud.GetMyContextFromRoot(context)))

    def segmentation(self, context: Context) -> SegmentationResult:
        return self.segmenter.segmentation_output_port.Eval(self.segmenter.GetMyContextFromRoot(context))

    def detections(self, context: Context):
        if self.recognizer is None:
            return None
        return self.recognizer.GetOutputPort("detections").Eval(self.recognizer.GetMyContextFromRoot(context))

    def plan(self, context: Context):
        """The chosen planner's :class:`~drake_grasp.planning.systems.ScenePlan` at this context."""
        return self.planner.GetOutputPort("plan").Eval(self.planner.GetMyContextFromRoot(context))

    def object_poses(self, context: Context) -> list:
        """X_WO (RigidTransform) of every true object."""
        plant_context = self.plant.GetMyContextFromRoot(context)
        return [self.plant.EvalBodyPoseInWorld(plant_context, self.plant.GetBodyByName(o.body_name, o.instance))
                for o in self.objects]

    def status(self, context: Context) -> ExecutiveStatus:
        return self.executive.status_output_port.Eval(self.executive.GetMyContextFromRoot(context))

    def outcomes(self, context: Context) -> tuple:
        return self.monitor.outcomes_output_port.Eval(self.monitor.GetMyContextFromRoot(context))

    def graphviz(self, max_depth: int = 1) -> str:
        """The station diagram as Graphviz text (what the docs show)."""
        return self.diagram.GetGraphvizString(max_depth=max_depth)


def _surface_points(model, count: int = 400) -> np.ndarray:
    """(K, 3) vertices of a model's convex hull and surface samples, in its own frame (for the judge)."""
    import trimesh

    mesh = trimesh.load(str(model.mesh_path), force="mesh", process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    return np.vstack([mesh.convex_hull.vertices, samples])


def build_station(
    scenario: Scenario,
    *,
    planner: str = "collaborative",
    condition: str = "database",
    grasps: GraspSet | None = None,
    clear_table: bool | None = None,
    max_attempts: int | None = None,
    max_tries: int = 20,
    top_detections: int = 10,
    grip_force: float = pr2_model.DEFAULT_GRIP_FORCE,
    timing: ExecutionTiming = ExecutionTiming(),
    ik_params: IkParams = IkParams(),
    segmenter_params: SegmenterParams = SegmenterParams(),
    cluster_calibration: ScoreCalibration | None = None,
    recognition_database=None,
    meshcat: Meshcat | None = None,
    errors: "DrawnErrors | None" = None,  # [errors] issue 15
    second_view: bool = False,
    trust_threshold: float | None = None,
) -> Station:
    """Build the station diagram of a scenario (not yet simulated).

    Parameters
    ----------
    scenario : Scenario
        The table, the objects, the camera, the torso height, the time step and the seed (stereo noise and
        IK seeds).
    planner : str
        ``"collaborative"`` (cluster + detections, Eq. 1), ``"naive"`` (the top detection's grasps above
        0.9), ``"cluster"`` (the cluster planner alone), ``"database"`` (the top detection's grasps with
        their Eq. 4 confidences), or ``"given"`` (the ``grasps`` argument).
    condition : str
        ``"database"``, ``"novel"`` (every scenario object's model left out of the recognizer's database) or
        ``"oracle"`` (the true model at its true pose). Ignored by the cluster planner and given grasps.
    grasps : GraspSet, optional
        World-frame grasps to try, with ``planner="given"``.
    clear_table : bool, optional
        Carry each lifted object to the drop zone beside the table, look again and go on until nothing
        perceived has a feasible grasp. Default: True with more than one object.
    max_attempts : int, optional
        Attempts at most (default: one per object plus two when clearing, else 1).
    max_tries : int
        Grasps the IK filter checks per look.
    top_detections : int
        Detections per cluster passed to the planners.
    grip_force, timing, ik_params : the robot's grip, execution timing and feasibility checks.
    segmenter_params, cluster_calibration, recognition_database : perception and planning overrides.
    meshcat : Meshcat, optional
        Visualise the station (and draw what the robot perceives and plans at each look).
    second_view : bool
        Beyond the paper: when nothing is trusted and the object needs another view, raise the torso, aim
        the head at it and look again through both views fused (a ``ViewFusion`` before the segmenter).
    trust_threshold : float, optional
        With ``second_view``: the confidence from which a grasp is trusted (default 0.5).
    errors : drake_grasp.errors.DrawnErrors, optional
        The trial's errors (camera calibration, arm encoder offsets, object friction and mass), applied by
        :mod:`drake_grasp.errors` and never told to the robot. Default: drawn from ``scenario.errors`` with
        ``scenario.seed``; all zero (the default error model) is the exact world.

    Returns
    -------
    Station
    """
    start = time.perf_counter()
    validate_scenario(scenario)
    choices = PLANNERS + ("given",)
    if planner not in choices:
        raise ValueError(f"planner must be one of {choices}, got {planner!r}")
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    if (planner == "given") != (grasps is not None):
        raise ValueError("give grasps exactly when planner='given'")
    uses_detections = planner in ("naive", "database", *COLLABORATIVE_PLANNERS)
    second_view = second_view or planner == "collaborative+view"
    if condition == "oracle" and uses_detections and any(not o.model for o in scenario.objects):
        raise ValueError("the oracle condition needs database models, not user meshes")
    clear_table = len(scenario.objects) > 1 if clear_table is None else bool(clear_table)
    if max_attempts is None:
        max_attempts = len(scenario.objects) + 2 if clear_table else 1
    if clear_table and not ik_params.drop:
        ik_params = dc.replace(ik_params, drop=True)
    # [errors] issue 15: this trial's errors, drawn from the scenario's seed (the robot is never told).
    from drake_grasp import errors as error_model
    drawn = error_model.scenario_errors(scenario) if errors is None else errors

    builder = DiagramBuilder()
    config = MultibodyPlantConfig(time_step=scenario.time_step, contact_model="hydroelastic_with_fallback",
                                  discrete_contact_approximation="lagged")
    plant, scene_graph = AddMultibodyPlant(config, builder)
    plant.set_name("plant")
    pr2 = pr2_model.add_pr2(plant, scenario.torso_height, grip_force=grip_force)
    add_table(plant, scenario)
    add_floor(plant, scenario)
    objects = error_model.add_objects(plant, scene_graph, scenario, drawn)  # [errors] friction and mass
    plant.Finalize()
    add_gravity_compensation(builder, plant, pr2)
    applied = error_model.apply_errors(builder, plant, pr2, drawn)  # [errors] encoder offsets, camera error

    # Perception.
    torso = plant.GetBodyByName(pr2_model.TORSO_LINK, pr2.instance)
    camera = add_head_camera(builder, plant, scene_graph, scenario, torso, pr2_model.torso_pose(scenario.torso_height),
                             X_CC_error=applied.X_CC_error)  # [errors] camera-to-arm calibration
    segmenter = builder.AddNamedSystem("segmenter", PointCloudSegmenter(segmenter_params))
    fusion = None
    if second_view:  # beyond the paper (issue 14): the head camera's cloud, or it fused with a second view
        from drake_grasp.perception.second_view import ViewFusion

        fusion = builder.AddNamedSystem("view_fusion", ViewFusion(camera, scenario.camera, seed=scenario.seed))
        builder.Connect(camera.to_point_cloud.GetOutputPort("point_cloud"), fusion.point_cloud_input_port)
        builder.Connect(scene_graph.get_query_output_port(), fusion.query_object_input_port)
        builder.Connect(camera.pose.X_WC_output_port, fusion.camera_pose_input_port)
        builder.Connect(fusion.point_cloud_output_port, segmenter.point_cloud_input_port)
    else:
        builder.Connect(camera.to_point_cloud.GetOutputPort("point_cloud"), segmenter.point_cloud_input_port)
    recognizer = None
    if uses_detections:
        recognizer = _add_recognizer(builder, plant, scenario, objects, condition, top_detections, recognition_database)
        builder.Connect(segmenter.segmentation_output_port, recognizer.GetInputPort("segmentation"))

    # Planning.
    cluster_planner, database_planner, chosen = add_planners(
        builder, segmenter.segmentation_output_port, recognizer.GetOutputPort("detections") if recognizer else None,
        planner, grasps=grasps, top_detections=top_detections, cluster_calibration=cluster_calibration)

    # The robot's world model, the IK filter and the executive.
    world_model = builder.AddNamedSystem("world_model", WorldModelEstimator(trust=TRUST[planner]))
    builder.Connect(segmenter.segmentation_output_port, world_model.segmentation_input_port)
    if recognizer is not None:
        builder.Connect(recognizer.GetOutputPort("detections"), world_model.detections_input_port)
    ik_filter = builder.AddNamedSystem(
        "ik_filter", IkFeasibilityFilter(scenario.torso_height, ik_params, seed=scenario.seed, max_tries=max_tries))
    builder.Connect(chosen.GetOutputPort("grasps"), ik_filter.grasps_input_port)
    builder.Connect(chosen.GetOutputPort("plan"), ik_filter.plan_input_port)
    builder.Connect(world_model.world_model_output_port, ik_filter.world_model_input_port)
    arm_position = builder.AddNamedSystem("arm_position", MatrixGain(_arm_selector(plant, pr2)))
    builder.Connect(applied.robot_state_output, arm_position.get_input_port())  # [errors] measured state
    builder.Connect(arm_position.get_output_port(), ik_filter.arm_position_input_port)
    executive = builder.AddNamedSystem(
        "grasp_executive", GraspExecutive(pr2, start_time=scenario.settle_time, max_attempts=max_attempts,
                                          timing=timing, second_view=second_view,
                                          intrinsics=intrinsics_dict(camera.camera_info),
                                          trust_threshold=trust_threshold))
    builder.Connect(ik_filter.choice_output_port, executive.choice_input_port)
    builder.Connect(camera.pose.X_WC_output_port, executive.camera_pose_input_port)
    if fusion is not None:
        builder.Connect(executive.view_request_output_port, fusion.view_request_input_port)
    builder.Connect(applied.robot_state_output, executive.robot_state_input_port)  # [errors] measured state
    builder.Connect(executive.desired_state_output_port, applied.desired_state_input)  # [errors] via the offsets

    # The judge.
    table = scenario.table
    monitor = builder.AddNamedSystem("outcome_monitor", OutcomeMonitor(
        plant, scene_graph, pr2,
        [(o.name, plant.GetBodyByName(o.body_name, o.instance).index(), _surface_points(o.model)) for o in objects],
        table.height, (table.near_edge_x, table.near_edge_x + table.depth, -table.width / 2, table.width / 2)))
    builder.Connect(plant.get_body_poses_output_port(), monitor.body_poses_input_port)
    builder.Connect(plant.get_contact_results_output_port(), monitor.contact_results_input_port)
    builder.Connect(plant.get_state_output_port(pr2.instance), monitor.robot_state_input_port)
    builder.Connect(executive.status_output_port, monitor.status_input_port)

    if meshcat is not None:
        from drake_grasp.visualization import VIEW_AIM_HEIGHT, LookDrawer, aim_view

        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration))
        # The viewer (not the robot) knows the scene's layout: open on the objects (their mean position).
        xy = (np.mean([[o.x, o.y] for o in scenario.objects], axis=0) if scenario.objects
              else [table.near_edge_x + table.depth / 2, 0.0])
        aim_view(meshcat, [xy[0], xy[1], table.height + VIEW_AIM_HEIGHT])
        drawer = builder.AddNamedSystem("look_drawer", LookDrawer(meshcat))
        builder.Connect(executive.status_output_port, drawer.status_input_port)
    diagram = builder.Build()
    diagram.set_name("drake_grasp_station")
    station = Station(scenario, planner, condition, diagram, plant, scene_graph, pr2, objects, camera, segmenter,
                      recognizer, cluster_planner, database_planner, chosen, world_model, ik_filter, executive, monitor,
                      meshcat, time.perf_counter() - start)
    station.errors = drawn  # [errors] for the run report (the judge's side; no system of the robot reads it)
    return station


def add_planners(builder: DiagramBuilder, segmentation_port, detections_port, planner: str, *,
                 grasps: GraspSet | None = None, top_detections: int = 10,
                 cluster_calibration: ScoreCalibration | None = None):
    """Add the planners ``planner`` needs, wired to a segmentation and (for the detection-based planners)
    a detections output port.

    Returns
    -------
    (cluster_planner or None, database_planner or None, the chosen planner)
    """
    cluster_planner = database_planner = None
    if planner in ("cluster", *COLLABORATIVE_PLANNERS):
        cluster_planner = builder.AddNamedSystem("cluster_planner", ClusterGraspPlanner(calibration=cluster_calibration))
        builder.Connect(segmentation_port, cluster_planner.segmentation_input_port)
    if planner in ("naive", "database", *COLLABORATIVE_PLANNERS):
        if detections_port is None:
            raise ValueError(f"the {planner} planner needs detections")
        database_planner = builder.AddNamedSystem("database_planner", DatabaseGraspPlanner(top=top_detections))
        builder.Connect(detections_port, database_planner.detections_input_port)
    if planner in COLLABORATIVE_PLANNERS:
        chosen = builder.AddNamedSystem("collaborative_planner",
                                        CollaborativeGraspPlanner(cluster_calibration=cluster_calibration))
        builder.Connect(segmentation_port, chosen.segmentation_input_port)
        builder.Connect(cluster_planner.plan_output_port, chosen.cluster_plan_input_port)
        builder.Connect(database_planner.representations_output_port, chosen.representations_input_port)
        if planner == "collaborative+primitives":  # beyond the paper: its Sec. VI's primitive shapes
            fitter = builder.AddNamedSystem("primitive_fitter", PrimitiveFitter())
            builder.Connect(segmentation_port, fitter.segmentation_input_port)
            builder.Connect(fitter.representations_output_port, chosen.primitives_input_port)
    elif planner == "naive":
        chosen = builder.AddNamedSystem("naive_planner", NaiveGraspPlanner())
        builder.Connect(database_planner.representations_output_port, chosen.representations_input_port)
    elif planner == "cluster":
        chosen = cluster_planner
    elif planner == "database":
        chosen = database_planner
    else:
        chosen = builder.AddNamedSystem("given_grasps", GivenGrasps(grasps))
    return cluster_planner, database_planner, chosen


def _add_recognizer(builder, plant, scenario, objects, condition, top, database):
    if condition == "oracle":
        from drake_grasp.recognition.oracle import OracleRecognizer

        recognizer = builder.AddNamedSystem("recognizer", OracleRecognizer(
            [(o.model, plant.GetBodyByName(o.body_name, o.instance).index()) for o in objects]))
        builder.Connect(plant.get_body_poses_output_port(), recognizer.body_poses_input_port)
        return recognizer
    from drake_grasp.recognition.recognizer import ObjectRecognizer

    exclude = sorted({o.model for o in scenario.objects if o.model}) if condition == "novel" else ()
    return builder.AddNamedSystem("recognizer", ObjectRecognizer(database, exclude=exclude, top=top))


def _arm_selector(plant: MultibodyPlant, pr2: pr2_model.Pr2) -> np.ndarray:
    """(7, 2 nq) picking the arm joints' positions out of the PR2 instance's state [q; v]."""
    offset = plant.GetJointByName(pr2_model.ARM_JOINTS[0], pr2.instance).position_start()
    nq = plant.num_positions(pr2.instance)
    S = np.zeros((7, 2 * nq))
    for row, name in enumerate(pr2_model.ARM_JOINTS):
        S[row, pr2.joint(name).position_start() - offset] = 1.0
    return S


# ---------------------------------------------------------------------------------------------------
# Running it


#: How long one step of the run loop simulates before it checks whether the executive is done (s).
RUN_STEP = 0.5
#: A run gives up after this much simulated time per attempt (a safeguard; an attempt takes ~10 s).
MAX_SIM_PER_ATTEMPT = 40.0


@dc.dataclass
class StationRun:
    """What one run of the station produced (see :func:`drake_grasp.reports.run_report`)."""

    station: Station
    status: ExecutiveStatus
    outcomes: tuple
    settled_poses: list
    final_poses: list
    body_poses: list
    sim_time: float
    wall_s: float
    settle_s: float
    simulator: Simulator


def observe(station: Station, simulator: Simulator | None = None) -> tuple[Simulator, Context]:
    """Let the objects settle for ``scenario.settle_time`` (the executive has not looked yet)."""
    if simulator is None:
        simulator = Simulator(station.diagram)
        simulator.Initialize()
    context = simulator.get_mutable_context()
    simulator.AdvanceTo(context.get_time() + station.scenario.settle_time - 1e-6)
    return simulator, context


def run_station(station: Station, *, record: bool = False, progress=None, on_settled=None) -> StationRun:
    """Simulate the station until the executive is done: it looks, plans, executes, and (clearing a
    table) looks again; the monitor judges every attempt.

    Parameters
    ----------
    record : with a Meshcat, record the whole run for a self-contained HTML page.
    progress : optional callable(str) told about each look and attempt as it happens.
    on_settled : optional callable(station, context) called once the objects have settled, before the
        first look (e.g. to save the cloud the robot is about to see).
    """
    start = time.perf_counter()
    simulator = Simulator(station.diagram)
    meshcat = station.meshcat
    if record and meshcat is not None:
        meshcat.StartRecording(set_visualizations_while_recording=True)
    simulator.Initialize()
    context = simulator.get_mutable_context()
    t_settle = time.perf_counter()
    simulator.AdvanceTo(station.scenario.settle_time - 1e-6)
    settle_s = time.perf_counter() - t_settle
    settled = station.object_poses(context)
    if on_settled is not None:
        on_settled(station, context)
    executive_ctx = station.executive.GetMyContextFromRoot(context)
    limit = station.scenario.settle_time + MAX_SIM_PER_ATTEMPT * station.executive.max_attempts
    seen = 0
    while True:
        simulator.AdvanceTo(context.get_time() + RUN_STEP)
        status = station.executive.status_output_port.Eval(executive_ctx)
        if progress is not None and len(status.attempts) > seen:
            for attempt in status.attempts[seen:]:
                progress(f"look {attempt.index + 1}: trying {_describe(attempt)}")
            seen = len(status.attempts)
        if status.mode == "done" or context.get_time() > limit:
            break
    # One more monitor period so an attempt ending exactly now is judged.
    simulator.AdvanceTo(context.get_time() + 0.1)
    status = station.executive.status_output_port.Eval(executive_ctx)
    if record and meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    body_poses = station.plant.get_body_poses_output_port().Eval(station.plant.GetMyContextFromRoot(context))
    return StationRun(station, status, station.outcomes(context), settled, station.object_poses(context), list(body_poses),
                      context.get_time(), time.perf_counter() - start, settle_s, simulator)


def _describe(attempt) -> str:
    choice = attempt.choice
    i = choice.result.index
    g = choice.grasps
    return (f"object {attempt.object_id}, grasp {i} (confidence {float(g.confidence[i]):.2f}, "
            f"{g.source[i]}) after {choice.result.tried} checked")



# ---------------------------------------------------------------------------------------------------
# Reports


def _grasp_row(grasps, i: int) -> dict:
    from drake_grasp.reports import grasp_set_rows

    row = grasp_set_rows(grasps[[i]])[0]
    row["rank"] = int(i)
    row["object"] = int(grasps.object_id[i])
    return row


def _object_rows(segmentation, detections, plan) -> list[dict]:
    from drake_grasp.reports import cluster_summary, detection_rows

    rows = []
    results = detections.results if detections is not None else ()
    reasons = tuple(getattr(plan, "reasons", ()) or ())
    counts = np.bincount(plan.grasps.object_id[plan.grasps.object_id >= 0], minlength=len(segmentation.clusters)) \
        if plan is not None and len(plan.grasps) else np.zeros(len(segmentation.clusters), int)
    for i, cluster in enumerate(segmentation.clusters):
        summary = cluster_summary(cluster)
        rows.append({"index": i, "n_points": summary["n_points"], "extents": summary["extents"],
                     "box_center": summary["box_center"],
                     "detections": detection_rows(results[i]) if i < len(results) else [],
                     "n_grasps": int(counts[i]) if i < len(counts) else 0,
                     "reason": reasons[i] if i < len(reasons) else ""})
    return rows


def plan_report(station: Station, context: Context, max_grasps: int = 20):
    """The :class:`~drake_grasp.reports.PlanReport` of the station's planner at ``context`` (perceive and
    plan, without executing)."""
    from drake_grasp.reports import PlanReport, segmentation_summary

    t0 = time.perf_counter()
    segmentation = station.segmentation(context)
    t1 = time.perf_counter()
    detections = station.detections(context)
    t2 = time.perf_counter()
    plan = station.plan(context)
    t3 = time.perf_counter()
    rows = [_grasp_row(plan.grasps, i) for i in range(min(max_grasps, len(plan.grasps)))]
    return PlanReport(station.planner_name, station.condition, int(len(plan.grasps)), rows,
                      _object_rows(segmentation, detections, plan), plan.reason, segmentation_summary(segmentation),
                      {"perceive_s": round(t1 - t0, 4), "recognize_s": round(t2 - t1, 4), "plan_s": round(t3 - t2, 4)})


def _diagnosis(run: StationRun, choice, i: int) -> dict | None:
    """For a collaborative plan without a trusted grasp for perceived object ``i``: whether it needs another
    view or has no good grasp (:mod:`drake_grasp.planning.diagnosis`), from what the robot saw at that
    look; None otherwise."""
    from drake_grasp.planning.collaborative import CollaborativePlan
    from drake_grasp.planning.diagnosis import diagnose_perceived

    per_object = getattr(choice.plan, "per_object", ())
    world = choice.world
    if not (0 <= i < len(per_object)) or not isinstance(per_object[i], CollaborativePlan) or world.table is None:
        return None
    pose = run.station.camera.pose
    X_WC = pose.X_WC_output_port.Eval(pose.GetMyContextFromRoot(run.simulator.get_context())).GetAsMatrix4()
    d, _ = diagnose_perceived(per_object[i], world.objects[i].points, world.table, X_WC,
                              intrinsics_dict(run.station.camera.camera_info))
    return None if d.kind == "confident" else d.to_dict()  # trusted grasps that failed: the reason says why


def run_report(run: StationRun):
    """The :class:`~drake_grasp.reports.RunReport` of a finished run."""
    from drake_grasp.reports import AttemptReport, RunReport

    station, status = run.station, run.status
    outcomes = {o.attempt: o for o in run.outcomes}
    attempts = []
    for a in status.attempts:
        o = outcomes.get(a.index)
        choice = a.choice
        obj = a.object_id
        world_obj = choice.world.objects[obj] if 0 <= obj < len(choice.world.objects) else None
        plan = choice.plan
        results = None
        if plan is not None and plan.per_object and 0 <= obj < len(plan.per_object):
            results = plan.per_object[obj]
        dets = _attempt_detections(world_obj, results)
        attempts.append(AttemptReport(
            a.index, o.object if o else "", obj, bool(o.success) if o else False,
            o.reason if o else "not judged (the run ended first)", o.cleared if o else None, dets,
            _grasp_row(choice.grasps, choice.result.index), choice.result.tried,
            [{"rank": int(i), "object": int(choice.grasps.object_id[i]), "reason": r} for i, r in choice.result.failures],
            o.lift_height if o else 0.0, o.max_lift_height if o else 0.0, bool(o.held) if o else False,
            bool(o.collision) if o else False, o.final_opening if o else 0.0, round(a.look_time, 4),
            {"look_s": round(a.look_s, 4), "ik_s": round(choice.result.ik_s, 4), "scene_s": round(choice.scene_s, 4),
             "plan_s": round(getattr(plan, "plan_s", 0.0), 4)}))
    names = [o.name for o in station.objects]
    clearing = station.executive.max_attempts > 1
    lifted = {a.object for a in attempts if a.success}
    cleared = {a.object for a in attempts if a.success and a.cleared}
    on_table = [k for k in range(len(names)) if station.monitor.on_table(run.body_poses, k)]
    left = []
    final = status.final_choice
    reasons = final.object_reasons() if final is not None else []
    for k in on_table:
        # The robot's reason for the cluster nearest this object at the last look.
        reason = "not attempted (attempt limit)" if final is None else "not perceived"
        diagnosis = None
        if final is not None and final.world is not None and final.world.objects:
            centres = [np.mean(o.points, axis=0) for o in final.world.objects]
            p = run.final_poses[k].translation()
            i = int(np.argmin([np.linalg.norm(c[:2] - p[:2]) for c in centres]))
            reason = reasons[i] if i < len(reasons) else reason
            diagnosis = _diagnosis(run, final, i)
        left.append({"object": names[k], "reason": reason, **({"diagnosis": diagnosis} if diagnosis else {})})
    n_ok = len(cleared) if clearing else len(lifted)
    success = n_ok == len(names) and len(names) > 0
    if success:
        reason = ""
    elif len(names) == 1 and attempts:
        reason = attempts[-1].reason or (left[0]["reason"] if left else "")
    elif len(names) == 1:
        reason = f"no feasible grasp: {left[0]['reason']}" if left else status.reason
    else:
        verb = "cleared" if clearing else "lifted"
        reason = f"{n_ok} of {len(names)} {verb}" + "".join(f"; {r['object']}: {r['reason']}" for r in left)
    first = status.attempts[0].choice if status.attempts else final
    plan_summary = _plan_summary(first)
    look_s = sum(a.look_s for a in status.attempts) + status.final_look_s
    sim_wall = max(run.wall_s - look_s - run.settle_s, 1e-9)
    timings = {"build_s": round(station.build_s, 4), "settle_s": round(run.settle_s, 4), "look_s": round(look_s, 4),
               "wall_s": round(run.wall_s, 4), "sim_time_s": round(run.sim_time, 4),
               "realtime_factor": round((run.sim_time - station.scenario.settle_time) / sim_wall, 4)}
    from drake_grasp.reports import pose_summary

    objects = [{"name": n, "settled_pose": pose_summary(a), "final_pose": pose_summary(b), "on_table": k in on_table}
               for k, (n, a, b) in enumerate(zip(names, run.settled_poses, run.final_poses))]
    drawn = getattr(station, "errors", None)  # [errors] issue 15: the trial's drawn errors
    return RunReport(bool(success), reason, station.planner_name, station.condition, objects, len(lifted), len(cleared),
                     attempts, left, plan_summary, status.reason, timings, int(station.scenario.seed),
                     errors=drawn.to_dict() if drawn is not None else {}, second_views=list(status.second_views))


def _attempt_detections(world_obj, per_object) -> list:
    """What the robot believed about the attempted object: each representation's weight (collaborative),
    the detections (database, naive) or the trusted detection."""
    if hasattr(per_object, "representations"):  # a CollaborativePlan
        return [{"model": m, "weight": round(float(w), 4)}
                for m, w in zip(per_object.representations, per_object.weights)][:4]
    if isinstance(per_object, tuple) and per_object and hasattr(per_object[0], "probability"):
        return [{"model": r.model, "probability": round(float(r.probability), 4)} for r in per_object[:3]]
    if world_obj is not None and world_obj.detection is not None:
        d = world_obj.detection
        return [{"model": d.model, "probability": round(float(d.probability), 4)}]
    return []


def _plan_summary(choice) -> dict:
    if choice is None:
        return {}
    grasps, plan = choice.grasps, choice.plan
    return {"planner": getattr(plan, "planner", ""), "n_grasps": int(len(grasps)) if grasps is not None else 0,
            "reason": getattr(plan, "reason", ""),
            "grasps": [_grasp_row(grasps, i) for i in range(min(10, len(grasps)))] if grasps is not None else [],
            "object_reasons": choice.object_reasons()}


# ---------------------------------------------------------------------------------------------------
# One call each: plan, run, execute


def plan_scenario(scenario: Scenario, *, planner: str = "collaborative", condition: str = "database",
                  max_grasps: int = 20, meshcat: Meshcat | None = None, **options):
    """Perceive the scenario and plan once, without executing.

    Returns
    -------
    (PlanReport, ScenePlan): the report (JSON-ready with ``to_dict()``) and the planner's full plan (its
    ``grasps`` a ranked :class:`~drake_grasp.core.GraspSet` over every perceived object).
    """
    station = build_station(scenario, planner=planner, condition=condition, meshcat=meshcat, **options)
    simulator, context = observe(station)
    report = plan_report(station, context, max_grasps=max_grasps)
    report.timings = {"build_s": round(station.build_s, 4), **report.timings}
    plan = station.plan(context)
    if meshcat is not None:
        from drake_grasp.grasp_drawing import draw_grasps
        from drake_grasp.visualization import draw_segmentation

        station.diagram.ForcedPublish(context)
        draw_segmentation(meshcat, station.point_cloud(context)[np.all(np.isfinite(station.point_cloud(context)), 1)],
                          station.segmentation(context))
        draw_grasps(meshcat, plan.grasps, per_object=max(1, 50 // max(1, len(scenario.objects))))
    return report, plan


def run_scenario(scenario: Scenario, *, planner: str = "collaborative", condition: str = "database",
                 meshcat: Meshcat | None = None, record: bool = False, progress=None, **options):
    """Build the station, run it (look, plan, execute, judge; clear the table with several objects) and
    return the :class:`~drake_grasp.reports.RunReport`."""
    station = build_station(scenario, planner=planner, condition=condition, meshcat=meshcat, **options)
    return run_report(run_station(station, record=record, progress=progress))


def execute_grasps(scenario: Scenario, grasps: GraspSet, *, meshcat: Meshcat | None = None, record: bool = False,
                   **options):
    """Try given world-frame grasps (in decreasing confidence, IK-infeasible ones skipped) with the PR2 on the
    scenario, through the station; returns the :class:`~drake_grasp.reports.RunReport`."""
    if not isinstance(grasps, GraspSet):
        raise TypeError(f"grasps must be a GraspSet, got {type(grasps).__name__}")
    station = build_station(scenario, planner="given", grasps=grasps, meshcat=meshcat, **options)
    return run_report(run_station(station, record=record))


# ---------------------------------------------------------------------------------------------------
# Perception alone, and a user's own cloud


@dc.dataclass
class Observation:
    """What the head camera saw after the objects settled (the station's perception, nothing executed)."""

    points: np.ndarray  # (N, 3) valid cloud points, world frame
    n_pixels: int
    segmentation: SegmentationResult
    true_poses: list
    render_s: float
    segment_s: float
    settle_s: float


def look(scenario: Scenario, *, meshcat: Meshcat | None = None,
         segmenter_params: SegmenterParams = SegmenterParams()) -> tuple[Observation, Station, Context]:
    """Settle the scenario's station, render the head camera's cloud and segment it.

    Returns
    -------
    (Observation, the station, its root context at the time of the look)
    """
    station = build_station(scenario, planner="cluster", meshcat=meshcat, segmenter_params=segmenter_params)
    t0 = time.perf_counter()
    simulator, context = observe(station)
    settle_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    points = station.point_cloud(context)
    render_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    segmentation = station.segmentation(context)
    segment_s = time.perf_counter() - t0
    if meshcat is not None:
        station.diagram.ForcedPublish(context)
    valid = points[np.all(np.isfinite(points), axis=1)]
    return (Observation(valid, len(points), segmentation, station.object_poses(context), render_s, segment_s,
                        settle_s), station, context)


@dc.dataclass
class SecondLook:
    """A second view (:func:`look_again`): both viewpoints, the clouds and the plan on the fused cloud."""

    X_WC_first: np.ndarray  # (4, 4) believed camera poses
    X_WC_second: np.ndarray
    first: np.ndarray  # (N, 3) world-frame clouds (valid points)
    second: np.ndarray
    fused: np.ndarray
    segmentation: SegmentationResult  # of the fused cloud
    report: PlanReport
    plan: ScenePlan


def look_again(station: Station, context: Context, p_WT, *, raise_by: float | None = None) -> SecondLook:
    """Take a second view of the scene at ``context``'s state: the torso raised and the head aimed at
    ``p_WT`` (:mod:`drake_grasp.perception.second_view`), fuse it with the first view and plan again with
    the station's planner on the fused cloud (the novel condition's exclusions kept).

    The view is rendered, not simulated: the head and torso motion takes no time here.
    """
    from drake_grasp.perception.second_view import RAISE, fuse_clouds, render_view, second_view_pose

    if station.planner_name == "given":
        raise ValueError("a second view replans: the station must have a planner, not given grasps")
    first = station.point_cloud(context)
    first = first[np.all(np.isfinite(first), axis=1)]
    pose = station.camera.pose
    X_WC = pose.X_WC_output_port.Eval(pose.GetMyContextFromRoot(context)).GetAsMatrix4()
    X_WC2 = second_view_pose(X_WC, p_WT, raise_by=RAISE if raise_by is None else raise_by)
    second = render_view(station, context, X_WC2, seed=int(station.scenario.seed) + 1)
    fused = fuse_clouds(first, second)
    exclude = (sorted({o.model for o in station.scenario.objects if o.model}) if station.condition == "novel"
               else ())
    report, plan, segmentation = _plan_cloud(fused, planner=station.planner_name, exclude=exclude,
                                             segmenter_params=station.segmenter.params)
    return SecondLook(X_WC, X_WC2, first, second, fused, segmentation, report, plan)


def _plan_cloud(points: np.ndarray, *, planner: str = "collaborative", exclude=(), top_detections: int = 10,
               segmenter_params: SegmenterParams = SegmenterParams(), max_grasps: int = 20,
               cluster_calibration: ScoreCalibration | None = None, recognition_database=None):
    """:func:`plan_cloud`, also returning the segmentation: (PlanReport, ScenePlan, SegmentationResult)."""
    from pydrake.common.value import AbstractValue
    from pydrake.perception import BaseField, Fields, PointCloud
    from pydrake.systems.primitives import ConstantValueSource

    from drake_grasp.recognition.recognizer import ObjectRecognizer
    from drake_grasp.reports import PlanReport, segmentation_summary

    if planner not in PLANNERS:
        raise ValueError(f"planner must be one of {PLANNERS}, got {planner!r}")
    points = np.asarray(points, float).reshape(-1, 3)
    cloud = PointCloud(len(points), Fields(BaseField.kXYZs))
    cloud.mutable_xyzs()[:] = points.T
    builder = DiagramBuilder()
    source = builder.AddNamedSystem("cloud", ConstantValueSource(AbstractValue.Make(cloud)))
    segmenter = builder.AddNamedSystem("segmenter", PointCloudSegmenter(segmenter_params))
    builder.Connect(source.get_output_port(), segmenter.point_cloud_input_port)
    recognizer = None
    if planner != "cluster":
        recognizer = builder.AddNamedSystem("recognizer", ObjectRecognizer(recognition_database, exclude=tuple(exclude),
                                                                           top=top_detections))
        builder.Connect(segmenter.segmentation_output_port, recognizer.segmentation_input_port)
    _, _, chosen = add_planners(builder, segmenter.segmentation_output_port,
                                recognizer.detections_output_port if recognizer else None, planner,
                                top_detections=top_detections, cluster_calibration=cluster_calibration)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    t0 = time.perf_counter()
    segmentation = segmenter.segmentation_output_port.Eval(segmenter.GetMyContextFromRoot(context))
    t1 = time.perf_counter()
    detections = recognizer.detections_output_port.Eval(recognizer.GetMyContextFromRoot(context)) if recognizer else None
    t2 = time.perf_counter()
    plan = chosen.GetOutputPort("plan").Eval(chosen.GetMyContextFromRoot(context))
    t3 = time.perf_counter()
    rows = [_grasp_row(plan.grasps, i) for i in range(min(max_grasps, len(plan.grasps)))]
    report = PlanReport(planner, "novel" if exclude else "database", int(len(plan.grasps)), rows,
                        _object_rows(segmentation, detections, plan), plan.reason, segmentation_summary(segmentation),
                        {"segment_s": round(t1 - t0, 4), "recognize_s": round(t2 - t1, 4), "plan_s": round(t3 - t2, 4)})
    return report, plan, segmentation


def plan_cloud(points: np.ndarray, *, planner: str = "collaborative", exclude=(), top_detections: int = 10,
               segmenter_params: SegmenterParams = SegmenterParams(), max_grasps: int = 20,
               cluster_calibration: ScoreCalibration | None = None, recognition_database=None):
    """Segment a user's world-frame cloud and plan with the station's planner systems (no robot, no physics).

    Parameters
    ----------
    points : (N, 3) world frame, metres, z up (non-finite points are ignored).
    planner : "collaborative", "naive", "cluster" or "database" (the oracle needs a known world).
    exclude : model names left out of the recognizer's database (the novel-object condition).

    Returns
    -------
    (PlanReport, ScenePlan)
    """
    report, plan, _ = _plan_cloud(points, planner=planner, exclude=exclude, top_detections=top_detections,
                                  segmenter_params=segmenter_params, max_grasps=max_grasps,
                                  cluster_calibration=cluster_calibration, recognition_database=recognition_database)
    return report, plan
