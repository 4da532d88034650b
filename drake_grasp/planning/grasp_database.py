"""The precomputed grasp database: every model's offline grasp set, built on dask.distributed.

Layout (``models/database/``)::

    <name>.npz       one model's grasps (a GraspSet file, see below), by decreasing robust quality
    manifest.json    what was built, with which configuration (deterministic: no timings)
    timings.json     wall-clock and CPU seconds of the last build of each model (informational)
    physics_check.json  the last :func:`drake_grasp.experiments.database_bench.physics_check` (informational; written by
                     ``drake-grasp bench database-physics --json models/database/physics_check.json``)

Each ``<name>.npz`` is a :class:`~drake_grasp.core.GraspSet` file (``GraspSet.load`` reads it) with extra
columns, all float32 except ``source``:

=====================  ==========  ==============================================================
``X``                  (N, 4, 4)   grasp poses X_OG in the model frame O
``width``              (N,)        opening before closing (m)
``confidence``         (N,)        calibrated success probability with perturbations (Eq. 4):
                                   ``sum_p w_p P(q_p)`` (:func:`drake_grasp.curves.robust_probability`)
``source``             (N,) str    the model name
``quality``            (N,)        nominal explicit quality (:mod:`drake_grasp.planning.grasp_quality`)
``quality_perturbed``  (N, 7)      quality of the grasp and its six perturbations (core ``perturb`` order)
``robust_quality``     (N,)        ``quality_perturbed @ w``
``format_version``     ()          GraspSet file format
=====================  ==========  ==============================================================

The files are written deterministically (fixed member order and zip timestamps, deflate level 9), and
each model's planning is seeded from its name, so any number of workers gives byte-identical files.

**Configuration hash.** A model is up to date when its manifest entry's ``config_hash`` (hash of the
planner parameters, :data:`DATABASE_VERSION` and the planner's version, and the model mesh's SHA-256) and
``calibration`` digest match the current ones. A model whose hash matches but whose calibration changed
is relabelled in place (its confidences recomputed from the stored qualities), not replanned.

Command line (wired in :mod:`drake_grasp.cli`)::

    drake-grasp db build [--models A B ...] [--workers N] [--scheduler tcp://HOST:PORT]
        -> build_database(models=args.models or None, workers=args.workers, scheduler=args.scheduler,
                          progress=True)            # returns {built, relabelled, skipped, timings, out_dir}
    drake-grasp db status [--json]
        -> database_status()                        # [{model, grasps, positive, config_hash, built_hash,
                                                    #   up_to_date, needs}]

``--workers N`` (default 1) plans in the calling process when N <= 1, otherwise on a dask LocalCluster of
N single-threaded workers; ``--scheduler`` uses an existing one (:func:`drake_grasp.jobs.run_jobs`).
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import io
import json
import os
import time
import zipfile
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from drake_grasp import paths
from drake_grasp.curves import GraspCalibration, load_grasp_calibration, robust_probability
from drake_grasp.planning.offline import PLANNER_VERSION, PlannerParams, plan_grasps

#: Bump when the file layout or the build procedure changes (enters the configuration hash).
DATABASE_VERSION = 1
MANIFEST = "manifest.json"
TIMINGS = "timings.json"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_GRASPSET_FORMAT = 1


def database_dir() -> Path:
    """``models/database`` of the model database (created on demand by the build)."""
    try:
        root = paths.models_dir()
    except FileNotFoundError:
        root = Path(paths.__file__).resolve().parent.parent / "models"
    return root / "database"


def model_database_dir(name: str) -> Path:
    """The folder holding ``name``'s grasps: the user database's ``database/`` for a user's own model
    (issue 16, :mod:`drake_grasp.objects.user_models`), else :func:`database_dir`."""
    from drake_grasp.objects import user_models

    return user_models.user_database_dir() if user_models.is_user_model(name) else database_dir()


def config_hash(mesh_sha256: str, params: PlannerParams = PlannerParams()) -> str:
    """Configuration hash of one model's grasp set: planner parameters and version, file version, mesh."""
    text = json.dumps({"planner": params.digest(), "planner_version": PLANNER_VERSION,
                       "database_version": DATABASE_VERSION, "mesh_sha256": mesh_sha256}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------------
# Deterministic npz


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An ``.npz`` archive of ``arrays`` (in the given order) whose bytes depend only on the arrays."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for key, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            info.create_system = 3
            zf.writestr(info, member.getvalue(), compresslevel=9)
    return buf.getvalue()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _dump(obj) -> bytes:
    return (json.dumps(obj, sort_keys=True, indent=2) + "\n").encode()


class _Lock:
    """Exclusive lock on ``out/.lock`` around manifest updates, so concurrent builds into one folder
    (e.g. two ``db build`` runs on different models) merge their entries instead of overwriting them."""

    def __init__(self, out: Path):
        self.path = out / ".lock"

    def __enter__(self):
        import fcntl

        self.f = open(self.path, "a")
        fcntl.flock(self.f, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        import fcntl

        fcntl.flock(self.f, fcntl.LOCK_UN)
        self.f.close()


# ---------------------------------------------------------------------------------------------------
# One model (runs on a worker)


def _arrays(name: str, planned, calibration: GraspCalibration) -> dict[str, np.ndarray]:
    q7 = planned.quality_perturbed.astype(np.float32)
    n = len(q7)
    return {
        "X": planned.X_OG.astype(np.float32),
        "width": planned.width.astype(np.float32),
        "confidence": robust_probability(q7, calibration).astype(np.float32).reshape(n),
        "source": np.full(n, name, dtype=f"<U{max(1, len(name))}"),
        "quality": q7[:, 0].copy(),
        "quality_perturbed": q7,
        "robust_quality": planned.robust_quality.astype(np.float32),
        "format_version": np.int64(_GRASPSET_FORMAT),
    }


def build_model(name: str, params: PlannerParams = PlannerParams(),
                calibration: GraspCalibration | None = None) -> dict:
    """Plan one model and serialise it (the unit of work sent to a dask worker).

    Returns
    -------
    dict
        ``model``, ``npz`` (bytes), ``entry`` (its manifest entry), ``timing`` {wall_s, cpu_s}.
    """
    from drake_grasp.objects.models import get_model

    calibration = calibration or load_grasp_calibration()
    model = get_model(name)
    wall, cpu = time.perf_counter(), time.process_time()
    planned = plan_grasps(model, params)
    timing = {"wall_s": round(time.perf_counter() - wall, 2), "cpu_s": round(time.process_time() - cpu, 2)}
    data = npz_bytes(_arrays(name, planned, calibration))
    sha = model.meta()["mesh"]["sha256"]
    stats = {k: v for k, v in planned.stats.items() if not k.startswith("time_")}
    entry = {
        "file": f"{name}.npz", "grasps": int(len(planned)), "positive": int((planned.robust_quality > 0).sum()),
        "config_hash": config_hash(sha, params), "mesh_sha256": sha, "calibration": calibration.digest(),
        "file_sha256": hashlib.sha256(data).hexdigest(), "symmetric": bool(model.symmetric), "stats": stats,
    }
    return {"model": name, "npz": data, "entry": entry, "timing": timing}


# ---------------------------------------------------------------------------------------------------
# Manifest and status


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return {}


def read_manifest(out_dir: Path | None = None) -> dict:
    """The manifest (``{}`` when nothing is built)."""
    return _read_json(Path(out_dir or database_dir()) / MANIFEST)


def _manifest_header(params: PlannerParams, calibration: GraspCalibration) -> dict:
    return {
        "format_version": DATABASE_VERSION, "planner_version": PLANNER_VERSION,
        "planner_params": params.to_dict(), "planner_digest": params.digest(),
        "calibration": {"source": Path(calibration.source).name if calibration.source else "",
                        "a": calibration.a, "m": calibration.m, "s": calibration.s,
                        "digest": calibration.digest()},
    }


def database_status(models: Iterable[str] | None = None, *, out_dir: Path | None = None,
                    params: PlannerParams = PlannerParams(),
                    calibration: GraspCalibration | None = None) -> list[dict]:
    """State of every model's grasp set.

    Returns
    -------
    list of dict
        One per model (sorted by name): ``model``, ``grasps`` (0 if not built), ``positive`` (grasps with
        a positive robust quality), ``config_hash`` (the current one), ``built_hash`` (the file's, or
        None), ``up_to_date`` (hash, calibration and file checksum match), ``needs`` ("" / "plan" /
        "relabel").
    """
    from drake_grasp.objects.models import load_database

    out = Path(out_dir or database_dir())
    calibration = calibration or load_grasp_calibration()
    database = load_database()
    if models is None:  # issue 16: by default the models whose grasps live in ``out`` (user or built-in)
        from drake_grasp.objects import user_models

        in_user = out.resolve() == user_models.user_database_dir().resolve()
        names = sorted(n for n in database if user_models.is_user_model(n) == in_user)
    else:
        names = sorted(models)
    entries = read_manifest(out).get("models", {})
    rows = []
    for name in names:
        current = config_hash(database[name].meta()["mesh"]["sha256"], params)
        entry = entries.get(name)
        path = out / f"{name}.npz"
        needs = "plan"
        if entry and entry.get("config_hash") == current and path.is_file():
            if hashlib.sha256(path.read_bytes()).hexdigest() != entry.get("file_sha256"):
                needs = "plan"
            elif entry.get("calibration") != calibration.digest():
                needs = "relabel"
            else:
                needs = ""
        rows.append({
            "model": name, "grasps": int(entry["grasps"]) if entry and path.is_file() else 0,
            "positive": int(entry.get("positive", 0)) if entry and path.is_file() else 0,
            "config_hash": current, "built_hash": entry.get("config_hash") if entry else None,
            "up_to_date": needs == "", "needs": needs,
        })
    return rows


def _relabel(name: str, out: Path, calibration: GraspCalibration, entry: dict) -> dict:
    """Recompute a built file's confidences for a new calibration (qualities unchanged)."""
    path = out / f"{name}.npz"
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    keys = ("X", "width", "confidence", "source", "quality", "quality_perturbed", "robust_quality", "format_version")
    arrays = {k: arrays[k] for k in keys}
    n = len(arrays["X"])
    arrays["confidence"] = robust_probability(arrays["quality_perturbed"], calibration).astype(np.float32).reshape(n)
    data = npz_bytes(arrays)
    _atomic_write(path, data)
    return {**entry, "calibration": calibration.digest(), "file_sha256": hashlib.sha256(data).hexdigest()}


# ---------------------------------------------------------------------------------------------------
# Build


def build_database(models: Sequence[str] | None = None, workers: int | None = 1, scheduler: str | None = None,
                   progress: bool = True, *, params: PlannerParams = PlannerParams(),
                   out_dir: Path | None = None, force: bool = False,
                   calibration: GraspCalibration | None = None) -> dict:
    """Build (or bring up to date) the grasp database.

    Parameters
    ----------
    models : names to build (default: every model of the object database).
    workers : local worker processes, as everywhere (:func:`drake_grasp.jobs.run_jobs`): ``<= 1`` (the
        default; None too) plans in this process without dask, ``> 1`` on a dask LocalCluster of that many
        single-threaded processes. Ignored with ``scheduler``.
    scheduler : address of an existing dask scheduler (``tcp://HOST:PORT``) to scale out; its workers
        need this package and the model database. Workers return the file bytes; this process writes them.
    progress : show a tqdm progress bar.
    params : planner parameters (they enter the configuration hash).
    out_dir : default ``models/database``.
    force : replan even up-to-date models.
    calibration : default the committed calibration (or the provisional curve).

    Returns
    -------
    dict
        ``built`` (names planned), ``relabelled``, ``skipped`` (up to date), ``timings`` {name: {wall_s, cpu_s}},
        ``out_dir``.
    """
    from drake_grasp.jobs import run_jobs

    if out_dir is None and models is not None:  # issue 16: user models' grasps go to the user database
        folders = {model_database_dir(n) for n in models}
        if len(folders) > 1:
            raise ValueError("these models mix built-in and user models, whose grasps live in different folders "
                             f"({', '.join(sorted(map(str, folders)))}); build them in two runs")
        out_dir = folders.pop() if folders else None
    out = Path(out_dir or database_dir())
    out.mkdir(parents=True, exist_ok=True)
    calibration = calibration or load_grasp_calibration()
    status = {r["model"]: r for r in database_status(models, out_dir=out, params=params, calibration=calibration)}
    names = sorted(status)
    todo = [n for n in names if force or status[n]["needs"] == "plan"]
    relabel = [n for n in names if not force and status[n]["needs"] == "relabel"]
    skipped = [n for n in names if n not in todo and n not in relabel]

    def commit(updates: dict[str, dict], timing: dict[str, dict]) -> None:
        """Merge entries into the manifest (and timings) on disk, under the folder's lock."""
        with _Lock(out):
            entries = dict(read_manifest(out).get("models", {}))
            entries.update(updates)
            timings = _read_json(out / TIMINGS)
            timings.update(timing)
            header = _manifest_header(params, calibration)
            _atomic_write(out / MANIFEST, _dump({**header, "models": dict(sorted(entries.items()))}))
            _atomic_write(out / TIMINGS, _dump(dict(sorted(timings.items()))))

    if relabel:
        entries = read_manifest(out).get("models", {})
        commit({name: _relabel(name, out, calibration, entries[name]) for name in relabel}, {})

    timings: dict[str, dict] = {}

    def accept(result: dict) -> None:
        name = result["model"]
        _atomic_write(out / result["entry"]["file"], result["npz"])
        timings[name] = result["timing"]
        commit({name: result["entry"]}, {name: result["timing"]})  # after every model: resumable

    # Each model is written and committed as it arrives (resumable); the manifest is the record of what
    # is done, so the runner keeps no results file.
    run_jobs(build_model, todo, key=str, kwargs={"params": params, "calibration": calibration},
             on_result=lambda name, result: accept(result), workers=1 if workers is None else workers,
             scheduler=scheduler, progress=progress, desc="grasp database")
    if not todo and not relabel and not (out / MANIFEST).is_file():
        commit({}, {})
    return {"built": todo, "relabelled": relabel, "skipped": skipped,
            "timings": {n: timings.get(n) for n in todo}, "out_dir": str(out)}


# ---------------------------------------------------------------------------------------------------
# Reading


@dc.dataclass(frozen=True, eq=False)
class ModelGrasps:
    """One model's stored grasps (float64 copies of the file's columns), by decreasing robust quality (the
    order does not change when a new calibration relabels the confidences)."""

    model: str
    X_OG: np.ndarray  # (N, 4, 4)
    width: np.ndarray  # (N,)
    confidence: np.ndarray  # (N,)
    quality: np.ndarray  # (N,)
    quality_perturbed: np.ndarray  # (N, 7)
    robust_quality: np.ndarray  # (N,)

    def __len__(self) -> int:
        return len(self.X_OG)

    def grasp_set(self):
        """As a :class:`~drake_grasp.core.GraspSet` in the model frame (source = the model name)."""
        from drake_grasp.core import GraspSet

        return GraspSet(self.X_OG, self.width, self.confidence, self.model)


_CACHE: dict[tuple[str, int], ModelGrasps] = {}


def load_model_grasps(name: str, out_dir: Path | None = None) -> ModelGrasps:
    """A model's stored grasps (cached by file and modification time).

    Raises
    ------
    FileNotFoundError
        If the model has not been built (``drake-grasp db build --models NAME``).
    """
    path = Path(out_dir or model_database_dir(name)) / f"{name}.npz"  # issue 16: a user model's own folder
    try:
        stamp = path.stat().st_mtime_ns
    except FileNotFoundError:
        raise FileNotFoundError(
            f"no grasp database entry for {name!r} at {path}; build it with `drake-grasp db build --models {name}`"
        ) from None
    key = (str(path), stamp)
    if key not in _CACHE:
        with np.load(path, allow_pickle=False) as z:
            X = z["X"].astype(np.float64)
            if len(X):  # float32 storage: restore exact rigidity
                U, _, Vt = np.linalg.svd(X[:, :3, :3])
                X[:, :3, :3] = U @ Vt
                X[:, 3] = [0.0, 0.0, 0.0, 1.0]
            _CACHE[key] = ModelGrasps(name, X, z["width"].astype(np.float64), z["confidence"].astype(np.float64),
                                      z["quality"].astype(np.float64), z["quality_perturbed"].astype(np.float64),
                                      z["robust_quality"].astype(np.float64))
    return _CACHE[key]
