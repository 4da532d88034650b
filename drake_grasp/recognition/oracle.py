"""The oracle condition: every cluster "recognised" as the true model at its true pose.

This is ground truth entering perception on purpose: the experiments' upper bound on what recognition can
give (the database planner with a perfect detection). Each cluster is matched with the true object whose
origin is nearest its bounding-box centre in the table plane.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from drake_grasp.perception.segmentation import SegmentationResult
from drake_grasp.recognition.recognizer import Detection, RecognitionResult, SceneDetections


def oracle_detection(model_name: str, X_WO) -> Detection:
    """A perfect detection: the database model ``model_name`` at its true pose X_WO (4, 4), probability 1."""
    from drake_grasp.objects.models import get_model

    model = get_model(model_name)
    X = np.asarray(X_WO.GetAsMatrix4() if hasattr(X_WO, "GetAsMatrix4") else X_WO, float)
    yaw = 0.0 if model.symmetric else float(math.atan2(X[1, 0], X[0, 0]))
    return Detection(model=model_name, object_class=model.object_class, X_WO=X.copy(), x=float(X[0, 3]),
                     y=float(X[1, 3]), yaw=yaw, score=0.0, probability=1.0)


def _in_database(model) -> bool:
    from drake_grasp.objects.models import load_database

    entry = load_database().get(model.name)
    return entry is not None and entry.sdf_path == model.sdf_path


def oracle_scene(segmentation: SegmentationResult, objects: Sequence, poses: Sequence) -> SceneDetections:
    """The oracle's detections of every cluster.

    Parameters
    ----------
    segmentation : the perceived clusters.
    objects : per true object, its :class:`~drake_grasp.objects.models.ObjectModel` (a user's mesh, not in the
        model database, gets no detection).
    poses : per true object, X_WO (RigidTransform or (4, 4)).
    """
    if not segmentation.clusters or segmentation.table is None:
        return SceneDetections((), f"no cluster to recognise ({segmentation.reason or 'no table'})")
    p_WO = np.array([np.asarray(RigidTransform(X).translation() if not isinstance(X, np.ndarray) else X[:3, 3])
                     for X in poses]).reshape(-1, 3)
    results = []
    for i, cluster in enumerate(segmentation.clusters):
        if not len(objects):
            results.append(RecognitionResult((), i, "no object in the world"))
            continue
        k = int(np.argmin(np.linalg.norm(p_WO[:, :2] - np.asarray(cluster.X_WB)[:2, 3], axis=1)))
        model = objects[k]
        if not _in_database(model):
            results.append(RecognitionResult((), i, f"{model.name} is not in the model database"))
            continue
        X = poses[k]
        results.append(RecognitionResult(
            (oracle_detection(model.name, X),), i, ""))
    return SceneDetections(tuple(results))


class OracleRecognizer(LeafSystem):
    """The true model at its true pose for every cluster (the oracle condition).

    .. pydrake_system::

        name: OracleRecognizer
        input_ports:
        - segmentation
        - body_poses
        output_ports:
        - detections

    ``body_poses`` is the plant's ``get_body_poses_output_port()`` (ground truth); ``detections`` a
    :class:`~drake_grasp.recognition.recognizer.SceneDetections`.

    Parameters
    ----------
    objects : per true object, ``(ObjectModel, body index)``.
    """

    def __init__(self, objects: Sequence):
        super().__init__()
        self._models = [m for m, _ in objects]
        self._bodies = [int(b) for _, b in objects]
        self.segmentation_input_port = self.DeclareAbstractInputPort(
            "segmentation", AbstractValue.Make(SegmentationResult(None, [], "not connected")))
        self.body_poses_input_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()]))
        self.detections_output_port = self.DeclareAbstractOutputPort(
            "detections", lambda: AbstractValue.Make(SceneDetections((), "not evaluated")), self._calc_detections)

    def _calc_detections(self, context, output):
        poses = self.body_poses_input_port.Eval(context)
        output.set_value(oracle_scene(self.segmentation_input_port.Eval(context), self._models,
                                      [poses[b] for b in self._bodies]))
