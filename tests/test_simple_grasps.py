"""The simple model-based grasp used for the robot's physics check."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from drake_grasp.objects.models import get_model
from drake_grasp.planning.simple_grasps import MAX_WIDTH, simple_grasp

X_WO = RigidTransform(RollPitchYaw(0, 0, 0.4), [0.64, -0.05, 0.72]).GetAsMatrix4()


def _check_frame(X):
    R = X[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_can_side_grasp_at_mid_height_through_the_axis():
    model = get_model("can_soup")
    g = simple_grasp(model, X_WO)
    _check_frame(g.X_WG)
    assert g.kind == "side"
    np.testing.assert_allclose(g.X_WG[:2, 3], X_WO[:2, 3], atol=1e-3)
    assert g.X_WG[2, 3] == pytest.approx(0.72 + model.dimensions[2] / 2, abs=1e-6)
    np.testing.assert_allclose(g.X_WG[:3, 0], [1, 0, 0], atol=1e-9)  # approach away from the robot
    assert g.section_width == pytest.approx(model.dimensions[0], abs=0.003)
    assert g.section_width < g.width <= 0.09


def test_bowl_is_pinched_at_the_rim_from_above():
    model = get_model("bowl_cereal")
    g = simple_grasp(model, X_WO)
    _check_frame(g.X_WG)
    assert g.kind == "rim"
    np.testing.assert_allclose(g.X_WG[:3, 0], [0, 0, -1], atol=1e-9)
    radius = np.hypot(*(g.X_WG[:2, 3] - X_WO[:2, 3]))
    assert radius == pytest.approx(model.dimensions[0] / 2, abs=0.01)


def test_object_wider_than_the_gripper_gets_a_grasp_that_cannot_fit():
    g = simple_grasp(get_model("box_large"), X_WO)
    assert g.section_width > MAX_WIDTH


@pytest.mark.parametrize("name", ["mug_tall", "wine_glass_white", "bottle_beer", "box_cracker"])
def test_side_grasps_fit_the_opening(name):
    g = simple_grasp(get_model(name), X_WO)
    _check_frame(g.X_WG)
    assert g.kind == "side" and g.section_width <= MAX_WIDTH
    assert abs(g.X_WG[2, 0]) < 1e-9  # horizontal approach
