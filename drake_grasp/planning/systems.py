"""The planners as Drake systems: thin adapters over the planning functions, one object per cluster.

In the station (:mod:`drake_grasp.station`) they are wired as the paper's data flow::

    segmenter.segmentation ──> ClusterGraspPlanner ──plan──┐
    recognizer.detections ──> DatabaseGraspPlanner ──representations──> CollaborativeGraspPlanner
                                                   └──representations──> NaiveGraspPlanner

Every planner has a ``grasps`` output (a :class:`~drake_grasp.core.GraspSet` over all perceived objects,
ranked by confidence, each grasp's ``object_id`` the index of its cluster) and a ``plan`` output (a
:class:`ScenePlan`: the same grasps, why each object has none, the planner's own per-object results).
The combiner reads the other planners' ports: the cluster planner's proposals and the detections'
representations (proposals and evaluators) are computed once.
"""

from __future__ import annotations

import dataclasses as dc
import time
from typing import Sequence

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from drake_grasp.core import GraspSet, merge_near_duplicates
from drake_grasp.curves import ScoreCalibration, load_cluster_calibration
from drake_grasp.perception.segmentation import SegmentationResult
from drake_grasp.planning import database as database_planner
from drake_grasp.planning.cluster import REASON_NO_CLUSTER, ClusterPlannerParams, plan_cluster_grasps
from drake_grasp.planning.collaborative import NAIVE_THRESHOLD, combine_plans

#: The planner kinds a station can use. "collaborative+primitives" adds the primitive-shape
#: representation (:mod:`drake_grasp.planning.primitive`) to the collaborative planner's.
PLANNERS = ("collaborative", "naive", "cluster", "database", "collaborative+primitives", "collaborative+view")
#: Planners that combine representations with the collaborative combiner ("collaborative+view" is the
#: collaborative planner in a station that takes a second view when nothing is trusted).
COLLABORATIVE_PLANNERS = ("collaborative", "collaborative+primitives", "collaborative+view")


@dc.dataclass(frozen=True, eq=False)
class ScenePlan:
    """What one planner proposes for every perceived object of a scene.

    Attributes
    ----------
    planner : "cluster", "database", "naive", "collaborative" or "given".
    grasps : every object's grasps, ranked by confidence (stable), ``object_id`` = cluster index.
    reasons : per object, why it has no grasp ("" when it has some).
    per_object : per object, the planner's own result (a ClusterPlan, a CollaborativePlan, a tuple of
        DetectionRepresentation, ...).
    reason : why there is no grasp at all ("" when there is one).
    plan_s : wall time of the planning (s).
    """

    planner: str
    grasps: GraspSet
    reasons: tuple[str, ...] = ()
    per_object: tuple = ()
    reason: str = ""
    plan_s: float = 0.0

    @staticmethod
    def empty(planner: str, reason: str) -> "ScenePlan":
        return ScenePlan(planner, GraspSet.empty(), (), (), reason)

    @property
    def n_objects(self) -> int:
        return len(self.reasons)


def pool_objects(planner: str, per_object_grasps: Sequence[GraspSet], reasons: Sequence[str], per_object: Sequence,
                 plan_s: float = 0.0) -> ScenePlan:
    """A :class:`ScenePlan` from each object's grasps: tagged with the object index, pooled and ranked."""
    tagged = [g.with_object_id(i) for i, g in enumerate(per_object_grasps)]
    grasps = GraspSet.concatenate(tagged).sorted() if tagged else GraspSet.empty()
    reasons = tuple(r if not len(g) else "" for g, r in zip(per_object_grasps, reasons))
    reason = "" if len(grasps) else ("; ".join(f"object {i}: {r}" for i, r in enumerate(reasons)) or "no object")
    return ScenePlan(planner, grasps, reasons, tuple(per_object), reason, plan_s)


def _no_objects(segmentation: SegmentationResult) -> str:
    return f"{REASON_NO_CLUSTER}: {segmentation.reason or 'nothing segmented'}"


class _PlannerSystem(LeafSystem):
    """Declares the ``grasps`` and ``plan`` outputs over one cached :class:`ScenePlan`."""

    def _declare_outputs(self, name: str, input_ports) -> None:
        self._name = name
        empty = ScenePlan.empty(name, "not evaluated")
        self._plan_cache = self.DeclareCacheEntry(
            "plan_cache", ValueProducer(allocate=lambda: AbstractValue.Make(empty), calc=self._calc_plan_cache),
            prerequisites_of_calc={self.input_port_ticket(p.get_index()) for p in input_ports})
        self.grasps_output_port = self.DeclareAbstractOutputPort(
            "grasps", lambda: AbstractValue.Make(GraspSet.empty()),
            lambda context, output: output.set_value(self._plan_cache.Eval(context).grasps),
            prerequisites_of_calc={self._plan_cache.ticket()})
        self.plan_output_port = self.DeclareAbstractOutputPort(
            "plan", lambda: AbstractValue.Make(empty),
            lambda context, output: output.set_value(self._plan_cache.Eval(context)),
            prerequisites_of_calc={self._plan_cache.ticket()})

    def _calc_plan_cache(self, context, value):
        start = time.perf_counter()
        plan = self._plan(context)
        value.set_value(dc.replace(plan, plan_s=time.perf_counter() - start))


def _segmentation_port(system: LeafSystem):
    return system.DeclareAbstractInputPort("segmentation", AbstractValue.Make(SegmentationResult(None, [], "not connected")))


def _detections_port(system: LeafSystem):
    from drake_grasp.recognition.recognizer import SceneDetections

    return system.DeclareAbstractInputPort("detections", AbstractValue.Make(SceneDetections((), "not connected")))


def _representations_port(system: LeafSystem):
    return system.DeclareAbstractInputPort("representations", AbstractValue.Make(()))


class ClusterGraspPlanner(_PlannerSystem):
    """The cluster representation's planner (paper Sec. IV-D) on every segmented cluster.

    .. pydrake_system::

        name: ClusterGraspPlanner
        input_ports:
        - segmentation
        output_ports:
        - grasps
        - plan

    ``segmentation``: a :class:`~drake_grasp.perception.segmentation.SegmentationResult`. ``plan``: a
    :class:`ScenePlan` whose ``per_object`` are the :class:`~drake_grasp.planning.cluster.ClusterPlan` of
    each cluster (proposals, raw scores, rejections, reason).
    """

    def __init__(self, params: ClusterPlannerParams = ClusterPlannerParams(),
                 calibration: ScoreCalibration | None = None):
        super().__init__()
        self._params = params
        self._calibration = calibration if calibration is not None else load_cluster_calibration()
        self.segmentation_input_port = _segmentation_port(self)
        self._declare_outputs("cluster", [self.segmentation_input_port])

    def _plan(self, context) -> ScenePlan:
        seg = self.segmentation_input_port.Eval(context)
        if not seg.clusters or seg.table is None:
            return ScenePlan.empty("cluster", _no_objects(seg))
        plans = [plan_cluster_grasps(c, seg.table, self._params, self._calibration) for c in seg.clusters]
        return pool_objects("cluster", [p.grasps for p in plans], [p.reason for p in plans], plans)


class DatabaseGraspPlanner(_PlannerSystem):
    """The detections as representations, and the database planner (the top detection's grasps).

    .. pydrake_system::

        name: DatabaseGraspPlanner
        input_ports:
        - detections
        output_ports:
        - grasps
        - plan
        - representations

    ``detections``: a :class:`~drake_grasp.recognition.recognizer.SceneDetections` (one recognition result per
    cluster). ``representations``: per cluster, a tuple of
    :class:`~drake_grasp.planning.database.DetectionRepresentation` (the model's precomputed grasps at the
    fitted pose, its regression evaluator and the detection probability) of the best ``top`` detections,
    for the combiner. ``grasps``: per cluster the *top* detection's grasps with their stored Eq. 4
    confidences, near-duplicates merged (the database-only planner).
    """

    def __init__(self, *, top: int | None = None, explicit: bool = False, max_grasps: int = 100):
        super().__init__()
        self._top, self._explicit, self._max_grasps = top, bool(explicit), int(max_grasps)
        self.detections_input_port = _detections_port(self)
        self._reps_cache = self.DeclareCacheEntry(
            "representations_cache", ValueProducer(allocate=lambda: AbstractValue.Make(()), calc=self._calc_reps),
            prerequisites_of_calc={self.input_port_ticket(self.detections_input_port.get_index())})
        self._declare_outputs("database", [self.detections_input_port])
        self.representations_output_port = self.DeclareAbstractOutputPort(
            "representations", lambda: AbstractValue.Make(()),
            lambda context, output: output.set_value(self._reps_cache.Eval(context)),
            prerequisites_of_calc={self._reps_cache.ticket()})

    def _calc_reps(self, context, value):
        if not self.detections_input_port.HasValue(context):  # unconnected: nothing detected
            value.set_value(())
            return
        scene = self.detections_input_port.Eval(context)
        value.set_value(tuple(tuple(database_planner.representations(result, explicit=self._explicit, top=self._top))
                              for result in scene.results))

    def _plan(self, context) -> ScenePlan:
        if not self.detections_input_port.HasValue(context):
            return ScenePlan.empty("database", "no detections (the input is not connected)")
        scene = self.detections_input_port.Eval(context)
        reps = self._reps_cache.Eval(context)
        if not reps:
            return ScenePlan.empty("database", scene.reason or "no object")
        grasps, reasons = [], []
        for result, object_reps in zip(scene.results, reps):
            grasps.append(_top_detection_grasps(object_reps, self._max_grasps))
            reasons.append(_detection_reason(result, object_reps))
        return pool_objects("database", grasps, reasons, reps)


def _top_detection_grasps(object_reps, max_grasps: int) -> GraspSet:
    """The top detection's proposals, ranked, near-duplicates merged (as the combiner does)."""
    if not object_reps:
        return GraspSet.empty()
    proposals = object_reps[0].proposals
    return proposals[merge_near_duplicates(proposals, max_grasps=max_grasps)]


def _detection_reason(result, object_reps) -> str:
    if not object_reps:
        return f"no detection ({result.reason})" if result.reason else "no detection with database grasps"
    return f"the top detection ({object_reps[0].model}) has no grasps"


class NaiveGraspPlanner(_PlannerSystem):
    """The paper's naive baseline (Sec. V-A): trust the top detection and return its precomputed grasps whose
    success probability from the quality of the grasp itself exceeds ``threshold``.

    .. pydrake_system::

        name: NaiveGraspPlanner
        input_ports:
        - representations
        output_ports:
        - grasps
        - plan

    ``representations``: the :class:`DatabaseGraspPlanner`'s output of that name. The probability of a
    grasp is the Fig. 5 curve (``calibration``, default the committed
    :func:`~drake_grasp.curves.load_grasp_calibration`, read at each plan) at its nominal quality, no
    perturbations (:meth:`~drake_grasp.planning.database.DetectionRepresentation.naive_grasps`); it is the
    grasp's confidence, and the grasps are ranked by it. Unlike the database planner's stored Eq. 4
    confidences, nothing accounts for execution errors.
    """

    def __init__(self, threshold: float = NAIVE_THRESHOLD, calibration=None):
        super().__init__()
        self._threshold = float(threshold)
        self._calibration = calibration
        self.representations_input_port = _representations_port(self)
        self._declare_outputs("naive", [self.representations_input_port])

    def _plan(self, context) -> ScenePlan:
        reps = self.representations_input_port.Eval(context) if self.representations_input_port.HasValue(context) \
            else ()
        if not reps:
            return ScenePlan.empty("naive", "no object")
        grasps, reasons = [], []
        for object_reps in reps:
            if not object_reps:
                grasps.append(GraspSet.empty())
                reasons.append("no detection with database grasps")
                continue
            top = object_reps[0]
            grasps.append(top.naive_grasps(self._threshold, self._calibration))
            reasons.append(f"no grasp of {top.model} above {self._threshold} (success probability of its quality)")
        return pool_objects("naive", grasps, reasons, reps)


class CollaborativeGraspPlanner(_PlannerSystem):
    """The collaborative combiner (paper Sec. II, Eq. 1, 5, 6): grasps the cluster and the detections agree on.

    .. pydrake_system::

        name: CollaborativeGraspPlanner
        input_ports:
        - segmentation
        - cluster_plan
        - representations
        - primitives
        output_ports:
        - grasps
        - plan

    ``cluster_plan``: the :class:`ClusterGraspPlanner`'s ``plan``; ``representations``: the
    :class:`DatabaseGraspPlanner`'s output of that name (unconnected: the cluster alone); ``primitives``:
    the :class:`PrimitiveFitter`'s representations, combined as more detections (unconnected: none). ``plan``'s
    ``per_object`` are :class:`~drake_grasp.planning.collaborative.CollaborativePlan` (weights and each
    representation's confidence of every returned grasp). Keyword options go to
    :func:`~drake_grasp.planning.collaborative.combine_plans`.
    """

    def __init__(self, *, cluster_params: ClusterPlannerParams = ClusterPlannerParams(),
                 cluster_calibration: ScoreCalibration | None = None, **combine_options):
        super().__init__()
        self._options = dict(combine_options, cluster_params=cluster_params,
                             cluster_calibration=cluster_calibration if cluster_calibration is not None
                             else load_cluster_calibration())
        self.segmentation_input_port = _segmentation_port(self)
        self.cluster_plan_input_port = self.DeclareAbstractInputPort(
            "cluster_plan", AbstractValue.Make(ScenePlan.empty("cluster", "not connected")))
        self.representations_input_port = _representations_port(self)
        self.primitives_input_port = self.DeclareAbstractInputPort("primitives", AbstractValue.Make(()))
        self._declare_outputs("collaborative", [self.segmentation_input_port, self.cluster_plan_input_port,
                                                self.representations_input_port, self.primitives_input_port])

    def _plan(self, context) -> ScenePlan:
        seg = self.segmentation_input_port.Eval(context)
        cluster_plan = self.cluster_plan_input_port.Eval(context)
        if not seg.clusters or seg.table is None:
            return ScenePlan.empty("collaborative", _no_objects(seg))
        if len(cluster_plan.per_object) != len(seg.clusters):
            raise ValueError(f"cluster_plan has {len(cluster_plan.per_object)} objects, the segmentation "
                             f"{len(seg.clusters)}: connect the ClusterGraspPlanner of the same segmentation")
        reps = (self.representations_input_port.Eval(context) if self.representations_input_port.HasValue(context)
                else ())
        primitives = (self.primitives_input_port.Eval(context) if self.primitives_input_port.HasValue(context)
                      else ())
        plans = []
        for i, cluster in enumerate(seg.clusters):
            object_reps = tuple(reps[i] if i < len(reps) else ()) + tuple(primitives[i] if i < len(primitives) else ())
            plans.append(combine_plans(cluster, seg.table, cluster_plan.per_object[i], object_reps, **self._options))
        return pool_objects("collaborative", [p.grasps for p in plans], [p.reason for p in plans], plans)


class PrimitiveFitter(LeafSystem):
    """Primitive shapes fitted to every cluster, as representations for the combiner (beside the recognizer).

    .. pydrake_system::

        name: PrimitiveFitter
        input_ports:
        - segmentation
        output_ports:
        - representations

    ``representations``: per cluster, a tuple of
    :class:`~drake_grasp.planning.primitive.PrimitiveRepresentation` (a cylinder, box or sphere fitted on
    the table plane, its analytic grasps scored on the shape, a regression evaluator over them and its
    calibrated P(adequate | residual)), most probably adequate first.
    """

    def __init__(self, calibration: ScoreCalibration | None = None, seed: int = 0):
        super().__init__()
        from drake_grasp.curves import load_primitive_calibration

        self._calibration = calibration if calibration is not None else load_primitive_calibration()
        self._seed = int(seed)
        self.segmentation_input_port = _segmentation_port(self)
        self.representations_output_port = self.DeclareAbstractOutputPort(
            "representations", lambda: AbstractValue.Make(()), self._calc_representations,
            prerequisites_of_calc={self.input_port_ticket(self.segmentation_input_port.get_index())})

    def _calc_representations(self, context, output):
        from drake_grasp.planning.primitive import primitive_representations

        seg = self.segmentation_input_port.Eval(context)
        output.set_value(tuple(tuple(primitive_representations(c, seg.table, calibration=self._calibration,
                                                                seed=self._seed)) for c in seg.clusters))


class GivenGrasps(LeafSystem):
    """Fixed grasps (a user's file, a calibration's sample) in place of a planner.

    .. pydrake_system::

        name: GivenGrasps
        output_ports:
        - grasps
        - plan

    Grasps whose ``object_id`` is -1 are for whichever perceived object the IK filter finds nearest.
    """

    def __init__(self, grasps: GraspSet):
        super().__init__()
        grasps = grasps.sorted()
        plan = ScenePlan("given", grasps, (), (), "" if len(grasps) else "no grasp given")
        self.grasps_output_port = self.DeclareAbstractOutputPort(
            "grasps", lambda: AbstractValue.Make(grasps), lambda context, output: output.set_value(grasps))
        self.plan_output_port = self.DeclareAbstractOutputPort(
            "plan", lambda: AbstractValue.Make(plan), lambda context, output: output.set_value(plan))

