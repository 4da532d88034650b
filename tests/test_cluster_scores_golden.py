"""The cluster planner's scores on fixed synthetic clusters, against recorded values.

The cluster calibration (models/calibration/cluster.json) maps these raw scores to probabilities, so a
change of the score must be deliberate: bump ``SCORE_VERSION`` (which changes ``planner_key`` and so
invalidates the calibration's executions), re-run ``drake-grasp calibrate cluster``, and rewrite the
record with ``python tests/test_cluster_scores_golden.py``. Speed-ups must leave it unchanged.
"""

import json
from pathlib import Path

import numpy as np

from drake_grasp.planning.cluster import SCORE_VERSION, plan_cluster_grasps
from drake_grasp.curves import CLUSTER_FALLBACK as FALLBACK_CALIBRATION
from drake_grasp.perception.segmentation import segment_cloud
from drake_grasp.perception.synthetic_clouds import ShapeSpec, tabletop_cloud

RECORD = Path(__file__).parent / "data" / "cluster_scores.json"
SHAPES = {
    "box": (ShapeSpec("box", 0.66, -0.05, (0.05, 0.10, 0.12), yaw=0.4), 0),
    "cylinder": (ShapeSpec("cylinder", 0.64, 0.03, (0.066, 0.066, 0.11)), 1),
    "wide_cylinder": (ShapeSpec("cylinder", 0.64, 0.0, (0.084, 0.084, 0.10)), 2),
}


def current_scores() -> dict:
    out = {"score_version": SCORE_VERSION, "shapes": {}}
    for name, (spec, seed) in SHAPES.items():
        seg = segment_cloud(tabletop_cloud([spec], noise=0.0015, seed=seed))
        plan = plan_cluster_grasps(seg.clusters[0], seg.table, calibration=FALLBACK_CALIBRATION)
        out["shapes"][name] = {
            "n_candidates": int(plan.n_candidates),
            "rejections": {k: int(v) for k, v in sorted(plan.rejections.items())},
            "raw_scores": [float(v) for v in plan.raw_scores],
            "positions": [[float(v) for v in X[:3, 3]] for X in plan.grasps.X],
        }
    return out


def test_scores_match_the_record():
    record = json.loads(RECORD.read_text())
    assert record["score_version"] == SCORE_VERSION, "score changed: re-calibrate and rewrite the record"
    now = current_scores()
    for name, want in record["shapes"].items():
        got = now["shapes"][name]
        assert got["n_candidates"] == want["n_candidates"] and got["rejections"] == want["rejections"], name
        np.testing.assert_allclose(got["raw_scores"], want["raw_scores"], rtol=0, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(got["positions"], want["positions"], rtol=0, atol=1e-9, err_msg=name)


if __name__ == "__main__":
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps(current_scores(), indent=1) + "\n")
    print(f"wrote {RECORD}")
