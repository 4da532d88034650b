"""IK feasibility filter: can the PR2's right arm execute a grasp, and along which joint path?

For a grasp X_WG (grasp frame G in the world, docs/core.md) and its opening width, :func:`plan_grasp`
looks for a collision-free execution with Drake's ``InverseKinematics``:

1. the **grasp** configuration: G within 2 mm and 2 degrees of X_WG, joint limits, clearance from the
   table and between robot links (the hand may touch the object here; the rest of the arm may not);
2. the **pregrasp** configuration 10 cm back along the approach axis (-x_G), clear of the table
   *and* the object;
3. the straight-line **approach** pregrasp -> grasp, the **lift** (up) and the **move to the side**,
   each solved as Cartesian waypoints every 2 cm and checked densely along the joint path: table,
   self and arm-object clearance through SceneGraph, and the palm and fingers against points sampled
   on the object's surface (works for non-convex objects, where SceneGraph's distance queries only
   see the convex hull);
4. the **transit** from the arm's current configuration to the pregrasp (joint space, through a
   raised waypoint if the direct path hits something).

A parallel-jaw grasp is unchanged by a half turn about its approach axis, so the grasp's twin
X_WG * Rx(pi) is tried too; the first feasible of the two is kept. IK seeds are a fixed list of
nominal arm configurations followed by random ones from ``np.random.default_rng(seed)``, so the same
seed gives the same plan.

The result is a :class:`GraspPlan`: the joint path (segments of (k, 7) knots) or the reason it failed,
one of the ``REASON_*`` strings (with a short detail appended).

:class:`PlanningScene` is the kinematic world the checks run in (its own plant and SceneGraph, the
object welded at its estimated pose); :class:`IkFeasibilityFilter` is the thin LeafSystem.
"""

from __future__ import annotations

import dataclasses as dc
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import trimesh
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    CollisionFilterDeclaration,
    ProximityProperties,
    Convex,
    Cylinder,
    GeometrySet,
    Mesh,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.solvers import SnoptSolver
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem

from drake_grasp.core import GraspSet
from drake_grasp.execution import robot as pr2_model
from drake_grasp.execution.world_model import WorldModel
from drake_grasp.scenario import Scenario

REASON_TOO_WIDE = "wider than the gripper opening"
REASON_OUT_OF_REACH = "out of reach"
REASON_TABLE_GRASP = "in collision with the table at the grasp"
REASON_OBJECT_GRASP = "arm in collision with the object at the grasp"
REASON_SELF_GRASP = "self-collision at the grasp"
REASON_OBSTACLE_GRASP = "in collision with another object at the grasp"
REASON_PREGRASP_REACH = "pregrasp out of reach"
REASON_TABLE_PREGRASP = "in collision with the table at the pregrasp"
REASON_OBJECT_PREGRASP = "in collision with the object at the pregrasp"
REASON_SELF_PREGRASP = "self-collision at the pregrasp"
REASON_OBSTACLE_PREGRASP = "in collision with another object at the pregrasp"
REASON_APPROACH = "approach collides"
REASON_LIFT = "lift infeasible"
REASON_SIDE = "move to the side infeasible"
REASON_TRANSIT = "transit collides"
REASON_DROP = "the drop zone is unreachable"
REASON_NO_IK = "no IK solution"

#: The arm's nominal configurations tried first as IK seeds (side and overhead reaches, elbow out).
NOMINAL_SEEDS = np.array([
    [-0.3, 0.4, -1.4, -1.6, 1.4, -0.9, 0.0],
    [-0.3, 0.3, 0.0, -1.5, 0.0, -0.5, 0.0],
    [-0.6, 0.2, -1.5, -1.8, 1.5, -1.2, 1.5],
    [0.0, 0.6, -1.0, -1.2, 0.0, -1.0, 0.0],
    [-0.8, 0.0, -2.0, -1.6, 0.0, -0.4, 0.0],
])

#: Stage of a plan at which the twin grasp can differ (see plan_grasp).
_TRANSIT_STAGE = 6

# Contact categories of a geometry pair, for failure reasons.
_TABLE, _OBJECT, _OBSTACLE, _SELF = "table", "object", "obstacle", "self"


@dc.dataclass(frozen=True)
class IkParams:
    """Tolerances and geometry of the feasibility check (metres, radians)."""

    position_tolerance: float = 0.002
    orientation_tolerance: float = math.radians(2.0)
    pregrasp_distance: float = 0.10
    lift_height: float = 0.12  # the task asks for at least 0.10
    side_distance: float = 0.25  # the task asks for at least 0.20
    side_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)  # away from the table centre
    #: Clearance the IK enforces between every checked pair (table, self, object where checked).
    ik_clearance: float = 0.005
    #: Clearance required along the checked paths (a little less than the IK's, for interpolation).
    path_clearance: float = 0.002
    #: Object points may enter the gripper boxes by this much (the boxes are slightly generous).
    point_tolerance: float = 0.002
    #: Extra opening beyond the grasp width during the approach, capped by the maximum opening.
    opening_margin: float = 0.01
    waypoint_spacing: float = 0.02  # Cartesian waypoints along straight-line moves
    max_joint_step: float = 0.02  # dense path checks: largest joint change between samples (rad)
    max_line_deviation: float = 0.005  # G's origin may leave the straight line by this much
    num_random_seeds: int = 6
    #: Give up on a grasp after this many seeds whose pose is reachable but in collision.
    max_collision_ik: int = 3
    transit_raise: float = 0.15  # height of the raised waypoint tried when the direct transit collides
    object_points: int = 2000  # surface samples of the object for the gripper check
    #: Table clearing: after the move to the side, carry the object in joint space to the arm's home
    #: configuration (the hand above the drop zone beside the table, out of the camera's view).
    drop: bool = False


@dc.dataclass
class GraspPlan:
    """Outcome of the feasibility check for one grasp.

    Attributes
    ----------
    feasible : bool
    reason : str
        Empty when feasible, otherwise a ``REASON_*`` string, possibly with a detail after ": ".
    X_WG : ndarray, shape (4, 4)
        The grasp as executed: the input or its Rx(pi) twin.
    flipped : bool
        True when the twin was used.
    width : float
        The grasp's width (m).
    opening : float
        Gripper opening during the transit and the approach (m).
    segments : dict[str, ndarray]
        Joint-space knots (k, 7) of ``transit`` (current -> pregrasp), ``approach`` (pregrasp ->
        grasp), ``lift`` and ``side``; consecutive segments share their end knots. Empty when
        infeasible.
    q : dict[str, ndarray]
        Key configurations (7,): ``pregrasp``, ``grasp``, ``lift``, ``side``.
    ik_s : float
        Wall time spent (s).
    """

    feasible: bool
    reason: str
    X_WG: np.ndarray
    flipped: bool = False
    width: float = 0.0
    opening: float = pr2_model.DEFAULT_OPEN
    segments: dict = dc.field(default_factory=dict)
    q: dict = dc.field(default_factory=dict)
    ik_s: float = 0.0


class _Failure(Exception):
    def __init__(self, reason: str, stage: int):
        super().__init__(reason)
        self.reason, self.stage = reason, stage


# --- geometry helpers (pure numpy) ----------------------------------------------------------------


def twin(X_WG: np.ndarray) -> np.ndarray:
    """The same parallel-jaw grasp turned half a turn about its approach axis: X_WG * Rx(pi)."""
    X = np.array(X_WG, float, copy=True)
    X[:3, 1:3] *= -1.0
    return X


def offset_pose(X_WG: np.ndarray, d_G=(0.0, 0.0, 0.0), d_W=(0.0, 0.0, 0.0)) -> np.ndarray:
    """X_WG translated by ``d_G`` (expressed in G) and ``d_W`` (in W); same orientation."""
    X = np.array(X_WG, float, copy=True)
    X[:3, 3] += X[:3, :3] @ np.asarray(d_G, float) + np.asarray(d_W, float)
    return X


def points_in_gripper(points_G: np.ndarray, opening: float, tolerance: float = 0.0) -> str:
    """Which gripper box (palm or a finger) contains any of the points, or ``""``.

    Parameters
    ----------
    points_G : ndarray, shape (N, 3)
        Points in the grasp frame G.
    opening : float
        Gripper opening (m).
    tolerance : float
        Points within this depth of a box's faces do not count.
    """
    pts = np.asarray(points_G, float).reshape(-1, 3)
    for name, lo, hi in pr2_model.gripper_boxes(opening):
        inside = np.all((pts > lo + tolerance) & (pts < hi - tolerance), axis=1)
        if np.any(inside):
            return name
    return ""


def shape_to_trimesh(shape) -> trimesh.Trimesh | None:
    """A trimesh of a SceneGraph shape in its geometry frame (None for unsupported shapes)."""
    if isinstance(shape, Box):
        return trimesh.creation.box(extents=[shape.width(), shape.depth(), shape.height()])
    if isinstance(shape, Cylinder):
        return trimesh.creation.cylinder(radius=shape.radius(), height=shape.length(), sections=64)
    if isinstance(shape, Sphere):
        return trimesh.creation.icosphere(subdivisions=3, radius=shape.radius())
    if isinstance(shape, (Mesh, Convex)):
        source = shape.source()
        if not source.is_path():
            return None
        mesh = trimesh.load(str(source.path()), force="mesh", process=False)
        mesh.apply_scale(shape.scale3())
        return mesh if not isinstance(shape, Convex) else mesh.convex_hull
    return None


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> np.ndarray:
    """(count, 3) points on a mesh surface plus its vertices, deterministic for a seed."""
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.vstack([np.asarray(mesh.vertices), points])


# --- the planning world ---------------------------------------------------------------------------


@dc.dataclass
class _SceneObject:
    """An object of the planning scene: its collision geometries and the points of the gripper check."""

    geometry_ids: list
    points_W: np.ndarray


class PlanningScene:
    """The PR2, a table and objects, for planning: the kinematic world the IK filter checks against.

    Two ways to build one:

    * ``PlanningScene(scenario, object_sdf, X_WO)``: known geometry (the scenario's table, one object model
      welded at ``X_WO``); for tests and for experiments on known objects;
    * :meth:`from_world_model`: what the robot perceived (:class:`~drake_grasp.execution.world_model.WorldModel`):
      the estimated table slab and each object's solid as convex obstacles, and each object's points for
      the gripper check. This is what the station plans with.

    One object at a time is the **target** (the one being grasped, :meth:`select_target`): the hand may
    touch it at the grasp and carries it afterwards; every other object is an obstacle like the table.

    Parameters
    ----------
    scenario : Scenario
        Table and torso height.
    object_sdf : str or Path, optional
        SDFormat model of the object (one link); welded at ``X_WO``.
    X_WO : RigidTransform or ndarray (4, 4), optional
        Pose of the object frame in the world.
    object_points_W : ndarray, shape (N, 3), optional
        Points of the object in the world for the gripper check (e.g. the segmented cloud). Defaults
        to samples of the object's collision geometry.
    params : IkParams

    Notes
    -----
    Three contexts per target hold three collision-filter settings of the same world: ``full`` (every
    pair), ``grasp`` (the hand may touch the target: hand-target pairs are filtered and left to the point
    check) and ``carry`` (the target moves with the hand: every robot-target pair is filtered).
    """

    def __init__(
        self,
        scenario: Scenario,
        object_sdf: str | Path | None = None,
        X_WO=None,
        object_points_W: np.ndarray | None = None,
        params: IkParams = IkParams(),
    ):
        from drake_grasp.world import add_table

        def add_world(plant):
            add_table(plant, scenario)
            if object_sdf is None:
                return [], None
            if X_WO is None:
                raise ValueError("X_WO is required with object_sdf")
            X = X_WO if isinstance(X_WO, RigidTransform) else RigidTransform(np.asarray(X_WO))
            parser = Parser(plant)
            parser.SetAutoRenaming(True)
            (instance,) = parser.AddModels(str(object_sdf))
            (body_index,) = plant.GetBodyIndices(instance)
            body = plant.get_body(body_index)
            plant.WeldFrames(plant.world_frame(), body.body_frame(), X)
            return [body], X

        self.scenario = scenario
        self._build(scenario.torso_height, params, add_world, object_points_W)

    @classmethod
    def from_world_model(cls, world, torso_height: float, params: IkParams = IkParams()) -> "PlanningScene":
        """The planning scene of a perceived :class:`~drake_grasp.execution.world_model.WorldModel`.

        The table is its estimated slab, each object the convex hull of its solid; no true geometry.
        """
        scene = cls.__new__(cls)
        scene.scenario = None
        registered = {}

        def add_world(plant):
            world_body = plant.world_body()
            if world.table is not None:
                slab = world.table_slab()
                plant.RegisterCollisionGeometry(world_body, RigidTransform(), Convex(slab.T, "perceived_table"),
                                                "perceived_table", ProximityProperties())
            for i, obj in enumerate(world.objects):
                gid = plant.RegisterCollisionGeometry(
                    world_body, RigidTransform(), Convex(np.asarray(obj.solid, float).T, f"perceived_object_{i}"),
                    f"perceived_object_{i}", ProximityProperties())
                registered[i] = gid
            return [], None

        scene._build(torso_height, params, add_world, None)
        scene._world_ids = [g for g in scene._world_ids if g not in set(registered.values())]
        scene._objects = [_SceneObject([registered[i]], np.asarray(o.gripper_points, float))
                          for i, o in enumerate(world.objects)]
        scene._set_categories()
        scene.select_target(0 if scene._objects else -1)
        return scene

    def _build(self, torso_height: float, params: IkParams, add_world, object_points_W) -> None:
        self.params = params
        builder = DiagramBuilder()
        # Discrete so the model's PD gains are accepted; only kinematics and geometry are used.
        plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.001), builder)
        self.pr2 = pr2_model.add_pr2(plant, torso_height, couple_fingers=False)
        bodies, X_WO = add_world(plant)
        plant.Finalize()
        self.plant, self.scene_graph = plant, scene_graph
        self.diagram = builder.Build()
        self.X_WO = X_WO
        self.object_body = bodies[0] if bodies else None

        inspector = scene_graph.model_inspector()
        robot_bodies = set(self.pr2.robot_bodies())
        hand = set(self.pr2.gripper_bodies())
        self._robot_ids, self._hand_ids = [], []
        self._world_ids = []  # the table and perceived obstacles
        body_ids = {b.index(): [] for b in bodies}
        shapes_O = []
        for gid in inspector.GetAllGeometryIds(Role.kProximity):
            body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
            if body.index() in robot_bodies:
                self._robot_ids.append(gid)
                if body.index() in hand:
                    self._hand_ids.append(gid)
            elif body.index() in body_ids:
                body_ids[body.index()].append(gid)
                shapes_O.append((inspector.GetShape(gid), inspector.GetPoseInFrame(gid)))
            else:
                self._world_ids.append(gid)
        self._objects = []
        for body in bodies:
            if object_points_W is not None:
                points = np.asarray(object_points_W, float).reshape(-1, 3)
            else:
                per = max(1, params.object_points // max(1, len(shapes_O)))
                pts = []
                for k, (shape, X_OS) in enumerate(shapes_O):
                    mesh = shape_to_trimesh(shape)
                    if mesh is not None:
                        pts.append(RigidTransform(X_WO.GetAsMatrix4() @ X_OS.GetAsMatrix4()).multiply(
                            sample_surface(mesh, per, seed=k).T).T)
                points = np.vstack(pts) if pts else np.zeros((0, 3))
            self._objects.append(_SceneObject(body_ids[body.index()], points))
        self._set_categories()
        self._contexts_by_target = {}
        self.select_target(0 if self._objects else -1)
        self._init_kinematics()

    def _set_categories(self) -> None:
        self._object_ids_all = {gid for o in self._objects for gid in o.geometry_ids}
        self._contexts_by_target = {}

    @property
    def n_objects(self) -> int:
        return len(self._objects)

    @property
    def target(self) -> int:
        return self._target

    def nearest_object(self, p_W) -> int:
        """Index of the object whose points come nearest ``p_W`` (3,), or -1 without objects."""
        best, best_d = -1, np.inf
        for k, obj in enumerate(self._objects):
            if len(obj.points_W):
                d = float(np.min(np.linalg.norm(obj.points_W - np.asarray(p_W, float), axis=1)))
                if d < best_d:
                    best, best_d = k, d
        return best

    def select_target(self, index: int) -> None:
        """Make object ``index`` the target (-1: none, every object an obstacle)."""
        if not -1 <= index < len(self._objects):
            raise IndexError(f"target {index} requested, the scene has {len(self._objects)} objects")
        self._target = int(index)
        target_ids = self._objects[index].geometry_ids if index >= 0 else []
        self._object_ids = list(target_ids)
        self._category = {gid: _TABLE for gid in self._world_ids}
        for gid in self._object_ids_all:
            self._category[gid] = _OBSTACLE
        for gid in target_ids:
            self._category[gid] = _OBJECT
        self.object_points_W = self._objects[index].points_W if index >= 0 else np.zeros((0, 3))
        if index not in self._contexts_by_target:
            contexts = {}
            for mode in ("full", "grasp", "carry"):
                ctx = self.diagram.CreateDefaultContext()
                if target_ids and mode != "full":
                    others = self._hand_ids if mode == "grasp" else self._robot_ids
                    manager = self.scene_graph.collision_filter_manager(
                        self.scene_graph.GetMyMutableContextFromRoot(ctx))
                    manager.Apply(CollisionFilterDeclaration().ExcludeBetween(
                        GeometrySet(others), GeometrySet(target_ids)))
                contexts[mode] = ctx
            self._contexts_by_target[index] = contexts
        self.contexts = self._contexts_by_target[index]

    def _init_kinematics(self) -> None:
        plant = self.plant
        self._q_index = self.pr2.arm_position_indices()
        self._finger_index = self.pr2.finger_position_indices()
        self.q_lower = plant.GetPositionLowerLimits()[self._q_index]
        self.q_upper = plant.GetPositionUpperLimits()[self._q_index]
        self._continuous = np.array([n in pr2_model.CONTINUOUS_JOINTS for n in pr2_model.ARM_JOINTS])

        # Arm geometry for the quick reach test: the shoulder lift joint circles the pan axis; the
        # wrist is at most the straight arm's length from it.
        ctx = self.set_q("full", np.zeros(7), pr2_model.DEFAULT_OPEN)
        where = {n: plant.GetFrameByName(n, self.pr2.instance).CalcPoseInWorld(ctx).translation()
                 for n in ("r_shoulder_pan_link", "r_shoulder_lift_link", "r_wrist_flex_link")}
        self.p_W_pan = where["r_shoulder_pan_link"]
        self.lift_radius = float(np.linalg.norm(where["r_shoulder_lift_link"] - self.p_W_pan))
        self.arm_length = float(np.linalg.norm(where["r_wrist_flex_link"] - where["r_shoulder_lift_link"]))
        pan = self.pr2.joint(pr2_model.ARM_JOINTS[0])
        self.pan_range = (pan.position_lower_limits()[0], pan.position_upper_limits()[0])

    # -- configuration helpers --

    def plant_context(self, mode: str = "full") -> Context:
        return self.plant.GetMyMutableContextFromRoot(self.contexts[mode])

    def set_q(self, mode: str, q_arm: np.ndarray, opening: float) -> Context:
        ctx = self.plant_context(mode)
        q = np.zeros(self.plant.num_positions())
        q[self._q_index] = q_arm
        q[self._finger_index] = opening / 2
        self.plant.SetPositions(ctx, q)
        return ctx

    def X_WG(self, q_arm: np.ndarray, opening: float = pr2_model.DEFAULT_OPEN) -> np.ndarray:
        """Forward kinematics of the grasp frame (4, 4)."""
        ctx = self.set_q("full", q_arm, opening)
        return self.pr2.grasp_frame.CalcPoseInWorld(ctx).GetAsMatrix4()

    def collisions(self, mode: str, q_arm: np.ndarray, opening: float, clearance: float) -> list[tuple[str, float]]:
        """Geometry pairs closer than ``clearance`` at a configuration: (category, distance), sorted."""
        ctx = self.set_q(mode, q_arm, opening)
        query = self.plant.get_geometry_query_input_port().Eval(ctx)
        out = []
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(max_distance=clearance):
            if pair.distance >= clearance:
                continue
            cats = {self._category.get(pair.id_A, _SELF), self._category.get(pair.id_B, _SELF)}
            cat = next((c for c in (_TABLE, _OBSTACLE, _OBJECT) if c in cats), _SELF)
            out.append((cat, float(pair.distance)))
        return sorted(out, key=lambda c: c[1])

    def object_points_in_gripper(self, X_WG: np.ndarray, opening: float) -> str:
        if len(self.object_points_W) == 0:
            return ""
        X_GW = np.linalg.inv(X_WG)
        points_G = self.object_points_W @ X_GW[:3, :3].T + X_GW[:3, 3]
        return points_in_gripper(points_G, opening, self.params.point_tolerance)

    def unwrap(self, q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """q with its continuous joints moved by whole turns to be nearest q_ref."""
        q = np.array(q, float, copy=True)
        c = self._continuous
        q[c] += 2 * np.pi * np.round((q_ref[c] - q[c]) / (2 * np.pi))
        return q

    def random_seeds(self, rng: np.random.Generator, n: int) -> np.ndarray:
        lo = np.where(self._continuous, -np.pi, self.q_lower)
        hi = np.where(self._continuous, np.pi, self.q_upper)
        return rng.uniform(lo, hi, size=(n, 7))

    def reach_excess(self, X_WG: np.ndarray) -> float:
        """How far (m) the wrist of a grasp lies beyond the arm's reach (<= 0: maybe reachable).

        A necessary condition only: the wrist (0.18 m behind G) must be within the straight arm's
        length of the shoulder lift joint for some pan angle within the limits.
        """
        p_W_wrist = X_WG[:3, 3] - pr2_model.TOOL_OFFSET * X_WG[:3, 0]
        theta = np.linspace(*self.pan_range, 181)
        p_lift = self.p_W_pan + self.lift_radius * np.stack([np.cos(theta), np.sin(theta), 0 * theta], axis=1)
        return float(np.min(np.linalg.norm(p_lift - p_W_wrist, axis=1)) - self.arm_length)

    # -- inverse kinematics --

    def solve_ik(
        self,
        X_WG: np.ndarray,
        q_seed: np.ndarray,
        opening: float,
        *,
        mode: str | None,
        q_nominal: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """An arm configuration (7,) putting G at X_WG within tolerance, or None.

        ``mode`` selects the collision context whose pairs must keep ``ik_clearance``; ``None`` solves
        the pose alone. A quadratic cost keeps the solution near ``q_nominal`` (default: the seed).
        """
        p = self.params
        ctx = self.plant_context(mode or "full")
        ik = InverseKinematics(self.plant, ctx, with_joint_limits=True)
        q = ik.q()
        X = RigidTransform(np.asarray(X_WG, float))
        # A box of half-side tol/sqrt(3) keeps |error| <= tol with smooth constraints.
        h = np.full(3, p.position_tolerance / math.sqrt(3.0))
        G = self.pr2.grasp_frame
        ik.AddPositionConstraint(G, np.zeros(3), self.plant.world_frame(), X.translation() - h, X.translation() + h)
        ik.AddOrientationConstraint(self.plant.world_frame(), X.rotation(), G, RotationMatrix(), p.orientation_tolerance)
        if mode is not None:
            ik.AddMinimumDistanceLowerBoundConstraint(p.ik_clearance, 0.02)
        prog = ik.get_mutable_prog()
        f = opening / 2
        prog.AddBoundingBoxConstraint(np.full(2, f), np.full(2, f), q[self._finger_index])
        q_nom = np.asarray(q_seed if q_nominal is None else q_nominal, float)
        prog.AddQuadraticErrorCost(np.eye(7), q_nom, q[self._q_index])
        full_seed = np.zeros(self.plant.num_positions())
        full_seed[self._q_index] = q_seed
        full_seed[self._finger_index] = f
        prog.SetInitialGuess(q, full_seed)
        result = SnoptSolver().Solve(prog)
        if not result.is_success():
            return None
        q_arm = result.GetSolution(q)[self._q_index]
        return q_arm if self.pose_error_ok(q_arm, X_WG, opening) else None

    def pose_error_ok(self, q_arm, X_WG, opening, slack: float = 1.05) -> bool:
        """Whether FK of q_arm puts G within the tolerances of X_WG (a guard on the solver)."""
        X = self.X_WG(q_arm, opening)
        dp = np.linalg.norm(X[:3, 3] - X_WG[:3, 3])
        R = X[:3, :3].T @ np.asarray(X_WG)[:3, :3]
        angle = math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
        p = self.params
        return dp <= p.position_tolerance * slack and angle <= p.orientation_tolerance * slack


# --- planning -------------------------------------------------------------------------------------


def _reason_for(collisions: list[tuple[str, float]], where: str) -> str:
    reasons = {
        "grasp": {_TABLE: REASON_TABLE_GRASP, _OBJECT: REASON_OBJECT_GRASP, _OBSTACLE: REASON_OBSTACLE_GRASP,
                  _SELF: REASON_SELF_GRASP},
        "pregrasp": {_TABLE: REASON_TABLE_PREGRASP, _OBJECT: REASON_OBJECT_PREGRASP,
                     _OBSTACLE: REASON_OBSTACLE_PREGRASP, _SELF: REASON_SELF_PREGRASP},
    }[where]
    return reasons[collisions[0][0]] if collisions else REASON_NO_IK


def _straight_line(scene: PlanningScene, q0: np.ndarray, X_start: np.ndarray, X_end: np.ndarray,
                   opening: float, mode: str) -> np.ndarray | None:
    """Knots (k, 7) of a straight Cartesian move of G from X_start (at q0) to X_end, or None."""
    p = scene.params
    length = np.linalg.norm(X_end[:3, 3] - X_start[:3, 3])
    n = max(1, int(math.ceil(length / p.waypoint_spacing)))
    knots = [q0]
    for k in range(1, n + 1):
        X = offset_pose(X_start, d_W=(X_end[:3, 3] - X_start[:3, 3]) * k / n)
        q = scene.solve_ik(X, knots[-1], opening, mode=None, q_nominal=knots[-1])
        if q is not None and scene.collisions(mode, q, opening, p.ik_clearance):
            # The nearest pose solution swings a link too close to something: ask for clearance.
            q_c = scene.solve_ik(X, q, opening, mode=mode, q_nominal=knots[-1])
            q = q if q_c is None else q_c
        if q is None:
            return None
        knots.append(scene.unwrap(q, knots[-1]))
    return np.array(knots)


def _dense(knots: np.ndarray, max_step: float) -> np.ndarray:
    """Joint-space samples along a polyline of knots, no joint moving more than max_step between."""
    out = [knots[0]]
    for a, b in zip(knots[:-1], knots[1:]):
        n = max(1, int(math.ceil(np.max(np.abs(b - a)) / max_step)))
        out += [a + (b - a) * s for s in np.arange(1, n + 1) / n]
    return np.array(out)


def _check_path(scene: PlanningScene, knots: np.ndarray, opening: float, mode: str, *,
                line: tuple[np.ndarray, np.ndarray] | None = None, gripper_points: bool = False) -> str:
    """Why a joint path fails (a short phrase: what it hits, or that it leaves the line), or ``""``."""
    p = scene.params
    for q in _dense(knots, p.max_joint_step):
        if line is not None or gripper_points:
            X = scene.X_WG(q, opening)
            if gripper_points:
                box = scene.object_points_in_gripper(X, opening)
                if box:
                    return f"the object is in the {box.replace('_', ' ')}"
            if line is not None:
                a, b = line
                ab = b - a
                s = np.clip(np.dot(X[:3, 3] - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
                if np.linalg.norm(X[:3, 3] - (a + s * ab)) > p.max_line_deviation:
                    return "leaves the straight line"
        hits = scene.collisions(mode, q, opening, p.path_clearance)
        if hits:
            return {_SELF: "self-collision", _OBSTACLE: "with another object"}.get(hits[0][0], "with the " + hits[0][0])
    return ""


def _drop_path(scene: PlanningScene, q_side: np.ndarray, X_side: np.ndarray, width: float) -> np.ndarray | None:
    """Joint knots carrying the target from the side pose to the home configuration, or None.

    Straight in joint space if that is clear of the table and the other objects, else through a waypoint
    raised above the side pose.
    """
    p = scene.params
    q_home = scene.unwrap(pr2_model.HOME_Q_ARM, q_side)
    direct = np.array([q_side, q_home])
    if not _check_path(scene, direct, width, "carry"):
        return direct
    X_up = offset_pose(X_side, d_W=(0.0, 0.0, p.transit_raise))
    q_up = scene.solve_ik(X_up, q_side, width, mode="carry", q_nominal=q_side)
    if q_up is None:
        return None
    raised = np.array([q_side, scene.unwrap(q_up, q_side), q_home])
    return None if _check_path(scene, raised, width, "carry") else raised


def _plan_one(scene: PlanningScene, X_WG: np.ndarray, width: float, q_start: np.ndarray,
              seeds: np.ndarray) -> GraspPlan:
    """Plan one orientation of a grasp (no twin); raises _Failure with the furthest stage reached."""
    p = scene.params
    opening = float(min(pr2_model.MAX_OPENING, max(pr2_model.DEFAULT_OPEN, width + p.opening_margin)))
    X_pre = offset_pose(X_WG, d_G=(-p.pregrasp_distance, 0.0, 0.0))
    X_lift = offset_pose(X_WG, d_W=(0.0, 0.0, p.lift_height))
    X_side = offset_pose(X_lift, d_W=np.asarray(p.side_direction, float) * p.side_distance)

    best = _Failure(f"{REASON_OUT_OF_REACH}: no arm configuration puts the gripper there "
                    f"(IK from {len(seeds)} seeds)", 0)

    def fail(reason, stage):
        nonlocal best
        if stage > best.stage:
            best = _Failure(reason, stage)

    collision_failures = 0
    for seed in seeds:
        if collision_failures >= p.max_collision_ik:
            break
        # Grasp: the pose alone first (cheap, and tells "out of reach" from "in collision").
        # Pulled towards the start configuration: shorter transits, and the first seed that works
        # gives a natural posture.
        q_g = scene.solve_ik(X_WG, seed, opening, mode=None, q_nominal=q_start)
        if q_g is None:
            continue
        hits = scene.collisions("grasp", q_g, opening, p.ik_clearance)
        if hits:
            q_c = scene.solve_ik(X_WG, q_g, opening, mode="grasp", q_nominal=q_start)
            if q_c is None:
                fail(_reason_for(hits, "grasp"), 1)
                collision_failures += 1
                continue
            q_g = q_c
        # Pregrasp: near the grasp configuration so the approach is a short joint move.
        q_p = scene.solve_ik(X_pre, q_g, opening, mode=None, q_nominal=q_g)
        if q_p is None:
            fail(REASON_PREGRASP_REACH, 2)
            continue
        hits = scene.collisions("full", q_p, opening, p.ik_clearance)
        if hits:
            q_c = scene.solve_ik(X_pre, q_p, opening, mode="full", q_nominal=q_g)
            if q_c is None:
                fail(_reason_for(hits, "pregrasp"), 2)
                collision_failures += 1
                continue
            q_p = q_c
        q_p = scene.unwrap(q_p, q_g)
        # Approach: Cartesian waypoints from the pregrasp to the grasp, checked densely.
        approach = _straight_line(scene, q_p, X_pre, X_WG, opening, "grasp")
        if approach is None:
            fail(REASON_APPROACH + ": no IK along the line", 3)
            continue
        why = _check_path(scene, approach, opening, "grasp", line=(X_pre[:3, 3], X_WG[:3, 3]),
                          gripper_points=True)
        if why:
            fail(f"{REASON_APPROACH}: {why}", 3)
            continue
        q_g = approach[-1]
        # Lift and move to the side, carrying the object (robot-object pairs filtered).
        # The fingers hold the object now: check them at the grasp width.
        lift = _straight_line(scene, q_g, X_WG, X_lift, width, "carry")
        why = "no IK" if lift is None else _check_path(scene, lift, width, "carry",
                                                         line=(X_WG[:3, 3], X_lift[:3, 3]))
        if why:
            fail(f"{REASON_LIFT}: {why}", 4)
            continue
        side = _straight_line(scene, lift[-1], X_lift, X_side, width, "carry")
        why = "no IK" if side is None else _check_path(scene, side, width, "carry",
                                                         line=(X_lift[:3, 3], X_side[:3, 3]))
        if why:
            fail(f"{REASON_SIDE}: {why}", 5)
            continue
        # Transit from the current configuration: whole turns of the rolls chosen nearest q_start.
        shift = scene.unwrap(q_p, q_start) - q_p
        approach, lift, side = approach + shift, lift + shift, side + shift
        q_p = approach[0]
        transit = np.array([q_start, q_p])
        if _check_path(scene, transit, opening, "full"):
            X_up = offset_pose(X_pre, d_W=(0.0, 0.0, p.transit_raise))
            q_up = scene.solve_ik(X_up, q_p, opening, mode="full", q_nominal=q_p)
            transit = None if q_up is None else np.array([q_start, scene.unwrap(q_up, q_p), q_p])
            why = "no IK for the raised waypoint" if transit is None else _check_path(
                scene, transit, opening, "full")
            if why:
                fail(f"{REASON_TRANSIT}: {why}", _TRANSIT_STAGE)
                continue
        segments = {"transit": transit, "approach": approach, "lift": lift, "side": side}
        q = {"pregrasp": q_p, "grasp": approach[-1], "lift": lift[-1], "side": side[-1]}
        if p.drop:
            drop = _drop_path(scene, side[-1], X_side, width)
            if drop is None:
                fail(f"{REASON_DROP}: the carry to the arm's home configuration collides", _TRANSIT_STAGE)
                continue
            segments["drop"], q["drop"] = drop, drop[-1]
        return GraspPlan(True, "", np.array(X_WG), width=width, opening=opening, segments=segments, q=q)
    raise best


def plan_grasp(
    scene: PlanningScene,
    X_WG: np.ndarray,
    width: float,
    *,
    q_start: np.ndarray | None = None,
    seed: int | Sequence[int] = 0,
    try_twin: bool = True,
) -> GraspPlan:
    """Check one grasp and plan its joint path.

    Parameters
    ----------
    scene : PlanningScene
    X_WG : ndarray, shape (4, 4)
        The grasp frame in the world.
    width : float
        Opening the grasp needs (m); wider than the gripper's maximum is infeasible.
    q_start : ndarray, shape (7,), optional
        Arm configuration the transit starts from (default: the home configuration).
    seed : int or sequence of int
        Seeds ``np.random.default_rng`` for the random IK seeds.
    try_twin : bool
        Also try X_WG * Rx(pi) (the same grasp for a parallel gripper) and keep the feasible one, or
        the one with the shorter transit if both are. The PR2's gripper model is symmetric under
        Rx(pi) and its wrist roll is continuous, so the twin only changes how far the wrist turns:
        it is tried when the grasp is feasible or failed on the transit only.

    Returns
    -------
    GraspPlan
        ``feasible`` with the joint path, or the reason of the attempt that got furthest.
    """
    start = time.perf_counter()
    X_WG = np.asarray(X_WG, float)
    if X_WG.shape != (4, 4) or not np.all(np.isfinite(X_WG)):
        raise ValueError(f"X_WG must be a finite (4, 4) pose, got shape {X_WG.shape}")
    q_start = pr2_model.HOME_Q_ARM if q_start is None else np.asarray(q_start, float)
    if width > pr2_model.MAX_OPENING:
        return GraspPlan(False, f"{REASON_TOO_WIDE} ({width:.3f} > {pr2_model.MAX_OPENING:.3f} m)",
                         X_WG, width=width, ik_s=time.perf_counter() - start)
    excess = scene.reach_excess(X_WG)
    if excess > 0:
        return GraspPlan(False, f"{REASON_OUT_OF_REACH}: the wrist would be {excess:.2f} m beyond the arm's "
                         f"{scene.arm_length:.2f} m", X_WG, width=width, ik_s=time.perf_counter() - start)
    rng = np.random.default_rng(seed)
    seeds = np.vstack([NOMINAL_SEEDS, scene.random_seeds(rng, scene.params.num_random_seeds)])
    plans, best = [], None
    for flipped, X in ((False, X_WG), (True, twin(X_WG))):
        if flipped and not try_twin:
            break
        try:
            plan = _plan_one(scene, X, width, q_start, seeds)
            plan.flipped = flipped
            plans.append(plan)
        except _Failure as failure:
            if best is None or failure.stage > best.stage:
                best = failure
            if failure.stage < _TRANSIT_STAGE:
                # The gripper model is symmetric under Rx(pi) and the wrist roll is continuous, so
                # the twin has the same arm configurations and collisions; only the transit (how far
                # the wrist turns) can differ.
                break
    if plans:
        # Both feasible: keep the one with the shorter transit (the wrist turns less).
        plan = min(plans, key=lambda p: _travel(p.segments["transit"]))
        plan.ik_s = time.perf_counter() - start
        return plan
    return GraspPlan(False, best.reason, X_WG, width=width, ik_s=time.perf_counter() - start)


def _travel(knots: np.ndarray) -> float:
    return float(np.sum(np.max(np.abs(np.diff(knots, axis=0)), axis=1)))


@dc.dataclass
class FilterResult:
    """The first feasible grasp of a ranked set.

    Attributes
    ----------
    plan : GraspPlan or None
        Plan of the first feasible grasp (None if none is feasible).
    index : int
        Its index in the input set (-1 if none).
    tried : int
        Grasps checked, the feasible one included.
    failures : list of (int, str)
        (index, reason) of every infeasible grasp checked.
    ik_s : float
    target : int
        The scene object the feasible grasp is for (-1 if none).
    """

    plan: GraspPlan | None
    index: int
    tried: int
    failures: list
    ik_s: float
    target: int = -1


def first_feasible(
    scene: PlanningScene,
    X_WG: np.ndarray,
    widths: np.ndarray,
    *,
    confidence: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
    seed: int = 0,
    max_tries: int | None = None,
    object_ids: np.ndarray | None = None,
) -> FilterResult:
    """Check grasps in decreasing confidence (input order if none) and stop at the first feasible one.

    Parameters
    ----------
    X_WG : ndarray, shape (N, 4, 4)
    widths : ndarray, shape (N,)
    confidence : ndarray, shape (N,), optional
        Ties keep the input order (stable sort).
    seed : int
        Grasp i uses the IK seed sequence (seed, i), so its plan does not depend on the others.
    max_tries : int, optional
        Stop after this many grasps.
    object_ids : ndarray, shape (N,), optional
        The scene object each grasp is for (its target; -1: the object nearest the grasp). Without it the
        scene's current target is used for every grasp.
    """
    start = time.perf_counter()
    X_WG = np.asarray(X_WG, float).reshape(-1, 4, 4)
    widths = np.broadcast_to(np.asarray(widths, float), (len(X_WG),))
    order = np.arange(len(X_WG))
    if confidence is not None:
        order = np.argsort(-np.asarray(confidence, float), kind="stable")
    failures = []
    for tried, i in enumerate(order[: max_tries or len(order)], start=1):
        if object_ids is not None and scene.n_objects:
            k = int(object_ids[i])
            scene.select_target(k if 0 <= k < scene.n_objects else scene.nearest_object(X_WG[i][:3, 3]))
        plan = plan_grasp(scene, X_WG[i], float(widths[i]), q_start=q_start, seed=(seed, int(i)))
        if plan.feasible:
            return FilterResult(plan, int(i), tried, failures, time.perf_counter() - start, scene.target)
        failures.append((int(i), plan.reason))
    return FilterResult(None, -1, len(failures), failures, time.perf_counter() - start)


def grasp_arrays(grasps) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(X (N,4,4), width (N,), confidence (N,) or None) from a GraspSet or an (X, width[, confidence]) tuple."""
    if hasattr(grasps, "X") and hasattr(grasps, "width"):
        return np.asarray(grasps.X), np.asarray(grasps.width), np.asarray(grasps.confidence)
    X, width, *rest = grasps
    return np.asarray(X, float).reshape(-1, 4, 4), np.asarray(width, float), (
        np.asarray(rest[0], float) if rest else None)


@dc.dataclass(frozen=True, eq=False)
class GraspChoice:
    """What the IK filter decided at one look.

    Attributes
    ----------
    grasps : GraspSet
        The ranked grasps it checked (``object_id``: the perceived object of each).
    result : FilterResult
        The first feasible grasp (``result.index`` into ``grasps``, ``result.target`` its object) or none.
    world : WorldModel
        The perceived world the plans were checked against.
    plan : object
        The planner's plan (a ``ScenePlan``: why objects without grasps have none), or None.
    scene_s : float
        Wall time to build the planning scene (s).
    """

    grasps: object
    result: FilterResult
    world: object
    plan: object = None
    scene_s: float = 0.0

    def object_reasons(self) -> list[str]:
        """Why each perceived object was not grasped at this look ("" for the one that is)."""
        n = len(self.world.objects) if self.world is not None else 0
        reasons = [""] * n
        planner_reasons = tuple(getattr(self.plan, "reasons", ()) or ())
        ids = np.asarray(getattr(self.grasps, "object_id", np.zeros(0, int)))
        for k in range(n):
            if k == self.result.target:
                continue
            mine = [r for i, r in self.result.failures if 0 <= i < len(ids) and ids[i] == k]
            if mine:
                reasons[k] = f"no feasible grasp ({len(mine)} checked: {_common(mine)})"
            elif not np.any(ids == k):
                reasons[k] = planner_reasons[k] if k < len(planner_reasons) and planner_reasons[k] else "no grasp proposed"
            else:
                reasons[k] = "not tried (a more confident grasp of another object was feasible)"
        return reasons


def _common(reasons: list[str]) -> str:
    """The most frequent failure reason (its first phrase), with how often it occurred."""
    heads = [r.split(":")[0] for r in reasons]
    best = max(set(heads), key=heads.count)
    return best if len(heads) == 1 else f"{heads.count(best)}x {best}"


class IkFeasibilityFilter(LeafSystem):
    """Ranked grasps in, the first one the PR2 can execute out, checked against the perceived world.

    .. pydrake_system::

        name: IkFeasibilityFilter
        input_ports:
        - grasps
        - world_model
        - arm_position
        - plan
        output_ports:
        - choice

    ``grasps``: a :class:`~drake_grasp.core.GraspSet` in the world frame (``object_id`` names each grasp's
    perceived object, its target in the planning scene). ``world_model``: a
    :class:`~drake_grasp.execution.world_model.WorldModel`, from which the planning scene is built
    (:meth:`PlanningScene.from_world_model`). ``arm_position`` (7,): where the transit starts. ``plan``
    (optional): the planner's plan, for the reasons of objects without grasps. ``choice``: a
    :class:`GraspChoice`, computed when evaluated (planning takes seconds of wall time), so the
    :class:`~drake_grasp.execution.executive.GraspExecutive` evaluates it only when it looks.

    Parameters
    ----------
    torso_height : the PR2's torso lift (m).
    params : IkParams
    seed : IK seeds (grasp i uses (seed, i)).
    max_tries : check at most this many grasps per look.
    """

    def __init__(self, torso_height: float, params: IkParams = IkParams(), *, seed: int = 0,
                 max_tries: int | None = 20):
        super().__init__()
        self._torso, self._params, self._seed, self._max_tries = float(torso_height), params, int(seed), max_tries
        self.grasps_input_port = self.DeclareAbstractInputPort("grasps", AbstractValue.Make(GraspSet.empty()))
        self.world_model_input_port = self.DeclareAbstractInputPort(
            "world_model", AbstractValue.Make(WorldModel(None, (), "not connected")))
        self.arm_position_input_port = self.DeclareVectorInputPort("arm_position", 7)
        self.plan_input_port = self.DeclareAbstractInputPort("plan", AbstractValue.Make(object()))
        self.choice_output_port = self.DeclareAbstractOutputPort(
            "choice", lambda: AbstractValue.Make(GraspChoice(None, FilterResult(None, -1, 0, [], 0.0), None)),
            self._calc_choice, prerequisites_of_calc={self.all_input_ports_ticket()},
        )

    def _calc_choice(self, context, output):
        grasps = self.grasps_input_port.Eval(context)
        world = self.world_model_input_port.Eval(context)
        plan = self.plan_input_port.Eval(context) if self.plan_input_port.HasValue(context) else None
        output.set_value(choose_grasp(grasps, world, self.arm_position_input_port.Eval(context), self._torso,
                                      self._params, seed=self._seed, max_tries=self._max_tries, plan=plan))


def _nearest_perceived(world, p_W: np.ndarray) -> int:
    d = [float(np.min(np.linalg.norm(o.points - p_W, axis=1))) if len(o.points) else np.inf for o in world.objects]
    return int(np.argmin(d))


def choose_grasp(grasps, world, q_start: np.ndarray, torso_height: float, params: IkParams = IkParams(), *,
                 seed: int = 0, max_tries: int | None = 20, plan=None) -> GraspChoice:
    """The first feasible grasp of a ranked set in the planning scene of a perceived world."""
    X, width, confidence = grasp_arrays(grasps)
    if len(X) == 0 or world is None or not world.objects:
        return GraspChoice(grasps, FilterResult(None, -1, 0, [], 0.0), world, plan)
    object_ids = np.asarray(getattr(grasps, "object_id", np.full(len(X), -1))).copy()
    unknown = object_ids < 0
    if np.any(unknown):  # grasps for no particular object: the perceived object each one is nearest
        object_ids[unknown] = [_nearest_perceived(world, X[i][:3, 3]) for i in np.flatnonzero(unknown)]
        if hasattr(grasps, "with_object_id"):
            grasps = grasps.with_object_id(object_ids)
    start = time.perf_counter()
    scene = PlanningScene.from_world_model(world, torso_height, params)
    scene_s = time.perf_counter() - start
    result = first_feasible(scene, X, width, confidence=confidence, q_start=np.asarray(q_start, float), seed=seed,
                            max_tries=max_tries, object_ids=object_ids)
    return GraspChoice(grasps, result, world, plan, scene_s)
