"""The collaborative grasp planner and the paper's naive baseline, as plain functions (paper Sec. II, V).

:func:`plan_collaborative` treats the segmented cluster and each detection of the recognizer as one
representation of the object. Every representation proposes grasps (the cluster planner's, each
detected model's precomputed grasps at its fitted pose) and evaluates every pooled proposal
(:func:`drake_grasp.planning.cluster.cluster_evaluator`, and regression over the model's grasps,
:class:`drake_grasp.planning.database.ModelEvaluator`). The representation weights follow from the
detection probabilities (Eq. 5, 6), and the consensus is their weighted sum (Eq. 1). The combiner's
post-processing (:func:`drake_grasp.core.combine`) drops grasps below 0.3, merges near-duplicates and
keeps the best 100.

:func:`plan_naive` is the baseline of Sec. V-A: trust the top detection, return that model's
precomputed grasps whose success probability exceeds 0.9, with that probability as their confidence.

Both take the detections as :class:`drake_grasp.recognition.recognizer.Detection` objects (or a
``RecognitionResult``), so the same functions serve the database and the novel-object condition
(recognition with the true model excluded) and the oracle (:func:`drake_grasp.planning.database.oracle_detection`).
"""

from __future__ import annotations

import dataclasses as dc
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from drake_grasp.planning import database as database_planner
from drake_grasp.planning.cluster import ClusterPlan, ClusterPlannerParams, cluster_evaluator, plan_cluster_grasps
from drake_grasp.curves import ScoreCalibration, load_cluster_calibration as load_calibration
from drake_grasp.core import GraspSet, combine, naive_select, representation_weights
from drake_grasp.perception.segmentation import Cluster, SegmentationResult, TablePlane

#: The paper's naive planner keeps the top model's grasps above this success probability.
NAIVE_THRESHOLD = 0.9


@dc.dataclass(frozen=True, eq=False)
class CollaborativePlan:
    """Output of :func:`plan_collaborative`.

    Attributes
    ----------
    grasps : GraspSet
        Ranked by the consensus confidence C(s|g, o) (Eq. 1); ``source`` names the representation that
        proposed each grasp ("cluster" or a model name). Empty when no grasp reaches the threshold.
    representations : tuple of str
        "cluster", then the model of each detection used, in the order of the columns below.
    weights : ndarray (R,)
        C(r|o) of each representation (Eq. 5, 6); they sum to 1.
    components : ndarray (N, R)
        C(s|g, r) of each returned grasp under each representation (NaN where a representation's
        weight was too small to evaluate it).
    cluster_plan : ClusterPlan
        The cluster planner's own result (its proposals, rejections, reason).
    n_proposals : int
        Proposals pooled before thresholding and merging.
    reason : str
        Why there is no grasp ("" when there is one).
    plan_s : float
        Wall time (s).
    """

    grasps: GraspSet
    representations: tuple[str, ...]
    weights: np.ndarray
    components: np.ndarray
    cluster_plan: ClusterPlan
    n_proposals: int
    reason: str = ""
    plan_s: float = 0.0

    @staticmethod
    def empty(reason: str) -> "CollaborativePlan":
        return CollaborativePlan(GraspSet.empty(), (), np.zeros(0), np.zeros((0, 0)), ClusterPlan.empty(reason), 0,
                                 reason)


def plan_collaborative(cluster: Cluster, table: TablePlane, detections=(), *, top_detections: int | None = None,
                       explicit: bool = False, cluster_params: ClusterPlannerParams = ClusterPlannerParams(),
                       cluster_calibration: ScoreCalibration | None = None, **combine_options) -> CollaborativePlan:
    """Grasps that the cluster and the detections agree on (Eq. 1, 5, 6).

    Parameters
    ----------
    cluster, table : the segmented object and the table plane.
    detections : the recognizer's detections (best first), or none.
    top_detections : use at most this many detections (default: all given).
    explicit : evaluate on the detected models with the explicit quality metric instead of regression
        (slow; the ground-truth path).
    cluster_params, cluster_calibration : for the cluster planner and its evaluator.
    combine_options : passed to :func:`drake_grasp.core.combine` (``min_confidence``, ``max_grasps``, ...).

    Returns
    -------
    CollaborativePlan
    """
    start = time.perf_counter()
    plan = plan_cluster_grasps(cluster, table, params=cluster_params, calibration=cluster_calibration)
    reps = database_planner.representations(detections, explicit=explicit, top=top_detections)
    w_cluster, w_detect = representation_weights([r.probability for r in reps])
    proposals = [plan.grasps] + [r.proposals for r in reps]
    evaluators = [cluster_evaluator(cluster, table, params=cluster_params, calibration=cluster_calibration)]
    evaluators += [r.evaluator for r in reps]
    result = combine(proposals, evaluators, [w_cluster, *w_detect], return_components=True, **combine_options)
    n_proposals = int(sum(len(p) for p, used in zip(proposals, result.evaluated) if used))
    reason = ""
    if not len(result.grasps):
        reason = ("no proposals: " + (plan.reason or "the cluster planner found none") if n_proposals == 0
                  else f"none of {n_proposals} proposals reached the confidence threshold")
    return CollaborativePlan(result.grasps, ("cluster", *(r.model for r in reps)), np.asarray(result.weights),
                             result.components, plan, n_proposals, reason, time.perf_counter() - start)


def plan_naive(detections, threshold: float = NAIVE_THRESHOLD) -> GraspSet:
    """The naive planner: the top detection's precomputed grasps (world frame) with success probability
    above ``threshold``, sorted, each with that probability as its confidence. Empty without a detection
    (or when its model has no database entry)."""
    reps = database_planner.representations(detections, top=1)
    if not reps:
        return GraspSet.empty()
    return naive_select(reps[0].proposals, threshold)


def plan_segmentation_collaborative(segmentation: SegmentationResult, detections=(), *, cluster_index: int = 0,
                                    **options) -> CollaborativePlan:
    """:func:`plan_collaborative` on one cluster of a segmentation (default 0, the largest, the one the
    :class:`~drake_grasp.recognition.recognizer.ObjectRecognizer` recognises); an empty plan with the reason when
    there is no such cluster."""
    if not segmentation.clusters or segmentation.table is None:
        return CollaborativePlan.empty(f"no cluster ({segmentation.reason or 'no table'})")
    if not 0 <= cluster_index < len(segmentation.clusters):
        return CollaborativePlan.empty(f"cluster {cluster_index} requested, segmentation has "
                                       f"{len(segmentation.clusters)}")
    return plan_collaborative(segmentation.clusters[cluster_index], segmentation.table, detections, **options)


class CollaborativeGraspPlanner(LeafSystem):
    """The collaborative combiner of DESIGN.md 2: grasps the cluster and the detections agree on.

    .. pydrake_system::

        name: CollaborativeGraspPlanner
        input_ports:
        - segmentation
        - detections
        output_ports:
        - grasps
        - plan

    ``segmentation`` is a :class:`~drake_grasp.perception.segmentation.SegmentationResult`, ``detections`` the
    :class:`~drake_grasp.recognition.recognizer.RecognitionResult` of the same cluster (``cluster_index``); an
    unconnected ``detections`` port means no detection (the cluster alone). ``grasps`` is the ranked
    :class:`~drake_grasp.core.GraspSet`, ``plan`` the :class:`CollaborativePlan` with the weights and
    per-representation confidences. Keyword options go to :func:`plan_collaborative`.
    """

    def __init__(self, *, cluster_index: int = 0, cluster_calibration: ScoreCalibration | None = None, **options):
        super().__init__()
        from drake_grasp.recognition.recognizer import RecognitionResult

        self._cluster_index = int(cluster_index)
        self._options = dict(options, cluster_calibration=cluster_calibration if cluster_calibration is not None
                             else load_calibration())
        self.segmentation_input_port = self.DeclareAbstractInputPort(
            "segmentation", AbstractValue.Make(SegmentationResult(None, [], "not connected")))
        self.detections_input_port = self.DeclareAbstractInputPort(
            "detections", AbstractValue.Make(RecognitionResult((), -1, "not connected")))
        empty = CollaborativePlan.empty("not evaluated")
        self._plan_cache = self.DeclareCacheEntry(
            "plan_cache", ValueProducer(allocate=lambda: AbstractValue.Make(empty), calc=self._calc_plan_cache),
            prerequisites_of_calc={self.input_port_ticket(self.segmentation_input_port.get_index()),
                                   self.input_port_ticket(self.detections_input_port.get_index())})
        self.grasps_output_port = self.DeclareAbstractOutputPort(
            "grasps", lambda: AbstractValue.Make(GraspSet.empty()), self._calc_grasps,
            prerequisites_of_calc={self._plan_cache.ticket()})
        self.plan_output_port = self.DeclareAbstractOutputPort(
            "plan", lambda: AbstractValue.Make(empty), self._calc_plan, prerequisites_of_calc={self._plan_cache.ticket()})

    def _calc_plan_cache(self, context, value):
        segmentation = self.segmentation_input_port.Eval(context)
        detections = (self.detections_input_port.Eval(context) if self.detections_input_port.HasValue(context)
                      else ())
        value.set_value(plan_segmentation_collaborative(segmentation, detections, cluster_index=self._cluster_index,
                                                        **self._options))

    def _calc_grasps(self, context, output):
        output.set_value(self._plan_cache.Eval(context).grasps)

    def _calc_plan(self, context, output):
        output.set_value(self._plan_cache.Eval(context))


# ---------------------------------------------------------------------------------------------------
# Scenario pipeline (the command line's `plan|run --planner collaborative`)

#: Detection conditions: the recognizer with the whole database, the recognizer with the object's own
#: model left out (the paper's novel-object condition), or the true model at its true pose.
CONDITIONS = ("database", "novel", "oracle")


PLANNERS = ("collaborative", "naive")


def _detection_rows(detections) -> list[dict]:
    return [{"model": d.model, "probability": round(float(d.probability), 4), "score_mm": round(1000 * float(d.score), 3)}
            for d in detections]


def plan_scenario(scenario, *, condition: str = "database", planner: str = "collaborative", seed: int = 0,
                  top_detections: int | None = None, max_grasps: int = 30,
                  cluster_calibration: ScoreCalibration | None = None) -> tuple[dict, GraspSet]:
    """Render the scenario's head-camera cloud, segment it, detect the first object and plan on its
    cluster (the one nearest its placement): collaboratively, or with the naive planner (the top
    detection's grasps above 0.9).

    Returns
    -------
    (report, grasps): a JSON-ready report (``planner``, ``condition``, ``object``, ``detections``,
    ``representations``, ``weights``, ``n_grasps``, ``grasps`` (the first ``max_grasps`` rows),
    ``reason``, ``timings``) and the ranked world-frame GraspSet.
    """
    from drake_grasp.planning.cluster import nearest_cluster
    from drake_grasp.recognition.recognizer import recognize_cluster
    from drake_grasp.reports import grasp_set_rows
    from drake_grasp.perception.scene import build_scene, observe

    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    if planner not in PLANNERS:
        raise ValueError(f"planner must be one of {PLANNERS}, got {planner!r}")
    if not scenario.objects:
        raise ValueError("the scenario has no objects")
    scenario = dc.replace(scenario, seed=int(seed))
    placement = scenario.objects[0]
    if condition == "oracle" and not placement.model:
        raise ValueError("the oracle condition needs a database model, not a user mesh")
    obs, _ = observe(build_scene(scenario))
    seg = obs.segmentation
    timings = {"render_s": round(obs.render_s, 4), "segment_s": round(obs.segment_s, 4)}
    target = nearest_cluster(seg, (placement.x, placement.y))
    name = placement.model or placement.mesh
    report = {"planner": planner, "condition": condition, "object": name, "target_cluster": target,
              "detections": [], "representations": [], "weights": [], "n_grasps": 0, "grasps": [],
              "reason": "", "timings": timings}
    if target is None:
        report["reason"] = f"no cluster ({seg.reason or 'nothing segmented'})"
        return report, GraspSet.empty()
    cluster = seg.clusters[target]
    t0 = time.perf_counter()
    if condition == "oracle":
        detections = [database_planner.oracle_detection(placement.model, obs.true_poses[0].GetAsMatrix4())]
    else:
        exclude = (placement.model,) if condition == "novel" and placement.model else ()
        try:
            detections = recognize_cluster(cluster, seg.table, exclude=exclude)
        except ValueError as exc:  # a cluster the recognizer rejects: the cluster representation alone
            detections, report["recognition_reason"] = [], str(exc)
    timings["recognize_s"] = round(time.perf_counter() - t0, 4)
    report["detections"] = _detection_rows(detections)
    t0 = time.perf_counter()
    if planner == "naive":
        grasps = plan_naive(detections)
        top = [d.model for d in detections[:1]]
        reason = "" if len(grasps) else (f"no grasp of {top[0]} above {NAIVE_THRESHOLD}" if top else "no detection")
        report.update(representations=top, weights=[1.0] * len(top))
    else:
        plan = plan_collaborative(cluster, seg.table, detections, top_detections=top_detections,
                                  cluster_calibration=cluster_calibration)
        grasps, reason = plan.grasps, plan.reason
        report.update(representations=list(plan.representations), weights=[round(float(w), 4) for w in plan.weights])
    timings["plan_s"] = round(time.perf_counter() - t0, 4)
    report.update(n_grasps=int(len(grasps)), grasps=grasp_set_rows(grasps, max_grasps), reason=reason)
    return report, grasps


def run_scenario(scenario, *, condition: str = "database", planner: str = "collaborative", seed: int = 0,
                 max_tries: int = 20, meshcat=None) -> dict:
    """:func:`plan_scenario`, then the PR2 tries the ranked grasps (IK filter, hydroelastic physics).

    Returns the execution report (``success``, ``reason``, ``tried``, ``executed_index``, ...) with
    ``planner`` (the planning report) and ``executed_grasp`` (its row, or None).
    """
    from drake_grasp.execution.run import execute_grasps, nothing_to_try

    plan, grasps = plan_scenario(scenario, condition=condition, planner=planner, seed=seed, max_grasps=max_tries)
    grasps = grasps[:max_tries]
    if meshcat is not None and len(grasps):
        from drake_grasp.grasp_drawing import draw_grasps

        draw_grasps(meshcat, grasps)
    if len(grasps) == 0:
        report = nothing_to_try(plan["object"], f"no grasp: {plan['reason']}")
    else:
        report = execute_grasps(dc.replace(scenario, seed=int(seed)), grasps.X, grasps.width,
                                confidence=grasps.confidence, seed=seed, meshcat=meshcat)
    i = report["executed_index"]
    report["executed_grasp"] = plan["grasps"][i] if i >= 0 else None
    report["planner"] = plan
    return report


# ---------------------------------------------------------------------------------------------------
# Collaborative versus naive on the test set (the protocol of the paper's Table I)


def compare_job(job, *, conditions=("database", "novel"), planners=PLANNERS, max_tries: int = 20) -> dict:
    """Every (condition, planner) pipeline on one scene (a :class:`~drake_grasp.calibration.cluster.SceneJob`)."""
    results = {}
    for condition in conditions:
        for planner in planners:
            t0 = time.perf_counter()
            r = run_scenario(job.scenario(), condition=condition, planner=planner, seed=job.seed, max_tries=max_tries)
            results[f"{condition}/{planner}"] = {
                "success": bool(r["success"]), "reason": r["reason"], "tried": r.get("tried", 0),
                "n_grasps": r["planner"]["n_grasps"], "top_detection": (r["planner"]["detections"] or [{}])[0].get("model"),
                "executed_confidence": (r["executed_grasp"] or {}).get("confidence"),
                "wall_s": round(time.perf_counter() - t0, 2)}
    return {"key": job.key, "object": job.name, "results": results}


def compare_planners(names=None, seed: int = 0, *, workers: int = 1, scheduler: str | None = None,
                     work_dir=None, progress: bool = True) -> dict:
    """Collaborative and naive planners, database and novel-object conditions, on the test objects at one
    random pose each, executed by the PR2 (the paper's Table I protocol, in simulation).

    Returns
    -------
    dict: ``summary`` {"condition/planner": grasped count, ..., objects} and ``rows`` (per object).
    """
    from pathlib import Path

    from drake_grasp import paths

    from drake_grasp.objects import models as object_models
    from drake_grasp.calibration.cluster import execution_key, make_jobs, planner_key, run_jobs

    names = list(names) if names is not None else object_models.test_set()
    work = Path(work_dir) if work_dir is not None else paths.cache_dir() / "planner_comparison"
    rows = run_jobs(make_jobs(names, 1, seed), work / f"compare-seed{seed}-{planner_key()}-x{execution_key()}.jsonl",
                    compare_job, workers=workers, scheduler=scheduler, progress=progress, desc="planner comparison")
    summary = {"objects": len(rows)}
    for key in (rows[0]["results"] if rows else {}):
        summary[key] = sum(r["results"][key]["success"] for r in rows)
    return {"summary": summary, "rows": rows}
