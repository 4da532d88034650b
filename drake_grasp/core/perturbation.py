"""Robustness to execution errors (paper Sec. IV-C, Eq. 4).

    C(s|g, r) = sum_p C(s|g_p, r) P(g_p|g)

over 7 perturbations: g itself with weight 3/9 and g shifted by +-d along each of its own x, y, z
axes with weight 1/9 each. This is the unscented transform over (x, y, z) with centre weight 1/3
and sigma = d * sqrt((1 - 1/3) / 3) = 0.47 cm for d = 1 cm.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ._validation import as_poses, positive_scalar

#: Weights P(g_p|g) of the 7 perturbations, in the order of :func:`perturb`.
PERTURBATION_WEIGHTS = np.array([3, 1, 1, 1, 1, 1, 1], dtype=np.float64) / 9.0
PERTURBATION_WEIGHTS.flags.writeable = False

#: Offsets of the 7 perturbations in units of d, in the grasp frame.
_OFFSETS_G = np.array([
    [0.0, 0.0, 0.0],   # centre
    [1.0, 0.0, 0.0],   # +x (approach)
    [-1.0, 0.0, 0.0],  # -x
    [0.0, 1.0, 0.0],   # +y (closing direction)
    [0.0, -1.0, 0.0],  # -y
    [0.0, 0.0, 1.0],   # +z
    [0.0, 0.0, -1.0],  # -z
])

Evaluator = Callable[[np.ndarray], np.ndarray]


def perturb(X, d: float = 0.01):
    """The 7 execution-error perturbations of each grasp.

    Parameters
    ----------
    X : array_like (N, 4, 4) or (4, 4), or GraspSet
        Grasp-frame poses.
    d : float, default 0.01
        Offset in metres along each of the grasp's own axes.

    Returns
    -------
    poses : ndarray (N, 7, 4, 4)
        For each grasp: itself, then shifted by +d x_G, -d x_G, +d y_G, -d y_G, +d z_G, -d z_G
        (orientation unchanged).
    weights : ndarray (7,)
        3/9 for the centre, 1/9 for each shifted grasp; they sum to 1.
    """
    X = as_poses(X, "X")
    d = positive_scalar(d, "d", allow_zero=True)
    out = np.repeat(X[:, None], 7, axis=1)
    # p + R @ offset for each offset: offsets are in the grasp's own frame.
    out[:, :, :3, 3] += d * np.einsum("nij,kj->nki", X[:, :3, :3], _OFFSETS_G)
    return out, PERTURBATION_WEIGHTS.copy()


def robust_evaluate(evaluator: Evaluator, X, d: float = 0.01) -> np.ndarray:
    """Perturbation-robust confidence of each grasp (Eq. 4), with one batched evaluator call.

    Parameters
    ----------
    evaluator : callable
        Maps poses (K, 4, 4) to confidences (K,).
    X : array_like (N, 4, 4) or GraspSet
        Grasps to evaluate.
    d : float, default 0.01
        Perturbation offset (m).

    Returns
    -------
    ndarray (N,)
        ``sum_p w_p evaluator(g_p)``.
    """
    poses, w = perturb(X, d)
    n = poses.shape[0]
    if n == 0:
        return np.zeros(0)
    c = np.asarray(evaluator(poses.reshape(n * 7, 4, 4)), dtype=np.float64)
    if c.shape != (n * 7,):
        raise ValueError(f"evaluator returned shape {c.shape}, expected ({n * 7},)")
    return c.reshape(n, 7) @ w


def robust(evaluator: Evaluator, d: float = 0.01) -> Evaluator:
    """Wrap a per-grasp evaluator into its perturbation-robust version (Eq. 4).

    Returns a callable ``f(X (N, 4, 4)) -> (N,)`` equal to ``robust_evaluate(evaluator, X, d)``.
    """
    d = positive_scalar(d, "d", allow_zero=True)

    def robust_evaluator(X) -> np.ndarray:
        return robust_evaluate(evaluator, X, d)

    robust_evaluator.__name__ = f"robust({getattr(evaluator, '__name__', type(evaluator).__name__)})"
    robust_evaluator.__doc__ = f"Perturbation-robust (d = {d} m) version of {evaluator!r}."
    return robust_evaluator
