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
(recognition with the true model excluded) and the oracle (:mod:`drake_grasp.recognition.oracle`).
:func:`combine_plans` is the combiner on what the planners already produced; the station's
:class:`~drake_grasp.planning.systems.CollaborativeGraspPlanner` calls it on its input ports.
"""

from __future__ import annotations

import dataclasses as dc
import inspect
import time

import numpy as np

from drake_grasp.planning import database as database_planner
from drake_grasp.planning.cluster import ClusterPlan, ClusterPlannerParams, cluster_evaluator, plan_cluster_grasps
from drake_grasp.curves import ScoreCalibration, load_cluster_calibration as load_calibration
from drake_grasp.core import GraspSet, combine, representation_weights
from drake_grasp.perception.segmentation import Cluster, TablePlane

_COMBINE_MIN_WEIGHT = inspect.signature(combine).parameters["min_weight"].default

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
    best_own : tuple of (GraspSet, evaluator)
        Per representation (in the order of ``representations``), its own best proposal (one grasp, or
        none) and its evaluator: what :func:`drake_grasp.planning.diagnosis.diagnose` cross-examines when
        nothing is trusted. References only; nothing is evaluated for it while planning.
    """

    grasps: GraspSet
    representations: tuple[str, ...]
    weights: np.ndarray
    components: np.ndarray
    cluster_plan: ClusterPlan
    n_proposals: int
    reason: str = ""
    plan_s: float = 0.0
    best_own: tuple = ()

    @staticmethod
    def empty(reason: str) -> "CollaborativePlan":
        return CollaborativePlan(GraspSet.empty(), (), np.zeros(0), np.zeros((0, 0)), ClusterPlan.empty(reason), 0,
                                 reason)


def plan_collaborative(cluster: Cluster, table: TablePlane, detections=(), *, top_detections: int | None = None,
                       explicit: bool = False, cluster_params: ClusterPlannerParams = ClusterPlannerParams(),
                       cluster_calibration: ScoreCalibration | None = None, **combine_options) -> CollaborativePlan:
    """Grasps that the cluster and the detections agree on (Eq. 1, 5, 6).

    Plans on the cluster and turns the detections into representations, then :func:`combine_plans`.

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
    cluster_calibration = cluster_calibration if cluster_calibration is not None else load_calibration()
    plan = plan_cluster_grasps(cluster, table, params=cluster_params, calibration=cluster_calibration)
    reps = database_planner.representations(detections, explicit=explicit, top=top_detections)
    result = combine_plans(cluster, table, plan, reps, cluster_params=cluster_params,
                           cluster_calibration=cluster_calibration, **combine_options)
    return dc.replace(result, plan_s=time.perf_counter() - start)


def combine_plans(cluster: Cluster, table: TablePlane, cluster_plan: ClusterPlan, reps=(), *,
                  cluster_params: ClusterPlannerParams = ClusterPlannerParams(),
                  cluster_calibration: ScoreCalibration | None = None, **combine_options) -> CollaborativePlan:
    """The combiner on what the planners already produced: the cluster planner's plan and the detections'
    representations (:func:`drake_grasp.planning.database.representations`) of one object.

    The cluster representation's evaluator is built here (it only closes over the cluster); nothing the
    planners computed is computed again.
    """
    start = time.perf_counter()
    w_cluster, w_detect = representation_weights([r.probability for r in reps])
    # combine neither pools nor evaluates a representation at or below min_weight: its proposals are
    # not built (a detection's are its model's grasps moved to the world, ~0.5 ms each).
    min_weight = combine_options.get("min_weight", _COMBINE_MIN_WEIGHT)
    proposals = [cluster_plan.grasps] + [r.proposals if w > min_weight else GraspSet.empty()
                                         for r, w in zip(reps, w_detect)]
    evaluators = [cluster_evaluator(cluster, table, params=cluster_params, calibration=cluster_calibration)]
    evaluators += [r.evaluator for r in reps]
    result = combine(proposals, evaluators, [w_cluster, *w_detect], return_components=True, **combine_options)
    pooled = result.pooled if result.pooled is not None else result.evaluated
    n_proposals = int(sum(len(p) for p, used in zip(proposals, pooled) if used))
    reason = ""
    if not len(result.grasps):
        reason = ("no proposals: " + (cluster_plan.reason or "the cluster planner found none") if n_proposals == 0
                  else f"none of {n_proposals} proposals reached the confidence threshold")
    best_own = tuple((_best(p), e) for p, e in zip(proposals, evaluators))
    return CollaborativePlan(result.grasps, ("cluster", *(r.model for r in reps)), np.asarray(result.weights),
                             result.components, cluster_plan, n_proposals, reason, time.perf_counter() - start,
                             best_own)


def _best(grasps: GraspSet) -> GraspSet:
    """The most confident grasp of a set (empty for an empty set)."""
    return grasps[[int(np.argmax(grasps.confidence))]] if len(grasps) else grasps


def plan_naive(detections, threshold: float = NAIVE_THRESHOLD) -> GraspSet:
    """The naive planner: the top detection's precomputed grasps (world frame) whose success probability
    from their own nominal quality (the Fig. 5 curve, no perturbations) exceeds ``threshold``, with that
    probability as the confidence. Empty without a detection (or when its model has no database entry)."""
    reps = database_planner.representations(detections, top=1)
    if not reps:
        return GraspSet.empty()
    return reps[0].naive_grasps(threshold)
