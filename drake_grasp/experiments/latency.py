"""Latency of the collaborative pipeline, stage by stage (issue 13): ``drake-grasp bench latency``.

For each test object at one pose (default: x = 0.65, y = -0.05, yaw = 0.4, seed 0) and each condition
(``database``: recognition over the whole database; ``novel``: the object's own model left out), the
head-camera cloud is rendered and segmented, the object's cluster recognised, and the collaborative plan
made. Per stage the benchmark reports the median, the 90th percentile and the maximum over the
(object, condition) runs:

``render``        the head camera's point cloud (RgbdSensor, stereo noise, DepthImageToPointCloud);
``segment``       :func:`~drake_grasp.perception.segmentation.segment_cloud` on that cloud;
``recognize``     :func:`~drake_grasp.recognition.recognizer.recognize_cluster` (10 detections);
``cluster_plan``  :func:`~drake_grasp.planning.cluster.plan_cluster_grasps`;
``proposals``     :func:`~drake_grasp.planning.database.representations` (each detection's evaluator,
                  and the grasps of those the combiner pools moved to the world);
``eval/<rep>``    cross-evaluation, per representation: ``eval/cluster``, ``eval/d1`` .. ``eval/d10``
                  (the detections by rank), ``eval/detections`` (their sum), ``eval/total``;
``combine``       :func:`~drake_grasp.core.combine` without the evaluators' time (weights,
                  pooling, bounds, threshold, merge);
``plan``          :func:`~drake_grasp.planning.collaborative.plan_collaborative` itself, end to end
                  (cluster + detections in, ranked grasps out): the figure the targets refer to;
``total``         segment + recognize + plan: from the cloud to the ranked grasps;
``segment_cpu``, ``recognize_cpu``, ``plan_cpu``, ``total_cpu``  the same as process CPU time (less
                  disturbed by other processes on a shared machine).

Every timed stage is repeated (``repeats``, default 3, after one untimed warm-up plan whose time is
kept as ``first_plan_s``: the per-model caches are built there) and its median taken per run. The
stage breakdown replays :func:`plan_collaborative`'s steps with timed evaluators and is checked to give
the same grasps (``same_grasps``).

The **explicit path** evaluates every pooled proposal on every trusted detected model with the explicit
quality metric (:func:`~drake_grasp.planning.database.evaluate_explicit`, Eq. 4 perturbations), as
``plan_collaborative(..., explicit=True)`` without any pruning. Two ways to time it:

* ``explicit="sampled"`` (default): the explicit metric's time per grasp is measured for each detected
  model on ``explicit_sample`` pooled grasps and multiplied by the number of pooled grasps, plus the
  cluster plan, the proposals and the cluster's own evaluation of the whole pool (measured); the JSON
  marks these rows ``"explicit_mode": "sampled"`` (an extrapolation from measured rates);
* ``explicit="full"``: ``plan_collaborative(explicit=True, lazy=False)`` is run and timed once (minutes
  per object with several detections);
* ``explicit="none"``: skipped.

The ratio explicit / regression is taken per run (explicit plan time over the regression plan's
median) over the runs with at least one trusted detection (weight > 0.001) and something to evaluate
(with the cluster alone, or nothing pooled, both paths are the same computation) and summarised by its median (the target's figure), minimum, maximum and
aggregate (total explicit time over total regression time).

Targets (issue 13, one core): plan median <= 50 ms and worst object <= 150 ms in both conditions;
segment + recognize + plan median <= 150 ms; explicit / regression >= 500. ``summary["targets"]`` says
which are met. Run pinned to one core (``cpu``; OpenBLAS limited to one thread) and quote the load
average (``load1`` per run and in the summary). The process's allocator keeps freed memory
(:func:`drake_grasp.allocator.configure_from_environment`, recorded as ``config["allocator"]``), as in
every ``drake-grasp`` command (``DRAKE_GRASP_ALLOCATOR=default``: glibc's own settings).

Python::

    from drake_grasp.experiments.latency import run_latency_benchmark, print_summary
    result = run_latency_benchmark(json_path="latency.json")   # all 25 test objects, both conditions
    print_summary(result)

Command line (wired in :mod:`drake_grasp.cli`): ``drake-grasp bench latency [--objects a,b]
[--repeats 3] [--explicit sampled|full|none] [--json FILE]``.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np

#: The issue's default pose: x, y (m) and yaw (rad) of the object on the table; and the seed.
DEFAULT_POSE = (0.65, -0.05, 0.4)
CONDITIONS = ("database", "novel")
EXPLICIT_MODES = ("sampled", "full", "none")
MAX_DETECTIONS = 10

#: Targets of issue 13 (seconds; the ratio is dimensionless).
TARGETS = {"plan_median_s": 0.050, "plan_max_s": 0.150, "total_median_s": 0.150, "explicit_ratio_min": 500.0}

STAGES = ("render", "segment", "recognize", "cluster_plan", "proposals", "eval/cluster",
          *(f"eval/d{i}" for i in range(1, MAX_DETECTIONS + 1)), "eval/detections", "eval/total", "combine",
          "plan", "total")
#: The same two figures as process CPU time (less disturbed by other processes on a shared machine).
CPU_STAGES = ("segment_cpu", "recognize_cpu", "plan_cpu", "total_cpu")


def _load1() -> float:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return float("nan")


@contextlib.contextmanager
def _pinned(cpu: int | None):
    """Pin the process to ``cpu`` (None: leave as is) and limit OpenBLAS to one thread."""
    from drake_grasp.core.bench import _blas_libraries

    old = None
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        old = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {int(cpu)})
    restore = []
    for setter, getter in _blas_libraries():
        restore.append((setter, getter() if getter is not None else None))
        setter(1)
    try:
        yield
    finally:
        for setter, prev in restore:
            if prev is not None and prev > 0:
                setter(int(prev))
        if old is not None:
            os.sched_setaffinity(0, old)


class _Timed:
    """An evaluator that adds the time of every call (and of every method called on it) to ``seconds``."""

    def __init__(self, evaluator):
        self._evaluator = evaluator
        self.seconds = 0.0
        self.calls = 0
        self.grasps = 0

    def __call__(self, X, **kwargs):  # kwargs: e.g. the combiner's checked=True (accepts_checked)
        t = time.perf_counter()
        try:
            return self._evaluator(X, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t
            self.calls += 1
            self.grasps += len(X)

    def __getattr__(self, name):
        attr = getattr(self._evaluator, name)
        if not callable(attr):
            return attr

        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return attr(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t

        return timed


def perceive(name: str, pose=DEFAULT_POSE, seed: int = 0):
    """Render and segment one test object's scene. Returns (points, cluster, table, render_s, segment_s)
    with the object's cluster (the one nearest its placement), or a cluster of None."""
    from drake_grasp.perception.segmentation import nearest_cluster
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import look

    scenario = load_scenario()
    x, y, yaw = pose
    scenario.objects = [ObjectPlacement(model=name, x=float(x), y=float(y), yaw=float(yaw))]
    scenario.seed = int(seed)
    obs, _, _ = look(scenario)
    seg = obs.segmentation
    target = nearest_cluster(seg, (x, y))
    cluster = seg.clusters[target] if target is not None else None
    return obs.points, cluster, seg.table, obs.render_s, obs.segment_s


def _median_time(fn, repeats: int):
    """(median wall seconds, median process-CPU seconds, last result) over ``repeats`` calls."""
    times, cpu, out = [], [], None
    for _ in range(max(1, repeats)):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        cpu.append(time.process_time() - c)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(np.median(cpu)), out


def plan_stages(cluster, table, detections, calibration=None) -> dict:
    """One collaborative plan with per-stage times: the steps of
    :func:`~drake_grasp.planning.collaborative.plan_collaborative` with timed evaluators.

    Returns a dict of stage seconds (``cluster_plan``, ``proposals``, ``eval/cluster``, ``eval/d<i>``,
    ``eval/detections``, ``eval/total``, ``combine``), ``grasps`` (the ranked GraspSet), ``n_pool``,
    ``weights`` and ``evaluated`` (grasps each representation was asked to evaluate).
    """
    from drake_grasp.core import GraspSet, combine, representation_weights
    from drake_grasp.curves import load_cluster_calibration
    from drake_grasp.planning import database as database_planner
    from drake_grasp.planning.cluster import cluster_evaluator, plan_cluster_grasps

    cal = calibration if calibration is not None else load_cluster_calibration()
    out = {}
    t = time.perf_counter()
    plan = plan_cluster_grasps(cluster, table, calibration=cal)
    out["cluster_plan"] = time.perf_counter() - t
    t = time.perf_counter()
    reps = database_planner.representations(detections)
    w_cluster, w_detect = representation_weights([r.probability for r in reps])
    # As combine_plans: only the pooled representations' proposals are moved to the world.
    proposals = [plan.grasps] + [r.proposals if w > 0.001 else GraspSet.empty() for r, w in zip(reps, w_detect)]
    out["proposals"] = time.perf_counter() - t
    t = time.perf_counter()
    evaluators = [_Timed(cluster_evaluator(cluster, table, calibration=cal))] + [_Timed(r.evaluator) for r in reps]
    result = combine(proposals, evaluators, [w_cluster, *w_detect], return_components=True)
    combine_s = time.perf_counter() - t
    eval_s = [e.seconds for e in evaluators]
    out["eval/cluster"] = eval_s[0]
    for i in range(1, MAX_DETECTIONS + 1):
        out[f"eval/d{i}"] = eval_s[i] if i < len(eval_s) else 0.0
    out["eval/detections"] = float(sum(eval_s[1:]))
    out["eval/total"] = float(sum(eval_s))
    out["combine"] = combine_s - out["eval/total"]
    weights = np.r_[w_cluster, w_detect]
    active = weights > 0.001
    out["n_pool"] = int(sum(len(p) for p, a in zip(proposals, active) if a))
    out["grasps"] = result.grasps if isinstance(result.grasps, GraspSet) else result
    out["weights"] = weights
    out["evaluated"] = [e.grasps for e in evaluators]
    out["_reps"] = reps
    out["_proposals"] = proposals
    return out


def _same_grasps(a, b) -> bool:
    return (len(a) == len(b) and np.array_equal(a.X, b.X) and np.array_equal(a.confidence, b.confidence)
            and np.array_equal(np.asarray(a.source), np.asarray(b.source)))


def _explicit_sampled(cluster, table, stages: dict, n_sample: int, rng, calibration) -> dict:
    """Explicit path estimate: measured per-grasp explicit time of each trusted detection, times the pool."""
    from drake_grasp.core import GraspSet
    from drake_grasp.planning import database as database_planner
    from drake_grasp.planning.cluster import evaluate_on_cluster

    weights, reps = stages["weights"], stages["_reps"]
    active = weights > 0.001
    pool = GraspSet.concatenate([p for p, a in zip(stages["_proposals"], active) if a])
    n = len(pool)
    per_model = {}
    total = stages["cluster_plan"] + stages["proposals"]
    if n:
        t = time.perf_counter()
        evaluate_on_cluster(pool.X, cluster, table, calibration=calibration)
        cluster_full = time.perf_counter() - t
        total += cluster_full
        for r, a in zip(reps, active[1:]):
            if not a:
                continue
            pick = rng.choice(n, min(n_sample, n), replace=False)
            database_planner.evaluate_explicit(pool.X[pick[:1]], r.model, r.X_WO)  # builds the model's metric
            t = time.perf_counter()
            database_planner.evaluate_explicit(pool.X[pick], r.model, r.X_WO)
            per = (time.perf_counter() - t) / len(pick)
            per_model[r.model] = round(1e3 * per, 4)
            total += per * n
    else:
        cluster_full = 0.0
    return {"explicit_mode": "sampled", "explicit_plan_s": total, "explicit_ms_per_grasp": per_model,
            "explicit_cluster_eval_s": cluster_full, "explicit_pool": n}


def _explicit_full(cluster, table, detections, calibration) -> dict:
    from drake_grasp.planning.collaborative import plan_collaborative

    t = time.perf_counter()
    try:
        plan_collaborative(cluster, table, detections, explicit=True, cluster_calibration=calibration, lazy=False)
    except TypeError:  # a combine without the ``lazy`` option: it evaluates every proposal anyway
        plan_collaborative(cluster, table, detections, explicit=True, cluster_calibration=calibration)
    return {"explicit_mode": "full", "explicit_plan_s": time.perf_counter() - t}


def run_latency_benchmark(names=None, *, conditions=CONDITIONS, pose=DEFAULT_POSE, seed: int = 0,
                          repeats: int = 3, explicit: str = "sampled", explicit_sample: int = 48,
                          cpu: int | None = None, json_path=None, progress: bool = True) -> dict:
    """Time the collaborative pipeline stage by stage on the test objects (see the module notes).

    Parameters
    ----------
    names : object names (default: the 25 test objects, :func:`drake_grasp.objects.models.test_set`).
    conditions : ``"database"`` and/or ``"novel"``.
    pose, seed : the scene of every object.
    repeats : timed repetitions of segment, recognize and plan per run (medians are kept).
    explicit : ``"sampled"``, ``"full"`` or ``"none"``: how the explicit path is timed.
    explicit_sample : grasps per detected model whose explicit evaluation is timed (``"sampled"``).
    cpu : pin the process to this CPU while timing (None: the current affinity); OpenBLAS runs on one
        thread either way.
    json_path : write the result there as JSON.

    Returns
    -------
    dict with ``rows`` (one per object and condition: stage seconds, n_pool, n_grasps, weights, explicit
    time and ratio, load1) and ``summary`` (per condition and overall: median, p90, max of every stage,
    ``worst`` object per stage, the ratio's median and minimum, the targets and whether each is met).
    """
    from tqdm import tqdm

    from drake_grasp.allocator import configure_from_environment
    from drake_grasp.curves import load_cluster_calibration
    from drake_grasp.objects.models import test_set
    from drake_grasp.perception.segmentation import nearest_cluster, segment_cloud
    from drake_grasp.planning.collaborative import plan_collaborative
    from drake_grasp.recognition.recognizer import recognize_cluster

    if explicit not in EXPLICIT_MODES:
        raise ValueError(f"explicit must be one of {EXPLICIT_MODES}, got {explicit!r}")
    names = list(names) if names is not None else test_set()
    rng = np.random.default_rng(seed)
    cal = load_cluster_calibration()
    rows = []
    allocator = configure_from_environment()  # as every drake-grasp command (drake_grasp.allocator)
    with _pinned(cpu):
        for name in tqdm(names, desc="latency", disable=not progress):
            points, cluster0, table0, render_s, _ = perceive(name, pose, seed)
            seg_s, seg_cpu, seg = _median_time(lambda: segment_cloud(points), repeats)
            target = nearest_cluster(seg, pose[:2])
            cluster = seg.clusters[target] if target is not None else None
            table = seg.table
            for condition in conditions:
                row = {"object": name, "condition": condition, "load1": _load1(), "render": render_s,
                       "segment": seg_s}
                if cluster is None:
                    row.update(reason=f"no cluster ({seg.reason})")
                    rows.append(row)
                    continue
                exclude = (name,) if condition == "novel" else ()
                try:
                    rec_s, rec_cpu, dets = _median_time(lambda: recognize_cluster(cluster, table, exclude=exclude),
                                                        repeats)
                except ValueError as exc:
                    rec_s, rec_cpu, dets = 0.0, 0.0, []
                    row["recognition_reason"] = str(exc)
                row["recognize"] = rec_s
                t = time.perf_counter()
                plan = plan_collaborative(cluster, table, dets, cluster_calibration=cal)
                row["first_plan_s"] = time.perf_counter() - t
                plan_s, plan_cpu, plan = _median_time(lambda: plan_collaborative(cluster, table, dets,
                                                                                 cluster_calibration=cal),
                                            repeats)
                row["plan"] = plan_s
                row["total"] = seg_s + rec_s + plan_s
                row["segment_cpu"] = seg_cpu
                row["recognize_cpu"] = rec_cpu
                row["plan_cpu"] = plan_cpu
                row["total_cpu"] = seg_cpu + rec_cpu + plan_cpu
                staged = [plan_stages(cluster, table, dets, cal) for _ in range(max(1, repeats))]
                for key in STAGES:
                    if key in staged[0]:
                        row[key] = float(np.median([s[key] for s in staged]))
                last = staged[-1]
                row["same_grasps"] = _same_grasps(last["grasps"], plan.grasps)
                row["n_pool"] = last["n_pool"]
                row["n_grasps"] = int(len(plan.grasps))
                row["n_detections"] = len(dets)
                row["weights"] = [round(float(w), 4) for w in last["weights"]]
                row["evaluated"] = last["evaluated"]
                if explicit == "sampled":
                    row.update(_explicit_sampled(cluster, table, last, explicit_sample, rng, cal))
                elif explicit == "full":
                    row.update(_explicit_full(cluster, table, dets, cal))
                if explicit != "none":
                    row["explicit_ratio"] = row["explicit_plan_s"] / plan_s if plan_s > 0 else float("nan")
                rows.append(row)
    result = {"rows": rows, "summary": summarize(rows), "config": {
        "objects": names, "conditions": list(conditions), "pose": list(pose), "seed": seed, "repeats": repeats,
        "explicit": explicit, "explicit_sample": explicit_sample, "cpu": cpu, "allocator": allocator,
        "load1_end": _load1()}}
    if json_path is not None:
        Path(json_path).write_text(json.dumps(result, indent=1, default=_json_default) + "\n")
    return result


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    raise TypeError(type(o).__name__)


def _stats(rows, key) -> dict | None:
    vals = [(r[key], r["object"]) for r in rows if key in r and np.isfinite(r[key])]
    if not vals:
        return None
    v = np.array([x for x, _ in vals])
    worst = max(vals, key=lambda p: p[0])
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max()),
            "worst": worst[1], "n": len(v)}


def summarize(rows) -> dict:
    """Per condition and overall: median, p90, max (and the worst object) of every stage and of the
    explicit / regression ratio; the targets and whether they are met."""
    out = {}
    groups = {c: [r for r in rows if r["condition"] == c] for c in dict.fromkeys(r["condition"] for r in rows)}
    groups["all"] = list(rows)
    for label, group in groups.items():
        stats = {k: s for k in (*STAGES, *CPU_STAGES, "first_plan_s") if (s := _stats(group, k)) is not None}
        # The explicit metric only enters plans with a trusted detection (weight > 0.001); with the
        # cluster alone both paths are the same computation, so those runs are left out of the ratio.
        runs = [r for r in group if "explicit_ratio" in r and np.isfinite(r["explicit_ratio"])
                and any(w > 0.001 for w in r["weights"][1:]) and r.get("n_pool", 0) > 0]
        if runs:
            ratio = [r["explicit_ratio"] for r in runs]
            stats["explicit_ratio"] = {
                "median": float(np.median(ratio)), "min": float(np.min(ratio)), "max": float(np.max(ratio)),
                "aggregate": float(sum(r["explicit_plan_s"] for r in runs) / sum(r["plan"] for r in runs)),
                "worst": min(runs, key=lambda r: r["explicit_ratio"])["object"], "n": len(runs)}
        load = [r["load1"] for r in group if np.isfinite(r.get("load1", np.nan))]
        stats["load1"] = {"min": min(load), "max": max(load)} if load else None
        stats["same_grasps"] = all(r.get("same_grasps", True) for r in group)
        out[label] = stats
    met = {}
    for c in groups:
        if c == "all":
            continue
        s = out[c]
        for key, label in (("plan", "wall"), ("plan_cpu", "CPU")):
            if key in s:
                met[f"{c}: plan median <= 50 ms ({label})"] = s[key]["median"] <= TARGETS["plan_median_s"]
                met[f"{c}: plan max <= 150 ms ({label})"] = s[key]["max"] <= TARGETS["plan_max_s"]
    for key, label in (("total", "wall"), ("total_cpu", "CPU")):
        if key in out["all"]:
            met[f"segment + recognize + plan median <= 150 ms ({label})"] = (out["all"][key]["median"]
                                                                            <= TARGETS["total_median_s"])
    if "explicit_ratio" in out["all"]:
        met["explicit / regression >= 500 (median over runs with a trusted detection)"] = (
            out["all"]["explicit_ratio"]["median"] >= TARGETS["explicit_ratio_min"])
    out["targets"] = met
    return out


def print_summary(result: dict, file=None) -> None:
    """The per-stage table (ms) per condition, the ratio, the targets."""
    import sys

    f = file or sys.stdout
    summary = result["summary"]
    for label, s in summary.items():
        if label == "targets":
            continue
        load = s.get("load1") or {}
        print(f"\n{label} (load average {load.get('min', float('nan')):.2f}-{load.get('max', float('nan')):.2f}, "
              f"stage breakdown reproduces plan_collaborative: {s['same_grasps']})", file=f)
        print(f"{'stage':16s} {'median':>9s} {'p90':>9s} {'max':>9s}  worst", file=f)
        for key in (*STAGES, *CPU_STAGES, "first_plan_s"):
            st = s.get(key)
            if st is None or (key.startswith("eval/d") and st["max"] == 0.0):
                continue
            print(f"{key:16s} {1e3 * st['median']:9.2f} {1e3 * st['p90']:9.2f} {1e3 * st['max']:9.2f}  {st['worst']}",
                  file=f)
        r = s.get("explicit_ratio")
        if r:
            print(f"explicit / regression (runs with a trusted detection): median {r['median']:.0f}, "
                  f"min {r['min']:.0f} ({r['worst']}), max {r['max']:.0f}, aggregate {r['aggregate']:.0f} "
                  f"({r['n']} runs)", file=f)
    print("\ntargets:", file=f)
    for k, v in summary["targets"].items():
        print(f"  {'met    ' if v else 'NOT met'} {k}", file=f)


def _main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description="Latency of the collaborative pipeline (issue 13)")
    ap.add_argument("--objects", default="", help="comma-separated object names (default: the test set)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--explicit", choices=EXPLICIT_MODES, default="sampled")
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    result = run_latency_benchmark(args.objects.split(",") if args.objects else None,
                                   conditions=tuple(args.conditions.split(",")), repeats=args.repeats,
                                   explicit=args.explicit, cpu=args.cpu, json_path=args.json)
    print_summary(result)


if __name__ == "__main__":
    _main()
