"""The report behind ``drake-grasp recognize``: recognise the object of a scenario or of a user's cloud."""

from __future__ import annotations

import dataclasses as dc
import math
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from drake_grasp.curves import load_recognition_calibration
from drake_grasp.perception.clouds import read_cloud
from drake_grasp.perception.segmentation import nearest_cluster
from drake_grasp.recognition.recognizer import (InvalidPointsError, NoClusterError, RecognitionDatabase,
                                                RecognitionError, RecognizerParams, default_database,
                                                draw_detections, recognize_cluster)


def recognize_report(
    scenario_or_points, *, exclude: Iterable[str] = (), exclude_self: bool = False, top: int = 10,
    seed: int | None = 0, true_model: str | None = None, meshcat=None, draw_top: int = 3,
    database: RecognitionDatabase | None = None, params: RecognizerParams | None = None,
) -> dict:
    """Recognise the object of a scenario or a cloud and return the JSON report.

    Parameters
    ----------
    scenario_or_points : a :class:`~drake_grasp.scenario.Scenario` (rendered with the head camera and
        segmented; its first object is the one recognised), an (N, 3) world-frame cloud, or the path
        of a PLY/PCD cloud file (both segmented with the default segmenter).
    exclude : model names left out of the database for this query.
    exclude_self : also leave out the true model (the novel-object condition); needs the true model
        (a scenario's database object, or ``true_model``); ignored for a user mesh.
    top : number of detections reported.
    seed : seeds the recognizer's point subsets and, for a scenario, the stereo noise (overriding
        ``scenario.seed``); ``None`` keeps ``scenario.seed`` for both. Same seed, same report.
    true_model : the true model's name for a cloud (a scenario knows its own).
    meshcat : if given, the scene (for a scenario), the segmented cloud and the best ``draw_top``
        detections (as ghosts) are shown in it.
    database, params : recognizer database and parameters (defaults: the whole database); for a
        scenario the viewpoint is its head camera's position.

    Returns
    -------
    dict with ``detections`` (each ``model``, ``object_class``, ``pose`` {x, y, z, yaw}, ``score`` (m),
    ``probability``), ``true_model`` and ``true_pose`` (or None), ``true_rank`` (1-based rank of the
    true model among the detections, or None), ``excluded``, ``cluster`` (points, centroid),
    ``calibration`` (its source) and ``timings`` {recognize_s, render_s, segment_s}.

    Raises
    ------
    NoClusterError
        Segmentation found no object.
    InvalidPointsError, ClusterTooSmallError, UnknownModelError, EmptyDatabaseError
        As :func:`recognize_cluster`.
    FileNotFoundError
        A cloud file that does not exist.
    """
    from drake_grasp.scenario import Scenario
    from drake_grasp.perception.segmentation import segment_cloud

    params = params if params is not None else RecognizerParams()
    timings = {"render_s": None, "segment_s": None, "recognize_s": None}
    true_pose = None
    user_mesh = False
    if isinstance(scenario_or_points, Scenario):
        from drake_grasp.scenario import camera_pose
        from drake_grasp.station import look

        scenario = dc.replace(scenario_or_points)
        if seed is not None:
            scenario.seed = int(seed)
        else:
            seed = int(scenario.seed)
        params = dc.replace(params, viewpoint=tuple(float(v) for v in camera_pose(scenario)[:3, 3]))
        obs, station, _ = look(scenario, meshcat=meshcat)
        points, segmentation = obs.points, obs.segmentation
        timings["render_s"], timings["segment_s"] = round(obs.render_s, 4), round(obs.segment_s, 4)
        user_mesh = not scenario.objects[0].model
        true_model = true_model or station.objects[0].name
        X = obs.true_poses[0]
        yaw = float(math.atan2(X.rotation().matrix()[1, 0], X.rotation().matrix()[0, 0]))
        p = X.translation()
        true_pose = {"x": round(float(p[0]), 6), "y": round(float(p[1]), 6), "z": round(float(p[2]), 6),
                     "yaw": round(yaw, 6)}
    else:
        if isinstance(scenario_or_points, (str, Path)):
            points = read_cloud(scenario_or_points)
        else:
            points = np.asarray(scenario_or_points, float)
            if points.ndim != 2 or points.shape[1] != 3:
                raise InvalidPointsError(f"cloud must have shape (N, 3), got {points.shape}")
        seed = 0 if seed is None else int(seed)
        start = time.perf_counter()
        segmentation = segment_cloud(points)
        timings["segment_s"] = round(time.perf_counter() - start, 4)
        points = points[np.all(np.isfinite(points), axis=1)]
    params = dc.replace(params, seed=int(seed))

    if not segmentation.clusters:
        raise NoClusterError(f"no object cluster to recognise: {segmentation.reason or 'segmentation failed'}")
    database = database if database is not None else default_database(params.field)
    excluded = [exclude] if isinstance(exclude, str) else list(exclude)
    if exclude_self:
        if user_mesh:
            pass  # the user's mesh is not in the database: nothing to leave out
        elif true_model is None:
            raise RecognitionError("exclude_self needs the true model (a scenario object or true_model=...)")
        elif true_model not in excluded:
            excluded.append(true_model)
    p_WO = None if true_pose is None else np.array([true_pose["x"], true_pose["y"]])
    index = 0 if p_WO is None else nearest_cluster(segmentation, p_WO)
    cluster = segmentation.clusters[index]
    calibration = load_recognition_calibration()
    start = time.perf_counter()
    detections = recognize_cluster(
        cluster, segmentation.table, database, exclude=excluded, top=top, params=params, calibration=calibration,
    )
    timings["recognize_s"] = round(time.perf_counter() - start, 4)
    if meshcat is not None:
        from drake_grasp.visualization import aim_view, draw_segmentation

        draw_segmentation(meshcat, points, segmentation)
        draw_detections(meshcat, detections, draw_top, database=database)
        aim_view(meshcat, np.asarray(cluster.X_WB)[:3, 3] + [0.0, 0.0, cluster.extents[2] / 2])
    names = [d.model for d in detections]
    return {
        "detections": [d.to_dict() for d in detections],
        "true_model": true_model,
        "true_pose": true_pose,
        "true_rank": names.index(true_model) + 1 if true_model in names else None,
        "excluded": excluded,
        "cluster": {"index": index, "n_points": cluster.n_points,
                    "centroid": [round(float(v), 6) for v in cluster.centroid]},
        "n_models": int(database.active_mask(excluded).sum()),
        "calibration": calibration.source,
        "seed": seed,
        "timings": timings,
    }
