"""The database representation measured: regression versus explicit evaluation, and a physics check.

``drake-grasp bench database`` -> :func:`compare_regression_explicit` (agreement and speed of the two ways
of scoring a grasp on a detected model); ``drake-grasp bench database-physics`` -> :func:`physics_check`
(each test object's true model at its true pose, the database planner's grasps executed by the PR2 through
the station).
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from drake_grasp.core import GraspRegressor
from drake_grasp.planning.database import _model, evaluate_explicit, model_regressor
from drake_grasp.planning.grasp_database import load_model_grasps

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


def physics_check(names: Sequence[str] | None = None, seed: int = 0, *, poses_per_object: int = 1, workers: int = 1,
                  scheduler: str | None = None, progress: bool = True) -> dict:
    """For each test object, the database planner on the true model at its true pose (the oracle condition),
    executed by the PR2 through the station: :func:`drake_grasp.experiments.reality.table_one` with that one
    cell, in the exact world.

    Returns
    -------
    dict
        ``summary`` {objects, lifted, failures [{object, reason}]} and the table's ``rows``.
    """
    from drake_grasp.errors import preset
    from drake_grasp.experiments.reality import table_one

    result = table_one(preset("exact"), names=names, poses_per_object=poses_per_object, planners=("database",),
                       conditions=("oracle",), seed=seed, workers=workers, scheduler=scheduler, progress=progress)
    cell = result["cells"]["oracle/database"]
    summary = {"objects": cell["trials"], "lifted": cell["successes"],
               "failures": [{"object": f["object"], "reason": f["reason"]} for f in cell["failures"]]}
    return {"summary": summary, "rows": result["rows"]}
