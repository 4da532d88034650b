"""Your own objects in the model database (issue 16): add, list and remove user models.

A user model is recognised and grasped like the 87 built-in models. It lives in the user database, the
folder :func:`drake_grasp.paths.user_models_dir` (``$DRAKE_GRASP_USER_MODELS``, by default a per-user
data folder such as ``~/.local/share/drake_grasp/models``), laid out like the built-in ``models/``::

    objects/<name>/<name>.obj    the repaired mesh in metres, object frame O (footprint centred on
                                 x = y = 0, lowest point at z = 0, z up), as the built-in models
    objects/<name>/<name>.sdf    SDFormat model (mass and inertia from the mesh)
    objects/<name>/meta.json     class, symmetry, dimensions, repairs, source file and its SHA-256
    database/<name>.npz          offline grasps (a :mod:`drake_grasp.planning.grasp_database` file)
    database/manifest.json       what was planned, with which configuration
    .lock                        serialises :func:`add_user_model` / :func:`remove_user_model`

Its distance field goes to the recognition cache (``paths.cache_dir()/distance_fields``, keyed by the
mesh's hash) like the built-in models'. The built-in database is never written: a user model cannot
take a built-in model's name, and :func:`drake_grasp.objects.models.load_database` lists the built-in
models first and never lets a user model shadow one.

Everything that reads the database sees both: ``load_database()`` / ``get_model()`` (with the default
root), recognition's ``default_database()``, ``grasp_database.load_model_grasps`` and
:mod:`drake_grasp.planning.database`. The calibrations' training set (``train_set()``) stays built-in only.

API::

    add_user_model(mesh, name, object_class, symmetric=False, scale=1.0, up_axis="z", workers=1) -> ObjectModel
    remove_user_model(name) -> list[Path]          # what was deleted
    list_user_models() -> list[ObjectModel]
    describe_user_models() -> list[dict]           # a table for ``models list --user`` (grasp counts too)
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import math
import os
import re
import shutil
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from drake_grasp import paths
from drake_grasp.objects.models import (
    CLASSES,
    GRIPPER_MAX_OPENING,
    META_NAME,
    ModelDatabaseError,
    ObjectModel,
    UnknownModelError,
    get_model,
    load_database,
)
from drake_grasp.objects.user_mesh import (
    _UP_AXES,
    MeshLoadError,
    prepare_user_mesh,
    sanitize_name,
)

OBJECTS = "objects"
DATABASE = "database"
#: Class of an object that fits none of the built-in classes.
OTHER_CLASS = "other"
#: Accepted classes: the built-in ones and :data:`OTHER_CLASS`.
USER_CLASSES = tuple(sorted(CLASSES)) + (OTHER_CLASS,)
#: A model name: a letter, then letters, digits, '_' or '-' (a safe folder and file name everywhere).
NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,63}")


class UserModelError(ValueError):
    """A user model cannot be added or removed (bad name or class, name taken, read-only built-in model)."""


class UnknownUserModelError(UnknownModelError):
    """No user model of that name (a :class:`~drake_grasp.objects.models.UnknownModelError`, so a KeyError);
    the message lists the closest user models."""

    def __init__(self, name: str, known):
        super().__init__(name, known)
        known = sorted(known)
        if self.suggestions:
            hint = "did you mean " + ", ".join(repr(s) for s in self.suggestions) + "?"
        elif known:
            hint = "the user models are " + ", ".join(known[:10]) + (", ..." if len(known) > 10 else "")
        else:
            hint = "there are no user models"
        self.message = f"no user model named {name!r} in {user_objects_dir()}; {hint}"
        self.args = (self.message,)


class UserModelWarning(UserWarning):
    """Something about the user database worth knowing (a broken folder skipped, no good grasp found)."""


# ---------------------------------------------------------------------------------------------------
# Folders


def user_models_dir() -> Path:
    """Root of the user database (:func:`drake_grasp.paths.user_models_dir`)."""
    return paths.user_models_dir()


def user_objects_dir() -> Path:
    """``objects/`` of the user database: one folder per model."""
    return user_models_dir() / OBJECTS


def user_database_dir() -> Path:
    """``database/`` of the user database: the user models' offline grasps."""
    return user_models_dir() / DATABASE


def _builtin_names() -> set[str]:
    try:
        return set(load_database(include_user=False))
    except FileNotFoundError:  # no built-in database (e.g. before its first generation)
        return set()


# ---------------------------------------------------------------------------------------------------
# Loading


def user_database_stamp() -> tuple:
    """Hashable state of the user database (folder, model folders and their meta.json times): the
    caches of the user models (here and in recognition's ``default_database``) are keyed by it."""
    root = os.path.abspath(user_objects_dir())
    entries = []
    try:
        with os.scandir(root) as it:
            children = sorted((e.name, e.path) for e in it if not e.name.startswith(".") and e.is_dir())
    except (FileNotFoundError, NotADirectoryError):  # no user model yet
        children = []
    for name, path in children:  # (dot folders are the staging folders of an add under way)
        try:
            stamp = os.stat(os.path.join(path, META_NAME)).st_mtime_ns
        except FileNotFoundError:
            stamp = -1
        entries.append((name, stamp))
    return (root, tuple(entries))


@functools.lru_cache(maxsize=8)
def _load_user_cached(stamp: tuple) -> dict[str, ObjectModel]:
    root, entries = stamp
    models: dict[str, ObjectModel] = {}
    for name, _ in entries:
        directory = Path(root) / name
        try:
            if not NAME_PATTERN.fullmatch(name):
                raise ModelDatabaseError(f"{directory}: {name!r} is not a valid model name")
            model = ObjectModel.from_directory(directory)
            if model.name != name:
                raise ModelDatabaseError(f"{directory / META_NAME}: names model {model.name!r}, its folder is {name!r}")
        except ModelDatabaseError as exc:
            warnings.warn(f"skipping the broken user model folder {directory}: {exc} "
                          f"(delete it, or `drake-grasp models remove {name}`)", UserModelWarning, stacklevel=4)
            continue
        models[name] = model
    return models


def load_user_database() -> dict[str, ObjectModel]:
    """The user's models by name, sorted (cached; reloaded when a model is added or removed).

    Broken folders are skipped with a :class:`UserModelWarning`. Built-in names are not filtered here:
    :func:`~drake_grasp.objects.models.load_database` keeps the built-in model.
    """
    return dict(_load_user_cached(user_database_stamp()))


load_user_database.cache_clear = _load_user_cached.cache_clear  # type: ignore[attr-defined]


def is_user_model(name: str) -> bool:
    """Whether ``name`` is a user model (a folder in the user database and not a built-in name)."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        return False
    if not (user_objects_dir() / name / META_NAME).is_file():  # cheap: no user model, no database read
        return False
    return name not in _builtin_names()


def list_user_models() -> list[ObjectModel]:
    """The user's models (those that no built-in model shadows), sorted by name."""
    builtin = _builtin_names()
    return [m for n, m in sorted(load_user_database().items()) if n not in builtin]


def describe_user_models() -> list[dict[str, Any]]:
    """One row per user model: ``name``, ``object_class``, ``symmetric``, ``dimensions`` (m), ``mass``
    (kg), ``grasps`` and ``positive`` (0 if not planned), ``source`` (the mesh file it came from),
    ``repairs`` (what was done to the mesh) and ``directory``."""
    from drake_grasp.planning.grasp_database import read_manifest

    entries = read_manifest(user_database_dir()).get("models", {})
    rows = []
    for m in list_user_models():
        meta = m.meta()
        entry = entries.get(m.name) or {}
        built = (user_database_dir() / f"{m.name}.npz").is_file()
        rows.append({
            "name": m.name, "object_class": m.object_class, "symmetric": m.symmetric,
            "dimensions": [round(d, 4) for d in m.dimensions], "mass": round(m.mass, 4),
            "grasps": int(entry.get("grasps", 0)) if built else 0,
            "positive": int(entry.get("positive", 0)) if built else 0,
            "source": (meta.get("source") or {}).get("file", ""), "repairs": list(meta.get("repairs", [])),
            "directory": str(m.directory),
        })
    return rows


# ---------------------------------------------------------------------------------------------------
# Validation


def validate_name(name: str) -> str:
    """``name`` if it can be a new user model's name, else :class:`UserModelError` saying why."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or sanitize_name(name) != name:
        suggestion = sanitize_name(str(name))[:64] if isinstance(name, str) else "my_object"
        raise UserModelError(
            f"invalid model name {name!r}: use a letter followed by up to 63 letters, digits, '_' or '-' "
            f"(it names a folder and files), e.g. {suggestion!r}")
    builtin = _builtin_names()
    clash = [b for b in builtin if b.lower() == name.lower()]
    if clash:
        raise UserModelError(
            f"{name!r} is the name of a built-in model ({clash[0]}); the built-in models are read-only: "
            "choose another name")
    existing = user_objects_dir() / name
    if existing.exists():
        raise UserModelError(
            f"a user model named {name!r} already exists ({existing}); remove it first "
            f"(`drake-grasp models remove {name}`) or choose another name")
    return name


def validate_class(object_class: str) -> str:
    """``object_class`` if it is one of :data:`USER_CLASSES`, else :class:`UserModelError`."""
    if object_class in USER_CLASSES:
        return object_class
    close = difflib.get_close_matches(str(object_class), USER_CLASSES, n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(repr(c) for c in close)}? " if close else ""
    raise UserModelError(f"unknown object class {object_class!r}; {hint}use one of {', '.join(USER_CLASSES)} "
                         f"({OTHER_CLASS!r} for anything else)")


def _validate_options(scale: float, up_axis: str, symmetric, workers, density) -> None:
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and scale > 0):
        raise UserModelError(f"scale must be a positive number (0.001 for a mesh in millimetres), got {scale!r}")
    if up_axis not in _UP_AXES:
        raise UserModelError(f"up_axis must be one of {', '.join(sorted(_UP_AXES))}, got {up_axis!r}")
    if symmetric is not None and not isinstance(symmetric, bool):
        raise UserModelError(f"symmetric must be True, False or None (detect), got {symmetric!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)):
        raise UserModelError(f"workers must be an integer, got {workers!r}")
    if density is not None and (isinstance(density, bool) or not isinstance(density, (int, float))
                                or not (math.isfinite(density) and density > 0)):
        raise UserModelError(f"density must be a positive number of kg/m^3, got {density!r}")


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """Exclusive lock on ``root/.lock`` (two adds or removes never interleave)."""
    import fcntl

    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _check_loads_in_drake(model: ObjectModel) -> None:
    """Parse the SDF into a plant with a scene graph (the mesh's visual and hydroelastic collision), or
    :class:`MeshLoadError` with Drake's message."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.systems.framework import DiagramBuilder

    try:
        builder = DiagramBuilder()
        plant, _ = AddMultibodyPlantSceneGraph(builder, 0.0)
        Parser(plant).AddModels(str(model.sdf_path))
        plant.Finalize()
    except Exception as exc:  # Drake raises RuntimeError with the parser's or geometry's message
        raise MeshLoadError(f"{model.sdf_path}: Drake cannot load the prepared model ({exc})") from exc


def _forget(name: str) -> None:
    """Drop per-model caches of modules already loaded that are keyed by the name only (a model removed
    and added again under the same name must not come back from them)."""
    import sys

    load_user_database.cache_clear()
    planning = sys.modules.get("drake_grasp.planning.database")
    if planning is not None:
        planning._model.cache_clear()
        planning.quality_evaluator.cache_clear()


def _remove_files(name: str, mesh_sha256: str | None) -> list[Path]:
    """Delete a user model's folder, grasps (and manifest entry) and cached distance fields."""
    from drake_grasp.planning import grasp_database as gdb

    removed: list[Path] = []
    folder = user_objects_dir() / name
    if folder.exists():
        shutil.rmtree(folder)
        removed.append(folder)
    db = user_database_dir()
    npz = db / f"{name}.npz"
    if npz.exists():
        npz.unlink()
        removed.append(npz)
    if db.is_dir():
        with gdb._Lock(db):
            for file in (gdb.MANIFEST, gdb.TIMINGS):
                data = gdb._read_json(db / file)
                table = data.get("models", {}) if file == gdb.MANIFEST else data
                if name in table:
                    del table[name]
                    gdb._atomic_write(db / file, gdb._dump(data))
    if mesh_sha256:
        from drake_grasp.recognition.distance_field import field_cache_dir

        for path in sorted(field_cache_dir().glob(f"{name}-{mesh_sha256[:16]}-*")):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


# ---------------------------------------------------------------------------------------------------
# Add and remove


def add_user_model(
    mesh_path: Path | str,
    name: str,
    object_class: str,
    *,
    symmetric: bool | None = False,
    scale: float = 1.0,
    up_axis: str = "z",
    workers: int | None = 1,
    scheduler: str | None = None,
    density: float | None = None,
    params=None,
    progress: bool = False,
) -> ObjectModel:
    """Add the mesh file ``mesh_path`` to the user database as model ``name`` and plan its grasps.

    Steps: validate the name, class and options; repair the mesh and move it into the object frame
    (:func:`drake_grasp.objects.user_mesh.prepare_user_mesh`: merge duplicate vertices, fix the winding,
    fill holes, as a last resort its convex hull; a :class:`~drake_grasp.objects.user_mesh.UserMeshWarning`
    says what was done); write ``<name>.obj``, ``<name>.sdf`` and ``meta.json`` into
    ``objects/<name>/`` (staged, then renamed into place); check that Drake loads it; build its distance
    field (recognition cache); plan its offline grasps into ``database/`` with the grasp database's
    planner (:func:`drake_grasp.planning.grasp_database.build_database`). If any step fails, nothing is
    left behind.

    Parameters
    ----------
    mesh_path : OBJ, STL, PLY, OFF, glTF or GLB file.
    name : the new model's name (a letter, then letters, digits, '_' or '-'; not a built-in or existing
        user model's name).
    object_class : one of :data:`USER_CLASSES` (the built-in classes, or ``"other"``).
    symmetric : whether the object is rotationally symmetric about its vertical axis (the planner and the
        recognizer then ignore yaw); None detects it from the mesh.
    scale : multiplies the file's coordinates (``0.001`` for millimetres).
    up_axis : the file's axis pointing up: ``"z"`` (default), ``"y"`` (rotated y-up to z-up) or ``"x"``.
    workers, scheduler : as everywhere (:func:`drake_grasp.jobs.run_jobs`): ``<= 1`` plans here, ``> 1`` on
        a dask LocalCluster, ``scheduler`` on an existing dask cluster (whose workers must see the same
        ``DRAKE_GRASP_USER_MODELS`` folder).
    density : effective density (kg/m^3); default that of a solid user object, capped at 1 kg
        (:func:`~drake_grasp.objects.user_mesh.prepare_user_mesh`).
    params : :class:`~drake_grasp.planning.offline.PlannerParams` (default the database's); smaller ones
        plan faster (tests).
    progress : show the planner's progress bar.

    Returns
    -------
    ObjectModel
        The new model (``get_model(name)`` returns the same).

    Raises
    ------
    UserModelError
        Invalid or taken name, built-in name, unknown class, bad option.
    MeshLoadError
        A file that cannot be made into a usable model (missing, unreadable, empty, flat, NaN, absurd
        size, or not loadable by Drake); the message names the file and the problem.
    """
    from drake_grasp.planning import grasp_database as gdb
    from drake_grasp.planning.offline import PlannerParams
    from drake_grasp.recognition.distance_field import load_or_build_field

    _validate_options(scale, up_axis, symmetric, workers, density)
    object_class = validate_class(object_class)
    validate_name(name)
    mesh_path = Path(mesh_path)
    params = PlannerParams() if params is None else params
    root = user_models_dir()
    with contextlib.suppress(FileNotFoundError):
        if root.resolve() == paths.models_dir().resolve():
            raise UserModelError(f"DRAKE_GRASP_USER_MODELS ({root}) is the built-in model database, which is read-only; "
                                 "point it at another folder")
    with _locked(root):
        validate_name(name)  # again under the lock: another process may have just added it
        objects = user_objects_dir()
        objects.mkdir(parents=True, exist_ok=True)
        staging = objects / f".{name}.{os.getpid()}.staging"
        target = objects / name
        shutil.rmtree(staging, ignore_errors=True)
        try:
            staged = prepare_user_mesh(mesh_path, name, staging, scale=scale, up_axis=up_axis, density=density,
                                       symmetric=symmetric, object_class=object_class)
            _check_loads_in_drake(staged)
            os.replace(staging, target)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        sha = None
        try:
            model = ObjectModel.from_directory(target)
            sha = model.meta()["mesh"]["sha256"]
            load_or_build_field(name, model.mesh_path, mesh_loader=model.load_mesh)
            t0 = time.perf_counter()
            gdb.build_database([name], workers=workers, scheduler=scheduler, progress=progress, params=params,
                               out_dir=user_database_dir(), force=True)
            entry = gdb.read_manifest(user_database_dir()).get("models", {}).get(name, {})
        except BaseException:
            _remove_files(name, sha)
            _forget(name)
            raise
        _forget(name)
    if not entry.get("positive", 0):
        warnings.warn(
            f"{name}: the planner found no grasp with a positive robust quality in {time.perf_counter() - t0:.0f} s "
            f"(is the object wider than the gripper's {GRIPPER_MAX_OPENING * 100:.0f} cm opening everywhere?); it will be recognised "
            "but the database planner has nothing to offer for it", UserModelWarning, stacklevel=2)
    return get_model(name)


def remove_user_model(name: str) -> list[Path]:
    """Delete a user model: its folder, its grasps (and manifest entry) and its cached distance fields.

    Returns the paths deleted.

    Raises
    ------
    UserModelError
        ``name`` is a built-in model (read-only).
    UnknownUserModelError
        No user model of that name (a KeyError; the message lists the closest user models).
    """
    if isinstance(name, str) and name in _builtin_names():
        raise UserModelError(f"{name!r} is a built-in model; the built-in models are read-only and cannot be removed")
    root = user_models_dir()
    folder = user_objects_dir() / name if isinstance(name, str) and NAME_PATTERN.fullmatch(name) else None
    if folder is None or not folder.is_dir():
        raise UnknownUserModelError(str(name), [p.name for p in _user_folders()]) from None
    with _locked(root):
        try:
            sha = ObjectModel.from_directory(folder).meta()["mesh"]["sha256"]
        except (ModelDatabaseError, KeyError, TypeError):  # a broken folder is removed all the same
            sha = None
        removed = _remove_files(name, sha)
    _forget(name)
    return removed


def _user_folders() -> list[Path]:
    try:
        return sorted(p for p in user_objects_dir().iterdir() if p.is_dir() and not p.name.startswith("."))
    except (FileNotFoundError, NotADirectoryError):
        return []
