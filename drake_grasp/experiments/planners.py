"""Planners compared through the station: the paper's Table I protocol in simulation.

Each trial is one test object at a random pose (:class:`~drake_grasp.experiments.trials.SceneJob`); for
every (condition, planner) cell the whole station runs (perceive, recognise, plan, IK filter, execute with
the PR2, judge). ``drake-grasp bench planners`` compares the collaborative and the naive planner in the
database and novel-object conditions; ``drake-grasp bench cluster-pipeline`` is the cluster planner alone.
Results are one JSON line per trial, resumable, and run on dask workers (:func:`drake_grasp.jobs.run_jobs`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

#: The cells of the Table I comparison.
TABLE_PLANNERS = ("collaborative", "naive")
TABLE_CONDITIONS = ("database", "novel")


def run_trial(job, *, cells: Sequence[tuple[str, str]]) -> dict:
    """Every (condition, planner) cell of one scene, each a full station run."""
    from drake_grasp.station import run_scenario

    results = {}
    for condition, planner in cells:
        t0 = time.perf_counter()
        report = run_scenario(job.scenario(), planner=planner, condition=condition)
        attempt = report.attempts[0] if report.attempts else None
        top = (attempt.detections[:1] if attempt else []) or [{}]
        results[f"{condition}/{planner}"] = {
            "success": bool(report.success), "reason": report.reason, "n_grasps": report.plan.get("n_grasps", 0),
            "tried": attempt.tried if attempt else 0, "top_detection": top[0].get("model"),
            "executed_confidence": attempt.grasp["confidence"] if attempt else None,
            "wall_s": round(time.perf_counter() - t0, 2)}
    return {"key": job.key, "object": job.name, "pose": [job.x, job.y, job.yaw], "results": results}


def compare_planners(names=None, seed: int = 0, *, planners: Sequence[str] = TABLE_PLANNERS,
                     conditions: Sequence[str] = TABLE_CONDITIONS, poses_per_object: int = 1, workers: int = 1,
                     scheduler: str | None = None, work_dir=None, progress: bool = True) -> dict:
    """The planners in each condition on the test objects at random poses, executed by the PR2.

    Returns
    -------
    dict: ``summary`` {"condition/planner": grasped count, ..., "trials": n} and ``rows`` (per trial).
    """
    from drake_grasp import paths
    from drake_grasp.experiments.trials import execution_key, make_jobs
    from drake_grasp.jobs import run_jobs
    from drake_grasp.objects.models import test_set

    names = list(names) if names is not None else test_set()
    cells = [(c, p) for c in conditions for p in planners]
    tag = "-".join(f"{c}.{p}" for c, p in cells)
    work = Path(work_dir) if work_dir is not None else paths.cache_dir() / "planner_comparison"
    results_path = work / f"trials-seed{seed}-{tag}-x{execution_key()}.jsonl"
    rows = run_jobs(run_trial, make_jobs(names, poses_per_object, seed, salt="planners"), results_path,
                    kwargs={"cells": cells}, workers=workers, scheduler=scheduler, progress=progress,
                    desc="station trials")
    summary = {"trials": len(rows)}
    for condition, planner in cells:
        cell = f"{condition}/{planner}"
        summary[cell] = sum(r["results"][cell]["success"] for r in rows)
    failures = [{"object": r["object"], "cell": cell, "reason": v["reason"]}
                for r in rows for cell, v in r["results"].items() if not v["success"]]
    return {"summary": summary, "failures": failures, "rows": rows}
