"""Reading grasps a user gives on the command line or in a file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform

from drake_grasp.core import GraspSet


def parse_grasp(text: str) -> GraspSet:
    """One world-frame grasp from ``"x y z qw qx qy qz width"`` (metres); the quaternion is normalised."""
    values = [float(v) for v in text.replace(",", " ").split()]
    if len(values) != 8:
        raise ValueError(f"a grasp is 'x y z qw qx qy qz width' (8 numbers), got {len(values)}: {text!r}")
    if not all(np.isfinite(values)):
        raise ValueError(f"grasp values must be finite: {text!r}")
    q = np.array(values[3:7])
    if np.linalg.norm(q) < 1e-9:
        raise ValueError(f"the grasp quaternion is zero: {text!r}")
    if values[7] < 0:
        raise ValueError(f"the grasp width must be >= 0: {text!r}")
    X = RigidTransform(Quaternion(q / np.linalg.norm(q)), values[:3]).GetAsMatrix4()
    return GraspSet(X, values[7], 1.0, "given")


def load_grasps(path: str | Path) -> GraspSet:
    """World-frame grasps from an ``.npz``: a saved :class:`~drake_grasp.core.GraspSet`, or arrays ``X``
    (N, 4, 4) and ``width`` (N,) with an optional ``confidence`` (N,) (tried in input order without one);
    or from a ``.npy`` in GraspNet's ``GraspGroup`` layout (:mod:`drake_grasp.interchange`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"grasp file not found: {path}")
    if path.suffix == ".npy":
        from drake_grasp.interchange import load_graspnet

        return load_graspnet(path)
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        if "X" not in files or "width" not in files:
            raise ValueError(f"{path}: expected arrays 'X' (N,4,4) and 'width' (N,), found {sorted(files)}")
        X = np.asarray(z["X"], float).reshape(-1, 4, 4)
        width = np.broadcast_to(np.asarray(z["width"], float), (len(X),)).copy()
        if "confidence" in files:
            confidence = np.asarray(z["confidence"], float)
        else:  # keep the file's order: decreasing pseudo-confidences
            confidence = np.linspace(1.0, 0.5, len(X)) if len(X) > 1 else np.ones(len(X))
        source = z["source"].astype(str) if "source" in files else "given"
    if confidence.shape != (len(X),):
        raise ValueError(f"{path}: confidence has shape {confidence.shape}, expected ({len(X)},)")
    try:
        return GraspSet(X, width, confidence, source)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
