"""Calibration of the primitive representation: P(the fitted shape is adequate | its fit residual).

Like Fig. 3 for recognition: on the training models only, each model is rendered at random poses with the
station's head camera, its cluster is fitted with a cylinder, a box and a sphere
(:func:`drake_grasp.perception.primitives.fit_primitives`), and each fit is labelled *adequate* when its
surface lies close to the true mesh at the true pose: the symmetric mean surface distance (true mesh to
shape and shape to true mesh, uniform samples) is at most :data:`ADEQUATE_DISTANCE`. A decreasing capped
logistic in the residual is fitted to the labels by maximum likelihood and written to
``models/calibration/primitives.json`` with a plot, and the fits behind it to ``primitives.rows.jsonl``.

    drake-grasp calibrate primitives [--poses 2] [--workers N | --scheduler ADDR]
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from drake_grasp import paths

#: A fit is adequate when its symmetric mean surface distance to the true object is at most this (m).
ADEQUATE_DISTANCE = 0.005
#: Surface samples per shape for that distance.
N_SAMPLES = 2000
#: Result rows of this version are reused by a rerun.
ROW_VERSION = 1
#: The committed fits (JSON lines, job order) next to ``primitives.json``.
ROWS_FILE = "primitives.rows.jsonl"


def adequacy_distance(fit, true_mesh, X_WO: np.ndarray, seed: int = 0) -> float:
    """Symmetric mean surface distance (m) between a fitted primitive and the true mesh at ``X_WO``."""
    import trimesh
    from scipy.spatial import cKDTree

    shape = fit.mesh()
    a = trimesh.sample.sample_surface(shape, N_SAMPLES, seed=seed)[0] @ fit.X_WP[:3, :3].T + fit.X_WP[:3, 3]
    b = trimesh.sample.sample_surface(true_mesh, N_SAMPLES, seed=seed + 1)[0] @ X_WO[:3, :3].T + X_WO[:3, 3]
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)


def process_scene(job) -> dict:
    """Render one training model, fit the primitives, label each fit; a JSON-ready row."""
    import trimesh

    from drake_grasp.objects.models import get_model
    from drake_grasp.perception.primitives import PrimitiveError, fit_primitives
    from drake_grasp.perception.segmentation import nearest_cluster
    from drake_grasp.station import look

    start = time.perf_counter()
    obs, _, _ = look(job.scenario())
    row = {"v": ROW_VERSION, "key": job.key, "object": job.name, "fits": [], "reason": ""}
    seg = obs.segmentation
    if not seg.clusters:
        row["reason"] = seg.reason or "no cluster"
        return row
    cluster = seg.clusters[nearest_cluster(seg, (job.x, job.y))]
    try:
        fits = fit_primitives(cluster, seg.table, seed=job.seed % (2**31))
    except PrimitiveError as exc:
        row["reason"] = str(exc)
        return row
    mesh = trimesh.load(get_model(job.name).mesh_path, force="mesh")
    X_WO = obs.true_poses[0].GetAsMatrix4()
    for fit in fits:
        row["fits"].append({**fit.to_dict(), "residual": fit.residual,
                            "distance": adequacy_distance(fit, mesh, X_WO)})
    row["wall_s"] = round(time.perf_counter() - start, 3)
    return row


def _score(residual_m) -> np.ndarray:
    """The logistic's input: minus the residual in tenths of a millimetre (larger is better)."""
    return -np.asarray(residual_m, float) * 1e4


def fit_adequacy(rows: Sequence[dict]) -> dict:
    """The capped logistic P(adequate | residual) over every fit of every row, with its data summary."""
    from drake_grasp.calibration.cluster import fit_logistic

    fits = [f for r in rows for f in r["fits"]]
    if len(fits) < 10:
        raise ValueError(f"the calibration needs at least 10 fits, got {len(fits)}")
    residual = np.array([f["residual"] for f in fits])
    adequate = np.array([f["distance"] <= ADEQUATE_DISTANCE for f in fits])
    params = fit_logistic(_score(residual), adequate)
    by_kind = {k: {"n": int(sum(f["kind"] == k for f in fits)),
                   "adequate": int(sum(f["kind"] == k and f["distance"] <= ADEQUATE_DISTANCE for f in fits))}
               for k in ("cylinder", "box", "sphere")}
    return {"parameters": {k: params[k] for k in ("k", "s0", "w")}, "log_loss": params["log_loss"],
            "log_loss_constant": float(_constant_log_loss(adequate)), "n_fits": len(fits),
            "n_adequate": int(adequate.sum()), "by_kind": by_kind, "adequate_distance_m": ADEQUATE_DISTANCE,
            "score": "-1e4 * residual_m (minus the residual in 0.1 mm)"}


def _constant_log_loss(y: np.ndarray) -> float:
    p = np.clip(y.mean(), 1e-9, 1 - 1e-9)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def plot(rows: Sequence[dict], result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drake_grasp.curves import ScoreCalibration

    fits = [f for r in rows for f in r["fits"]]
    fig, ax = plt.subplots(figsize=(6, 4))
    colours = {"cylinder": "tab:blue", "box": "tab:orange", "sphere": "tab:green"}
    rng = np.random.default_rng(0)
    for kind, colour in colours.items():
        r = np.array([f["residual"] * 1000 for f in fits if f["kind"] == kind])
        y = np.array([f["distance"] <= ADEQUATE_DISTANCE for f in fits if f["kind"] == kind], float)
        ax.scatter(r, y + rng.uniform(-0.04, 0.04, len(y)), s=8, alpha=0.5, color=colour, label=kind)
    grid = np.linspace(0, max(f["residual"] for f in fits) * 1000, 200)
    curve = ScoreCalibration(result["parameters"]).probability(_score(grid / 1000))
    ax.plot(grid, curve, color="black", label="P(adequate | residual)")
    ax.set_xlabel("fit residual (mm)")
    ax.set_ylabel(f"adequate (mean surface distance <= {ADEQUATE_DISTANCE * 1000:.0f} mm)")
    ax.set_title(f"primitive fits on training models ({len(fits)} fits)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_primitive_calibration(*, poses_per_object: int = 2, names: Sequence[str] | None = None, seed: int = 0,
                              workers: int = 1, scheduler: str | None = None, work_dir: Path | None = None,
                              out_dir: Path | None = None, progress: bool = True) -> dict:
    """Render, fit, label and write ``primitives.json`` / ``primitives.png`` (see the module notes).

    Test-set models are refused: the calibration never sees them.
    """
    from drake_grasp.experiments.trials import make_jobs
    from drake_grasp.jobs import run_jobs
    from drake_grasp.objects.models import test_set, train_set

    names = list(names) if names is not None else train_set()
    leaked = sorted(set(names) & set(test_set()))
    if leaked:
        raise ValueError(f"the primitive calibration uses training models only; test models given: {leaked}")
    work = Path(work_dir) if work_dir is not None else paths.cache_dir() / "primitive_calibration"
    work.mkdir(parents=True, exist_ok=True)
    jobs = make_jobs(names, poses_per_object, seed, salt="primitives")
    # Keyed by the fitting code, so a change to it never reuses old fits.
    from drake_grasp.perception import primitives as fitting

    digest = hashlib.sha256(Path(fitting.__file__).read_bytes()).hexdigest()[:10]
    rows = run_jobs(process_scene, jobs, work / f"scenes-seed{seed}-{digest}.jsonl",
                    reuse=lambda row: row.get("v") == ROW_VERSION, workers=workers, scheduler=scheduler,
                    progress=progress, desc="primitive fits")
    result = fit_adequacy(rows)
    result.update(models=names, poses_per_object=poses_per_object, seed=seed, n_scenes=len(rows))
    out = Path(out_dir) if out_dir is not None else paths.models_dir() / "calibration"
    out.mkdir(parents=True, exist_ok=True)
    (out / "primitives.json").write_text(json.dumps(result, indent=1) + "\n")
    # The fits behind the curve, in job order: a test refits them and compares with primitives.json.
    (out / ROWS_FILE).write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))
    plot(rows, result, out / "primitives.png")
    return result
