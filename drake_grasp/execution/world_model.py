"""What the robot believes about the world: the table and the objects as perception saw them.

The IK filter checks collisions against this model, never against the true meshes (those only judge the
outcome, :mod:`drake_grasp.execution.outcome`):

* the **table**: the estimated plane, over the convex hull of the table points the camera saw, as a 5 cm
  thick slab;
* each **object**: its segmented points, and a solid for the arm to avoid -- the convex hull of the points
  together with their projection onto the table, which fills the unseen back and underside of a partial
  view down to the table;
* where the planner **trusts a detection** (the database and naive planners always trust the top one; the
  collaborative planner when the top detection's weight C(r_d|o) of Eq. 6 exceeds the cluster's C(r_c|o) of
  Eq. 5, i.e. when the combiner listens to it more than to the points), the detected model's convex hull at
  its fitted pose replaces the cluster's solid, and points sampled on the model's surface join the
  segmented points for the gripper check (the model fills in what the camera could not see).
"""

from __future__ import annotations

import dataclasses as dc
import functools

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from drake_grasp.core import representation_weights
from drake_grasp.perception.segmentation import SegmentationResult, TablePlane
from drake_grasp.recognition.recognizer import SceneDetections

#: Which detections each planner trusts for the planning scene: none, always the top one, or the top one
#: when it outweighs the cluster in the combination (Eq. 5, 6).
TRUST = {"cluster": "none", "given": "none", "database": "top", "naive": "top", "collaborative": "outweighs",
         "collaborative+primitives": "outweighs", "collaborative+view": "outweighs"}  # primitives never enter the planning scene, the cluster does
TABLE_THICKNESS = 0.05
#: Surface samples of a trusted model for the gripper check.
MODEL_SURFACE_POINTS = 1500


@dc.dataclass(frozen=True, eq=False)
class PerceivedObject:
    """One object as perceived.

    Attributes
    ----------
    points : (N, 3) its segmented points (world frame).
    solid : (M, 3) points whose convex hull the arm must avoid (world frame).
    detection : the trusted detection (model at its fitted pose) or None.
    model_points : (K, 3) surface samples of the trusted model at its fitted pose (empty without one).
    """

    points: np.ndarray
    solid: np.ndarray
    detection: object = None
    model_points: np.ndarray = dc.field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def gripper_points(self) -> np.ndarray:
        """Points the gripper's palm and fingers must not enter (segmented, plus the model's)."""
        return np.vstack([self.points, self.model_points]) if len(self.model_points) else self.points


@dc.dataclass(frozen=True, eq=False)
class WorldModel:
    """The perceived table and objects (object i is cluster i of the segmentation)."""

    table: TablePlane | None
    objects: tuple[PerceivedObject, ...]
    reason: str = ""

    def table_slab(self) -> np.ndarray:
        """(2K, 3) corners of the table slab: the table hull on the plane and 5 cm below it."""
        if self.table is None:
            return np.zeros((0, 3))
        return table_slab(self.table)


def table_slab(table: TablePlane, thickness: float = TABLE_THICKNESS) -> np.ndarray:
    """(2K, 3) the table's visible hull lifted onto the estimated plane, and the same ``thickness`` below."""
    xy = np.asarray(table.hull_xy, float).reshape(-1, 2)
    n = np.asarray(table.normal, float)
    z = -(table.offset + xy @ n[:2]) / n[2]
    top = np.column_stack([xy, z])
    return np.vstack([top, top - thickness * n])


def object_solid(points: np.ndarray, table: TablePlane) -> np.ndarray:
    """(2N, 3) the points and their projection onto the table plane (their convex hull is the solid)."""
    points = np.asarray(points, float).reshape(-1, 3)
    n = np.asarray(table.normal, float)
    foot = points - np.outer(table.height_above(points), n)
    return np.vstack([points, foot])


@functools.lru_cache(maxsize=64)
def _model_surface(name: str, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(hull vertices, surface samples) of a database model in its own frame O."""
    import trimesh

    from drake_grasp.objects.models import get_model

    mesh = trimesh.load(str(get_model(name).mesh_path), force="mesh", process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    return np.asarray(mesh.convex_hull.vertices), np.asarray(samples)


def _in_world(X_WO: np.ndarray, p_O: np.ndarray) -> np.ndarray:
    X = np.asarray(X_WO, float)
    return p_O @ X[:3, :3].T + X[:3, 3]


def trusted_detection(result, trust: str):
    """The detection of one object the planner trusts, or None.

    ``trust``: "none"; "top" (the top detection); "outweighs" (the top detection when its weight in the
    combination, Eq. 6, exceeds the cluster's, Eq. 5).
    """
    if trust == "none" or result is None or not getattr(result, "detections", ()):
        return None
    top = result.detections[0]
    if trust == "top":
        return top
    w_cluster, w_detect = representation_weights([float(d.probability) for d in result.detections])
    return top if w_detect[0] > w_cluster else None


def estimate_world(segmentation: SegmentationResult, detections=None, *, trust: str = "outweighs") -> WorldModel:
    """The world model from the segmentation and (optionally) the detections of each cluster.

    Parameters
    ----------
    segmentation : the segmenter's result.
    detections : a :class:`~drake_grasp.recognition.recognizer.SceneDetections` aligned with the clusters,
        or None.
    trust : "none" (the clusters only), "top" (always the top detection) or "outweighs" (the top detection
        when it outweighs the cluster, :func:`trusted_detection`).
    """
    if trust not in ("none", "top", "outweighs"):
        raise ValueError(f"trust must be 'none', 'top' or 'outweighs', got {trust!r}")
    if segmentation.table is None:
        return WorldModel(None, (), segmentation.reason or "no table")
    results = list(detections.results) if detections is not None else []
    objects = []
    for i, cluster in enumerate(segmentation.clusters):
        det = trusted_detection(results[i] if i < len(results) else None, trust)
        solid = object_solid(cluster.points, segmentation.table)
        model_points = np.zeros((0, 3))
        if det is not None:
            try:
                hull_O, samples_O = _model_surface(det.model, MODEL_SURFACE_POINTS)
            except KeyError:  # not a database model (nothing to fill in)
                det = None
            else:
                solid = _in_world(det.X_WO, hull_O)
                model_points = _in_world(det.X_WO, samples_O)
        objects.append(PerceivedObject(np.asarray(cluster.points, float), solid, det, model_points))
    return WorldModel(segmentation.table, tuple(objects), segmentation.reason)


class WorldModelEstimator(LeafSystem):
    """The robot's world model from its perception.

    .. pydrake_system::

        name: WorldModelEstimator
        input_ports:
        - segmentation
        - detections
        output_ports:
        - world_model

    ``detections`` (a :class:`~drake_grasp.recognition.recognizer.SceneDetections`) may stay unconnected (the
    clusters alone). ``world_model`` is a :class:`WorldModel`.
    """

    def __init__(self, trust: str = "outweighs"):
        super().__init__()
        self._trust = trust
        estimate_world(SegmentationResult(None, []), trust=trust)  # check the arguments now
        self.segmentation_input_port = self.DeclareAbstractInputPort(
            "segmentation", AbstractValue.Make(SegmentationResult(None, [], "not connected")))
        self.detections_input_port = self.DeclareAbstractInputPort(
            "detections", AbstractValue.Make(SceneDetections((), "not connected")))
        self.world_model_output_port = self.DeclareAbstractOutputPort(
            "world_model", lambda: AbstractValue.Make(WorldModel(None, (), "not evaluated")), self._calc_world,
            prerequisites_of_calc={self.all_input_ports_ticket()})

    def _calc_world(self, context, output):
        detections = (self.detections_input_port.Eval(context) if self.detections_input_port.HasValue(context)
                      else None)
        output.set_value(estimate_world(self.segmentation_input_port.Eval(context), detections, trust=self._trust))
