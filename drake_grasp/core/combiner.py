"""Combining object representations (paper Sec. II-B, IV-E; Eq. 1, 5, 6) and the naive baseline.

    C(r_c | o)   = 1 - max_k P_k                          (cluster representation, Eq. 5)
    C(r_d^i | o) = P_i / sum_j P_j * max_k P_k            (detection i, Eq. 6)
    C(s | g, o)  = sum_r C(r | o) C(s | g, r)             (consensus, Eq. 1)

:func:`combine` pools the proposals of the trusted representations, scores the pooled grasps
with every trusted representation's evaluator, and post-processes like the original
implementation: drop grasps below 0.3, merge near-duplicates greedily (1 cm, 15 degrees, half
turn about the approach axis included), keep the best 100, sorted. By default it evaluates only
what can change that answer (:func:`_lazy_consensus`: per-grasp bounds from the evaluators, a
certified greedy merge), exactly; ``skip_bound`` (0.005) leaves out the representations whose
largest possible terms are negligible (every consensus low by at most that).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ._validation import as_poses, as_vector, positive_scalar
from ._merge_kernel import greedy_merge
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

    Notes
    -----
    The walk is one compiled loop (:func:`._merge_kernel.greedy_merge`): each grasp is tested against
    the grasps kept so far in the grid cells around it only, and the walk stops as soon as
    ``max_grasps`` are kept, so the cost grows with the grasps examined.
    """
    merge_distance = positive_scalar(merge_distance, "merge_distance", allow_zero=True)
    merge_angle = positive_scalar(merge_angle, "merge_angle", allow_zero=True)
    n = len(grasps)
    order = np.argsort(-grasps.confidence, kind="stable")
    limit = n if max_grasps is None else int(max_grasps)
    if n == 0 or limit <= 0:
        return np.zeros(0, dtype=np.intp)
    P, R = np.ascontiguousarray(grasps.positions, dtype=float), grasps.rotations
    s_min = np.cos(0.5 * min(merge_angle, np.pi)) ** 2
    # Cells wider than the merge distance (with slack for rounding, so close pairs are in neighbouring
    # cells), and at most ~64 along the set's largest extent (the grid's head array stays within 2 MB).
    cell = max(float(merge_distance) * (1 + 1e-9) + 1e-12, float(np.ptp(P, axis=0).max()) / 64)
    kept = greedy_merge(P, np.ascontiguousarray(R[:, :, 0]),
                        np.ascontiguousarray(np.concatenate([R[:, :, 1], R[:, :, 2]], axis=1)),
                        order.astype(np.int64), float(merge_distance) ** 2, float(s_min), cell, limit)
    return kept.astype(np.intp)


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
        that were not evaluated (weight <= min_weight, or left out under ``skip_bound``).
    weights : ndarray (R,)
        The representation weights C(r|o) used.
    evaluated : ndarray (R,) of bool
        Which representations were pooled and evaluated.
    pooled : ndarray (R,) of bool
        Which representations' proposals were pooled (weight > min_weight; this includes those
        left unevaluated under ``skip_bound``).
    """

    grasps: GraspSet
    components: np.ndarray
    weights: np.ndarray
    evaluated: np.ndarray
    pooled: np.ndarray | None = None


def combine(proposals: Sequence[GraspSet], evaluators: Sequence[Evaluator], weights,
            min_weight: float = 0.001, min_confidence: float = 0.3,
            merge_distance: float = 0.01, merge_angle: float = np.deg2rad(15),
            max_grasps: int = 100, return_components: bool = False, lazy: bool = True,
            skip_bound: float = 0.005):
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
    lazy : bool, default True
        Evaluate only what can change the answer (:func:`_lazy_consensus`): with per-grasp upper
        bounds from the evaluators (an ``upper_bound(X) -> (N,)`` method or a
        ``max_confidence`` attribute; evaluators without either are evaluated on every pooled
        grasp first), a pooled grasp is dropped as soon as its consensus provably cannot reach
        the last returned grasp's. The returned grasps, their order and their components are
        those of the eager evaluation (``lazy=False``), up to the evaluators' own rounding when
        called on a subset of the pool.
    skip_bound : float, default 0.005
        The one approximation: representations whose largest possible term
        ``weight * max_confidence`` is smallest are not evaluated as long as those terms sum
        to at most ``skip_bound`` (their proposals are still pooled and evaluated by the
        others; representations without ``max_confidence`` are never skipped). Every consensus
        is then low by at most ``skip_bound`` and never high; the skipped representations'
        components are NaN and ``evaluated`` is False for them (``pooled`` True). Pass 0 for
        the exact Eq. 1.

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

    skip_bound = positive_scalar(skip_bound, "skip_bound", allow_zero=True)

    pooled = w > min_weight
    pool = GraspSet.concatenate([p for p, a in zip(proposals, pooled) if a])
    active = pooled & ~_skipped(evaluators, w, pooled, skip_bound)
    n = len(pool)
    lazy_result = None
    if n and lazy:
        lazy_result = _lazy_consensus(pool, evaluators, w, active, min_confidence, merge_distance,
                                      merge_angle, max_grasps)
    if lazy_result is not None:
        comps, chosen, conf = lazy_result
    else:  # eager: every active representation on every pooled grasp
        comps = np.full((n, R), np.nan)
        if n:
            for r in np.flatnonzero(active):
                comps[:, r] = _evaluate(evaluators, r, pool.X)
        total = comps[:, active] @ w[active] if n else np.zeros(0)
        keep = np.flatnonzero(total >= min_confidence)
        chosen = keep[merge_near_duplicates(pool[keep].with_confidence(total[keep]), merge_distance,
                                            merge_angle, max_grasps)]
        conf = total[chosen]
    result = pool[chosen].with_confidence(conf)
    if not return_components:
        return result
    comps_out = comps[chosen]
    comps_out.flags.writeable = False
    return CombinedGrasps(result, comps_out, w.copy(), active.copy(), pooled.copy())


def _evaluate(evaluators, r: int, X: np.ndarray) -> np.ndarray:
    """evaluators[r](X), checked: shape (len(X),), finite. X are pooled poses (validated by their
    GraspSets), passed with ``checked=True`` to an evaluator that sets ``accepts_checked``."""
    n = len(X)
    ev = evaluators[r]
    c = np.asarray(ev(X, checked=True) if getattr(ev, "accepts_checked", False) else ev(X), dtype=np.float64)
    if c.shape != (n,):
        raise ValueError(f"evaluators[{r}] returned shape {c.shape}, expected ({n},)")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"evaluators[{r}] returned non-finite confidences")
    return c


def _cost(evaluator) -> float:
    """The evaluator's declared relative cost per grasp (``cost``), 1 by default."""
    c = getattr(evaluator, "cost", 1.0)
    c = float(c() if callable(c) else c)
    return c if np.isfinite(c) and c > 0 else 1.0


def _max_confidence(evaluator) -> float | None:
    """The evaluator's declared largest possible value (``max_confidence``), or None."""
    m = getattr(evaluator, "max_confidence", None)
    if m is None:
        return None
    m = float(m() if callable(m) else m)
    return m if np.isfinite(m) else None


def _skipped(evaluators, w, pooled, budget: float) -> np.ndarray:
    """(R,) bool: representations left unevaluated under ``skip_bound``: the smallest largest
    terms ``w_r * max_confidence_r`` whose sum stays within the budget."""
    out = np.zeros(len(w), bool)
    if budget <= 0:
        return out
    terms = []
    for r in np.flatnonzero(pooled):
        m = _max_confidence(evaluators[r])
        if m is not None and m >= 0:
            terms.append((w[r] * m, r))
    used = 0.0
    for term, r in sorted(terms):
        if used + term > budget:
            break
        used += term
        out[r] = True
    return out


def _bounds(evaluator, X: np.ndarray, tight: bool = False):
    """Per-grasp upper bounds of ``evaluator`` on X, or None if it offers none.

    ``tight=False``: the cheap bound, ``upper_bound(X)`` or else ``max_confidence``; ``tight=True``:
    ``upper_bound(X, tight=True)`` of an evaluator with ``tight_bound = True`` (a costlier one)."""
    f = getattr(evaluator, "upper_bound", None)
    if callable(f):
        # X are pooled poses (validated by their GraspSets): see _evaluate.
        kw = {"checked": True} if getattr(evaluator, "accepts_checked", False) else {}
        b = np.asarray(f(X, tight=True, **kw) if tight else f(X, **kw), dtype=np.float64)
        if b.shape != (len(X),) or np.any(np.isnan(b)):
            raise ValueError(f"upper_bound returned shape {b.shape} or NaN, expected ({len(X)},) values")
        return b
    m = _max_confidence(evaluator)
    return None if m is None else np.full(len(X), m)


#: The lazy path's first guess of the last returned grasp's consensus is this much below the
#: guess from the seeds (a lower guess costs evaluations, a higher one a second round).
_GUESS_MARGIN = 0.02
#: Each failed check lowers the guess by at least this much.
_GUESS_STEP = 0.05
#: Grasps evaluated in full for a guess, per returned grasp.
_SEEDS = 2
#: No guess while at most this many grasps per returned grasp can still matter (evaluating them
#: costs less than guessing).
_GUESS_MIN_LIVE = 4


class _BoundViolated(Exception):
    """An evaluator returned more than its bound (or a negative value)."""


def _lazy_consensus(pool: GraspSet, evaluators, w, active, min_confidence, merge_distance, merge_angle,
                    max_grasps):
    """(components (P, R), chosen pool indices, their consensus) by exact pruning, or None.

    Each active representation r bounds its confidence on every pooled grasp, 0 <= C_r(g) <=
    B_r(g) (its ``upper_bound`` or ``max_confidence``, refined where it can still matter by
    ``upper_bound(X, tight=True)`` if it sets ``tight_bound``), so each grasp's consensus is at
    most up(g): the known terms w_r C_r plus w_r B_r for the others. Given a guess T, the tight
    bounds and then every representation are computed, one representation at a time, on the grasps
    whose up(g) is still >= T; then every grasp with up(g) >= T is fully evaluated (E) and every
    other one has consensus < T. The greedy merge over E (in pool order) is certified to be the
    eager one's if it keeps ``max_grasps`` grasps and the last one has consensus c >= T, or if T is
    the threshold itself: the eager merge processes grasps by decreasing consensus, and every grasp
    it processes before stopping (consensus >= c >= T) is in E, in the same order. Otherwise T is
    lowered and the newly live grasps are evaluated, until certified (at the threshold at the
    latest). Guesses come from the most promising grasps (by up), evaluated in full, and from the
    greedy merge by the lower bounds (the known terms); a guess is only ever a guess, the check
    is what makes the result exact.

    Returns None (the caller evaluates eagerly) when an evaluator exceeds its bound or returns a
    negative value, which the argument excludes.
    """
    X = pool.X
    P, R = len(X), len(w)
    reps = np.flatnonzero(active)
    comps = np.full((P, R), np.nan)
    if not len(reps):
        return comps, np.zeros(0, dtype=np.intp), np.zeros(0)
    bound = np.zeros((P, R))
    tightened = np.ones((P, R), bool)  # tight bound applied, or none to apply
    unbounded = []
    for r in reps:
        ev = evaluators[r]
        b = _bounds(ev, X)
        if b is None:
            unbounded.append(r)
            b = np.full(P, np.inf)
        elif getattr(ev, "tight_bound", False):
            tightened[:, r] = False
        bound[:, r] = b
    known = np.zeros((P, R), bool)
    known[:, ~active] = True
    wa = np.where(active, w, 0.0)
    floor = float(min_confidence)
    # terms[g, r]: the known value w/o weight where known (0 for the inactive columns), else the
    # bound; kept up to date in place by run and tighten (the same matrix as
    # np.where(known, np.nan_to_num(comps), bound), never rebuilt). up(g) = terms[g] @ wa, cached
    # until terms change.
    terms = np.where(known, 0.0, bound)
    cache = [None]

    def up():
        if cache[0] is None:
            cache[0] = terms @ wa
            cache[0].flags.writeable = False  # shared between calls
        return cache[0]

    def run(r, idx):
        if not len(idx):
            return
        c = _evaluate(evaluators, r, X[idx])
        if np.any(c < 0) or np.any(c > bound[idx, r] + 1e-9):
            raise _BoundViolated
        comps[idx, r] = c
        known[idx, r] = True
        terms[idx, r] = c
        cache[0] = None

    def tighten(r, idx):
        idx = idx[~tightened[idx, r] & ~known[idx, r]]
        if len(idx):
            bound[idx, r] = np.minimum(bound[idx, r], _bounds(evaluators[r], X[idx], tight=True))
            tightened[idx, r] = True
            terms[idx, r] = bound[idx, r]
            cache[0] = None

    def greedy(cands):
        """Pool indices the greedy merge keeps among the fully known ``cands`` (pool order)."""
        total = comps[cands][:, active] @ w[active]
        cands, total = cands[total >= min_confidence], total[total >= min_confidence]
        kept = merge_near_duplicates(pool[cands].with_confidence(total), merge_distance, merge_angle, max_grasps)
        return cands[kept], total[kept]

    def guess(T):
        """Evaluate the most promising spread-out grasps (by the bounds) in full; the last of the
        ``max_grasps`` the greedy merge keeps among the fully known grasps, less a margin, if above T."""
        u = up()
        cand = np.flatnonzero(u >= T)
        if len(cand) <= _GUESS_MIN_LIVE * max_grasps or max_grasps <= 0:
            return T  # few enough to evaluate as they are
        # Spread out: the greedy merge by the bounds (near-duplicates of better ones would be
        # suppressed anyway).
        seeds = cand[merge_near_duplicates(pool[cand].with_confidence(u[cand]), merge_distance, merge_angle,
                                           _SEEDS * max_grasps)]
        for r in order:
            tighten(r, seeds)
            run(r, seeds[~known[seeds, r]])
        kept, total = greedy(np.flatnonzero(known.all(axis=1)))
        return max(T, float(total[-1]) - _GUESS_MARGIN) if len(kept) >= max_grasps else T

    def lower_guess(T):
        """The last of the ``max_grasps`` the greedy merge keeps by the lower bounds (the known terms)
        among the live grasps, if above T."""
        live = np.flatnonzero(up() >= T)
        if len(live) <= _GUESS_MIN_LIVE * max_grasps or max_grasps <= 0:
            return T  # few enough to evaluate as they are
        lo = np.nan_to_num(comps[live]) @ wa
        live, lo = live[lo >= T], lo[lo >= T]
        if len(live) < max_grasps:
            return T
        kept = merge_near_duplicates(pool[live].with_confidence(lo), merge_distance, merge_angle, max_grasps)
        return max(T, float(lo[kept[-1]]) - 1e-9) if len(kept) >= max_grasps else T

    order = sorted((r for r in reps if r not in unbounded), key=lambda r: -w[r] * float(np.max(bound[:, r])))
    try:
        for r in unbounded:  # no bound: evaluated everywhere, first
            run(r, np.arange(P))
        T = floor
        guessing = True  # after a failed check, T only goes down
        while True:
            for i, r in enumerate(order):  # tight bounds where they can still matter
                tighten(r, np.flatnonzero(up() >= T))
                if guessing and i == 0:
                    T = guess(T)
            if guessing:
                T = guess(T)
            pending = list(order)
            while pending:
                # Next, the representation whose evaluation should lower the bounds of the live
                # grasps most per unit of cost (``cost``: the evaluator's relative cost per grasp).
                live_all = up() >= T
                gain = []
                for r in pending:
                    b = bound[live_all & ~known[:, r], r]
                    gain.append(w[r] * (float(b.mean()) if len(b) else 0.0) / _cost(evaluators[r]))
                r = pending.pop(int(np.argmax(gain)))
                live = np.flatnonzero(live_all & ~known[:, r])
                tighten(r, live)
                run(r, live[up()[live] >= T])
                if guessing:
                    T = lower_guess(T)
            live = np.flatnonzero(up() >= T)  # all fully known now
            chosen, total = greedy(live)
            if T <= floor or (len(chosen) >= max_grasps and total[-1] >= T):
                break
            T = max(floor, min(T, float(total[-1]) if len(chosen) >= max_grasps else T) - _GUESS_STEP)
            guessing = False
    except _BoundViolated:
        return None
    comps[up() < T] = np.nan  # cannot be returned; some of their columns are unknown anyway
    return comps, chosen, total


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
