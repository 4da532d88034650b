"""Drawing grasps in Meshcat: each grasp a small gripper (palm and two fingers) coloured by confidence."""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Box, Meshcat, Rgba
from pydrake.math import RigidTransform

from drake_grasp.execution import robot as pr2

#: Thickness of the drawn palm plate and fingers (m): thin, so many grasps stay readable.
DRAW_THICKNESS = 0.003


def confidence_colour(confidence, cmap: str = "viridis") -> np.ndarray:
    """(N, 4) RGBA colours for confidences in [0, 1] (matplotlib colour map)."""
    from matplotlib import colormaps

    return colormaps[cmap](np.clip(np.asarray(confidence, float), 0.0, 1.0))


def gripper_sketch(opening: float, thickness: float = DRAW_THICKNESS) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Thin boxes (name, centre (3,), size (3,)) in G sketching the gripper at ``opening``: a palm plate
    at the palm's front face, two fingers and a short wrist stub along -x."""
    (palm_x0, palm_x1), _, _ = pr2.PALM_BOX_G
    fx0, fx1 = pr2.FINGER_X_G
    t = thickness
    half = opening / 2 + t / 2
    span = opening + 2 * t
    return [
        ("palm", np.array([palm_x1 - t / 2, 0.0, 0.0]), np.array([t, span, 2 * pr2.FINGER_HALF_Z])),
        ("left", np.array([(fx0 + fx1) / 2, half, 0.0]), np.array([fx1 - fx0, t, 2 * pr2.FINGER_HALF_Z])),
        ("right", np.array([(fx0 + fx1) / 2, -half, 0.0]), np.array([fx1 - fx0, t, 2 * pr2.FINGER_HALF_Z])),
        ("wrist", np.array([(palm_x0 + palm_x1) / 2 - 0.02, 0.0, 0.0]), np.array([palm_x1 - palm_x0 - 0.04, t, t])),
    ]


def first_per_object(object_id, k: int) -> np.ndarray:
    """Indices of the first ``k`` grasps of each object (by ``object_id`` (N,)), in their original order:
    the best of each object in a ranked set, so that one well-scored object does not hide the others."""
    object_id = np.asarray(object_id)
    keep = [np.flatnonzero(object_id == i)[:k] for i in np.unique(object_id)]
    return np.sort(np.concatenate(keep)) if keep else np.zeros(0, dtype=np.int64)


def draw_grasps(meshcat: Meshcat, grasps, prefix: str = "grasps", max_grasps: int = 50,
                cmap: str = "viridis", thickness: float = DRAW_THICKNESS, per_object: int | None = None) -> None:
    """Draw grasps as small grippers coloured by confidence (``cmap``; yellow = high for viridis).

    Parameters
    ----------
    meshcat : Meshcat
    grasps : GraspSet (world frame); drawn at each grasp's execution opening (width + 1 cm, within the
        gripper's range).
    prefix : Meshcat path; everything under it is replaced.
    max_grasps : draw at most the first this many (the best, for a sorted set).
    thickness : of the drawn plates (m).
    per_object : if given, first keep at most this many of each object (``grasps.object_id``).
    """
    meshcat.Delete(prefix)
    if per_object is not None:
        grasps = grasps[first_per_object(grasps.object_id, per_object)]
    n = min(len(grasps), max_grasps)
    colours = confidence_colour(grasps.confidence[:n], cmap)
    for i in range(n):
        X_WG = RigidTransform(np.asarray(grasps.X[i]))
        opening = float(np.clip(grasps.width[i] + 0.01, pr2.DEFAULT_OPEN, pr2.MAX_OPENING))
        rgba = Rgba(*colours[i][:3], 0.9)
        for name, centre, size in gripper_sketch(opening, thickness):
            path = f"{prefix}/{i:03d}/{name}"
            meshcat.SetObject(path, Box(*size), rgba)
            meshcat.SetTransform(path, X_WG @ RigidTransform(centre))
