"""A second view from a raised torso, fused with the first (issue 14 item 2, the view itself)."""

import numpy as np
import pytest

from drake_grasp.perception.second_view import fuse_clouds, second_view_pose, surface_coverage


def test_the_second_viewpoint_is_raised_and_aimed_at_the_target():
    X_WC = np.eye(4)
    X_WC[:3, 3] = [0.0, 0.0, 1.3]
    target = np.array([0.65, -0.1, 0.78])
    X = second_view_pose(X_WC, target, raise_by=0.25)
    np.testing.assert_allclose(X[:3, 3], [0.0, 0.0, 1.55])
    z = X[:3, 2]
    np.testing.assert_allclose(np.cross(z, target - X[:3, 3]), 0.0, atol=1e-12)  # the optical axis hits it
    assert np.dot(z, target - X[:3, 3]) > 0 and X[2, 1] < 0  # looking at it, image rows downwards
    np.testing.assert_allclose(X[:3, :3] @ X[:3, :3].T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="torso rises at most"):
        second_view_pose(X_WC, target, raise_by=0.5)


def test_fusing_keeps_the_union_on_a_voxel_grid():
    a = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    b = np.array([[0.0005, 0.0, 0.0], [0.0, 0.2, 0.0], [np.nan, 0.0, 0.0]])
    fused = fuse_clouds(a, b, voxel=0.01)
    assert len(fused) == 3  # the two points within a voxel merge; NaN is dropped
    assert len(fuse_clouds()) == 0


@pytest.mark.slow  # one settled scene, rendered twice and planned on the fused cloud
def test_a_second_view_covers_more_of_the_object_and_is_planned_on():
    import trimesh

    from drake_grasp.objects.models import get_model
    from drake_grasp.perception.segmentation import nearest_cluster
    from drake_grasp.scenario import ObjectPlacement, Scenario
    from drake_grasp.station import build_station, look_again, observe

    scenario = Scenario(objects=[ObjectPlacement(model="mug_tall", x=0.66, y=-0.05, yaw=0.4)])
    station = build_station(scenario, planner="collaborative", condition="novel")
    _, context = observe(station)
    first = station.segmentation(context).clusters[0]
    target = first.X_WB[:3, 3] + [0.0, 0.0, first.extents[2] / 2]
    look = look_again(station, context, target)
    assert look.X_WC_second[2, 3] == pytest.approx(look.X_WC_first[2, 3] + 0.25)
    fused = look.segmentation.clusters[nearest_cluster(look.segmentation, target[:2])]
    mesh = trimesh.load(get_model("mug_tall").mesh_path, force="mesh")
    X_WO = station.object_poses(context)[0].GetAsMatrix4()
    before, after = surface_coverage(first.points, mesh, X_WO), surface_coverage(fused.points, mesh, X_WO)
    assert after > before + 0.03, (before, after)  # measured against the true mesh
    assert look.report.n_grasps > 0 and look.report.planner == "collaborative"
    # The novel condition is kept: the mug's own model is not among the detections.
    assert "mug_tall" not in [d["model"] for o in look.report.objects for d in o["detections"]]


@pytest.mark.slow  # one PR2 run with two looks
def test_the_executive_takes_a_second_view_when_the_object_is_cut_by_the_image_border():
    from drake_grasp.scenario import ObjectPlacement, Scenario
    from drake_grasp.station import build_station, run_report, run_station

    # The mug stands where the head camera's image cuts it; with a strict trust threshold its first plan
    # is not trusted, and the diagnosis asks for another view.
    scenario = Scenario(objects=[ObjectPlacement(model="mug_tall", x=0.62, y=-0.42, yaw=0.4)])
    station = build_station(scenario, planner="collaborative", condition="novel", second_view=True,
                            trust_threshold=0.99)
    assert "view_fusion" in {s.get_name() for s in station.diagram.GetSystems()}
    report = run_report(run_station(station))
    (view,) = report.second_views
    assert view["before"]["kind"] == "needs another view" and "image border" in view["before"]["reasons"][0]
    assert view["after"]["feasible"] and view["after"]["confidence"] > view["before"]["best_confidence"]
    assert report.success and report.attempts[0].grasp["confidence"] == view["after"]["confidence"]
    # Without a second view the station is as before: no fusion system, nothing recorded.
    plain = build_station(scenario, planner="collaborative", condition="novel")
    assert "view_fusion" not in {s.get_name() for s in plain.diagram.GetSystems()}


def test_the_hard_set_puts_each_object_across_the_image_border():
    from drake_grasp.experiments.hard_set import HARD_X, OUTSIDE_FRACTION, make_hard_jobs, view_edge_y
    from drake_grasp.objects.models import get_model, test_set
    from drake_grasp.perception.camera import head_camera_info
    from drake_grasp.scenario import camera_pose, load_scenario

    scenario = load_scenario()
    names = sorted(test_set())
    jobs = make_hard_jobs(names, seed=0, kinds=("border",))
    assert [j.name for j in jobs] == names and make_hard_jobs(names, seed=0, kinds=("border",)) == jobs
    X_WC, info = camera_pose(scenario), head_camera_info(scenario)
    for job in jobs:
        d = get_model(job.name).dimensions
        z = scenario.table.height + d[2] / 2
        edge = view_edge_y(scenario, HARD_X, z)
        # The image's last column, projected, passes through the border at (HARD_X, -edge, z) ...
        p_C = np.linalg.inv(X_WC) @ [HARD_X, -edge, z, 1.0]
        assert info.focal_x() * p_C[0] / p_C[2] + info.center_x() == pytest.approx(info.width() - 1, abs=1e-6)
        # ... and the object's centre lies beyond it by the stated share of its half-width.
        assert job.x == HARD_X and job.y == pytest.approx(-(edge + OUTSIDE_FRACTION * max(d[:2]) / 2))


def test_the_hard_set_hides_handles_and_shows_objects_edge_on():
    """Handled models get a scene with the handle pointing away from the camera and one with it pointing at
    the camera; boxes get one with the long side along the line of sight; round models only the border."""
    from drake_grasp.experiments.hard_set import YAW_JITTER, make_hard_jobs
    from drake_grasp.scenario import camera_pose, load_scenario

    p_WC = camera_pose(load_scenario())[:3, 3]
    names = ["mug_tall", "box_cracker", "can_soup"]
    jobs = make_hard_jobs(names, seed=0)
    kinds = [(j.name, j.tag.rstrip("0123456789.+-")) for j in jobs]
    assert kinds == [("mug_tall", "hard"), ("mug_tall", "hidden_handle"), ("mug_tall", "edge_on"),
                     ("box_cracker", "hard"), ("box_cracker", "edge_on"), ("can_soup", "hard")]
    assert len({j.key for j in jobs}) == len(jobs) and make_hard_jobs(names, seed=0) == jobs

    def off_view(job, flip=False):  # angle between the object's +x and the camera's line of sight (rad)
        view = np.arctan2(job.y - p_WC[1], job.x - p_WC[0])
        d = job.yaw + (np.pi if flip else 0.0) - view
        return abs(np.arctan2(np.sin(d), np.cos(d)))

    by_kind = {(j.name, k): j for j, (_, k) in zip(jobs, kinds)}
    assert off_view(by_kind["mug_tall", "hidden_handle"]) <= YAW_JITTER + 1e-9  # handle behind the body
    assert off_view(by_kind["mug_tall", "edge_on"], flip=True) <= YAW_JITTER + 1e-9  # handle at the camera
    box = by_kind["box_cracker", "edge_on"]
    assert min(off_view(box), off_view(box, flip=True)) <= YAW_JITTER + 1e-9  # long side along the view
    assert all(0.5 < j.x < 0.8 and abs(j.y) < 0.2 for j in jobs if not j.tag.startswith("hard"))
    with pytest.raises(ValueError, match="unknown hard-set kinds"):
        make_hard_jobs(names, kinds=("upside_down",))
    assert [j.tag[:4] for j in make_hard_jobs(names, kinds=("border",))] == ["hard"] * 3
