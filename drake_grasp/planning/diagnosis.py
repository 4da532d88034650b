"""When no grasp is trusted: does the robot need another view, or is there no good grasp? (beyond the paper)

The paper's Sec. VI proposes using the confidence to decide what to do when nothing is trusted. This
module tells the two cases apart from what one look gives, as a pure function of the plan:

* **needs another view**: the object is not seen well enough to judge. Its cluster touches the image
  border (part of it is outside the view), it is thin (few points), or the trusted representations
  disagree (one finds confident grasps that another, of comparable weight, rejects).
* **no good grasp**: the view is good and the representations agree that nothing works, or the object
  is wider than the gripper's opening in every horizontal direction.

The second view itself (moving the head or the torso and fusing the clouds) is not built yet.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np

from drake_grasp.execution import robot as pr2

CONFIDENT = "confident"
NEEDS_VIEW = "needs another view"
NO_GOOD_GRASP = "no good grasp"

#: Below this best confidence, nothing is trusted.
TRUST_THRESHOLD = 0.5
#: A cluster with fewer points is too thin to judge.
MIN_POINTS = 150
#: Pixels from the border within which a cluster point counts as touching it.
EDGE_MARGIN_PX = 3
#: Two representations disagree when one's best own grasp reaches this and the other rates it below
#: :data:`REJECT_LEVEL`, both with at least :data:`MIN_WEIGHT`.
ACCEPT_LEVEL, REJECT_LEVEL, MIN_WEIGHT = 0.6, 0.2, 0.15


@dc.dataclass(frozen=True)
class Diagnosis:
    """``kind`` is :data:`CONFIDENT`, :data:`NEEDS_VIEW` or :data:`NO_GOOD_GRASP`; ``reasons`` say why."""

    kind: str
    reasons: tuple[str, ...]
    best_confidence: float

    def to_dict(self) -> dict:
        return {"kind": self.kind, "reasons": list(self.reasons), "best_confidence": round(self.best_confidence, 4)}


def touches_image_border(points_W: np.ndarray, X_WC: np.ndarray, intrinsics: dict,
                         margin_px: float = EDGE_MARGIN_PX) -> bool:
    """Whether any point (N, 3), projected into the camera (``X_WC`` (4, 4); ``intrinsics`` with fx, fy,
    cx, cy, width, height; +z along the optical axis), lands within ``margin_px`` of the image border."""
    p = np.asarray(points_W, float).reshape(-1, 3)
    if len(p) == 0:
        return False
    X_CW = np.linalg.inv(np.asarray(X_WC, float))
    q = p @ X_CW[:3, :3].T + X_CW[:3, 3]
    q = q[q[:, 2] > 1e-6]
    u = intrinsics["fx"] * q[:, 0] / q[:, 2] + intrinsics["cx"]
    v = intrinsics["fy"] * q[:, 1] / q[:, 2] + intrinsics["cy"]
    w, h = intrinsics["width"], intrinsics["height"]
    return bool(np.any((u < margin_px) | (v < margin_px) | (u > w - 1 - margin_px) | (v > h - 1 - margin_px)))


def _disagreement(plan) -> str:
    """A reason when two trusted representations disagree, else "": one's own best proposal reaches
    :data:`ACCEPT_LEVEL` and the other rates it below :data:`REJECT_LEVEL`.

    The proposals are examined before the combiner's threshold: a disagreement is exactly what keeps a
    consensus below it, so the returned grasps alone would hide it."""
    weights = np.asarray(plan.weights, float)
    best_own = tuple(getattr(plan, "best_own", ()))
    if len(best_own) != len(weights):
        return ""
    trusted = [i for i in np.flatnonzero(weights >= MIN_WEIGHT) if len(best_own[i][0])]
    for a in trusted:
        grasp = best_own[a][0]
        if grasp.confidence[0] < ACCEPT_LEVEL:
            continue
        for b in np.flatnonzero(weights >= MIN_WEIGHT):
            if b == a:
                continue
            rating = float(np.asarray(best_own[b][1](grasp.X))[0])
            if rating < REJECT_LEVEL:
                return (f"{plan.representations[a]} rates its best grasp {grasp.confidence[0]:.2f}, "
                        f"{plan.representations[b]} {rating:.2f}")
    return ""


def diagnose(plan, cluster, *, touches_border: bool = False, threshold: float = TRUST_THRESHOLD) -> Diagnosis:
    """Classify one object's plan (a :class:`~drake_grasp.planning.collaborative.CollaborativePlan`).

    Parameters
    ----------
    plan : its grasps, representations, weights and per-representation confidences.
    cluster : the segmented object (points, footprint extents).
    touches_border : whether the cluster reaches the image border (:func:`touches_image_border`).
    threshold : the confidence from which a grasp is trusted.
    """
    best = float(plan.grasps.confidence.max()) if len(plan.grasps) else 0.0
    if best >= threshold:
        return Diagnosis(CONFIDENT, (), best)
    view = []
    if touches_border:
        view.append("the object reaches the image border: part of it is outside the view")
    if cluster.n_points < MIN_POINTS:
        view.append(f"only {cluster.n_points} points (fewer than {MIN_POINTS})")
    if reason := _disagreement(plan):
        view.append(reason)
    if view:
        return Diagnosis(NEEDS_VIEW, tuple(view), best)
    a, b, _ = (float(v) for v in cluster.extents)
    if min(a, b) > pr2.MAX_OPENING:
        return Diagnosis(NO_GOOD_GRASP, (f"wider than the gripper opening in every direction "
                                         f"({a * 100:.1f} x {b * 100:.1f} cm, opening {pr2.MAX_OPENING * 100:.0f} cm)",),
                         best)
    who = "the representations agree" if len(plan.weights) > 1 else "the cluster alone"
    return Diagnosis(NO_GOOD_GRASP, (f"{who}: no grasp reaches {threshold}"
                                     + (f" (best {best:.2f})" if len(plan.grasps) else ""),), best)


def diagnose_perceived(plan, points, table, X_WC, intrinsics: dict, *, threshold: float = TRUST_THRESHOLD,
                       distrust_cut: bool = False):
    """:func:`diagnose` for a perceived object given by its points (N, 3) on the table plane, seen by a camera
    at the believed pose ``X_WC`` (4, 4) with ``intrinsics`` (fx, fy, cx, cy, width, height).

    With ``distrust_cut``, an object the image border cuts is never "confident": a confidence computed on
    its visible part alone is not trusted. Returns (Diagnosis, the object as a Cluster)."""
    from drake_grasp.perception.segmentation import Cluster, principal_box

    points = np.asarray(points, float)
    X_WB, extents = principal_box(points, table.normal, table.offset)
    cut = touches_image_border(points, X_WC, intrinsics)
    cluster = Cluster(points, points.mean(axis=0), X_WB, extents)
    return diagnose(plan, cluster, touches_border=cut,
                    threshold=float("inf") if (cut and distrust_cut) else threshold), cluster
