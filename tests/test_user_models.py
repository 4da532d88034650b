"""Your own objects in the database (issue 16): add_user_model / remove_user_model / list_user_models.

The user database and the caches live in tmp folders (``DRAKE_GRASP_USER_MODELS``, ``DRAKE_GRASP_CACHE``);
the built-in models' distance fields are linked from the real cache so recognition does not rebuild them.
Grasps are planned with a reduced planner (:data:`SMALL`, ~2 s a model instead of ~20 s).
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from drake_grasp import paths
from drake_grasp.calibration.recognition import synthetic_view_cluster
from drake_grasp.curves import RECOGNITION_FALLBACK
from drake_grasp.objects import models as om
from drake_grasp.objects import user_models as um
from drake_grasp.objects.user_mesh import MeshLoadError, UserMeshWarning
from drake_grasp.planning import database as pdb
from drake_grasp.planning import grasp_database as gdb
from drake_grasp.planning.offline import PlannerParams
from drake_grasp.recognition import recognizer
from drake_grasp.recognition.distance_field import field_cache_dir

SMALL = PlannerParams(n_surface=60, n_robust=60, n_refine=15, refine_rounds=1, refine_proposals=1,
                      min_grasps=10, max_grasps=40, max_rounds=1)
TABLE_Z = 0.72
SCAN, LBLOCK = "scan_cylinder", "l_block"
# Built-in models like the two user objects (slim cans and bottles, tall narrow boxes) and a few others.
NEIGHBOURS = ["can_energy_slim", "can_soda_sleek", "can_tallboy", "can_soda", "can_tomato_paste",
              "bottle_sauce_small", "bottle_soy", "vase_cylinder", "tumbler_highball", "cup_tall",
              "box_sugar", "box_butter", "box_tea", "box_tissue", "box_cereal_small", "mug_classic"]


# ---------------------------------------------------------------------------------------------------
# Test meshes, written with trimesh


def write_scanned_cylinder(path: Path, radius: float = 0.022, height: float = 0.17) -> Path:
    """A slim cylinder as a scanner writes it: a triangle soup (every face with its own copies of its
    corners: duplicate vertices), two holes in the side, in an arbitrary scanner frame (metres, z up).

    (Today the repair merges the vertices, cannot fill these many-triangle holes with trimesh and falls
    back to the convex hull, exact for a cylinder; the tests hold for a repair that fills them too.)"""
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=40)
    centre = np.array([0.3, -0.2, 0.5])
    mesh.apply_translation(centre)
    c = mesh.triangles_center - centre
    on_side = np.abs(np.hypot(c[:, 0], c[:, 1]) - radius) < 1e-3
    angle = np.arctan2(c[:, 1], c[:, 0])
    hole = on_side & (np.abs(angle - 1.0) < 0.35) & (np.abs(c[:, 2]) < 0.03)
    hole |= on_side & (np.abs(angle + 2.0) < 0.3) & (np.abs(c[:, 2] - 0.05) < 0.02)
    kept = np.asarray(mesh.faces)[~hole]
    soup = trimesh.Trimesh(np.asarray(mesh.vertices)[kept.reshape(-1)], np.arange(kept.size).reshape(-1, 3),
                           process=False)
    assert hole.sum() >= 4 and not soup.is_watertight
    assert len(soup.vertices) == 3 * len(soup.faces)  # duplicates
    soup.export(path)
    return path


def write_l_block_mm_y_up(path: Path, height_mm: float = 100.0) -> Path:
    """An L-shaped block (not convex) in millimetres with y up: an L of 60 x 90 mm (25 mm thick arms) in
    the file's x-z plane, extruded 100 mm along +y, away from the origin."""
    poly = np.array([[0, 0], [60, 0], [60, 25], [25, 25], [25, 90], [0, 90]], float)  # (x, z)
    n = len(poly)
    bottom = np.column_stack([poly[:, 0], np.zeros(n), poly[:, 1]])
    vertices = np.vstack([bottom, bottom + [0.0, height_mm, 0.0]]) + [-200.0, 35.0, 80.0]
    fan = [(0, i, i + 1) for i in range(1, n - 1)]  # the L is star-shaped from its corner vertex 0
    faces = [(a, c, b) for a, b, c in fan] + [(a + n, b + n, c + n) for a, b, c in fan]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, j + n), (i, j + n, i + n)]
    mesh = trimesh.Trimesh(vertices, np.array(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    assert mesh.is_watertight and mesh.is_winding_consistent
    mesh.export(path)
    return path


# ---------------------------------------------------------------------------------------------------
# Fixtures


def _clear_caches():
    om.load_database.cache_clear()
    um.load_user_database.cache_clear()
    recognizer._DEFAULTS.clear()
    pdb._model.cache_clear()
    pdb.quality_evaluator.cache_clear()


def _link_builtin_fields(cache: Path) -> None:
    """Symlink the real cache's distance fields into ``cache`` (read only; a rebuild replaces the link)."""
    real = paths.cache_dir() / "distance_fields"
    target = cache / "distance_fields"
    target.mkdir(parents=True, exist_ok=True)
    if real.is_dir():
        for f in real.iterdir():
            if f.suffix in (".npy", ".json") and not (target / f.name).exists():
                (target / f.name).symlink_to(f)


def _builtin_digest() -> dict[str, str]:
    """SHA-256 of every file of the built-in object and grasp databases."""
    out = {}
    for folder in (paths.objects_dir(), gdb.database_dir()):
        for p in sorted(folder.rglob("*")):
            if p.is_file() and p.name != ".lock":
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _point_env(mp: pytest.MonkeyPatch, root: Path) -> None:
    _link_builtin_fields(root / "cache")  # before the override: paths.cache_dir() is still the real one
    mp.setenv("DRAKE_GRASP_USER_MODELS", str(root / "user"))
    mp.setenv("DRAKE_GRASP_CACHE", str(root / "cache"))
    _clear_caches()


@pytest.fixture(scope="module")
def user_db(tmp_path_factory):
    """A user database with the scanned cylinder and the L block (millimetres, y up) added."""
    root = tmp_path_factory.mktemp("user_db")
    before = _builtin_digest()
    with pytest.MonkeyPatch.context() as mp:
        _point_env(mp, root)
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            scan = um.add_user_model(write_scanned_cylinder(root / "scan.ply"), SCAN, "can", symmetric=True,
                                     params=SMALL)
        lblock = um.add_user_model(write_l_block_mm_y_up(root / "l_block.stl"), LBLOCK, "other", scale=0.001,
                                   up_axis="y", params=SMALL)
        yield {"root": root, "scan": scan, "lblock": lblock, "before": before,
               "scan_warnings": [str(w.message) for w in record if issubclass(w.category, UserMeshWarning)]}
    _clear_caches()


@pytest.fixture
def fresh_env(tmp_path, monkeypatch):
    """An empty user database of this test's own."""
    _point_env(monkeypatch, tmp_path)
    yield tmp_path / "user"
    _clear_caches()


# ---------------------------------------------------------------------------------------------------
# Adding: files, frame, database listing


def _check_object_frame(mesh: trimesh.Trimesh) -> None:
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    v = np.asarray(mesh.vertices)
    assert abs(v[:, 2].min()) < 1e-9
    foot = v[v[:, 2] <= max(1e-3, 0.02 * v[:, 2].max())]
    np.testing.assert_allclose(0.5 * (foot[:, :2].min(axis=0) + foot[:, :2].max(axis=0)), 0.0, atol=1e-6)


def test_scanned_mesh_is_repaired_written_and_listed(user_db):
    model = user_db["scan"]
    user = Path(os.environ["DRAKE_GRASP_USER_MODELS"])
    assert model.directory == user / "objects" / SCAN
    for f in (f"{SCAN}.obj", f"{SCAN}.sdf", "meta.json"):
        assert (model.directory / f).is_file()
    assert (user / "database" / f"{SCAN}.npz").is_file() and (user / "database" / "manifest.json").is_file()
    mesh = model.load_mesh()
    _check_object_frame(mesh)
    meta = model.meta()
    assert meta["object_class"] == "can" and meta["symmetric"] and meta["source"]["file"] == "scan.ply"
    assert meta["repairs"][0].startswith("merged duplicate vertices")
    assert user_db["scan_warnings"], "the repair is reported"
    np.testing.assert_allclose(model.dimensions, (0.044, 0.044, 0.17), atol=5e-4)
    assert mesh.volume == pytest.approx(math.pi * 0.022**2 * 0.17, rel=0.02)
    # the database: the 87 built-in models first, then the user models; get_model finds them
    db = om.load_database()
    builtin = om.load_database(include_user=False)
    assert list(db)[: len(builtin)] == list(builtin) and list(db)[len(builtin):] == [LBLOCK, SCAN]
    assert om.get_model(SCAN) == model and SCAN in om.model_names()
    assert SCAN not in om.train_set() and SCAN not in om.test_set()
    assert [m.name for m in um.list_user_models()] == [LBLOCK, SCAN]
    rows = {r["name"]: r for r in um.describe_user_models()}
    assert rows[SCAN]["grasps"] > 0 and rows[SCAN]["object_class"] == "can" and rows[LBLOCK]["object_class"] == "other"
    assert um.is_user_model(SCAN) and not um.is_user_model("can_soup")
    # the distance field was built at add time, in the cache
    assert list(field_cache_dir().glob(f"{SCAN}-*.npy"))


def test_millimetre_y_up_mesh_is_scaled_and_stood_up(user_db):
    model = user_db["lblock"]
    _check_object_frame(model.load_mesh())
    # file x (60 mm) stays x, file z (90 mm) becomes y, file y (100 mm, up) becomes z
    np.testing.assert_allclose(model.dimensions, (0.060, 0.090, 0.100), atol=1e-6)
    assert not model.symmetric and model.object_class == "other"
    volume = (60 * 25 + 25 * 65) * 100 * 1e-9
    assert model.mass == pytest.approx(volume * model.meta()["density"], rel=1e-6)
    assert model.meta()["repairs"] == [] or model.meta()["repairs"][0].startswith("merged")  # a closed L: no hull


def test_the_built_in_database_is_untouched(user_db):
    assert _builtin_digest() == user_db["before"]
    assert not (gdb.database_dir() / f"{SCAN}.npz").exists()


# ---------------------------------------------------------------------------------------------------
# Grasps


@pytest.mark.parametrize("name", [SCAN, LBLOCK])
def test_user_models_have_grasps_in_the_user_folder(user_db, name):
    grasps = gdb.load_model_grasps(name)  # no folder given: found in the user database
    assert len(grasps) > 0 and (grasps.robust_quality > 0).any()
    assert gdb.model_database_dir(name) == um.user_database_dir()
    assert gdb.model_database_dir("can_soup") == gdb.database_dir()
    model = om.get_model(name)
    centres = grasps.X_OG[:, :3, 3]
    lo, hi = np.array(model.meta()["bounds"])
    assert np.all(centres > lo - 0.05) and np.all(centres < hi + 0.05)
    # the database planner reads them as any model's
    X_WO = np.eye(4)
    X_WO[:3, 3] = [0.65, 0.0, TABLE_Z]
    proposals = pdb.proposals(name, X_WO)
    assert len(proposals) == len(grasps)
    np.testing.assert_allclose(proposals.X[:, :3, 3], centres + X_WO[:3, 3], atol=1e-9)
    assert np.all(np.isfinite(pdb.evaluate_on_model(proposals.X[:3], name, X_WO)))


def test_status_and_build_keep_user_and_builtin_grasps_apart(user_db):
    builtin_rows = gdb.database_status()  # the built-in folder: built-in models only
    assert {r["model"] for r in builtin_rows} == set(om.load_database(include_user=False))
    user_rows = gdb.database_status(out_dir=um.user_database_dir(), params=SMALL)
    assert [(r["model"], r["up_to_date"]) for r in user_rows] == [(LBLOCK, True), (SCAN, True)]
    # `db build --models NAME` of a user model goes to the user folder (up to date: nothing to do)
    result = gdb.build_database([SCAN], params=SMALL, progress=False)
    assert result["skipped"] == [SCAN] and Path(result["out_dir"]) == um.user_database_dir()
    with pytest.raises(ValueError, match="mix built-in and user models"):
        gdb.build_database([SCAN, "can_soup"], params=SMALL, progress=False)


# ---------------------------------------------------------------------------------------------------
# Recognition


def _view(model, x, y, yaw, seed=0):
    return synthetic_view_cluster(model.load_mesh(), x, y, yaw, table_height=TABLE_Z, noise=0.001, seed=seed)


def _yaw_error(a, b, period=2 * math.pi):
    return abs((a - b + period / 2) % period - period / 2)


@pytest.fixture(scope="module")
def recognition_db(user_db):
    db = om.load_database()
    names = [n for n in NEIGHBOURS if n in db] + [SCAN, LBLOCK]
    return recognizer.load_recognition_database({n: db[n] for n in names})


@pytest.mark.parametrize("name,x,y,yaw", [(SCAN, 0.65, 0.03, 0.0), (LBLOCK, 0.66, -0.04, 0.7),
                                          (LBLOCK, 0.62, 0.08, -2.2)])
def test_recognised_as_itself_and_excluded_cleanly(user_db, recognition_db, name, x, y, yaw):
    model = om.get_model(name)
    points = _view(model, x, y, yaw)
    dets = recognizer.recognize_cluster(points, TABLE_Z, recognition_db, calibration=RECOGNITION_FALLBACK)
    best = dets[0]
    assert best.model == name, [(d.model, round(d.score * 1e3, 2)) for d in dets[:4]]
    assert best.object_class == model.object_class
    assert math.hypot(best.x - x, best.y - y) < 0.005 and best.score < 0.0015
    if not model.symmetric:
        assert _yaw_error(best.yaw, yaw) < math.radians(5)
    # without it in the database: no error, it is simply not among the detections, and fits worse
    others = recognizer.recognize_cluster(points, TABLE_Z, recognition_db, exclude=[name],
                                          calibration=RECOGNITION_FALLBACK)
    assert others and name not in [d.model for d in others]
    assert others[0].score > best.score


@pytest.mark.slow  # loads all 89 distance fields (~1 min when the real cache is cold and they are built)
def test_default_database_recognises_a_user_model(user_db):
    database = recognizer.default_database()
    assert {SCAN, LBLOCK} <= set(database.names) and len(database.names) == len(om.load_database())
    model = om.get_model(LBLOCK)
    dets = recognizer.recognize_cluster(_view(model, 0.64, 0.02, 1.2), TABLE_Z, database,
                                        calibration=RECOGNITION_FALLBACK)
    assert dets[0].model == LBLOCK, [(d.model, round(d.score * 1e3, 2)) for d in dets[:4]]


def test_default_database_follows_the_user_folder(fresh_env, monkeypatch):
    """recognition's default_database() hands the built-in and the user models to the field loader, and
    reloads when a user model is added (fields not loaded here: the loader is replaced)."""
    seen = []
    monkeypatch.setattr(recognizer, "load_recognition_database", lambda models, params, progress: seen.append(
        sorted(models)) or len(seen))
    assert recognizer.default_database() == 1 and recognizer.default_database() == 1  # cached
    assert seen[0] == sorted(om.load_database(include_user=False))
    source = om.get_model("can_tuna").directory
    shutil.copytree(source, fresh_env / "objects" / "my_tuna")  # a user model made by hand
    (fresh_env / "objects" / "my_tuna" / "meta.json").write_text(
        (source / "meta.json").read_text().replace('"can_tuna', '"my_tuna'))
    for f in ("can_tuna.obj", "can_tuna.sdf"):
        (fresh_env / "objects" / "my_tuna" / f).rename(fresh_env / "objects" / "my_tuna" / f.replace("can_tuna", "my_tuna"))
    assert recognizer.default_database() == 2 and "my_tuna" in seen[1] and len(seen[1]) == len(seen[0]) + 1


# ---------------------------------------------------------------------------------------------------
# Removing


def test_remove_user_model(fresh_env):
    model = um.add_user_model(write_l_block_mm_y_up(fresh_env.parent / "block.stl"), "block", "box",
                              scale=0.001, up_axis="y", params=SMALL)
    assert "block" in om.load_database() and len(gdb.load_model_grasps("block")) > 0
    assert not pdb._model("block").symmetric  # now in the database planner's model cache
    fields = list(field_cache_dir().glob("block-*"))
    assert fields
    removed = um.remove_user_model("block")
    assert model.directory in removed and um.user_database_dir() / "block.npz" in removed
    assert not model.directory.exists() and not (um.user_database_dir() / "block.npz").exists()
    assert not any(f.exists() for f in fields)
    assert "block" not in om.load_database() and um.list_user_models() == []
    assert "block" not in gdb.read_manifest(um.user_database_dir()).get("models", {})
    with pytest.raises(om.UnknownModelError):
        om.get_model("block")
    with pytest.raises(FileNotFoundError, match="no grasp database entry for 'block'"):
        gdb.load_model_grasps("block")
    with pytest.raises(KeyError, match="no user model named 'block'.*there are no user models"):
        um.remove_user_model("block")
    with pytest.raises(um.UserModelError, match="built-in model; the built-in models are read-only"):
        um.remove_user_model("can_soup")
    assert om.get_model("can_soup").directory.is_dir()
    # the name is free again; nothing of the old model comes back from a cache
    with pytest.warns(UserMeshWarning, match="scan.ply"):  # its repair
        again = um.add_user_model(write_scanned_cylinder(fresh_env.parent / "scan.ply"), "block", "can",
                                  symmetric=True, params=SMALL)
    assert again.symmetric and pdb._model("block").symmetric and om.get_model("block").object_class == "can"
    assert len(pdb.model_grasps("block")) == len(gdb.load_model_grasps("block"))


# ---------------------------------------------------------------------------------------------------
# Errors


def _nothing_left(user: Path) -> bool:
    objects = user / "objects"
    return not objects.exists() or not any(objects.iterdir())


@pytest.mark.parametrize("name,match", [
    ("can_soup", "'can_soup' is the name of a built-in model"),
    ("Can_Soup", "is the name of a built-in model \\(can_soup\\)"),
    ("../evil", "invalid model name"), ("my mug", "invalid model name.*'my_mug'"), ("", "invalid model name"),
    ("1st", "invalid model name"), ("x" * 65, "invalid model name"),
])
def test_bad_names_are_refused(fresh_env, name, match):
    mesh = write_l_block_mm_y_up(fresh_env.parent / "block.stl")
    with pytest.raises(um.UserModelError, match=match):
        um.add_user_model(mesh, name, "box", scale=0.001, params=SMALL)
    assert _nothing_left(fresh_env)


def test_an_existing_user_name_is_refused(fresh_env, monkeypatch):
    (fresh_env / "objects" / "mine").mkdir(parents=True)
    with pytest.raises(um.UserModelError, match="a user model named 'mine' already exists.*models remove mine"):
        um.add_user_model(write_l_block_mm_y_up(fresh_env.parent / "b.stl"), "mine", "box", scale=0.001)


@pytest.mark.parametrize("cls,match", [("mugg", "unknown object class 'mugg'; did you mean 'mug'"),
                                       ("furniture", "use one of bottle, bowl, box.*'other'")])
def test_bad_class_is_refused(fresh_env, cls, match):
    with pytest.raises(um.UserModelError, match=match):
        um.add_user_model(write_l_block_mm_y_up(fresh_env.parent / "b.stl"), "thing", cls, scale=0.001)
    assert _nothing_left(fresh_env)


@pytest.mark.parametrize("kwargs,match", [({"scale": 0}, "scale must be a positive number"),
                                          ({"scale": float("nan")}, "scale must be a positive number"),
                                          ({"up_axis": "w"}, "up_axis must be one of x, y, z"),
                                          ({"density": -5.0}, "density must be a positive number")])
def test_bad_options_are_refused(fresh_env, kwargs, match):
    with pytest.raises(um.UserModelError, match=match):
        um.add_user_model(write_l_block_mm_y_up(fresh_env.parent / "b.stl"), "thing", "box", **kwargs)


def _garbage(path: Path) -> Path:
    path.write_bytes(b"solid nonsense\n this is not a mesh \x00\x01\x02" * 10)
    return path


def _flat(path: Path) -> Path:
    trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0]], [[0, 1, 2], [1, 3, 2]],
                    process=False).export(path)
    return path


def _empty(path: Path) -> Path:
    path.write_bytes(b"")
    return path


@pytest.mark.parametrize("make,file,match", [
    (_garbage, "broken.stl", "broken.stl: cannot read as a STL mesh|broken.stl: no triangles"),
    (_empty, "empty.obj", "empty.obj: the file is empty"),
    (_flat, "flat.ply", "flat.ply: the mesh is flat"),
    (lambda p: p, "missing.obj", "missing.obj: no such file"),
    (lambda p: (p.write_text("hello"), p)[1], "notes.txt", "unsupported file type .txt"),
    (lambda p: write_l_block_mm_y_up(p), "metres_expected.stl", "larger than 2.0 m.*scale=0.001"),
])
def test_broken_files_are_refused_and_leave_nothing(fresh_env, make, file, match):
    path = make(fresh_env.parent / file)
    with pytest.raises(MeshLoadError, match=match):
        um.add_user_model(path, "thing", "other", params=SMALL)
    assert _nothing_left(fresh_env) and "thing" not in om.load_database()


def test_a_failed_planning_leaves_nothing(fresh_env, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("planner crashed")

    monkeypatch.setattr(gdb, "build_database", boom)
    with pytest.raises(RuntimeError, match="planner crashed"):
        um.add_user_model(write_l_block_mm_y_up(fresh_env.parent / "b.stl"), "thing", "box", scale=0.001,
                          up_axis="y", params=SMALL)
    assert _nothing_left(fresh_env) and "thing" not in om.load_database()
    assert not list(field_cache_dir().glob("thing-*"))


def test_broken_and_shadowing_user_folders(fresh_env):
    broken = fresh_env / "objects" / "broken"
    broken.mkdir(parents=True)
    (broken / "meta.json").write_text("{not json")
    with pytest.warns(um.UserModelWarning, match="skipping the broken user model folder .*broken"):
        db = om.load_database()
    assert "broken" not in db
    # a folder with a built-in name (copied by hand) never replaces the built-in model
    shutil.copytree(om.get_model("can_soup").directory, fresh_env / "objects" / "can_soup")
    with pytest.warns(um.UserModelWarning, match="broken"):  # once per state of the folder
        db = om.load_database()
    assert db["can_soup"].directory == om.load_database(include_user=False)["can_soup"].directory
    assert not um.is_user_model("can_soup") and gdb.model_database_dir("can_soup") == gdb.database_dir()
    assert [m.name for m in um.list_user_models()] == []
    um.remove_user_model("broken")  # a broken folder can still be removed
    assert not broken.exists()


def test_default_user_folder(monkeypatch, tmp_path):
    monkeypatch.delenv("DRAKE_GRASP_USER_MODELS", raising=False)
    default = paths.user_models_dir()
    assert default.name == "models" and default.parent.name == "drake_grasp"
    monkeypatch.setenv("DRAKE_GRASP_USER_MODELS", str(tmp_path / "mine"))
    assert paths.user_models_dir() == tmp_path / "mine" and not (tmp_path / "mine").exists()
