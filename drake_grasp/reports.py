"""JSON-ready summaries of results (what the command line writes with ``--json``)."""

import json
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from drake_grasp.perception.segmentation import Cluster, SegmentationResult


def _round(values, digits: int = 6):
    return [round(float(v), digits) for v in np.asarray(values).ravel()]


def pose_summary(X_WO: RigidTransform) -> dict:
    """{x, y, z, yaw} of an object standing on the table."""
    p = X_WO.translation()
    yaw = RollPitchYaw(X_WO.rotation()).yaw_angle()
    return {"x": round(float(p[0]), 6), "y": round(float(p[1]), 6), "z": round(float(p[2]), 6),
            "yaw": round(float(yaw), 6)}


def cluster_summary(cluster: Cluster) -> dict:
    yaw = float(np.arctan2(cluster.X_WB[1, 0], cluster.X_WB[0, 0]))
    return {
        "n_points": cluster.n_points,
        "centroid": _round(cluster.centroid),
        "extents": _round(cluster.extents),
        "box_center": _round(cluster.X_WB[:3, 3]),
        "box_yaw": round(yaw, 6),
    }


def segmentation_summary(result: SegmentationResult) -> dict:
    return {
        "reason": result.reason,
        "estimated_table_height": None if result.table is None else round(result.table.height, 6),
        "clusters": [cluster_summary(c) for c in result.clusters],
    }


def grasp_set_rows(grasps, k: int | None = None) -> list[dict]:
    """JSON rows (position, quaternion_wxyz, width, confidence, source) of the first ``k`` grasps of a
    :class:`~drake_grasp.core.GraspSet` (all without ``k``)."""
    k = len(grasps) if k is None else min(int(k), len(grasps))
    q, p = grasps.quaternions, grasps.positions
    return [{"position": [round(float(v), 5) for v in p[i]], "quaternion_wxyz": [round(float(v), 6) for v in q[i]],
             "width": round(float(grasps.width[i]), 4), "confidence": round(float(grasps.confidence[i]), 4),
             "source": str(grasps.source[i])} for i in range(k)]


def write_json(data: dict, path: str | Path | None) -> str:
    """Serialise ``data``; write it to ``path`` (atomically) when given. Returns the text."""
    text = json.dumps(data, indent=2, sort_keys=False)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(path)  # never leave a half-written file behind
    return text
