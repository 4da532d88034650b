"""The primitive-shape representation: grasps planned on a cylinder, box or sphere fitted to the cluster.

A third kind of representation beside the cluster and the detected models (the paper's Sec. VI). For each
:class:`~drake_grasp.perception.primitives.PrimitiveFit`:

* **proposals**: analytic parallel-jaw grasps for the shape (side grasps through the axis or across a
  pair of faces at a few heights and approach directions, top-down grasps across the top), kept when the
  shape fits the gripper's opening, each scored by the project's explicit quality metric on the shape's
  mesh with the Eq. 4 perturbations and mapped to P(success) by the Fig. 5 curve, as the database's
  stored grasps are;
* **evaluator**: regression over those scored proposals (Eq. 2-3, symmetric about the axis for a
  cylinder and a sphere), so any pooled grasp is evaluated as on a database model;
* **probability**: P(the fit is adequate | its residual), the calibrated curve of
  :func:`drake_grasp.curves.load_primitive_calibration`.

The combiner takes a primitive exactly as one more detection (:func:`drake_grasp.planning.collaborative.
combine_plans`): Eq. 5-6 with the primitives' adequacy probabilities beside the detections' recognition
probabilities, so the cluster's weight is one minus the best of them all.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np

from drake_grasp.core import GraspRegressor, GraspSet, perturb
from drake_grasp.curves import (GraspCalibration, ScoreCalibration, load_grasp_calibration, primitive_adequacy,
                                robust_probability)
from drake_grasp.execution import robot as pr2
from drake_grasp.perception.primitives import PrimitiveError, PrimitiveFit, fit_primitives
from drake_grasp.perception.segmentation import Cluster, TablePlane

#: Clearance added to the shape's width before it must fit the gripper's opening (m).
OPENING_CLEARANCE = 0.01
#: Side-grasp approach directions around a cylinder or sphere, and top-grasp closing directions.
N_AZIMUTHS = 12
N_TOP_ANGLES = 6
#: Heights of side grasps, as fractions of the shape's height.
SIDE_HEIGHTS = (0.3, 0.55, 0.8)
#: How far below the top a top-down grasp's pads sit (m), and how far above the table its fingertips
#: stay at least.
TOP_DEPTH = 0.015
TIP_CLEARANCE = 0.004
#: A fit whose adequacy is at most this is not planned on (the combiner would give it no weight).
MIN_PROBABILITY = 0.001


def _frame(approach, closing, origin) -> np.ndarray:
    x = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(closing, float) - np.dot(closing, x) * x
    y /= np.linalg.norm(y)
    X = np.eye(4)
    X[:3, 0], X[:3, 1], X[:3, 2], X[:3, 3] = x, y, np.cross(x, y), origin
    return X


def analytic_grasps(fit: PrimitiveFit) -> tuple[np.ndarray, np.ndarray]:
    """Candidate grasps of a fitted shape in its frame P: poses (N, 4, 4) X_PG and widths (N,).

    Only directions across which the shape fits the opening (with :data:`OPENING_CLEARANCE`) are used;
    a shape wider than the gripper every way has none.
    """
    limit = pr2.MAX_OPENING - OPENING_CLEARANCE
    up = np.array([0.0, 0.0, 1.0])
    poses, widths = [], []
    if fit.kind in ("cylinder", "sphere"):
        r = float(fit.dimensions[0])
        h = fit.height
        if 2 * r <= limit:
            heights = [r] if fit.kind == "sphere" else [f * h for f in SIDE_HEIGHTS]
            for phi in np.arange(N_AZIMUTHS) * 2 * np.pi / N_AZIMUTHS:
                radial = np.array([np.cos(phi), np.sin(phi), 0.0])
                for z in heights:
                    poses.append(_frame(-radial, np.cross(up, radial), [0.0, 0.0, z]))
                    widths.append(2 * r)
            top = max(r if fit.kind == "sphere" else h - TOP_DEPTH, pr2.FINGER_X_G[1] + TIP_CLEARANCE)
            for psi in np.arange(N_TOP_ANGLES) * np.pi / N_TOP_ANGLES:
                poses.append(_frame(-up, [np.cos(psi), np.sin(psi), 0.0], [0.0, 0.0, top]))
                widths.append(2 * r)
    elif fit.kind == "box":
        a, b, h = (float(v) for v in fit.dimensions)
        axes = {0: np.array([1.0, 0.0, 0.0]), 1: np.array([0.0, 1.0, 0.0])}
        sizes = {0: a, 1: b}
        for close in (0, 1):
            if sizes[close] > limit:
                continue
            other = 1 - close
            reach = sizes[other] / 2
            for sign in (1.0, -1.0):
                approach = -sign * axes[other]
                # Pads 2 cm inside the near face, and at the middle when the palm clears the near face.
                for depth in sorted({max(reach - 0.02, 0.0), 0.0}):
                    for f in SIDE_HEIGHTS:
                        origin = sign * depth * axes[other] + [0.0, 0.0, f * h]
                        poses.append(_frame(approach, axes[close], origin))
                        widths.append(sizes[close])
            for offset in (-reach / 2, 0.0, reach / 2):
                origin = offset * axes[other] + [0.0, 0.0, max(h - TOP_DEPTH, pr2.FINGER_X_G[1] + TIP_CLEARANCE)]
                poses.append(_frame(-up, axes[close], origin))
                widths.append(sizes[close])
    if not poses:
        return np.zeros((0, 4, 4)), np.zeros(0)
    return np.stack(poses), np.asarray(widths, float)


def score_grasps(fit: PrimitiveFit, X_PG: np.ndarray, widths: np.ndarray, *, friction: float = 0.5,
                 calibration: GraspCalibration | None = None, seed: int = 0) -> np.ndarray:
    """Eq. 4 confidences (N,) of grasps on the fitted shape: the explicit metric on its mesh (table
    included) at the grasp and its six perturbations, each through the Fig. 5 curve, weighted."""
    from drake_grasp.planning.grasp_quality import GraspQualityEvaluator

    n = len(X_PG)
    if n == 0:
        return np.zeros(0)
    evaluator = GraspQualityEvaluator(fit.mesh(), friction=friction, seed=seed)
    poses, _ = perturb(X_PG, 0.01)
    q = evaluator.evaluate(poses.reshape(n * 7, 4, 4), np.repeat(widths, 7)).reshape(n, 7)
    return robust_probability(q, calibration or load_grasp_calibration())


class PrimitiveEvaluator:
    """Evaluator ``f(X_WG (N,4,4)) -> (N,)`` of a primitive for the combiner: regression over its scored
    proposals in its own frame (symmetric about z for a cylinder and a sphere)."""

    def __init__(self, fit: PrimitiveFit, X_PG: np.ndarray, confidence: np.ndarray):
        self.kind, self.X_WP = fit.kind, np.asarray(fit.X_WP, float)
        # Relative cost per grasp for the combiner's order, as a database model's: symmetric regression ~8.
        self.cost = 8.0 if fit.kind in ("cylinder", "sphere") else 1.0
        self._X_PW = np.linalg.inv(self.X_WP)
        axis = [0.0, 0.0, 1.0] if fit.kind in ("cylinder", "sphere") else None
        self._regressor = GraspRegressor(X_PG, confidence, symmetry_axis=axis) if len(X_PG) else None

    def __call__(self, X_WG) -> np.ndarray:
        X = np.asarray(X_WG, float).reshape(-1, 4, 4)
        if self._regressor is None or len(X) == 0:
            return np.zeros(len(X))
        return np.asarray(self._regressor(self._X_PW @ X), float)

    @property
    def max_confidence(self) -> float:
        return 0.0 if self._regressor is None else float(self._regressor.max_confidence)

    def __repr__(self) -> str:
        return f"PrimitiveEvaluator({self.kind!r})"


@dc.dataclass(frozen=True, eq=False)
class PrimitiveRepresentation:
    """One fitted primitive as a representation for the combiner (the interface of a detection's).

    ``model`` names it ("primitive:cylinder"); ``X_WO`` is the primitive frame; ``probability`` its
    P(adequate | residual); ``proposals`` its grasps with confidence > 0 (world frame, best first).
    """

    model: str
    X_WO: np.ndarray
    probability: float
    proposals: GraspSet
    evaluator: PrimitiveEvaluator
    fit: PrimitiveFit


def primitive_representation(fit: PrimitiveFit, probability: float, *, friction: float = 0.5,
                             calibration: GraspCalibration | None = None) -> PrimitiveRepresentation:
    """The representation of one fit: its analytic grasps scored on the shape (see the module notes)."""
    X_PG, widths = analytic_grasps(fit)
    confidence = score_grasps(fit, X_PG, widths, friction=friction, calibration=calibration)
    keep = np.flatnonzero(confidence > 0)
    keep = keep[np.argsort(-confidence[keep], kind="stable")]
    name = f"primitive:{fit.kind}"
    proposals = (GraspSet(X_PG[keep], widths[keep], confidence[keep], name).transform(fit.X_WP) if len(keep)
                 else GraspSet.empty())
    return PrimitiveRepresentation(name, np.asarray(fit.X_WP, float), float(np.clip(probability, 0.0, 1.0)),
                                   proposals, PrimitiveEvaluator(fit, X_PG, confidence), fit)


def primitive_representations(cluster: Cluster, table: TablePlane | None, *,
                              calibration: ScoreCalibration | None = None, seed: int = 0,
                              min_probability: float = MIN_PROBABILITY) -> list[PrimitiveRepresentation]:
    """The primitive representations of one cluster, most probably adequate first; fits at or below
    ``min_probability`` are left out (not planned on), and a cluster that cannot be fitted has none."""
    try:
        fits = fit_primitives(cluster, table, seed=seed)
    except PrimitiveError:
        return []
    p = primitive_adequacy([f.residual for f in fits], calibration)
    order = np.argsort(-p, kind="stable")
    return [primitive_representation(fits[i], float(p[i])) for i in order if p[i] > min_probability]
