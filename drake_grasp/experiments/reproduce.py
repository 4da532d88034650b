"""The paper's evaluation regenerated from our own data (issue 12): ``drake-grasp reproduce``.

:func:`reproduce` runs every piece on :func:`drake_grasp.jobs.run_jobs` (one JSON line per finished piece
under ``OUT/work/``, keyed by everything that affects it, so a rerun reuses what is done) and writes the
figures, the raw data and ``OUT/report.md``:

* **scenes** (Sec. V-A) -- each object at a random pose (:func:`drake_grasp.experiments.trials.make_jobs`)
  is settled, seen by the head camera and segmented (the exact world: the stereo noise, no calibration
  error, as the paper's recorded clouds annotated with the truth), recognised with the whole database
  (``database`` condition) and without its own model (``novel``), and planned by the collaborative and the
  naive planner. Every returned grasp gets the **ground truth** of Sec. V-A: the explicit quality metric
  on the *true* model at its *true* (settled) pose with the perturbations of Eq. 4, mapped by the Fig. 5
  curve (:func:`ground_truth`), the very computation of the database's stored confidences;
* **physics** -- a stratified sample of the returned grasps of each condition executed with the
  free-floating PR2 gripper (:func:`drake_grasp.calibration.grasps.simulate_grasp`) under a draw of the
  error model (:func:`physics_grasp`): lifted or not, the stricter ground truth; their agreement with the
  Eq. 4 ground truth (:func:`agreement`);
* **runtimes** -- :func:`drake_grasp.experiments.latency.run_latency_benchmark` per object (regression
  plan, the cluster's explicit evaluation, explicit evaluation everywhere), and the offline planning time
  per model from ``models/database/timings.json``;
* **re-plots** of what exists: Fig. 3 and Fig. 5 from ``models/calibration/*.json``, Table I from a
  ``bench planners`` result (``table_one.json`` or its trial rows).

The statistics are plain numpy functions (:func:`threshold_curve` for Fig. 8, :func:`fraction_confident_good`
for Fig. 9, :func:`bootstrap_over_objects`, :func:`agreement`); the plots are in
:mod:`drake_grasp.experiments.reproduce_plots`.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Sequence

import numpy as np

#: Bump when the rows a piece returns change meaning (enters every key).
REPRODUCE_VERSION = 2
CONDITIONS = ("database", "novel")
PLANNERS = ("collaborative", "naive")
CELLS = tuple(f"{c}/{p}" for c in CONDITIONS for p in PLANNERS)
#: Fig. 9's extra condition (``ReproduceConfig.explicit_planner``): explicit evaluation throughout.
EXPLICIT_PLANNER = "collaborative_explicit"
#: Fig. 8's ground-truth levels and Fig. 9's cut-offs (Sec. V-A).
FIG8_LEVELS = (0.7, 0.8, 0.9)
FIG9_CONFIDENCE = 0.6
FIG9_GROUND_TRUTH = 0.8
#: The quick run's objects: a can, a jar the naive planner mistakes in the novel condition, a mug.
QUICK_OBJECTS = ("can_soup", "jar_mason", "mug_tall")

#: The paper's stated figures (its text and Table I), for the report.
PAPER = {
    "table_one": {"database/collaborative": (22, 25), "database/naive": (21, 25),
                  "novel/collaborative": (22, 25), "novel/naive": (18, 25)},
    "plan_s": 3.2, "explicit_cluster_extra_s": 2.3, "explicit_everywhere_s": 600.0, "offline_s_per_model": 4 * 3600.0,
    "grasps_per_model": 539, "fig5_executions": 490, "fig3_clouds": 892, "fig3_objects": 44,
}


# ---------------------------------------------------------------------------------------------------
# Configuration


@dc.dataclass(frozen=True)
class ReproduceConfig:
    """What a reproduction run measures.

    Attributes
    ----------
    objects : test objects (None: the 25 of the test set).
    poses : random poses per object.
    seed : poses, stereo noise, the physics sample and the error draws.
    physics_per_condition : grasps per condition executed in physics (the issue asks >= 300).
    errors : the error-model preset of the physics executions (:func:`drake_grasp.errors.preset`).
    latency_repeats : timed repetitions per stage in the runtime benchmark.
    explicit : how the explicit-everywhere plan is timed (``sampled`` or ``full``, see
        :mod:`drake_grasp.experiments.latency`).
    n_boot : bootstrap resamples (over objects) of Fig. 9.
    table_one : a ``bench planners`` result to re-plot (``table_one.json`` or its ``.jsonl`` rows);
        None: the newest one in the cache, if any.
    explicit_planner : also plan each scene with the collaborative planner evaluating every detected model
        explicitly (:data:`EXPLICIT_PLANNER`, Fig. 9's regression check; seconds to minutes per object).
    """

    objects: tuple[str, ...] | None = None
    poses: int = 2
    seed: int = 0
    physics_per_condition: int = 300
    errors: str = "pr2"
    latency_repeats: int = 3
    explicit: str = "sampled"
    n_boot: int = 2000
    table_one: str | None = None
    explicit_planner: bool = False

    def __post_init__(self):
        if self.objects is not None:
            object.__setattr__(self, "objects", tuple(self.objects))
            if not self.objects:
                raise ValueError("objects must name at least one model (or be None for the test set)")
        if self.poses < 1:
            raise ValueError(f"poses must be >= 1, got {self.poses}")
        if self.physics_per_condition < 0:
            raise ValueError(f"physics_per_condition must be >= 0, got {self.physics_per_condition}")
        if self.latency_repeats < 1:
            raise ValueError(f"latency_repeats must be >= 1, got {self.latency_repeats}")
        if self.explicit not in ("sampled", "full", "none"):
            raise ValueError(f"explicit must be 'sampled', 'full' or 'none', got {self.explicit!r}")
        if self.n_boot < 1:
            raise ValueError(f"n_boot must be >= 1, got {self.n_boot}")

    @staticmethod
    def quick(objects: Sequence[str] | None = None, **overrides) -> "ReproduceConfig":
        """The quick run: a few objects (default :data:`QUICK_OBJECTS`), one pose, 8 physics grasps per
        condition, one timing repetition."""
        base = dict(objects=tuple(objects) if objects else QUICK_OBJECTS, poses=1, physics_per_condition=8,
                    latency_repeats=1, n_boot=1000)
        return ReproduceConfig(**(base | overrides))


# ---------------------------------------------------------------------------------------------------
# Ground truth (Sec. V-A)


def ground_truth_from_qualities(quality_perturbed, calibration=None) -> np.ndarray:
    """Eq. 4 from the explicit qualities of grasps and their perturbations, through the Fig. 5 curve.

    Parameters
    ----------
    quality_perturbed : array_like, shape (N, 7)
        Quality of each grasp (column 0) and of its six perturbations (:func:`drake_grasp.core.perturb`).
    calibration : :class:`~drake_grasp.curves.GraspCalibration`, optional
        The quality -> success curve (default the committed Fig. 5 fit).

    Returns
    -------
    ndarray, shape (N,)
        ``sum_p w_p P(q_p)``, in [0, 1].
    """
    from drake_grasp.curves import robust_probability

    q = np.asarray(quality_perturbed, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"quality_perturbed must have shape (N, 7), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("quality_perturbed holds non-finite values")
    return robust_probability(q, calibration)


def ground_truth(X_WG, widths, model: str, X_WO, calibration=None, *, return_quality: bool = False):
    """Ground-truth success probability of world-frame grasps on the TRUE model at its TRUE pose (Sec. V-A).

    The explicit quality metric (:mod:`drake_grasp.planning.grasp_quality`) of every grasp and of its six
    +-1 cm perturbations on ``model``'s mesh at ``X_WO``, mapped by the Fig. 5 curve and weighted as in
    Eq. 4 (:func:`drake_grasp.planning.database.evaluate_explicit`): what the database builder stores as
    a grasp's confidence, evaluated here on the object the robot really faced.

    Parameters
    ----------
    X_WG : array_like, shape (N, 4, 4) (or (4, 4))
        Grasp poses in the world.
    widths : array_like, shape (N,) or scalar, or None
        Openings the grasps ask for (None: the maximum opening).
    model : str
        The true object's model name.
    X_WO : array_like, shape (4, 4)
        The true object's pose (its settled pose on the table).
    calibration : the Fig. 5 curve (default the committed one).
    return_quality : also return the (N, 7) raw qualities (the grasp, then its perturbations in the order
        of :func:`drake_grasp.core.perturb`: +-x approach, +-y closing, +-z).

    Returns
    -------
    ndarray, shape (N,)
        Probabilities in [0, 1]; deterministic (the metric's surface samples have a fixed seed). With
        ``return_quality``, ``(probabilities, qualities)``.
    """
    from drake_grasp.planning.database import evaluate_explicit

    X = np.asarray(X_WG, dtype=np.float64)
    if X.shape == (4, 4):
        X = X[None]
    if X.ndim != 3 or X.shape[1:] != (4, 4):
        raise ValueError(f"X_WG must have shape (N, 4, 4), got {X.shape}")
    T = np.asarray(X_WO, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"X_WO must be a finite (4, 4) pose, got shape {T.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("X_WG holds non-finite values")
    if widths is not None:
        widths = np.broadcast_to(np.asarray(widths, dtype=np.float64), (len(X),))
        if np.any(~np.isfinite(widths)) or np.any(widths < 0):
            raise ValueError("widths must be finite and non-negative")
    if not len(X):
        return (np.zeros(0), np.zeros((0, 7))) if return_quality else np.zeros(0)
    p, q = evaluate_explicit(X, model, T, widths, calibration=calibration, robust=True, return_quality=True)
    p = np.asarray(p, float)
    return (p, np.asarray(q, float)) if return_quality else p


# ---------------------------------------------------------------------------------------------------
# Statistics (pure numpy)


def _pair(confidence, truth) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    g = np.asarray(truth, dtype=np.float64).reshape(-1)
    if c.shape != g.shape:
        raise ValueError(f"confidence and ground truth need the same length, got {c.shape[0]} and {g.shape[0]}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(g))):
        raise ValueError("confidence and ground truth must be finite")
    return c, g


def threshold_curve(confidence, truth, thresholds, level: float) -> np.ndarray:
    """Fig. 8: for each confidence threshold, the fraction of grasps with confidence >= threshold whose
    ground truth is >= ``level``.

    Parameters
    ----------
    confidence, truth : array_like, shape (N,)
        The planner's confidence and the ground-truth probability of each returned grasp.
    thresholds : array_like, shape (T,)
        Confidence thresholds.
    level : float
        The ground-truth level t.

    Returns
    -------
    ndarray, shape (T,)
        Fractions in [0, 1]; NaN where no grasp reaches the threshold.
    """
    c, g = _pair(confidence, truth)
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    kept = c[None, :] >= th[:, None]  # (T, N)
    n = kept.sum(axis=1)
    good = (kept & (g[None, :] >= level)).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, good / np.maximum(n, 1), np.nan)


def fraction_confident_good(confidence, truth, min_confidence: float = FIG9_CONFIDENCE,
                            min_truth: float = FIG9_GROUND_TRUTH) -> float:
    """Fig. 9's metric: among grasps with confidence >= ``min_confidence``, the fraction whose ground truth
    is >= ``min_truth`` (NaN without such grasps). Inputs (N,) as :func:`threshold_curve`."""
    return float(threshold_curve(confidence, truth, [min_confidence], min_truth)[0])


def bootstrap_over_objects(confidence, truth, groups, *, n_boot: int = 2000, seed: int = 0,
                           min_confidence: float = FIG9_CONFIDENCE, min_truth: float = FIG9_GROUND_TRUTH) -> dict:
    """Fig. 9's metric with a percentile bootstrap over objects (grasps of one object stay together).

    Parameters
    ----------
    confidence, truth : array_like, shape (N,)
    groups : array_like, shape (N,)
        The object (or scene) of each grasp; resampling draws whole groups with replacement.
    n_boot : resamples; seed : their generator's seed.

    Returns
    -------
    dict
        ``value`` (on all grasps), ``low``/``high`` (2.5/97.5 percentiles of the resamples that hold a
        confident grasp; NaN if none does), ``n`` (grasps with confidence >= min_confidence), ``n_groups``.
    """
    c, g = _pair(confidence, truth)
    groups = np.asarray(groups).reshape(-1)
    if groups.shape != c.shape:
        raise ValueError(f"groups needs one entry per grasp, got {groups.shape[0]} for {c.shape[0]}")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    from drake_grasp.experiments.reality import grouped_ratio_bootstrap

    confident = c >= min_confidence
    good = confident & (g >= min_truth)
    value = float(good.sum() / confident.sum()) if confident.sum() else float("nan")
    low = high = float("nan")
    if confident.any():
        low, high = grouped_ratio_bootstrap(good, confident, groups, resamples=n_boot, seed=seed)
    return {"value": value, "low": low, "high": high, "n": int(confident.sum()),
            "n_groups": int(len(np.unique(groups)))}


def physics_fig9(scene_rows, physics_rows, cell: str, *, n_boot: int = 2000, seed: int = 0,
                 min_confidence: float = FIG9_CONFIDENCE) -> dict:
    """Fig. 9 by the stricter ground truth: the fraction of a cell's returned grasps with confidence
    >= ``min_confidence`` that lift in physics, estimated from the executed sample.

    The sample is stratified over the Eq. 4 ground truth (:data:`STRATA`), so an executed grasp of
    stratum b stands for N_b / n_b returned grasps (N_b returned, n_b executed in that stratum): the
    estimate is the weighted lifted fraction of the executed confident grasps, with a percentile
    bootstrap over objects (:func:`~drake_grasp.experiments.reality.grouped_ratio_bootstrap`; the weights
    are held at the full sample's).

    Returns
    -------
    dict
        ``value`` (NaN without an executed confident grasp), ``low``, ``high``, ``n`` (executed confident
        grasps), ``n_executed``, ``n_groups`` (their objects), ``unweighted`` (their plain lifted fraction).
    """
    from drake_grasp.experiments.reality import grouped_ratio_bootstrap

    returned = pooled(scene_rows, cell)
    population = np.bincount(_stratum(returned["ground_truth"]), minlength=len(STRATA) - 1)
    rows = [r for r in physics_rows if r["cell"] == cell]
    nan = float("nan")
    out = {"value": nan, "low": nan, "high": nan, "n": 0, "n_executed": len(rows), "n_groups": 0, "unweighted": nan}
    if not rows:
        return out
    stratum = _stratum([r["ground_truth"] for r in rows])
    executed = np.bincount(stratum, minlength=len(STRATA) - 1)
    weight = population[stratum] / executed[stratum]
    confident = np.array([r["confidence"] >= min_confidence for r in rows])
    lifted = np.array([bool(r["success"]) for r in rows])
    objects = np.array([r["model"] for r in rows])
    if not confident.any():
        return out
    num, den = weight * (lifted & confident), weight * confident
    low, high = grouped_ratio_bootstrap(num, den, objects, resamples=n_boot, seed=seed)
    return out | {"value": float(num.sum() / den.sum()), "low": low, "high": high, "n": int(confident.sum()),
                  "n_groups": int(len(np.unique(objects[confident]))),
                  "unweighted": float(lifted[confident].mean())}


def agreement(probability, lifted, *, threshold: float = 0.5) -> dict:
    """How well ground-truth probabilities predict physics outcomes.

    Parameters
    ----------
    probability : array_like, shape (N,)
        Eq. 4 ground truth of each executed grasp, in [0, 1].
    lifted : array_like of bool, shape (N,)
        Whether the physics execution lifted the object.
    threshold : probability at which a grasp is predicted to succeed (for the 2 x 2 table).

    Returns
    -------
    dict
        ``n``, ``lifted_rate``, ``mean_probability``, ``brier`` (mean squared error), ``auc`` (probability
        that a lifted grasp has a higher ground truth than a dropped one, ties 1/2; NaN without both),
        ``accuracy`` and the 2 x 2 counts ``predicted_lift_and_lifted`` etc. at ``threshold``.
    """
    p = np.asarray(probability, dtype=np.float64).reshape(-1)
    y = np.asarray(lifted).reshape(-1)
    if p.shape != y.shape:
        raise ValueError(f"probability and lifted need the same length, got {p.shape[0]} and {y.shape[0]}")
    if not np.all(np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError("probabilities must be finite and in [0, 1]")
    if y.dtype != bool:
        if not np.all(np.isin(y, (0, 1))):
            raise ValueError("lifted must be booleans (or 0/1)")
        y = y.astype(bool)
    n = len(p)
    out = {"n": n}
    if n == 0:
        return out | {"lifted_rate": float("nan"), "mean_probability": float("nan"), "brier": float("nan"),
                      "auc": float("nan"), "accuracy": float("nan")}
    pos, neg = p[y], p[~y]
    auc = float("nan")
    if len(pos) and len(neg):
        diff = pos[:, None] - neg[None, :]
        auc = float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)
    predicted = p >= threshold
    return out | {
        "lifted_rate": float(y.mean()), "mean_probability": float(p.mean()),
        "brier": float(np.mean((p - y) ** 2)), "auc": auc, "accuracy": float(np.mean(predicted == y)),
        "predicted_lift_and_lifted": int((predicted & y).sum()), "predicted_lift_not_lifted": int((predicted & ~y).sum()),
        "predicted_fail_lifted": int((~predicted & y).sum()), "predicted_fail_not_lifted": int((~predicted & ~y).sum()),
    }


#: Ground-truth strata of the physics sample (:func:`stratified_sample`, :func:`physics_fig9`).
STRATA = (0.0, 0.25, 0.5, 0.75, 1.0 + 1e-9)


def _stratum(values, bins: Sequence[float] = STRATA) -> np.ndarray:
    return np.clip(np.searchsorted(np.asarray(bins, float), np.asarray(values, float), side="right") - 1,
                   0, len(bins) - 2)


def stratified_sample(values, n: int, *, bins: Sequence[float] = STRATA, seed: int = 0) -> np.ndarray:
    """Indices of ``n`` items drawn without replacement, spread over the bins of ``values`` (N,): the
    bins take turns (round robin, a random member each time), so rare ground-truth ranges are sampled
    too. Returns (min(n, N),) sorted indices; deterministic for a seed."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    which = _stratum(v, bins)
    pools = [list(rng.permutation(np.flatnonzero(which == b))) for b in range(len(bins) - 1)]
    picked: list[int] = []
    while len(picked) < min(n, len(v)):
        for pool in pools:
            if pool and len(picked) < n:
                picked.append(int(pool.pop()))
    return np.array(sorted(picked), dtype=int)


# ---------------------------------------------------------------------------------------------------
# Keys: everything that affects a piece


#: Source folders and files whose content decides what a scene piece returns.
_SCENE_SOURCES = ("planning", "core", "recognition", "perception", "curves.py", "station.py", "world.py",
                  "scenario.py", "objects/models.py", "experiments/latency.py")


def _digest_paths(paths_: Sequence[Path]) -> str:
    h = hashlib.sha256(f"reproduce-{REPRODUCE_VERSION}".encode())
    for p in paths_:
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p]
        for f in files:
            if f.is_file():
                h.update(str(f.name).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:12]


def scene_key() -> str:
    """Identity of how a scene is perceived, planned and scored: the sources above, the calibration curves
    and the grasp database manifest, :data:`REPRODUCE_VERSION`."""
    from drake_grasp import paths

    root = Path(__file__).resolve().parent.parent
    models = paths.models_dir()
    extra = sorted((models / "calibration").glob("*.json")) + [models / "database" / "manifest.json"]
    return _digest_paths([root / s for s in _SCENE_SOURCES] + extra)


def physics_key(errors_preset: str) -> str:
    """Identity of a physics execution: the floating gripper's source and parameters, the PR2 model files,
    the error model (module and preset) and :data:`REPRODUCE_VERSION`."""
    from drake_grasp import errors as error_module
    from drake_grasp.calibration import grasps as calibration_grasps
    from drake_grasp.execution import robot

    h = hashlib.sha256(Path(calibration_grasps.__file__).read_bytes())
    h.update(Path(error_module.__file__).read_bytes())
    h.update(json.dumps([dc.asdict(calibration_grasps.CALIBRATION_GRIPPER), robot.model_digest(),
                         dc.asdict(error_module.preset(errors_preset)), REPRODUCE_VERSION], sort_keys=True,
                        default=str).encode())
    return h.hexdigest()[:12]


# ---------------------------------------------------------------------------------------------------
# Pieces (the units of work of run_jobs; module-level so dask can send them)


def _matrix(X) -> list[float]:
    return [round(float(v), 7) for v in np.asarray(X, float).reshape(-1)]


def _rigid(values) -> np.ndarray:
    """(4, 4) from 16 rounded floats, with the rotation made exactly orthonormal again."""
    X = np.asarray(values, float).reshape(4, 4).copy()
    U, _, Vt = np.linalg.svd(X[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    X[:3, :3] = R
    X[3] = [0.0, 0.0, 0.0, 1.0]
    return X


def perturbation_mask(quality) -> np.ndarray:
    """(N,) ints from (N, 7) qualities: bit k set where column k (the grasp, then its six perturbations)
    has positive quality."""
    q = np.asarray(quality, float).reshape(-1, 7)
    return ((q > 0).astype(np.int64) << np.arange(7)).sum(axis=1)


def perturbation_stats(masks) -> dict:
    """From :func:`perturbation_mask` values (N,): the fraction of grasps whose grasp / each perturbation
    is accepted by the metric (7,), and the fraction with both closing-axis (+-y) perturbations rejected,
    whose Eq. 4 ground truth is then at most 7/9 (below Fig. 9's 0.8) whatever the rest."""
    m = np.asarray(masks, dtype=np.int64).reshape(-1)
    if not len(m):
        return {"n": 0, "accepted": [None] * 7, "closing_axis_both_rejected": None}
    bits = (m[:, None] >> np.arange(7)) & 1
    both_y = (bits[:, 3] == 0) & (bits[:, 4] == 0)
    return {"n": int(len(m)), "accepted": [float(v) for v in bits.mean(axis=0)],
            "closing_axis_both_rejected": float(both_y.mean())}


def _cell_row(grasps, truth: np.ndarray, quality: np.ndarray, plan_s: float, top: str | None,
              reason: str = "") -> dict:
    return {"n": int(len(grasps)), "confidence": [round(float(c), 5) for c in grasps.confidence],
            "ground_truth": [round(float(t), 5) for t in truth], "source": [str(s) for s in grasps.source],
            "perturbations_ok": [int(v) for v in perturbation_mask(quality)],
            "width": [round(float(w), 5) for w in grasps.width], "X_WG": [_matrix(X) for X in grasps.X],
            "plan_s": round(plan_s, 4), "top_detection": top, "reason": reason}


def run_scene(job, *, explicit_planner: bool = False) -> dict:
    """One scene (a :class:`~drake_grasp.experiments.trials.SceneJob`): perceive, recognise and plan in both
    conditions with both planners (and, with ``explicit_planner``, the collaborative planner evaluating
    the detections explicitly), score every returned grasp with :func:`ground_truth`."""
    from drake_grasp.perception.segmentation import nearest_cluster
    from drake_grasp.planning.collaborative import plan_collaborative, plan_naive
    from drake_grasp.recognition.recognizer import recognize_cluster
    from drake_grasp.station import look

    t0 = time.perf_counter()
    obs, station, context = look(job.scenario())
    X_WO = obs.true_poses[0].GetAsMatrix4()
    pose_system = station.camera.pose
    X_WC = pose_system.X_WC_output_port.Eval(pose_system.GetMyContextFromRoot(context)).GetAsMatrix4()
    seg = obs.segmentation
    target = nearest_cluster(seg, (job.x, job.y))
    row = {"key": job.key, "object": job.name, "pose": [job.x, job.y, job.yaw], "seed": job.seed,
           "X_WO": _matrix(X_WO), "X_WC": _matrix(X_WC), "n_points": int(len(obs.points)), "cells": {}}
    if target is None:
        row["reason"] = f"no cluster ({seg.reason})"
        row["wall_s"] = round(time.perf_counter() - t0, 2)
        return row
    cluster, table = seg.clusters[target], seg.table
    for condition in CONDITIONS:
        exclude = (job.name,) if condition == "novel" else ()
        try:
            detections = recognize_cluster(cluster, table, exclude=exclude)
        except ValueError:
            detections = []
        top = detections[0].model if detections else None
        t = time.perf_counter()
        plan = plan_collaborative(cluster, table, detections)
        collaborative_s = time.perf_counter() - t
        t = time.perf_counter()
        naive = plan_naive(detections)
        naive_s = time.perf_counter() - t
        planned = [("collaborative", plan.grasps, collaborative_s, plan.reason),
                   ("naive", naive, naive_s, "" if len(naive) else "no grasp")]
        if explicit_planner:
            t = time.perf_counter()
            explicit = plan_collaborative(cluster, table, detections, explicit=True)
            planned.append((EXPLICIT_PLANNER, explicit.grasps, time.perf_counter() - t, explicit.reason))
        for planner, grasps, plan_s, reason in planned:
            truth, quality = ground_truth(grasps.X, grasps.width, job.name, X_WO, return_quality=True)
            row["cells"][f"{condition}/{planner}"] = _cell_row(grasps, truth, quality, plan_s, top, reason)
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    return row


@dc.dataclass(frozen=True)
class PhysicsJob:
    """One returned grasp to execute with the floating gripper under a draw of the error model."""

    key: str
    model: str
    X_WO: tuple  # 16 floats: the true (settled) object pose
    X_WC: tuple  # 16 floats: the believed head-camera pose of the scene
    X_WG: tuple  # 16 floats: the returned grasp
    width: float
    ground_truth: float
    confidence: float
    cell: str
    seed: int
    errors: str


def executed_grasp(X_WG, X_WC, X_CC) -> np.ndarray:
    """Where a grasp planned on a cloud seen through a mis-calibrated camera really goes (4, 4).

    The sensor sits at ``X_WC X_CC`` while the cloud is expressed with the believed ``X_WC``, so the
    perceived world is the true one moved by ``T = X_WC X_CC^-1 X_WC^-1``; a grasp planned there lands at
    ``T X_WG`` relative to the true object. ``X_WG``, ``X_WC``, ``X_CC``: (4, 4) rigid transforms."""
    X_WG, X_WC, X_CC = (np.asarray(a, float).reshape(4, 4) for a in (X_WG, X_WC, X_CC))
    return X_WC @ np.linalg.inv(X_CC) @ np.linalg.inv(X_WC) @ X_WG


class _VariedModel:
    """A database model with the trial's drawn friction and mass (what simulate_grasp reads of a model)."""

    def __init__(self, model, sdf_path: Path):
        self._model, self.sdf_path = model, sdf_path
        self.name = model.name

    def load_mesh(self):
        return self._model.load_mesh()


def physics_grasp(job: PhysicsJob) -> dict:
    """Execute one returned grasp with the free-floating gripper under the error model ``job.errors``.

    The drawn camera calibration error moves the grasp (:func:`executed_grasp`); the drawn friction and
    mass are written into the object's SDF (:func:`drake_grasp.errors.varied_sdf`). The arm's encoder
    offsets have no counterpart on a floating gripper and are left out."""
    import tempfile

    from drake_grasp import errors as error_module
    from drake_grasp.calibration.grasps import CALIBRATION_GRIPPER, simulate_grasp
    from drake_grasp.objects.models import get_model
    from drake_grasp.planning.grasp_quality import PAD_FRICTION

    model = get_model(job.model)
    drawn = error_module.draw_errors(error_module.preset(job.errors), job.seed, 1)
    X_WO = _rigid(job.X_WO)
    yaw = float(math.atan2(X_WO[1, 0], X_WO[0, 0]))
    X_exec = executed_grasp(_rigid(job.X_WG), _rigid(job.X_WC), drawn.X_CC)
    # simulate_grasp stands the object upright at (x, y, yaw) on the table: the grasp relative to that pose.
    c, s = math.cos(yaw), math.sin(yaw)
    X_sim = np.array([[c, -s, 0, X_WO[0, 3]], [s, c, 0, X_WO[1, 3]], [0, 0, 1, X_WO[2, 3]], [0, 0, 0, 1.0]])
    X_OG = _rigid(np.linalg.inv(X_sim) @ X_exec)
    friction = drawn.friction[0] if drawn.friction else None
    mass = drawn.mass_scale[0] if drawn.mass_scale else None
    with tempfile.TemporaryDirectory() as tmp:
        target = model
        if friction is not None or mass is not None:
            path = Path(tmp) / f"{model.name}.sdf"
            path.write_text(error_module.varied_sdf(model.sdf_path, friction=friction, pad_friction=PAD_FRICTION,
                                                    mass_scale=mass))
            target = _VariedModel(model, path)
        try:
            result = simulate_grasp(target, X_OG, job.width, x=float(X_WO[0, 3]), y=float(X_WO[1, 3]), yaw=yaw,
                                    params=CALIBRATION_GRIPPER)
        except Exception as exc:  # a diverged simulation is an outcome of this grasp, not a failed job
            result = {"success": False, "reason": f"error: {type(exc).__name__}: {exc}", "lift_height": 0.0,
                      "max_lift_height": 0.0, "held": False, "wall_s": 0.0}
    return {"key": job.key, "model": job.model, "cell": job.cell, "ground_truth": job.ground_truth,
            "confidence": job.confidence, "errors": drawn.to_dict(), **result}


def run_latency(name: str, *, pose, seed: int, repeats: int, explicit: str) -> dict:
    """The latency benchmark on one object (both conditions), JSON-ready rows."""
    from drake_grasp.experiments.latency import run_latency_benchmark

    result = run_latency_benchmark([name], pose=tuple(pose), seed=seed, repeats=repeats, explicit=explicit,
                                   progress=False)
    keep = ("object", "condition", "load1", "render", "segment", "recognize", "cluster_plan", "proposals",
            "eval/cluster", "eval/detections", "combine", "plan", "plan_cpu", "total", "total_cpu", "first_plan_s",
            "n_pool", "n_grasps", "n_detections", "weights", "explicit_mode", "explicit_plan_s", "explicit_ratio",
            "explicit_pool", "reason")
    rows = [{k: _plain(r[k]) for k in keep if k in r} for r in result["rows"]]
    return {"key": name, "rows": rows}


def _plain(v):
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    return v


# ---------------------------------------------------------------------------------------------------
# Aggregation


def pooled(scene_rows: Sequence[dict], cell: str) -> dict:
    """Every returned grasp of a cell over the scenes: ``confidence``, ``ground_truth`` (N,) and ``object``
    (N,) (the scene's object, the bootstrap's group)."""
    c, g, o = [], [], []
    for r in scene_rows:
        cr = r.get("cells", {}).get(cell)
        if not cr:
            continue
        c += cr["confidence"]
        g += cr["ground_truth"]
        o += [r["object"]] * cr["n"]
    return {"confidence": np.asarray(c, float), "ground_truth": np.asarray(g, float), "object": np.asarray(o, str)}


def physics_jobs(scene_rows: Sequence[dict], per_condition: int, errors: str, seed: int) -> list[PhysicsJob]:
    """The physics sample: per condition ``per_condition`` returned grasps, split evenly between the planners
    (a planner with fewer grasps leaves the rest to the other) and, within a planner, stratified over the
    ground truth (:func:`stratified_sample`); each grasp gets its own error draw (seeded by its key)."""
    jobs = []
    for ci, condition in enumerate(CONDITIONS):
        per_planner = {}
        for planner in PLANNERS:
            cell = f"{condition}/{planner}"
            per_planner[cell] = [(r, i, r["cells"][cell]["ground_truth"][i]) for r in scene_rows
                                 if r.get("cells", {}).get(cell) for i in range(r["cells"][cell]["n"])]
        quota = {cell: 0 for cell in per_planner}
        left = per_condition
        while left > 0 and any(quota[c] < len(per_planner[c]) for c in quota):
            for cell in quota:  # round robin over the planners
                if left > 0 and quota[cell] < len(per_planner[cell]):
                    quota[cell] += 1
                    left -= 1
        for pi, (cell, items) in enumerate(per_planner.items()):
            chosen = stratified_sample([it[2] for it in items], quota[cell], seed=seed + 10 * ci + pi)
            for j in chosen:
                r, i, truth = items[j]
                cr = r["cells"][cell]
                # Keyed by the grasp and the scene it is executed in, not only by its rank: a scene planned
                # again by changed code never reuses an execution of a different grasp.
                what = json.dumps([r["X_WO"], r["X_WC"], cr["X_WG"][i], cr["width"][i]])
                key = f"{r['key']}/{cell}/{i}/{errors}/{hashlib.sha256(what.encode()).hexdigest()[:10]}"
                grasp_seed = int.from_bytes(hashlib.sha256(f"{seed}:{r['key']}/{cell}/{i}".encode()).digest()[:4],
                                            "little")
                jobs.append(PhysicsJob(key, r["object"], tuple(r["X_WO"]), tuple(r["X_WC"]), tuple(cr["X_WG"][i]),
                                       float(cr["width"][i]), float(truth), float(cr["confidence"][i]), cell,
                                       grasp_seed, errors))
    return jobs


def summarize(scene_rows, physics_rows, latency_rows, *, n_boot: int = 2000, seed: int = 0) -> dict:
    """Fig. 7-9 data and statistics, the physics agreement and the runtime table from the pieces' rows."""
    thresholds = np.round(np.linspace(0.0, 1.0, 101), 4)
    fig8, fig9, fig7 = {}, {}, {}
    extra = [f"{c}/{EXPLICIT_PLANNER}" for c in CONDITIONS
             if any(f"{c}/{EXPLICIT_PLANNER}" in r.get("cells", {}) for r in scene_rows)]
    for cell in (*CELLS, *extra):
        d = pooled(scene_rows, cell)
        fig7[cell] = {"n": int(len(d["confidence"])), "objects": sorted(set(d["object"].tolist()))}
        fig8[cell] = {f"{t:g}": [None if not np.isfinite(v) else float(v)
                                 for v in threshold_curve(d["confidence"], d["ground_truth"], thresholds, t)]
                      for t in FIG8_LEVELS}
        fig9[cell] = bootstrap_over_objects(d["confidence"], d["ground_truth"], d["object"], n_boot=n_boot, seed=seed)
        fig7[cell]["mean_ground_truth"] = float(d["ground_truth"].mean()) if len(d["ground_truth"]) else None
        fig7[cell]["mean_confidence"] = float(d["confidence"].mean()) if len(d["confidence"]) else None
        fig7[cell]["spearman"] = _spearman(d["confidence"], d["ground_truth"])
        fig7[cell]["perturbations"] = perturbation_stats(
            [m for r in scene_rows for m in r.get("cells", {}).get(cell, {}).get("perturbations_ok", [])])
    agree = {}
    for label, rows in [("all", physics_rows)] + [(c, [r for r in physics_rows if r["cell"].startswith(c + "/")])
                                                   for c in CONDITIONS]:
        agree[label] = agreement([r["ground_truth"] for r in rows], [bool(r["success"]) for r in rows])
    runtime = runtime_summary(latency_rows)
    fig9_physics = {cell: physics_fig9(scene_rows, physics_rows, cell, n_boot=n_boot, seed=seed) for cell in CELLS}
    return {"fig7": fig7, "fig8": {"thresholds": thresholds.tolist(), "levels": list(FIG8_LEVELS), "cells": fig8},
            "fig9": {"min_confidence": FIG9_CONFIDENCE, "min_ground_truth": FIG9_GROUND_TRUTH, "cells": fig9},
            "fig9_physics": {"min_confidence": FIG9_CONFIDENCE, "cells": fig9_physics},
            "agreement": agree, "runtime": runtime}


def _spearman(a, b):
    from scipy.stats import spearmanr

    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(spearmanr(a, b).statistic)


def runtime_summary(latency_rows: Sequence[dict]) -> dict:
    """Per condition: the regression plan (median, p90), the cluster representation's explicit evaluation
    inside it, explicit evaluation everywhere, their ratio; offline planning per model."""
    from drake_grasp import paths

    out = {}
    for condition in (*CONDITIONS, "all"):
        rows = [r for r in latency_rows if condition == "all" or r.get("condition") == condition]
        entry = {}
        for key in ("plan", "plan_cpu", "eval/cluster", "explicit_plan_s", "total"):
            v = np.array([r[key] for r in rows if r.get(key) is not None], float)
            if len(v):
                entry[key] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                              "max": float(v.max()), "n": int(len(v))}
        ratio = [r["explicit_plan_s"] / r["plan"] for r in rows
                 if r.get("explicit_plan_s") and r.get("plan") and any(w > 0.001 for w in (r.get("weights") or [0, 0])[1:])]
        if ratio:
            entry["explicit_ratio_median"] = float(np.median(ratio))
        load = [r["load1"] for r in rows if r.get("load1") is not None]
        entry["load1"] = [min(load), max(load)] if load else None
        out[condition] = entry
    try:
        timings = json.loads((paths.models_dir() / "database" / "timings.json").read_text())
        wall = np.array([t["wall_s"] for t in timings.values()], float)
        cpu = np.array([t["cpu_s"] for t in timings.values()], float)
        out["offline"] = {"models": len(wall), "wall_median_s": float(np.median(wall)), "wall_max_s": float(wall.max()),
                          "cpu_median_s": float(np.median(cpu))}
    except (OSError, ValueError, KeyError, TypeError):
        out["offline"] = None
    return out


# ---------------------------------------------------------------------------------------------------
# Existing results: Table I, Fig. 3, Fig. 5


def find_table_one(path: str | None = None) -> Path | None:
    """A ``bench planners`` result: ``path`` if given (must exist), else the newest ``table_one.json`` or
    trial-rows ``.jsonl`` under the cache's ``reality_table`` and ``planner_comparison`` folders."""
    from drake_grasp import paths

    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"Table I result {p} not found")
        return p
    cache = paths.cache_dir()
    found = [p for d in ("reality_table", "planner_comparison") for p in (cache / d).glob("*")
             if p.suffix in (".json", ".jsonl") and p.is_file() and p.stat().st_size]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def load_table_one(path: Path) -> dict:
    """Table I cells (successes, trials, rate, Wilson interval) and McNemar tests from a result file."""
    from drake_grasp.experiments.reality import mcnemar_exact, summarize as summarize_trials

    if path.suffix == ".json":
        data = json.loads(path.read_text())
        return {"source": str(path), "cells": {k: {kk: v[kk] for kk in ("successes", "trials", "rate", "wilson95")}
                                               for k, v in data["cells"].items()},
                "mcnemar": data.get("mcnemar", {}), "errors": data.get("errors")}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip().startswith("{")]
    rows = [r for r in rows if isinstance(r.get("results"), dict)]
    if not rows:
        raise ValueError(f"{path} holds no trial rows")
    cells = [c for c in rows[0]["results"] if all(c in r["results"] for r in rows)]
    summary = summarize_trials(rows, cells)
    mcnemar = {}
    for condition in CONDITIONS:
        a, b = f"{condition}/collaborative", f"{condition}/naive"
        if a in cells and b in cells:
            mcnemar[condition] = mcnemar_exact([r["results"][a]["success"] for r in rows],
                                               [r["results"][b]["success"] for r in rows])
    return {"source": str(path), "cells": {k: {kk: v[kk] for kk in ("successes", "trials", "rate", "wilson95")}
                                           for k, v in summary.items()},
            "mcnemar": mcnemar, "errors": rows[0].get("errors")}


def calibration_curves() -> dict:
    """The committed Fig. 3 and Fig. 5 data: bins and fitted parameters (None for a missing file)."""
    from drake_grasp import paths

    out = {}
    root = paths.models_dir() / "calibration"
    for name in ("recognition", "grasps"):
        try:
            data = json.loads((root / f"{name}.json").read_text())
        except (OSError, ValueError):
            out[name] = None
            continue
        keep = {k: data[k] for k in ("kind", "parameters", "bins", "n_grasps", "success_rate", "success_rate_q0",
                                     "formula", "band95", "flatness") if k in data}
        if name == "recognition":
            keep["n_clouds"] = len(data.get("data", []))
            keep["n_objects"] = len({d["object"] for d in data.get("data", [])})
        else:
            keep["n_models"] = len(data.get("models", []))
            execution = data.get("method", {}).get("execution", "")
            keep["execution"] = ("the PR2 arm through the station, under the error model" if
                                 execution.startswith("the PR2 arm") else "a free-floating PR2 gripper, exact")
        out[name] = keep
    return out


# ---------------------------------------------------------------------------------------------------
# The whole run


def _machine() -> dict:
    commit = ""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {"commit": commit, "python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count(), "load1": _load1()}


def _load1() -> float | None:
    return round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None


def reproduce(out_dir, config: ReproduceConfig = ReproduceConfig(), *, workers: int = 1, scheduler: str | None = None,
              progress: bool = True, command: str = "") -> dict:
    """Run (or resume) every piece and write the figures, the raw data and ``report.md`` to ``out_dir``.

    Parameters
    ----------
    out_dir : output folder; its ``work/`` subfolder holds the pieces' JSON lines (delete it to start over).
    config : what to measure (:class:`ReproduceConfig`; :meth:`ReproduceConfig.quick` for the quick run).
    workers, scheduler : as :func:`drake_grasp.jobs.run_jobs`.
    progress : progress bars.
    command : the command line, for the report.

    Returns
    -------
    dict
        What ``results.json`` holds: the configuration, the summary (Fig. 7-9, agreement, runtimes), Table I,
        the calibration curves, the files written, the wall time and the machine.
    """
    from drake_grasp.experiments.trials import make_jobs
    from drake_grasp.jobs import run_jobs
    from drake_grasp.objects.models import get_model, test_set

    start = time.perf_counter()
    machine = _machine()  # the commit the run starts from (the checkout may move on while it runs)
    out = Path(out_dir)
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    names = list(config.objects) if config.objects is not None else test_set()
    for name in names:
        get_model(name)  # an unknown name fails here, before anything runs
    from drake_grasp import errors as error_module

    error_module.preset(config.errors)  # so does an unknown error preset
    table_path = find_table_one(config.table_one)  # and a missing Table I file
    run = dict(workers=workers, scheduler=scheduler, progress=progress)

    scenes = make_jobs(names, config.poses, config.seed, salt="reproduce")
    tag = "-explicit" if config.explicit_planner else ""
    scene_rows = run_jobs(run_scene, scenes, work / f"scenes-seed{config.seed}{tag}-x{scene_key()}.jsonl",
                          kwargs={"explicit_planner": config.explicit_planner}, desc="scenes (Fig. 7-9)", **run)
    pjobs = physics_jobs(scene_rows, config.physics_per_condition, config.errors, config.seed)
    physics_rows = run_jobs(physics_grasp, pjobs, work / f"physics-{config.errors}-x{physics_key(config.errors)}.jsonl",
                            desc="physics ground truth", **run) if pjobs else []
    # A reused execution is keyed by the grasp and its scene; its ground truth and confidence are this run's.
    physics_rows = [row | {"ground_truth": job.ground_truth, "confidence": job.confidence, "cell": job.cell}
                    for row, job in zip(physics_rows, pjobs)]
    latency_jobs = list(names)
    latency_kwargs = {"pose": (0.65, -0.05, 0.4), "seed": config.seed, "repeats": config.latency_repeats,
                      "explicit": config.explicit}
    # Timed one object after the other in this process: parallel timings would compete for the cores.
    latency_out = run_jobs(run_latency, latency_jobs,
                           work / f"latency-seed{config.seed}-r{config.latency_repeats}-{config.explicit}-x{scene_key()}.jsonl",
                           key=str, kwargs=latency_kwargs, desc="runtimes (one at a time)", progress=progress)
    latency_rows = [row for piece in latency_out for row in piece["rows"]]

    summary = summarize(scene_rows, physics_rows, latency_rows, n_boot=config.n_boot, seed=config.seed)
    table = load_table_one(table_path) if table_path is not None else None
    curves = calibration_curves()

    (out / "scenes.json").write_text(json.dumps(scene_rows) + "\n")
    (out / "physics.json").write_text(json.dumps(physics_rows, indent=0) + "\n")
    (out / "latency.json").write_text(json.dumps(latency_rows, indent=0) + "\n")
    _write_grasps_csv(out / "grasps.csv", scene_rows)
    result = {"config": dc.asdict(config) | {"objects": names}, "summary": summary, "table_one": table,
              "calibration": curves, "paper": PAPER, "n_scenes": len(scene_rows), "n_physics": len(physics_rows),
              "wall_s": round(time.perf_counter() - start, 1), "machine": machine | {"load1": _load1()},
              "command": command}
    return _write_report(out, result, scene_rows, physics_rows)


#: The data files a run writes beside its figures (``render`` reads them back).
DATA_FILES = ["scenes.json", "physics.json", "latency.json", "grasps.csv"]


def _write_report(out: Path, result: dict, scene_rows, physics_rows) -> dict:
    """Every figure, then ``results.json`` (with the files' list) and ``report.md``."""
    from drake_grasp.experiments import reproduce_plots as plots

    files = plots.write_all(out, scene_rows, physics_rows, result["summary"], result["table_one"],
                            result["calibration"])
    result = result | {"files": files + DATA_FILES + ["results.json", "report.md"]}
    (out / "results.json").write_text(json.dumps(result, indent=1, default=_plain) + "\n")
    (out / "report.md").write_text(report_markdown(result))
    return result


def render(out_dir) -> dict:
    """Redraw a finished run's figures and ``report.md`` from the data it saved (nothing is planned, executed
    or timed again): Table I, the calibration curves and the run's facts from ``results.json``, the
    statistics recomputed from ``scenes.json``, ``physics.json`` and ``latency.json``. A committed
    calibration with the same fit as the run's replaces it (adding what the file stores beside the fit,
    e.g. Fig. 5's band); one with another fit does not, since the grasps were scored with the run's.
    For a report whose text or figures changed after a long run.

    Raises
    ------
    FileNotFoundError
        ``out_dir`` holds no finished run.
    """
    out = Path(out_dir)
    try:
        result, scene_rows, physics_rows, latency_rows = (
            json.loads((out / name).read_text()) for name in ("results.json", "scenes.json", "physics.json",
                                                               "latency.json"))
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{out} holds no finished reproduce run ({Path(error.filename).name} is missing)") \
            from None
    cfg = result["config"]
    result["summary"] = summarize(scene_rows, physics_rows, latency_rows, n_boot=cfg["n_boot"], seed=cfg["seed"])
    # The curves the grasps were scored with stay; a committed curve with the same fit only adds what the
    # file stores beside it (its band and test).
    now = calibration_curves()
    for name, curve in now.items():
        was = result["calibration"].get(name)
        if curve is not None and was is not None and curve.get("parameters") == was.get("parameters"):
            result["calibration"][name] = curve
    result["replotted_at"] = _machine()["commit"]
    return _write_report(out, result, scene_rows, physics_rows)


def _write_grasps_csv(path: Path, scene_rows) -> None:
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "object", "condition", "planner", "rank", "source", "confidence", "ground_truth", "width"])
        for r in scene_rows:
            for cell, cr in r.get("cells", {}).items():
                condition, planner = cell.split("/")
                for i in range(cr["n"]):
                    w.writerow([r["key"], r["object"], condition, planner, i, cr["source"][i], cr["confidence"][i],
                                cr["ground_truth"][i], cr["width"][i]])


# ---------------------------------------------------------------------------------------------------
# The report


def _pct(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.0f} %"


def _ms(v) -> str:
    return "n/a" if v is None else (f"{v:.2f} s" if v >= 1 else f"{1e3 * v:.0f} ms")


def _fig5_consequences(fig5: dict | None) -> str:
    """What the committed Fig. 5 curve makes of the ground truth and of the naive planner's 0.9 threshold."""
    from drake_grasp.curves import GraspCalibration
    from drake_grasp.planning.collaborative import NAIVE_THRESHOLD

    p = (fig5 or {}).get("parameters") or {}
    if not all(k in p for k in ("a", "m", "s")):
        return "No Fig. 5 curve is committed; the provisional curve maps the qualities."
    cal = GraspCalibration(p["a"], p["m"], p["s"])
    low, high = float(cal.probability(np.array([1e-9]))[0]), float(cal.a)
    text = f"Our Fig. 5 curve rises from {low:.3f} (q -> 0) to {high:.3f}"
    if high - low < 0.1:
        text += (", so the ground truth is close to that times the weight of the perturbations the metric accepts "
                 "(q > 0); the paper's fell to zero for poor grasps.")
    else:
        text += "."
    if low > NAIVE_THRESHOLD:
        text += (f" The naive planner keeps the top detection's grasps whose Fig. 5 probability exceeds "
                 f"{NAIVE_THRESHOLD}: with this curve that is every grasp of positive quality.")
    return text


def report_markdown(result: dict) -> str:
    """``report.md``: each figure with its numbers beside the paper's, and the protocol differences."""
    s, cfg, paper = result["summary"], result["config"], result["paper"]
    quick = cfg["poses"] == 1 and len(cfg["objects"]) < 25
    lines = [f"# Reproducing Brook, Ciocarlie & Hsiao (ICRA 2011){' -- quick run' if quick else ''}", "",
             f"Command: `{result['command'] or 'drake-grasp reproduce'}`; commit {result['machine']['commit'] or '?'}; "
             f"{result['machine']['cpus']} CPUs, load average {result['machine']['load1']} at the end; "
             f"wall time {result['wall_s']:.0f} s (pieces reused from `work/` are not re-timed).", "",
             f"Objects ({len(cfg['objects'])}): {', '.join(cfg['objects'])}; {cfg['poses']} pose(s) each, seed "
             f"{cfg['seed']}; {result['n_physics']} physics executions under the `{cfg['errors']}` error preset.", ""]
    if quick:
        lines += ["**This is the quick run**: a few objects at one pose. Its figures show that the pipeline works "
                  "and which way the numbers lean, not the paper's statistics; the intervals are wide.", ""]
    elif len(cfg["objects"]) < 25 or cfg["physics_per_condition"] < 300:
        lines += ["**This run is smaller than the full protocol** (the 25 test objects, at least 300 physics "
                  "executions per condition).", ""]
    lines += ["## Fig. 7: confidence against ground truth", "", "![Fig. 7](fig7_confidence_vs_truth.png)", "",
              "| cell | grasps | mean confidence | mean ground truth | Spearman |", "|---|---|---|---|---|"]
    for cell, d in s["fig7"].items():
        sp = "n/a" if d["spearman"] is None else f"{d['spearman']:.2f}"
        mc = "n/a" if d["mean_confidence"] is None else f"{d['mean_confidence']:.3f}"
        mg = "n/a" if d["mean_ground_truth"] is None else f"{d['mean_ground_truth']:.3f}"
        lines.append(f"| {cell} | {d['n']} | {mc} | {mg} | {sp} |")
    lines += ["", "The paper (Fig. 7): the naive planner's grasps all have very high confidence but many fail the "
              "ground truth; the collaborative planner is more cautious and eliminates a large part of the grasps "
              "that would fail.", "",
              "## Fig. 8: choosing a confidence threshold", "", "![Fig. 8](fig8_threshold.png)", "",
              "Fraction of grasps with ground truth >= t among those with confidence >= the threshold:", "",
              "| cell | t | threshold 0.3 | 0.5 | 0.6 | 0.7 | 0.8 | 0.9 |", "|---|---|---|---|---|---|---|---|"]
    th = s["fig8"]["thresholds"]
    for cell, curves in s["fig8"]["cells"].items():
        for t, curve in curves.items():
            vals = [curve[th.index(x)] for x in (0.3, 0.5, 0.6, 0.7, 0.8, 0.9)]
            lines.append(f"| {cell} | {t} | " + " | ".join(_pct(v) for v in vals) + " |")
    lines += ["", "The paper (Fig. 8) shows that a confidence threshold can ensure a high percentage of grasps "
              "exceeding a desired ground-truth probability (its curves are read off the figure, not stated).", "",
              "## Fig. 9: grasps with ground truth >= 0.8 among those with confidence >= 0.6", "",
              "![Fig. 9](fig9_conditions.png)", "",
              "| condition | planner | fraction | 95 % bootstrap over objects | confident grasps | objects |",
              "|---|---|---|---|---|---|"]
    for cell, d in s["fig9"]["cells"].items():
        condition, planner = cell.split("/")
        lines.append(f"| {condition} | {planner} | {_pct(d['value'])} | {_pct(d['low'])}-{_pct(d['high'])} | "
                     f"{d['n']} | {d['n_groups']} |")
    lines += ["", "The paper (Fig. 9, text): the naive planner behaves significantly worse under the novel-object "
              "condition, the collaborative planner's drop is minimal; the collaborative planner with explicit "
              "evaluation throughout gives quite similar results to regression. The figure's bar heights are not "
              "stated in the text. The issue's aim: at least 0.90 for the collaborative planner in both "
              "conditions.", "",
              "### Fig. 9 by the physics ground truth", "",
              "The fraction of returned grasps with confidence >= 0.6 that lift when executed (the free-floating "
              "gripper under the error model), estimated from the stratified physics sample: each executed grasp "
              "weighted by the returned grasps of its ground-truth stratum it stands for; 95 % bootstrap over "
              "objects.", "",
              "| condition | planner | lifted (weighted) | 95 % bootstrap over objects | executed confident grasps | "
              "unweighted | objects |", "|---|---|---|---|---|---|---|"]
    for cell, d in s.get("fig9_physics", {}).get("cells", {}).items():
        condition, planner = cell.split("/")
        lines.append(f"| {condition} | {planner} | {_pct(d['value'])} | {_pct(d['low'])}-{_pct(d['high'])} | "
                     f"{d['n']} of {d['n_executed']} | {_pct(d['unweighted'])} | {d['n_groups']} |")
    lines += ["",
              "### What limits the ground truth", "",
              "Fraction of returned grasps the metric accepts on the true model, for the grasp itself and each "
              "+-1 cm perturbation of Eq. 4 (x approach, y closing, z across the fingers), and the fraction whose "
              "two closing-axis perturbations are both rejected: their ground truth is at most 7/9 = 0.78, below "
              "Fig. 9's 0.8, whatever else holds.", "",
              "| cell | grasp | +x | -x | +y | -y | +z | -z | both +-y rejected |", "|---|---|---|---|---|---|---|---|---|"]
    for cell, d in s["fig7"].items():
        pt = d.get("perturbations") or {}
        if pt.get("n"):
            lines.append(f"| {cell} | " + " | ".join(_pct(v) for v in pt["accepted"]) +
                         f" | {_pct(pt['closing_axis_both_rejected'])} |")
    lines += ["", "The metric checks the approach with the fingers opened to the grasp's width + 1 cm (at most the "
              "PR2's 9 cm), so on objects within about 2 cm of the opening a 1 cm shift along the closing axis puts "
              "a finger into the object.", "", "## The two ground truths", "", "![agreement](physics_agreement.png)", "",
              "| grasps | executions | lifted | mean Eq. 4 ground truth | Brier | AUC | accuracy at 0.5 |",
              "|---|---|---|---|---|---|---|"]
    for label, a in s["agreement"].items():
        if a["n"]:
            auc = "n/a" if not math.isfinite(a["auc"]) else f"{a['auc']:.2f}"
            lines.append(f"| {label} | {a['n']} | {_pct(a['lifted_rate'])} | {a['mean_probability']:.3f} | "
                         f"{a['brier']:.3f} | {auc} | {_pct(a['accuracy'])} |")
        else:
            lines.append(f"| {label} | 0 | | | | | |")
    rt = s["runtime"]
    lines += ["", "## Runtimes", "", "![runtimes](runtimes.png)", "",
              "| | ours, database condition (median / p90) | ours, novel | the paper |", "|---|---|---|---|"]

    def cell(condition, key, stat="median"):
        e = rt.get(condition, {}).get(key)
        return "n/a" if not e else f"{_ms(e['median'])} / {_ms(e['p90'])}"

    lines += [f"| collaborative plan, database by regression | {cell('database', 'plan')} | {cell('novel', 'plan')} | "
              f"{paper['plan_s']} s (average) |",
              f"| of which the cluster's explicit evaluation | {cell('database', 'eval/cluster')} | "
              f"{cell('novel', 'eval/cluster')} | +{paper['explicit_cluster_extra_s']} s when explicit |",
              f"| explicit evaluation everywhere | {cell('database', 'explicit_plan_s')} | "
              f"{cell('novel', 'explicit_plan_s')} | about 10 minutes |"]
    r_all = rt.get("all", {}).get("explicit_ratio_median")
    off = rt.get("offline")
    lines += ["", f"Explicit / regression, median over runs with a trusted detection: "
              f"{'n/a' if r_all is None else f'{r_all:.0f}x'} (the paper: about 600 s / 3.2 s = 190x). "
              f"Load average during the timings: {rt.get('all', {}).get('load1')}."]
    if off:
        lines.append(f"Offline planning per model (`models/database/timings.json`, {off['models']} models, one core): "
                     f"median {off['wall_median_s']:.1f} s wall, at most {off['wall_max_s']:.1f} s (the paper: "
                     f"4 hours per object, {paper['grasps_per_model']} grasps on average).")
    lines += ["", "## Table I (through the station)", ""]
    table = result["table_one"]
    if table:
        lines += ["![Table I](table_one.png)", "", f"From `{Path(table['source']).name}` (a `bench planners` result; "
                  f"errors: {table.get('errors') or 'exact world'}).", "",
                  "| cell | ours | the paper (real PR2) |", "|---|---|---|"]
        for k, v in table["cells"].items():
            ps = paper["table_one"].get(k)
            lo, hi = v["wilson95"]
            lines.append(f"| {k} | {v['successes']}/{v['trials']} ({_pct(v['rate'])}, Wilson {_pct(lo)}-{_pct(hi)}) | "
                         f"{'' if ps is None else f'{ps[0]}/{ps[1]}'} |")
        for c, m in table.get("mcnemar", {}).items():
            lines.append(f"\n{c}: exact McNemar collaborative vs naive: {m['only_a']} only collaborative, "
                         f"{m['only_b']} only naive, p = {m['p_value']:.3g}")
    else:
        lines.append("No `bench planners` result found (run `drake-grasp bench planners`); Table I is not re-plotted.")
    cal = result["calibration"]
    lines += ["", "## Fig. 3 and Fig. 5 (the committed calibrations)", "", "![Fig. 3](fig3_recognition.png) "
              "![Fig. 5](fig5_grasp_quality.png)", ""]
    if cal.get("recognition"):
        r = cal["recognition"]
        lines.append(f"Fig. 3: {r['n_clouds']} clouds of {r['n_objects']} training objects, {r['kind']} "
                     f"{r.get('formula', '')} with {r['parameters']} (the paper: {paper['fig3_clouds']} clouds of "
                     f"{paper['fig3_objects']} objects, 25 score intervals).")
    if cal.get("grasps"):
        g = cal["grasps"]
        lines.append(f"Fig. 5: {g['n_grasps']} executions on {g['n_models']} training models ({g['execution']}), "
                     f"{_pct(g['success_rate'])} lifted; parameters {g['parameters']} (the paper: "
                     f"{paper['fig5_executions']} executions on the real PR2).")
    lines += ["", "## Protocol differences", "",
              "* Simulated scenes, not recorded PR2 clouds: each object alone at a random pose, rendered by the "
              "PR2 head camera model with stereo noise; the ground truth is the simulator's settled pose (the paper "
              "annotated its recorded clouds by hand).",
              "* Ground truth (Eq. 4) is our explicit metric (Ferrari-Canny with pad-coverage and centring "
              "penalties, ray-cast finger closing) with the paper's seven-point perturbation model (+-1 cm along "
              "the grasp's axes, weights 3/9 and 1/9), mapped by our Fig. 5 curve; the paper used GraspIt!'s "
              "energy metric. " + _fig5_consequences(cal.get("grasps")),
              f"* The physics ground truth executes a stratified sample of the returned grasps (both planners "
              f"together, {cfg['physics_per_condition']} per condition) with the free-floating PR2 gripper under "
              f"one draw each of the `{cfg['errors']}` error preset: the camera calibration error moves the grasp "
              "as it would move the perceived object, the friction and the mass are drawn; the arm's encoder "
              "offsets have no counterpart on a floating gripper. The `pr2` preset is the world Table I runs in, "
              "its difficulty calibrated on the naive planner over the training models.",
              "* The cluster representation is always evaluated explicitly in our planner (as in the paper's "
              "simulated tests); there is no regression over cluster grasps, so the paper's +2.3 s is compared "
              "with our cluster evaluation's share of the plan.",
              f"* Explicit evaluation everywhere is timed `{cfg['explicit']}` by the latency benchmark "
              "(`sampled`: the explicit metric's per-grasp time on each trusted model times the pooled grasps, "
              "an extrapolation from measured rates). " + (
                  "Fig. 9's condition 'collaborative with explicit evaluation throughout' is the "
                  f"`{EXPLICIT_PLANNER}` row (every detected model evaluated with the explicit metric, the "
                  "combiner's exact pruning kept)." if cfg.get("explicit_planner") else
                  "Fig. 9's condition 'collaborative with explicit evaluation throughout' was not run "
                  "(`--explicit-planner`; seconds to minutes per object)."),
              "* Runtimes on the shared 2-vCPU VM, each object at the latency benchmark's default pose.", "",
              "## Files", "", ", ".join(f"`{f}`" for f in result["files"]), ""]
    return "\n".join(lines)
