"""GraspSet: construction, validation, indexing, sorting, transforms, persistence."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drake_grasp.core import GraspSet, concatenate


def poses(n, seed=0):
    rng = np.random.default_rng(seed)
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    X[:, :3, 3] = rng.uniform(-0.1, 0.1, (n, 3))
    return X


def make(n=5, seed=0):
    conf = np.linspace(0.1, 0.9, n)
    src = np.array([f"rep{i % 2}" for i in range(n)])
    return GraspSet(poses(n, seed), np.full(n, 0.05), conf, src)


def test_columns_and_length():
    g = make(5)
    assert len(g) == 5
    assert g.X.shape == (5, 4, 4) and g.width.shape == (5,) and g.confidence.shape == (5,)
    assert g.source.tolist() == ["rep0", "rep1", "rep0", "rep1", "rep0"]
    np.testing.assert_array_equal(g.positions, g.X[:, :3, 3])
    np.testing.assert_array_equal(g.rotations, g.X[:, :3, :3])


def test_columns_are_read_only_copies():
    X = poses(3)
    g = GraspSet(X, 0.05)
    X[0, 0, 3] = 99.0  # the caller's array is copied
    assert g.X[0, 0, 3] != 99.0
    with pytest.raises(ValueError):
        g.confidence[0] = 1.0


def test_scalar_broadcast_and_defaults():
    g = GraspSet(poses(3), 0.04)
    np.testing.assert_array_equal(g.width, [0.04] * 3)
    np.testing.assert_array_equal(g.confidence, [0.0] * 3)
    assert g.source.tolist() == [""] * 3
    one = GraspSet(np.eye(4), 0.02, 0.5, "cluster")  # a single (4, 4) pose
    assert len(one) == 1 and one.source[0] == "cluster"


def test_integer_boolean_slice_indexing():
    g = make(6)
    assert isinstance(g[2], GraspSet) and len(g[2]) == 1
    np.testing.assert_array_equal(g[2].X[0], g.X[2])
    np.testing.assert_array_equal(g[-1].X[0], g.X[5])
    np.testing.assert_array_equal(g[-2].X[0], g.X[4])
    np.testing.assert_array_equal(g[1:4].confidence, g.confidence[1:4])
    np.testing.assert_array_equal(g[[4, 0]].confidence, g.confidence[[4, 0]])
    mask = g.confidence > 0.5
    np.testing.assert_array_equal(g[mask].confidence, g.confidence[mask])
    assert len(g[np.zeros(6, bool)]) == 0
    assert len(g[[]]) == 0
    with pytest.raises(IndexError):
        g[6]
    with pytest.raises(IndexError):
        g[np.ones(3, bool)]


def test_sorted_is_descending_and_stable():
    X = poses(5)
    g = GraspSet(X, 0.05, [0.5, 0.9, 0.5, 0.1, 0.9], ["a", "b", "c", "d", "e"])
    s = g.sorted()
    np.testing.assert_array_equal(s.confidence, [0.9, 0.9, 0.5, 0.5, 0.1])
    # Ties keep their original order: b before e, a before c.
    assert s.source.tolist() == ["b", "e", "a", "c", "d"]
    np.testing.assert_array_equal(s.X[0], X[1])
    assert g.top_k(2).source.tolist() == ["b", "e"]
    assert len(g.top_k(0)) == 0 and len(g.top_k(10)) == 5
    with pytest.raises(ValueError):
        g.top_k(-1)


def test_concatenate_and_empty():
    a, b = make(3, 0), make(2, 1)
    c = GraspSet.concatenate([a, b])
    assert len(c) == 5
    np.testing.assert_array_equal(c.X[3:], b.X)
    np.testing.assert_array_equal(concatenate([a, b]).confidence, c.confidence)
    assert len(GraspSet.concatenate([])) == 0
    e = GraspSet.empty()
    assert len(e) == 0 and e.X.shape == (0, 4, 4)
    assert len(GraspSet.concatenate([e, a, e])) == 3
    assert len(e.sorted()) == 0 and e.quaternions.shape == (0, 4)
    with pytest.raises(TypeError):
        GraspSet.concatenate([a, "not a set"])


def test_transform_left_multiplies():
    g = make(4)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    h = g.transform(T)
    np.testing.assert_allclose(h.X, T @ g.X)
    # A point of the grasp frame maps like p_A = R_AB p_B + p_AB.
    np.testing.assert_allclose(h.positions, g.positions @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_array_equal(h.confidence, g.confidence)
    with pytest.raises(ValueError):
        g.transform(np.diag([2.0, 1.0, 1.0, 1.0]))


def test_quaternions_and_from_pose_arrays_round_trip():
    g = make(7)
    q = g.quaternions  # wxyz
    ref = Rotation.from_matrix(g.rotations).as_quat()  # xyzw
    np.testing.assert_allclose(np.abs(q @ np.c_[ref[:, 3], ref[:, :3]].T).diagonal(), 1.0)
    h = GraspSet.from_pose_arrays(g.positions, q, g.width, g.confidence, g.source)
    np.testing.assert_allclose(h.X, g.X, atol=1e-12)
    # Identity quaternion (w first), unnormalised input is normalised.
    one = GraspSet.from_pose_arrays([0.1, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0], 0.03)
    np.testing.assert_allclose(one.rotations[0], np.eye(3))
    with pytest.raises(ValueError):
        GraspSet.from_pose_arrays([[0, 0, 0]], [[0, 0, 0, 0]], 0.03)
    with pytest.raises(ValueError):
        GraspSet.from_pose_arrays([[0, 0, 0]], [[1, 0, 0]], 0.03)


def test_repr_mentions_size_and_sources():
    r = repr(make(3))
    assert "n=3" in r and "rep0" in r
    assert repr(GraspSet.empty()) == "GraspSet(empty)"


@pytest.mark.parametrize("bad, match", [
    (lambda X: X[:, :3, :], "shape"),
    (lambda X: np.where(np.arange(16).reshape(4, 4) == 3, np.nan, X), "non-finite"),
    (lambda X: X * np.diag([1.1, 1, 1, 1]), "orthonormal"),
    (lambda X: X @ np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
    (lambda X: X + np.array([[0, 0, 0, 0]] * 3 + [[0.1, 0, 0, 0]]), "bottom row"),
])
def test_bad_poses_are_rejected(bad, match):
    with pytest.raises(ValueError, match=match):
        GraspSet(bad(poses(3)), 0.05)


def test_bad_columns_are_rejected():
    X = poses(3)
    with pytest.raises(ValueError, match="width must be >= 0"):
        GraspSet(X, [0.05, -0.01, 0.05])
    with pytest.raises(ValueError, match="length 3"):
        GraspSet(X, [0.05, 0.05])
    with pytest.raises(ValueError, match="non-finite"):
        GraspSet(X, 0.05, [0.1, np.nan, 0.2])
    with pytest.raises(ValueError, match="source"):
        GraspSet(X, 0.05, 0.5, ["a", "b"])


def test_save_load_round_trip(tmp_path):
    g = make(6)
    path = tmp_path / "grasps.npz"
    g.save(path)
    h = GraspSet.load(path)
    np.testing.assert_array_equal(h.X, g.X)
    np.testing.assert_array_equal(h.width, g.width)
    np.testing.assert_array_equal(h.confidence, g.confidence)
    assert h.source.tolist() == g.source.tolist()
    # No ".npz" appended to a name without it; empty sets round-trip too.
    other = tmp_path / "grasps.bin"
    GraspSet.empty().save(other)
    assert other.exists() and len(GraspSet.load(other)) == 0


def test_load_rejects_malformed_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip archive")
    with pytest.raises(ValueError, match="malformed"):
        GraspSet.load(junk)
    missing = tmp_path / "missing.npz"
    np.savez(missing, X=poses(2), width=np.zeros(2))
    with pytest.raises(ValueError, match="missing"):
        GraspSet.load(missing)
    shape = tmp_path / "shape.npz"
    np.savez(shape, X=poses(2), width=np.zeros(3), confidence=np.zeros(2), source=np.array(["a", "b"]))
    with pytest.raises(ValueError, match="width"):
        GraspSet.load(shape)
    nan = tmp_path / "nan.npz"
    X = poses(2)
    X[1, 0, 3] = np.nan
    np.savez(nan, X=X, width=np.zeros(2), confidence=np.zeros(2), source=np.array(["a", "b"]))
    with pytest.raises(ValueError, match="non-finite"):
        GraspSet.load(nan)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, X=poses(1), width=np.zeros(1), confidence=np.zeros(1),
             source=np.array([object()], dtype=object))
    with pytest.raises(ValueError):
        GraspSet.load(pickled)
    with pytest.raises(FileNotFoundError):
        GraspSet.load(tmp_path / "nope.npz")
