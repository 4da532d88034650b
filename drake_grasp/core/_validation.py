"""Input checks shared by the core modules.

Every public function funnels its pose arguments through :func:`as_poses` so the error
messages are uniform and the hot paths can assume clean ``float64`` (N, 4, 4) arrays.
"""

from __future__ import annotations

import numpy as np

#: Tolerance on ``|R^T R - I|`` (max abs entry) and on the bottom row of a homogeneous pose.
#: Loose enough for poses that went through float32 or a few compositions, tight enough to
#: catch a scaled or sheared matrix.
ROTATION_TOL = 1e-6


def as_poses(X, name: str = "X", *, allow_single: bool = True) -> np.ndarray:
    """Return ``X`` as a validated float64 array of homogeneous rigid transforms, shape (N, 4, 4).

    Accepts an (N, 4, 4) or (4, 4) array, a :class:`~drake_grasp.core.GraspSet` (its poses), or
    anything with ``GetAsMatrix4()`` (a pydrake ``RigidTransform``).

    Raises
    ------
    ValueError
        Wrong shape, non-finite entries, a bottom row other than (0, 0, 0, 1), or a rotation
        block that is not orthonormal with determinant +1 (within :data:`ROTATION_TOL`).
    """
    if hasattr(X, "X") and hasattr(X, "confidence"):  # a GraspSet: duck-typed, avoids a cycle
        return X.X
    if hasattr(X, "GetAsMatrix4"):
        X = X.GetAsMatrix4()
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of 4x4 poses: {exc}") from None
    if X.ndim == 2 and allow_single:
        X = X[None]
    if X.ndim != 3 or X.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {X.shape}")
    check_rigid(X, name)
    return X


def check_rigid(X: np.ndarray, name: str = "X") -> None:
    """Raise ValueError unless every X[i] (shape (N, 4, 4)) is a finite rigid transform."""
    if not np.all(np.isfinite(X)):
        bad = np.flatnonzero(~np.isfinite(X).all(axis=(1, 2)))
        raise ValueError(f"{name} contains non-finite values (first bad pose index {bad[0]})")
    if X.shape[0] == 0:
        return
    bottom = np.abs(X[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    if np.any(bottom > ROTATION_TOL):
        raise ValueError(
            f"{name}: bottom row of pose {int(np.argmax(bottom))} is not (0, 0, 0, 1)"
        )
    # Column-wise dot products: much cheaper than batched 3x3 products for many poses.
    c0, c1, c2 = X[:, :3, 0], X[:, :3, 1], X[:, :3, 2]
    gram = np.stack([(c0 * c0).sum(1) - 1.0, (c1 * c1).sum(1) - 1.0, (c2 * c2).sum(1) - 1.0,
                     (c0 * c1).sum(1), (c0 * c2).sum(1), (c1 * c2).sum(1)])
    err = np.abs(gram).max(axis=0)
    if np.any(err > ROTATION_TOL):
        i = int(np.argmax(err))
        raise ValueError(
            f"{name}: rotation part of pose {i} is not orthonormal "
            f"(max |R^T R - I| = {err[i]:.3g} > {ROTATION_TOL:g})"
        )
    # The scalar triple product (c0 x c1) . c2, written out: np.cross costs ~75 us per call, which
    # dominated validating a single pose.
    det = ((c0[:, 1] * c1[:, 2] - c0[:, 2] * c1[:, 1]) * c2[:, 0]
           + (c0[:, 2] * c1[:, 0] - c0[:, 0] * c1[:, 2]) * c2[:, 1]
           + (c0[:, 0] * c1[:, 1] - c0[:, 1] * c1[:, 0]) * c2[:, 2])
    if np.any(det < 0):
        raise ValueError(
            f"{name}: rotation part of pose {int(np.argmax(det < 0))} is a reflection (det < 0)"
        )


def as_vector(v, n: int | None, name: str, *, dtype=np.float64) -> np.ndarray:
    """Return ``v`` as a finite 1-D array (scalars broadcast to length ``n`` when ``n`` given)."""
    try:
        a = np.asarray(v, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    if a.ndim == 0 and n is not None:
        a = np.full(n, a, dtype=dtype)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} must have length {n}, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return a


def positive_scalar(x, name: str, *, allow_zero: bool = False) -> float:
    """Return ``x`` as a float, raising ValueError unless finite and > 0 (or >= 0)."""
    x = float(x)
    if not np.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite {'non-negative' if allow_zero else 'positive'} "
                         f"number, got {x}")
    return x
