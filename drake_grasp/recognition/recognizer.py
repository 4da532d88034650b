"""Object recognition by fitting every database model to a point cluster (paper Sec. IV-A).

For each model of the database, the recognizer fits the model's pose on the table plane to the
cluster: x and y start from the cluster centroid; yaw is fitted as well for models that are not
rotationally symmetric, from several starting angles; z follows from the table (the model frame's
origin sits on the plane). The fit is Levenberg-Marquardt on the truncated distances from the points
to the model surface, looked up with their gradient in the model's precomputed distance field
(:mod:`drake_grasp.recognition.distance_field`). The raw score is the mean truncated distance from the cluster
points to the fitted model surface (m); a calibration curve (Fig. 3,
:mod:`drake_grasp.calibration.recognition`) turns it into the probability that the detection names
the right model.

Speed (~45-60 ms CPU per cluster against all 87 models, median, on one shared core) comes from doing every model and
every starting angle in one vectorised lookup, coarse to fine: a nearest-cell search of the starting
position on 32 points for every hypothesis, 12 iterations on 100 points for the 30 most promising
models, up to 100 iterations on 300 points for the best 12, and the score on every point
(:func:`fit_models` describes the stages). The partial view matters: the centroid of the visible
surface lies between the object's centre and the camera, and a thin-walled container seen from one
side fits almost as well one wall thickness closer to the camera, so the search runs along the
viewing direction and open containers get a second start one wall further away.

:func:`recognize_cluster` is the pure algorithm, :func:`recognize_scene` runs it on every cluster of a
segmentation; :class:`ObjectRecognizer` is the Drake system; :func:`draw_detections` shows the detections
in Meshcat. The report behind ``drake-grasp recognize`` is :func:`drake_grasp.cli.recognize.recognize_report`.
"""

from __future__ import annotations

import dataclasses as dc
import math
import time
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from drake_grasp import paths
from drake_grasp.curves import RecognitionCalibration, load_recognition_calibration
from drake_grasp.recognition._fit_kernel import distances, normal_equations
from drake_grasp.recognition.distance_field import _QMAX, DistanceFieldParams, FieldBank, load_bank
from drake_grasp.perception.segmentation import Cluster, SegmentationResult, TablePlane

# ---------------------------------------------------------------------------------------------------
# Errors


class RecognitionError(ValueError):
    """Recognition cannot run on this input (the message says why)."""


class InvalidPointsError(RecognitionError):
    """The cluster points are not an (N, 3) array of finite numbers."""


class ClusterTooSmallError(RecognitionError):
    """The cluster has fewer points than the recognizer's minimum."""


class EmptyDatabaseError(RecognitionError):
    """No model is left to match against (every model excluded, or an empty database)."""


class NoClusterError(RecognitionError):
    """Segmentation found no object cluster to recognise (the message carries its reason)."""


# ---------------------------------------------------------------------------------------------------
# Parameters and results


@dc.dataclass(frozen=True)
class RecognizerParams:
    """Parameters of :func:`recognize_cluster`.

    Attributes
    ----------
    field : distance-field parameters (2 mm cells, 5 cm truncation, 3 mm surface samples).
    viewpoint : world position of the camera that saw the cluster (m); the default is the PR2 head
        camera of the default scenario. Only the direction from it to the cluster matters (stage 0).
    yaw_starts : starting angles for models that are not rotationally symmetric, spread evenly from
        the yaw of the cluster's principal axis.
    search_points : cluster points used by the stage-0 shift search.
    search_range : shifts searched, away from the viewpoint, as fractions of the model's radius.
    search_step : largest spacing of the searched shifts (m).
    search_models, search_margin, search_yaws : hypotheses entering stage 1: the best models, any model
        within the margin (m) of the best, and per non-symmetric model its best starting angles.
    max_iterations : iterations per hypothesis, stages 1 and 2 together (the original's 100).
    coarse_iterations : iterations of stage 1.
    coarse_points, fine_points : cluster points used in stages 1 and 2 (a fixed random subset).
    refine_models, refine_margin, yaw_keep : hypotheses entering stage 2 (as for stage 1); at least
        the requested number of detections.
    score_points : the raw score averages over every cluster point, or over this many (a fixed random
        subset) for larger clusters; the mean of 4000 points is within ~0.02 mm of the mean of all.
    max_step : largest translation per iteration (m); keeps a step inside the field's basin.
    max_yaw_step : largest yaw change per iteration (rad).
    tolerance : an iteration moving less than this (m, or rad times 5 cm) ends that hypothesis.
    min_cluster_points : smaller clusters are rejected (the segmenter's own minimum).
    seed : seed of the point subsets.
    """

    field: DistanceFieldParams = DistanceFieldParams()
    viewpoint: tuple[float, float, float] = (0.07, 0.0, 1.54)
    yaw_starts: int = 8
    search_points: int = 32
    search_range: tuple[float, float] = (-0.25, 0.7)
    search_step: float = 0.002
    search_models: int = 30
    search_margin: float = 0.003
    search_yaws: int = 5
    max_iterations: int = 100
    coarse_iterations: int = 12
    coarse_points: int = 100
    fine_points: int = 300
    refine_models: int = 12
    refine_margin: float = 0.001
    yaw_keep: int = 2
    score_points: int = 4000
    max_step: float = 0.02
    max_yaw_step: float = 0.5
    tolerance: float = 2e-5
    min_cluster_points: int = 300
    seed: int = 0


@dc.dataclass(frozen=True, eq=False)
class Detection:
    """One recognition hypothesis: a database model at its fitted pose.

    Attributes
    ----------
    model : model name.
    object_class : the model's class (e.g. "mug").
    X_WO : (4, 4) fitted pose of the model frame O in the world.
    x, y, yaw : the same pose as table-plane coordinates (m, m, rad); ``yaw`` is 0 for a rotationally
        symmetric model (any yaw fits it equally).
    score : raw score, the mean truncated distance from the cluster points to the model surface (m).
    probability : calibrated probability that this detection names the right model, in [0, 1].
    iterations : fitting iterations used by the winning hypothesis.
    """

    model: str
    object_class: str
    X_WO: np.ndarray
    x: float
    y: float
    yaw: float
    score: float
    probability: float
    iterations: int = 0

    def to_dict(self) -> dict:
        """JSON-ready summary: model, class, pose {x, y, z, yaw}, score (m), probability."""
        return {
            "model": self.model,
            "object_class": self.object_class,
            "pose": {"x": round(self.x, 6), "y": round(self.y, 6), "z": round(float(self.X_WO[2, 3]), 6),
                     "yaw": round(self.yaw, 6)},
            "score": round(self.score, 7),
            "probability": round(self.probability, 6),
        }


@dc.dataclass(frozen=True, eq=False)
class RecognitionResult:
    """Output of :class:`ObjectRecognizer`: the detections of one cluster, best first.

    No detections means nothing was recognised; ``reason`` says why.
    """

    detections: tuple[Detection, ...]
    cluster_index: int = -1
    reason: str = ""

    @property
    def ok(self) -> bool:
        return len(self.detections) > 0


@dc.dataclass(frozen=True, eq=False)
class SceneDetections:
    """The recognition of every object of a scene: ``results[i]`` belongs to cluster i.

    ``reason`` says why there are no results (nothing segmented).
    """

    results: tuple[RecognitionResult, ...]
    reason: str = ""

    def __len__(self) -> int:
        return len(self.results)

    def __getitem__(self, i: int) -> RecognitionResult:
        return self.results[i]


# ---------------------------------------------------------------------------------------------------
# The recognition database: fields plus the facts the fitter needs


@dc.dataclass(frozen=True, eq=False)
class RecognitionDatabase:
    """Distance fields of the models to recognise, with their symmetry and class.

    Attributes
    ----------
    bank : packed distance fields, one per model, in ``names`` order.
    names : (F,) model names (sorted).
    symmetric : (F,) True for rotationally symmetric models (yaw is not fitted).
    object_class : (F,) class names.
    radius : (F,) half the larger horizontal dimension of each model (m): the scale of the stage-0
        shift search.
    wall : (F,) wall thickness of open containers (m; 0 for closed models or when unknown).
    models : name -> ObjectModel (for meshes, e.g. when drawing detections).
    """

    bank: FieldBank
    names: tuple[str, ...]
    symmetric: np.ndarray
    object_class: tuple[str, ...]
    radius: np.ndarray
    wall: np.ndarray
    models: Mapping[str, object]

    def __len__(self) -> int:
        return len(self.names)

    def active_mask(self, exclude: Iterable[str] = ()) -> np.ndarray:
        """(F,) boolean mask of the models left after ``exclude``.

        Raises
        ------
        UnknownModelError
            If ``exclude`` names a model that is not in this database.
        EmptyDatabaseError
            If nothing is left.
        """
        return _active_mask(self.names, exclude)


def _active_mask(names: Sequence[str], exclude: Iterable[str] = ()) -> np.ndarray:
    """:meth:`RecognitionDatabase.active_mask` over the model ``names``."""
    from drake_grasp.objects.models import UnknownModelError

    if isinstance(exclude, str):
        exclude = [exclude]
    mask = np.ones(len(names), bool)
    index = {n: i for i, n in enumerate(names)}
    for name in exclude:
        if name not in index:
            raise UnknownModelError(name, tuple(names))
        mask[index[name]] = False
    if not mask.any():
        raise EmptyDatabaseError(
            f"no model left to recognise: all {len(names)} models of the database are excluded"
            if len(names) else "the recognition database is empty"
        )
    return mask


def load_recognition_database(
    models: Mapping[str, object] | None = None, params: DistanceFieldParams = DistanceFieldParams(), *,
    cache: Path | None = None, progress: bool = False,
) -> RecognitionDatabase:
    """Load the distance fields (building any that are missing) of ``models``.

    Parameters
    ----------
    models : name -> ObjectModel; default: the whole database (``object_models.load_database()``).
    params : distance-field parameters.
    cache : distance-field cache folder override.
    progress : show progress (worth it when fields must be built, ~1-3 s per model).
    """
    if models is None:
        from drake_grasp.objects.models import load_database

        models = load_database()
    if not models:
        raise EmptyDatabaseError("the recognition database is empty: no object models were given")
    bank, _ = load_bank(models, params, cache=cache, progress=progress)
    names = bank.names
    return RecognitionDatabase(
        bank, names, np.array([bool(models[n].symmetric) for n in names]),
        tuple(str(models[n].object_class) for n in names),
        np.array([0.5 * max(models[n].dimensions[0], models[n].dimensions[1]) for n in names]),
        np.array([_wall_thickness(models[n]) for n in names]), dict(models),
    )


def _wall_thickness(model) -> float:
    """Wall thickness of an open container from its meta.json (0 if closed or not recorded)."""
    if not getattr(model, "open_top", False):
        return 0.0
    try:
        wall = model.meta().get("wall_thickness")
    except (AttributeError, OSError, ValueError):
        return 0.0
    return float(wall) if isinstance(wall, (int, float)) and 0 < wall < 0.05 else 0.0


#: Default databases loaded in this process, by :func:`_default_key` (the oldest dropped beyond four).
_DEFAULTS: dict[tuple, "RecognitionDatabase"] = {}
_MAX_DEFAULTS = 4


def _default_key(params: DistanceFieldParams) -> tuple:
    """What the default database depends on now: the database folder and its manifest's time, the
    parameters, the user models' stamp and the field cache folder."""
    from drake_grasp.objects.user_models import user_database_stamp
    from drake_grasp.recognition.distance_field import field_cache_dir

    root = paths.objects_dir().resolve()
    try:
        stamp = (root / "manifest.json").stat().st_mtime_ns
    except FileNotFoundError:
        stamp = -1
    return str(root), stamp, params, user_database_stamp(), str(field_cache_dir())


def default_database(params: DistanceFieldParams = DistanceFieldParams()) -> RecognitionDatabase:
    """The fields of the whole model database and of the user's models, loaded once per process
    (reloaded if the manifest, the user models or the field cache folder change)."""
    from drake_grasp.objects.models import load_database

    key = _default_key(params)
    db = _DEFAULTS.get(key)
    if db is None:
        # Issue 16: the built-in models and the user's own (whose fields are built on demand like the others).
        db = load_recognition_database(load_database(Path(key[0]), include_user=True), params, progress=True)
        if len(_DEFAULTS) >= _MAX_DEFAULTS:
            _DEFAULTS.pop(next(iter(_DEFAULTS)))
        _DEFAULTS[key] = db
    return db


# ---------------------------------------------------------------------------------------------------
# Geometry helpers


def table_frame(table: TablePlane | float) -> np.ndarray:
    """X_WT (4, 4): a frame on the table plane, z along its normal, x along world x projected.

    Parameters
    ----------
    table : the segmented table plane, or the height (m) of a level table.

    The origin is the plane's point straight above (or below) the world origin, so for a level table
    T is W shifted up to the table top and table-frame x, y are world x, y.
    """
    if isinstance(table, TablePlane):
        n = np.asarray(table.normal, float)
        n = n / np.linalg.norm(n)
        if n[2] <= 0.5:
            raise RecognitionError(f"table normal {n.round(3).tolist()} is not pointing up")
        offset = float(table.offset)
    else:
        height = float(table)
        if not math.isfinite(height):
            raise RecognitionError(f"table height {height} is not finite")
        n, offset = np.array([0.0, 0.0, 1.0]), -height
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, np.cross(n, x), n])
    X[:3, 3] = [0.0, 0.0, -offset / n[2]]
    return X


def _pose_in_world(X_WT: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    X_TO = np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return X_WT @ X_TO


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def _validate_points(points) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidPointsError(f"cluster points are not numeric: {exc}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidPointsError(f"cluster points must have shape (N, 3), got {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=1)
    if bad.any():
        raise InvalidPointsError(
            f"{int(bad.sum())} of {len(p)} cluster points are NaN or infinite; drop invalid pixels first "
            "(segment_cloud does)"
        )
    return p


# ---------------------------------------------------------------------------------------------------
# The fitter


def _model_points(q: np.ndarray, theta: np.ndarray):
    """Points q (M, 3) in T seen from each hypothesis' model frame: p_O = Rz(-yaw) (q - t).

    Returns (H, M) float32 arrays x, y, z and the (H, 1) cos, sin of the yaws (float32 halves the
    memory traffic; 0.1 um resolution is plenty against 2 mm cells).
    """
    f = np.float32
    c = np.cos(theta[:, 2]).astype(f)[:, None]
    s = np.sin(theta[:, 2]).astype(f)[:, None]
    q = q.astype(f, copy=False)
    dx = q[:, 0] - theta[:, 0:1].astype(f)
    dy = q[:, 1] - theta[:, 1:2].astype(f)
    px = c * dx + s * dy
    py = c * dy - s * dx
    pz = np.broadcast_to(q[:, 2], px.shape)
    return px, py, pz, c, s


def _evaluate(bank: FieldBank, fid: np.ndarray, q: np.ndarray, theta: np.ndarray, jacobian: bool):
    """Residuals (and Jacobians) of hypotheses as (hypotheses x points) arrays: the plain numpy form of
    what the fitter computes in compiled passes (:func:`_normal_equations`, :func:`_mean_distance`), kept
    as their reference.

    Parameters
    ----------
    fid : (H,) field index of each hypothesis.
    q : (M, 3) points in the table frame T.
    theta : (H, 3) poses (x, y, yaw) of the model frame O in T.

    Returns
    -------
    d : (H, M) truncated distances; J : (H, M, 3) their derivatives by (x, y, yaw), if asked.
    """
    px, py, pz, c, s = _model_points(q, theta)
    d, g = bank.lookup_xyz(fid, px, py, pz, gradient=jacobian)
    if not jacobian:
        return d, None
    gx, gy = g[..., 0], g[..., 1]
    J = np.empty(d.shape + (3,))
    J[..., 0] = gy * s - gx * c  # d p_O / dx = -Rz(-yaw) e_x
    J[..., 1] = -(gx * s + gy * c)  # d p_O / dy = -Rz(-yaw) e_y
    J[..., 2] = gx * py - gy * px  # d p_O / dyaw = (p_Oy, -p_Ox, 0)
    return d, J


def _normal_equations(bank: FieldBank, fid: np.ndarray, q: np.ndarray, theta: np.ndarray, free: np.ndarray):
    """Per hypothesis: cost sum d^2 (H,), J^T J (H, 3, 3) and J^T d (H, 3) of the truncated distances d
    of the points q (M, 3) by (x, y, yaw), the yaw's column times ``free`` (H,) (0: fixed).

    The float32 distances and derivatives of the trilinear lookup at the points :func:`_model_points`
    gives, in one compiled pass (:mod:`._fit_kernel`)."""
    f = np.float32
    cost, A, b = normal_equations(
        bank.data, bank.offsets, bank.shapes, np.ascontiguousarray(bank.origins, f), f(1.0 / bank.cell_size),
        f(bank.truncation / _QMAX), f(bank.truncation / _QMAX / bank.cell_size), f(bank.truncation),
        *_kernel_points(fid, q, theta), np.ascontiguousarray(free, f))
    return cost, A, b


def _kernel_points(fid: np.ndarray, q: np.ndarray, theta: np.ndarray):
    """The compiled passes' hypothesis and point arguments: fid, the points' float32 x, y, z, and each
    hypothesis' float32 x, y, cos and sin of the yaw (the values :func:`_model_points` uses)."""
    f = np.float32
    q = np.asarray(q, f)
    return (np.ascontiguousarray(fid, np.int64), np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]),
            np.ascontiguousarray(q[:, 2]), np.ascontiguousarray(theta[:, 0], f), np.ascontiguousarray(theta[:, 1], f),
            np.cos(theta[:, 2]).astype(f), np.sin(theta[:, 2]).astype(f))


def _mean_distance(bank: FieldBank, fid: np.ndarray, q: np.ndarray, theta: np.ndarray, nearest: bool = False):
    """(H,) mean truncated distance of the points q (M, 3) under each hypothesis: the mean over the row of
    :func:`_evaluate`'s distances (trilinear), or of :meth:`FieldBank.nearest_xyz` at the points of
    :func:`_model_points` (``nearest``), in one compiled pass (:mod:`._fit_kernel`)."""
    d = distances(bank.data, bank.offsets, bank.shapes, np.ascontiguousarray(bank.origins, np.float32),
                  np.float32(1.0 / bank.cell_size), bank.truncation / _QMAX, float(bank.truncation),
                  *_kernel_points(fid, q, theta), bool(nearest))
    return d.mean(axis=1)


def _levenberg_marquardt(
    bank: FieldBank, fid: np.ndarray, symmetric: np.ndarray, q: np.ndarray, theta: np.ndarray,
    iterations: int, params: RecognizerParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimise the sum of squared truncated distances of ``q`` over each hypothesis' pose.

    Every hypothesis runs at most ``iterations`` steps; converged ones leave the active set (and its
    arrays, which are compacted) so the vectorised work shrinks as the fit settles. Points beyond the
    truncation have zero gradient and so drop out of the normal equations: the fit is robust to stray
    points by construction.

    Returns
    -------
    theta : (H, 3) fitted poses; iters : (H,) iterations used.
    """
    theta = theta.copy()
    H = len(theta)
    iters = np.zeros(H, int)
    if H == 0 or iterations <= 0:
        return theta, iters
    idx = np.arange(H)  # hypotheses still active, and their state below
    th, f_id = theta.copy(), fid.copy()
    free = np.where(symmetric, 0.0, 1.0).astype(np.float32)  # yaw fixed if symmetric
    cost, A, b = _normal_equations(bank, f_id, q, th, free)
    lam = np.full(H, 1e-3)
    for _ in range(iterations):
        if idx.size == 0:
            break
        # Marquardt scaling (x, y in metres, yaw in radians) plus a floor so a hypothesis whose points
        # are all beyond the truncation (zero gradient) gets a zero step instead of a singular system.
        diag = np.einsum("hii->hi", A)
        M = A + (lam[:, None] * diag + 1e-12)[:, :, None] * np.eye(3)
        step = -np.linalg.solve(M, b[..., None])[..., 0]
        step[:, 2] *= free
        shift = np.hypot(step[:, 0], step[:, 1])
        step[:, :2] *= np.minimum(1.0, params.max_step / np.maximum(shift, 1e-12))[:, None]
        step[:, 2] = np.clip(step[:, 2], -params.max_yaw_step, params.max_yaw_step)
        trial = th + step
        cost_new, A_new, b_new = _normal_equations(bank, f_id, q, trial, free)
        better = cost_new < cost
        iters[idx] += 1
        # Most steps are accepted: keep the new sums and copy back only the rejected rows.
        worse = ~better
        if worse.any():
            trial[worse], cost_new[worse], A_new[worse], b_new[worse] = th[worse], cost[worse], A[worse], b[worse]
        th, cost, A, b = trial, cost_new, A_new, b_new
        lam = np.where(better, np.maximum(lam * 0.3, 1e-7), lam * 10.0)
        moved = np.hypot(step[:, 0], step[:, 1]) + 0.05 * np.abs(step[:, 2])
        # Done: an accepted step that barely moved while lightly damped (a heavily damped step is
        # short because of the damping, not because the fit has converged), or no descent at all.
        done = (better & (moved < params.tolerance) & (lam < 1.0)) | (lam > 1e4)
        if done.any():
            theta[idx[done]] = th[done]
            keep = ~done
            idx, th, f_id, free, cost, lam = idx[keep], th[keep], f_id[keep], free[keep], cost[keep], lam[keep]
            A, b = A[keep], b[keep]
    theta[idx] = th
    theta[:, 2] = np.where(symmetric, 0.0, _wrap(theta[:, 2]))
    return theta, iters


def _principal_yaw(q_xy: np.ndarray) -> float:
    """Yaw of the major principal axis of the points' footprint (a starting angle, nothing more)."""
    centred = q_xy - q_xy.mean(axis=0)
    w, v = np.linalg.eigh(centred.T @ centred)
    major = v[:, np.argmax(w)]
    return float(math.atan2(major[1], major[0]))


def _best_per_model(fid: np.ndarray, score: np.ndarray, n_models: int) -> np.ndarray:
    """(F,) best score per field index (inf for fields without hypotheses)."""
    best = np.full(n_models, np.inf)
    np.minimum.at(best, fid, score)
    return best


def _select(fid: np.ndarray, score: np.ndarray, symmetric: np.ndarray, n_models: int, n_keep: int,
            margin: float, per_symmetric: int, per_other: int, group: np.ndarray | None = None) -> np.ndarray:
    """Indices (sorted) of the hypotheses that survive a pruning stage.

    The ``n_keep`` best models (by their best hypothesis), plus any model within ``margin`` of the
    best score, survive; of each surviving model, its best ``per_symmetric`` (rotationally symmetric
    model) or ``per_other`` groups of hypotheses do, every hypothesis of a surviving group included.
    ``group`` (H,) labels the groups (default: every hypothesis its own group).
    """
    best = _best_per_model(fid, score, n_models)
    present = np.flatnonzero(np.isfinite(best))
    ranked = present[np.argsort(best[present], kind="stable")]
    survivors = np.zeros(n_models, bool)
    survivors[ranked[:n_keep]] = True
    survivors[present[best[present] <= best[ranked[0]] + margin]] = True
    group = np.arange(len(fid)) if group is None else np.asarray(group)
    group_best: dict[int, float] = {}
    for g, v in zip(group.tolist(), score.tolist()):
        group_best[g] = min(v, group_best.get(g, math.inf))
    # Groups by model, best first; each model takes its quota of groups.
    group_model = {g: int(m) for g, m in zip(group.tolist(), fid.tolist())}
    group_sym = {g: bool(sy) for g, sy in zip(group.tolist(), symmetric.tolist())}
    taken = np.zeros(n_models, int)
    chosen_groups = set()
    for g in sorted(group_best, key=lambda g: (group_model[g], group_best[g], g)):
        m = group_model[g]
        if survivors[m] and taken[m] < (per_symmetric if group_sym[g] else per_other):
            taken[m] += 1
            chosen_groups.add(g)
    return np.flatnonzero(np.isin(group, list(chosen_groups)))


def fit_models(
    points: np.ndarray, table: TablePlane | float, database: RecognitionDatabase, *,
    exclude: Iterable[str] = (), params: RecognizerParams = RecognizerParams(), keep: int = 10,
) -> dict:
    """Fit every (non-excluded) model to a cluster; the numerical core of :func:`recognize_cluster`.

    Stages (all vectorised over every hypothesis of every model):

    0. search: each hypothesis (one per symmetric model, ``yaw_starts`` per other model) is placed at
       the cluster centroid shifted away from the viewpoint by a range of fractions of the model's
       radius (a partial view's centroid lies between the object's centre and the camera), scored
       with nearest-cell lookups; the best shift is the start. Starting on the camera side of a
       thin-walled model lets the fit match the visible outer wall to the inner wall of the model's
       near side, a deep local minimum: open containers also start one wall thickness further away.
    1. coarse: the ``search_models`` best models' ``search_yaws`` best starts run
       ``coarse_iterations`` Levenberg-Marquardt iterations on ``coarse_points`` points.
    2. fine: the ``refine_models`` best models' ``yaw_keep`` best hypotheses continue on
       ``fine_points`` points, up to ``max_iterations`` in total.
    3. score: the mean truncated distance over every cluster point (``score_points`` at most); the
       best hypothesis per model.

    Parameters
    ----------
    points : (N, 3) cluster points, world frame, finite, N >= ``params.min_cluster_points``.
    table : the table plane (or a level table's height).
    database : the models and their distance fields.
    exclude : model names left out for this query.
    params : fitter parameters.
    keep : number of best models returned (at least this many are refined).

    Returns
    -------
    dict with ``names`` (K,) best first, ``field_index`` (K,), ``theta`` (K, 3) poses (x, y, yaw) in
    T, ``score`` (K,) mean truncated distances over all points (m), ``iterations`` (K,), ``X_WT``
    (4, 4), ``search_score`` (F,) the best stage-0 score of every model (inf if excluded),
    ``hypotheses`` (counts entering stages 0, 1, 2) and ``stage_s`` (wall time of stages 0-3, s).
    """
    clock = [time.perf_counter()]
    p_W = _validate_points(points)
    if len(p_W) < params.min_cluster_points:
        raise ClusterTooSmallError(
            f"cluster has {len(p_W)} points; the recognizer needs at least {params.min_cluster_points}"
        )
    mask = database.active_mask(exclude)
    X_WT = table_frame(table)
    q_all = (p_W - X_WT[:3, 3]) @ X_WT[:3, :3]  # points in T
    rng = np.random.default_rng(params.seed)
    order = rng.permutation(len(q_all))
    q_search = q_all[order[:params.search_points]]
    q_coarse = q_all[order[:params.coarse_points]]
    q_fine = q_all[order[:params.fine_points]]
    bank, F = database.bank, len(database)

    # Hypotheses: one per symmetric model, yaw_starts per other model.
    models = np.flatnonzero(mask)
    n_starts = np.where(database.symmetric[models], 1, max(1, params.yaw_starts))
    fid = np.repeat(models, n_starts)
    sym = database.symmetric[fid]
    start_index = np.concatenate([np.arange(n) for n in n_starts])
    yaw0 = np.where(sym, 0.0, _principal_yaw(q_all[:, :2]) + 2 * np.pi * start_index / max(1, params.yaw_starts))
    centroid = q_all[:, :2].mean(axis=0)

    # Stage 0: shifts along the horizontal direction from the viewpoint to the centroid.
    p_TV = (np.asarray(params.viewpoint, float) - X_WT[:3, 3]) @ X_WT[:3, :3]
    away = centroid - p_TV[:2]
    away = away / max(np.linalg.norm(away), 1e-9)
    radius = database.radius[fid]
    lo, hi = params.search_range
    n_shift = np.maximum(2, np.ceil((hi - lo) * radius / params.search_step).astype(int) + 1)
    row_h = np.repeat(np.arange(len(fid)), n_shift)
    row_k = np.concatenate([np.arange(n) for n in n_shift])
    frac = lo + (hi - lo) * row_k / (n_shift[row_h] - 1)
    shift = frac * radius[row_h]
    rows = np.column_stack([centroid[0] + shift * away[0], centroid[1] + shift * away[1], yaw0[row_h]])
    s0_rows = _mean_distance(bank, fid[row_h], q_search, rows, nearest=True)
    grid = np.full((len(fid), int(n_shift.max())), np.inf)
    grid[row_h, row_k] = s0_rows
    k1 = np.argmin(grid, axis=1)
    shift = (lo + (hi - lo) * k1 / (n_shift - 1)) * radius
    # A thin-walled open container has a second minimum one wall thickness towards the camera (the
    # visible outer wall on the model's inner wall, near and far side alike), often the deeper one at
    # this coarse resolution: the start one wall further away goes on to stage 1 too, where the fit
    # tells the two apart.
    wall = database.wall[fid]
    two = np.flatnonzero(wall > 0)
    hyp = np.concatenate([np.arange(len(fid)), two])
    shift = np.concatenate([shift, shift[two] + wall[two]])
    s0 = np.concatenate([grid[np.arange(len(fid)), k1], grid[two, k1[two]]])
    theta0 = np.column_stack([centroid[0] + shift * away[0], centroid[1] + shift * away[1], yaw0[hyp]])
    fid, sym, start = fid[hyp], sym[hyp], hyp  # start: which (model, starting yaw) a hypothesis came from
    search_score = _best_per_model(fid, s0, F)
    clock.append(time.perf_counter())

    # Stage 1: coarse fit of the promising hypotheses.
    n_keep = max(params.refine_models, keep)
    # Per model its best starting yaws, each with its shift candidates.
    h1 = _select(fid, s0, sym, F, max(params.search_models, n_keep), params.search_margin, 1, params.search_yaws,
                 group=start)
    coarse_iters = min(params.coarse_iterations, params.max_iterations)
    theta1, it1 = _levenberg_marquardt(bank, fid[h1], sym[h1], q_coarse, theta0[h1], coarse_iters, params)
    s1 = _mean_distance(bank, fid[h1], q_coarse, theta1)
    clock.append(time.perf_counter())

    # Stage 2: fine fit of the best.
    k2 = _select(fid[h1], s1, sym[h1], F, n_keep, params.refine_margin, 1, params.yaw_keep)
    h2 = h1[k2]
    theta2, it2 = _levenberg_marquardt(
        bank, fid[h2], sym[h2], q_fine, theta1[k2], params.max_iterations - coarse_iters, params
    )
    iters = it1[k2] + it2
    clock.append(time.perf_counter())

    # Stage 3: the raw score on every point (up to score_points), then the best hypothesis per model.
    q_score = q_all if len(q_all) <= params.score_points else q_all[order[:params.score_points]]
    s2 = _mean_distance(bank, fid[h2], q_score, theta2)
    best_h: dict[int, int] = {}
    for j in np.argsort(s2, kind="stable"):
        best_h.setdefault(int(fid[h2][j]), int(j))
    js = np.array(sorted(best_h.values(), key=lambda j: (s2[j], database.names[fid[h2][j]]))[:keep], np.intp)
    clock.append(time.perf_counter())
    return {
        "names": [database.names[i] for i in fid[h2][js]],
        "field_index": fid[h2][js],
        "theta": theta2[js],
        "score": s2[js],
        "iterations": iters[js],
        "X_WT": X_WT,
        "search_score": search_score,
        "hypotheses": (len(fid), len(h1), len(h2)),
        "stage_s": tuple(np.diff(clock)),
    }


def recognize_cluster(
    cluster: Cluster | np.ndarray, table: TablePlane | float, database: RecognitionDatabase | None = None, *,
    exclude: Iterable[str] = (), top: int = 10, params: RecognizerParams = RecognizerParams(),
    calibration: RecognitionCalibration | None = None,
) -> list[Detection]:
    """Recognise one cluster: the best ``top`` models at their fitted poses, best first.

    Parameters
    ----------
    cluster : a segmented Cluster, or its (N, 3) world-frame points.
    table : the table plane the object stands on (``SegmentationResult.table``), or a level table's
        height (m).
    database : models to match; default :func:`default_database` (the whole model database).
    exclude : model names to leave out for this query (the novel-object condition).
    top : number of detections returned (fewer if fewer models are left).
    params : fitter parameters.
    calibration : score -> probability; default :func:`load_calibration`.

    Returns
    -------
    list of Detection sorted by increasing score (best first).

    Raises
    ------
    InvalidPointsError
        Points of the wrong shape, or NaN / infinite values.
    ClusterTooSmallError
        Fewer than ``params.min_cluster_points`` points.
    UnknownModelError
        ``exclude`` names a model that is not in the database (a KeyError).
    EmptyDatabaseError
        Nothing left after ``exclude``.
    """
    points = cluster.points if isinstance(cluster, Cluster) else cluster
    if top < 1:
        raise ValueError(f"top must be at least 1, got {top}")
    database = database if database is not None else default_database(params.field)
    calibration = calibration if calibration is not None else load_recognition_calibration()
    fit = fit_models(points, table, database, exclude=exclude, params=params, keep=top)
    probs = calibration.probability(fit["score"])
    out = []
    for name, fi, (x, y, yaw), score, p, it in zip(
        fit["names"], fit["field_index"], fit["theta"], fit["score"], probs, fit["iterations"]
    ):
        X_WO = _pose_in_world(fit["X_WT"], x, y, yaw)
        yaw_W = float(math.atan2(X_WO[1, 0], X_WO[0, 0]))
        out.append(Detection(
            name, database.object_class[fi], X_WO, float(X_WO[0, 3]), float(X_WO[1, 3]), yaw_W,
            float(score), float(p), int(it),
        ))
    return out


def recognize_segmentation(
    segmentation: SegmentationResult, database: RecognitionDatabase | None = None, *, cluster_index: int = 0,
    exclude: Iterable[str] = (), top: int = 10, params: RecognizerParams = RecognizerParams(),
    calibration: RecognitionCalibration | None = None,
) -> RecognitionResult:
    """Recognise one cluster of a segmentation (default the largest); never raises for bad clouds.

    A segmentation without clusters, or a cluster the recognizer rejects, gives a result without
    detections and with the ``reason``. Configuration errors (unknown or all-excluding ``exclude``)
    still raise.
    """
    if not segmentation.clusters or segmentation.table is None:
        return RecognitionResult((), -1, f"no cluster to recognise ({segmentation.reason or 'no table'})")
    if not 0 <= cluster_index < len(segmentation.clusters):
        return RecognitionResult(
            (), -1, f"cluster {cluster_index} requested, segmentation has {len(segmentation.clusters)}"
        )
    try:
        dets = recognize_cluster(
            segmentation.clusters[cluster_index], segmentation.table, database, exclude=exclude, top=top,
            params=params, calibration=calibration,
        )
    except (InvalidPointsError, ClusterTooSmallError) as exc:
        return RecognitionResult((), cluster_index, str(exc))
    return RecognitionResult(tuple(dets), cluster_index, "")


def recognize_scene(
    segmentation: SegmentationResult, database: RecognitionDatabase | None = None, *, exclude: Iterable[str] = (),
    top: int = 10, params: RecognizerParams = RecognizerParams(), calibration: RecognitionCalibration | None = None,
) -> SceneDetections:
    """Recognise every cluster of a segmentation (see :func:`recognize_segmentation`); never raises for bad
    clouds."""
    if not segmentation.clusters or segmentation.table is None:
        return SceneDetections((), f"no cluster to recognise ({segmentation.reason or 'no table'})")
    database = database if database is not None else default_database(params.field)
    return SceneDetections(tuple(
        recognize_segmentation(segmentation, database, cluster_index=i, exclude=exclude, top=top, params=params,
                               calibration=calibration)
        for i in range(len(segmentation.clusters))))


# ---------------------------------------------------------------------------------------------------
# Drake system


class ObjectRecognizer(LeafSystem):
    """Recognises every segmented object against the model database.

    .. pydrake_system::

        name: ObjectRecognizer
        input_ports:
        - segmentation
        output_ports:
        - detections

    ``segmentation`` is a :class:`~drake_grasp.perception.segmentation.SegmentationResult`; ``detections`` a
    :class:`SceneDetections`: one :class:`RecognitionResult` per cluster, in the segmentation's order. The
    ``exclude`` is checked when the system is built; ``exclude`` removes models from every query (the
    novel-object condition: the objects on the table are not in the database). A given ``database`` is used
    as it is; the default one (``database=None``) is taken from memory if this process loaded it already,
    else loaded at the first evaluation, and on a first run its missing distance fields are built meanwhile
    by worker processes started when the system is built, if four or more are missing and more than one
    CPU is available (:func:`~drake_grasp.recognition.distance_field.start_database_build`; otherwise
    they are built at the first evaluation). That first evaluation's time includes loading the fields,
    and on a first run waiting for them.
    """

    def __init__(
        self, database: RecognitionDatabase | None = None, *, exclude: Iterable[str] = (), top: int = 10,
        params: RecognizerParams = RecognizerParams(), calibration: RecognitionCalibration | None = None,
    ):
        super().__init__()
        self._database = database
        self._field_params = params.field
        self._exclude = tuple([exclude] if isinstance(exclude, str) else exclude)
        if database is None:  # already loaded in this process: nothing to build
            self._database = database = _DEFAULTS.get(_default_key(params.field))
        if database is None:
            # The default database is loaded at the first evaluation (the first look): on a first run its
            # missing fields are built meanwhile, in worker processes started here, while the station is
            # built and the objects settle.
            from drake_grasp.objects.models import load_database
            from drake_grasp.recognition.distance_field import start_database_build

            names = sorted(load_database(paths.objects_dir().resolve(), include_user=True))
            _active_mask(names, self._exclude)  # fail now, not at the first evaluation
            start_database_build(params.field)
        else:
            database.active_mask(self._exclude)
        self._top = int(top)
        self._params = params
        self._calibration = calibration if calibration is not None else load_recognition_calibration()
        self.segmentation_input_port = self.DeclareAbstractInputPort(
            "segmentation", AbstractValue.Make(SegmentationResult(None, [], "not connected"))
        )
        self.detections_output_port = self.DeclareAbstractOutputPort(
            "detections", lambda: AbstractValue.Make(SceneDetections((), "not evaluated")),
            self._calc_detections,
        )

    @property
    def database(self) -> RecognitionDatabase:
        """The models and their fields (the default database is loaded on first use)."""
        if self._database is None:
            self._database = default_database(self._field_params)
        return self._database

    def _calc_detections(self, context, output):
        segmentation = self.segmentation_input_port.Eval(context)
        output.set_value(recognize_scene(
            segmentation, self.database, exclude=self._exclude, top=self._top, params=self._params,
            calibration=self._calibration,
        ))


# ---------------------------------------------------------------------------------------------------
# Meshcat


#: Ghost colours by rank (best first): green, orange, red, then blue.
GHOST_COLOURS = ((0.10, 0.75, 0.25), (1.00, 0.55, 0.05), (0.85, 0.15, 0.15), (0.20, 0.40, 0.85))


def draw_detections(meshcat, detections: Sequence[Detection], top: int = 3, *, prefix: str = "detections",
                    database: RecognitionDatabase | None = None, alpha: float = 0.3) -> None:
    """Show the best ``top`` detections as translucent ghosts of their models at the fitted poses.

    Parameters
    ----------
    meshcat : a pydrake Meshcat.
    detections : from :func:`recognize_cluster` (best first).
    top : how many to draw.
    prefix : Meshcat path; earlier ghosts under it are deleted.
    database : where to find each model's mesh (default: the object model database).
    alpha : opacity.
    """
    from pydrake.geometry import Mesh, Rgba
    from pydrake.math import RigidTransform

    meshcat.Delete(prefix)
    for rank, det in enumerate(detections[:top]):
        if database is not None and det.model in database.models:
            model = database.models[det.model]
        else:
            from drake_grasp.objects.models import get_model

            model = get_model(det.model)
        colour = GHOST_COLOURS[min(rank, len(GHOST_COLOURS) - 1)]
        path = f"{prefix}/{rank}_{det.model}"
        meshcat.SetObject(path, Mesh(str(model.mesh_path)), Rgba(*colour, alpha))
        meshcat.SetTransform(path, RigidTransform(det.X_WO))
