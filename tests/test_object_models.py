"""Tests of the household object model database (drake_grasp.objects.models) and its committed files."""

from __future__ import annotations

import dataclasses
import json
import warnings
import math
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh

# import the module, not its functions: `test_set` would otherwise be collected as a test
from drake_grasp.objects import models as om
from drake_grasp import paths

REQUIRED_CLASSES = {"can", "cup", "mug", "tumbler", "wine_glass", "bowl", "bottle", "jar", "box"}
NAMES = sorted(om.catalogue())
GRIPPER = 0.09


@pytest.fixture(scope="module")
def db() -> dict[str, om.ObjectModel]:
    return om.load_database()


@pytest.fixture(scope="module")
def meshes(db) -> dict[str, trimesh.Trimesh]:
    return {name: model.load_mesh() for name, model in db.items()}


def _projected_widths(vertices: np.ndarray, n: int = 720) -> np.ndarray:
    """Width of the xy projection along n directions in [0, pi) (independent of the module's hull code)."""
    angles = np.linspace(0.0, np.pi, n, endpoint=False)
    dirs = np.column_stack([np.cos(angles), np.sin(angles)])
    proj = vertices[:, :2] @ dirs.T
    return proj.max(axis=0) - proj.min(axis=0)


def _rotz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------------
# Size and coverage of the database


def test_database_matches_catalogue(db):
    assert sorted(db) == NAMES
    assert len(db) >= 70


def test_classes(db):
    by_class: dict[str, list[str]] = {}
    for m in db.values():
        by_class.setdefault(m.object_class, []).append(m.name)
    assert len(by_class) >= 8
    assert REQUIRED_CLASSES <= set(by_class)
    assert {"vase", "pitcher"} & set(by_class)
    for cls, names in by_class.items():
        assert len(names) >= 4, f"class {cls} has only {names}"
    assert om.classes() == {c: sorted(n) for c, n in by_class.items()}


def test_object_directory_is_small():
    root = paths.objects_dir()
    total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    assert total < 15 * 1024 * 1024, f"models/objects is {total / 2**20:.1f} MiB"


# ------------------------------------------------------------------------------------------------
# Every mesh


@pytest.mark.parametrize("name", NAMES)
def test_mesh_is_closed_and_in_object_frame(name, db, meshes):
    model, mesh = db[name], meshes[name]
    assert mesh.is_watertight, "mesh has open edges"
    assert mesh.is_winding_consistent
    assert mesh.volume > 0, "normals point inwards"
    assert 12 <= len(mesh.faces) <= 6000
    v = np.asarray(mesh.vertices)
    assert abs(v[:, 2].min()) < 1e-9, "lowest point is not at z = 0"
    foot = v[v[:, 2] < 1e-3]
    centre = 0.5 * (foot[:, :2].min(axis=0) + foot[:, :2].max(axis=0))
    assert np.all(np.abs(centre) < 2e-4), f"footprint centred at {centre}"
    np.testing.assert_allclose(model.dimensions, mesh.extents, atol=1e-9)
    # realistic household sizes
    assert 0.02 < model.dimensions[2] < 0.35
    assert 0.03 < max(model.dimensions[:2]) < 0.25


@pytest.mark.parametrize("name", NAMES)
def test_meta_is_consistent_with_mesh(name, db, meshes):
    model, mesh = db[name], meshes[name]
    meta = model.meta()
    assert meta["name"] == name and meta["object_class"] == model.object_class
    obj_bytes = model.mesh_path.read_bytes()
    assert meta["mesh"]["sha256"] == om.mesh_sha256(obj_bytes)
    assert meta["mesh"]["faces"] == len(mesh.faces)
    assert meta["volume"] == pytest.approx(mesh.volume, rel=1e-6)
    assert meta["mass"] == pytest.approx(mesh.volume * meta["density"], rel=1e-6)
    mesh.density = meta["density"]
    np.testing.assert_allclose(meta["center_of_mass"], mesh.center_mass, atol=1e-6)
    np.testing.assert_allclose(meta["inertia"], mesh.moment_inertia, atol=1e-9, rtol=1e-5)
    widths = _projected_widths(np.asarray(mesh.vertices))
    assert meta["min_horizontal_width"] == pytest.approx(widths.min(), abs=2e-4)
    assert meta["max_horizontal_width"] == pytest.approx(widths.max(), abs=2e-4)
    assert meta["max_horizontal_width"] >= meta["min_horizontal_width"] > 0
    assert meta["min_section_width"] <= meta["min_horizontal_width"] + 1e-6
    assert meta["graspable_width"] == (meta["min_section_width"] <= GRIPPER)
    assert meta["symmetric"] == model.symmetric
    assert (meta["symmetry_axis"] == [0.0, 0.0, 1.0]) if model.symmetric else meta["symmetry_axis"] is None
    assert set(meta["generator"]) == {"module", "function", "parameters"}
    if meta["open_top"]:
        assert 0.003 <= meta["wall_thickness"] <= 0.006
    # plausible physical values: light enough for the arm (payload 1.8 kg), not a feather
    assert 0.03 < meta["mass"] < 1.0
    assert 50 <= meta["density"] <= 2600
    assert meta["friction"]["mu_static"] >= meta["friction"]["mu_dynamic"] > 0


def test_shells_are_hollow_and_solids_are_not(db, meshes):
    for name, model in db.items():
        mesh = meshes[name]
        h = model.dimensions[2]
        # a point on the axis at three quarters of the height is inside a solid, in the cavity of a shell
        inside = bool(mesh.contains([[0.0, 0.0, 0.75 * h]])[0])
        if model.object_class in {"cup", "mug", "tumbler", "wine_glass", "bowl", "vase", "pitcher"}:
            assert model.open_top and not inside, name
            # the cavity is open at the top: a point just below the rim on the axis is outside too
            assert not mesh.contains([[0.0, 0.0, h - 1e-3]])[0], name
        else:
            assert not model.open_top and inside, name


# ------------------------------------------------------------------------------------------------
# Drake


def test_sdf_models_load_in_drake_with_meta_mass_and_valid_inertia(db, meshes):
    from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.multibody.tree import SpatialInertia
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.001)
    # with a renderer the visuals get the perception role: VTK must accept the OBJ (it needs normals)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    parser = Parser(plant)
    instances = {}
    for name, model in sorted(db.items()):
        (instance,) = parser.AddModels(str(model.sdf_path))
        instances[name] = instance
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    for name, model in db.items():
        meta = model.meta()
        body = plant.GetBodyByName(om.LINK_NAME, instances[name])
        assert plant.GetModelInstanceName(instances[name]) == name
        assert body.default_mass() == pytest.approx(meta["mass"], rel=1e-8)
        assert body.default_mass() == pytest.approx(model.mass, rel=1e-8)
        M = body.default_spatial_inertia()
        assert M.IsPhysicallyValid(), name
        assert M.CalcRotationalInertia().CouldBePhysicallyValid(), name
        # the SDF inertia is the mesh's central inertia placed at the mesh's centre of mass
        mesh = meshes[name].copy()
        mesh.density = meta["density"]
        expected = SpatialInertia.MakeFromCentralInertia(
            mesh.mass, np.asarray(mesh.center_mass), _rotational(mesh.moment_inertia)
        )
        np.testing.assert_allclose(M.CopyToFullMatrix6(), expected.CopyToFullMatrix6(), atol=1e-9, rtol=1e-5)
        (geometry,) = plant.GetCollisionGeometriesForBody(body)
        props = inspector.GetProximityProperties(geometry)
        assert props.HasProperty("hydroelastic", "compliance_type"), name
        friction = props.GetProperty("material", "coulomb_friction")
        assert friction.static_friction() == pytest.approx(meta["friction"]["mu_static"])
        assert friction.dynamic_friction() == pytest.approx(meta["friction"]["mu_dynamic"])
        shape = inspector.GetShape(geometry)
        assert Path(shape.source().path()).resolve() == model.mesh_path.resolve()
        (visual,) = plant.GetVisualGeometriesForBody(body)
        assert inspector.GetPerceptionProperties(visual) is not None, name
    builder.Build()  # hydroelastic representations of every rigid mesh are built by now


def _rotational(inertia):
    from pydrake.multibody.tree import RotationalInertia

    i = np.asarray(inertia)
    return RotationalInertia(i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2])


def test_sdf_structure(db):
    ns = {"drake": "http://drake.mit.edu"}
    for name, model in db.items():
        root = ET.parse(model.sdf_path).getroot()
        assert root.get("version") == "1.9"
        links = root.findall("./model/link")
        assert len(links) == 1 and links[0].get("name") == om.LINK_NAME
        link = links[0]
        for tag in ("visual", "collision"):
            uri = link.find(f"./{tag}/geometry/mesh/uri").text
            assert uri == f"{name}.obj", "mesh URI must be relative to the SDF"
        assert link.find("./visual/material/diffuse") is not None
        props = link.find("./collision/drake:proximity_properties", ns)
        assert props.find("drake:rigid_hydroelastic", ns) is not None
        assert props.find("drake:compliant_hydroelastic", ns) is None
        mu_d = float(props.find("drake:mu_dynamic", ns).text)
        mu_s = float(props.find("drake:mu_static", ns).text)
        assert 0.2 <= mu_d <= mu_s <= 1.0


# ------------------------------------------------------------------------------------------------
# Test set and siblings


def test_test_and_train_sets(db):
    test, train = om.test_set(), om.train_set()
    assert len(test) == 25 and len(set(test)) == 25
    assert sorted(test) == sorted(om.TEST_SET)
    assert not set(test) & set(train)
    assert set(test) | set(train) == set(db)
    assert len(train) >= 45
    classes = {m.object_class for m in db.values()}
    assert {db[n].object_class for n in test} == classes, "the test set must cover every class"
    for hard in ("wine_glass", "bowl", "box"):
        assert any(db[n].object_class == hard for n in test)
    for n in test:
        assert db[n].test_set
    for n in train:
        assert not db[n].test_set
    manifest = json.loads((paths.objects_dir() / "manifest.json").read_text())
    assert manifest["test_set"] == sorted(test) and manifest["train_set"] == sorted(train)


def test_test_objects_have_similar_but_different_siblings_in_train_set(db):
    train = set(om.train_set())
    close = 0
    for name in om.test_set():
        dims = np.array(db[name].dimensions)
        candidates = [s for s in om.siblings(name) if s in train]
        assert candidates, f"{name} has no sibling in the training set"
        rel = [np.max(np.abs(np.array(db[s].dimensions) - dims) / dims) for s in candidates]
        best = float(min(rel))
        assert best > 0.01, f"{name} has an identical sibling"
        assert best < 0.35, f"{name}: closest training sibling differs by {best:.0%}"
        close += best <= 0.25
    assert close >= 20, "most test objects need a training sibling within 25 % in every dimension"


def test_siblings(db):
    sib = om.siblings("mug_classic")
    assert "mug_classic" not in sib
    assert sib and all(db[s].object_class == "mug" for s in sib)
    assert set(sib) == {n for n, m in db.items() if m.object_class == "mug"} - {"mug_classic"}


# ------------------------------------------------------------------------------------------------
# Symmetry and graspability


@pytest.mark.parametrize("name", NAMES)
def test_symmetry_flag_matches_geometry(name, db, meshes):
    model, mesh = db[name], meshes[name]
    points, _ = trimesh.sample.sample_surface(mesh, 600, seed=7)
    worst = 0.0
    for angle in (0.37, 2.05):  # not multiples of the 7.5 or 9 degree facet angle
        _, dist, _ = trimesh.proximity.closest_point(mesh, points @ _rotz(angle).T)
        worst = max(worst, float(dist.max()))
    if model.symmetric:
        assert model.symmetry_axis == (0.0, 0.0, 1.0)
        assert worst < 4e-4, f"rotated surface is {worst * 1000:.2f} mm off"
    else:
        assert model.symmetry_axis is None
        assert worst > 3e-3, f"claimed asymmetric but rotation only moves the surface {worst * 1000:.2f} mm"


def test_symmetry_by_class(db):
    for m in db.values():
        if m.object_class in {"mug", "pitcher", "box"}:
            assert not m.symmetric, m.name
        else:
            assert m.symmetric, m.name


def test_mug_handles_point_along_plus_x(db, meshes):
    mugs = [n for n, m in db.items() if m.object_class in {"mug", "pitcher"}]
    assert len(mugs) >= 5
    for name in mugs:
        lo, hi = meshes[name].bounds
        assert hi[0] > -lo[0] + 0.015, f"{name}: no handle on +x"
        assert hi[1] == pytest.approx(-lo[1], abs=1e-6), f"{name}: not mirror-symmetric about the xz plane"


def test_some_objects_too_wide_for_the_gripper(db, meshes):
    too_wide = []
    for name, model in db.items():
        widths = _projected_widths(np.asarray(meshes[name].vertices))
        if widths.min() > GRIPPER:
            too_wide.append(name)
            assert model.min_horizontal_width > GRIPPER
    classes = {db[n].object_class for n in too_wide}
    assert len(too_wide) >= 3 and {"bowl", "box", "pitcher"} <= classes, too_wide
    # but most of the database can be grasped across
    graspable = [n for n, m in db.items() if m.graspable_width]
    assert len(graspable) >= 0.75 * len(db)
    # a wide bowl's rim can still be pinched
    bowl = db["bowl_serving"].meta()
    assert not bowl["graspable_width"] and bowl["rim_pinchable"] and bowl["wall_thickness"] < GRIPPER


def test_wine_glass_graspable_by_the_stem(db):
    meta = db["wine_glass_red"].meta()
    assert meta["min_section_width"] < 0.012
    assert meta["graspable_width"]


# ------------------------------------------------------------------------------------------------
# Determinism: regeneration reproduces the committed files


def _obj_arrays(path: Path):
    mesh = trimesh.load(path, file_type="obj", force="mesh", process=False)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _assert_same_surface(path_a: Path, path_b: Path) -> None:
    """Two OBJ files describe the same surface: the same vertices (1e-6 m) and faces that may differ only
    in how they triangulate it (same count, area and volume; face centres of each lie on the other)."""
    va, fa = _obj_arrays(path_a)
    vb, fb = _obj_arrays(path_b)
    np.testing.assert_allclose(vb, va, atol=1e-6, err_msg=str(path_b))
    assert fa.shape == fb.shape, f"{path_b}: {len(fb)} faces, committed {len(fa)}"
    if np.array_equal(fa, fb):
        return
    a, b = trimesh.Trimesh(va, fa, process=False), trimesh.Trimesh(vb, fb, process=False)
    assert b.area == pytest.approx(a.area, rel=1e-6), f"{path_b}: area differs"
    assert b.volume == pytest.approx(a.volume, rel=1e-6), f"{path_b}: volume differs"
    for mesh, other in ((a, b), (b, a)):
        _, distance, _ = trimesh.proximity.closest_point(other, mesh.triangles_center)
        assert distance.max() < 1e-6, f"{path_b}: surfaces differ by {distance.max():.2e} m"


def _assert_json_close(a, b, where):
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys differ"
        for k in a:
            if k == "sha256":
                continue
            _assert_json_close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{where}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_json_close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and not isinstance(a, bool):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-9), f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def test_regeneration_matches_committed_files(tmp_path):
    """Regenerates the whole database (a few seconds) and compares it with models/objects.

    Files are expected byte-identical; if they are not (another platform's libm, another manifold3d
    build triangulating a boolean union differently), vertices must agree within 1e-6 m, the surfaces
    within 1e-6 m (same face count, area and volume, every vertex of one on the other), and meta numbers
    to 1e-6 relative.
    """
    committed = paths.objects_dir()
    om.generate_database(tmp_path)
    try:
        new_files = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
        old_files = sorted(p.relative_to(committed) for p in committed.rglob("*") if p.is_file())
        assert new_files == old_files, "regeneration produces a different set of files"
        mismatched = []
        for rel in new_files:
            a, b = (committed / rel).read_bytes(), (tmp_path / rel).read_bytes()
            if a == b:
                continue
            mismatched.append(str(rel))
            if rel.suffix == ".obj":
                _assert_same_surface(committed / rel, tmp_path / rel)
            elif rel.suffix == ".json":
                _assert_json_close(json.loads(a), json.loads(b), str(rel))
            elif rel.suffix == ".sdf":
                ta, tb = ET.fromstring(a), ET.fromstring(b)
                for ea, eb in zip(ta.iter(), tb.iter()):
                    assert ea.tag == eb.tag
                    sa, sb = (ea.text or "").split(), (eb.text or "").split()
                    try:
                        np.testing.assert_allclose([float(x) for x in sb], [float(x) for x in sa], rtol=1e-6, atol=1e-12)
                    except ValueError:
                        assert sa == sb, f"{rel}: {ea.tag} differs"
        if mismatched:
            warnings.warn(f"regenerated models not byte-identical but within tolerance: {mismatched[:5]}")
    finally:
        om.load_database.cache_clear()


def test_generation_is_deterministic(tmp_path):
    names = ["mug_classic", "wine_glass_red", "box_cracker", "can_soup", "pitcher_water"]
    om.generate_database(tmp_path / "a", names)
    om.generate_database(tmp_path / "b", names)
    for name in names:
        for f in sorted((tmp_path / "a" / name).iterdir()):
            assert f.read_bytes() == (tmp_path / "b" / name / f.name).read_bytes(), f
    meta = json.loads((tmp_path / "a" / "mug_classic" / "meta.json").read_text())
    assert "time" not in json.dumps(meta).lower()


def test_command_line_regenerates_a_subset(tmp_path, capsys):
    assert om.main(["--regenerate", "--out", str(tmp_path), "--only", "can_soup", "cup_paper"]) == 0
    out = capsys.readouterr().out
    assert "wrote 2 models" in out
    for name in ("can_soup", "cup_paper"):
        d = tmp_path / name
        assert (d / f"{name}.obj").is_file() and (d / f"{name}.sdf").is_file() and (d / "meta.json").is_file()
        assert (d / f"{name}.obj").read_bytes() == (paths.objects_dir() / name / f"{name}.obj").read_bytes()
    assert not (tmp_path / "manifest.json").exists()


# ------------------------------------------------------------------------------------------------
# Loader API and its errors


def test_get_model_and_paths(db):
    m = om.get_model("can_soup")
    assert m == db["can_soup"]
    assert m.object_class == "can" and m.symmetric and m.test_set
    assert m.mesh_path.name == "can_soup.obj" and m.mesh_path.is_file()
    assert m.sdf_path.name == "can_soup.sdf" and m.sdf_path.is_file()
    assert m.directory == paths.objects_dir().resolve() / "can_soup"
    assert isinstance(m.load_mesh(), trimesh.Trimesh)
    assert m.dimensions[2] == pytest.approx(0.101, abs=1e-4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.name = "x"  # type: ignore[misc]


def test_unknown_model_error_suggests_names():
    with pytest.raises(om.UnknownModelError) as info:
        om.get_model("can_sop")
    err = info.value
    assert isinstance(err, KeyError)
    assert "can_soup" in err.suggestions
    assert "can_soup" in str(err) and "unknown object model 'can_sop'" in str(err)
    with pytest.raises(KeyError):
        om.siblings("no_such_thing")


def test_load_database_is_cached_and_returns_copies():
    a = om.load_database()
    b = om.load_database()
    assert a == b and a is not b
    assert a["can_soup"] is b["can_soup"]
    a.pop("can_soup")
    assert "can_soup" in om.load_database()


def _small_db(tmp_path: Path, names=("can_soup", "mug_classic")) -> Path:
    root = tmp_path / "db"
    for n in names:
        shutil.copytree(paths.objects_dir() / n, root / n)
    manifest = {
        "models": [{"name": n, "directory": n} for n in names],
        "test_set": [names[0]],
        "train_set": list(names[1:]),
    }
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def test_load_database_from_other_root(tmp_path):
    root = _small_db(tmp_path)
    db = om.load_database(root)
    assert sorted(db) == ["can_soup", "mug_classic"]
    assert db["can_soup"].test_set and not db["mug_classic"].test_set
    assert db["can_soup"].directory == root.resolve() / "can_soup"
    assert om.test_set(root) == ["can_soup"] and om.train_set(root) == ["mug_classic"]
    assert om.siblings("can_soup", root) == []


def test_missing_manifest_error(tmp_path):
    with pytest.raises(om.ModelDatabaseError, match="manifest.json.*not found"):
        om.load_database(tmp_path)


def test_malformed_manifest_errors(tmp_path):
    root = _small_db(tmp_path)
    (root / "manifest.json").write_text("{ not json")
    with pytest.raises(om.ModelDatabaseError, match=r"manifest\.json: object model manifest is not valid JSON"):
        om.load_database(root)
    (root / "manifest.json").write_text(json.dumps({"models": [], "test_set": []}))
    with pytest.raises(om.ModelDatabaseError, match="train_set"):
        om.load_database(root)
    (root / "manifest.json").write_text(json.dumps({"models": [{"name": "can_soup"}], "test_set": ["ghost"], "train_set": []}))
    with pytest.raises(om.ModelDatabaseError, match="ghost"):
        om.load_database(root)


def test_malformed_meta_errors(tmp_path):
    root = _small_db(tmp_path)
    meta_path = root / "can_soup" / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["mass"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(om.ModelDatabaseError, match=r"can_soup[/\\]meta\.json: missing field 'mass'"):
        om.load_database(root)
    meta["mass"] = "heavy"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(om.ModelDatabaseError, match=r"can_soup[/\\]meta\.json: malformed field"):
        om.load_database(root)
    meta_path.write_text("[1, 2")
    with pytest.raises(om.ModelDatabaseError, match="not valid JSON"):
        om.load_database(root)
    meta_path.unlink()
    with pytest.raises(om.ModelDatabaseError, match=r"can_soup[/\\]meta\.json: model meta\.json not found"):
        om.load_database(root)


def test_from_directory_reports_missing_mesh(tmp_path):
    root = _small_db(tmp_path, ("can_soup",))
    model = om.ObjectModel.from_directory(root / "can_soup")
    assert model.name == "can_soup" and not model.test_set
    (root / "can_soup" / "can_soup.obj").unlink()
    with pytest.raises(om.ModelDatabaseError, match="can_soup.obj is missing"):
        om.ObjectModel.from_directory(root / "can_soup")
