"""GraspNet's GraspGroup array layout: the frame mapping on known grasps, lossless round trips, bad files."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drake_grasp.core import GraspSet
from drake_grasp.interchange import (
    FINGERTIP_X,
    GRASPNET_COLUMNS,
    PAD_HEIGHT,
    from_graspnet_array,
    load_graspnet,
    save_graspnet,
    to_graspnet_array,
)


def _graspnet_row(score, width, depth, R, t, object_id, height=0.02):
    return np.concatenate([[score, width, height, depth], np.asarray(R, float).ravel(), t, [object_id]])


def _graspnet_fingertips(row):
    """Where GraspNet puts the two fingertips' inner edges: x = depth, y = +-width/2 in its gripper frame."""
    R, t, width, depth = row[4:13].reshape(3, 3), row[13:16], row[1], row[3]
    return np.array([t + R @ [depth, s * width / 2, 0.0] for s in (1, -1)])


def _our_fingertips(grasps, i):
    X = grasps.X[i]
    return np.array([X[:3, 3] + X[:3, :3] @ [FINGERTIP_X, s * grasps.width[i] / 2, 0.0] for s in (1, -1)])


def test_a_known_graspnet_grasp_lands_with_its_fingertips_in_place():
    # Approach straight down (x_G = -z), closing along world y, fingertips 3 cm below the GraspNet centre.
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    row = _graspnet_row(0.7, 0.06, 0.03, R, [0.5, 0.0, 0.9], 2)
    grasps = from_graspnet_array(row)
    assert len(grasps) == 1
    np.testing.assert_allclose(grasps.X[0][:3, :3], R)
    # Our origin sits FINGERTIP_X behind the fingertips: 0.03 - 0.018 = 1.2 cm below the GraspNet centre.
    np.testing.assert_allclose(grasps.X[0][:3, 3], [0.5, 0.0, 0.9 - (0.03 - FINGERTIP_X)])
    np.testing.assert_allclose(_our_fingertips(grasps, 0), _graspnet_fingertips(row), atol=1e-12)
    assert grasps.width[0] == 0.06 and grasps.confidence[0] == 0.7 and grasps.object_id[0] == 2
    assert grasps.source[0] == "graspnet"


def test_our_grasps_export_into_graspnet_columns():
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, [0.6, -0.1, 0.8]
    grasps = GraspSet(X[None], 0.05, 0.9, "cluster", object_id=4)
    row = to_graspnet_array(grasps)[0]
    assert row.shape == (GRASPNET_COLUMNS,)
    np.testing.assert_allclose(row[[0, 1, 2, 3, 16]], [0.9, 0.05, PAD_HEIGHT, FINGERTIP_X, 4])
    np.testing.assert_array_equal(row[4:13].reshape(3, 3), R)  # row-major, as GraspGroup reshapes it
    np.testing.assert_array_equal(row[13:16], [0.6, -0.1, 0.8])
    np.testing.assert_allclose(_graspnet_fingertips(row), _our_fingertips(grasps, 0), atol=1e-12)


def test_a_file_round_trip_is_lossless(tmp_path):
    rng = np.random.default_rng(3)
    n = 40
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    X[:, :3, 3] = rng.uniform(-1, 1, (n, 3))
    grasps = GraspSet(X, rng.uniform(0, 0.09, n), rng.uniform(0, 1, n), "collaborative",
                      object_id=rng.integers(-1, 5, n))
    back = load_graspnet(save_graspnet(grasps, tmp_path / "g.npy"))
    np.testing.assert_array_equal(back.X, grasps.X)
    np.testing.assert_array_equal(back.width, grasps.width)
    np.testing.assert_array_equal(back.confidence, grasps.confidence)
    np.testing.assert_array_equal(back.object_id, grasps.object_id)
    assert len(load_graspnet(save_graspnet(GraspSet.empty(), tmp_path / "none.npy"))) == 0


def test_a_float32_graspgroup_file_imports_with_its_rotations_repaired(tmp_path):
    R = Rotation.from_euler("zyx", [0.7, 0.2, -0.4]).as_matrix()
    rows = np.stack([_graspnet_row(0.8, 0.04, 0.02, R, [0.1, 0.2, 0.3], 0)] * 3).astype(np.float32)
    np.save(tmp_path / "graspnet.npy", rows)  # as GraspGroup.save_npy writes its float32 array
    grasps = load_graspnet(tmp_path / "graspnet.npy")
    assert len(grasps) == 3
    np.testing.assert_allclose(grasps.rotations[0], R, atol=1e-6)
    np.testing.assert_allclose(grasps.rotations[0] @ grasps.rotations[0].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("mutate, message", [
    (lambda a: a[:, :16], "shape"),
    (lambda a: np.where(np.arange(17) == 13, np.nan, a), "non-finite"),
    (lambda a: np.where(np.arange(17) == 4, 2.0, a), "not a rotation"),
    (lambda a: np.where(np.arange(17) == 1, -0.01, a), "negative width"),
    (lambda a: np.where(np.arange(17) == 16, 1.5, a), "object ids"),
])
def test_bad_graspnet_arrays_are_clear_errors(mutate, message):
    good = _graspnet_row(0.5, 0.05, 0.02, np.eye(3), [0, 0, 0], 0)[None]
    from_graspnet_array(good)
    with pytest.raises(ValueError, match=message):
        from_graspnet_array(mutate(good))


def test_bad_graspnet_files_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_graspnet(tmp_path / "missing.npy")
    (tmp_path / "text.npy").write_text("not numpy")
    with pytest.raises(ValueError, match="text.npy"):
        load_graspnet(tmp_path / "text.npy")
    with pytest.raises(ValueError, match=r"\.npy"):
        save_graspnet(GraspSet.empty(), tmp_path / "g.npz")
    GraspSet.empty().save(tmp_path / "ours.npz")
    (tmp_path / "ours.npz").rename(tmp_path / "ours.npy")
    with pytest.raises(ValueError, match="npz archive"):
        load_graspnet(tmp_path / "ours.npy")


def test_plan_saves_graspnet_and_execute_reads_it(tmp_path):
    from drake_grasp.cli import main
    from drake_grasp.cli.inputs import load_grasps

    npy, npz = tmp_path / "grasps.npy", tmp_path / "grasps.npz"
    for path in (npy, npz):
        assert main(["plan", "--planner", "cluster", "--object", "can_soup", "--save-grasps", str(path)]) == 0
    ours, theirs = GraspSet.load(npz), load_grasps(npy)
    assert len(ours) > 0 and len(theirs) == len(ours)
    np.testing.assert_array_equal(theirs.X, ours.X)
    np.testing.assert_array_equal(theirs.confidence, ours.confidence)
    assert np.load(npy).shape == (len(ours), GRASPNET_COLUMNS)
