"""Object recognizer: distance fields, the model fitter, calibration curves, bad input, the Drake system.

Recognition runs against a 34-model subset of the database (every class, each with a close sibling
and the models most often confused with it) so a cold distance-field cache builds in seconds;
`recognition_calibration.evaluate_recognition` measures the whole database on rendered scenes.
"""

import json
import math
import warnings

import numpy as np
import pytest
import trimesh

from drake_grasp.objects import models as object_models
from drake_grasp.recognition.distance_field import (
    DistanceFieldParams, build_distance_field, field_cache_path, load_or_build_field,
)
from drake_grasp.objects.models import UnknownModelError
from drake_grasp.recognition.recognizer import (
    ClusterTooSmallError, EmptyDatabaseError, InvalidPointsError, NoClusterError, ObjectRecognizer, RecognitionResult,
    SceneDetections,
    draw_detections, load_recognition_database, recognize_cluster, recognize_segmentation,
    table_frame,
)
from drake_grasp.curves import (
    RECOGNITION_FALLBACK as FALLBACK_CALIBRATION, CalibrationWarning, RecognitionCalibration,
    load_recognition_calibration as load_calibration,
)
from drake_grasp.calibration.recognition import synthetic_view_cluster
from drake_grasp.cli.recognize import recognize_report
from drake_grasp.perception.segmentation import SegmentationResult, TablePlane

TABLE_Z = 0.72
SUBSET = [
    "can_soup", "can_tuna", "can_pet_food", "can_beans",
    "bottle_water", "bottle_beer", "bottle_water_large", "bottle_wine",
    "jar_jam", "jar_mason_half",
    "mug_classic", "mug_thin", "mug_barrel", "mug_tall",
    "cup_paper", "cup_paper_large", "cup_plastic",
    "tumbler_pint", "tumbler_water",
    "wine_glass_red", "wine_glass_coupe", "wine_glass_white",
    "bowl_cereal", "bowl_soup", "bowl_deep",
    "box_tea", "box_butter", "box_pudding",
    "vase_round", "vase_tall", "vase_cylinder",
    "pitcher_milk", "pitcher_jug", "pitcher_beer",
]
# (model, x, y, yaw): mug and pitcher handles (+x of O) turned sideways so the camera sees them.
QUERIES = [
    ("can_soup", 0.62, 0.05, 0.0),
    ("can_tuna", 0.70, -0.10, 0.0),
    ("bottle_water", 0.66, -0.04, 0.0),
    ("jar_jam", 0.72, 0.12, 0.0),
    ("mug_classic", 0.64, 0.02, math.pi / 2),
    ("mug_tall", 0.70, -0.08, -2.0),
    ("cup_paper", 0.60, -0.12, 0.0),
    ("tumbler_pint", 0.74, 0.00, 0.0),
    ("wine_glass_red", 0.65, 0.10, 0.0),
    ("bowl_cereal", 0.68, -0.02, 0.0),
    ("box_tea", 0.63, 0.06, 0.4),
    ("box_butter", 0.71, -0.11, -1.1),
    ("vase_round", 0.69, 0.09, 0.0),
    ("pitcher_milk", 0.66, -0.05, -math.pi / 2),
]


@pytest.fixture(scope="module")
def models():
    db = object_models.load_database()
    return {n: db[n] for n in SUBSET}


@pytest.fixture(scope="module")
def database(models):
    return load_recognition_database(models)


@pytest.fixture(scope="module")
def meshes(models):
    return {n: m.load_mesh() for n, m in models.items()}


def _cluster(meshes, name, x, y, yaw, seed=0):
    return synthetic_view_cluster(meshes[name], x, y, yaw, table_height=TABLE_Z, noise=0.001, seed=seed)


def _yaw_error(a, b, period=2 * math.pi):
    return abs((a - b + period / 2) % period - period / 2)


# ---------------------------------------------------------------------------------------------------
# Distance fields


def test_distance_field_matches_exact_distances_near_a_box():
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.1))
    box.apply_translation([0, 0, 0.05])
    field = build_distance_field(box)
    rng = np.random.default_rng(0)
    surface, _ = trimesh.sample.sample_surface(box, 500, seed=1)
    points = surface + rng.normal(0, 0.004, surface.shape)
    points = points[points[:, 2] > 0.001]  # the grid stops two cells below the table
    exact = np.minimum(np.abs(trimesh.proximity.signed_distance(box, points)), 0.05)
    d, g = field.distance_and_gradient(points)
    assert np.mean(np.abs(d - exact)) < 3e-4
    assert np.max(np.abs(d - exact)) < 1.2e-3  # interpolation across the surface's kink, within a cell
    far = np.array([[0.3, 0.0, 0.05], [0.0, 0.0, -0.2]])
    assert np.all(field.distance(far) == 0.05)  # outside the grid: the truncation
    # The gradient points away from the surface (a point outside the +x face moves in +x).
    _, g = field.distance_and_gradient(np.array([[0.06, 0.0, 0.05]]))
    assert g[0, 0] > 0.9 and abs(g[0, 1]) < 0.1


def test_bank_lookup_equals_single_field_lookup(database):
    bank = database.bank
    rng = np.random.default_rng(3)
    ids = np.array([0, 5, 11])
    p = rng.uniform(-0.06, 0.12, (3, 40, 3))
    d, g = bank.lookup(ids, p, gradient=True)
    for row, i in enumerate(ids):
        single = bank.field(bank.names[i])
        ds, gs = single.distance_and_gradient(p[row])
        np.testing.assert_allclose(d[row], ds)
        np.testing.assert_allclose(g[row], gs)
    near = bank.nearest_xyz(ids, p[..., 0], p[..., 1], p[..., 2])
    assert np.max(np.abs(near - d)) < 2.5 * bank.cell_size


def test_compiled_normal_equations_equal_the_sums_over_the_gradient_lookup(database, meshes):
    """The fitter's compiled pass (cost, J^T J, J^T d per hypothesis) against the same sums built from
    ``_evaluate``'s (hypotheses x points) distances and Jacobians (FieldBank.lookup_xyz): hypotheses on
    and off their fields' grids, yaw fixed for some, points beyond the truncation included."""
    from drake_grasp.recognition.recognizer import _evaluate, _mean_distance, _model_points, _normal_equations

    bank = database.bank
    cluster = _cluster(meshes, "mug_tall", 0.70, -0.08, -2.0)
    q = (cluster - np.array([0.0, 0.0, TABLE_Z]))[:300]
    rng = np.random.default_rng(4)
    H = 40
    fid = rng.integers(0, len(bank), H)
    theta = np.column_stack([rng.normal(0.70, 0.03, H), rng.normal(-0.08, 0.03, H), rng.uniform(-np.pi, np.pi, H)])
    theta[:4, :2] += 0.5  # every point off the grid: cost = M truncation^2, no gradient
    free = (rng.random(H) < 0.7).astype(np.float32)
    cost, A, b = _normal_equations(bank, fid, q, theta, free)
    d, J = _evaluate(bank, fid, q, theta, True)
    J[..., 2] *= free[:, None]
    np.testing.assert_allclose(cost, (d * d).sum(axis=1), rtol=1e-5)
    np.testing.assert_allclose(A, np.einsum("hmi,hmj->hij", J, J), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(b, np.einsum("hmi,hm->hi", J, d), rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(cost[:4], len(q) * bank.truncation ** 2, rtol=1e-6)
    assert np.all(A[:4] == 0) and np.all(b[:4] == 0)
    assert np.all(A[free == 0][:, 2] == 0) and np.count_nonzero(A[4:, 0, 0]) > 20  # most touch the grid
    # The scores rank hypotheses: the compiled distances give the numpy lookups' means to the bit.
    np.testing.assert_array_equal(_mean_distance(bank, fid, q, theta), d.mean(axis=1))
    px, py, pz, _, _ = _model_points(q, theta)
    np.testing.assert_array_equal(_mean_distance(bank, fid, q, theta, nearest=True),
                                  bank.nearest_xyz(fid, px, py, pz).mean(axis=1))


def test_distance_field_cache_rebuilds_when_the_mesh_changes(tmp_path):
    mesh_path = tmp_path / "thing.obj"
    cache = tmp_path / "cache"
    params = DistanceFieldParams()
    trimesh.creation.box(extents=(0.04, 0.04, 0.04)).apply_translation([0, 0, 0.02]).export(mesh_path)
    first, built = load_or_build_field("thing", mesh_path, params, cache=cache)
    assert built
    again, built = load_or_build_field("thing", mesh_path, params, cache=cache)
    assert not built
    np.testing.assert_array_equal(first.grid, again.grid)
    # A different mesh under the same name and path: new hash, new field, the stale one removed.
    trimesh.creation.box(extents=(0.06, 0.03, 0.05)).apply_translation([0, 0, 0.025]).export(mesh_path)
    changed, built = load_or_build_field("thing", mesh_path, params, cache=cache)
    assert built
    assert changed.mesh_sha256 != first.mesh_sha256
    assert changed.shape != first.shape
    assert not field_cache_path("thing", first.mesh_sha256, params, cache).exists()
    assert field_cache_path("thing", changed.mesh_sha256, params, cache).exists()
    # Other parameters are a different cache entry too.
    _, built = load_or_build_field("thing", mesh_path, DistanceFieldParams(truncation=0.03), cache=cache)
    assert built
    # A corrupt file is rebuilt rather than trusted.
    path = field_cache_path("thing", changed.mesh_sha256, params, cache)
    _, built = load_or_build_field("thing", mesh_path, params, cache=cache)
    path.write_bytes(b"garbage")
    _, built = load_or_build_field("thing", mesh_path, params, cache=cache)
    assert built


def test_missing_fields_are_built_in_parallel_processes_with_the_same_grids(tmp_path, monkeypatch):
    """A first run builds the missing fields in worker processes (load_bank); each grid is the one
    build_distance_field gives in this process, and a second load builds nothing."""
    from drake_grasp.recognition import distance_field as df

    names = ["can_tuna", "can_soup", "jar_jam", "cup_plastic"]
    models = {n: object_models.get_model(n) for n in names}
    monkeypatch.setenv("DRAKE_GRASP_FIELD_WORKERS", "2")
    assert df._build_workers(len(names)) == 2
    calls = []
    real = df.FieldBuild
    monkeypatch.setattr(df, "FieldBuild", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    bank, built = df.load_bank(models, cache=tmp_path)
    assert sorted(built) == sorted(names) and [sorted(c) for c in calls] == [sorted(names)]
    for n in names:
        want = build_distance_field(models[n].load_mesh(), name=n)
        np.testing.assert_array_equal(bank.field(n).grid, want.grid)
        np.testing.assert_array_equal(bank.field(n).origin, want.origin)
    _, built = df.load_bank(models, cache=tmp_path)
    assert built == [] and len(calls) == 1


def test_a_first_run_from_a_plain_script_builds_its_fields_in_parallel(tmp_path):
    """A user's script without a ``__main__`` guard: the worker processes must not re-run it (they are
    fresh interpreters), so it runs once and every field is built by a worker."""
    import os
    import subprocess
    import sys

    names = ["can_tuna", "jar_jam", "cup_plastic", "bowl_small"]
    script = tmp_path / "first_run.py"
    script.write_text(
        "from drake_grasp.objects.models import get_model\n"
        "from drake_grasp.recognition import distance_field as df\n"
        "real = df.load_or_build_field\n"
        "df.load_or_build_field = lambda *a, **k: (lambda r: (print('built here', a[0]) if r[1] else None) or r)(real(*a, **k))\n"
        "print('script ran')\n"
        f"bank, built = df.load_bank({{n: get_model(n) for n in {names!r}}}, cache={str(tmp_path / 'cache')!r})\n"
        "print('built', sorted(built))\n")
    out = subprocess.run([sys.executable, str(script)], env={**os.environ, "DRAKE_GRASP_FIELD_WORKERS": "2"},
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert lines.count("script ran") == 1
    assert lines[-1] == f"built {sorted(names)}"
    assert not any(line.startswith("built here") for line in lines)  # all by the workers
    assert "worker failed" not in out.stderr


def test_database_fields_are_compact(database):
    assert database.bank.data.dtype == np.uint8
    cells = sum(int(np.prod(s)) for s in database.bank.shapes)
    assert database.bank.nbytes < cells + 4096  # one byte per cell


# ---------------------------------------------------------------------------------------------------
# Fitting clean synthetic clusters


@pytest.mark.parametrize("name,x,y,yaw", QUERIES, ids=[q[0] for q in QUERIES])
def test_true_model_ranks_first_at_the_right_pose(database, meshes, models, name, x, y, yaw):
    points = _cluster(meshes, name, x, y, yaw)
    dets = recognize_cluster(points, TABLE_Z, database, calibration=FALLBACK_CALIBRATION)
    best = dets[0]
    assert best.model == name, [(d.model, round(d.score * 1e3, 2)) for d in dets[:4]]
    assert best.object_class == models[name].object_class
    assert math.hypot(best.x - x, best.y - y) < 0.005
    assert abs(best.X_WO[2, 3] - TABLE_Z) < 1e-9  # z from the table plane
    if not models[name].symmetric:
        period = math.pi if models[name].object_class == "box" else 2 * math.pi  # a box turned half way
        assert _yaw_error(best.yaw, yaw, period) < math.radians(5)
    else:
        assert best.yaw == 0.0
    np.testing.assert_allclose(best.X_WO[:3, :3] @ best.X_WO[:3, :3].T, np.eye(3), atol=1e-12)
    assert best.score < 0.0015
    assert [d.score for d in dets] == sorted(d.score for d in dets)


# One model per class that has a close same-class sibling in the database (and in SUBSET).
NOVEL_QUERIES = [
    ("bottle_water_large", 0.66, 0.00, 0.4), ("bowl_soup", 0.70, 0.05, 0.0), ("box_tea", 0.63, 0.06, 0.4),
    ("can_pet_food", 0.66, -0.05, 0.0), ("cup_plastic", 0.62, 0.08, 0.0), ("jar_jam", 0.72, 0.12, 0.0),
    ("mug_classic", 0.64, 0.02, math.pi / 2), ("pitcher_jug", 0.68, -0.02, math.pi / 2),
    ("tumbler_water", 0.60, -0.10, 0.0), ("vase_round", 0.69, 0.09, 0.0), ("wine_glass_coupe", 0.66, 0.0, 0.0),
]


def test_excluding_the_true_model_puts_a_sibling_first_for_most_classes(database, meshes, models):
    assert len({models[q[0]].object_class for q in NOVEL_QUERIES}) == len(NOVEL_QUERIES) == 11
    firsts = {}
    for name, x, y, yaw in NOVEL_QUERIES:
        dets = recognize_cluster(_cluster(meshes, name, x, y, yaw), TABLE_Z, database, exclude=[name],
                                 calibration=FALLBACK_CALIBRATION)
        assert name not in [d.model for d in dets]
        firsts[name] = (dets[0].model, dets[0].object_class == models[name].object_class)
    assert sum(same for _, same in firsts.values()) >= 8, firsts


def test_detections_are_deterministic_and_respect_top(database, meshes):
    points = _cluster(meshes, "mug_classic", 0.64, 0.02, math.pi / 2)
    a = recognize_cluster(points, TABLE_Z, database, top=4, calibration=FALLBACK_CALIBRATION)
    b = recognize_cluster(points.copy(), TABLE_Z, database, top=4, calibration=FALLBACK_CALIBRATION)
    assert len(a) == 4
    assert [(d.model, d.score, d.x, d.y, d.yaw) for d in a] == [(d.model, d.score, d.x, d.y, d.yaw) for d in b]
    big = recognize_cluster(points, TABLE_Z, database, top=100, calibration=FALLBACK_CALIBRATION)
    assert len(big) <= len(database)
    assert len({d.model for d in big}) == len(big)


def test_tilted_table_plane_puts_the_model_on_the_plane(database, meshes):
    points = _cluster(meshes, "can_soup", 0.62, 0.05, 0.0)
    normal = np.array([0.0, 0.0, 1.0])
    table = TablePlane(normal, -TABLE_Z, np.zeros((3, 2)), 1000)
    X_WT = table_frame(table)
    np.testing.assert_allclose(X_WT[:3, 3], [0, 0, TABLE_Z])
    best = recognize_cluster(points, table, database, calibration=FALLBACK_CALIBRATION)[0]
    assert best.model == "can_soup"
    tilted = TablePlane(np.array([0.02, 0.0, 1.0]) / np.linalg.norm([0.02, 0.0, 1.0]), -TABLE_Z, np.zeros((3, 2)), 1)
    det = recognize_cluster(points, tilted, database, top=1, calibration=FALLBACK_CALIBRATION)[0]
    origin = det.X_WO[:3, 3]
    assert abs(tilted.height_above(origin[None])[0]) < 1e-9  # O sits on the plane
    np.testing.assert_allclose(det.X_WO[:3, 2], tilted.normal, atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# Probabilities


def test_probabilities_are_in_unit_interval_and_fall_with_the_score(database, meshes, tmp_path):
    dets = recognize_cluster(_cluster(meshes, "jar_jam", 0.72, 0.12, 0.0), TABLE_Z, database, top=10,
                             calibration=FALLBACK_CALIBRATION)
    p = np.array([d.probability for d in dets])
    assert np.all((p >= 0) & (p <= 1))
    assert np.all(np.diff(p) <= 1e-12)  # sorted by score, so never increasing
    s = np.linspace(0.0, 0.05, 2001)
    curves = [FALLBACK_CALIBRATION, RecognitionCalibration("logistic", {"k": 0.9, "s0": 0.003, "w": 0.0004}),
              RecognitionCalibration("two_gaussians", {"k": 0.9, "correct_mean": 0.002, "correct_sd": 0.001,
                                                       "incorrect_mean": 0.004, "incorrect_sd": 0.0005})]
    committed = load_calibration()
    curves.append(committed)
    for cal in curves:
        q = cal.probability(s)
        assert np.all((q >= 0) & (q <= 1)), cal
        assert np.all(np.diff(q) <= 1e-12), cal


def test_fallback_is_the_original_curve_with_a_warning(tmp_path):
    with pytest.warns(CalibrationWarning, match="not found"):
        cal = load_calibration(tmp_path / "missing.json")
    assert cal is FALLBACK_CALIBRATION
    s = 0.003
    pc = math.exp(-0.5 * ((s - 0.002335) / 0.000622) ** 2) / 0.000622
    pi = math.exp(-0.5 * ((s - 0.003524) / 0.000769) ** 2) / 0.000769
    assert cal.probability(s) == pytest.approx(0.8 * pc / (pc + pi), rel=1e-9)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.warns(CalibrationWarning, match="unusable"):
        assert load_calibration(bad) is FALLBACK_CALIBRATION
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"kind": "logistic", "parameters": {"k": 0.95, "s0": 0.002, "w": 0.0003}}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = load_calibration(good)
    assert cal.kind == "logistic" and cal.probability(0.002) == pytest.approx(0.475)


# ---------------------------------------------------------------------------------------------------
# Bad input


def test_bad_input_raises_typed_readable_errors(database, meshes):
    points = _cluster(meshes, "can_soup", 0.62, 0.05, 0.0)
    kw = dict(calibration=FALLBACK_CALIBRATION)
    with pytest.raises(ClusterTooSmallError, match="299 points.*at least 300"):
        recognize_cluster(points[:299], TABLE_Z, database, **kw)
    with pytest.raises(EmptyDatabaseError, match="all 34 models"):
        recognize_cluster(points, TABLE_Z, database, exclude=SUBSET, **kw)
    with pytest.raises(UnknownModelError, match="can_sop.*did you mean 'can_soup'"):
        recognize_cluster(points, TABLE_Z, database, exclude=["can_sop"], **kw)
    with pytest.raises(KeyError):  # UnknownModelError is a KeyError too
        recognize_cluster(points, TABLE_Z, database, exclude="nothing_like_it", **kw)
    nan = points.copy()
    nan[7, 1] = np.nan
    with pytest.raises(InvalidPointsError, match="1 of .* NaN or infinite"):
        recognize_cluster(nan, TABLE_Z, database, **kw)
    with pytest.raises(InvalidPointsError, match=r"shape \(N, 3\)"):
        recognize_cluster(points[:, :2], TABLE_Z, database, **kw)
    with pytest.raises(ValueError, match="top"):
        recognize_cluster(points, TABLE_Z, database, top=0, **kw)
    with pytest.raises(EmptyDatabaseError):
        load_recognition_database({})
    # Every recognition error is a ValueError, so callers can catch one type.
    assert issubclass(ClusterTooSmallError, ValueError) and issubclass(NoClusterError, ValueError)


# ---------------------------------------------------------------------------------------------------
# Drake system, report and drawing


def _segmentation_of(*clusters):
    table = TablePlane(np.array([0.0, 0.0, 1.0]), -TABLE_Z, np.zeros((3, 2)), 1000)
    from drake_grasp.perception.segmentation import Cluster, principal_box

    out = []
    for points in clusters:
        X_WB, extents = principal_box(points, table.normal, table.offset)
        out.append(Cluster(points, points.mean(axis=0), X_WB, extents))
    return SegmentationResult(table, out, "")


def test_object_recognizer_system_recognises_every_cluster(database, meshes):
    rec = ObjectRecognizer(database, top=3, calibration=FALLBACK_CALIBRATION)
    assert rec.get_input_port(0).get_name() == "segmentation"
    assert rec.get_output_port(0).get_name() == "detections"
    assert rec.segmentation_input_port.get_index() == 0 and rec.detections_output_port.get_index() == 0
    context = rec.CreateDefaultContext()
    seg = _segmentation_of(_cluster(meshes, "box_tea", 0.63, 0.06, 0.4), _cluster(meshes, "can_soup", 0.7, -0.15, 0.0))
    rec.segmentation_input_port.FixValue(context, seg)
    scene = rec.detections_output_port.Eval(context)
    assert isinstance(scene, SceneDetections) and len(scene) == 2
    assert all(isinstance(r, RecognitionResult) and r.ok and len(r.detections) == 3 for r in scene.results)
    assert [r.cluster_index for r in scene.results] == [0, 1]
    assert scene[0].detections[0].model == "box_tea" and scene[1].detections[0].model == "can_soup"
    # Nothing segmented: no results and a reason, not an exception.
    rec.segmentation_input_port.FixValue(context, SegmentationResult(None, [], "no table plane found"))
    empty = rec.detections_output_port.Eval(context)
    assert len(empty) == 0 and "no table plane found" in empty.reason
    # Configuration errors surface when the diagram is built.
    with pytest.raises(UnknownModelError):
        ObjectRecognizer(database, exclude=["no_such_model"], calibration=FALLBACK_CALIBRATION)
    novel = ObjectRecognizer(database, exclude=["box_tea"], top=2, calibration=FALLBACK_CALIBRATION)
    ctx = novel.CreateDefaultContext()
    novel.segmentation_input_port.FixValue(ctx, seg)
    assert "box_tea" not in [d.model for d in novel.detections_output_port.Eval(ctx)[0].detections]


def test_recognize_segmentation_reports_small_clusters_without_raising(database, meshes):
    seg = _segmentation_of(_cluster(meshes, "can_soup", 0.62, 0.05, 0.0)[:250])
    result = recognize_segmentation(seg, database, calibration=FALLBACK_CALIBRATION)
    assert not result.ok and "at least 300" in result.reason


def test_recognize_report_on_a_cloud(database, meshes):
    from drake_grasp.perception.synthetic_clouds import tabletop_cloud

    obj = _cluster(meshes, "bottle_water", 0.66, -0.04, 0.0)
    cloud = np.concatenate([tabletop_cloud([], seed=1), obj])
    report = recognize_report(cloud, database=database, true_model="bottle_water", top=5, seed=3)
    text = json.dumps(report)  # JSON-ready
    assert json.loads(text)["detections"][0]["model"] == "bottle_water"
    det = report["detections"][0]
    assert set(det) >= {"model", "pose", "score", "probability"}
    assert set(det["pose"]) >= {"x", "y", "yaw"}
    assert abs(det["pose"]["x"] - 0.66) < 0.005 and abs(det["pose"]["y"] + 0.04) < 0.005
    assert report["true_model"] == "bottle_water" and report["true_rank"] == 1
    assert report["timings"]["recognize_s"] > 0 and len(report["detections"]) == 5
    novel = recognize_report(cloud, database=database, true_model="bottle_water", exclude_self=True, top=5)
    assert "bottle_water" not in [d["model"] for d in novel["detections"]]
    assert novel["excluded"] == ["bottle_water"] and novel["true_rank"] is None
    with pytest.raises(NoClusterError, match="no object cluster"):
        recognize_report(tabletop_cloud([], seed=1), database=database)
    with pytest.raises(FileNotFoundError):
        recognize_report("/nonexistent/cloud.ply", database=database)


class _FakeMeshcat:
    def __init__(self):
        self.calls = []

    def Delete(self, path):
        self.calls.append(("Delete", path))

    def SetObject(self, path, shape, rgba):
        self.calls.append(("SetObject", path, shape, rgba))

    def SetTransform(self, path, X):
        self.calls.append(("SetTransform", path, X))


def test_draw_detections_sets_translucent_ghosts(database, meshes):
    from pydrake.geometry import Mesh

    dets = recognize_cluster(_cluster(meshes, "can_soup", 0.62, 0.05, 0.0), TABLE_Z, database, top=5,
                             calibration=FALLBACK_CALIBRATION)
    meshcat = _FakeMeshcat()
    draw_detections(meshcat, dets, top=3, database=database)
    objects = [c for c in meshcat.calls if c[0] == "SetObject"]
    transforms = [c for c in meshcat.calls if c[0] == "SetTransform"]
    assert meshcat.calls[0] == ("Delete", "detections")
    assert len(objects) == 3 and len(transforms) == 3
    assert all(isinstance(c[2], Mesh) and abs(c[3].a() - 0.3) < 1e-9 for c in objects)
    np.testing.assert_allclose(transforms[0][2].GetAsMatrix4(), dets[0].X_WO)


def test_recognize_report_on_a_rendered_scenario(database):
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="box_tea", x=0.66, y=0.03, yaw=0.7)]
    report = recognize_report(scenario, database=database, top=3, seed=1)
    assert report["true_model"] == "box_tea" and report["true_rank"] == 1
    best = report["detections"][0]
    assert math.hypot(best["pose"]["x"] - report["true_pose"]["x"], best["pose"]["y"] - report["true_pose"]["y"]) < 0.005
    assert _yaw_error(best["pose"]["yaw"], report["true_pose"]["yaw"], math.pi) < math.radians(5)
    assert set(report["timings"]) == {"render_s", "segment_s", "recognize_s"}
    assert report["seed"] == 1 and scenario.seed == 0  # the caller's scenario is not modified
    novel = recognize_report(scenario, database=database, top=3, seed=1, exclude_self=True)
    assert novel["excluded"] == ["box_tea"] and novel["detections"][0]["object_class"] == "box"
