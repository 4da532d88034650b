"""Physics check of the robot: each test object at one pose, grasped with its simple grasp.

``drake-grasp bench execute [--objects ...] [--json FILE]`` executes, for every test object, the
ranked grasps of :func:`drake_grasp.planning.simple_grasps.simple_grasps` (computed on the true model at
its true pose; the first IK-feasible one runs) with the PR2 through the station and
reports how many are lifted and moved, why the others failed, and the real-time factor.
"""

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from drake_grasp.objects.models import get_model
from drake_grasp.scenario import ObjectPlacement, load_scenario
from drake_grasp.planning.simple_grasps import simple_grasps

#: One fixed pose per object: in front of the right arm, with a little yaw.
DEFAULT_POSE = (0.64, -0.05, 0.4)


def execution_trial(name: str, *, pose=DEFAULT_POSE, seed: int = 0) -> dict:
    """One object at ``pose``: its ranked simple grasps tried by the PR2 through the station; a JSON row."""
    from drake_grasp.core import GraspSet
    from drake_grasp.station import execute_grasps

    model = get_model(name)
    scenario = load_scenario()
    x, y, yaw = pose
    scenario.objects = [ObjectPlacement(model=name, x=x, y=y, yaw=yaw)]
    scenario.seed = seed
    X_WO = RigidTransform(RollPitchYaw(0, 0, yaw), [x, y, scenario.table.height]).GetAsMatrix4()
    candidates = simple_grasps(model, X_WO)  # ranked; the robot skips infeasible ones
    grasps = GraspSet(np.array([g.X_WG for g in candidates]), [g.width for g in candidates],
                      np.linspace(1.0, 0.5, len(candidates)), "simple")
    report = execute_grasps(scenario, grasps)
    attempt = report.attempts[0] if report.attempts else None
    ran = candidates[attempt.grasp["rank"]] if attempt else candidates[0]
    return {
        "key": name, "object": name, "class": model.object_class, "grasp": ran.kind, "candidates": len(candidates),
        "tried": attempt.tried if attempt else len(candidates), "section_width": round(ran.section_width, 4),
        "success": bool(report.success), "reason": report.reason,
        "ik_failures": attempt.ik_failures if attempt else [], "lift_height": attempt.lift_height if attempt else None,
        "realtime_factor": report.timings.get("realtime_factor"), "sim_time_s": report.timings["sim_time_s"],
        "wall_s": report.timings["wall_s"],
    }


def run_execution_benchmark(names: list[str], pose=DEFAULT_POSE, seed: int = 0, *, workers: int = 1,
                            scheduler: str | None = None, progress: bool = True) -> dict:
    """Each named object at ``pose``, its ranked simple grasps tried by the PR2 through the station
    (resumable: one JSON line per object, keyed by how grasps are executed)."""
    from drake_grasp import paths
    from drake_grasp.experiments.trials import execution_key
    from drake_grasp.jobs import run_jobs

    work = paths.cache_dir() / "execution_bench"
    x, y, yaw = pose
    rows = run_jobs(execution_trial, list(names), work / f"rows-seed{seed}-{x}-{y}-{yaw}-x{execution_key()}.jsonl",
                    key=str, kwargs={"pose": tuple(pose), "seed": seed}, workers=workers, scheduler=scheduler,
                    progress=progress, desc="executions")
    executed = [r for r in rows if r["realtime_factor"] and r["lift_height"] is not None]
    summary = {
        "objects": len(rows),
        "lifted_and_moved": sum(r["success"] for r in rows),
        "median_realtime_factor": float(np.median([r["realtime_factor"] for r in executed])) if executed else None,
        "failures": [{k: r[k] for k in ("object", "grasp", "section_width", "reason", "tried")}
                     for r in rows if not r["success"]],
    }
    return {"summary": summary, "rows": rows}


def print_summary(summary: dict) -> None:
    print(f"lifted and moved: {summary['lifted_and_moved']} of {summary['objects']}")
    print(f"median real-time factor of executed grasps: {summary['median_realtime_factor']}")
    for f in summary["failures"]:
        print(f"  failed: {f['object']} ({f['grasp']}, width {f['section_width']}, tried {f['tried']}): {f['reason']}")
