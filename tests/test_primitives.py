"""The primitive-shape representation (issue 14 item 1): fits to partial clouds, analytic grasps scored on
the shape, the representation in the combiner and the station."""

import numpy as np
import pytest

from drake_grasp.perception.primitives import (PrimitiveError, fit_primitives, primitive_mesh, surface_distance)
from drake_grasp.perception.segmentation import Cluster, TablePlane, principal_box

TABLE_Z = 0.72
TABLE = TablePlane(np.array([0.0, 0.0, 1.0]), -TABLE_Z, np.zeros((0, 2)), 0)


def _partial_cloud(mesh, p_W, yaw, rng, noise=0.001, n=4000):
    """Points of a mesh standing on the table at ``p_W``, seen from a camera toward -x, +z (the robot's
    side, above): the faces that look at the camera, with Gaussian noise."""
    import trimesh

    camera = np.array([0.0, 0.0, 1.45])
    points, faces = trimesh.sample.sample_surface(mesh, 4 * n, seed=int(rng.integers(1 << 30)))
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    p = points @ R.T + [p_W[0], p_W[1], TABLE_Z]
    normals = mesh.face_normals[faces] @ R.T
    visible = np.einsum("ij,ij->i", normals, camera - p) > 0
    p = p[visible][:n]
    return p + rng.normal(0.0, noise, p.shape)


def _cluster(points):
    X_WB, extents = principal_box(points, TABLE.normal, TABLE.offset)
    return Cluster(points, points.mean(axis=0), X_WB, extents)


def test_surface_distances_on_known_points():
    np.testing.assert_allclose(surface_distance("cylinder", [0.03, 0.1], [[0, 0, 0.05], [0.05, 0, 0.05],
                                                                        [0.04, 0, 0.12], [0.02, 0, 0.05]]),
                               [0.03, 0.02, np.hypot(0.01, 0.02), 0.01])
    np.testing.assert_allclose(surface_distance("box", [0.1, 0.06, 0.2], [[0, 0, 0.1], [0.07, 0, 0.1], [0, 0, 0.25]]),
                               [0.03, 0.02, 0.05])
    np.testing.assert_allclose(surface_distance("sphere", [0.05], [[0, 0, 0.05], [0, 0, 0.12]]), [0.05, 0.02])
    # The meshes put their base on z = 0.
    for kind, dims in (("cylinder", [0.03, 0.1]), ("box", [0.1, 0.06, 0.2]), ("sphere", [0.05])):
        mesh = primitive_mesh(kind, dims)
        assert mesh.is_watertight and abs(mesh.bounds[0, 2]) < 1e-9
        assert np.abs(surface_distance(kind, dims, mesh.vertices)).max() < 1e-3


def test_a_cans_radius_and_height_are_recovered_from_its_partial_cloud():
    import trimesh

    rng = np.random.default_rng(0)
    can = trimesh.creation.cylinder(radius=0.0335, height=0.101, sections=96)
    can.apply_translation([0, 0, 0.0505])
    fits = fit_primitives(_cluster(_partial_cloud(can, (0.65, -0.05), 0.3, rng)), TABLE)
    cylinder = next(f for f in fits if f.kind == "cylinder")
    assert fits[0].kind == "cylinder"  # it fits best
    assert abs(cylinder.dimensions[0] - 0.0335) < 0.005 and abs(cylinder.dimensions[1] - 0.101) < 0.005
    np.testing.assert_allclose(cylinder.X_WP[:2, 3], [0.65, -0.05], atol=0.005)
    assert cylinder.residual < 0.002
    assert 0.2 < cylinder.coverage < 0.7  # one side seen, not the back


def test_a_boxs_dimensions_are_recovered_from_its_partial_cloud():
    import trimesh

    rng = np.random.default_rng(1)
    box = trimesh.creation.box(extents=(0.13, 0.075, 0.07))
    box.apply_translation([0, 0, 0.035])
    fits = fit_primitives(_cluster(_partial_cloud(box, (0.62, 0.05), 0.7, rng)), TABLE)
    fit = next(f for f in fits if f.kind == "box")
    assert fits[0].kind == "box"
    np.testing.assert_allclose(np.sort(fit.dimensions[:2]), [0.075, 0.13], atol=0.005)
    assert abs(fit.dimensions[2] - 0.07) < 0.005
    np.testing.assert_allclose(fit.X_WP[:2, 3], [0.62, 0.05], atol=0.005)


def test_bad_clusters_are_clear_errors():
    points = np.random.default_rng(2).normal([0.6, 0, 0.75], 0.01, (10, 3))
    with pytest.raises(PrimitiveError, match="at least 30"):
        fit_primitives(_cluster(points), TABLE)
    with pytest.raises(PrimitiveError, match="no table"):
        fit_primitives(_cluster(points), None)
    with pytest.raises(PrimitiveError, match="unknown"):
        fit_primitives(_cluster(points), TABLE, kinds=("cone",))


def test_analytic_grasps_fit_the_gripper_and_score_on_the_shape():
    from drake_grasp.perception.primitives import PrimitiveFit
    from drake_grasp.planning.primitive import analytic_grasps, primitive_representation

    X_WP = np.eye(4)
    X_WP[:3, 3] = [0.65, 0.0, TABLE_Z]
    can = PrimitiveFit("cylinder", X_WP, np.array([0.0335, 0.101]), 0.001, 0.5, 1000)
    X_PG, widths = analytic_grasps(can)
    assert len(X_PG) > 20 and np.allclose(widths, 0.067)
    R = X_PG[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    # Side grasps approach the axis horizontally from outside; top grasps come straight down.
    side = np.abs(R[:, 2, 0]) < 1e-9
    p = X_PG[side, :3, 3]
    np.testing.assert_allclose(p[:, :2], 0.0, atol=1e-12)  # the origin (between the pads) on the axis
    assert np.all(np.abs(R[side, 2, 1]) < 1e-9)  # closing horizontal, across the diameter
    np.testing.assert_allclose(R[~side, :, 0], np.broadcast_to([0.0, 0.0, -1.0], (int((~side).sum()), 3)))
    rep = primitive_representation(can, 0.9)
    assert len(rep.proposals) > 10 and rep.proposals.confidence.min() > 0
    assert set(rep.proposals.source) == {"primitive:cylinder"}
    # The evaluator is regression over the scored proposals: it returns them at themselves, 0 far away.
    np.testing.assert_allclose(rep.evaluator(rep.proposals.X[:5]), rep.proposals.confidence[:5], atol=0.02)
    far = rep.proposals.X[:1].copy()
    far[0, :3, 3] += [0.3, 0.0, 0.0]
    assert rep.evaluator(far)[0] < 1e-6
    # Wider than the gripper every way: no grasp.
    drum = PrimitiveFit("cylinder", X_WP, np.array([0.08, 0.2]), 0.001, 0.5, 1000)
    assert len(analytic_grasps(drum)[0]) == 0 and len(primitive_representation(drum, 0.9).proposals) == 0


def test_the_combiner_weighs_primitives_as_more_detections():
    from drake_grasp.core import representation_weights
    from drake_grasp.curves import primitive_adequacy
    from drake_grasp.planning.cluster import plan_cluster_grasps
    from drake_grasp.planning.collaborative import combine_plans
    from drake_grasp.planning.primitive import primitive_representations
    import trimesh

    rng = np.random.default_rng(3)
    can = trimesh.creation.cylinder(radius=0.0335, height=0.101, sections=96)
    can.apply_translation([0, 0, 0.0505])
    cluster = _cluster(_partial_cloud(can, (0.65, -0.05), 0.3, rng))
    reps = primitive_representations(cluster, TABLE)
    assert reps and reps[0].model == "primitive:cylinder"
    assert [r.probability for r in reps] == sorted((r.probability for r in reps), reverse=True)
    np.testing.assert_allclose(reps[0].probability, primitive_adequacy(reps[0].fit.residual))
    plan = combine_plans(cluster, TABLE, plan_cluster_grasps(cluster, TABLE), reps)
    w_cluster, w = representation_weights([r.probability for r in reps])
    np.testing.assert_allclose(plan.weights, [w_cluster, *w])
    assert plan.representations == ("cluster", *(r.model for r in reps))
    assert len(plan.grasps) > 0


@pytest.mark.slow  # one settled scene, planned through the station
def test_the_station_plans_with_primitives_beside_the_detections():
    from drake_grasp.scenario import ObjectPlacement, Scenario
    from drake_grasp.station import build_station, plan_scenario

    scenario = Scenario(objects=[ObjectPlacement(model="can_soup", x=0.62, y=-0.05, yaw=0.5)])
    station = build_station(scenario, planner="collaborative+primitives", condition="novel")
    names = {s.get_name() for s in station.diagram.GetSystems()}
    assert {"primitive_fitter", "recognizer", "collaborative_planner"} <= names
    report, plan = plan_scenario(scenario, planner="collaborative+primitives", condition="novel")
    (per_object,) = plan.per_object
    assert any(r.startswith("primitive:") for r in per_object.representations)
    assert report.n_grasps > 0


def test_the_committed_adequacy_curve_is_what_its_committed_fits_give():
    import json

    from drake_grasp import paths
    from drake_grasp.calibration.primitives import ADEQUATE_DISTANCE, ROWS_FILE, fit_adequacy
    from drake_grasp.curves import load_primitive_calibration, primitive_adequacy
    from drake_grasp.objects.models import test_set

    folder = paths.models_dir() / "calibration"
    committed = json.loads((folder / "primitives.json").read_text())
    rows = [json.loads(line) for line in (folder / ROWS_FILE).read_text().splitlines() if line.strip()]
    assert not {r["object"] for r in rows} & set(test_set())  # training models only
    refit = fit_adequacy(rows)
    for k in ("k", "s0", "w"):
        assert refit["parameters"][k] == pytest.approx(committed["parameters"][k], rel=1e-4)
    assert refit["n_adequate"] == committed["n_adequate"] == sum(
        f["distance"] <= ADEQUATE_DISTANCE for r in rows for f in r["fits"])
    assert refit["log_loss"] < 0.7 * refit["log_loss_constant"]  # the residual tells adequate fits apart
    # The loader reads that curve: a clean fit (1.5 mm) is likely adequate, a poor one (4 mm) is not.
    assert load_primitive_calibration().parameters["s0"] == pytest.approx(committed["parameters"]["s0"])
    p_clean, p_poor = primitive_adequacy([0.0015, 0.004])
    assert p_clean > 0.8 and p_poor < 0.1


def test_the_calibration_refuses_test_models(tmp_path):
    from drake_grasp.calibration.primitives import run_primitive_calibration
    from drake_grasp.objects.models import test_set

    with pytest.raises(ValueError, match="training models only"):
        run_primitive_calibration(names=[sorted(test_set())[0]], work_dir=tmp_path, out_dir=tmp_path)


def test_a_wall_seen_face_on_is_no_huge_cylinder_and_flat_clusters_are_refused():
    import trimesh

    rng = np.random.default_rng(4)
    box = trimesh.creation.box(extents=(0.06, 0.12, 0.15))
    box.apply_translation([0, 0, 0.075])
    # Seen face-on (its 12 cm face toward the camera): a metre-radius cylinder would fit that face well.
    fits = fit_primitives(_cluster(_partial_cloud(box, (0.65, 0.0), np.pi / 2, rng)), TABLE)
    assert fits and fits[0].kind == "box"
    assert all(f.width < 0.2 for f in fits), [(f.kind, f.dimensions) for f in fits]
    flat = np.column_stack([rng.uniform(0.6, 0.7, 400), rng.uniform(-0.05, 0.05, 400), np.full(400, TABLE_Z + 0.002)])
    with pytest.raises(PrimitiveError, match="flat"):
        fit_primitives(_cluster(flat), TABLE)
