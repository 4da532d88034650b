"""Calibrating recognition scores (paper Fig. 3) and evaluating the recognizer.

**Calibration** (:func:`run_recognition_calibration`): render many clouds of the training models
(``object_models.train_set()``, never the 25 test models) at random poses with the real scene (head
camera, stereo noise, segmenter), recognise each cluster twice, and fit the probability that the top
detection names the right model as a function of its raw score.

* *Database condition*: the full database. The top detection is **correct** when its model is the
  true model (the paper: "object model correctly identified"; its pose is then approximately right
  for this detector).
* *Novel condition*: the true model is excluded, so by that definition no detection can be correct:
  the top detection is recorded as an **incorrect** hypothesis (and whether it is a same-class
  sibling is recorded too).

Each cloud thus contributes two results, one per condition, and both enter the fit: the curve is
P(the top detection names the right model | score) for a robot that meets database and novel
objects equally often, which is the paper's experimental protocol (Table I: every object in both
conditions). This choice matters. In the database condition alone the wrong top detections are
mostly near-identical siblings or small objects that fit *inside* a larger model, which score as
well as the right ones, so P would be a flat ~0.93 whatever the score: the combiner (Eq. 5-6)
would trust a novel object's best stand-in as much as the object itself. What the score does
measure is whether the object is in the database at all (novel objects fit worse), and pooling
the conditions puts exactly that into the curve. The database-only fit is recorded as well
(``database_only``), and ``include_novel=False`` commits it instead.

Raw scores are binned into 25 equal-width intervals, the fraction correct and its 95% Clopper-Pearson
interval are computed per bin, and two analytic models are fitted by maximum likelihood on the
individual outcomes (scipy.optimize): a capped logistic P = k / (1 + exp((s - s0) / w)), and the
original's two Gaussians P = k p_c / (p_c + p_i). A random quarter of the clouds (both results of
each) is held out of the fit; the form with the lower 5-fold cross-validated log loss on the other clouds is
fitted to them and written to
``models/calibration/recognition.json`` (with both parameter sets, the binned data, the per-cloud
results and how they were made) and plotted to ``recognition.png``, with its expected calibration
error (10 probability bins) on the held-out clouds. As a harder check the same fit is repeated with a
quarter of the *objects* held out instead (``holdout_by_object``).

Rendering is the slow part (~0.5-1 s per cloud): results are appended to a JSON-lines file in the
cache as they arrive, so an interrupted run resumes where it stopped; work can be spread over
``dask.distributed`` workers (a local cluster by default, or a scheduler address).

**Evaluation** (:func:`evaluate_recognition`): top-1 / top-5 accuracy on the test models at random
poses, the novel-condition sibling rate, recognition time, field memory and the calibration error of
the committed curve on those clouds.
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
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy import optimize, stats

from drake_grasp import paths
from drake_grasp.experiments.trials import SceneJob, make_jobs as make_scene_jobs

#: Default number of score intervals (the paper's 25).
N_BINS = 25
#: Version of the per-cloud result rows; bump when their meaning changes (old rows are then ignored).
ROW_VERSION = 1


# ---------------------------------------------------------------------------------------------------
# Clouds


def synthetic_view_cluster(
    mesh, x: float, y: float, yaw: float, *, table_height: float = 0.72,
    viewpoint: Sequence[float] = (0.07, 0.0, 1.54), noise: float = 0.001, seed: int = 0,
    voxel_size: float = 0.003, above_table: float = 0.012, width_px: int = 640, height_px: int = 480,
    fov_deg: float = 45.0,
) -> np.ndarray:
    """A clean partial view of a model standing on the table, without the scene or the segmenter.

    Rays from ``viewpoint`` through a pinhole image centred on the object are cast against the mesh
    (open3d ray casting, so only the visible surface is hit, self-occlusion included), the hits get
    Gaussian noise along their rays, are voxel-downsampled like the segmenter does, and points within
    ``above_table`` of the table are dropped (the segmenter's table margin).

    Parameters
    ----------
    mesh : trimesh in the object frame O.
    x, y, yaw : pose of O on the table (world frame).
    table_height : world z of the table top.
    viewpoint : camera position (world).
    noise : standard deviation of the depth noise (m).
    seed : noise seed.
    voxel_size, above_table : as the segmenter's.
    width_px, height_px, fov_deg : the pinhole image.

    Returns
    -------
    (N, 3) world points sorted lexicographically.
    """
    import open3d as o3d

    c, s = math.cos(yaw), math.sin(yaw)
    X_WO = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, table_height], [0, 0, 0, 1.0]])
    vertices = np.asarray(mesh.vertices) @ X_WO[:3, :3].T + X_WO[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), np.asarray(mesh.faces, np.uint32))
    centre = [x, y, table_height + 0.5 * float(np.ptp(vertices[:, 2]))]
    rays = scene.create_rays_pinhole(
        fov_deg=fov_deg, center=centre, eye=list(map(float, viewpoint)), up=[0.0, 0.0, 1.0],
        width_px=width_px, height_px=height_px,
    )
    hit = scene.cast_rays(rays)["t_hit"].numpy().ravel()
    rays = rays.numpy().reshape(-1, 6)
    ok = np.isfinite(hit)
    direction = rays[ok, 3:].astype(float)
    length = hit[ok] * np.linalg.norm(direction, axis=1)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    points = rays[ok, :3] + direction * (length + rng.normal(0.0, noise, len(length)))[:, None]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_size)
    points = np.asarray(pcd.points)
    points = points[np.lexsort(points.T[::-1])]
    return points[points[:, 2] > table_height + above_table]


def render_cluster(name: str, x: float, y: float, yaw: float, seed: int) -> dict:
    """Render one database model at a pose with the station's head camera and segment it.

    Returns
    -------
    dict with ``points`` (N, 3) of the cluster nearest to the object (None if segmentation found no
    cluster), ``table_normal`` (3,), ``table_offset``, ``true_pose`` (x, y, yaw after settling),
    ``n_clusters``, ``reason`` and ``render_s``.
    """
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import look

    start = time.perf_counter()
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=name, x=float(x), y=float(y), yaw=float(yaw))]
    scenario.seed = int(seed)
    obs, _, _ = look(scenario)
    seg = obs.segmentation
    X = obs.true_poses[0]
    R, p = X.rotation().matrix(), X.translation()
    out = {
        "points": None, "table_normal": None, "table_offset": None,
        "true_pose": (float(p[0]), float(p[1]), float(math.atan2(R[1, 0], R[0, 0]))),
        "n_clusters": len(seg.clusters), "reason": seg.reason, "render_s": time.perf_counter() - start,
    }
    if seg.clusters:
        offsets = [np.hypot(*(c.X_WB[:2, 3] - p[:2])) for c in seg.clusters]
        cluster = seg.clusters[int(np.argmin(offsets))]
        out.update(points=cluster.points, table_normal=np.asarray(seg.table.normal, float),
                   table_offset=float(seg.table.offset))
    return out


# ---------------------------------------------------------------------------------------------------
# Jobs: one rendered cloud, recognised in both conditions


#: One cloud to render: a model at a pose with a noise seed (``key`` names it in result files).
CloudJob = SceneJob


def make_jobs(names: Sequence[str], clouds_per_object: int, seed: int = 0) -> list[CloudJob]:
    """Random poses per model, each with its own noise seed (:func:`drake_grasp.experiments.trials.make_jobs`).

    The same (names, clouds_per_object, seed) give the same jobs; a model's jobs do not depend on
    the other names, so a run over more models extends a smaller one.
    """
    return make_scene_jobs(names, clouds_per_object, seed, salt="")


def _detections_summary(dets, keep: int) -> list[list]:
    return [[d.model, round(d.score, 7), round(d.x, 5), round(d.y, 5), round(d.yaw, 4)] for d in dets[:keep]]


def process_job(job: CloudJob, *, top: int = 10, params=None, cloud_dir: str | None = None,
                store_top: int = 5) -> dict:
    """Render, segment and recognise one cloud in both conditions; a JSON-ready result row.

    The database condition uses the whole database, the novel condition leaves the true model out.
    Recognition times are CPU times (``time.process_time``) of :func:`recognize_cluster` alone.
    With ``cloud_dir`` the cluster is saved there (``.npz``) so recognition can be redone without
    rendering (:func:`rerecognize_rows`).
    """
    from drake_grasp.recognition.recognizer import RecognizerParams, default_database

    params = params if params is not None else RecognizerParams()
    database = default_database(params.field)
    r = render_cluster(job.name, job.x, job.y, job.yaw, job.seed)
    row = {
        "v": ROW_VERSION, "key": job.key, "object": job.name, "index": job.index, "x": job.x, "y": job.y,
        "yaw": job.yaw, "seed": job.seed, "true_pose": [round(v, 6) for v in r["true_pose"]],
        "n_clusters": r["n_clusters"], "reason": r["reason"], "render_s": round(r["render_s"], 3),
        "n_points": 0 if r["points"] is None else int(len(r["points"])),
    }
    if r["points"] is None:
        return row
    if cloud_dir is not None:
        path = Path(cloud_dir) / f"{job.name}-{job.index}-{job.seed}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, points=r["points"], table_normal=r["table_normal"],
                            table_offset=r["table_offset"], true_pose=np.array(r["true_pose"]))
    row.update(_recognise_both(job.name, r["points"], r["table_normal"], r["table_offset"], database,
                               params, top, store_top))
    return row


def _recognise_both(name, points, normal, offset, database, params, top, store_top) -> dict:
    from drake_grasp.recognition.recognizer import recognize_cluster
    from drake_grasp.curves import RECOGNITION_FALLBACK as FALLBACK_CALIBRATION
    from drake_grasp.perception.segmentation import TablePlane

    table = TablePlane(np.asarray(normal, float), float(offset), np.zeros((0, 2)), 0)
    out = {}
    for condition, exclude in (("database", ()), ("novel", (name,))):
        start = time.process_time()
        # The raw scores are what is calibrated: any curve will do here (and none is needed yet).
        dets = recognize_cluster(points, table, database, exclude=exclude, top=top, params=params,
                                 calibration=FALLBACK_CALIBRATION)
        out[f"{condition}_cpu_s"] = round(time.process_time() - start, 5)
        out[condition] = _detections_summary(dets, store_top)
    return out


def rerecognize_rows(rows: list[dict], cloud_dir: Path, *, top: int = 10, params=None, store_top: int = 5,
                     progress: bool = True) -> list[dict]:
    """Redo recognition on saved clusters (after a recognizer change) without rendering again."""
    from tqdm import tqdm

    from drake_grasp.recognition.recognizer import RecognizerParams, default_database

    params = params if params is not None else RecognizerParams()
    database = default_database(params.field)
    out = []
    for row in tqdm(rows, desc="recognise", disable=not progress):
        row = dict(row)
        path = Path(cloud_dir) / f"{row['object']}-{row['index']}-{row['seed']}.npz"
        if row.get("n_points", 0) and path.is_file():
            with np.load(path) as data:
                row.update(_recognise_both(row["object"], data["points"], data["table_normal"],
                                           float(data["table_offset"]), database, params, top, store_top))
        out.append(row)
    return out


def _current_row(row: dict) -> bool:
    return row.get("v") == ROW_VERSION


def _read_rows(path: Path) -> dict[str, dict]:
    from drake_grasp.jobs import read_results

    return read_results(path, reuse=_current_row)


def run_jobs(jobs: Sequence[CloudJob], results_path: Path, *, workers: int = 1, scheduler: str | None = None,
             progress: bool = True, top: int = 10, cloud_dir: Path | None = None) -> list[dict]:
    """Process jobs not yet in ``results_path`` (JSON lines, appended as results arrive), with
    :func:`drake_grasp.jobs.run_jobs`.

    Parameters
    ----------
    jobs : clouds to process.
    results_path : result rows, one JSON object per line; rows already there (of this
        :data:`ROW_VERSION`) are reused (resume).
    workers : local processes (<= 1: run here, no dask); ignored with ``scheduler``.
    scheduler : address of a running dask.distributed scheduler to use instead of a local cluster.
    progress : tqdm bar.
    top : detections computed per recognition.
    cloud_dir : where clusters are saved for :func:`rerecognize_rows` (None: not saved).

    Returns
    -------
    rows of every job, in job order.

    Raises
    ------
    drake_grasp.jobs.JobError
        After the other jobs have finished and been saved, if some jobs raised.
    """
    from drake_grasp import jobs as runner

    cdir = None if cloud_dir is None else str(cloud_dir)
    return runner.run_jobs(process_job, jobs, results_path, kwargs={"top": top, "cloud_dir": cdir},
                           reuse=_current_row, workers=workers, scheduler=scheduler, progress=progress,
                           desc="clouds")


# ---------------------------------------------------------------------------------------------------
# Calibration analysis (pure functions)


def outcomes(rows: Iterable[dict], condition: str = "database") -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Top-1 scores (m) and correctness of the rows that have a detection in ``condition``.

    Returns (scores (n,), correct (n,) bool, the rows used).
    """
    s, c, used = [], [], []
    for row in rows:
        dets = row.get(condition)
        if dets:
            s.append(float(dets[0][1]))
            c.append(dets[0][0] == row["object"])
            used.append(row)
    return np.array(s), np.array(c, bool), used


def bin_outcomes(scores: np.ndarray, correct: np.ndarray, edges: np.ndarray) -> dict:
    """Per-bin counts, fraction correct and 95% Clopper-Pearson intervals.

    Scores beyond the last edge fall into the last bin, below the first into the first.
    """
    n_bins = len(edges) - 1
    idx = np.clip(np.searchsorted(edges, scores, side="right") - 1, 0, n_bins - 1)
    n = np.bincount(idx, minlength=n_bins)
    k = np.bincount(idx, weights=correct.astype(float), minlength=n_bins).astype(int)
    frac = np.where(n > 0, k / np.maximum(n, 1), np.nan)
    lo = np.where(n > 0, stats.beta.ppf(0.025, k, n - k + 1), np.nan)
    hi = np.where(n > 0, stats.beta.ppf(0.975, k + 1, n - k), np.nan)
    lo = np.where(k == 0, 0.0, lo)
    hi = np.where(k == n, 1.0, hi)
    return {"edges": edges, "n": n, "n_correct": k, "fraction": frac, "ci95_low": lo, "ci95_high": hi,
            "centres": 0.5 * (edges[:-1] + edges[1:])}


def _nll(p: np.ndarray, correct: np.ndarray) -> float:
    p = np.clip(p, 1e-9, 1 - 1e-9)
    return float(-np.mean(np.where(correct, np.log(p), np.log1p(-p))))


def fit_logistic(scores: np.ndarray, correct: np.ndarray) -> dict:
    """Maximum-likelihood capped logistic P = k / (1 + exp((s - s0) / w)) (scores in m).

    Nelder-Mead over unconstrained parameters (k = sigmoid(a), s0 in millimetres, w = 10 um + exp(b)
    mm) from a few starting midpoints: three parameters, no gradients or bounds to get wrong.
    """
    from drake_grasp.curves import RecognitionCalibration

    s_mm = np.asarray(scores, float) * 1000.0

    def unpack(theta):
        a, s0, b = theta
        return {"k": 1.0 / (1.0 + math.exp(-a)), "s0": s0 / 1000.0, "w": (0.01 + math.exp(b)) / 1000.0}

    def loss(theta):
        if not np.all(np.abs(theta) < 50):
            return np.inf
        return _nll(RecognitionCalibration("logistic", unpack(theta)).probability(s_mm / 1000.0), correct)

    k0 = min(max(float(np.mean(correct)), 0.05), 0.95)
    best = None
    for q in (50, 80, 95):
        start = [math.log(k0 / (1 - k0)), float(np.percentile(s_mm, q)), math.log(0.5)]
        res = optimize.minimize(loss, start, method="Nelder-Mead",
                                options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000})
        if best is None or res.fun < best.fun:
            best = res
    return {k: float(v) for k, v in unpack(best.x).items()}


def fit_two_gaussians(scores: np.ndarray, correct: np.ndarray) -> dict:
    """The original's model: normal fits of correct and incorrect scores, then the ML cap k."""
    from drake_grasp.curves import RecognitionCalibration

    if min(correct.sum(), (~correct).sum()) < 3:
        raise ValueError("a two-Gaussian fit needs at least 3 correct and 3 incorrect results")
    mc, sc = stats.norm.fit(scores[correct])
    mi, si = stats.norm.fit(scores[~correct])
    sc, si = max(sc, 1e-5), max(si, 1e-5)  # identical scores would give a zero width
    params = {"correct_mean": float(mc), "correct_sd": float(sc), "incorrect_mean": float(mi), "incorrect_sd": float(si)}

    def loss(k):
        return _nll(RecognitionCalibration("two_gaussians", {**params, "k": float(k)}).probability(scores), correct)

    res = optimize.minimize_scalar(loss, bounds=(0.01, 1.0), method="bounded")
    return {"k": float(res.x), **params}


def expected_calibration_error(p: np.ndarray, correct: np.ndarray, n_bins: int = 10) -> float:
    """ECE: sum over equal-width probability bins of (bin share) * |mean predicted - fraction correct|."""
    p = np.asarray(p, float)
    if len(p) == 0:
        return float("nan")
    idx = np.clip((p * n_bins).astype(int), 0, n_bins - 1)
    ece = 0.0
    for b in range(n_bins):
        m = idx == b
        if m.any():
            ece += m.mean() * abs(p[m].mean() - correct[m].mean())
    return float(ece)


def split_objects(names: Sequence[str], holdout_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic split of object names into (fit, held out)."""
    names = sorted(set(names))
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(names))
    n_hold = int(round(holdout_fraction * len(names)))
    hold = sorted(names[i] for i in order[:n_hold])
    return [n for n in names if n not in hold], hold


def split_clouds(keys: Sequence[str], holdout_fraction: float, seed: int) -> set[str]:
    """Deterministic set of held-out cloud keys (a cloud's two results stay together)."""
    keys = sorted(set(keys))
    rng = np.random.default_rng([seed, 1])
    order = rng.permutation(len(keys))
    return {keys[i] for i in order[:int(round(holdout_fraction * len(keys)))]}


def pooled_outcomes(rows: Iterable[dict], include_novel: bool = True) -> dict:
    """Top-1 results of both conditions as one sample (see the module docstring).

    Returns dict of arrays: ``score`` (m), ``correct`` (bool), ``object`` (true model), ``novel``
    (bool: from the novel condition, hence incorrect), ``top`` (the detected model) and ``key`` (the
    cloud).
    """
    score, correct, obj, novel, top, key = [], [], [], [], [], []
    conditions = ("database", "novel") if include_novel else ("database",)
    for row in rows:
        for condition in conditions:
            dets = row.get(condition)
            if dets:
                score.append(float(dets[0][1]))
                correct.append(condition == "database" and dets[0][0] == row["object"])
                obj.append(row["object"])
                novel.append(condition == "novel")
                top.append(dets[0][0])
                key.append(row.get("key", f"{row['object']}/{row.get('index')}/{row.get('seed')}"))
    return {"score": np.array(score), "correct": np.array(correct, bool), "object": np.array(obj),
            "novel": np.array(novel, bool), "top": np.array(top), "key": np.array(key)}


def _fit_and_score(s_fit, c_fit, s_hold, c_hold) -> dict:
    from drake_grasp.curves import RecognitionCalibration

    candidates = {"logistic": fit_logistic(s_fit, c_fit)}
    try:
        candidates["two_gaussians"] = fit_two_gaussians(s_fit, c_fit)
    except ValueError:
        pass
    models = {}
    for kind, params in candidates.items():
        cal = RecognitionCalibration(kind, params)
        p_fit, p_hold = cal.probability(s_fit), cal.probability(s_hold)
        models[kind] = {
            "parameters": params,
            "fit_log_loss": _nll(p_fit, c_fit), "holdout_log_loss": _nll(p_hold, c_hold) if len(s_hold) else None,
            "fit_ece": expected_calibration_error(p_fit, c_fit),
            "holdout_ece": expected_calibration_error(p_hold, c_hold) if len(s_hold) else None,
        }
    return models


def cross_validated_log_loss(keys: np.ndarray, scores: np.ndarray, correct: np.ndarray, folds: int = 5,
                             seed: int = 0) -> dict[str, float]:
    """Mean held-out log loss of each analytic form over ``folds`` folds of clouds."""
    from drake_grasp.curves import RecognitionCalibration

    unique = sorted(set(keys.tolist()))
    rng = np.random.default_rng([seed, 2])
    fold_of = dict(zip(unique, rng.permutation(len(unique)) % folds))
    fold = np.array([fold_of[k] for k in keys.tolist()])
    losses: dict[str, list[float]] = {"logistic": [], "two_gaussians": []}
    for f in range(folds):
        train, test = fold != f, fold == f
        if not test.any() or not train.any():
            continue
        fits = {"logistic": fit_logistic(scores[train], correct[train])}
        try:
            fits["two_gaussians"] = fit_two_gaussians(scores[train], correct[train])
        except ValueError:
            losses["two_gaussians"] = []  # not fittable on every fold: not a candidate
        for kind, params in fits.items():
            losses[kind].append(_nll(RecognitionCalibration(kind, params).probability(scores[test]), correct[test]))
    return {k: float(np.mean(v)) for k, v in losses.items() if len(v) == folds}


def score_bin_edges(scores: np.ndarray, n_bins: int = N_BINS, upper_percentile: float = 95.0) -> np.ndarray:
    """Equal-width score intervals from the lowest score to a high percentile (the rest: last bin).

    The percentile keeps a few very poor fits (a novel object matched to an unrelated model, tens of
    millimetres) from stretching the intervals over the range where the fraction correct changes.
    """
    lo = float(np.min(scores))
    hi = float(np.percentile(scores, upper_percentile))
    return np.linspace(lo, max(hi, lo + 1e-6), n_bins + 1)


def analyse(rows: list[dict], *, n_bins: int = N_BINS, holdout_fraction: float = 0.25, seed: int = 0,
            include_novel: bool = True, classes: Mapping[str, str] | None = None) -> dict:
    """Fit and evaluate the calibration from result rows (see the module docstring).

    Parameters
    ----------
    rows : per-cloud results (:func:`process_job`).
    n_bins : score intervals of the binned data.
    holdout_fraction : share of the objects (all their clouds) kept out of the fit.
    seed : seeds the held-out split.
    include_novel : pool the novel-condition top detections as incorrect results (the default, see the
        module docstring); False fits the database condition alone (recorded for comparison anyway).
    classes : model name -> class (default: the object database), to tell whether a novel-condition
        detection is a same-class sibling.

    Returns
    -------
    dict with ``kind`` and ``parameters`` (the chosen model), ``models`` (both fits, their log loss
    and ECE on the fit and held-out objects), ``database_only`` (the same for the database condition
    alone), ``bins`` / ``bins_holdout`` (binned data), ``holdout`` / ``fit`` (counts, objects, ECE),
    ``database`` and ``novel`` summaries and the pooled ``sample``.
    """
    from drake_grasp.curves import RecognitionCalibration

    sample = pooled_outcomes(rows, include_novel)
    if len(sample["score"]) < 10:
        raise ValueError(f"only {len(sample['score'])} recognition results: not enough to calibrate")
    s, c = sample["score"], sample["correct"]
    # Held out: a random quarter of the clouds (the curve is committed as fitted without them) ...
    held = split_clouds(sample["key"].tolist(), holdout_fraction, seed)
    in_fit = ~np.isin(sample["key"], list(held))
    models = _fit_and_score(s[in_fit], c[in_fit], s[~in_fit], c[~in_fit])
    # The analytic form is chosen by 5-fold cross-validated log loss within the fit clouds, so the
    # held-out clouds only report on the choice, never make it.
    cv = cross_validated_log_loss(sample["key"][in_fit], s[in_fit], c[in_fit], seed=seed)
    for k in models:
        models[k]["cv_log_loss"] = cv.get(k)
    kind = min((k for k in models if cv.get(k) is not None), key=lambda k: cv[k])
    chosen = RecognitionCalibration(kind, models[kind]["parameters"])
    # ... and, more demanding, a quarter of the objects: how well the curve carries over to objects it
    # has never seen (the test objects are such objects).
    fit_names, hold_names = split_objects(sample["object"].tolist(), holdout_fraction, seed)
    obj_fit = np.isin(sample["object"], fit_names)
    by_object = _fit_and_score(s[obj_fit], c[obj_fit], s[~obj_fit], c[~obj_fit])[kind]

    db = ~sample["novel"]
    db_models = _fit_and_score(s[in_fit & db], c[in_fit & db], s[~in_fit & db], c[~in_fit & db])
    edges = score_bin_edges(s, n_bins)
    bins = bin_outcomes(s, c, edges)
    bins_hold = bin_outcomes(s[~in_fit], c[~in_fit], edges) if (~in_fit).any() else None
    p_all = chosen.probability(s)
    hold_db = ~in_fit & db

    if classes is None:
        from drake_grasp.objects.models import load_database

        classes = {n: m.object_class for n, m in load_database().items()}
    s_nov, _, used_nov = outcomes(rows, "novel")
    sibling = np.array([classes.get(r["novel"][0][0]) == classes.get(r["object"]) for r in used_nov], bool)
    p_nov = chosen.probability(s_nov)
    s_db, c_db, _ = outcomes(rows, "database")
    p_db = chosen.probability(s_db)
    return {
        "kind": kind,
        "parameters": models[kind]["parameters"],
        "include_novel": include_novel,
        "models": models,
        "database_only": db_models,
        "bins": bins,
        "bins_holdout": bins_hold,
        "holdout": {
            "split": "random clouds", "ece": models[kind]["holdout_ece"], "n_clouds": len(held),
            "n_results": int((~in_fit).sum()), "n_correct": int(c[~in_fit].sum()), "ece_bins": 10,
            "ece_database_condition_only": expected_calibration_error(p_all[hold_db], c[hold_db])
            if hold_db.any() else None,
        },
        "holdout_by_object": {
            "objects": hold_names, "n_results": int((~obj_fit).sum()), "ece": by_object["holdout_ece"],
            "log_loss": by_object["holdout_log_loss"], "parameters": by_object["parameters"],
        },
        "fit": {"n_results": int(in_fit.sum()), "n_correct": int(c[in_fit].sum()),
                "n_objects": int(len(set(sample["object"].tolist()))), "ece": models[kind]["fit_ece"]},
        "database": {"n_clouds": int(len(s_db)), "top1_accuracy": float(c_db.mean()) if len(s_db) else None,
                     "mean_probability": float(p_db.mean()) if len(s_db) else None},
        "novel": {
            "n_clouds": int(len(s_nov)), "sibling_rate": float(sibling.mean()) if len(s_nov) else None,
            "mean_probability": float(p_nov.mean()) if len(s_nov) else None,
            "fraction_probability_above_0.5": float((p_nov > 0.5).mean()) if len(s_nov) else None,
            "scores": s_nov, "sibling": sibling,
        },
        "sample": sample,
        "held_out_clouds": sorted(held),
    }


def plot_calibration(result: dict, path: Path) -> None:
    """Fig. 3: binned fraction correct with 95% intervals, the fitted curve, and the score histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drake_grasp.curves import RECOGNITION_FALLBACK as FALLBACK_CALIBRATION, RecognitionCalibration

    bins = result["bins"]
    mm = 1000.0
    fig, (ax, hx) = plt.subplots(2, 1, figsize=(8.5, 8), sharex=True, gridspec_kw={"height_ratios": [3, 1.4]})
    has = bins["n"] > 0
    c = bins["centres"][has] * mm
    f = bins["fraction"][has]
    pooled = "both conditions" if result["include_novel"] else "database condition"
    ax.errorbar(c, f, yerr=[f - bins["ci95_low"][has], bins["ci95_high"][has] - f], fmt="o", color="tab:blue",
                ms=4, capsize=2, lw=1, label=f"fraction correct per interval ({pooled}, 95% Clopper-Pearson)")
    if result.get("bins_holdout") is not None:
        bh = result["bins_holdout"]
        m = bh["n"] >= 5
        ax.plot(bh["centres"][m] * mm, bh["fraction"][m], "x", color="tab:orange", ms=6,
                label="held-out clouds only (intervals with >= 5 results)")
    s = np.linspace(0.0, bins["edges"][-1] * 1.1, 400)
    cal = RecognitionCalibration(result["kind"], result["parameters"])
    ax.plot(s * mm, cal.probability(s), "k-", lw=2, label=f"fit: {result['kind'].replace('_', ' ')}")
    ax.plot(s * mm, FALLBACK_CALIBRATION.probability(s), "k:", lw=1, label="original curve (Brook et al. 2011)")
    ece = result["holdout"]["ece"]
    n_obj = result["fit"]["n_objects"]
    title = f"Recognition score calibration: {result['database']['n_clouds']} clouds of {n_obj} training objects"
    if ece is not None:
        title += (f"\nECE on {result['holdout']['n_clouds']} held-out clouds: {ece:.3f};  on "
                  f"{len(result['holdout_by_object']['objects'])} held-out objects: "
                  f"{result['holdout_by_object']['ece']:.3f}")
    ax.set_title(title, fontsize=10)
    ax.set_ylabel("P(top detection is the right model)")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlim(0.0, bins["edges"][-1] * mm * 1.1)
    ax.legend(loc="upper right", fontsize=7.5)
    ax.grid(alpha=0.3)
    edges = bins["edges"] * mm
    smp = result["sample"]
    sc = np.clip(smp["score"] * mm, edges[0], edges[-1] - 1e-9)
    groups = [sc[smp["correct"]], sc[~smp["correct"] & ~smp["novel"]], sc[smp["novel"]]]
    hx.hist(groups, bins=edges, stacked=True, color=["tab:green", "tab:red", "0.65"],
            label=["database condition: right model", "database condition: wrong model",
                   "novel condition (true model excluded)"])
    hx.set_xlabel("raw score: mean truncated distance to the fitted model (mm); the last interval includes higher")
    hx.set_ylabel("results")
    hx.legend(fontsize=7.5)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
        return None if not math.isfinite(v) else float(f"{v:.10g}")  # 10 significant digits
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def calibration_document(result: dict, rows: list[dict], made: dict) -> dict:
    """The JSON written to ``models/calibration/recognition.json``."""
    keep = ("object", "index", "seed", "x", "y", "yaw", "true_pose", "n_points", "n_clusters", "database", "novel")
    held = set(result["held_out_clouds"])
    data = []
    for r in rows:
        d = {k: r.get(k) for k in keep}
        for condition in ("database", "novel"):
            if d.get(condition):  # the best three are plenty to refit or re-plot
                d[condition] = [[m, round(sc, 7), round(x, 4), round(y, 4), round(yw, 3)]
                                for m, sc, x, y, yw in d[condition][:3]]
        for k in ("x", "y", "yaw"):
            if d.get(k) is not None:
                d[k] = round(d[k], 5)
        d["split"] = "holdout" if r.get("key") in held else "fit"
        data.append(d)
    bins = {k: result["bins"][k] for k in ("edges", "n", "n_correct", "fraction", "ci95_low", "ci95_high")}
    return _jsonable({
        "format": 1,
        "description": (
            "Recognition raw score (mean truncated distance from the cluster points to the fitted model "
            "surface, metres) -> probability that the top detection is the right model (paper Fig. 3). "
            + ("Each cloud was recognised with the full database (correct if the top model is the true "
               "model) and without its own model (novel condition: always incorrect); both results were "
               "fitted, i.e. database and novel objects equally likely, as in the paper's experiments. "
               if result["include_novel"] else
               "Fitted on the database condition only; novel-condition results are recorded but not fitted. ")
            + "See drake_grasp/calibration/recognition.py for why."
        ),
        "include_novel": result["include_novel"],
        "kind": result["kind"],
        "parameters": result["parameters"],
        "formula": {
            "logistic": "P(s) = k / (1 + exp((s - s0) / w))",
            "two_gaussians": "P(s) = k N(s; correct_mean, correct_sd) / (N(s; correct_mean, correct_sd) + "
                             "N(s; incorrect_mean, incorrect_sd)), s held where the ratio stops decreasing",
        }[result["kind"]],
        "score_unit": "m",
        "models": result["models"],
        "database_only": result["database_only"],
        "holdout": result["holdout"],
        "holdout_by_object": result["holdout_by_object"],
        "fit": result["fit"],
        "database_condition": result["database"],
        "novel": {k: v for k, v in result["novel"].items() if k not in ("scores", "sibling")},
        "bins": bins,
        "made_by": made,
        "data_fields": {
            "database / novel": "best three detections [model, score (m), x, y, yaw] in that condition",
            "true_pose": "x, y, yaw of the object after settling",
            "split": "fit or holdout (random clouds; both results of a cloud together)",
        },
        "data": data,
    })


def dump_document(doc: dict) -> str:
    """JSON text of a calibration document: readable header, one line per data row (compact)."""
    head = {k: v for k, v in doc.items() if k != "data"}
    text = json.dumps(head, indent=1)
    rows = ",\n".join("  " + json.dumps(r, separators=(",", ":")) for r in doc.get("data", []))
    return text[:-2] + ',\n "data": [\n' + rows + "\n ]\n}\n"


def default_work_dir() -> Path:
    return paths.cache_dir() / "recognition_calibration"


def run_recognition_calibration(
    *, clouds_per_object: int = 13, names: Sequence[str] | None = None, seed: int = 0, workers: int = 1,
    scheduler: str | None = None, out_dir: Path | None = None, work_dir: Path | None = None,
    n_bins: int = N_BINS, holdout_fraction: float = 0.25, include_novel: bool = True, progress: bool = True,
    save_clouds: bool = True, rerecognize: bool = False,
) -> dict:
    """Render, recognise, fit and write the recognition calibration (Fig. 3).

    Parameters
    ----------
    clouds_per_object : clouds per training model (13 x 62 models = 806 clouds by default).
    names : models to render (default ``object_models.train_set()``; test-set models are refused).
    seed : seeds the poses, the stereo noise and the held-out split.
    workers : local worker processes (dask.distributed when > 1).
    scheduler : address of a dask scheduler to use instead.
    out_dir : where ``recognition.json`` and ``recognition.png`` go (default
        ``models/calibration``).
    work_dir : resumable intermediate results (default ``paths.cache_dir() /
        'recognition_calibration'``), keyed by :func:`scene_key` and :func:`recognizer_key`; delete it
        (or change ``seed``) to start afresh.
    n_bins, holdout_fraction, include_novel : analysis settings (:func:`analyse`).
    progress : tqdm progress.
    save_clouds : keep each cluster in ``work_dir`` so ``rerecognize`` can redo recognition without
        rendering.
    rerecognize : recompute recognition on the saved clusters (after a recognizer change).

    Returns
    -------
    dict: ``json`` and ``png`` paths and a ``summary`` (counts, chosen model, parameters, held-out
    ECE, novel-condition summary, median recognition CPU time).
    """
    from drake_grasp.objects import models as object_models
    from drake_grasp.recognition.recognizer import RecognizerParams, default_database
    from drake_grasp.curves import recognition_calibration_path as calibration_path

    names = sorted(names) if names is not None else object_models.train_set()
    test = set(object_models.test_set())
    if test & set(names):
        raise ValueError(f"test-set models must not be used for calibration: {sorted(test & set(names))}")
    if clouds_per_object < 1:
        raise ValueError("clouds_per_object must be at least 1")
    work = Path(work_dir) if work_dir is not None else default_work_dir()
    database = default_database()
    params = RecognizerParams()
    scene, recognizer = scene_key(), recognizer_key(params, database)
    results_path = work / f"rows-seed{seed}-{scene}-{recognizer}.jsonl"
    cloud_dir = work / f"clouds-seed{seed}-{scene}" if save_clouds else None
    jobs = make_jobs(names, clouds_per_object, seed)
    start = time.perf_counter()
    if rerecognize:
        previous = {}
        for other in sorted(work.glob(f"rows-seed{seed}-{scene}-*.jsonl")):
            previous.update(_read_rows(other))
        rows = [previous[j.key] for j in jobs if j.key in previous]
        rows = rerecognize_rows(rows, cloud_dir or work / f"clouds-seed{seed}-{scene}", progress=progress)
        results_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    rows = run_jobs(jobs, results_path, workers=workers, scheduler=scheduler, progress=progress,
                    cloud_dir=cloud_dir)
    elapsed = time.perf_counter() - start
    result = analyse(rows, n_bins=n_bins, holdout_fraction=holdout_fraction, seed=seed, include_novel=include_novel)
    out = Path(out_dir) if out_dir is not None else calibration_path().parent
    out.mkdir(parents=True, exist_ok=True)
    cpu = [r["database_cpu_s"] for r in rows if "database_cpu_s" in r]
    made = {
        "function": "drake_grasp.calibration.recognition.run_recognition_calibration",
        "command": "drake-grasp calibrate recognition",
        "arguments": {"clouds_per_object": clouds_per_object, "seed": seed, "n_bins": n_bins,
                      "holdout_fraction": holdout_fraction, "include_novel": include_novel, "objects": names},
        "n_jobs": len(jobs), "n_rows": len(rows),
        "clouds_without_cluster": sum(1 for r in rows if not r.get("n_points")),
        "recognizer_parameters": dc.asdict(params),
        "scene_key": scene, "recognizer_key": recognizer,
        "scene": "drake_grasp.station default scenario (PR2 head stereo camera on the torso, stereo noise, segmenter)",
        "git_commit": _git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "wall_time_s_this_run": round(elapsed, 1),
        "median_recognition_cpu_s": float(np.median(cpu)) if cpu else None,
    }
    doc = calibration_document(result, rows, made)
    json_path = out / "recognition.json"
    tmp = json_path.with_suffix(".json.tmp")
    tmp.write_text(dump_document(doc))
    os.replace(tmp, json_path)
    png_path = out / "recognition.png"
    plot_calibration(result, png_path)
    summary = {
        "clouds": len(rows), "objects": len(names), "recognised": result["database"]["n_clouds"],
        "top1_accuracy_database": result["database"]["top1_accuracy"],
        "kind": result["kind"], "parameters": result["parameters"], "include_novel": include_novel,
        "holdout_ece": result["holdout"]["ece"], "holdout_clouds": result["holdout"]["n_clouds"],
        "holdout_ece_database_condition_only": result["holdout"]["ece_database_condition_only"],
        "holdout_by_object_ece": result["holdout_by_object"]["ece"],
        "holdout_objects": len(result["holdout_by_object"]["objects"]),
        "models": {k: {kk: v[kk] for kk in ("holdout_log_loss", "holdout_ece")} for k, v in result["models"].items()},
        "database_only_models": {k: {kk: v[kk] for kk in ("parameters", "holdout_ece")}
                                 for k, v in result["database_only"].items()},
        "database": result["database"], "novel": doc["novel"],
        "median_recognition_cpu_s": made["median_recognition_cpu_s"],
    }
    return {"json": str(json_path), "png": str(png_path), "summary": _jsonable(summary)}


def scene_key() -> str:
    """Identity of what a rendered cloud depends on: the default scenario, the segmenter's parameters,
    the source of the station, world, camera, noise and segmentation modules, and the object meshes.

    Rendered clouds are cached under it, so any change there renders afresh.
    """
    from pydrake.common.yaml import yaml_dump_typed

    from drake_grasp import scenario, station, world
    from drake_grasp.objects import models as object_models
    from drake_grasp.perception import camera, segmentation, stereo_noise
    from drake_grasp.perception.segmentation import SegmenterParams

    h = hashlib.sha256()
    h.update(yaml_dump_typed(scenario.load_scenario()).encode())
    h.update(json.dumps(dc.asdict(SegmenterParams()), sort_keys=True, default=str).encode())
    for module in (scenario, station, world, camera, segmentation, stereo_noise):
        h.update(Path(module.__file__).read_bytes())
    for name, model in sorted(object_models.load_database().items()):
        h.update(name.encode())
        h.update(model.mesh_path.read_bytes())
        h.update(model.sdf_path.read_bytes())
    return h.hexdigest()[:12]


def recognizer_key(params, database) -> str:
    """Identity of the recognizer: its parameters and its distance fields."""
    return hashlib.sha256(json.dumps([dc.asdict(params), _field_key(database)], sort_keys=True,
                                     default=str).encode()).hexdigest()[:12]


def _field_key(database) -> list:
    """Identity of a recognition database's fields: names and grid sizes (changes with the meshes)."""
    return [list(database.names), database.bank.shapes.tolist(), database.bank.origins.round(6).tolist()]


# ---------------------------------------------------------------------------------------------------
# Evaluation on the test set


def _time_recognition(rows, cloud_dir: Path, database, params, progress: bool) -> dict:
    """CPU and wall time of recognize_cluster (database condition) on the saved clusters of ``rows``."""
    from tqdm import tqdm

    from drake_grasp.recognition.recognizer import recognize_cluster
    from drake_grasp.curves import RECOGNITION_FALLBACK as FALLBACK_CALIBRATION
    from drake_grasp.perception.segmentation import TablePlane

    cpu, wall = [], []
    for row in tqdm(rows, desc="timing", disable=not progress):
        path = Path(cloud_dir) / f"{row['object']}-{row['index']}-{row['seed']}.npz"
        if not row.get("n_points") or not path.is_file():
            continue
        with np.load(path) as data:
            points, normal, offset = data["points"], data["table_normal"], float(data["table_offset"])
        table = TablePlane(normal, offset, np.zeros((0, 2)), 0)
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        recognize_cluster(points, table, database, params=params, calibration=FALLBACK_CALIBRATION)
        cpu.append(time.process_time() - t_cpu)
        wall.append(time.perf_counter() - t_wall)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    if not cpu:
        return {"median": None, "p90": None, "max": None, "median_wall": None, "load_average": load}
    return {"median": float(np.median(cpu)), "p90": float(np.percentile(cpu, 90)), "max": float(np.max(cpu)),
            "median_wall": float(np.median(wall)), "load_average": load}



def evaluate_recognition(
    *, names: Sequence[str] | None = None, poses_per_object: int = 4, seed: int = 0, workers: int = 1,
    scheduler: str | None = None, work_dir: Path | None = None, progress: bool = True, json_path: Path | None = None,
) -> dict:
    """Recognition accuracy, speed and memory on the test models, rendered with the real scene.

    Parameters
    ----------
    names : models (default the 25 ``object_models.test_set()`` models).
    poses_per_object : random poses per model.
    seed : poses and stereo noise.
    workers, scheduler, work_dir, progress : as :func:`run_recognition_calibration` (results are
        resumable under ``work_dir``).
    json_path : also write the report there.

    Returns
    -------
    dict ``summary`` with top-1 and top-5 accuracy (database condition), the novel-condition rate of a
    same-class sibling ranked first, pose errors of the true model's fit, the recognition CPU time per
    cluster against all models (median, p90, max; measured in a separate pass over the saved clusters,
    one at a time, with the machine's load average), the memory of the loaded distance fields (bank
    bytes and the tracemalloc peak while loading them in this process), the ECE of the committed
    calibration on these clouds (both conditions pooled, as it was fitted, and the database condition
    alone); and the per-cloud ``rows``.
    """
    import tracemalloc

    from drake_grasp.objects import models as object_models
    from drake_grasp.recognition.recognizer import RecognizerParams, load_recognition_database
    from drake_grasp.curves import load_recognition_calibration as load_calibration

    names = sorted(names) if names is not None else object_models.test_set()
    tracemalloc.start()
    database = load_recognition_database()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    params = RecognizerParams()
    scene, recognizer = scene_key(), recognizer_key(params, database)
    work = Path(work_dir) if work_dir is not None else paths.cache_dir() / "recognition_evaluation"
    jobs = make_jobs(names, poses_per_object, seed)
    cloud_dir = work / f"clouds-seed{seed}-{scene}"
    rows = run_jobs(jobs, work / f"rows-seed{seed}-{scene}-{recognizer}.jsonl", workers=workers,
                    scheduler=scheduler, progress=progress, cloud_dir=cloud_dir)
    # Timing pass: the saved clusters recognised again here, one after the other, so the CPU time is
    # not inflated by rendering on the other workers (the rows' own times are recorded too).
    timing = _time_recognition(rows, cloud_dir, database, params, progress)
    db = object_models.load_database()
    rec = [r for r in rows if r.get("database")]
    top1 = [r["database"][0][0] == r["object"] for r in rec]
    top5 = [r["object"] in [d[0] for d in r["database"][:5]] for r in rec]
    sib = [db[r["novel"][0][0]].object_class == db[r["object"]].object_class for r in rec if r.get("novel")]
    pos_err, yaw_err = [], []
    for r in rec:
        for d in r["database"]:
            if d[0] == r["object"]:
                tx, ty, tyaw = r["true_pose"]
                pos_err.append(math.hypot(d[2] - tx, d[3] - ty))
                m = db[r["object"]]
                if not m.symmetric:
                    period = math.pi if m.object_class == "box" else 2 * math.pi  # a box looks the same turned
                    yaw_err.append(abs((d[4] - tyaw + period / 2) % period - period / 2))
    cal = load_calibration()
    s, c, _ = outcomes(rec, "database")
    p = cal.probability(s)
    pooled = pooled_outcomes(rec, include_novel=True)
    p_pooled = cal.probability(pooled["score"])
    cpu = [r["database_cpu_s"] for r in rec] + [r["novel_cpu_s"] for r in rec]
    failures = [
        {"object": r["object"], "index": r["index"], "top": r["database"][0][0] if r.get("database") else None,
         "true_rank": ([d[0] for d in r["database"]].index(r["object"]) + 1
                       if r.get("database") and r["object"] in [d[0] for d in r["database"]] else None),
         "reason": r.get("reason", "")}
        for r in rows if not r.get("database") or r["database"][0][0] != r["object"]
    ]
    summary = {
        "objects": len(names), "clouds": len(rows), "recognised": len(rec),
        "top1_accuracy": float(np.mean(top1)) if rec else None,
        "top5_accuracy": float(np.mean(top5)) if rec else None,
        "top1_correct": int(np.sum(top1)), "top5_correct": int(np.sum(top5)),
        "novel_sibling_first_rate": float(np.mean(sib)) if sib else None,
        "novel_sibling_first": int(np.sum(sib)),
        "position_error_median_m": float(np.median(pos_err)) if pos_err else None,
        "position_error_p90_m": float(np.percentile(pos_err, 90)) if pos_err else None,
        "yaw_error_median_deg": float(np.degrees(np.median(yaw_err))) if yaw_err else None,
        "yaw_error_p90_deg": float(np.degrees(np.percentile(yaw_err, 90))) if yaw_err else None,
        "median_recognition_cpu_s": timing["median"],
        "p90_recognition_cpu_s": timing["p90"],
        "max_recognition_cpu_s": timing["max"],
        "median_recognition_wall_s": timing["median_wall"],
        "median_recognition_cpu_s_while_rendering": float(np.median(cpu)) if cpu else None,
        "load_average_1min": timing["load_average"],
        "n_models": len(database),
        "distance_field_bytes": database.bank.nbytes,
        "distance_field_load_peak_bytes": int(peak),
        "calibration": cal.source,
        "calibration_ece_both_conditions": expected_calibration_error(p_pooled, pooled["correct"])
        if len(p_pooled) else None,
        "calibration_ece_database_condition": expected_calibration_error(p, c) if len(s) else None,
        "mean_probability_database_condition": float(p.mean()) if len(s) else None,
        "mean_probability_novel_condition": float(p_pooled[pooled["novel"]].mean()) if pooled["novel"].any() else None,
        "fraction_correct_both_conditions": float(pooled["correct"].mean()) if len(p_pooled) else None,
        "failures": failures,
    }
    report = {"summary": _jsonable(summary), "rows": rows,
              "made_by": {"function": "drake_grasp.calibration.recognition.evaluate_recognition",
                          "poses_per_object": poses_per_object, "seed": seed, "git_commit": _git_commit()}}
    if json_path is not None:
        Path(json_path).write_text(json.dumps(_jsonable(report), indent=1) + "\n")
    return report
