"""`GraspSet`: a column store of parallel-jaw grasps.

A grasp is the pose X_AG of the grasp frame G (origin midway between the fingertip pads, +x the
approach direction, +y the closing direction) in some frame A, plus the opening width. Each grasp
also carries a confidence, the name of the representation that proposed it and the index of the
perceived object it is for (-1 when unknown; in a scene with several objects, the segmented cluster).
"No grasp" is an empty set, never ``None``.

The columns are read-only numpy arrays, validated once at construction, so code that receives a
``GraspSet`` can trust the shapes and the rigidity of the poses.
"""

from __future__ import annotations

import os
import zipfile
from collections import Counter
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ._validation import as_poses, as_vector

#: Version tag written into saved files; bump on an incompatible layout change.
_FILE_FORMAT = 1
_FILE_KEYS = ("X", "width", "confidence", "source")


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _as_object_ids(object_id, n: int) -> np.ndarray:
    """(n,) int64 object indices from a scalar or an (n,) array of integers (>= -1)."""
    ids = np.asarray(object_id)
    if ids.ndim == 0:
        ids = np.full(n, ids)
    if ids.shape != (n,):
        raise ValueError(f"object_id must be an int or have shape ({n},), got shape {ids.shape}")
    if n and (ids.dtype.kind not in "iu" or ids.min() < -1):
        raise ValueError("object_id must hold integers >= -1 (-1: unknown object)")
    return np.array(ids, dtype=np.int64, copy=True)


class GraspSet:
    """Grasps as columns over arrays.

    Parameters
    ----------
    X : array_like, shape (N, 4, 4)
        Poses of the grasp frame (homogeneous rigid transforms). A single (4, 4) pose is accepted.
    width : array_like, shape (N,) or scalar
        Gripper opening in metres, >= 0. A scalar applies to every grasp.
    confidence : array_like, shape (N,) or scalar, default 0.0
        Confidence of success (nominally in [0, 1]; only finiteness is enforced).
    source : array_like of str, shape (N,) or str, default ""
        Name of the representation that proposed each grasp.
    object_id : array_like of int, shape (N,) or int, default -1
        Index of the perceived object each grasp is for (-1: unknown).

    Raises
    ------
    ValueError
        On wrong shapes, non-finite values, rotation blocks that are not orthonormal (tolerance
        1e-6), or negative widths.

    Notes
    -----
    Indexing with an int, a slice, an integer array or a boolean mask returns a new ``GraspSet``
    (an int gives a set of length 1). The columns are read-only; derive new sets instead of
    editing, e.g. with :meth:`with_confidence`.
    """

    __slots__ = ("_X", "_width", "_confidence", "_source", "_object_id")

    def __init__(self, X, width, confidence=0.0, source="", object_id=-1):
        X = np.array(as_poses(X, "X"), dtype=np.float64, copy=True)
        n = X.shape[0]
        width = np.array(as_vector(width, n, "width"), copy=True)
        if np.any(width < 0):
            raise ValueError(f"width must be >= 0, got minimum {width.min():g}")
        confidence = np.array(as_vector(confidence, n, "confidence"), copy=True)
        src = np.asarray(source)
        if src.ndim == 0:
            src = np.full(n, str(src))
        if src.ndim != 1 or src.shape[0] != n:
            raise ValueError(f"source must be a str or have shape ({n},), got shape {src.shape}")
        # Always a fixed-width unicode array: saves to .npz without pickle, compares fast.
        src = src.astype(str) if n else np.zeros(0, dtype="<U1")
        self._set(X, width, confidence, src, _as_object_ids(object_id, n))

    def _set(self, X, width, confidence, source, object_id):
        self._X = _readonly(X)
        self._width = _readonly(width)
        self._confidence = _readonly(confidence)
        self._source = _readonly(source)
        self._object_id = _readonly(object_id)

    @classmethod
    def _trusted(cls, X, width, confidence, source, object_id=None) -> "GraspSet":
        """Build from columns already known to be valid (derived sets skip re-validation)."""
        obj = cls.__new__(cls)
        if object_id is None:
            object_id = np.full(len(X), -1, dtype=np.int64)
        obj._set(np.ascontiguousarray(X), np.ascontiguousarray(width),
                 np.ascontiguousarray(confidence), np.ascontiguousarray(source),
                 np.ascontiguousarray(object_id, dtype=np.int64))
        return obj

    # -- constructors ------------------------------------------------------------------------
    @classmethod
    def empty(cls) -> "GraspSet":
        """Return a set with no grasps."""
        return cls._trusted(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0, "<U1"))

    @classmethod
    def from_pose_arrays(cls, p, quat_wxyz, width, confidence=0.0, source="") -> "GraspSet":
        """Build from positions and quaternions.

        Parameters
        ----------
        p : array_like, shape (N, 3)
            Grasp-frame origins.
        quat_wxyz : array_like, shape (N, 4)
            Orientations as quaternions (w, x, y, z); they are normalised, zero ones rejected.
        width, confidence, source
            As in the constructor.
        """
        p = np.asarray(p, dtype=np.float64)
        q = np.asarray(quat_wxyz, dtype=np.float64)
        if p.ndim == 1:
            p = p[None]
        if q.ndim == 1:
            q = q[None]
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"p must have shape (N, 3), got {p.shape}")
        if q.shape != (p.shape[0], 4):
            raise ValueError(f"quat_wxyz must have shape ({p.shape[0]}, 4), got {q.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError("p and quat_wxyz must be finite")
        if np.any(np.linalg.norm(q, axis=1) < 1e-12):
            raise ValueError("quat_wxyz contains a zero quaternion")
        X = np.tile(np.eye(4), (p.shape[0], 1, 1))
        if p.shape[0]:
            X[:, :3, :3] = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
        X[:, :3, 3] = p
        return cls(X, width, confidence, source)

    @classmethod
    def concatenate(cls, sets: Iterable["GraspSet"]) -> "GraspSet":
        """Concatenate several sets in order (an empty iterable gives an empty set)."""
        sets = list(sets)
        for s in sets:
            if not isinstance(s, GraspSet):
                raise TypeError(f"concatenate expects GraspSet items, got {type(s).__name__}")
        if not sets:
            return cls.empty()
        return cls._trusted(
            np.concatenate([s._X for s in sets]),
            np.concatenate([s._width for s in sets]),
            np.concatenate([s._confidence for s in sets]),
            np.concatenate([s._source for s in sets]).astype(str),
            np.concatenate([s._object_id for s in sets]),
        )

    @classmethod
    def load(cls, path) -> "GraspSet":
        """Load a set written by :meth:`save`.

        Raises
        ------
        ValueError
            If the file is not a readable ``.npz`` archive, lacks a column, or holds columns of
            the wrong shape or with non-finite values.
        FileNotFoundError
            If ``path`` does not exist.
        """
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in _FILE_KEYS if k not in z.files]
                if missing:
                    raise ValueError(f"{path}: not a GraspSet file, missing {missing}")
                cols = {k: z[k] for k in _FILE_KEYS}
                # Files written before the object_id column existed hold grasps of one object.
                cols["object_id"] = z["object_id"] if "object_id" in z.files else -1
        except ValueError as exc:  # includes pickled object arrays refused by allow_pickle
            if str(exc).startswith(path):
                raise
            raise ValueError(f"{path}: malformed GraspSet file: {exc}") from None
        except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise ValueError(f"{path}: malformed GraspSet file ({type(exc).__name__}: {exc})") \
                from None
        if cols["source"].dtype.kind not in "US":
            raise ValueError(f"{path}: source column must hold strings, got {cols['source'].dtype}")
        try:
            return cls(cols["X"], cols["width"], cols["confidence"], cols["source"].astype(str),
                       cols["object_id"])
        except ValueError as exc:
            raise ValueError(f"{path}: invalid GraspSet data: {exc}") from None

    # -- persistence -------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write the set to ``path`` as an uncompressed ``.npz`` (exactly that file name)."""
        with open(os.fspath(path), "wb") as f:  # a file object stops numpy appending ".npz"
            np.savez(f, X=self._X, width=self._width, confidence=self._confidence,
                     source=self._source, object_id=self._object_id, format_version=np.int64(_FILE_FORMAT))

    # -- columns -----------------------------------------------------------------------------
    @property
    def X(self) -> np.ndarray:
        """Grasp-frame poses, shape (N, 4, 4), read-only."""
        return self._X

    @property
    def width(self) -> np.ndarray:
        """Opening widths in metres, shape (N,), read-only."""
        return self._width

    @property
    def confidence(self) -> np.ndarray:
        """Confidences, shape (N,), read-only."""
        return self._confidence

    @property
    def source(self) -> np.ndarray:
        """Proposing representation of each grasp, unicode array of shape (N,), read-only."""
        return self._source

    @property
    def object_id(self) -> np.ndarray:
        """Index of the perceived object of each grasp (-1: unknown), int64 array of shape (N,), read-only."""
        return self._object_id

    @property
    def positions(self) -> np.ndarray:
        """Grasp-frame origins, shape (N, 3) (a read-only view)."""
        return self._X[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """Rotation blocks, shape (N, 3, 3) (a read-only view)."""
        return self._X[:, :3, :3]

    @property
    def quaternions(self) -> np.ndarray:
        """Orientations as unit quaternions (w, x, y, z), shape (N, 4), scalar part >= 0."""
        if len(self) == 0:
            return np.zeros((0, 4))
        q = Rotation.from_matrix(self.rotations).as_quat(canonical=True)
        return q[:, [3, 0, 1, 2]]

    # -- derived sets ------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._X.shape[0]

    def __getitem__(self, key) -> "GraspSet":
        if isinstance(key, (int, np.integer)):
            n = len(self)
            if not -n <= key < n:
                raise IndexError(f"grasp index {key} out of range for GraspSet of length {n}")
            key = slice(int(key), int(key) + 1 if key != -1 else None)
        elif not isinstance(key, slice):
            key = np.asarray(key)
            if key.dtype == bool:
                if key.shape != (len(self),):
                    raise IndexError(
                        f"boolean index has shape {key.shape}, expected ({len(self)},)")
            elif key.size == 0:
                key = key.astype(np.intp)
            elif key.dtype.kind not in "iu":
                raise IndexError(f"GraspSet indices must be int, slice, int or bool array, "
                                 f"got dtype {key.dtype}")
        return GraspSet._trusted(self._X[key], self._width[key], self._confidence[key],
                                 self._source[key], self._object_id[key])

    def sorted(self) -> "GraspSet":
        """Return the grasps by decreasing confidence; ties keep their current order (stable)."""
        return self[np.argsort(-self._confidence, kind="stable")]

    def top_k(self, k: int) -> "GraspSet":
        """Return the ``k`` most confident grasps, sorted (fewer if the set is smaller)."""
        k = int(k)
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        return self.sorted()[:k]

    def transform(self, X_AB) -> "GraspSet":
        """Re-express grasps given in frame B in frame A: poses become ``X_AB @ X_BG``.

        ``X_AB`` is a (4, 4) rigid transform (or a pydrake ``RigidTransform``).
        """
        T = as_poses(X_AB, "X_AB")
        if T.shape[0] != 1:
            raise ValueError(f"X_AB must be a single (4, 4) pose, got {T.shape[0]} poses")
        return GraspSet._trusted(T[0] @ self._X, self._width.copy(), self._confidence.copy(),
                                 self._source.copy(), self._object_id.copy())

    def with_confidence(self, confidence) -> "GraspSet":
        """Return a copy whose confidence column is replaced (shape (N,) or scalar)."""
        c = np.array(as_vector(confidence, len(self), "confidence"), copy=True)
        return GraspSet._trusted(self._X, self._width, c, self._source, self._object_id)

    def with_object_id(self, object_id) -> "GraspSet":
        """Return a copy whose object_id column is replaced (shape (N,) or scalar int)."""
        return GraspSet._trusted(self._X, self._width, self._confidence, self._source,
                                 _as_object_ids(object_id, len(self)))

    def __repr__(self) -> str:
        n = len(self)
        if n == 0:
            return "GraspSet(empty)"
        counts = ", ".join(f"{k!r}: {v}" for k, v in sorted(Counter(self._source.tolist()).items()))
        return (f"GraspSet(n={n}, sources={{{counts}}}, confidence=[{self._confidence.min():.3g}, "
                f"{self._confidence.max():.3g}], width=[{self._width.min():.3g}, "
                f"{self._width.max():.3g}])")


def concatenate(sets: Sequence[GraspSet]) -> GraspSet:
    """Concatenate several :class:`GraspSet` in order; see :meth:`GraspSet.concatenate`."""
    return GraspSet.concatenate(sets)
