"""Regenerate ``tests/data/collaborative_record.npz``: the collaborative planner's inputs and answers.

For each test object at the default pose (x = 0.65, y = -0.05, yaw = 0.4, seed 0) the head-camera cloud
is rendered and segmented once (the same cloud serves both conditions), the object's cluster is
recognised with the whole database (``database``) and with its own model left out (``novel``), and
:func:`drake_grasp.planning.collaborative.plan_collaborative` plans on (cluster, table, detections).
The file stores exactly what the planner saw (every cluster point, the table plane, the detections) and
what it answered (ranked grasps with poses, widths, confidences, sources; weights; components), so
``tests/test_collaborative_record.py`` replays the planner without rendering.

    .venv/bin/python tests/data/make_collaborative_record.py [--out PATH] [--names a,b,...]

Run it only to record the reference answers of a planner version on purpose; the committed record was
made with the exact path before the speed-ups of issue 13.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np

POSE = (0.65, -0.05, 0.4)
SEED = 0
CONDITIONS = ("database", "novel")
OUT = Path(__file__).with_name("collaborative_record.npz")


def perceive(name: str):
    """(cluster, table, render_s, segment_s) of the test object ``name`` at the default pose."""
    from drake_grasp.perception.segmentation import nearest_cluster
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import look

    scenario = load_scenario()
    x, y, yaw = POSE
    scenario.objects = [ObjectPlacement(model=name, x=x, y=y, yaw=yaw)]
    scenario.seed = SEED
    obs, _, _ = look(scenario)
    seg = obs.segmentation
    target = nearest_cluster(seg, (x, y))
    if target is None:
        raise RuntimeError(f"{name}: nothing segmented ({seg.reason})")
    return seg.clusters[target], seg.table, obs.render_s, obs.segment_s


def _git_head() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def main(argv=None) -> None:
    from drake_grasp.objects.models import test_set
    from drake_grasp.planning.collaborative import plan_collaborative
    from drake_grasp.recognition.recognizer import recognize_cluster

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--names", default="")
    args = ap.parse_args(argv)
    names = args.names.split(",") if args.names else test_set()
    arrays: dict[str, np.ndarray] = {}
    meta = {"pose": POSE, "seed": SEED, "conditions": CONDITIONS, "objects": names, "commit": _git_head(),
            "detections": {}, "timings": {}}
    for name in names:
        cluster, table, render_s, segment_s = perceive(name)
        arrays[f"{name}/points"] = np.asarray(cluster.points)
        arrays[f"{name}/centroid"] = np.asarray(cluster.centroid)
        arrays[f"{name}/X_WB"] = np.asarray(cluster.X_WB)
        arrays[f"{name}/extents"] = np.asarray(cluster.extents)
        arrays[f"{name}/table_normal"] = np.asarray(table.normal)
        arrays[f"{name}/table_offset"] = np.asarray(table.offset)
        arrays[f"{name}/table_hull_xy"] = np.asarray(table.hull_xy)
        arrays[f"{name}/table_n_points"] = np.asarray(table.n_points)
        meta["timings"][name] = {"render_s": render_s, "segment_s": segment_s}
        for cond in CONDITIONS:
            key = f"{name}/{cond}"
            t0 = time.perf_counter()
            dets = recognize_cluster(cluster, table, exclude=(name,) if cond == "novel" else ())
            t1 = time.perf_counter()
            plan = plan_collaborative(cluster, table, dets)
            t2 = time.perf_counter()
            meta["timings"][key] = {"recognize_s": t1 - t0, "plan_s": t2 - t1}
            meta["detections"][key] = [{"model": d.model, "object_class": d.object_class, "x": d.x, "y": d.y,
                                        "yaw": d.yaw, "score": d.score, "probability": d.probability,
                                        "iterations": int(d.iterations)} for d in dets]
            arrays[f"{key}/det_X_WO"] = np.array([d.X_WO for d in dets]).reshape(-1, 4, 4)
            g = plan.grasps
            arrays[f"{key}/X"] = g.X
            arrays[f"{key}/width"] = g.width
            arrays[f"{key}/confidence"] = g.confidence
            arrays[f"{key}/source"] = np.asarray(g.source, dtype=str)
            arrays[f"{key}/weights"] = np.asarray(plan.weights)
            arrays[f"{key}/components"] = np.asarray(plan.components)
            arrays[f"{key}/representations"] = np.asarray(plan.representations, dtype=str)
            print(f"{key}: {len(dets)} detections, {len(g)} grasps, recognize {t1 - t0:.3f} s, "
                  f"plan {t2 - t1:.3f} s", flush=True)
    arrays["meta"] = np.asarray(json.dumps(meta))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
