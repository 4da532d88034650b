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
    at X_WO, with perturbations (Eq. 4) and the calibration (:mod:`drake_grasp.calibration.grasps`):
    ``sum_p w_p P(q(g_p))``. Ground truth (Sec. V-A: the true model at the true pose) and the reference
    for the regression-versus-explicit comparison.

:class:`DatabaseGraspPlanner` is the Drake system; :func:`physics_check` executes the best database grasps
of every test object with the PR2 arm. Command line (wired in :mod:`drake_grasp.cli`)::

    drake-grasp plan --planner database [--oracle] [--seed S]
        -> report = plan_report(scenario, oracle=args.oracle, seed=args.seed)
           grasps = report.pop("grasps")             # GraspSet (world frame, ranked); grasps.save(path)
           print(json.dumps(report))                 # detection, n_grasps, top_grasps, timings
    drake-grasp run --planner database [--oracle] [--seed S] [--meshcat]
        -> run_database_pipeline(scenario, oracle=args.oracle, seed=args.seed, meshcat=meshcat)
    drake-grasp bench database-physics               # the physics check over the test set
        -> physics_check()                           # {summary: {objects, lifted, failures}, rows}
    drake-grasp bench database                       # regression versus explicit evaluation
        -> compare_regression_explicit(test_set())   # {pooled: {heldout, jittered}, ..._ms_per_grasp}

Without ``--oracle`` the recognizer (:func:`drake_grasp.recognition.recognizer.recognize_report`: render, segment,
recognise) supplies the detections.
"""

from __future__ import annotations

import dataclasses as dc
import functools
import math
import time
from typing import Iterable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from drake_grasp.core import GraspRegressor, GraspSet, merge_near_duplicates
from drake_grasp.core.perturbation import PERTURBATION_WEIGHTS, perturb
from drake_grasp.curves import GraspCalibration, load_grasp_calibration
from drake_grasp.planning.grasp_database import load_model_grasps
from drake_grasp.planning.grasp_quality import GraspQualityEvaluator, QualityParams
from drake_grasp.reports import grasp_set_rows

# ---------------------------------------------------------------------------------------------------
# Per-model caches


@functools.lru_cache(maxsize=128)
def _model(name: str):
    from drake_grasp.objects.models import get_model

    return get_model(name)


def model_grasps(name: str) -> GraspSet:
    """The model's stored grasps in its frame O (best first), source = the model name."""
    return load_model_grasps(name).grasp_set()


_REGRESSORS: dict[tuple, GraspRegressor] = {}


def model_regressor(name: str) -> GraspRegressor:
    """The regressor over a model's stored grasps (cached while the database file is unchanged)."""
    grasps = load_model_grasps(name)  # itself cached by file and modification time
    key = (name, id(grasps))
    if key not in _REGRESSORS:
        model = _model(name)
        axis = model.symmetry_axis if model.symmetric else None
        _REGRESSORS[key] = GraspRegressor(grasps.X_OG, grasps.confidence, symmetry_axis=axis).build_index()
    return _REGRESSORS[key]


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


def evaluate_on_model(X_WG, model: str, X_WO) -> np.ndarray:
    """Regression confidence (Eq. 2-3) of world-frame grasps (N, 4, 4) on ``model`` at pose X_WO: (N,)."""
    X_OG = _inverse(_pose(X_WO)) @ _poses(X_WG)
    if len(X_OG) == 0:
        return np.zeros(0)
    return np.asarray(model_regressor(model)(X_OG), float)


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
    explicit evaluation of ``model`` at ``X_WO``."""

    def __init__(self, model: str, X_WO, explicit: bool = False):
        self.model, self.X_WO, self.explicit = model, _pose(X_WO), bool(explicit)

    def __call__(self, X_WG) -> np.ndarray:
        if self.explicit:
            return evaluate_explicit(X_WG, self.model, self.X_WO)
        return evaluate_on_model(X_WG, self.model, self.X_WO)

    def __repr__(self) -> str:
        return f"ModelEvaluator({self.model!r}, {'explicit' if self.explicit else 'regression'})"


def oracle_detection(model_name: str, X_WO):
    """A perfect detection: the true model at its true pose X_WO (4, 4), probability 1."""
    from drake_grasp.recognition.recognizer import Detection

    X = _pose(X_WO)
    model = _model(model_name)
    yaw = 0.0 if model.symmetric else float(math.atan2(X[1, 0], X[0, 0]))
    return Detection(model=model_name, object_class=model.object_class, X_WO=X.copy(), x=float(X[0, 3]),
                     y=float(X[1, 3]), yaw=yaw, score=0.0, probability=1.0)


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
    """One detection as a representation for the combiner: its proposals, evaluator and probability."""

    model: str
    X_WO: np.ndarray
    probability: float
    proposals: GraspSet
    evaluator: ModelEvaluator


def representations(detections, *, explicit: bool = False, top: int | None = None) -> list[DetectionRepresentation]:
    """The database representation of each detection (best first, at most ``top``); models without a
    database entry are skipped."""
    out = []
    for det in _detections(detections)[:top]:
        try:
            props = proposals(det.model, det.X_WO)
        except FileNotFoundError:
            continue
        out.append(DetectionRepresentation(det.model, _pose(det.X_WO), float(det.probability), props,
                                           ModelEvaluator(det.model, det.X_WO, explicit)))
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


# ---------------------------------------------------------------------------------------------------
# Drake system


def _empty_result():
    from drake_grasp.recognition.recognizer import RecognitionResult

    return RecognitionResult((), -1, "not connected")


class DatabaseGraspPlanner(LeafSystem):
    """Proposes each detection's database grasps and provides its regression evaluator.

    .. pydrake_system::

        name: DatabaseGraspPlanner
        input_ports:
        - detections
        output_ports:
        - grasps
        - representations

    ``detections`` is a :class:`~drake_grasp.recognition.recognizer.RecognitionResult` (or a sequence of
    :class:`~drake_grasp.recognition.recognizer.Detection`); ``grasps`` the pooled world-frame proposals of the best
    ``top`` detections (:class:`~drake_grasp.core.GraspSet`, each grasp with its own model's confidence,
    source = the model name, best first); ``representations`` a tuple of
    :class:`DetectionRepresentation` (proposals, evaluator, detection probability) for the combiner.
    """

    def __init__(self, *, top: int | None = None, explicit: bool = False):
        super().__init__()
        self._top = top
        self._explicit = bool(explicit)
        self.detections_input_port = self.DeclareAbstractInputPort("detections", AbstractValue.Make(_empty_result()))
        self.grasps_output_port = self.DeclareAbstractOutputPort(
            "grasps", lambda: AbstractValue.Make(GraspSet.empty()), self._calc_grasps)
        self.representations_output_port = self.DeclareAbstractOutputPort(
            "representations", lambda: AbstractValue.Make(()), self._calc_representations)

    def _reps(self, context):
        if not self.detections_input_port.HasValue(context):  # unconnected: nothing detected
            return ()
        return tuple(representations(self.detections_input_port.Eval(context), explicit=self._explicit, top=self._top))

    def _calc_grasps(self, context, output):
        reps = self._reps(context)
        output.set_value(GraspSet.concatenate([r.proposals for r in reps]).sorted() if reps else GraspSet.empty())

    def _calc_representations(self, context, output):
        output.set_value(self._reps(context))


# ---------------------------------------------------------------------------------------------------
# Command-line reports and the pipeline


def _scenario_object(scenario):
    """(model name, X_WO (4, 4)) of the scenario's first object as placed on the table."""
    if not scenario.objects:
        raise ValueError("the scenario has no objects")
    pl = scenario.objects[0]
    if not pl.model:
        raise ValueError("oracle mode needs a database object (the scenario's object is a user mesh)")
    c, s = math.cos(pl.yaw), math.sin(pl.yaw)
    X = np.eye(4)
    X[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    X[:3, 3] = [pl.x, pl.y, scenario.table.height]
    return pl.model, X


def detect(scenario, *, oracle: bool = True, seed: int = 0, top: int = 10, exclude: Iterable[str] = ()) -> tuple[list, dict]:
    """Detections for a scenario's first object: the oracle (true model at the true pose) or the recognizer
    on the rendered, segmented head-camera cloud. Returns (detections, report)."""
    from drake_grasp.recognition.recognizer import Detection

    if oracle:
        name, X_WO = _scenario_object(scenario)
        det = oracle_detection(name, X_WO)
        return [det], {"mode": "oracle", "detections": [det.to_dict()]}
    from drake_grasp.recognition.recognizer import recognize_report

    report = recognize_report(scenario, seed=seed, top=top, exclude=exclude)
    dets = []
    for d in report["detections"]:
        p = d["pose"]
        c, s = math.cos(p["yaw"]), math.sin(p["yaw"])
        X = np.eye(4)
        X[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        X[:3, 3] = [p["x"], p["y"], p["z"]]
        dets.append(Detection(model=d["model"], object_class=d["object_class"], X_WO=X, x=p["x"], y=p["y"],
                              yaw=p["yaw"], score=d["score"], probability=d["probability"]))
    return dets, {"mode": "recognition", **report}


def plan_report(scenario=None, *, detections=None, oracle: bool = True, seed: int = 0, top_detections: int = 1,
                max_grasps: int = 100, show: int = 10, evaluate: bool = True) -> dict:
    """Plan with the database planner and report (``drake-grasp plan --planner database [--oracle]``).

    Parameters
    ----------
    scenario : Scenario, optional
        Its first object is planned for (oracle: the true model at its true pose; otherwise recognised).
    detections : RecognitionResult or sequence of Detection, optional
        Use these instead of the scenario.
    top_detections, max_grasps : see :func:`plan_database`.
    show : grasps listed in the report.
    evaluate : with the oracle, also score the listed grasps explicitly on the true model (ground truth).

    Returns
    -------
    dict
        ``detection`` (mode and detections), ``grasps`` (GraspSet, world frame, ranked; not JSON),
        ``n_grasps``, ``top_grasps`` (position, quaternion_wxyz, width, confidence, source, and
        ``ground_truth`` with the oracle), ``timings`` {detect_s, plan_s}.
    """
    t0 = time.perf_counter()
    if detections is None:
        if scenario is None:
            raise ValueError("give a scenario or detections")
        dets, info = detect(scenario, oracle=oracle, seed=seed)
    else:
        dets = _detections(detections)
        info = {"mode": "given", "detections": [d.to_dict() for d in dets]}
    t1 = time.perf_counter()
    grasps = plan_database(dets, top_detections=top_detections, max_grasps=max_grasps)
    t2 = time.perf_counter()
    rows = grasp_set_rows(grasps, show)
    if evaluate and oracle and dets and detections is None and len(grasps):
        truth = evaluate_explicit(grasps[:show], dets[0].model, dets[0].X_WO)
        for r, c in zip(rows, truth):
            r["ground_truth"] = round(float(c), 4)
    return {"detection": info, "grasps": grasps, "n_grasps": len(grasps), "top_grasps": rows,
            "calibration": load_grasp_calibration().source,
            "timings": {"detect_s": round(t1 - t0, 4), "plan_s": round(t2 - t1, 4)}}


def run_database_pipeline(scenario, oracle: bool = True, seed: int = 0, *, max_grasps: int = 30,
                          top_detections: int = 1, meshcat=None) -> dict:
    """Detect (oracle or recognizer), plan with the database planner and execute the ranked grasps with
    the PR2 arm in physics (``drake-grasp run --planner database [--oracle]``).

    The ranked grasps go to :func:`drake_grasp.execution.run.execute_grasps`, which tries them in decreasing
    confidence and executes the first with a feasible IK plan.

    Returns
    -------
    dict (JSON-ready)
        ``planner`` (the :func:`plan_report` without the GraspSet, including ``top_grasps``) and
        ``execution`` (the execution report: ``success``, ``reason``, ``executed_index``, ``ik_failures``...),
        plus ``executed_grasp`` (the executed one's row, or None).
    """
    from drake_grasp.execution.run import execute_grasps, nothing_to_try

    plan = plan_report(scenario, oracle=oracle, seed=seed, top_detections=top_detections, max_grasps=max_grasps,
                       show=max_grasps, evaluate=False)
    grasps = plan.pop("grasps")
    if len(grasps) == 0:  # nothing to try (e.g. an object too wide for the gripper): the same keys, no physics
        placement = scenario.objects[0] if scenario.objects else None
        execution = nothing_to_try((placement.model or placement.mesh) if placement else "", "no grasp proposed")
    else:
        execution = execute_grasps(scenario, grasps.X, grasps.width, confidence=grasps.confidence, seed=seed,
                                   meshcat=meshcat)
    i = execution.get("executed_index", -1)
    return {"planner": plan, "execution": execution,
            "executed_grasp": plan["top_grasps"][i] if i is not None and 0 <= i < len(plan["top_grasps"]) else None}


#: One fixed pose per object for the physics check (as ``drake-grasp bench execute``).
CHECK_POSE = (0.64, -0.05, 0.4)


def physics_check(names: Sequence[str] | None = None, pose=CHECK_POSE, seed: int = 0, max_grasps: int = 30,
                  progress: bool = True) -> dict:
    """For each test object (true model at its true pose) execute the best database grasps with the PR2 arm.

    Returns
    -------
    dict
        ``summary`` {objects, lifted, failures [{object, reason, ...}]} and ``rows`` (one per object:
        success, reason, executed_index, executed grasp's confidence, IK failures, timings).
    """
    from tqdm import tqdm

    from drake_grasp.objects.models import test_set
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    names = list(names) if names is not None else test_set()
    rows = []
    for name in tqdm(names, desc="database physics check", disable=not progress):
        scenario = load_scenario()
        x, y, yaw = pose
        scenario.objects = [ObjectPlacement(model=name, x=x, y=y, yaw=yaw)]
        scenario.seed = seed
        t = time.perf_counter()
        out = run_database_pipeline(scenario, oracle=True, seed=seed, max_grasps=max_grasps)
        ex = out["execution"]
        rows.append({
            "object": name, "success": bool(ex["success"]), "reason": ex["reason"],
            "n_grasps": out["planner"]["n_grasps"], "executed_index": ex.get("executed_index", -1),
            "executed_confidence": out["executed_grasp"]["confidence"] if out["executed_grasp"] else None,
            "ik_failures": len(ex.get("ik_failures", [])), "lift_height": ex.get("lift_height"),
            "wall_s": round(time.perf_counter() - t, 2),
        })
    summary = {"objects": len(rows), "lifted": sum(r["success"] for r in rows),
               "failures": [{k: r[k] for k in ("object", "reason", "n_grasps", "ik_failures")}
                            for r in rows if not r["success"]]}
    return {"summary": summary, "rows": rows}


def compare_regression_explicit(names: Sequence[str], *, holdout: float = 0.2, jitter: int = 100,
                                seed: int = 0) -> dict:
    """Regression versus explicit evaluation on each model's stored grasps.

    Two query sets per model: **held-out** stored grasps (a ``holdout`` share, seeded; the regressor is built
    on the rest, the explicit value is the stored Eq. 4 confidence) and **jittered** grasps (``jitter``
    stored grasps moved by N(0, 5 mm) and N(0, 8 degrees), evaluated both ways against the full set).

    Returns
    -------
    dict
        Per model and pooled: mean absolute difference (``mae``), mean signed difference regression minus
        explicit (``bias``), Spearman rank correlation, per model the MAE of a constant prediction (the
        stored mean, ``baseline_mae``), and the per-grasp times of both evaluators (ms).
    """
    from scipy.stats import spearmanr

    from drake_grasp.planning.offline import _random_moves

    rng = np.random.default_rng(seed)
    per = {}
    pool = {"heldout": ([], []), "jittered": ([], [])}
    t_reg = t_exp = 0.0
    n_reg = n_exp = 0
    for name in names:
        g = load_model_grasps(name)
        if len(g) < 20:
            continue
        model = _model(name)
        axis = model.symmetry_axis if model.symmetric else None
        idx = rng.permutation(len(g))
        k = int(round(holdout * len(g)))
        test, train = np.sort(idx[:k]), np.sort(idx[k:])
        reg = GraspRegressor(g.X_OG[train], g.confidence[train], symmetry_axis=axis).build_index()
        t = time.perf_counter()
        c_reg = np.asarray(reg(g.X_OG[test]))
        t_reg += time.perf_counter() - t
        n_reg += len(test)
        c_exp = g.confidence[test]
        pick = rng.choice(len(g), min(jitter, len(g)), replace=False)
        Xj = _random_moves(g.X_OG[pick], rng, 0.005, np.deg2rad(8.0))
        t = time.perf_counter()
        cj_exp = evaluate_explicit(Xj, name, np.eye(4), g.width[pick])
        t_exp += time.perf_counter() - t
        n_exp += len(Xj)
        t = time.perf_counter()
        cj_reg = np.asarray(model_regressor(name)(Xj))
        t_reg += time.perf_counter() - t
        n_reg += len(Xj)
        row = {}
        for key, (a, b) in {"heldout": (c_reg, c_exp), "jittered": (cj_reg, cj_exp)}.items():
            pool[key][0].append(a)
            pool[key][1].append(b)
            rho = spearmanr(a, b).statistic if np.std(a) > 0 and np.std(b) > 0 else float("nan")
            row[key] = {"n": int(len(a)), "mae": round(float(np.mean(np.abs(a - b))), 4), "spearman": round(float(rho), 4),
                        "bias": round(float(np.mean(a - b)), 4),
                        # what a constant (the stored grasps' mean confidence) would get
                        "baseline_mae": round(float(np.mean(np.abs(b - g.confidence[train].mean()))), 4)}
        per[name] = row
    pooled = {}
    for key, (a, b) in pool.items():
        if a:
            a, b = np.concatenate(a), np.concatenate(b)
            pooled[key] = {"n": int(len(a)), "mae": round(float(np.mean(np.abs(a - b))), 4),
                           "bias": round(float(np.mean(a - b)), 4),
                           "spearman": round(float(spearmanr(a, b).statistic), 4)}
    return {"models": per, "pooled": pooled,
            "regression_ms_per_grasp": round(1e3 * t_reg / max(n_reg, 1), 4),
            "explicit_ms_per_grasp": round(1e3 * t_exp / max(n_exp, 1), 4)}
