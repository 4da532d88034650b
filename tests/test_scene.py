"""The tabletop scene in the station: settled objects, the head camera cloud, segmentation, determinism."""

import numpy as np
import pytest

from drake_grasp.objects import models as object_models
from drake_grasp.objects.models import UnknownModelError, load_database
from drake_grasp.scenario import ObjectPlacement, load_scenario
from drake_grasp.station import build_station, look, observe, run_report, run_station


def _scenario(*placements, seed=0):
    scenario = load_scenario()
    scenario.objects = list(placements)
    scenario.seed = seed
    return scenario


def _one_per_class(names):
    database = load_database()
    seen, picked = set(), []
    for name in sorted(names):
        cls = database[name].object_class
        if cls not in seen:
            seen.add(cls)
            picked.append(name)
    return picked


TEST_OBJECTS = _one_per_class(object_models.test_set())


@pytest.mark.parametrize("name", TEST_OBJECTS[:5])
def test_one_cluster_at_the_object(name):
    placement = ObjectPlacement(model=name, x=0.66, y=0.03, yaw=0.7)
    obs, _, _ = look(_scenario(placement))
    seg = obs.segmentation
    assert seg.ok, seg.reason
    assert len(seg.clusters) == 1
    cluster = seg.clusters[0]
    assert cluster.n_points >= 300
    true = obs.true_poses[0].translation()
    assert np.hypot(*(cluster.centroid[:2] - true[:2])) < 0.03
    assert abs(seg.table.height - 0.72) < 0.003


def test_object_settles_on_the_table():
    name = TEST_OBJECTS[0]
    obs, station, context = look(_scenario(ObjectPlacement(model=name, x=0.7, y=-0.05, yaw=1.0)))
    X_WO = obs.true_poses[0]
    # Resting on the table top: neither floating nor sunk in (hydroelastic penetration is tiny).
    assert X_WO.translation()[2] == pytest.approx(0.72, abs=0.002)
    assert X_WO.rotation().matrix()[2, 2] > np.cos(np.deg2rad(1.0))  # still upright
    plant = station.plant
    plant_context = plant.GetMyContextFromRoot(context)
    v = plant.GetVelocities(plant_context)
    body = plant.GetBodyByName(station.objects[0].body_name, station.objects[0].instance)
    assert np.abs(v[body.floating_velocities_start_in_v():][:6]).max() < 1e-3
    np.testing.assert_allclose(X_WO.translation()[:2], [0.7, -0.05], atol=2e-3)


def test_same_seed_same_cloud_other_seed_other_cloud():
    name = TEST_OBJECTS[0]
    clouds = []
    for seed in (5, 5, 6):
        obs, _, _ = look(_scenario(ObjectPlacement(model=name), seed=seed))
        clouds.append(obs.points)
    np.testing.assert_array_equal(clouds[0], clouds[1])
    assert clouds[0].shape != clouds[2].shape or not np.array_equal(clouds[0], clouds[2])


def test_several_objects_give_several_clusters():
    names = TEST_OBJECTS[:3]
    placements = [ObjectPlacement(model=n, x=0.68, y=y) for n, y in zip(names, (-0.2, 0.0, 0.2))]
    obs, _, _ = look(_scenario(*placements))
    seg = obs.segmentation
    assert len(seg.clusters) == 3, seg.reason
    for pose in obs.true_poses:
        p = pose.translation()
        nearest = min(np.hypot(*(c.centroid[:2] - p[:2])) for c in seg.clusters)
        assert nearest < 0.04


def test_user_mesh_in_the_scene(tmp_path):
    import trimesh

    mesh = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=40)
    path = tmp_path / "my_can.stl"
    mesh.export(path)
    obs, _, _ = look(_scenario(ObjectPlacement(mesh=str(path), x=0.65, y=0.0)))
    assert len(obs.segmentation.clusters) == 1
    assert obs.segmentation.clusters[0].extents[2] == pytest.approx(0.1, abs=0.012)


def test_unknown_model_is_a_clear_error():
    with pytest.raises(UnknownModelError):
        build_station(_scenario(ObjectPlacement(model="no_such_model_xyz")))


def test_an_empty_table_is_clear_at_the_first_look():
    report = run_report(run_station(build_station(_scenario())))
    assert report.stopped == "table clear" and report.attempts == [] and report.objects == []
    assert not report.success and report.timings["sim_time_s"] < 1.0


def test_the_camera_rides_on_the_torso():
    """The head camera is mounted on the torso: a higher torso sees the table from higher up, and the cloud
    is expressed with the pose the robot's kinematics give."""
    def camera_height(torso):
        scenario = _scenario(ObjectPlacement(model=TEST_OBJECTS[0]))
        scenario.torso_height = torso
        station = build_station(scenario)
        _, context = observe(station)
        pose = station.camera.pose
        X_WC = pose.X_WC_output_port.Eval(pose.GetMyContextFromRoot(context))
        table_z = station.segmentation(context).table.height
        return X_WC.translation()[2], table_z

    (low, table_low), (high, table_high) = camera_height(0.1), camera_height(0.3)
    assert high - low == pytest.approx(0.2, abs=1e-9)
    # The perceived table stays where it is: the cloud follows the camera's pose.
    assert table_low == pytest.approx(0.72, abs=0.004) and table_high == pytest.approx(0.72, abs=0.004)
