"""Tests of bring-your-own-mesh support (drake_grasp.objects.user_mesh)."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from drake_grasp.objects import models as om
from drake_grasp import paths
from drake_grasp.objects.user_mesh import MeshLoadError, UserMeshWarning, prepare_user_mesh, rotational_symmetry_error


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("DRAKE_GRASP_CACHE", str(tmp_path / "cache"))


def _cylinder() -> trimesh.Trimesh:
    """A can-sized cylinder, deliberately away from the object-frame origin."""
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=48)
    mesh.apply_translation([0.12, -0.07, 0.4])
    return mesh


def _no_user_warnings(record) -> bool:
    return not [w for w in record if issubclass(w.category, UserMeshWarning)]


def _check_model_files(model: om.ObjectModel) -> trimesh.Trimesh:
    assert model.mesh_path.is_file() and model.sdf_path.is_file() and model.meta_path.is_file()
    assert not model.test_set
    mesh = model.load_mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    v = np.asarray(mesh.vertices)
    assert abs(v[:, 2].min()) < 1e-9
    # the footprint: vertices within max(1 mm, 2 % of the height) of the table
    foot = v[v[:, 2] <= max(1e-3, 0.02 * v[:, 2].max())]
    centre = 0.5 * (foot[:, :2].min(axis=0) + foot[:, :2].max(axis=0))
    np.testing.assert_allclose(centre, 0.0, atol=1e-6)
    meta = model.meta()
    assert meta["mass"] == pytest.approx(mesh.volume * meta["density"], rel=1e-6)
    assert meta["mesh"]["sha256"] == om.mesh_sha256(model.mesh_path.read_bytes())
    assert om.ObjectModel.from_directory(model.directory) == model
    return mesh


@pytest.mark.parametrize("suffix", ["obj", "stl", "ply", "glb", "off"])
def test_round_trip_each_format(tmp_path, suffix):
    src = _cylinder()
    path = tmp_path / f"soup can.{suffix}"
    src.export(path)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        model = prepare_user_mesh(path, out_dir=tmp_path / "out")
    assert _no_user_warnings(record), [str(w.message) for w in record]
    assert model.name == "soup_can"
    assert model.object_class == "user"
    mesh = _check_model_files(model)
    np.testing.assert_allclose(model.dimensions, src.extents, atol=1e-6)
    assert mesh.volume == pytest.approx(src.volume, rel=1e-5)
    # moved, not distorted: the same shape up to the translation into frame O
    expected = np.asarray(src.vertices) - [0.12, -0.07, 0.35]
    _, dist, _ = trimesh.proximity.closest_point(mesh, expected)
    assert dist.max() < 1e-6
    assert model.symmetric and model.symmetry_axis == (0.0, 0.0, 1.0)
    assert model.mass == pytest.approx(src.volume * 500.0, rel=1e-5)


def test_default_output_folder_is_in_the_cache(tmp_path):
    path = tmp_path / "can.stl"
    _cylinder().export(path)
    model = prepare_user_mesh(path)
    root = paths.cache_dir() / "user_meshes"
    assert root in model.directory.parents
    assert paths.cache_dir() == tmp_path / "cache"
    # the same file and options give the same folder and byte-identical files
    again = prepare_user_mesh(path)
    assert again.directory == model.directory
    assert again.mesh_path.read_bytes() == model.mesh_path.read_bytes()
    other = prepare_user_mesh(path, name="other")
    assert other.directory != model.directory and other.name == "other"


def test_user_model_loads_in_drake(tmp_path):
    from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.systems.framework import DiagramBuilder

    path = tmp_path / "mug.obj"
    om.get_model("mug_classic").load_mesh().export(path)
    model = prepare_user_mesh(path, name="my_mug", out_dir=tmp_path / "mug")
    assert not model.symmetric and model.symmetry_axis is None
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.001)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))  # needs OBJ normals
    (instance,) = Parser(plant).AddModels(str(model.sdf_path))
    plant.Finalize()
    body = plant.GetBodyByName(om.LINK_NAME, instance)
    assert body.default_mass() == pytest.approx(model.mass, rel=1e-8)
    assert body.default_spatial_inertia().IsPhysicallyValid()


def test_box_is_not_symmetric(tmp_path):
    path = tmp_path / "box.stl"
    trimesh.creation.box([0.16, 0.06, 0.2]).export(path)
    model = prepare_user_mesh(path, out_dir=tmp_path / "o")
    assert not model.symmetric
    assert model.dimensions == pytest.approx((0.16, 0.06, 0.2), abs=1e-9)
    assert model.min_horizontal_width == pytest.approx(0.06, abs=1e-6)
    assert model.graspable_width


def test_symmetry_error_measure():
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)
    box = trimesh.creation.box([0.08, 0.04, 0.1])
    assert rotational_symmetry_error(cyl) < 3e-4
    assert rotational_symmetry_error(box) > 3e-3


def test_mesh_with_holes_is_repaired_with_a_warning(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[np.r_[10:300, 310:len(sphere.faces)]])
    assert not holed.is_watertight
    path = tmp_path / "scan.ply"
    holed.export(path)
    with pytest.warns(UserMeshWarning, match="filled holes|convex hull"):
        model = prepare_user_mesh(path, out_dir=tmp_path / "o")
    mesh = _check_model_files(model)
    assert mesh.volume == pytest.approx(sphere.volume, rel=0.05)
    assert model.meta()["repairs"]


def test_scan_without_a_top_is_closed(tmp_path):
    """A scanned-like open cup surface: no top cap at all (one big hole)."""
    cyl = trimesh.creation.cylinder(radius=0.035, height=0.09, sections=40)
    top = cyl.triangles_center[:, 2] > 0.0449
    scan = trimesh.Trimesh(cyl.vertices, cyl.faces[~top])
    scan.remove_unreferenced_vertices()
    # make it look scanned: a little noise, split vertices (as STL stores them)
    rng = np.random.default_rng(3)
    scan.vertices = scan.vertices + rng.normal(0.0, 2e-4, scan.vertices.shape)
    path = tmp_path / "scan.stl"
    scan.export(path)
    with pytest.warns(UserMeshWarning):
        model = prepare_user_mesh(path, out_dir=tmp_path / "o")
    mesh = _check_model_files(model)
    assert mesh.volume == pytest.approx(cyl.volume, rel=0.05)


def test_non_manifold_mesh_falls_back_to_convex_hull(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    a, b = sphere.edges_unique[0]
    vertices = np.vstack([sphere.vertices, [[0.1, 0.1, 0.1]]])
    faces = np.vstack([sphere.faces, [[a, b, len(vertices) - 1]]])  # a fin on a shared edge
    path = tmp_path / "fin.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    with pytest.warns(UserMeshWarning, match="convex hull"):
        model = prepare_user_mesh(path, out_dir=tmp_path / "o")
    mesh = _check_model_files(model)
    assert mesh.is_convex
    assert "convex hull" in " ".join(model.meta()["repairs"])


def test_inverted_mesh_is_turned_outward(tmp_path):
    box = trimesh.creation.box([0.05, 0.05, 0.05])
    box.invert()
    assert box.volume < 0
    path = tmp_path / "inside_out.obj"
    box.export(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserMeshWarning)
        model = prepare_user_mesh(path, out_dir=tmp_path / "o")
    mesh = _check_model_files(model)
    assert mesh.volume == pytest.approx(0.05**3, rel=1e-6)


def test_inconsistent_winding_is_fixed(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    faces = sphere.faces.copy()
    faces[::4] = faces[::4, ::-1]
    path = tmp_path / "flipped.obj"
    trimesh.Trimesh(sphere.vertices, faces, process=False).export(path)
    with pytest.warns(UserMeshWarning, match="winding"):
        model = prepare_user_mesh(path, out_dir=tmp_path / "o")
    mesh = _check_model_files(model)
    assert mesh.volume == pytest.approx(sphere.volume, rel=1e-5)


@pytest.mark.parametrize("suffix", ["obj", "stl", "ply", "glb"])
def test_garbage_file_gives_mesh_load_error(tmp_path, suffix):
    path = tmp_path / f"garbage.{suffix}"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(MeshLoadError, match="garbage"):
        prepare_user_mesh(path, out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("suffix", ["obj", "stl", "ply", "glb"])
def test_empty_file_gives_mesh_load_error(tmp_path, suffix):
    path = tmp_path / f"empty.{suffix}"
    path.write_bytes(b"")
    with pytest.raises(MeshLoadError, match="empty"):
        prepare_user_mesh(path)


def test_text_without_triangles(tmp_path):
    path = tmp_path / "notes.obj"
    path.write_text("this is not a mesh\n")
    with pytest.raises(MeshLoadError, match="no triangles could be read.*valid OBJ"):
        prepare_user_mesh(path)


def test_nan_vertices(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v 0 0 0\nv nan 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    with pytest.raises(MeshLoadError, match="NaN"):
        prepare_user_mesh(path)


def test_point_cloud_is_rejected(tmp_path):
    path = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(1).uniform(0, 0.1, (100, 3))).export(path)
    with pytest.raises(MeshLoadError, match="no triangle|point cloud"):
        prepare_user_mesh(path)


def test_flat_mesh_is_rejected(tmp_path):
    path = tmp_path / "sheet.obj"
    path.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0.1 0.1 0\nf 1 2 3\nf 2 4 3\n")
    with pytest.raises(MeshLoadError, match="flat"):
        prepare_user_mesh(path)


def test_missing_and_unsupported_files(tmp_path):
    with pytest.raises(MeshLoadError, match="no such file"):
        prepare_user_mesh(tmp_path / "nope.obj")
    with pytest.raises(MeshLoadError, match="not a regular file"):
        prepare_user_mesh(tmp_path)
    path = tmp_path / "mesh.xyz"
    path.write_text("1 2 3\n")
    with pytest.raises(MeshLoadError, match="unsupported file type"):
        prepare_user_mesh(path)


def test_absurd_sizes(tmp_path):
    big = trimesh.creation.box([60.0, 80.0, 100.0])  # a can in millimetres
    path = tmp_path / "millimetres.stl"
    big.export(path)
    with pytest.raises(MeshLoadError, match="larger than 2.0 m.*scale=0.001"):
        prepare_user_mesh(path)
    model = prepare_user_mesh(path, scale=0.001, out_dir=tmp_path / "mm")
    assert model.dimensions == pytest.approx((0.06, 0.08, 0.1), abs=1e-9)
    tiny = tmp_path / "tiny.stl"
    trimesh.creation.box([0.001, 0.002, 0.003]).export(tiny)
    with pytest.raises(MeshLoadError, match="smaller than 5 mm"):
        prepare_user_mesh(tiny)
    large = tmp_path / "large.stl"
    trimesh.creation.box([0.8, 0.04, 0.04]).export(large)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        prepare_user_mesh(large, out_dir=tmp_path / "large")
    messages = [str(w.message) for w in record if issubclass(w.category, UserMeshWarning)]
    assert len(messages) == 1 and "large for a household object" in messages[0], messages


def test_heavy_object_gets_a_capped_mass_with_a_warning(tmp_path):
    path = tmp_path / "brick.stl"
    trimesh.creation.box([0.2, 0.2, 0.2]).export(path)  # 4 kg at 500 kg/m^3
    with pytest.warns(UserMeshWarning, match="density lowered"):
        model = prepare_user_mesh(path, out_dir=tmp_path / "a")
    assert model.mass == pytest.approx(1.0, rel=1e-6)
    explicit = prepare_user_mesh(path, out_dir=tmp_path / "b", density=100.0)
    assert explicit.mass == pytest.approx(0.8, rel=1e-6)


def test_y_up_files(tmp_path):
    tall_along_y = trimesh.creation.box([0.04, 0.15, 0.06])
    path = tmp_path / "y_up.glb"
    tall_along_y.export(path)
    model = prepare_user_mesh(path, up_axis="y", out_dir=tmp_path / "o")
    assert model.dimensions == pytest.approx((0.04, 0.06, 0.15), abs=1e-7)


def test_options_are_validated(tmp_path):
    path = tmp_path / "c.stl"
    _cylinder().export(path)
    with pytest.raises(ValueError, match="up_axis"):
        prepare_user_mesh(path, up_axis="w")
    with pytest.raises(ValueError, match="scale"):
        prepare_user_mesh(path, scale=-1.0)
    with pytest.raises(ValueError, match="density"):
        prepare_user_mesh(path, density=0.0)


def test_meta_records_source_and_repairs(tmp_path):
    path = tmp_path / "can.obj"
    _cylinder().export(path)
    model = prepare_user_mesh(path, out_dir=tmp_path / "o", symmetric=False)
    meta = json.loads(model.meta_path.read_text())
    assert meta["source"]["file"] == "can.obj" and meta["source"]["format"] == "obj"
    assert len(meta["source"]["sha256"]) == 64
    assert meta["translation_to_object_frame"] == pytest.approx([-0.12, 0.07, -0.35], abs=1e-9)
    assert meta["symmetric"] is False and not model.symmetric
    assert meta["object_class"] == "user"


@settings(
    max_examples=12,
    deadline=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],  # no slow shrinking
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    points=st.lists(
        st.tuples(*[st.floats(-0.05, 0.05, allow_nan=False) for _ in range(3)]), min_size=8, max_size=40, unique=True
    ),
    offset=st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False) for _ in range(3)]),
)
def test_any_convex_blob_ends_in_the_object_frame(tmp_path, points, offset):
    pts = np.asarray(points)
    if np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)[-1] < 0.01 or np.ptp(pts, axis=0).min() < 0.006:
        return  # too flat to be an object
    hull = trimesh.convex.convex_hull(pts)
    hull.apply_translation(offset)
    path = tmp_path / f"blob_{abs(hash(tuple(map(tuple, pts)))) % 10**8}.stl"
    hull.export(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserMeshWarning)
        model = prepare_user_mesh(path, out_dir=path.with_suffix(""))
    mesh = _check_model_files(model)
    assert mesh.volume == pytest.approx(hull.volume, rel=1e-4)
    os.remove(path)


def test_a_large_hole_in_a_non_convex_scan_is_filled_not_hulled():
    """trimesh fills holes of three or four edges only; a scan's larger hole is closed with Open3D, so a
    non-convex shape (an L-shaped block) keeps its shape instead of becoming its convex hull."""
    import trimesh

    from drake_grasp.objects.user_mesh import repair

    a = trimesh.creation.box(extents=(0.10, 0.04, 0.05))
    b = trimesh.creation.box(extents=(0.04, 0.10, 0.05))
    b.apply_translation([-0.03, 0.03, 0.0])
    block = trimesh.boolean.union([a, b], engine="manifold")
    solid_volume = block.volume
    block = block.subdivide().subdivide()
    top = np.flatnonzero((block.face_normals[:, 2] > 0.99) & (block.triangles_center[:, 0] > 0.0))
    holed = trimesh.Trimesh(block.vertices, np.delete(block.faces, top[:12], axis=0), process=False)
    assert not holed.is_watertight
    fixed, actions = repair(holed)
    assert fixed.is_watertight and not any("convex hull" in a for a in actions), actions
    assert fixed.volume == pytest.approx(solid_volume, rel=0.02)
    assert fixed.convex_hull.volume > 1.2 * fixed.volume  # still L-shaped
