"""Scenario dataclasses: YAML round trip, validation, camera placement."""

import numpy as np
import pytest

from drake_grasp.scenario import (
    ObjectPlacement,
    Scenario,
    camera_height,
    camera_pose,
    load_scenario,
    save_scenario,
    validate_scenario,
)


def test_yaml_round_trip(tmp_path):
    text = """
objects:
  - {model: a, x: 0.7, y: 0.1, yaw: 0.5}
  - {mesh: /tmp/m.obj, x: 0.6, y: -0.1}
torso_height: 0.2
camera: {disparity_noise_px: 0.3}
"""
    scenario = load_scenario(data=text)
    assert [o.model for o in scenario.objects] == ["a", ""]
    assert scenario.objects[1].mesh == "/tmp/m.obj"
    assert scenario.camera.disparity_noise_px == 0.3
    assert scenario.camera.width == 640  # defaults kept
    path = tmp_path / "s.yaml"
    save_scenario(scenario, path)
    assert load_scenario(path) == scenario


def test_defaults_follow_the_design():
    s = Scenario()
    assert 0.45 <= s.table.near_edge_x <= 0.5
    assert 0.0 <= s.torso_height <= 0.33
    assert camera_height(s) == pytest.approx(1.29 + s.torso_height)
    # 45 degree horizontal field of view at 640 px
    assert np.degrees(2 * np.arctan(320 / s.camera.focal_length_px)) == pytest.approx(45.0, abs=0.2)


def test_camera_looks_at_the_table_target():
    s = Scenario()
    X = camera_pose(s)
    R, p = X[:3, :3], X[:3, 3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    ray = np.asarray(s.camera.look_at) - p
    np.testing.assert_allclose(R[:, 2], ray / np.linalg.norm(ray), atol=1e-12)  # optical axis
    assert R[2, 1] < 0  # image "down" (+y) points down in the world
    assert R[2, 0] == pytest.approx(0.0, abs=1e-12)  # no roll


@pytest.mark.parametrize(
    "text, message",
    [
        ("torso_height: 0.5", "torso_height"),
        ("objects: [{model: a, mesh: b}]", "exactly one"),
        ("objects: [{x: 0.7}]", "exactly one"),
        ("objects: [{model: a, x: 2.0}]", "not above the table"),
        ("objects: [{model: a, y: .nan}]", "not finite"),
        ("camera: {random_dropout: 1.5}", "random_dropout"),
    ],
)
def test_invalid_scenarios_are_rejected(text, message):
    with pytest.raises(ValueError, match=message):
        load_scenario(data=text)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.yaml")


def test_validate_accepts_defaults_with_an_object_and_refuses_the_same_object_off_the_table():
    good = Scenario(objects=[ObjectPlacement(model="x")])
    assert validate_scenario(good) is None  # no error: the defaults put the object on the table
    table = good.table
    off = Scenario(objects=[ObjectPlacement(model="x", x=table.near_edge_x + table.depth + 0.01)])
    with pytest.raises(ValueError, match="is not above the table"):
        validate_scenario(off)
