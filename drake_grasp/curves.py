"""The fitted calibration curves the planners use at run time, and their loaders.

Three experiments in :mod:`drake_grasp.calibration` fit a curve each and write it to
``models/calibration``; this module only reads them, so planning never imports the experiments:

* recognition score -> P(correct detection) (paper Fig. 3), :func:`load_recognition_calibration`;
* cluster planner score -> P(success), :func:`load_cluster_calibration`;
* grasp quality -> P(success) (paper Fig. 5), :func:`load_grasp_calibration`;
* primitive fit residual -> P(the fitted shape is adequate), :func:`load_primitive_calibration` (beyond
  the paper: its Sec. VI's primitive-shape representation).

A missing or unreadable file falls back to the original implementation's curve (recognition, cluster,
with a :class:`CalibrationWarning`) or to a stated provisional curve (grasp quality, primitives).
"""

from __future__ import annotations

import dataclasses as dc
import functools
import hashlib
import json
import math
import warnings
from pathlib import Path
from typing import Mapping

import numpy as np
from scipy.stats import norm

from drake_grasp import paths


class CalibrationWarning(UserWarning):
    """A calibration file is missing or unreadable; the original implementation's curve is used."""


# ---------------------------------------------------------------------------------------------------
# Recognition: raw score -> probability of a correct detection (Fig. 3)


#: The original implementation's curve, in metres.
ORIGINAL_TWO_GAUSSIANS = {
    "k": 0.8, "correct_mean": 0.002335, "correct_sd": 0.000622,
    "incorrect_mean": 0.003524, "incorrect_sd": 0.000769,
}


@dc.dataclass(frozen=True)
class RecognitionCalibration:
    """Maps raw recognition scores (m) to probabilities of a correct detection.

    ``kind`` is ``"logistic"``: P(s) = k / (1 + exp((s - s0) / w)), or ``"two_gaussians"``:
    P(s) = k p_c(s) / (p_c(s) + p_i(s)) with normal densities p_c (correct) and p_i (incorrect);
    below the score where the latter peaks it is held at its peak, so P never increases with s.
    """

    kind: str
    parameters: Mapping[str, float]
    source: str = ""

    def probability(self, score) -> np.ndarray:
        """Probabilities (same shape as ``score``, in [0, 1]) for raw scores in metres."""
        s = np.asarray(score, float)
        p = self.parameters
        if self.kind == "logistic":
            z = np.clip((s - p["s0"]) / p["w"], -500.0, 500.0)
            out = p["k"] / (1.0 + np.exp(z))
        elif self.kind == "two_gaussians":
            s = _clamp_two_gaussians(s, p)
            log_c = norm.logpdf(s, p["correct_mean"], p["correct_sd"])
            log_i = norm.logpdf(s, p["incorrect_mean"], p["incorrect_sd"])
            out = p["k"] / (1.0 + np.exp(np.clip(log_i - log_c, -500.0, 500.0)))
        else:
            raise ValueError(f"unknown calibration kind {self.kind!r}")
        return np.clip(out, 0.0, 1.0)


def _clamp_two_gaussians(s: np.ndarray, p: Mapping[str, float]) -> np.ndarray:
    """Scores moved to where log(p_c / p_i) is monotone decreasing (it is a quadratic in s).

    d/ds log(p_c / p_i) = a s - b with a = 1/sd_i^2 - 1/sd_c^2 and b = m_i/sd_i^2 - m_c/sd_c^2: with
    a < 0 (the usual, wider incorrect scores) the ratio peaks at s* = b / a and falls beyond it, so
    s is held at s* below it; with a > 0 the ratio rises again beyond s* and s is held there.
    """
    a = 1.0 / p["incorrect_sd"] ** 2 - 1.0 / p["correct_sd"] ** 2
    b = p["incorrect_mean"] / p["incorrect_sd"] ** 2 - p["correct_mean"] / p["correct_sd"] ** 2
    if a < 0:
        return np.maximum(s, b / a)
    if a > 0:
        return np.minimum(s, b / a)
    return s


RECOGNITION_FALLBACK = RecognitionCalibration(
    "two_gaussians", ORIGINAL_TWO_GAUSSIANS, "fallback: the original implementation's two Gaussians"
)


def recognition_calibration_path() -> Path:
    """``models/calibration/recognition.json`` of the model database."""
    try:
        root = paths.models_dir()
    except FileNotFoundError:
        root = Path(paths.__file__).resolve().parent.parent / "models"
    return root / "calibration" / "recognition.json"


@functools.lru_cache(maxsize=8)
def _load_recognition_cached(path: str, stamp: int) -> RecognitionCalibration:
    try:
        data = json.loads(Path(path).read_text())
        return RecognitionCalibration(
            str(data["kind"]), {k: float(v) for k, v in data["parameters"].items()}, str(path)
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        warnings.warn(
            f"recognition calibration {path} is unusable ({exc}); using the original implementation's "
            "two Gaussians (correct 2.335 +- 0.622 mm, incorrect 3.524 +- 0.769 mm, k = 0.8)",
            CalibrationWarning, stacklevel=3,
        )
        return RECOGNITION_FALLBACK


def load_recognition_calibration(path: Path | None = None) -> RecognitionCalibration:
    """The committed recognition calibration, or the original's curve (with a warning) without one.

    Parameters
    ----------
    path : calibration JSON; default :func:`recognition_calibration_path`.
    """
    path = Path(path) if path is not None else recognition_calibration_path()
    try:
        stamp = path.stat().st_mtime_ns
    except FileNotFoundError:
        stamp = -1
    if stamp == -1:
        return _missing_recognition_calibration(str(path))
    return _load_recognition_cached(str(path), stamp)


@functools.lru_cache(maxsize=8)
def _missing_recognition_calibration(path: str) -> RecognitionCalibration:
    # Cached so the warning appears once per process and path, not once per cluster.
    warnings.warn(
        f"recognition calibration {path} not found (run `drake-grasp calibrate recognition`); using the "
        "original implementation's two Gaussians (correct 2.335 +- 0.622 mm, incorrect 3.524 +- 0.769 mm, "
        "k = 0.8)",
        CalibrationWarning, stacklevel=4,
    )
    return RECOGNITION_FALLBACK


# ---------------------------------------------------------------------------------------------------
# Cluster planner: raw score -> P(success)

#: The original's sigmoid: centred at 50, 0.95 at 200.
ORIGINAL_SIGMOID = {"k": 1.0, "s0": 50.0, "w": 150.0 / math.log(19.0)}


@dc.dataclass(frozen=True)
class ScoreCalibration:
    """Raw cluster score -> probability of success: P(s) = k / (1 + exp(-(s - s0) / w))."""

    parameters: Mapping[str, float]
    source: str = ""
    kind: str = "logistic"

    def probability(self, score) -> np.ndarray:
        """P(success) for raw scores (any shape); in [0, k]."""
        p = self.parameters
        s = np.asarray(score, float)
        z = np.clip(-(s - p["s0"]) / p["w"], -60.0, 60.0)
        return p["k"] / (1.0 + np.exp(z))


CLUSTER_FALLBACK = ScoreCalibration(dict(ORIGINAL_SIGMOID), "fallback: the original's sigmoid (50 -> 0.5, 200 -> 0.95)")


def cluster_calibration_path() -> Path:
    """``models/calibration/cluster.json`` of the model database."""
    try:
        root = paths.models_dir()
    except FileNotFoundError:
        root = Path(paths.__file__).resolve().parent.parent / "models"
    return root / "calibration" / "cluster.json"


@functools.lru_cache(maxsize=8)
def _load_cluster_cached(path: str, stamp: int) -> ScoreCalibration:
    data = json.loads(Path(path).read_text())
    params = {k: float(data["parameters"][k]) for k in ("k", "s0", "w")}
    if not (0 < params["k"] <= 1 and params["w"] > 0 and math.isfinite(params["s0"])):
        raise ValueError(f"invalid calibration parameters {params}")
    return ScoreCalibration(params, f"{path} ({data.get('kind', 'logistic')})", data.get("kind", "logistic"))


def load_cluster_calibration(path: Path | str | None = None, *, warn: bool = True) -> ScoreCalibration:
    """The committed cluster calibration, or :data:`CLUSTER_FALLBACK` (with a warning) without one.

    Parameters
    ----------
    path : calibration JSON; default :func:`cluster_calibration_path`.
    warn : warn (:class:`CalibrationWarning`) when falling back.
    """
    path = Path(path) if path is not None else cluster_calibration_path()
    return _load_logistic(path, CLUSTER_FALLBACK, f"cluster calibration {path}", "the original's sigmoid", warn)


def _load_logistic(path: Path, fallback: ScoreCalibration, what: str, instead: str, warn: bool) -> ScoreCalibration:
    """A logistic calibration file (cached by modification time), or ``fallback`` with a warning."""
    try:
        return _load_cluster_cached(str(path), path.stat().st_mtime_ns)
    except FileNotFoundError:
        why = "not found"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        why = f"unreadable ({exc})"
    if warn:
        warnings.warn(f"{what} {why}; using {instead}", CalibrationWarning, stacklevel=3)
    return fallback


# ---------------------------------------------------------------------------------------------------
# Grasp quality -> P(success) (Fig. 5)


@dc.dataclass(frozen=True)
class GraspCalibration:
    """Quality -> probability of success, ``P(q) = a / (1 + exp(-(q - m) / s))`` for q > 0, 0 at q <= 0.

    Attributes
    ----------
    a, m, s : the logistic's ceiling, midpoint and scale (quality units; m may be negative).
    source : where the parameters come from (a file path, or "provisional").
    """

    a: float
    m: float
    s: float
    source: str = ""

    def probability(self, quality) -> np.ndarray:
        """P(success) for qualities (any shape), in [0, a]."""
        q = np.asarray(quality, dtype=np.float64)
        p = self.a / (1.0 + np.exp(-(q - self.m) / self.s))
        return np.where(q > 0, p, 0.0)

    __call__ = probability

    def digest(self) -> str:
        """Hash of the parameters (enters the database's confidence hash)."""
        text = json.dumps({"kind": "logistic", "a": round(self.a, 9), "m": round(self.m, 9), "s": round(self.s, 9)},
                          sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Hand-chosen placeholder until the physics calibration exists (see the module notes).
PROVISIONAL = GraspCalibration(0.95, 0.03, 0.01, "provisional")


def grasp_calibration_path() -> Path:
    """``models/calibration/grasps.json`` of the model database."""
    try:
        root = paths.models_dir()
    except FileNotFoundError:
        root = Path(paths.__file__).resolve().parent.parent / "models"
    return root / "calibration" / "grasps.json"


@functools.lru_cache(maxsize=8)
def _load_grasp_cached(path: str, stamp: int) -> GraspCalibration:
    data = json.loads(Path(path).read_text())
    p = data["parameters"]
    return GraspCalibration(float(p["a"]), float(p["m"]), float(p["s"]), str(path))


def load_grasp_calibration(path: Path | None = None) -> GraspCalibration:
    """The committed calibration (``models/calibration/grasps.json``), else :data:`PROVISIONAL`."""
    path = Path(path) if path is not None else grasp_calibration_path()
    try:
        stamp = path.stat().st_mtime_ns
    except FileNotFoundError:
        return PROVISIONAL
    try:
        return _load_grasp_cached(str(path), stamp)
    except (OSError, ValueError, KeyError, TypeError):
        return PROVISIONAL


def success_probability(quality, calibration: GraspCalibration | None = None) -> np.ndarray:
    """P(success) of nominal qualities with the committed (or provisional) calibration."""
    return (calibration or load_grasp_calibration()).probability(quality)


def robust_probability(quality_perturbed, calibration: GraspCalibration | None = None) -> np.ndarray:
    """Eq. 4: ``sum_p P(q_p) w_p`` over the (N, 7) qualities of grasps and their perturbations."""
    from drake_grasp.core.perturbation import PERTURBATION_WEIGHTS

    q = np.asarray(quality_perturbed, dtype=np.float64).reshape(-1, 7)
    return success_probability(q, calibration) @ PERTURBATION_WEIGHTS


# ---------------------------------------------------------------------------------------------------
# Primitive fit residual -> P(adequate)

#: Without a calibration file: P = 0.8 / (1 + exp((residual_mm - 2.5) / 0.5)), a provisional guess (a
#: clean fit leaves about the stereo noise, 1-2 mm).
PRIMITIVE_FALLBACK = ScoreCalibration({"k": 0.8, "s0": -25.0, "w": 5.0}, "provisional (no primitives.json)")


def primitive_calibration_path() -> Path:
    """``models/calibration/primitives.json`` of the model database."""
    return cluster_calibration_path().with_name("primitives.json")


def load_primitive_calibration(path: Path | str | None = None, *, warn: bool = True) -> ScoreCalibration:
    """P(adequate | residual) as a :class:`ScoreCalibration` over ``score = -1e4 * residual_m`` (minus
    the residual in 0.1 mm); :data:`PRIMITIVE_FALLBACK` (with a warning) without a file."""
    path = Path(path) if path is not None else primitive_calibration_path()
    return _load_logistic(path, PRIMITIVE_FALLBACK, f"primitive calibration {path}", "a provisional curve", warn)


def primitive_adequacy(residual_m, calibration: ScoreCalibration | None = None) -> np.ndarray:
    """P(a primitive fit is adequate) for fit residuals in metres (any shape)."""
    return (calibration or load_primitive_calibration()).probability(-1e4 * np.asarray(residual_m, float))
