"""JSON-ready summaries of results (what the command line writes with ``--json``)."""

import dataclasses as dc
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


# ---------------------------------------------------------------------------------------------------
# Station reports: one shape for every planner


def detection_rows(result, top: int = 3) -> list[dict]:
    """JSON rows (model, probability, score_mm) of the best ``top`` detections of one object."""
    if result is None:
        return []
    return [{"model": d.model, "probability": round(float(d.probability), 4), "score_mm": round(1000 * float(d.score), 3)}
            for d in tuple(getattr(result, "detections", ()))[:top]]


@dc.dataclass
class PlanReport:
    """What a planner proposed at one look, for every perceived object.

    ``objects`` rows: index, n_points, extents, the top detections, n_grasps and the reason it has none.
    """

    planner: str
    condition: str
    n_grasps: int
    grasps: list
    objects: list
    reason: str = ""
    segmentation: dict = dc.field(default_factory=dict)
    timings: dict = dc.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dc.asdict(self)


@dc.dataclass
class AttemptReport:
    """One attempt of the executive, judged.

    ``object`` is the true object judged (ground truth), ``perceived_object`` the cluster the robot
    planned for.
    """

    index: int
    object: str
    perceived_object: int
    success: bool
    reason: str
    cleared: bool | None
    detections: list
    grasp: dict
    tried: int
    ik_failures: list
    lift_height: float
    max_lift_height: float
    held: bool
    collision: bool
    final_opening: float
    look_time: float
    timings: dict

    def to_dict(self) -> dict:
        return dc.asdict(self)


@dc.dataclass
class RunReport:
    """A whole station run: ``success`` and ``reason`` first, then every attempt, what was left, the plan.

    ``success``: every object was lifted (and, clearing a table, ended up off it). ``objects``: each true
    object's name, its pose after settling and at the end, and whether it is still on the table. ``left``:
    the objects still on the table at the end, each with the robot's reason. ``stopped``: why the executive
    stopped ("table clear", "no feasible grasp", "attempt limit", "done").
    """

    success: bool
    reason: str
    planner: str
    condition: str
    objects: list
    n_lifted: int
    n_cleared: int
    attempts: list
    left: list
    plan: dict
    stopped: str
    timings: dict
    seed: int = 0
    errors: dict = dc.field(default_factory=dict)  # the trial's drawn errors (drake_grasp.errors.DrawnErrors.to_dict)
    #: Second views taken (beyond the paper; ``build_station(second_view=True)``): per view the look, the
    #: target, the diagnosis that asked for it and what the look through both views found.
    second_views: list = dc.field(default_factory=list)

    def to_dict(self) -> dict:
        return dc.asdict(self)
