"""What forgives a low-quality grasp in the pr2 world? (docs/reality.md, "What the simulated PR2 forgives")

The 16 lowest-quality grasps of the Fig. 5 calibration's sample (700 grasps of the training models,
seed 0) that have positive quality, one per model, placed as the station calibration places it (``calibration.grasps.station_yaw``),
executed by the PR2 through the station under one draw of the ``pr2`` errors and under three harsher
variants of the same draw: 15 N of grip instead of 40 N, the geometric errors times three, and friction
fixed at 0.3 (the low end of the preset's range). One JSON line per execution.

    .venv/bin/python docs/reality_forgiveness.py [OUT.jsonl]     # about 10 minutes on one core
"""

import json
import sys
import zlib

import numpy as np

from drake_grasp.calibration import grasps as gc
from drake_grasp.core import GraspSet
from drake_grasp.errors import preset, scaled
from drake_grasp.scenario import ObjectPlacement, load_scenario
from drake_grasp.station import execute_grasps

VARIANTS = {"pr2": (preset("pr2"), {}), "grip15": (preset("pr2"), {"grip_force": 15.0}),
            "x3": (scaled(preset("pr2"), 3.0), {}), "mu0.3": (preset("pr2", friction_range=[0.3, 0.3]), {})}


def lowest_quality_grasps(n_models: int = 16) -> list[dict]:
    """The lowest positive-quality grasps of the Fig. 5 sample, one per model, for ``n_models`` models."""
    positive = sorted((i for i in gc.calibration_grasps(n_grasps=700, seed=0) if i["quality"] > 0),
                      key=lambda i: i["quality"])
    picked, seen = [], set()
    for item in positive:
        if item["model"] not in seen:
            seen.add(item["model"])
            picked.append(item)
    return picked[:n_models]


def execute(item: dict, errors, options: dict) -> dict:
    seed = zlib.crc32(item["id"].encode())
    yaw = gc.station_yaw(item["X_OG"], seed)
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=item["model"], x=gc.STATION_POSE[0], y=gc.STATION_POSE[1], yaw=yaw)]
    scenario.seed, scenario.errors = int(seed % (2**31 - 1)), errors
    c, s = np.cos(yaw), np.sin(yaw)
    X_WO = np.eye(4)
    X_WO[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    X_WO[:3, 3] = [*gc.STATION_POSE, scenario.table.height]
    X_WG = X_WO @ np.asarray(item["X_OG"], float).reshape(4, 4)
    report = execute_grasps(scenario, GraspSet(X_WG, item["width"], 1.0, item["model"]), **options)
    attempt = report.attempts[0] if report.attempts else None
    return {"id": item["id"], "quality": item["quality"], "feasible": attempt is not None,
            "success": bool(report.success), "reason": report.reason,
            "lift_height": attempt.lift_height if attempt else None}


if __name__ == "__main__":
    out = open(sys.argv[1] if len(sys.argv) > 1 else "forgiveness.jsonl", "a")
    for item in lowest_quality_grasps():
        for name, (errors, options) in VARIANTS.items():
            row = {"variant": name, **execute(item, errors, options)}
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(row, flush=True)
            if name == "pr2" and not row["feasible"]:
                break  # the arm cannot make this grasp at all: no variant to compare
