"""Database-driven grasp planning (paper Sec. II-A, III, IV-B): one representation per detection.

For a detection (a database model at a fitted pose X_WO):

* **proposals** -- the model's precomputed grasps (:mod:`drake_grasp.planning.grasp_database`) moved to the world,
  ``X_WG = X_WO X_OG``, each with its stored confidence C(s|g, r) (source = the model name);
* **evaluation of any grasp** on the model, two ways:

  - :func:`evaluate_on_model` -- data-driven regression (Eq. 2-3, :class:`drake_grasp.core.GraspRegressor`)
    over the model's stored grasps, whose confidences already include the perturbations of Eq. 4 (so the
    regression is not wrapped in ``robust`` again); rotationally symmetric models use the regressor's
    symmetry handling; the regressor is built once per model and cached;
  - :func:`evaluate_explicit` -- the explicit metric (:mod:`drake_grasp.planning.grasp_quality`) on the model's mesh
    at X_WO, with perturbations (Eq. 4) and the calibration (:func:`drake_grasp.curves.load_grasp_calibration`):
    ``sum_p w_p P(q(g_p))``. Ground truth (Sec. V-A: the true model at the true pose) and the reference
    for the regression-versus-explicit comparison.

:func:`representations` turns a recognition result into the combiner's representations; the Drake system is
:class:`drake_grasp.planning.systems.DatabaseGraspPlanner`. The measurements (regression versus explicit,
the physics check) are in :mod:`drake_grasp.experiments.database_bench`.
"""

from __future__ import annotations

import dataclasses as dc
import functools
import os

import numpy as np

from drake_grasp.core import GraspRegressor, GraspSet, merge_near_duplicates
from drake_grasp.core._validation import as_poses
from drake_grasp.core.perturbation import PERTURBATION_WEIGHTS, perturb
from drake_grasp.curves import GraspCalibration, load_grasp_calibration
from drake_grasp.planning.grasp_database import load_model_grasps
from drake_grasp.planning.grasp_quality import GraspQualityEvaluator, QualityParams

# ---------------------------------------------------------------------------------------------------
# Per-model caches


@functools.lru_cache(maxsize=128)
def _model(name: str):
    from drake_grasp.objects.models import get_model

    return get_model(name)


_MODEL_GRASP_SETS: dict[str, tuple[object, GraspSet]] = {}


def model_grasps(name: str) -> GraspSet:
    """The model's stored grasps in its frame O (best first), source = the model name.

    The GraspSet (validated once) is cached while the database file is unchanged (the loader's own
    cache returns the same object until then)."""
    return _grasp_set_of(name, load_model_grasps(name))  # the loader is cached by file and modification time


def _grasp_set_of(name: str, grasps) -> GraspSet:
    """The cached GraspSet of one loaded :class:`~drake_grasp.planning.grasp_database.ModelGrasps`."""
    hit = _MODEL_GRASP_SETS.get(name)
    if hit is None or hit[0] is not grasps:
        hit = (grasps, grasps.grasp_set())
        _MODEL_GRASP_SETS[name] = hit
    return hit[1]


_REGRESSORS: dict[tuple, GraspRegressor] = {}


def model_regressor(name: str) -> GraspRegressor:
    """The regressor over a model's stored grasps (cached while the database file is unchanged).

    Its values at the model's own grasps (:meth:`~drake_grasp.core.GraspRegressor.known_values`, what a
    detection's own proposals get) are computed once per machine and kept under the cache directory,
    keyed by the regressor's fingerprint (:func:`_known_values_cached`)."""
    grasps = load_model_grasps(name)  # itself cached by file and modification time
    key = (name, id(grasps))
    if key not in _REGRESSORS:
        model = _model(name)
        axis = model.symmetry_axis if model.symmetric else None
        reg = GraspRegressor(grasps.X_OG, grasps.confidence, symmetry_axis=axis).build_index()
        _known_values_cached(name, reg)
        _REGRESSORS[key] = reg
    return _REGRESSORS[key]


def _known_values_cached(name: str, reg: GraspRegressor) -> None:
    """Load the regressor's known values from ``<cache>/regression/<name>-<fingerprint>.npy``, or compute
    and store them (a cache that cannot be read or written is ignored)."""
    from drake_grasp import paths

    if not len(reg):
        return
    try:
        path = paths.cache_dir() / "regression" / f"{name}-{reg.fingerprint()}.npy"
    except OSError:
        path = None
    if path is not None and path.is_file():
        try:
            reg.set_known_values(np.load(path, allow_pickle=False))
            return
        except (OSError, ValueError):
            pass
    values = reg.known_values()
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(values))
        os.replace(tmp, path)
    except OSError:
        pass


@functools.lru_cache(maxsize=32)
def quality_evaluator(name: str, params: QualityParams = QualityParams()) -> GraspQualityEvaluator:
    """The explicit quality metric of a model's mesh (cached)."""
    return GraspQualityEvaluator.from_model(_model(name), params=params)


def _inverse(X_WO: np.ndarray) -> np.ndarray:
    X = np.asarray(X_WO, float)
    out = np.eye(4)
    out[:3, :3] = X[:3, :3].T
    out[:3, 3] = -X[:3, :3].T @ X[:3, 3]
    return out


def _pose(X_WO) -> np.ndarray:
    return X_WO.GetAsMatrix4() if hasattr(X_WO, "GetAsMatrix4") else np.asarray(X_WO, float).reshape(4, 4)


def _poses(X_WG) -> np.ndarray:
    if hasattr(X_WG, "X") and hasattr(X_WG, "confidence"):
        return X_WG.X
    return np.asarray(X_WG, float).reshape(-1, 4, 4)


# ---------------------------------------------------------------------------------------------------
# Pure functions


def proposals(model: str, X_WO) -> GraspSet:
    """The model's stored grasps moved to the world by the pose X_WO (4, 4): world-frame GraspSet,
    stored confidences, source = the model name."""
    return model_grasps(model).transform(_pose(X_WO))


#: The collaborative planner's regression on a rotationally symmetric model may return, for a query
#: whose closed-form integral brackets pin its value to an interval at most twice this wide, the
#: interval's midpoint: within this of the computed value (GraspRegressor's ``tolerance``). With the
#: detections' weights summing to at most 1, a consensus moves by at most this much.
REGRESSION_TOLERANCE = 0.005


def evaluate_on_model(X_WG, model: str, X_WO, tolerance: float = 0.0) -> np.ndarray:
    """Regression confidence (Eq. 2-3) of world-frame grasps (N, 4, 4) on ``model`` at pose X_WO: (N,).
    ``tolerance``: see :class:`~drake_grasp.core.GraspRegressor` (symmetric models; 0 computes every value)."""
    X_OG = _inverse(_pose(X_WO)) @ _poses(X_WG)
    if len(X_OG) == 0:
        return np.zeros(0)
    return np.asarray(model_regressor(model)(X_OG, tolerance=tolerance), float)


def evaluate_explicit(X_WG, model: str, X_WO, widths=None, *, calibration: GraspCalibration | None = None,
                      robust: bool = True, return_quality: bool = False):
    """Explicit confidence of world-frame grasps on ``model`` at X_WO: ``sum_p w_p P(q(g_p))`` (Eq. 4).

    Parameters
    ----------
    X_WG : (N, 4, 4) or GraspSet (then its widths are used unless ``widths`` is given).
    widths : (N,) openings; None uses the maximum opening.
    robust : include the perturbations (Eq. 4); False gives P(q(g)).
    return_quality : also return the (N, 7) (or (N, 1)) raw qualities.
    """
    if widths is None and hasattr(X_WG, "width"):
        widths = X_WG.width
    X_OG = _inverse(_pose(X_WO)) @ _poses(X_WG)
    n = len(X_OG)
    cal = calibration or load_grasp_calibration()
    ev = quality_evaluator(model)
    if robust:
        poses, w = perturb(X_OG) if n else (np.zeros((0, 7, 4, 4)), PERTURBATION_WEIGHTS)
        wid = None if widths is None else np.repeat(np.broadcast_to(np.asarray(widths, float), (n,)), 7)
        q = ev.evaluate(poses.reshape(-1, 4, 4), wid).reshape(n, 7)
        c = cal.probability(q) @ w
    else:
        q = ev.evaluate(X_OG, widths).reshape(n, 1)
        c = cal.probability(q[:, 0])
    return (c, q) if return_quality else c


class ModelEvaluator:
    """Evaluator ``f(X_WG (N,4,4)) -> (N,)`` of one detection for the combiner: regression (default) or
    explicit evaluation of ``model`` at ``X_WO``. ``tolerance`` (regression on a symmetric model): each
    value within this of the computed one (:data:`REGRESSION_TOLERANCE` by default, 0: exact).

    X_WO is validated once, here. The regressor (:func:`model_regressor`) is looked up once, on first
    use, and kept for the evaluator's life (one plan), with X_OW: the per-call lookup checked the database file's
    modification time, which cost more than many of the calls themselves. ``accepts_checked``: the
    combiner (:func:`drake_grasp.core.combine`) passes ``checked=True`` for its pooled poses, which
    its GraspSets validated once, and the regression then skips its own check of them.
    """

    #: The combiner may call ``f(X, checked=True)`` and ``upper_bound(X, tight, checked=True)`` on
    #: poses it validated (see :func:`drake_grasp.core.combine`).
    accepts_checked = True

    def __init__(self, model: str, X_WO, explicit: bool = False, tolerance: float = REGRESSION_TOLERANCE):
        self.model, self.X_WO, self.explicit = model, as_poses(_pose(X_WO), "X_WO")[0], bool(explicit)
        self.tolerance = float(tolerance)
        self._reg: GraspRegressor | None = None
        self._X_OW = _inverse(self.X_WO)

    @property
    def regressor(self) -> GraspRegressor:
        """The model's regressor, looked up once (:func:`model_regressor`)."""
        if self._reg is None:
            self._reg = model_regressor(self.model)
        return self._reg

    def __call__(self, X_WG, checked: bool = False) -> np.ndarray:
        """Confidences (N,) at world-frame grasps; ``checked``: X_WG already validated (the combiner's
        pool), so X_OW @ X_WG (the same product as :func:`evaluate_on_model`'s) is rigid unchecked."""
        if self.explicit:
            return evaluate_explicit(X_WG, self.model, self.X_WO)
        X_OG = self._X_OW @ _poses(X_WG)
        if len(X_OG) == 0:
            return np.zeros(0)
        return np.asarray(self.regressor(X_OG, tolerance=self.tolerance, checked=checked), float)

    @property
    def max_confidence(self) -> float:
        """The largest value this evaluator can return (for the combiner's bounds): the regressor's
        :attr:`~drake_grasp.core.GraspRegressor.max_confidence`, or the explicit calibration's ceiling."""
        if self.explicit:
            return float(max(load_grasp_calibration().a, 0.0))
        return self.regressor.max_confidence

    @property
    def cost(self) -> float:
        """Relative cost per grasp, for the combiner's order: the explicit metric ~100 (ms per grasp
        and more), regression on a symmetric model ~8 (its pair integrals), otherwise 1."""
        if self.explicit:
            return 100.0
        return 8.0 if self.regressor.symmetric else 1.0

    @property
    def tight_bound(self) -> bool:
        """Whether ``upper_bound(X, tight=True)`` is tighter (and costlier): regression on a rotationally
        symmetric model (the second term of Eq. 3 in closed form)."""
        return not self.explicit and self.regressor.symmetric

    def upper_bound(self, X_WG, tight: bool = False, checked: bool = False) -> np.ndarray:
        """(N,) upper bounds of this evaluator at world-frame grasps, for the combiner: with regression
        the regressor's :meth:`~drake_grasp.core.GraspRegressor.upper_bound` (exact at the model's own
        grasps, cached; with ``tight`` on a symmetric model also the closed-form second term of Eq. 3),
        with the explicit metric its ceiling. ``checked``: X_WG already validated (the combiner's pool)."""
        X = _poses(X_WG)
        if self.explicit or len(X) == 0:
            return np.full(len(X), self.max_confidence)
        return self.regressor.upper_bound(self._X_OW @ X, tight=tight, checked=checked)

    def __repr__(self) -> str:
        return f"ModelEvaluator({self.model!r}, {'explicit' if self.explicit else 'regression'})"


def _detections(value) -> list:
    """Detections from a RecognitionResult, a sequence of Detection, or a single Detection."""
    if value is None:
        return []
    if hasattr(value, "detections"):
        return list(value.detections)
    if hasattr(value, "X_WO") and hasattr(value, "model"):
        return [value]
    return list(value)


@dc.dataclass(frozen=True, eq=False)
class DetectionRepresentation:
    """One detection as a representation for the combiner: its proposals, evaluator and probability.

    ``quality`` is the nominal quality metric of each proposal (the database's ``quality`` column: the
    grasp itself, no perturbations), aligned with ``proposals``; the naive planner reads it
    (:meth:`nominal_probability`, :meth:`naive_grasps`). ``proposals.confidence`` are the stored Eq. 4
    (robust) confidences the combiner and the database planner use.
    """

    model: str
    X_WO: np.ndarray
    probability: float
    proposals: GraspSet | None
    evaluator: ModelEvaluator
    quality: np.ndarray | None = None
    #: The model's grasp set in its own frame: with ``proposals=None`` they are this moved to X_WO on
    #: first use (a representation the combiner does not pool never pays for the move).
    model_frame: GraspSet | None = None

    def __post_init__(self):
        if self.proposals is None and self.model_frame is None:
            raise ValueError("a DetectionRepresentation needs its proposals or its model-frame grasps")

    def __getattribute__(self, name):
        # ``proposals`` stays a plain field (constructor, dc.replace, repr) but is filled on first read.
        if name == "proposals":
            props = object.__getattribute__(self, "proposals")
            if props is None:
                props = object.__getattribute__(self, "model_frame").transform(object.__getattribute__(self, "X_WO"))
                object.__setattr__(self, "proposals", props)
            return props
        return object.__getattribute__(self, name)

    def nominal_probability(self, calibration: GraspCalibration | None = None) -> np.ndarray:
        """(N,) P(success) of each proposal from its own quality: the Fig. 5 curve (the committed one by
        default) at the nominal quality, no perturbations."""
        if self.quality is None:
            raise ValueError(f"the representation of {self.model} carries no nominal qualities")
        return (calibration or load_grasp_calibration()).probability(self.quality)

    def naive_grasps(self, threshold: float = 0.9, calibration: GraspCalibration | None = None) -> GraspSet:
        """The paper's naive planner on this detection: the proposals whose :meth:`nominal_probability`
        exceeds ``threshold`` (strictly), with that probability as their confidence, by decreasing
        probability (ties in the database's order), not merged."""
        p = self.nominal_probability(calibration)
        keep = np.flatnonzero(p > float(threshold))
        order = keep[np.argsort(-p[keep], kind="stable")]
        return self.proposals[order].with_confidence(p[order])


def representations(detections, *, explicit: bool = False, top: int | None = None) -> list[DetectionRepresentation]:
    """The database representation of each detection (best first, at most ``top``); models without a
    database entry are skipped. Each carries its proposals' nominal qualities (for the naive planner)."""
    out = []
    for det in _detections(detections)[:top]:
        try:
            loaded = load_model_grasps(det.model)  # one read: the grasps and their qualities agree
        except FileNotFoundError:
            continue
        own, quality = _grasp_set_of(det.model, loaded), loaded.quality
        # Proposals are moved to the world on first use (proposals(): the same transform).
        out.append(DetectionRepresentation(det.model, _pose(det.X_WO), float(det.probability), None,
                                           ModelEvaluator(det.model, det.X_WO, explicit), quality, own))
    return out


def plan_database(detections, *, top_detections: int = 1, max_grasps: int | None = 100,
                  min_confidence: float = 0.0, merge_distance: float = 0.01,
                  merge_angle: float = np.deg2rad(15)) -> GraspSet:
    """The database planner on its own: the best detection's grasps (or the pooled grasps of the best
    ``top_detections``) in the world, ranked by their confidence, near-duplicates merged (the combiner's
    1 cm / 15 degrees), at most ``max_grasps``.

    With the top detection only this is the paper's naive planner without its 0.9 threshold.
    """
    reps = representations(detections, top=top_detections)
    if not reps:
        return GraspSet.empty()
    pooled = GraspSet.concatenate([r.proposals for r in reps])
    pooled = pooled[pooled.confidence > min_confidence] if min_confidence > 0 else pooled
    keep = merge_near_duplicates(pooled, merge_distance, merge_angle, max_grasps=max_grasps)
    return pooled[keep]
