"""Perception benchmark: render and segment every test object at random poses.

Reports the median render and segment times, the cluster sizes, and how many scenes give exactly
one cluster of at least the minimum size near the object (what the planners need).
Run with ``drake-grasp bench scene [--poses 3] [--seed 0] [--json FILE]``.
"""

import numpy as np

from drake_grasp.experiments.trials import random_poses
from drake_grasp.scenario import ObjectPlacement, load_scenario


def scene_trial(job, *, seed: int = 0) -> dict:
    """Settle, render and segment one (name, x, y, yaw) scene through the station; a JSON row."""
    from drake_grasp.station import look

    name, x, y, yaw = job
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=name, x=float(x), y=float(y), yaw=float(yaw))]
    scenario.seed = seed
    obs, _, _ = look(scenario)
    seg = obs.segmentation
    p_WO = obs.true_poses[0].translation()
    offsets = [float(np.hypot(*(c.centroid[:2] - p_WO[:2]))) for c in seg.clusters]
    return {
        "key": f"{name}/{x:.6f}/{y:.6f}/{yaw:.6f}", "object": name, "x": float(x), "y": float(y), "yaw": float(yaw),
        "n_cloud_points": int(len(obs.points)), "n_clusters": len(seg.clusters),
        "cluster_sizes": [c.n_points for c in seg.clusters], "centroid_offsets": [round(o, 4) for o in offsets],
        "reason": seg.reason, "render_s": obs.render_s, "segment_s": obs.segment_s,
    }


def run_scene_benchmark(names: list[str], poses_per_object: int = 3, seed: int = 0, *, workers: int = 1,
                        scheduler: str | None = None, progress: bool = True) -> dict:
    """Render and segment each named model at ``poses_per_object`` random poses.

    Returns
    -------
    dict with per-scene ``rows`` and a ``summary`` (medians, counts).
    """
    from drake_grasp.jobs import run_jobs

    rng = np.random.default_rng(seed)
    jobs = [(name, *map(float, pose)) for name in names for pose in random_poses(poses_per_object, rng)]
    # Timings are measured per run, so this sweep keeps no results file: every run renders afresh.
    rows = run_jobs(scene_trial, jobs, None, key=lambda j: f"{j[0]}/{j[1]:.6f}/{j[2]:.6f}/{j[3]:.6f}",
                    kwargs={"seed": seed}, workers=workers, scheduler=scheduler, progress=progress, desc="scenes")
    one = [r for r in rows if r["n_clusters"] == 1 and r["cluster_sizes"][0] >= 300]
    near = [r for r in one if r["centroid_offsets"][0] < 0.03]
    sizes = [s for r in rows for s in r["cluster_sizes"]]
    summary = {
        "scenes": len(rows),
        "exactly_one_cluster_300": len(one),
        "one_cluster_within_3cm": len(near),
        "median_render_s": float(np.median([r["render_s"] for r in rows])),
        "median_segment_s": float(np.median([r["segment_s"] for r in rows])),
        "cluster_size_min": int(min(sizes)) if sizes else 0,
        "cluster_size_median": float(np.median(sizes)) if sizes else 0.0,
        "cluster_size_max": int(max(sizes)) if sizes else 0,
        "failures": [
            {k: r[k] for k in ("object", "x", "y", "yaw", "n_clusters", "cluster_sizes", "reason")}
            for r in rows if r not in one
        ],
    }
    return {"summary": summary, "rows": rows}


def print_summary(summary: dict) -> None:
    print(f"scenes: {summary['scenes']}")
    print(f"exactly one cluster >= 300 points: {summary['exactly_one_cluster_300']}"
          f" (centroid within 3 cm: {summary['one_cluster_within_3cm']})")
    print(f"median render {summary['median_render_s']:.3f} s, median segment {summary['median_segment_s']:.3f} s")
    print(f"cluster sizes: min {summary['cluster_size_min']}, median {summary['cluster_size_median']:.0f},"
          f" max {summary['cluster_size_max']}")
    for f in summary["failures"]:
        print(f"  failed: {f}")
