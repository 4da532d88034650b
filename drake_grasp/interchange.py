"""Grasps in GraspNet's array layout, so that other tools read ours and we read theirs.

GraspNet-1Billion's ``graspnetAPI.GraspGroup`` keeps a grasp set as one (N, 17) array, saved with
``numpy.save`` (``GraspGroup.save_npy`` / ``from_npy``). Its columns::

    0 score   1 width   2 height   3 depth   4:13 rotation matrix R (row-major)   13:16 translation t
    16 object id

GraspNet's gripper frame has +x the approach direction and +y the closing direction (the fingers' inner
faces at y = +-width/2), and the fingertips at x = ``depth`` ahead of the frame's origin ``t``. Ours
(:class:`drake_grasp.core.GraspSet`) has the same axes with the origin midway between the fingertip pads,
whose tips reach :data:`FINGERTIP_X` ahead of it. So a grasp maps with the same rotation and::

    p_G = t + (depth - FINGERTIP_X) * x_G        (both put the fingertips at the same point)

We export ``t = p_G`` and ``depth = FINGERTIP_X``, so the array reads back exactly; a GraspNet grasp of any
depth imports with its fingertips where GraspNet puts them. ``width`` is the opening in both, ``score`` our
confidence, ``height`` the pads' extent along z (:data:`PAD_HEIGHT`). Our ``source`` column has no place in
the layout: it is not exported, and imported grasps get ``source="graspnet"``. Arrays are written in
float64 (``GraspGroup`` loads any dtype; its own files are float32, whose rotations are re-orthonormalised
on import).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from drake_grasp.core import GraspSet
from drake_grasp.execution import robot as pr2

#: Number of columns of a GraspNet grasp array.
GRASPNET_COLUMNS = 17
#: How far the PR2 fingertips reach ahead of our grasp frame's origin along the approach (m).
FINGERTIP_X = pr2.FINGER_X_G[1]
#: Extent of the PR2 fingertip pads along the grasp frame's z (m), exported as GraspNet's ``height``.
PAD_HEIGHT = 2 * pr2.FINGER_HALF_Z
#: Largest deviation from orthonormality of an imported rotation that is repaired (float32 files
#: deviate by ~1e-7); beyond it the row is rejected.
REPAIRABLE_ROTATION_ERROR = 1e-3


def to_graspnet_array(grasps: GraspSet) -> np.ndarray:
    """The (N, 17) float64 GraspNet array of ``grasps`` (world or any frame; the frame is kept)."""
    if not isinstance(grasps, GraspSet):
        raise TypeError(f"expected a GraspSet, got {type(grasps).__name__}")
    n = len(grasps)
    out = np.empty((n, GRASPNET_COLUMNS))
    out[:, 0] = grasps.confidence
    out[:, 1] = grasps.width
    out[:, 2] = PAD_HEIGHT
    out[:, 3] = FINGERTIP_X
    out[:, 4:13] = grasps.rotations.reshape(n, 9)
    out[:, 13:16] = grasps.positions
    out[:, 16] = grasps.object_id
    return out


def from_graspnet_array(array, *, source: str = "graspnet") -> GraspSet:
    """A :class:`GraspSet` from an (N, 17) GraspNet array (see the module's notes for the frame).

    Raises
    ------
    ValueError
        On a wrong shape, non-finite values, a rotation that is not one (beyond
        :data:`REPAIRABLE_ROTATION_ERROR`), a negative width or depth, or an object id that is not an
        integer >= -1.
    """
    a = np.asarray(array, dtype=float)
    if a.ndim == 1 and a.size == GRASPNET_COLUMNS:
        a = a.reshape(1, GRASPNET_COLUMNS)
    if a.ndim != 2 or a.shape[1] != GRASPNET_COLUMNS:
        raise ValueError(f"a GraspNet grasp array has shape (N, {GRASPNET_COLUMNS}), got {np.shape(array)}")
    if not np.all(np.isfinite(a)):
        row = int(np.argmax(~np.all(np.isfinite(a), axis=1)))
        raise ValueError(f"GraspNet grasp {row} has non-finite values")
    if np.any(a[:, 1] < 0) or np.any(a[:, 3] < 0):
        row = int(np.argmax((a[:, 1] < 0) | (a[:, 3] < 0)))
        raise ValueError(f"GraspNet grasp {row} has a negative width or depth")
    ids = a[:, 16]
    if np.any(ids != np.round(ids)) or np.any(ids < -1):
        raise ValueError("GraspNet object ids must be integers >= -1")
    n = len(a)
    R = a[:, 4:13].reshape(n, 3, 3)
    error = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) if n else np.zeros(0)
    if np.any(error > REPAIRABLE_ROTATION_ERROR) or np.any(np.linalg.det(R) < 0):
        row = int(np.argmax((error > REPAIRABLE_ROTATION_ERROR) | (np.linalg.det(R) < 0)))
        raise ValueError(f"GraspNet grasp {row}: columns 4:13 are not a rotation matrix")
    repair = error > 1e-9  # float32 files; exact rotations are kept bit for bit
    if np.any(repair):
        R = np.where(repair[:, None, None], Rotation.from_matrix(R).as_matrix(), R)
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = R
    X[:, :3, 3] = a[:, 13:16] + (a[:, 3] - FINGERTIP_X)[:, None] * R[:, :, 0]  # fingertips kept in place
    return GraspSet(X, a[:, 1], a[:, 0], source, object_id=ids.astype(np.int64))


def save_graspnet(grasps: GraspSet, path: str | Path) -> Path:
    """Write ``grasps`` as a GraspNet ``.npy`` (readable by ``graspnetAPI.GraspGroup().from_npy``)."""
    path = Path(path)
    if path.suffix != ".npy":
        raise ValueError(f"a GraspNet grasp file ends in .npy, got {path.name}")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, to_graspnet_array(grasps), allow_pickle=False)
    return path


def load_graspnet(path: str | Path, *, source: str = "graspnet") -> GraspSet:
    """Read a GraspNet ``.npy`` grasp array (ours or ``GraspGroup.save_npy``'s) as a :class:`GraspSet`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"grasp file not found: {path}")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f"{path}: not a numpy array file ({exc})") from None
    if not isinstance(array, np.ndarray):  # an .npz archive (ours is GraspSet.load's)
        array.close()
        raise ValueError(f"{path}: an .npz archive, not a GraspNet .npy array (read it with GraspSet.load)")
    try:
        return from_graspnet_array(array, source=source)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
