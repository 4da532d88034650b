"""Cluster-based grasp planner on synthetic clusters with known geometry."""

import json
import warnings

import numpy as np
import pytest

from drake_grasp.execution import robot as pr2
from drake_grasp.planning.cluster import OK, REASON_TOO_FEW_POINTS, REASON_TOO_FLAT, REASON_TOO_WIDE, REJECT_COLLISION, REJECT_TABLE, ClusterPlannerParams, cluster_evaluator, evaluate_on_cluster, generate_candidates, plan_cluster_grasps, plan_segmentation, score_on_cluster
from drake_grasp.curves import CLUSTER_FALLBACK as FALLBACK_CALIBRATION, load_cluster_calibration as load_calibration
from drake_grasp.perception.segmentation import Cluster, principal_box, segment_cloud
from drake_grasp.perception.synthetic_clouds import ShapeSpec, tabletop_cloud

TABLE_Z = 0.72
CAL = FALLBACK_CALIBRATION  # tests do not depend on the committed curve


def _segment(spec: ShapeSpec, seed: int = 0):
    seg = segment_cloud(tabletop_cloud([spec], noise=0.0015, seed=seed))
    assert len(seg.clusters) == 1, seg.reason
    return seg.clusters[0], seg.table, seg


@pytest.fixture(scope="module")
def box():
    # 5 x 10 x 12 cm box turned by 0.4 rad: its short (5 cm) side is along yaw 0.4.
    spec = ShapeSpec("box", 0.66, -0.05, (0.05, 0.10, 0.12), yaw=0.4)
    return (spec, *_segment(spec))


@pytest.fixture(scope="module")
def cylinder():
    spec = ShapeSpec("cylinder", 0.64, 0.03, (0.066, 0.066, 0.11))
    return (spec, *_segment(spec, seed=1))


def _horizontal_distance_to_axis(X, spec):
    return np.hypot(X[:, 0, 3] - spec.x, X[:, 1, 3] - spec.y)


def _axis_angle(v, yaw):
    """Angle between the horizontal part of v and the undirected axis at ``yaw`` (rad, in [0, pi/2])."""
    a = np.arctan2(v[..., 1], v[..., 0]) - yaw
    a = np.mod(a, np.pi)
    return np.minimum(a, np.pi - a)


def test_box_best_grasps_are_centred_and_aligned(box):
    spec, cluster, table, _ = box
    plan = plan_cluster_grasps(cluster, table, calibration=CAL)
    assert plan.ok, plan.reason
    top = plan.grasps[:3]
    assert np.all(np.diff(plan.grasps.confidence) <= 0)
    assert np.all(np.diff(plan.raw_scores) <= 1e-9)
    assert set(plan.grasps.source) == {"cluster"}
    # Centred: the best within 1 cm of the box's vertical axis, the next ones (overhead grasps
    # stepped 2 cm along the long side) within 2.5 cm; all close across the 5 cm side (yaw 0.4).
    d = _horizontal_distance_to_axis(top.X, spec)
    assert d[0] < 0.01 and np.all(d < 0.025), d
    closing = top.X[:, :3, 1]
    assert np.all(_axis_angle(closing, spec.yaw) < np.deg2rad(8))
    # The best one leaves the object well inside the opening and has many points between the fingers.
    s = score_on_cluster(top.X[:1], cluster, table, widths=top.width[:1], calibration=CAL)
    assert s.outcome[0] == OK and s.n_between[0] >= 50
    assert abs(s.score[0] - plan.raw_scores[0]) < 1e-6


def test_overhead_grasp_advances_until_the_palm_reaches_the_top(box):
    spec, cluster, table, _ = box
    plan = plan_cluster_grasps(cluster, table, calibration=CAL)
    over = plan.grasps[plan.kinds == "overhead"]
    assert len(over)
    X = over.X[0]
    top = TABLE_Z + spec.size[2]
    palm_face_z = X[2, 3] - pr2.PALM_BOX_G[0][1]  # approach is straight down: the palm is above G
    # The advance stops at the last 5 mm step before the palm meets the (noisy) top face.
    assert 0.0 < palm_face_z - top < 0.012


def test_cylinder_best_grasps_are_centred(cylinder):
    spec, cluster, table, _ = cylinder
    plan = plan_cluster_grasps(cluster, table, calibration=CAL)
    assert plan.ok, plan.reason
    top = plan.grasps[:5]
    d = _horizontal_distance_to_axis(top.X, spec)
    overhead = top.X[:, 2, 0] < -0.99
    # Overhead grasps straddle the axis; side grasps stop with the palm at the near surface, so G
    # is a little past the axis (palm setback 4.2 cm vs radius 3.3 cm).
    assert np.all(d[overhead] < 0.012)
    assert np.all(d[~overhead] < 0.02)
    # Between the fingers the object leaves room: the section is about the diameter.
    assert np.all(np.abs(plan.section_width[:5] - spec.size[0]) < 0.015)


def test_side_grasps_are_stepped_in_height_for_tall_clusters_only(cylinder):
    spec, cluster, table, _ = cylinder
    params = ClusterPlannerParams()
    cand = generate_candidates(cluster, table, params)
    side = cand.kind == 1
    heights = np.unique(np.round(table.height_above(cand.p0[side]), 4))
    assert len(heights) >= 3 and np.allclose(np.diff(heights), params.side_height_step)
    # Horizontal approaches (z_G = the table normal), facing away from the robot.
    np.testing.assert_allclose(cand.R[side, :, 2], np.broadcast_to(table.normal, (side.sum(), 3)), atol=1e-9)
    assert np.all(cand.R[side, 0, 0] > 0)
    flat = ShapeSpec("box", 0.65, 0.0, (0.06, 0.08, 0.04))
    c2, t2, _ = _segment(flat)
    assert not np.any(generate_candidates(c2, t2, params).kind == 1)
    assert np.sum(generate_candidates(cluster, table, params).kind == 2) <= params.max_high_points


def test_wider_than_the_opening_in_every_direction_gives_no_grasp():
    spec = ShapeSpec("box", 0.68, 0.0, (0.15, 0.13, 0.10), yaw=0.2)
    cluster, table, _ = _segment(spec)
    plan = plan_cluster_grasps(cluster, table, calibration=CAL)
    assert not plan.ok
    assert len(plan.grasps) == 0 and len(plan.raw_scores) == 0
    assert plan.reason.startswith(REASON_TOO_WIDE), plan.reason
    assert plan.rejections.get("object wider than the opening", 0) > 0


def test_tiny_cluster_gives_no_grasp():
    rng = np.random.default_rng(0)
    pts = np.array([0.65, 0.0, TABLE_Z + 0.03]) + rng.normal(0, 0.003, (10, 3))
    X_WB, ext = principal_box(pts, np.array([0.0, 0.0, 1.0]), -TABLE_Z)
    _, table, _ = _segment(ShapeSpec("box", 0.65, 0.1, (0.05, 0.05, 0.05)))
    plan = plan_cluster_grasps(Cluster(pts, pts.mean(0), X_WB, ext), table, calibration=CAL)
    assert not plan.ok and plan.reason.startswith(REASON_TOO_FEW_POINTS), plan.reason
    # A flat one (a sheet 5 mm above the table) is too flat.
    flat = np.column_stack([rng.uniform(0.6, 0.7, 400), rng.uniform(-0.05, 0.05, 400), np.full(400, TABLE_Z + 0.005)])
    X_WB, ext = principal_box(flat, np.array([0.0, 0.0, 1.0]), -TABLE_Z)
    plan = plan_cluster_grasps(Cluster(flat, flat.mean(0), X_WB, ext), table, calibration=CAL)
    assert not plan.ok and plan.reason.startswith(REASON_TOO_FLAT), plan.reason


def test_evaluation_ranks_a_centred_grasp_above_an_offset_one(box, cylinder):
    for spec, cluster, table, _ in (box, cylinder):
        plan = plan_cluster_grasps(cluster, table, calibration=CAL)
        X = np.repeat(plan.grasps.X[:1], 3, axis=0)
        X[1, :3, 3] += 0.015 * X[1, :3, 1]  # 1.5 cm along the closing axis
        X[2, :3, 3] += 0.025 * X[2, :3, 2]  # 2.5 cm across the fingers
        c = evaluate_on_cluster(X, cluster, table, calibration=CAL)
        assert c[0] > c[1] and c[0] > c[2], c
        np.testing.assert_allclose(c[0], plan.grasps.confidence[0])
        # The evaluator closure and the advance search agree on the planned grasp.
        np.testing.assert_allclose(cluster_evaluator(cluster, table, calibration=CAL)(X), c)
        c_adv = evaluate_on_cluster(X[:1], cluster, table, advance=True, calibration=CAL)
        np.testing.assert_allclose(c_adv, c[:1], atol=0.05)


def test_evaluation_rejects_collisions_and_the_table(box):
    spec, cluster, table, _ = box
    plan = plan_cluster_grasps(cluster, table, calibration=CAL)
    X = np.repeat(plan.grasps.X[:1], 3, axis=0)
    # Pushed 1.5 cm further along the approach: the palm is in the object.
    X[1, :3, 3] += 0.015 * X[1, :3, 0]
    # A grasp below the table top.
    X[2, :3, 3] = [spec.x + 0.3, spec.y, TABLE_Z - 0.01]
    s = score_on_cluster(X, cluster, table, calibration=CAL)
    assert list(s.outcome) == [OK, REJECT_COLLISION, REJECT_TABLE]
    assert s.confidence[1] == 0 and s.confidence[2] == 0 and np.isinf(s.score[1])
    # With the advance search the pushed-in grasp backs off to a collision-free depth.
    adv = score_on_cluster(X[1:2], cluster, table, advance=True, calibration=CAL)
    assert adv.outcome[0] == OK and adv.advance[0] < 0


def test_evaluation_of_many_grasps_is_vectorised(cylinder):
    from drake_grasp.calibration.cluster import random_grasps_near

    spec, cluster, table, _ = cylinder
    X = random_grasps_near(cluster, 1000, np.random.default_rng(0))
    c = evaluate_on_cluster(X, cluster, table, calibration=CAL)
    assert c.shape == (1000,) and np.all((c >= 0) & (c <= 1))
    # One at a time gives the same answers.
    one = np.array([evaluate_on_cluster(X[i], cluster, table, calibration=CAL)[0] for i in range(0, 1000, 97)])
    np.testing.assert_allclose(one, c[::97])


@pytest.fixture(scope="module")
def wide_cylinder():
    # 8.4 cm: the default 8.6 cm opening leaves no room, so grasps are retried at the 9 cm maximum.
    spec = ShapeSpec("cylinder", 0.64, 0.0, (0.084, 0.084, 0.10))
    return (spec, *_segment(spec, seed=2))


@pytest.mark.parametrize("advance", [False, True])
@pytest.mark.parametrize("widths", [None, 0.05, 0.08])
@pytest.mark.parametrize("max_colliding", [0, 3])
def test_prefiltered_evaluation_equals_the_full_score(box, cylinder, wide_cylinder, advance, widths, max_colliding):
    """evaluate_on_cluster skips grasps its conservative test finds certainly rejected; its answers must
    equal score_on_cluster's on random grasps and on near-boundary ones (planned grasps moved by
    sub-millimetre to centimetre steps along each axis, where points sit on the gripper's faces)."""
    from drake_grasp.calibration.cluster import random_grasps_near
    from drake_grasp.planning.cluster import _surely_rejected

    rng = np.random.default_rng(3)
    P = ClusterPlannerParams(max_colliding_points=max_colliding)
    for spec, cluster, table, _ in (box, cylinder, wide_cylinder):
        planned = plan_cluster_grasps(cluster, table, params=P, calibration=CAL).grasps.X
        shifts = np.array([-0.01, -0.004, -0.0005, 0.0005, 0.004, 0.01])
        moved = []
        for axis in range(3):
            Xs = np.repeat(planned, len(shifts), axis=0)
            Xs[:, :3, 3] += (np.tile(shifts, len(planned))[:, None] * Xs[:, :3, axis])
            moved.append(Xs)
        X = np.concatenate([random_grasps_near(cluster, 400, rng), planned, *moved])
        fast = evaluate_on_cluster(X, cluster, table, widths=widths, advance=advance, params=P, calibration=CAL)
        full = score_on_cluster(X, cluster, table, widths=widths, advance=advance, params=P,
                                calibration=CAL).confidence
        np.testing.assert_array_equal(fast, full)
        assert (full > 0).sum() >= len(planned) // 2  # accepted grasps are in the comparison
        # The prefilter does decide many (else the test would not exercise it), and only rejected ones.
        w = P.openings[0] if widths is None else widths + P.opening_margin
        opening = np.full(len(X), np.clip(w, min(P.openings), max(P.openings)))
        back = 0.02 if advance else 0.0
        start = X[:, :3, 3] - back * X[:, :3, 0]
        skipped = _surely_rejected(np.asarray(cluster.points), X[:, :3, :3], start, opening, 2 * back, P)
        assert skipped.sum() > 0.2 * len(X)
        assert np.all(full[skipped] == 0)


def test_prefilter_margins_keep_points_just_outside_the_gripper(box):
    """Points 0.5 um outside a finger's inner face and ahead of the palm face do not collide in the exact
    score; the prefilter must not count them either (its margins point inwards)."""
    from drake_grasp.planning.cluster import PALM_FACE_X

    spec, cluster, table, _ = box
    X = plan_cluster_grasps(cluster, table, calibration=CAL).grasps.X[:1]
    half = 0.086 / 2
    tiny = 5e-7
    local = np.array([[-0.03, half - tiny, 0.0], [-0.03, -(half - tiny), 0.0], [0.0, half - tiny, 0.005],
                      [PALM_FACE_X + tiny, 0.0, 0.0], [PALM_FACE_X + tiny, 0.01, -0.01]])
    extra = local @ X[0, :3, :3].T + X[0, :3, 3]
    grown = Cluster(np.vstack([cluster.points, extra]), cluster.centroid, cluster.X_WB, cluster.extents)
    full = score_on_cluster(X, grown, table, calibration=CAL)
    assert full.confidence[0] > 0 and full.n_colliding[0] == 0
    assert evaluate_on_cluster(X, grown, table, calibration=CAL)[0] == full.confidence[0]


def test_planning_is_deterministic(box):
    spec, cluster, table, _ = box
    a = plan_cluster_grasps(cluster, table, calibration=CAL)
    b = plan_cluster_grasps(cluster, table, calibration=CAL)
    np.testing.assert_array_equal(a.grasps.X, b.grasps.X)
    np.testing.assert_array_equal(a.raw_scores, b.raw_scores)
    np.testing.assert_array_equal(a.kinds, b.kinds)
    # The same cloud seed gives the same grasps end to end.
    _, c2, t2, _ = (spec, *_segment(spec))
    np.testing.assert_array_equal(plan_cluster_grasps(c2, t2, calibration=CAL).grasps.X, a.grasps.X)


def test_widths_make_the_execution_open_to_the_checked_opening(cylinder):
    spec, cluster, table, _ = cylinder
    plan = plan_cluster_grasps(cluster, table, calibration=CAL)
    params = ClusterPlannerParams()
    opening = plan.grasps.width + params.opening_margin
    assert np.all(np.isin(np.round(opening, 9), np.round(params.openings, 9)))
    assert np.all(plan.section_width < opening)


def test_fallback_calibration_is_the_original_sigmoid():
    p = FALLBACK_CALIBRATION.probability([50.0, 200.0, -1e6, 1e6])
    np.testing.assert_allclose(p, [0.5, 0.95, 0.0, 1.0], atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(Warning):
            load_calibration("/nonexistent/cluster.json")
    assert load_calibration("/nonexistent/cluster.json", warn=False) is FALLBACK_CALIBRATION


def test_committed_calibration_if_any_is_valid():
    cal = load_calibration(warn=False)
    p = cal.probability(np.linspace(-100, 400, 51))
    assert np.all((p >= 0) & (p <= 1)) and np.all(np.diff(p) >= 0)


def test_leaf_system_ports(box):
    from drake_grasp.planning.systems import ClusterGraspPlanner

    spec, cluster, table, seg = box
    system = ClusterGraspPlanner(calibration=CAL)
    assert system.segmentation_input_port.get_name() == "segmentation"
    assert system.grasps_output_port.get_name() == "grasps"
    context = system.CreateDefaultContext()
    system.segmentation_input_port.FixValue(context, seg)
    grasps = system.grasps_output_port.Eval(context)
    expected = plan_segmentation(seg, calibration=CAL)
    np.testing.assert_array_equal(grasps.X, expected.grasps.X)
    assert np.all(grasps.object_id == expected.cluster_index)
    plan = system.plan_output_port.Eval(context)
    assert plan.reason == "" and len(plan.grasps) == len(grasps) and plan.reasons == ("",)
    np.testing.assert_array_equal(plan.per_object[0].raw_scores, plan_cluster_grasps(cluster, table, calibration=CAL).raw_scores)
    # No segmentation: an empty set with a reason.
    from drake_grasp.perception.segmentation import SegmentationResult

    system.segmentation_input_port.FixValue(context, SegmentationResult(None, [], "empty cloud"))
    assert len(system.grasps_output_port.Eval(context)) == 0
    assert "empty cloud" in system.plan_output_port.Eval(context).reason


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_a_user_cloud_is_read_and_planned(tmp_path, box, suffix):
    import open3d as o3d

    from drake_grasp.perception.clouds import read_cloud
    from drake_grasp.station import plan_cloud

    spec = box[0]
    cloud = tabletop_cloud([spec], noise=0.0015, seed=0)
    path = tmp_path / f"scan{suffix}"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)))
    report, plan = plan_cloud(read_cloud(path), planner="cluster", max_grasps=10, cluster_calibration=CAL)
    json.dumps(report.to_dict())  # JSON-ready
    assert report.n_grasps > 0 and len(report.grasps) == 10 and report.reason == ""
    g = report.grasps[0]
    assert np.isclose(np.linalg.norm(g["quaternion_wxyz"]), 1.0)
    assert set(report.timings) >= {"segment_s", "plan_s"}
    assert [r["confidence"] for r in report.grasps] == sorted((r["confidence"] for r in report.grasps), reverse=True)
    # A missing file, or one that is not a cloud, is a clear error.
    with pytest.raises(FileNotFoundError):
        read_cloud(tmp_path / "missing.ply")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ValueError):
        read_cloud(tmp_path / "notes.txt")


def test_draw_grasps_builds_a_gripper_per_grasp(box):
    from drake_grasp.grasp_drawing import confidence_colour, draw_grasps, gripper_sketch

    parts = gripper_sketch(pr2.DEFAULT_OPEN)
    assert [p[0] for p in parts][:3] == ["palm", "left", "right"]
    left = parts[1]
    assert left[1][1] - left[2][1] / 2 >= pr2.DEFAULT_OPEN / 2 - 1e-12  # outside the opening
    assert confidence_colour([0.0, 1.0]).shape == (2, 4)

    class FakeMeshcat:
        def __init__(self):
            self.objects, self.deleted = {}, []

        def Delete(self, path):
            self.deleted.append(path)

        def SetObject(self, path, shape, rgba):
            self.objects[path] = rgba

        def SetTransform(self, path, X):
            pass

    spec, cluster, table, _ = box
    grasps = plan_cluster_grasps(cluster, table, calibration=CAL).grasps
    m = FakeMeshcat()
    draw_grasps(m, grasps, prefix="g", max_grasps=3)
    assert m.deleted == ["g"] and len(m.objects) == 3 * len(parts)


def test_planner_system_in_a_diagram_after_the_segmenter(box):
    from pydrake.perception import BaseField, Fields, PointCloud
    from pydrake.systems.framework import DiagramBuilder

    from drake_grasp.perception.segmentation import PointCloudSegmenter
    from drake_grasp.planning.systems import ClusterGraspPlanner

    spec = box[0]
    points = tabletop_cloud([spec], noise=0.0015, seed=0)
    cloud = PointCloud(len(points), Fields(BaseField.kXYZs))
    cloud.mutable_xyzs()[:] = points.T
    builder = DiagramBuilder()
    segmenter = builder.AddSystem(PointCloudSegmenter())
    planner = builder.AddSystem(ClusterGraspPlanner(calibration=CAL))
    builder.Connect(segmenter.segmentation_output_port, planner.segmentation_input_port)
    builder.ExportInput(segmenter.point_cloud_input_port, "point_cloud")
    builder.ExportOutput(planner.grasps_output_port, "grasps")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    diagram.GetInputPort("point_cloud").FixValue(context, cloud)
    grasps = diagram.GetOutputPort("grasps").Eval(context)
    # Drake's PointCloud holds float32, so the segmentation differs in the last digits only.
    expected = plan_cluster_grasps(box[1], box[2], calibration=CAL).grasps
    assert len(grasps) and set(grasps.source) == {"cluster"}
    np.testing.assert_allclose(grasps.X[0], expected.X[0], atol=2e-3)
