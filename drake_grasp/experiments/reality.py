"""Experiments of issue 15 under the error model: the world's difficulty, Table I with statistics, robustness.

Every experiment is a list of station trials (one test or training object at a random pose, its own seed,
so its own stereo noise and its own drawn errors, :mod:`drake_grasp.errors`) run by
:func:`drake_grasp.jobs.run_jobs`: one JSON line per trial, resumable, on dask workers. Within a trial every
planner sees the same scene and the same drawn errors, so the planners' outcomes are paired (McNemar).

* :func:`calibrate_world` -- the naive planner in the database condition on the *training* models, with the
  ``pr2`` preset's geometric errors scaled by each factor: pick the factor whose success rate is closest to
  the real PR2's 84 % (21 of 25), then fix it (the collaborative planner is never run here);
* :func:`table_one` -- Table I: planners {collaborative, naive, cluster, database} x conditions
  {database, novel} on the 25 test objects at 4 poses each (100 trials per cell), Wilson 95 % intervals,
  exact McNemar tests between the collaborative and the naive planner; writes Markdown, JSON and a bar plot;
* :func:`robustness_sweep` -- success against the camera calibration error's translation scale (0, 5, 10,
  15 mm per axis; the other errors as the model's) for the collaborative, naive and cluster planners on the
  test objects at 2 poses each; writes JSON and a plot with intervals.

Nothing here runs at import; each function is the whole (long) experiment. The statistics
(:func:`wilson_interval`, :func:`mcnemar_exact`) and the summaries are plain functions over rows.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np

from drake_grasp.scenario import ErrorModel

#: Table I's cells.
TABLE_PLANNERS = ("collaborative", "naive", "cluster", "database")
TABLE_CONDITIONS = ("database", "novel")
#: The real PR2's naive-planner success with database objects (paper, Table I: 21 of 25).
REAL_NAIVE_DATABASE_RATE = 21 / 25


# ---------------------------------------------------------------------------------------------------
# Statistics


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default); (0, 1) without trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """The exact (binomial) two-sided McNemar test between two planners' outcomes on the same trials.

    Returns
    -------
    dict: ``only_a`` (a succeeded, b failed), ``only_b``, and ``p_value`` (1 without discordant pairs).
    """
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    only_a = sum(1 for x, y in zip(a, b) if x and not y)
    only_b = sum(1 for x, y in zip(a, b) if y and not x)
    n = only_a + only_b
    if n == 0:
        return {"only_a": 0, "only_b": 0, "p_value": 1.0}
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2 ** n
    return {"only_a": only_a, "only_b": only_b, "p_value": min(1.0, 2 * tail)}


# ---------------------------------------------------------------------------------------------------
# Trials


def make_reality_jobs(names: Sequence[str], poses_per_object: int, errors: ErrorModel, *, seed: int = 0,
                      salt: str = "reality", tag: str = "") -> list:
    """Random scenes (:func:`drake_grasp.experiments.trials.random_poses`, each with its own noise and error
    seed) with an error model; different error models reuse the same scenes.

    Pose ``i`` of a model depends only on (the model, ``seed``, ``salt``, ``i``), so a run with more poses
    per object extends a smaller one: Table I at 1 pose is the first quarter of Table I at 4 poses, and
    its cells are reused.
    """
    from drake_grasp.experiments.trials import SceneJob, named_rng, random_poses

    jobs = []
    for name in names:
        for i in range(poses_per_object):
            rng = named_rng(seed, f"{salt}:{name}:{seed}:{i}")
            ((x, y, yaw),) = random_poses(1, rng)
            jobs.append(SceneJob(name, i, float(x), float(y), float(yaw), int(rng.integers(0, 2**31 - 1)),
                                 errors=errors, tag=tag))
    return jobs


@dc.dataclass(frozen=True)
class CellJob:
    """One (condition, planner) cell of one scene: the unit of work, so a run resumes cell by cell and a
    table extended by planners reuses every cell already run.

    Attributes
    ----------
    scene : drake_grasp.experiments.trials.SceneJob
        The scene with its error model (the same for every cell of the scene: paired outcomes).
    condition : "database", "novel" or "oracle".
    planner : one of :data:`drake_grasp.planning.systems.PLANNERS`.
    """

    scene: object
    condition: str
    planner: str

    @property
    def cell(self) -> str:
        return f"{self.condition}/{self.planner}"

    @property
    def key(self) -> str:
        return f"{self.scene.key}|{self.cell}"


def run_reality_cell(job: CellJob) -> dict:
    """One full station run of a scene with its drawn errors, by one planner in one condition."""
    from drake_grasp.station import run_scenario

    t0 = time.perf_counter()
    report = run_scenario(job.scene.scenario(), planner=job.planner, condition=job.condition)
    attempt = report.attempts[0] if report.attempts else None
    top = (attempt.detections[:1] if attempt else []) or [{}]
    return {"key": job.key, "scene": job.scene.key, "cell": job.cell, "errors": report.errors, "result": {
        "success": bool(report.success), "reason": report.reason, "n_grasps": report.plan.get("n_grasps", 0),
        "tried": attempt.tried if attempt else 0, "top_detection": top[0].get("model"),
        "executed_confidence": attempt.grasp["confidence"] if attempt else None,
        "second_views": report.second_views,  # collaborative+view: why a second view, and what it found
        "wall_s": round(time.perf_counter() - t0, 2)}}


def scene_rows(scenes: Sequence, cells: Sequence[tuple[str, str]], done: Sequence[dict]) -> list[dict]:
    """The cell results of :func:`run_reality_cell` (scene-major, in ``cells`` order) gathered per scene:
    ``key``, ``object``, ``pose``, ``seed``, the drawn ``errors`` and ``results`` by cell."""
    rows = []
    for i, scene in enumerate(scenes):
        part = done[i * len(cells):(i + 1) * len(cells)]
        rows.append({"key": scene.key, "object": scene.name, "pose": [scene.x, scene.y, scene.yaw],
                     "seed": scene.seed, "errors": part[0]["errors"] if part else None,
                     "results": {r["cell"]: r["result"] for r in part}})
    return rows


#: What the planners read besides their code: the calibrations and the grasp database's manifest.
_PLANNER_DATA = ("calibration/grasps.json", "calibration/cluster.json", "calibration/recognition.json",
                 "calibration/primitives.json", "database/manifest.json")
#: Packages whose source decides what is perceived and planned (the station's own modules are in
#: ``execution_key``) and how the scenes are drawn.
_PLANNER_PACKAGES = ("perception", "recognition", "planning", "core")


def reality_key(errors: ErrorModel) -> str:
    """Identity of a sweep's world and planners: how grasps are executed (``execution_key``), the error
    model's source and the error model itself, the planners' source and data (calibrations, database
    manifest) and the scene generator, so a result file is never reused after any of them changes."""
    from drake_grasp import errors as error_module, paths
    from drake_grasp.experiments import trials
    from drake_grasp.experiments.trials import execution_key

    h = hashlib.sha256(execution_key().encode())
    h.update(error_module.error_model_key(errors).encode())
    h.update(Path(trials.__file__).read_bytes())
    package = Path(error_module.__file__).parent
    for name in _PLANNER_PACKAGES:
        for source in sorted((package / name).glob("*.py")):
            h.update(source.read_bytes())
    for name in _PLANNER_DATA:
        path = paths.models_dir() / name
        h.update(path.read_bytes() if path.is_file() else b"-")
    return h.hexdigest()[:12]


def _work_dir(work_dir, name: str) -> Path:
    from drake_grasp import paths

    path = Path(work_dir) if work_dir is not None else paths.cache_dir() / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def _run(scenes, cells, results_path, workers, scheduler, progress, desc):
    from drake_grasp.jobs import run_jobs

    jobs = [CellJob(scene, condition, planner) for scene in scenes for condition, planner in cells]
    done = run_jobs(run_reality_cell, jobs, results_path, workers=workers, scheduler=scheduler,
                    progress=progress, desc=desc)
    return scene_rows(scenes, cells, done)


def grouped_ratio_bootstrap(numerators, denominators, groups, *, resamples: int = 2000, seed: int = 0,
                            level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of sum(numerators) / sum(denominators) when the items come in groups
    (an object's trials or grasps): whole groups are resampled with replacement, so items of one group,
    which agree more often than independent items, widen the interval as they should.

    Parameters
    ----------
    numerators, denominators : (n,) each item's contribution to the ratio's numerator and denominator.
    groups : (n,) the group of each item.

    Returns
    -------
    (low, high) over the resamples whose denominator is positive; (nan, nan) if none is.
    """
    num = np.asarray(numerators, float).reshape(-1)
    den = np.asarray(denominators, float).reshape(-1)
    groups = np.asarray(groups).reshape(-1)
    if not (len(num) == len(den) == len(groups)):
        raise ValueError(f"one numerator, denominator and group per item, got {len(num)}, {len(den)} and "
                         f"{len(groups)}")
    labels, index = np.unique(groups, return_inverse=True)
    if not len(labels):
        return float("nan"), float("nan")
    num_g = np.bincount(index, weights=num, minlength=len(labels))
    den_g = np.bincount(index, weights=den, minlength=len(labels))
    draw = np.random.default_rng(seed).integers(0, len(labels), size=(resamples, len(labels)))
    top, bottom = num_g[draw].sum(axis=1), den_g[draw].sum(axis=1)
    ok = bottom > 0
    if not ok.any():
        return float("nan"), float("nan")
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(top[ok] / bottom[ok], [tail, 100 - tail])
    return float(low), float(high)


def object_bootstrap_interval(objects: Sequence[str], outcomes: Sequence[bool], *, resamples: int = 4000,
                              seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of a success rate whose trials are grouped by object
    (:func:`grouped_ratio_bootstrap` with one success and one trial per trial); (0, 1) without trials.

    Parameters
    ----------
    objects : (n,) the object of each trial.
    outcomes : (n,) success of each trial.
    """
    if len(objects) != len(outcomes):
        raise ValueError(f"objects and outcomes need equal lengths, got {len(objects)} and {len(outcomes)}")
    if not len(objects):
        return 0.0, 1.0
    wins = np.asarray(outcomes, bool).astype(float)
    return grouped_ratio_bootstrap(wins, np.ones_like(wins), list(objects), resamples=resamples, seed=seed,
                                   level=level)


def summarize(rows: Sequence[dict], cells: Sequence[str]) -> dict:
    """Per cell: successes, trials, rate, Wilson 95 % interval (trials independent) and object-bootstrap
    95 % interval (trials grouped by object, :func:`object_bootstrap_interval`); the failures with their
    reasons."""
    out = {}
    for cell in cells:
        outcomes = [bool(r["results"][cell]["success"]) for r in rows]
        k, n = sum(outcomes), len(outcomes)
        low, high = wilson_interval(k, n)
        by_object = object_bootstrap_interval([r["object"] for r in rows], outcomes)
        out[cell] = {"successes": k, "trials": n, "rate": k / n if n else 0.0, "wilson95": [low, high],
                     "object_bootstrap95": list(by_object),
                     "failures": [{"object": r["object"], "key": r["key"], "reason": r["results"][cell]["reason"]}
                                  for r in rows if not r["results"][cell]["success"]]}
    return out


#: Failure categories of a trial's reason (first match wins), for the tables' failure summaries.
FAILURE_CATEGORIES = (("wider than the gripper", "too wide"), ("above 0.9", "no naive grasp"),
                      ("has no grasps", "no database grasp"), ("no feasible grasp", "none feasible"),
                      ("missed", "missed"), ("dropped", "dropped"), ("collision", "collision"))


def failure_category(reason: str) -> str:
    """A short name for a failed trial's ``reason``: ``too wide`` (no direction fits the opening), ``no naive
    grasp`` / ``no database grasp`` (the top detection offers none), ``none feasible`` (the IK filter rejected
    every grasp tried), ``missed`` / ``dropped`` (physics), ``collision``; else the reason itself."""
    text = str(reason)
    for needle, name in FAILURE_CATEGORIES:
        if needle in text:
            return name
    return text or "unknown"


def failure_summary(result: dict, cells: Sequence[str]) -> list[str]:
    """Markdown lines: per cell the failures by category, then per object the failed trials of each cell
    (``k/n`` and their categories); objects that never failed are left out."""
    lines = ["", "Failures by category:", "", "| cell | failed | by category |", "|---|---|---|"]
    failed = {cell: {} for cell in cells}  # cell -> object -> categories of its failed trials
    for cell in cells:
        fails = [(f["object"], failure_category(f["reason"])) for f in result["cells"][cell]["failures"]]
        for obj, category in fails:
            failed[cell].setdefault(obj, []).append(category)
        counts = Counter(category for _, category in fails)
        text = ", ".join(f"{n} {c}" for c, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
        lines.append(f"| {cell} | {len(fails)} | {text or '-'} |")
    trials = Counter(r["object"] for r in result["rows"])
    objects = sorted({o for per in failed.values() for o in per})
    if objects:
        lines += ["", "Failed trials per object (of its trials, with their categories):", "",
                  "| object | " + " | ".join(cells) + " |", "|---|" + "---|" * len(cells)]
        for o in objects:
            entries = []
            for cell in cells:
                cats = failed[cell].get(o, [])
                entries.append(f"{len(cats)}/{trials[o]} {', '.join(sorted(set(cats)))}" if cats else "")
            lines.append(f"| {o} | " + " | ".join(entries) + " |")
    return lines


def naive_grasp_counts(names: Sequence[str], threshold: float | None = None, calibration=None) -> dict:
    """How many precomputed grasps the naive planner returns for each model when it is the top detection:
    the database grasps whose success probability from their own quality (the Fig. 5 curve, no
    perturbations) exceeds ``threshold`` (default the planner's 0.9), out of all the model's grasps.

    Returns
    -------
    dict: model -> {``naive``, ``grasps``, ``max_probability``}.
    """
    from drake_grasp.curves import load_grasp_calibration
    from drake_grasp.planning.collaborative import NAIVE_THRESHOLD
    from drake_grasp.planning.grasp_database import load_model_grasps

    calibration = calibration or load_grasp_calibration()
    threshold = NAIVE_THRESHOLD if threshold is None else float(threshold)
    counts = {}
    for name in names:
        try:
            p = calibration.probability(load_model_grasps(name).quality)
        except FileNotFoundError:  # no database entry: the planner skips the model, it returns nothing
            p = np.zeros(0)
        counts[name] = {"naive": int((p > threshold).sum()), "grasps": int(len(p)),
                        "max_probability": round(float(p.max()), 4) if len(p) else 0.0}
    return counts


# ---------------------------------------------------------------------------------------------------
# The world's difficulty (calibrated on the naive baseline, training models only)


def calibrate_world(scales: Sequence[float] = (0.5, 1.0, 1.5, 2.0, 3.0), *, base: ErrorModel | None = None,
                    names: Sequence[str] | None = None, poses_per_object: int = 2, seed: int = 0,
                    target: float = REAL_NAIVE_DATABASE_RATE, workers: int = 1, scheduler: str | None = None,
                    work_dir=None, progress: bool = True) -> dict:
    """The naive planner (database condition) on the training models with the geometric errors of ``base``
    (default the ``pr2`` preset) scaled by each factor (:func:`drake_grasp.errors.scaled`).

    Returns
    -------
    dict: per scale the summary (rate, Wilson interval, failures), the chosen scale (rate closest to
    ``target``) and its error model (to fix as the default), and the rows.
    """
    from drake_grasp import errors as error_module
    from drake_grasp.objects.models import train_set

    base = base if base is not None else error_module.preset("pr2")
    names = list(names) if names is not None else train_set()
    cell = "database/naive"
    work = _work_dir(work_dir, "reality_world")
    per_scale, all_rows = {}, {}
    for scale in scales:
        model = error_module.scaled(base, float(scale))
        tag = f"scale{scale:g}"
        jobs = make_reality_jobs(names, poses_per_object, model, seed=seed, salt="world", tag=tag)
        path = work / f"world-seed{seed}-{tag}-x{reality_key(model)}.jsonl"
        rows = _run(jobs, [("database", "naive")], path, workers, scheduler, progress, f"world x{scale:g}")
        per_scale[f"{scale:g}"] = summarize(rows, [cell])[cell] | {"errors": dc.asdict(model)}
        all_rows[f"{scale:g}"] = rows
    chosen = min(per_scale, key=lambda s: abs(per_scale[s]["rate"] - target))
    return {"target": target, "cell": cell, "models": names, "poses_per_object": poses_per_object,
            "scales": per_scale, "chosen_scale": float(chosen), "chosen_errors": per_scale[chosen]["errors"],
            "rows": all_rows}


# ---------------------------------------------------------------------------------------------------
# Table I


def table_one(errors: ErrorModel | None = None, *, names: Sequence[str] | None = None, poses_per_object: int = 4,
              planners: Sequence[str] = TABLE_PLANNERS, conditions: Sequence[str] = TABLE_CONDITIONS, seed: int = 0,
              workers: int = 1, scheduler: str | None = None, work_dir=None, out_dir=None,
              progress: bool = True, hard: bool = False) -> dict:
    """Table I through the station under an error model (default: the ``pr2`` preset); with ``hard``, on
    the hard set (:mod:`drake_grasp.experiments.hard_set`: each object cut by the image border, the handled
    ones with the handle hidden and edge-on, the boxes edge-on) instead of random poses.

    Writes ``table_one.md``, ``table_one.json`` and ``table_one.png`` to ``out_dir`` (default the work
    folder) and returns the JSON's content: per cell the successes, rate and Wilson interval, per condition
    the exact McNemar test between the collaborative and the naive planner, the failures, the rows.
    """
    from drake_grasp import errors as error_module
    from drake_grasp.objects.models import test_set

    errors = errors if errors is not None else error_module.preset("pr2")
    names = list(names) if names is not None else test_set()
    cells = [(c, p) for c in conditions for p in planners]
    work = _work_dir(work_dir, "reality_table")
    if hard:
        from drake_grasp.experiments.hard_set import make_hard_jobs

        jobs = [dc.replace(j, errors=errors) for j in make_hard_jobs(names, seed)]
    else:
        jobs = make_reality_jobs(names, poses_per_object, errors, seed=seed, salt="table1", tag="table1")
    # One file per world and scene set, whatever the planners: a table extended later reuses every cell.
    rows = _run(jobs, cells, work / f"table1{'-hard' if hard else ''}-seed{seed}-x{reality_key(errors)}.jsonl",
                workers, scheduler, progress, "Table I")
    cell_names = [f"{c}/{p}" for c, p in cells]
    result = {"errors": dc.asdict(errors), "models": names, "poses_per_object": None if hard else poses_per_object,
              "scenes": len(jobs),
              "hard": bool(hard),
              "cells": summarize(rows, cell_names), "mcnemar": {}, "rows": rows}
    if "naive" in planners:
        from drake_grasp.planning.collaborative import NAIVE_THRESHOLD

        result["naive_threshold"] = NAIVE_THRESHOLD
        result["naive_grasps"] = naive_grasp_counts(names)
    if "collaborative" in planners and "naive" in planners:
        for c in conditions:
            a = [bool(r["results"][f"{c}/collaborative"]["success"]) for r in rows]
            b = [bool(r["results"][f"{c}/naive"]["success"]) for r in rows]
            result["mcnemar"][c] = mcnemar_exact(a, b)
    # The collaborative planner against each single representation too (the cluster alone may tie it).
    baselines = [p for p in planners if p in ("cluster", "database")]
    if "collaborative" in planners and baselines:
        result["mcnemar_baselines"] = {
            c: {p: mcnemar_exact([bool(r["results"][f"{c}/collaborative"]["success"]) for r in rows],
                                 [bool(r["results"][f"{c}/{p}"]["success"]) for r in rows])
                for p in baselines} for c in conditions}
    # Beyond the paper: each extended collaborative planner against the plain one, on the same trials.
    variants = [p for p in planners if p.startswith("collaborative+")]
    if "collaborative" in planners and variants:
        result["mcnemar_variants"] = {
            c: {v: mcnemar_exact([bool(r["results"][f"{c}/{v}"]["success"]) for r in rows],
                                 [bool(r["results"][f"{c}/collaborative"]["success"]) for r in rows])
                for v in variants} for c in conditions}
    out = Path(out_dir) if out_dir is not None else work
    out.mkdir(parents=True, exist_ok=True)
    (out / "table_one.json").write_text(json.dumps(result, indent=1))
    (out / "table_one.md").write_text(table_markdown(result, planners, conditions))
    _bar_plot(result, planners, conditions, out / "table_one.png")
    return result


def _rate_table(result: dict, planners, conditions, cell_text) -> list[str]:
    """Markdown rows of a planner x condition table whose entries are ``cell_text(cell summary)``."""
    lines = ["| planner | " + " | ".join(conditions) + " |", "|---|" + "---|" * len(conditions)]
    for p in planners:
        lines.append(f"| {p} | " + " | ".join(cell_text(result["cells"][f"{c}/{p}"]) for c in conditions) + " |")
    return lines


def table_markdown(result: dict, planners: Sequence[str], conditions: Sequence[str]) -> str:
    """Table I as Markdown: one row per planner, one column per condition (successes/trials, rate, interval),
    then the McNemar tests."""
    def wilson(s):
        low, high = s["wilson95"]
        return f"{s['successes']}/{s['trials']} ({100 * s['rate']:.0f} %, {100 * low:.0f}-{100 * high:.0f})"

    def by_object(s):
        low, high = s["object_bootstrap95"]
        return f"{100 * s['rate']:.0f} % ({100 * low:.0f}-{100 * high:.0f})"

    lines = _rate_table(result, planners, conditions, wilson)
    if all("object_bootstrap95" in result["cells"][f"{c}/{p}"] for p in planners for c in conditions):
        lines += ["", "The same rates with 95 % intervals from a bootstrap over the objects (a model's poses "
                  "resampled together):", ""] + _rate_table(result, planners, conditions, by_object)
    for c, test in result.get("mcnemar", {}).items():
        lines.append("")
        lines.append(f"{c}: exact McNemar, collaborative vs naive: {test['only_a']} trials only collaborative, "
                     f"{test['only_b']} only naive, p = {test['p_value']:.3g}")
    for c, tests in result.get("mcnemar_baselines", {}).items():
        for p, test in tests.items():
            lines.append("")
            lines.append(f"{c}: exact McNemar, collaborative vs {p}: {test['only_a']} trials only collaborative, "
                         f"{test['only_b']} only {p}, p = {test['p_value']:.3g}")
    for c, tests in result.get("mcnemar_variants", {}).items():
        for v, test in tests.items():
            lines.append("")
            lines.append(f"{c}: exact McNemar, {v} vs collaborative: {test['only_a']} trials only {v}, "
                         f"{test['only_b']} only collaborative, p = {test['p_value']:.3g}")
    if result.get("rows"):
        lines += failure_summary(result, [f"{c}/{p}" for c in conditions for p in planners])
    counts = result.get("naive_grasps")
    if counts:
        empty = sorted(m for m, c in counts.items() if c["naive"] == 0)
        lines += ["", "Grasps the naive planner returns when a model is the top detection (success probability of "
                  f"the grasp's own quality above {result.get('naive_threshold', 0.9):g}, of the model's database "
                  "grasps):", "",
                  "| model | naive | of | best P |", "|---|---|---|---|"]
        lines += [f"| {m} | {c['naive']} | {c['grasps']} | {c['max_probability']:.3f} |" for m, c in counts.items()]
        lines += ["", f"{len(empty)} of {len(counts)} models have none" + (f": {', '.join(empty)}" if empty else "")]
    return "\n".join(lines) + "\n"


def _bar_plot(result: dict, planners, conditions, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / len(planners)
    for i, p in enumerate(planners):
        rates = [result["cells"][f"{c}/{p}"]["rate"] for c in conditions]
        low = [r - result["cells"][f"{c}/{p}"]["wilson95"][0] for r, c in zip(rates, conditions)]
        high = [result["cells"][f"{c}/{p}"]["wilson95"][1] - r for r, c in zip(rates, conditions)]
        x = np.arange(len(conditions)) + (i - (len(planners) - 1) / 2) * width
        ax.bar(x, rates, width, yerr=[low, high], capsize=3, label=p)
    ax.set_xticks(np.arange(len(conditions)), conditions)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("grasped (Wilson 95 % interval)")
    ax.set_title("Table I through the station, with execution errors")
    n = result["cells"][f"{conditions[0]}/{planners[0]}"]["trials"]
    ax.set_xlabel(f"condition ({n} trials per bar)")
    # Below the axes: inside, the legend would cover bars that all reach high.
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=min(len(planners), 4))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------
# Robustness sweep


def robustness_sweep(translations_mm: Sequence[float] = (0.0, 5.0, 10.0, 15.0), *, base: ErrorModel | None = None,
                     names: Sequence[str] | None = None, poses_per_object: int = 2,
                     planners: Sequence[str] = ("collaborative", "naive", "cluster"), condition: str = "database",
                     seed: int = 0, workers: int = 1, scheduler: str | None = None, work_dir=None, out_dir=None,
                     progress: bool = True) -> dict:
    """Success against the camera calibration error's translation (per-axis standard deviation), the other
    errors those of ``base`` (default the ``pr2`` preset). Every level uses the same scenes and seeds, so the
    levels differ by the error's size only (the draws are scaled, :func:`drake_grasp.errors.draw_errors`).

    Writes ``robustness.json`` and ``robustness.png``.
    """
    from drake_grasp import errors as error_module
    from drake_grasp.objects.models import test_set

    base = base if base is not None else error_module.preset("pr2")
    names = list(names) if names is not None else test_set()
    cells = [(condition, p) for p in planners]
    work = _work_dir(work_dir, "reality_robustness")
    levels, level_rows = {}, {}
    for t in translations_mm:
        model = dc.replace(base, camera_translation_sd=t / 1000.0, friction_range=list(base.friction_range),
                           mass_scale_range=list(base.mass_scale_range))
        tag = f"t{t:g}mm"
        jobs = make_reality_jobs(names, poses_per_object, model, seed=seed, salt="robustness", tag=tag)
        rows = _run(jobs, cells, work / f"robustness-seed{seed}-{tag}-x{reality_key(model)}.jsonl", workers,
                    scheduler, progress, f"robustness {t:g} mm")
        levels[f"{t:g}"] = summarize(rows, [f"{condition}/{p}" for p in planners])
        level_rows[f"{t:g}"] = rows
    result = {"base_errors": dc.asdict(base), "condition": condition, "models": names,
              "poses_per_object": poses_per_object, "translations_mm": list(translations_mm), "levels": levels,
              "mcnemar_vs_first": level_tests(level_rows, [f"{condition}/{p}" for p in planners])}
    if "collaborative" in planners:
        result["mcnemar_between"] = {level: planner_tests(cells, f"{condition}/collaborative")
                                     for level, cells in levels.items()}
    out = Path(out_dir) if out_dir is not None else work
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness.json").write_text(json.dumps(result, indent=1))
    _sweep_plot(result, planners, out / "robustness.png")
    return result


def _untagged(scene_key: str) -> str:
    """A scene's key without its run tag (``model/pose/seed/tag`` -> ``model/pose/seed``): the same trial
    at every level of a sweep."""
    return scene_key.rsplit("/", 1)[0]


def level_tests(level_rows: dict, cells: Sequence[str]) -> dict:
    """Exact McNemar tests of each level against the first, per cell, on the paired trials: the levels
    share scenes, seeds and error directions (the i-th row of every level is the same trial, only the
    error's size differs)."""
    names = list(level_rows)
    if not names:
        return {}
    first = level_rows[names[0]]
    out = {}
    for level in names[1:]:
        rows = level_rows[level]
        if [_untagged(r["key"]) for r in rows] != [_untagged(r["key"]) for r in first]:
            raise ValueError(f"level {level} does not pair with level {names[0]}: different trials")
        out[level] = {cell: mcnemar_exact([bool(r["results"][cell]["success"]) for r in first],
                                          [bool(r["results"][cell]["success"]) for r in rows]) for cell in cells}
    return out


def planner_tests(cells: dict, reference: str) -> dict:
    """Exact McNemar tests of the ``reference`` cell against every other cell of one :func:`summarize` result.

    The cells of one summary share their trials (each row holds every cell's result), so a trial is
    discordant exactly when its key is among one cell's failures only; the failure lists are complete, which
    lets a committed summary be tested without its rows. Only the trial counts are checked to agree; the
    cells must come from one summary.

    Returns
    -------
    dict: cell -> :func:`mcnemar_exact` of (reference, cell): ``only_a`` the trials only the reference won.
    """
    if reference not in cells:
        raise ValueError(f"no cell {reference!r} to test against (cells: {', '.join(cells)})")
    failed = {}
    for cell, summary in cells.items():
        keys = [f["key"] for f in summary["failures"]]
        if len(set(keys)) != len(keys):
            raise ValueError(f"{cell} lists a failed trial twice: its trials are not one per key")
        failed[cell] = set(keys)
    out = {}
    for cell, summary in cells.items():
        if cell == reference:
            continue
        if summary["trials"] != cells[reference]["trials"]:
            raise ValueError(f"{cell} has {summary['trials']} trials, {reference} {cells[reference]['trials']}: "
                             "not the same trials (cells of one summary share theirs)")
        only_ref, only_cell = len(failed[cell] - failed[reference]), len(failed[reference] - failed[cell])
        out[cell] = mcnemar_exact([True] * only_ref + [False] * only_cell, [False] * only_ref + [True] * only_cell)
    return out


def _sweep_plot(result: dict, planners, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    t = result["translations_mm"]
    spread = 0.04 * (max(t) - min(t) if len(t) > 1 else 1.0)  # side by side: the intervals overlap
    for i, p in enumerate(planners):
        cell = f"{result['condition']}/{p}"
        stats = [result["levels"][f"{x:g}"][cell] for x in t]
        rates = [s["rate"] for s in stats]
        x_shown = [x + (i - (len(planners) - 1) / 2) * spread for x in t]
        ax.errorbar(x_shown, rates, yerr=[[r - s["wilson95"][0] for r, s in zip(rates, stats)],
                                    [s["wilson95"][1] - r for r, s in zip(rates, stats)]],
                    marker="o", capsize=3, label=p)
    ax.set_xlabel("camera calibration error, translation (mm, standard deviation per axis)")
    ax.set_ylabel("grasped (Wilson 95 % interval)")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
