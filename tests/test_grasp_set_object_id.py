"""GraspSet's object_id column: which perceived object each grasp is for."""

import numpy as np
import pytest

from drake_grasp.core import GraspSet


def _poses(n):
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, 0, 3] = np.arange(n)
    return X


def test_default_is_unknown_and_survives_derivation(tmp_path):
    g = GraspSet(_poses(4), 0.05, [0.1, 0.9, 0.5, 0.7], "cluster", object_id=[0, 1, 1, 2])
    assert GraspSet(_poses(2), 0.05).object_id.tolist() == [-1, -1]
    s = g.sorted()
    assert s.object_id.tolist() == [1, 2, 1, 0]  # follows its grasp
    assert g[[3, 0]].object_id.tolist() == [2, 0]
    assert g[np.array([True, False, False, True])].object_id.tolist() == [0, 2]
    assert g.transform(np.eye(4)).object_id.tolist() == [0, 1, 1, 2]
    assert g.with_confidence(0.3).object_id.tolist() == [0, 1, 1, 2]
    both = GraspSet.concatenate([g, GraspSet(_poses(1), 0.05)])
    assert both.object_id.tolist() == [0, 1, 1, 2, -1]
    assert g.with_object_id(5).object_id.tolist() == [5, 5, 5, 5]
    path = tmp_path / "g.npz"
    g.save(path)
    assert GraspSet.load(path).object_id.tolist() == [0, 1, 1, 2]


def test_files_without_the_column_load_as_unknown(tmp_path):
    path = tmp_path / "old.npz"
    np.savez(path, X=_poses(2), width=np.full(2, 0.05), confidence=np.zeros(2), source=np.array(["a", "b"]))
    assert GraspSet.load(path).object_id.tolist() == [-1, -1]


@pytest.mark.parametrize("bad", [[0.5, 1.0], [-2, 0], [[0, 1]], [0, 1, 2]])
def test_bad_object_ids_are_rejected(bad):
    with pytest.raises(ValueError, match="object_id"):
        GraspSet(_poses(2), 0.05, object_id=bad)


def test_column_is_read_only():
    g = GraspSet(_poses(2), 0.05, object_id=[0, 1])
    with pytest.raises(ValueError):
        g.object_id[0] = 3
