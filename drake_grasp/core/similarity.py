"""Similarity between parallel-jaw grasps (paper Sec. III).

    N(g, h) = exp(-|p_g - p_h|^2 / (2 sigma_p^2)) * exp(kappa * ((q_g . q_h)^2 - 1))

The orientation factor is a Dimroth-Watson kernel on the relative rotation. With
M = R_g^T R_h, (q_g . q_h)^2 = (1 + trace M) / 4. A parallel jaw is unchanged by a half turn
about its approach axis x, so the better of h and h * Rx(pi) is taken; trace(M Rx(pi)) =
M00 - M11 - M22, hence

    overlap(g, h) = max over the two = (1 + x_g.x_h + |y_g.y_h + z_g.z_h|) / 4

with x, y, z the columns of the rotation blocks -- no quaternion algebra needed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ._validation import as_poses, positive_scalar

#: Half turn about the grasp's approach axis x: G and G * Rx(pi) are the same grasp.
HALF_TURN_X = Rotation.from_rotvec([np.pi, 0.0, 0.0])


def orientation_overlap(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Half-turn-symmetric squared quaternion overlap, shape (N, M), in [0, 1].

    Parameters
    ----------
    R_a : ndarray, shape (N, 3, 3)
    R_b : ndarray, shape (M, 3, 3)

    Returns
    -------
    ndarray, shape (N, M)
        ``max((q_a.q_b)^2, (q_a.q_b')^2)`` with ``q_b'`` the quaternion of ``R_b Rx(pi)``;
        equals ``cos^2(theta / 2)`` for the smaller of the two relative rotation angles.
    """
    xx = R_a[:, :, 0] @ R_b[:, :, 0].T
    # Stack the y and z columns so y_a.y_b + z_a.z_b is one matrix product.
    yz_a = R_a[:, :, 1:].transpose(0, 2, 1).reshape(-1, 6)
    yz_b = R_b[:, :, 1:].transpose(0, 2, 1).reshape(-1, 6)
    s = (1.0 + xx + np.abs(yz_a @ yz_b.T)) * 0.25
    return np.clip(s, 0.0, 1.0, out=s)


def squared_distances(p_a: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Pairwise squared Euclidean distances, shape (N, M), for p_a (N, 3) and p_b (M, 3).

    Uses ``|a|^2 + |b|^2 - 2 a.b`` after centring both sets on a common point, which keeps the
    cancellation error far below sigma_p^2 for object-scale coordinates.
    """
    c = p_b.mean(axis=0) if len(p_b) else np.zeros(3)
    a = p_a - c
    b = p_b - c
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d2, 0.0, out=d2)


def log_similarity_dense(X_a: np.ndarray, X_b: np.ndarray, sigma_p: float, kappa: float
                         ) -> np.ndarray:
    """``log N`` for all pairs of two validated pose arrays, shape (N, M)."""
    d2 = squared_distances(X_a[:, :3, 3], X_b[:, :3, 3])
    s = orientation_overlap(X_a[:, :3, :3], X_b[:, :3, :3])
    return -d2 / (2.0 * sigma_p * sigma_p) + kappa * (s - 1.0)


def similarity(X_a, X_b, sigma_p: float = 0.01, kappa: float = 10.0) -> np.ndarray:
    """Similarity N(g, h) between every grasp of ``X_a`` and every grasp of ``X_b``.

    Parameters
    ----------
    X_a : array_like, shape (N, 4, 4) or (4, 4), or GraspSet
        Grasp-frame poses g (positions are the grasp-frame origins).
    X_b : array_like, shape (M, 4, 4) or (4, 4), or GraspSet
        Grasp-frame poses h, in the same frame as ``X_a``.
    sigma_p : float, default 0.01
        Positional bandwidth in metres (standard deviation of the Gaussian).
    kappa : float, default 10.0
        Dimroth-Watson concentration; the orientation factor is exp(-kappa sin^2(theta/2)),
        e^-1/2 at about 26 degrees for kappa = 10.

    Returns
    -------
    ndarray, shape (N, M)
        Values in [0, 1]; 1 exactly for identical grasps and for a half turn about the
        approach axis x. Symmetric in its arguments and invariant to a rigid transform applied
        to both sets.

    Examples
    --------
    >>> import numpy as np
    >>> a = np.eye(4); b = np.eye(4); b[0, 3] = 0.01
    >>> round(float(similarity(a, b)[0, 0]), 4)
    0.6065
    """
    sigma_p = positive_scalar(sigma_p, "sigma_p")
    kappa = positive_scalar(kappa, "kappa", allow_zero=True)
    A = as_poses(X_a, "X_a")
    B = as_poses(X_b, "X_b")
    return np.exp(log_similarity_dense(A, B, sigma_p, kappa))


def quaternion_pair_features(R: np.ndarray) -> np.ndarray:
    """Per-grasp quaternion features used by the sparse kernel, shape (N, 8).

    Columns 0-3 hold a unit quaternion of R, columns 4-7 one of ``R Rx(pi)`` (scipy does the
    composition). For a query quaternion q, with d1 = q.f[:4] and d2 = q.f[4:]:
    overlap = max(d1^2, d2^2) and x_g.x_h = 2 (d1^2 + d2^2) - 1. The sign of each quaternion
    is irrelevant because only squares are used.
    """
    if len(R) == 0:
        return np.zeros((0, 8))
    r = Rotation.from_quat(unit_quaternions(R))
    return np.hstack([r.as_quat(), (r * HALF_TURN_X).as_quat()])


def unit_quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of validated rotation matrices R (N, 3, 3), via scipy."""
    if len(R) == 0:
        return np.zeros((0, 4))
    try:  # the rotations are already validated: skip scipy's re-orthonormalisation (10x faster)
        r = Rotation.from_matrix(R, assume_valid=True)
    except TypeError:  # scipy < 1.15 has no assume_valid
        r = Rotation.from_matrix(R)
    return r.as_quat()
