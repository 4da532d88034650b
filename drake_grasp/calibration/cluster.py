"""Calibrating the cluster planner's score (the procedure of the paper's Fig. 5), and evaluating the
cluster-only pipeline.

**Calibration** (:func:`run_cluster_calibration`): render the training models
(``object_models.train_set()``, never the 25 test models) at random poses with the real scene (head
camera, stereo noise, segmenter), plan cluster grasps on the object's cluster, and execute several
distinct grasps per scene with the PR2 through the station (:func:`~drake_grasp.station.execute_grasps`),
**one grasp per execution** so each outcome belongs to a known score. Per scene the planner's best
grasp is tried first, then one grasp drawn from each stratum of the remaining scores (seeded), so the
data spread over the score range. A grasp the IK filter finds infeasible is not an execution: it is
recorded apart (``ik_infeasible``) and the next one is tried, until ``executions_per_scene`` grasps
have been executed or ``max_tries_per_scene`` tried.

The scores are binned (equal-width intervals), the success fraction per bin gets a 95% bootstrap
interval (``scipy.stats.bootstrap``, seeded), and a capped logistic
P(s) = k / (1 + exp(-(s - s0) / w)) is fitted by maximum likelihood on the individual outcomes
(``scipy.optimize``); its 95% band comes from refitting seeded bootstrap resamples of the executions.
``models/calibration/cluster.json`` gets the parameters, the binned data, every execution and how it
was made; ``cluster.png`` the plot. Until that file exists the planner uses the original's sigmoid
(centred at 50, 0.95 at 200).

Executions take ~10 s each: results are appended to a JSON-lines file as scenes finish (an
interrupted run resumes where it stopped), progress is shown with tqdm, and scenes can be spread over
``dask.distributed`` workers (a local cluster by default, or a scheduler address).

**Benchmark**: :func:`benchmark_planner` (planning time per rendered cluster, explicit evaluation time of
1,000 grasps). The cluster planner's pipeline on the test set runs through the station:
``drake-grasp bench cluster-pipeline`` (:mod:`drake_grasp.experiments.planners`).
"""

from __future__ import annotations

import dataclasses as dc
import datetime
import hashlib
import json
import math
import os
import platform
import subprocess
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy import optimize, stats

from drake_grasp import paths
from drake_grasp.experiments.trials import SceneJob, execution_key, make_jobs

#: Version of the result rows; bump when their meaning changes (old rows are then ignored).
ROW_VERSION = 1
#: Default number of score intervals in the plot and the JSON.
N_BINS = 12


# ---------------------------------------------------------------------------------------------------
# Jobs


def planner_key(params=None) -> str:
    """Identity of the planner's parameters and score version (result files are keyed by it)."""
    from drake_grasp.planning.cluster import SCORE_VERSION, ClusterPlannerParams

    params = params if params is not None else ClusterPlannerParams()
    text = json.dumps([SCORE_VERSION, dc.asdict(params)], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def grasp_order(raw_scores: np.ndarray, n_strata: int, rng: np.random.Generator) -> np.ndarray:
    """Order in which a scene's grasps are tried: the best, then one random grasp from each of
    ``n_strata`` score strata of the rest (best stratum first), then the remaining ones at random.

    Parameters
    ----------
    raw_scores : (N,) scores sorted in decreasing order (the plan's order).
    n_strata : strata of the remaining grasps.
    rng : seeded generator.

    Returns
    -------
    (N,) a permutation of the indices.
    """
    n = len(raw_scores)
    if n == 0:
        return np.zeros(0, int)
    rest = np.arange(1, n)
    first = [0]
    if len(rest) and n_strata > 0:
        for stratum in np.array_split(rest, min(n_strata, len(rest))):
            first.append(int(rng.choice(stratum)))
    left = np.setdiff1d(np.arange(n), first)
    return np.concatenate([np.array(first, int), rng.permutation(left)])


def process_scene(job: SceneJob, *, executions_per_scene: int = 3, max_tries_per_scene: int = 8) -> dict:
    """Perceive and plan one scene through the station, then execute its chosen grasps one at a time.

    Returns
    -------
    dict: a JSON-ready result row with ``executions`` (each: ``rank``, ``raw_score``, ``kind``,
    ``confidence`` at planning time, ``success``, ``reason``, ``lift_height``, ``wall_s``) and
    ``ik_infeasible`` (``rank``, ``raw_score``, ``kind``, ``reason``).
    """
    from drake_grasp.core import GraspSet
    from drake_grasp.perception.segmentation import nearest_cluster
    from drake_grasp.reports import pose_summary
    from drake_grasp.station import build_station, execute_grasps, observe

    start = time.perf_counter()
    scenario = job.scenario()
    station = build_station(scenario, planner="cluster")
    _, context = observe(station)
    scene_plan = station.plan(context)
    target = nearest_cluster(station.segmentation(context), (job.x, job.y))
    plan = scene_plan.per_object[target] if target is not None else None
    grasps = plan.grasps if plan is not None else GraspSet.empty()
    row = {
        "v": ROW_VERSION, "key": job.key, "object": job.name, "index": job.index, "x": job.x, "y": job.y,
        "yaw": job.yaw, "seed": job.seed, "true_pose": pose_summary(station.object_poses(context)[0]),
        "n_grasps": int(len(grasps)), "reason": plan.reason if plan is not None else scene_plan.reason,
        "plan_s": round(scene_plan.plan_s, 4), "executions": [], "ik_infeasible": [],
    }
    if plan is None:
        row["wall_s"] = round(time.perf_counter() - start, 2)
        return row
    rng = np.random.default_rng([job.seed, job.index, 7])
    order = grasp_order(plan.raw_scores, executions_per_scene - 1, rng)
    for i in order[:max_tries_per_scene]:
        if len(row["executions"]) >= executions_per_scene:
            break
        g = grasps[int(i)]
        t0 = time.perf_counter()
        report = execute_grasps(scenario, g)
        base = {"rank": int(i), "raw_score": round(float(plan.raw_scores[i]), 4), "kind": str(plan.kinds[i]),
                "confidence": round(float(g.confidence[0]), 5)}
        if not report.attempts:
            reason = report.left[0]["reason"] if report.left else report.reason
            row["ik_infeasible"].append({**base, "reason": reason})
            continue
        (attempt,) = report.attempts
        row["executions"].append({
            **base, "success": bool(attempt.success), "reason": attempt.reason, "lift_height": attempt.lift_height,
            "held": attempt.held, "collision": attempt.collision, "wall_s": round(time.perf_counter() - t0, 2),
        })
    row["wall_s"] = round(time.perf_counter() - start, 2)
    return row


# ---------------------------------------------------------------------------------------------------
# Running jobs (resumable, optionally distributed)


def _current_row(row: dict) -> bool:
    """A saved row of this :data:`ROW_VERSION` (rows without a version, e.g. the planner comparison's,
    count as current)."""
    return row.get("v", ROW_VERSION) == ROW_VERSION


def _read_rows(path: Path) -> dict[str, dict]:
    from drake_grasp.jobs import read_results

    return read_results(path, reuse=_current_row)


def _jsonable_call(function, job, **kwargs) -> dict:
    return _jsonable(function(job, **kwargs))


def run_jobs(jobs: Sequence, results_path: Path, function, *, workers: int = 1, scheduler: str | None = None,
             progress: bool = True, desc: str = "scenes", **kwargs) -> list[dict]:
    """Run ``function(job, **kwargs)`` for jobs not yet in ``results_path`` (JSON lines, appended as
    results arrive); return the rows of every job in job order (:func:`drake_grasp.jobs.run_jobs`).

    Parameters
    ----------
    jobs : objects with a ``key``.
    results_path : result rows; rows already there (of this :data:`ROW_VERSION`) are reused (resume).
    function : a picklable module-level function returning a JSON-ready dict with ``key``.
    workers : local processes (<= 1: run here, no dask); ignored with ``scheduler``.
    scheduler : address of a running dask.distributed scheduler instead of a local cluster.

    Raises
    ------
    drake_grasp.jobs.JobError
        After the other jobs have finished and been saved, if some jobs raised.
    """
    import functools

    from drake_grasp import jobs as runner

    return runner.run_jobs(functools.partial(_jsonable_call, function), jobs, results_path, kwargs=kwargs,
                           reuse=_current_row, workers=workers, scheduler=scheduler, progress=progress, desc=desc)


# ---------------------------------------------------------------------------------------------------
# Fitting


def logistic(s, k: float, s0: float, w: float) -> np.ndarray:
    """k / (1 + exp(-(s - s0) / w))."""
    z = np.clip(-(np.asarray(s, float) - s0) / w, -60.0, 60.0)
    return k / (1.0 + np.exp(z))


def fit_logistic(scores: np.ndarray, success: np.ndarray, start: tuple | None = None) -> dict:
    """Maximum-likelihood capped logistic on individual outcomes.

    The cap k is in [0.05, 1], the width w in [1, 1000] (score units), s0 within 500 of the data.

    Returns
    -------
    dict with ``k``, ``s0``, ``w``, ``log_loss`` (mean negative log-likelihood) and ``converged``.
    """
    s = np.asarray(scores, float)
    y = np.asarray(success, float)
    lo, hi = float(s.min()), float(s.max())

    def nll(theta):
        """Mean negative log-likelihood and its gradient (analytic: the fit runs inside bootstraps)."""
        k, s0, w = theta
        u = np.clip((s - s0) / w, -60.0, 60.0)
        sig = 1.0 / (1.0 + np.exp(-u))
        p = np.clip(k * sig, 1e-9, 1 - 1e-9)
        dl_dp = -(y / p - (1 - y) / (1 - p)) / len(s)
        dsig = k * sig * (1 - sig)
        grad = np.array([np.sum(dl_dp * sig), np.sum(dl_dp * dsig * (-1.0 / w)), np.sum(dl_dp * dsig * (-u / w))])
        return -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)), grad

    bounds = [(0.05, 1.0), (lo - 500.0, hi + 500.0), (1.0, 1000.0)]
    starts = [start] if start is not None else [(0.95, float(np.median(s)), 30.0), (0.99, 50.0, 50.0),
                                                  (0.8, lo, 100.0)]
    best = None
    for x0 in starts:
        x0 = [float(np.clip(v, b[0], b[1])) for v, b in zip(x0, bounds)]
        res = optimize.minimize(nll, x0, method="L-BFGS-B", jac=True, bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    k, s0, w = (float(v) for v in best.x)
    return {"k": k, "s0": s0, "w": w, "log_loss": float(best.fun), "converged": bool(best.success)}


def binned(scores: np.ndarray, success: np.ndarray, n_bins: int = N_BINS, seed: int = 0,
           min_count: int = 1) -> dict:
    """Equal-width score bins: count, successes, fraction and a 95% bootstrap interval of the fraction.

    Bins where every outcome is equal get the interval of that single value widened to the rule of
    three (a bootstrap of identical values has no spread).
    """
    s = np.asarray(scores, float)
    y = np.asarray(success, bool)
    edges = np.linspace(s.min(), s.max(), n_bins + 1) if len(s) else np.linspace(0, 1, n_bins + 1)
    idx = np.clip(np.digitize(s, edges[1:-1]), 0, n_bins - 1)
    out = {k: [] for k in ("centre", "mean_score", "n", "n_success", "fraction", "ci95_low", "ci95_high")}
    out["edges"] = edges.tolist()
    rng = np.random.default_rng(seed)
    for b in range(n_bins):
        yb = y[idx == b].astype(float)
        n = len(yb)
        out["centre"].append(float((edges[b] + edges[b + 1]) / 2))
        out["mean_score"].append(float(s[idx == b].mean()) if n else None)
        out["n"].append(int(n))
        out["n_success"].append(int(yb.sum()))
        if n < min_count or n == 0:
            out["fraction"].append(None)
            out["ci95_low"].append(None)
            out["ci95_high"].append(None)
            continue
        frac = float(yb.mean())
        out["fraction"].append(frac)
        if np.all(yb == yb[0]):
            # Rule of three: with n equal outcomes the 95% bound on the other outcome is ~3/n.
            low, high = (max(0.0, 1 - 3 / n), 1.0) if yb[0] == 1 else (0.0, min(1.0, 3 / n))
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ci = stats.bootstrap((yb,), np.mean, confidence_level=0.95, n_resamples=2000,
                                     method="percentile", random_state=rng).confidence_interval
            low, high = float(ci.low), float(ci.high)
        out["ci95_low"].append(low)
        out["ci95_high"].append(high)
    return out


def analyse(rows: list[dict], *, n_bins: int = N_BINS, n_boot: int = 300, seed: int = 0) -> dict:
    """Fit the calibration to the executions of ``rows``.

    Returns
    -------
    dict: ``scores``, ``success`` (arrays), ``fit`` (k, s0, w, log_loss), ``bins``, ``band`` (score grid
    and the 2.5 / 97.5 percentiles of refitted curves), ``counts``.
    """
    ex = [e for r in rows for e in r.get("executions", [])]
    scores = np.array([e["raw_score"] for e in ex], float)
    success = np.array([e["success"] for e in ex], bool)
    n_ik = sum(len(r.get("ik_infeasible", [])) for r in rows)
    counts = {"scenes": len(rows), "executions": len(ex), "successes": int(success.sum()),
              "ik_infeasible": n_ik, "scenes_without_grasp": sum(1 for r in rows if not r.get("n_grasps"))}
    if len(ex) < 5 or success.all() or not success.any():
        raise ValueError(f"not enough varied executions to fit a curve: {counts}")
    fit = fit_logistic(scores, success)
    grid = np.linspace(min(0.0, scores.min()), max(300.0, scores.max()), 121)
    rng = np.random.default_rng(seed)
    curves = []
    for _ in range(n_boot):
        i = rng.integers(0, len(scores), len(scores))
        if success[i].all() or not success[i].any():
            continue
        f = fit_logistic(scores[i], success[i], start=(fit["k"], fit["s0"], fit["w"]))
        curves.append(logistic(grid, f["k"], f["s0"], f["w"]))
    curves = np.array(curves)
    band = {"score": grid.tolist(), "low": np.percentile(curves, 2.5, axis=0).tolist(),
            "high": np.percentile(curves, 97.5, axis=0).tolist(), "n_resamples": int(len(curves))}
    base_rate = float(success.mean())
    constant_loss = -float(base_rate * math.log(base_rate) + (1 - base_rate) * math.log(1 - base_rate))
    by_kind = {}
    for kind in sorted({e["kind"] for e in ex}):
        sel = np.array([e["kind"] == kind for e in ex])
        by_kind[kind] = {"executions": int(sel.sum()), "success_rate": float(success[sel].mean())}
    reasons = {}
    for e in ex:
        if not e["success"]:
            reasons[e["reason"]] = reasons.get(e["reason"], 0) + 1
    return {"scores": scores, "success": success, "fit": fit, "bins": binned(scores, success, n_bins, seed),
            "band": band, "counts": counts, "base_rate": base_rate, "constant_log_loss": constant_loss,
            "by_kind": by_kind, "failure_reasons": reasons}


def plot_calibration(result: dict, path) -> None:
    """The calibration figure: binned success fraction (95% bootstrap bars), the fit and its 95% band,
    the original's sigmoid, and the score histogram by outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drake_grasp.curves import CLUSTER_FALLBACK as FALLBACK_CALIBRATION

    fig, (ax, hx) = plt.subplots(2, 1, figsize=(7.5, 7.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    bins, band, fit = result["bins"], result["band"], result["fit"]
    grid = np.asarray(band["score"])
    ax.fill_between(grid, band["low"], band["high"], color="0.85", label="fit: 95% bootstrap band")
    ax.plot(grid, logistic(grid, fit["k"], fit["s0"], fit["w"]), "k-", lw=2,
            label=f"fit: {fit['k']:.2f} / (1 + exp(-(s - {fit['s0']:.0f}) / {fit['w']:.0f}))")
    ax.plot(grid, FALLBACK_CALIBRATION.probability(grid), "k--", lw=1, label="original: sigmoid at 50")
    ok = [i for i, f in enumerate(bins["fraction"]) if f is not None]
    x = np.array([bins["mean_score"][i] for i in ok])
    y = np.array([bins["fraction"][i] for i in ok])
    lo = y - np.array([bins["ci95_low"][i] for i in ok])
    hi = np.array([bins["ci95_high"][i] for i in ok]) - y
    ax.errorbar(x, y, yerr=[lo, hi], fmt="o", color="tab:blue", capsize=3,
                label="executions: fraction lifted per bin (95% bootstrap)")
    for xi, yi, i in zip(x, y, ok):
        ax.annotate(str(bins["n"][i]), (xi, yi), textcoords="offset points", xytext=(5, -12), fontsize=7,
                    color="tab:blue")
    c = result["counts"]
    ax.set_title(f"Cluster planner score -> P(success): {c['executions']} executions in physics, "
                 f"{c['scenes']} scenes", fontsize=10)
    ax.set_ylabel("P(success)")
    ax.set_ylim(-0.02, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    s, yy = result["scores"], result["success"]
    edges = np.asarray(bins["edges"])
    hx.hist([s[yy], s[~yy]], bins=edges, stacked=True, color=["tab:green", "tab:red"], label=["lifted", "failed"])
    hx.set_xlabel("raw cluster score")
    hx.set_ylabel("executions")
    hx.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------
# The calibration run


def _errors_tag(errors) -> str:
    """A short name of a non-exact error model for file names and job keys ("" for exact or None); the
    planner and the execution have their own keys in the file name."""
    from drake_grasp.errors import error_model_key
    from drake_grasp.scenario import ErrorModel

    if errors is None or dc.replace(errors, seed=0) == ErrorModel():
        return ""
    return error_model_key(errors)


def default_work_dir() -> Path:
    return paths.cache_dir() / "cluster_calibration"


def run_cluster_calibration(
    *, scenes_per_object: int = 2, names: Sequence[str] | None = None, seed: int = 0, workers: int = 1,
    scheduler: str | None = None, out_dir: Path | None = None, work_dir: Path | None = None,
    executions_per_scene: int = 3, max_tries_per_scene: int = 8, min_executions: int = 300,
    n_bins: int = N_BINS, progress: bool = True, analyse_only: bool = False, errors=None,
) -> dict:
    """Execute cluster grasps on the training models in physics and fit score -> P(success).

    Parameters
    ----------
    scenes_per_object : random poses per training model (2 x 62 models = 124 scenes by default).
    names : models (default ``object_models.train_set()``; test-set models are refused).
    seed : poses, stereo noise and the choice of grasps.
    workers : local worker processes (dask.distributed when > 1).
    scheduler : address of a dask scheduler to use instead.
    out_dir : where ``cluster.json`` and ``cluster.png`` go (default ``models/calibration``).
    work_dir : resumable per-scene results (default ``paths.cache_dir() / 'cluster_calibration'``),
        keyed by the seed and the planner's parameters.
    executions_per_scene, max_tries_per_scene : grasps executed per scene, and tried at most
        (IK-infeasible ones are not executions).
    min_executions : warn when the data hold fewer executions.
    n_bins : score intervals in the plot.
    analyse_only : fit and write from the scenes already in ``work_dir`` without running more (e.g. to
        write a curve from a run that was stopped).
    errors : the world's :class:`~drake_grasp.scenario.ErrorModel` (default: exact). Each scene draws its
        own errors from its seed; perception and execution both see them, the planner is never told.

    Scenes run in a seeded random order, so a partial run is a representative sample.

    Returns
    -------
    dict: ``json`` and ``png`` paths and a ``summary`` (counts, parameters, log loss, success by kind).
    """
    from drake_grasp.objects import models as object_models
    from drake_grasp.planning.cluster import ClusterPlannerParams
    from drake_grasp.curves import cluster_calibration_path as calibration_path

    names = sorted(names) if names is not None else object_models.train_set()
    test = set(object_models.test_set())
    if test & set(names):
        raise ValueError(f"test-set models must not be used for calibration: {sorted(test & set(names))}")
    if scenes_per_object < 1 or executions_per_scene < 1:
        raise ValueError("scenes_per_object and executions_per_scene must be at least 1")
    work = Path(work_dir) if work_dir is not None else default_work_dir()
    key = planner_key()
    errors_tag = _errors_tag(errors)
    results_path = work / (f"rows-seed{seed}-{key}-x{execution_key()}-e{executions_per_scene}"
                           + (f"-{errors_tag}" if errors_tag else "") + ".jsonl")
    jobs = make_jobs(names, scenes_per_object, seed)
    if errors_tag:
        jobs = [dc.replace(job, errors=errors, tag=errors_tag) for job in jobs]
    jobs = [jobs[i] for i in np.random.default_rng(seed).permutation(len(jobs))]
    start = time.perf_counter()
    if analyse_only:
        done = _read_rows(results_path)
        rows = [done[j.key] for j in jobs if j.key in done]
    else:
        rows = run_jobs(jobs, results_path, process_scene, workers=workers, scheduler=scheduler,
                        progress=progress, desc="calibration scenes", executions_per_scene=executions_per_scene,
                        max_tries_per_scene=max_tries_per_scene)
    elapsed = time.perf_counter() - start
    result = analyse(rows, n_bins=n_bins, seed=seed)
    if result["counts"]["executions"] < min_executions:
        warnings.warn(f"only {result['counts']['executions']} executions (wanted {min_executions})")
    out = Path(out_dir) if out_dir is not None else calibration_path().parent
    out.mkdir(parents=True, exist_ok=True)
    made = {
        "function": "drake_grasp.calibration.cluster.run_cluster_calibration",
        "command": "drake-grasp calibrate cluster",
        "arguments": {"scenes_per_object": scenes_per_object, "seed": seed, "executions_per_scene":
                      executions_per_scene, "max_tries_per_scene": max_tries_per_scene, "n_bins": n_bins,
                      "objects": names, "errors": dc.asdict(errors) if errors is not None else None},
        "procedure": (
            "each scene: default scenario with one training model at a random pose (bench_scene.random_poses), "
            "settled, rendered by the head camera with stereo noise, segmented; cluster grasps planned on the "
            "cluster nearest the placement; the best grasp, then one random grasp per score stratum of the "
            "rest, executed one per execute_grasps call (PR2, hydroelastic physics); IK-infeasible grasps are "
            "recorded under ik_infeasible and not counted as executions"),
        "success": "execution.judge_outcome: object lifted >= 5 cm, moved to the side and held at the end",
        "planner_parameters": dc.asdict(ClusterPlannerParams()),
        "planner_key": key,
        "execution_key": execution_key(),
        "git_commit": _git_commit(),
        "git_commit_note": ("the commit this file was written at; the execution rows are keyed by planner_key "
                            "(planner parameters and SCORE_VERSION), which any score change alters, and by execution_key (PR2 "
                            "model files, executive timing, IK parameters, grip force, default scenario)"),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "wall_time_s_this_run": round(elapsed, 1),
        "analyse_only": analyse_only,
        "scene_wall_s_total": round(sum(r.get("wall_s", 0.0) for r in rows), 1),
        "workers": workers,
        "n_jobs": len(jobs),
        "n_scenes_done": len(rows),
    }
    doc = calibration_document(result, rows, made)
    json_path = out / "cluster.json"
    tmp = json_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, json_path)
    png_path = out / "cluster.png"
    plot_calibration(result, png_path)
    summary = {**result["counts"], "parameters": {k: result["fit"][k] for k in ("k", "s0", "w")},
               "log_loss": result["fit"]["log_loss"], "constant_log_loss": result["constant_log_loss"],
               "base_rate": result["base_rate"], "by_kind": result["by_kind"],
               "failure_reasons": result["failure_reasons"]}
    return {"json": str(json_path), "png": str(png_path), "summary": _jsonable(summary)}


def calibration_document(result: dict, rows: list[dict], made: dict) -> dict:
    """The JSON written to ``models/calibration/cluster.json``."""
    fit = result["fit"]
    keep = ("object", "index", "seed", "x", "y", "yaw", "true_pose", "n_grasps", "reason", "executions",
            "ik_infeasible")
    return _jsonable({
        "format": 1,
        "description": ("Cluster planner raw score -> probability that executing the grasp with the PR2 in "
                        "physics lifts the object (paper Fig. 5 procedure applied to the cluster planner)."),
        "kind": "logistic",
        "formula": "P(s) = k / (1 + exp(-(s - s0) / w))",
        "parameters": {"k": fit["k"], "s0": fit["s0"], "w": fit["w"]},
        "fit": fit,
        "constant_log_loss": result["constant_log_loss"],
        "base_rate": result["base_rate"],
        "counts": result["counts"],
        "by_kind": result["by_kind"],
        "failure_reasons": result["failure_reasons"],
        "bins": result["bins"],
        "band95": result["band"],
        "made_by": made,
        "data": [{k: r.get(k) for k in keep} for r in rows],
    })


# ---------------------------------------------------------------------------------------------------
# Evaluation on the test set


def render_clusters(names: Sequence[str], seed: int = 0, work_dir: Path | None = None) -> dict:
    """Render each model at its :func:`make_jobs` pose and keep its cluster (cached as ``.npz``).

    Returns
    -------
    dict name -> (Cluster, TablePlane), for the models that gave a cluster.
    """
    from drake_grasp.perception.segmentation import Cluster, TablePlane, nearest_cluster
    from drake_grasp.station import look

    work = Path(work_dir) if work_dir is not None else paths.cache_dir() / "cluster_evaluation" / "clusters"
    work.mkdir(parents=True, exist_ok=True)
    out = {}
    for job in make_jobs(names, 1, seed):
        path = work / f"{job.name}-{job.seed}.npz"
        if not path.is_file():
            obs, _, _ = look(job.scenario())
            seg = obs.segmentation
            if not seg.clusters:
                continue
            c = seg.clusters[nearest_cluster(seg, (job.x, job.y))]
            np.savez(path, points=c.points, centroid=c.centroid, X_WB=c.X_WB, extents=c.extents,
                     normal=seg.table.normal, offset=seg.table.offset)
        with np.load(path) as d:
            out[job.name] = (Cluster(d["points"], d["centroid"], d["X_WB"], d["extents"]),
                             TablePlane(d["normal"], float(d["offset"]), np.zeros((0, 2)), 0))
    return out


def random_grasps_near(cluster, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) grasps with positions uniform in the cluster's box grown by 3 cm and uniformly random
    orientations (scipy's ``Rotation.random``): a stand-in for other planners' proposals."""
    from scipy.spatial.transform import Rotation

    a, b, h = cluster.extents
    X_WB = np.asarray(cluster.X_WB)
    local = rng.uniform([-a / 2 - 0.03, -b / 2 - 0.03, 0.0], [a / 2 + 0.03, b / 2 + 0.03, h + 0.03], (n, 3))
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    X[:, :3, 3] = local @ X_WB[:3, :3].T + X_WB[:3, 3]
    return X


def grasps_near_plan(X_planned: np.ndarray, n: int, rng: np.random.Generator, *, sigma_p: float = 0.005,
                     sigma_deg: float = 8.0) -> np.ndarray:
    """(n, 4, 4) planned grasps (drawn with replacement) moved by N(0, sigma_p) per axis and turned by
    N(0, sigma_deg) about a random axis: plausible proposals of another representation, most of which
    survive the evaluation's cheap rejection test (unlike :func:`random_grasps_near`)."""
    from scipy.spatial.transform import Rotation

    X = np.asarray(X_planned, float)[rng.integers(0, len(X_planned), n)].copy()
    turn = Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(sigma_deg), (n, 3)))
    X[:, :3, :3] = turn.as_matrix() @ X[:, :3, :3]
    X[:, :3, 3] += rng.normal(0.0, sigma_p, (n, 3))
    return X


def benchmark_planner(names: Sequence[str] | None = None, seed: int = 0, *, n_eval: int = 1000,
                      repeats: int = 7, work_dir: Path | None = None) -> dict:
    """Time the planner on rendered clusters of the test models and the explicit evaluation of
    ``n_eval`` grasps per cluster: random grasps around the cluster (:func:`random_grasps_near`, most
    of them in collision), and planned grasps moved a little (:func:`grasps_near_plan`, most of them
    plausible, the harder case).

    Each measurement is repeated ``repeats`` times after a warm-up; the median and the minimum of the
    wall time and of the process CPU time are kept (on a shared machine the minimum is the least
    disturbed by other processes). The load average is recorded with the results.

    Returns
    -------
    dict: ``summary`` (medians over the clusters of each per-cluster statistic, in ms) and ``rows``.
    """
    from drake_grasp.objects import models as object_models
    from drake_grasp.planning.cluster import evaluate_on_cluster, plan_cluster_grasps
    from drake_grasp.curves import load_cluster_calibration as load_calibration

    names = list(names) if names is not None else object_models.test_set()
    clusters = render_clusters(names, seed, work_dir)
    calibration = load_calibration(warn=False)
    rows = []
    load_before = os.getloadavg()

    def timed(fn) -> dict:
        wall, cpu = [], []
        fn()  # warm-up
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall.append(1000 * (time.perf_counter() - t0))
            cpu.append(1000 * (time.process_time() - c0))
        return {"wall_median": float(np.median(wall)), "wall_min": float(np.min(wall)),
                "cpu_median": float(np.median(cpu)), "cpu_min": float(np.min(cpu))}

    for name, (cluster, table) in clusters.items():
        rng = np.random.default_rng([seed, len(rows)])
        X = random_grasps_near(cluster, n_eval, rng)
        plan = plan_cluster_grasps(cluster, table, calibration=calibration)
        X_near = grasps_near_plan(plan.grasps.X, n_eval, rng) if len(plan.grasps) else X
        rows.append({
            "object": name, "n_points": cluster.n_points, "n_candidates": plan.n_candidates,
            "n_grasps": len(plan.grasps),
            "plan_ms": timed(lambda: plan_cluster_grasps(cluster, table, calibration=calibration)),
            "eval_ms": timed(lambda: evaluate_on_cluster(X, cluster, table, calibration=calibration)),
            "eval_advance_ms": timed(lambda: evaluate_on_cluster(X, cluster, table, advance=True,
                                                                 calibration=calibration)),
            "eval_near_plan_ms": timed(lambda: evaluate_on_cluster(X_near, cluster, table, calibration=calibration)),
            "near_plan_accepted": int((evaluate_on_cluster(X_near, cluster, table, calibration=calibration) > 0).sum()),
        })
    summary = {"clusters": len(rows), "n_eval": n_eval, "repeats": repeats,
               "median_n_points": float(np.median([r["n_points"] for r in rows])) if rows else None,
               "load_average_before": [round(v, 2) for v in load_before],
               "load_average_after": [round(v, 2) for v in os.getloadavg()]}
    for key in ("plan_ms", "eval_ms", "eval_advance_ms", "eval_near_plan_ms"):
        for stat in ("wall_median", "wall_min", "cpu_median", "cpu_min"):
            summary[f"{key}_{stat}"] = float(np.median([r[key][stat] for r in rows])) if rows else None
    summary["max_plan_ms_wall_median"] = float(max(r["plan_ms"]["wall_median"] for r in rows)) if rows else None
    return _jsonable({"summary": summary, "rows": rows})


# ---------------------------------------------------------------------------------------------------
# Helpers


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return None if not math.isfinite(v) else round(v, 9)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


# ---------------------------------------------------------------------------------------------------
