"""Combining object representations (paper Sec. II-B, IV-E; Eq. 1, 5, 6) and the naive baseline.

    C(r_c | o)   = 1 - max_k P_k                          (cluster representation, Eq. 5)
    C(r_d^i | o) = P_i / sum_j P_j * max_k P_k            (detection i, Eq. 6)
    C(s | g, o)  = sum_r C(r | o) C(s | g, r)             (consensus, Eq. 1)

:func:`combine` pools the proposals of the trusted representations, scores every pooled grasp
with every trusted representation's evaluator, and post-processes like the original
implementation: drop grasps below 0.3, merge near-duplicates greedily (1 cm, 15 degrees, half
turn about the approach axis included), keep the best 100, sorted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from ._validation import as_poses, as_vector, positive_scalar
from .grasp_set import GraspSet

Evaluator = Callable[[np.ndarray], np.ndarray]


def representation_weights(p_detect):
    """Confidence C(r|o) of the cluster and of each detection (Eq. 5 and 6).

    Parameters
    ----------
    p_detect : array_like (K,)
        Calibrated probabilities P(r_d^i | o) that each detection is correct, in [0, 1].
        Empty when nothing was recognised.

    Returns
    -------
    w_cluster : float
        ``1 - max_k P_k`` (1 with no detections).
    w_detect : ndarray (K,)
        ``P_i / sum_j P_j * max_k P_k`` (0 where all P are 0). With the cluster weight the
        weights sum to 1.

    Raises
    ------
    ValueError
        If a probability is outside [0, 1], non-finite, or the input is not 1-D.
    """
    p = as_vector(p_detect, None, "p_detect")
    if np.any((p < 0) | (p > 1)):
        raise ValueError(f"detection probabilities must lie in [0, 1], got {p.tolist()}")
    if p.size == 0 or p.max() == 0.0:
        return 1.0, np.zeros_like(p)
    best = float(p.max())
    return 1.0 - best, p / p.sum() * best


def pair_overlap(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Row-wise half-turn-symmetric overlap cos^2(theta / 2) of R_a[k] and R_b[k], shape (P,)."""
    xx = (R_a[:, :, 0] * R_b[:, :, 0]).sum(1)
    w = (R_a[:, :, 1] * R_b[:, :, 1]).sum(1) + (R_a[:, :, 2] * R_b[:, :, 2]).sum(1)
    return np.clip((1.0 + xx + np.abs(w)) * 0.25, 0.0, 1.0)


def merge_near_duplicates(grasps: GraspSet, merge_distance: float = 0.01,
                          merge_angle: float = np.deg2rad(15), max_grasps: int | None = None
                          ) -> np.ndarray:
    """Greedy near-duplicate suppression in decreasing confidence.

    A grasp is dropped when it lies within ``merge_distance`` (m) and ``merge_angle`` (rad,
    with the half turn about the approach axis counted as no rotation) of a grasp already
    kept; the bounds are inclusive.

    Returns
    -------
    ndarray of int
        Indices into ``grasps`` of the kept grasps, by decreasing confidence (ties: original
        order); at most ``max_grasps`` of them.
    """
    n = len(grasps)
    order = np.argsort(-grasps.confidence, kind="stable")
    limit = n if max_grasps is None else int(max_grasps)
    if n == 0 or limit <= 0:
        return np.zeros(0, dtype=np.intp)
    # Near pairs, once: positions by k-d tree, then the orientation test on those pairs only.
    pairs = cKDTree(grasps.positions).query_pairs(merge_distance, output_type="ndarray")
    if len(pairs):
        R = grasps.rotations
        s_min = np.cos(0.5 * min(merge_angle, np.pi)) ** 2
        close = pair_overlap(R[pairs[:, 0]], R[pairs[:, 1]]) >= s_min - 1e-12
        pairs = pairs[close]
    # Adjacency lists in CSR form (both directions).
    a = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.intp)
    b = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.intp)
    srt = np.argsort(a, kind="stable")
    nbr = b[srt]
    start = np.searchsorted(a[srt], np.arange(n + 1))
    suppressed = np.zeros(n, dtype=bool)
    kept = []
    for g in order:  # stops after `limit` kept grasps; suppressed ones cost one test
        if suppressed[g]:
            continue
        kept.append(g)
        if len(kept) == limit:
            break
        suppressed[nbr[start[g]:start[g + 1]]] = True
    return np.asarray(kept, dtype=np.intp)


@dataclass(frozen=True)
class CombinedGrasps:
    """Result of :func:`combine` with ``return_components=True``.

    Attributes
    ----------
    grasps : GraspSet
        The ranked grasps; ``confidence`` is the consensus C(s|g, o), ``source`` the
        representation that proposed each grasp.
    components : ndarray (N, R)
        C(s|g, r) of each returned grasp under each representation, NaN for representations
        that were skipped (weight <= min_weight).
    weights : ndarray (R,)
        The representation weights C(r|o) used.
    evaluated : ndarray (R,) of bool
        Which representations were pooled and evaluated.
    """

    grasps: GraspSet
    components: np.ndarray
    weights: np.ndarray
    evaluated: np.ndarray


def combine(proposals: Sequence[GraspSet], evaluators: Sequence[Evaluator], weights,
            min_weight: float = 0.001, min_confidence: float = 0.3,
            merge_distance: float = 0.01, merge_angle: float = np.deg2rad(15),
            max_grasps: int = 100, return_components: bool = False):
    """Collaborative grasp ranking over several object representations (Eq. 1).

    Parameters
    ----------
    proposals : sequence of GraspSet, length R
        Grasps proposed by each representation, all in one common frame (e.g. world).
    evaluators : sequence of callables, length R
        ``evaluators[r](X (N, 4, 4)) -> (N,)`` gives C(s|g, r) for poses in that common frame
        (wrap a model-frame evaluator with :func:`in_model_frame`, and with
        :func:`~drake_grasp.core.robust` for execution-error robustness).
    weights : array_like (R,)
        C(r|o), e.g. from :func:`representation_weights`.
    min_weight : float, default 0.001
        Representations with weight <= min_weight are neither pooled nor evaluated: their
        term in Eq. 1 is at most min_weight, below the merge and threshold resolution, and
        skipping them saves their (possibly expensive) evaluation. Pass 0 to evaluate every
        representation with a positive weight.
    min_confidence : float, default 0.3
        Grasps with consensus below this are dropped.
    merge_distance, merge_angle : float
        Near-duplicate radius (m) and angle (rad), see :func:`merge_near_duplicates`.
    max_grasps : int, default 100
        At most this many grasps are returned.
    return_components : bool, default False
        Also return the per-representation confidences (see :class:`CombinedGrasps`).

    Returns
    -------
    GraspSet or CombinedGrasps
        Grasps by decreasing consensus confidence (ties keep pool order: representation order,
        then proposal order). An empty set when nothing qualifies.
    """
    proposals = list(proposals)
    evaluators = list(evaluators)
    R = len(proposals)
    if len(evaluators) != R:
        raise ValueError(f"got {R} proposal sets but {len(evaluators)} evaluators")
    w = as_vector(weights, R, "weights")
    if np.any(w < 0):
        raise ValueError(f"weights must be >= 0, got {w.tolist()}")
    for r, p in enumerate(proposals):
        if not isinstance(p, GraspSet):
            raise TypeError(f"proposals[{r}] must be a GraspSet, got {type(p).__name__}")
    min_weight = positive_scalar(min_weight, "min_weight", allow_zero=True)
    merge_distance = positive_scalar(merge_distance, "merge_distance", allow_zero=True)
    merge_angle = positive_scalar(merge_angle, "merge_angle", allow_zero=True)
    max_grasps = int(max_grasps)
    if max_grasps < 0:
        raise ValueError(f"max_grasps must be >= 0, got {max_grasps}")

    active = w > min_weight
    pool = GraspSet.concatenate([p for p, a in zip(proposals, active) if a])
    n = len(pool)
    comps = np.full((n, R), np.nan)
    if n:
        for r in np.flatnonzero(active):
            c = np.asarray(evaluators[r](pool.X), dtype=np.float64)
            if c.shape != (n,):
                raise ValueError(f"evaluators[{r}] returned shape {c.shape}, expected ({n},)")
            if not np.all(np.isfinite(c)):
                raise ValueError(f"evaluators[{r}] returned non-finite confidences")
            comps[:, r] = c
    total = comps[:, active] @ w[active] if n else np.zeros(0)
    scored = pool.with_confidence(total)
    keep = np.flatnonzero(total >= min_confidence)
    chosen = keep[merge_near_duplicates(scored[keep], merge_distance, merge_angle, max_grasps)]
    result = scored[chosen]
    if not return_components:
        return result
    comps_out = comps[chosen]
    comps_out.flags.writeable = False
    return CombinedGrasps(result, comps_out, w.copy(), active.copy())


def naive_select(grasps: GraspSet, threshold: float = 0.9) -> GraspSet:
    """The paper's naive baseline: grasps whose confidence exceeds ``threshold``, sorted.

    Feed it the top recognition result's precomputed grasps (confidence = their success
    probability); the comparison is strict, as in "exceeds".
    """
    if not isinstance(grasps, GraspSet):
        raise TypeError(f"grasps must be a GraspSet, got {type(grasps).__name__}")
    return grasps[grasps.confidence > float(threshold)].sorted()


def in_model_frame(evaluator: Evaluator, X_WO) -> Evaluator:
    """Adapt a model-frame evaluator to world-frame poses: ``f(X_WG) = evaluator(X_OW X_WG)``.

    Parameters
    ----------
    evaluator : callable
        Takes grasp poses in the model frame O, (N, 4, 4) -> (N,).
    X_WO : array_like (4, 4) or RigidTransform
        Pose of the model (e.g. a detection's fitted pose) in the world.
    """
    T = as_poses(X_WO, "X_WO")[0]
    X_OW = np.eye(4)
    X_OW[:3, :3] = T[:3, :3].T
    X_OW[:3, 3] = -T[:3, :3].T @ T[:3, 3]

    def evaluate_world(X_WG) -> np.ndarray:
        return evaluator(X_OW @ as_poses(X_WG, "X_WG"))

    return evaluate_world
