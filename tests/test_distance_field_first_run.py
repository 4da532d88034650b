"""A first run's distance fields (issue 13): the near band computed in pieces gives the grid of one pass
over the whole band, and the default database's fields build in the background from the moment the
recognizer is built until its first evaluation needs them."""

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from drake_grasp.objects import models as object_models
from drake_grasp.recognition import distance_field as df
from drake_grasp.recognition import recognizer as rec
from drake_grasp.recognition.distance_field import DistanceFieldParams, build_distance_field

NAMES = ["can_tuna", "jar_jam", "cup_plastic", "bowl_small"]


def _plain_build(mesh: trimesh.Trimesh, params: DistanceFieldParams = DistanceFieldParams()) -> np.ndarray:
    """The field's grid computed the plain way: the far field from the distance transform, then the
    whole near band in one pass, then truncation and quantisation with temporaries."""
    h, trunc = params.cell_size, params.truncation
    lo, hi = np.asarray(mesh.bounds[0], float), np.asarray(mesh.bounds[1], float)
    origin = lo - np.array([trunc, trunc, params.below_cells * h])
    shape = np.ceil((hi + trunc - origin) / h).astype(int) + 1
    points, face_ids = df._surface_candidates(mesh, params)
    cells = np.clip(np.round((points - origin) / h).astype(np.intp), 0, shape - 1)
    occupied = np.ones(shape, bool)
    occupied[tuple(cells.T)] = False
    owner = np.full(shape, -1, np.int32)
    owner[tuple(cells.T)] = np.arange(len(points), dtype=np.int32)
    nearest_cell = ndimage.distance_transform_edt(occupied, return_distances=False, return_indices=True)
    src = owner[tuple(nearest_cell)]
    centres = np.stack(np.meshgrid(*[origin[i] + h * np.arange(shape[i]) for i in range(3)], indexing="ij"), -1)
    dist = np.linalg.norm(points[src] - centres, axis=-1)
    band = np.flatnonzero(dist.ravel() < params.exact_band)
    p_band = centres.reshape(-1, 3)[band]
    k = min(params.candidates, len(points))
    _, nearest = cKDTree(points).query(p_band, k=k)
    tris = face_ids[nearest.reshape(len(p_band), k)]
    exact = np.full(len(p_band), np.inf)
    for j in range(k):  # every candidate triangle (duplicates only repeat a distance)
        closest = trimesh.triangles.closest_point(mesh.triangles[tris[:, j]], p_band)
        exact = np.minimum(exact, np.linalg.norm(closest - p_band, axis=1))
    flat = dist.reshape(-1)
    flat[band] = np.minimum(flat[band], exact)
    return np.round(np.minimum(dist, trunc) / trunc * df._QMAX).astype(np.uint8)


def _meshes():
    box = trimesh.creation.box(extents=(0.06, 0.04, 0.09))
    box.apply_translation([0, 0, 0.045])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    ball.apply_translation([0, 0, 0.03])
    return {"box": box, "ball": ball, "can_tuna": object_models.get_model("can_tuna").load_mesh()}


@pytest.mark.parametrize("piece", [7, 1000, None])
def test_the_near_band_in_pieces_gives_the_plain_grid(monkeypatch, piece):
    """Whatever the piece size (None: the default), the grid is bit for bit the one-pass computation's."""
    if piece is not None:
        monkeypatch.setattr(df, "_BAND_PIECE", piece)
    for name, mesh in _meshes().items():
        field = build_distance_field(mesh, name=name)
        assert field.grid.dtype == np.uint8
        np.testing.assert_array_equal(field.grid, _plain_build(mesh), err_msg=name)


@pytest.fixture
def small_default_database(tmp_path, monkeypatch):
    """The recognizer's default database made of NAMES, with an empty field cache."""
    models = {n: object_models.get_model(n) for n in NAMES}
    monkeypatch.setattr(object_models, "load_database", lambda *a, **k: dict(models))
    monkeypatch.setenv("DRAKE_GRASP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("DRAKE_GRASP_FIELD_WORKERS", "2")
    rec._DEFAULTS.clear()
    df._PENDING.clear()
    yield models
    rec._DEFAULTS.clear()
    df._PENDING.clear()


def test_the_recognizer_builds_its_fields_in_the_background_and_loads_them_when_first_needed(
        small_default_database, monkeypatch):
    models = small_default_database
    started, built_here = [], []
    real_build, real_load = df.FieldBuild, df.load_or_build_field

    def counting_load(*a, **k):  # fields built in this process
        field, built = real_load(*a, **k)
        if built:
            built_here.append(a[0])
        return field, built

    monkeypatch.setattr(df, "FieldBuild", lambda *a, **k: started.append(sorted(a[0])) or real_build(*a, **k))
    monkeypatch.setattr(df, "load_or_build_field", counting_load)

    recognizer = rec.ObjectRecognizer()
    # Built: the workers were started for every missing field, nothing is loaded yet.
    assert started == [sorted(NAMES)]
    assert recognizer._database is None and len(df._PENDING) == 1
    # First use: the pending build is waited for and its fields loaded, none built again or in-process.
    database = recognizer.database
    assert database.names == tuple(sorted(NAMES)) and not df._PENDING
    assert started == [sorted(NAMES)] and built_here == []
    for n in NAMES:
        want = build_distance_field(models[n].load_mesh(), name=n)
        np.testing.assert_array_equal(database.bank.field(n).grid, want.grid)
        np.testing.assert_array_equal(database.bank.field(n).origin, want.origin)
    # Loaded in this process: another recognizer takes it from memory, at once, and starts nothing.
    same = rec.ObjectRecognizer()
    assert same._database is database and started == [sorted(NAMES)] and not df._PENDING
    # Everything cached now: a second recognizer starts no worker.
    rec._DEFAULTS.clear()
    again = rec.ObjectRecognizer(exclude=["jar_jam"])
    assert started == [sorted(NAMES)] and not df._PENDING
    np.testing.assert_array_equal(again.database.bank.data, database.bank.data)


def test_a_bad_exclude_fails_when_the_recognizer_is_built_and_starts_nothing(small_default_database, monkeypatch):
    started = []
    monkeypatch.setattr(df, "FieldBuild", lambda *a, **k: started.append(a[0]))
    with pytest.raises(object_models.UnknownModelError):
        rec.ObjectRecognizer(exclude=["no_such_model"])
    with pytest.raises(rec.EmptyDatabaseError):
        rec.ObjectRecognizer(exclude=NAMES)
    assert started == [] and not df._PENDING


def test_load_bank_waits_for_a_started_build_instead_of_building_again(tmp_path, monkeypatch):
    """start_field_build returns at once; the next load_bank of that cache takes its fields."""
    monkeypatch.setenv("DRAKE_GRASP_FIELD_WORKERS", "2")
    models = {n: object_models.get_model(n) for n in NAMES}
    build = df.start_field_build(models, cache=tmp_path)
    assert build is not None and sorted(j[0] for j in build.jobs) == sorted(NAMES)
    assert df.start_field_build(models, cache=tmp_path) is None  # one build per cache at a time
    calls = []
    monkeypatch.setattr(df, "FieldBuild", lambda *a, **k: calls.append(a[0]))
    bank, built = df.load_bank(models, cache=tmp_path)
    assert sorted(built) == sorted(NAMES) and calls == [] and not df._PENDING
    assert sorted(build.built) == sorted(NAMES)  # each field built once, by one worker
    for n in NAMES:
        np.testing.assert_array_equal(bank.field(n).grid, build_distance_field(models[n].load_mesh()).grid)
    assert df.start_field_build(models, cache=tmp_path) is None  # all cached: nothing to start


def test_workers_run_this_drake_grasp_even_from_inside_another_checkout(tmp_path, monkeypatch):
    """Started from a folder holding another ``drake_grasp`` (say the main checkout while running a
    worktree's code), the workers still import this one: no worker fails, none is left to this process."""
    import warnings

    other = tmp_path / "other_checkout"
    (other / "drake_grasp").mkdir(parents=True)
    (other / "drake_grasp" / "__init__.py").write_text("raise ImportError('the other checkout was imported')\n")
    monkeypatch.chdir(other)
    monkeypatch.setenv("DRAKE_GRASP_FIELD_WORKERS", "2")
    models = {n: object_models.get_model(n) for n in NAMES}
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a failed worker warns
        build = df.start_field_build(models, cache=tmp_path / "cache")
        _, built = df.load_bank(models, cache=tmp_path / "cache")
    assert sorted(build.built) == sorted(NAMES) and sorted(built) == sorted(NAMES)


def _with_a_broken_mesh(tmp_path):
    """NAMES and a model whose mesh file is not a mesh (its field cannot be built anywhere)."""
    import dataclasses

    models = {n: object_models.get_model(n) for n in NAMES}
    folder = tmp_path / "broken"
    folder.mkdir()
    (folder / "broken.obj").write_text("this is not a mesh\n")
    models["broken"] = dataclasses.replace(models["can_tuna"], name="broken", directory=folder)
    return models


def test_a_failed_worker_names_its_field_and_no_second_set_of_workers_is_started(tmp_path, monkeypatch):
    monkeypatch.setenv("DRAKE_GRASP_FIELD_WORKERS", "2")
    df._PENDING.clear()
    models = _with_a_broken_mesh(tmp_path)
    build = df.start_field_build(models, cache=tmp_path / "cache")
    assert build is not None and len(build.jobs) == len(models)
    started = []
    monkeypatch.setattr(df, "FieldBuild", lambda *a, **k: started.append(sorted(a[0])))
    with pytest.warns(RuntimeWarning, match="while building the field of 'broken'"):
        with pytest.raises(ValueError):  # the build in this process then raises the real error
            df.load_bank(models, cache=tmp_path / "cache")
    assert build.failed and started == [] and not df._PENDING
    assert sorted(build.built) == sorted(NAMES)  # the other worker went on with the queue


def test_an_interrupted_wait_stops_the_workers(tmp_path, monkeypatch):
    import time

    monkeypatch.setenv("DRAKE_GRASP_FIELD_WORKERS", "2")
    models = {n: object_models.get_model(n) for n in NAMES}
    build = df.FieldBuild(models, {n: df.mesh_file_sha256(m.mesh_path) for n, m in models.items()},
                          DistanceFieldParams(), tmp_path / "cache", 2)
    assert len(build._procs) == 2

    def interrupted(timeout=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(build._lock, "wait", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build.wait()
    deadline = time.monotonic() + 10
    while any(p.poll() is None for p in build._procs) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(p.poll() is not None for p in build._procs)
    assert all(p.returncode < 0 for p in build._procs)  # killed, not finished (4 fields take seconds)
