"""The viewer's aim and the choice of grasps drawn (no browser: tests/test_browser.py looks at the pages)."""

import numpy as np
import pytest

from drake_grasp.core import GraspSet
from drake_grasp.grasp_drawing import draw_grasps, first_per_object
from drake_grasp.perception.segmentation import Cluster, SegmentationResult
from drake_grasp.visualization import aim_view, view_target


def _cluster(x, y, height):
    X_WB = np.eye(4)
    X_WB[:3, 3] = [x, y, 0.72]
    return Cluster(np.zeros((1, 3)), np.array([x, y, 0.72 + height / 2]), X_WB, np.array([0.05, 0.05, height]))


def test_the_view_aims_at_the_middle_of_the_first_cluster_else_the_cloud():
    result = SegmentationResult(None, [_cluster(0.6, -0.1, 0.2), _cluster(0.8, 0.2, 0.1)])
    np.testing.assert_allclose(view_target(result), [0.6, -0.1, 0.82])
    points = np.array([[0.0, 0.0, 0.7], [1.0, 1.0, 0.7], [0.5, 0.2, 0.9]])
    np.testing.assert_allclose(view_target(SegmentationResult(None, []), points), [0.5, 0.2, 0.7])
    assert view_target(SegmentationResult(None, [])) is None


def test_aiming_at_a_non_finite_point_is_an_error():
    from pydrake.geometry import Meshcat

    with pytest.raises(ValueError, match="finite"):
        aim_view(Meshcat(), [np.nan, 0.0, 0.7])


def test_drawing_keeps_the_best_grasps_of_every_object():
    ids = np.array([0, 0, 0, 1, 0, 2, 1, 1])
    np.testing.assert_array_equal(first_per_object(ids, 2), [0, 1, 3, 5, 6])
    assert len(first_per_object(np.zeros(0, int), 3)) == 0

    from pydrake.geometry import Meshcat

    meshcat = Meshcat()
    grasps = GraspSet(np.tile(np.eye(4), (8, 1, 1)), np.full(8, 0.05), np.linspace(1, 0.3, 8), object_id=ids)
    draw_grasps(meshcat, grasps, per_object=1)
    assert [meshcat.HasPath(f"/drake/grasps/{i:03d}") for i in range(4)] == [True, True, True, False]
