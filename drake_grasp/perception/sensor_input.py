"""A user's own sensor data -> a world-frame cloud for :func:`drake_grasp.station.plan_cloud`.

Pure functions over numpy, scipy and Open3D (no Drake systems):

* :func:`parse_camera_pose` -- X_WC from ``"x y z qw qx qy qz"`` or a file holding a 4x4 matrix;
* :func:`cloud_in_world` -- a camera-frame cloud expressed in the world;
* :func:`read_intrinsics` -- a pinhole camera (:class:`Intrinsics`) from JSON;
* :func:`read_depth_image` -- a 16-bit PNG in millimetres or a ``.npy`` in metres -> (H, W) metres;
* :func:`depth_to_cloud` -- the valid pixels of a depth image -> (N, 3) world points (Open3D);
* :func:`read_user_cloud` -- a PLY/PCD cloud, in the world or in the camera frame with a pose;
* :func:`read_user_depth` -- depth file + intrinsics file + pose -> (N, 3) world points.

Conventions
-----------
World frame: metres, z up (the station's world: the table top is at z = 0.72).

Camera frame C: the Drake / OpenCV convention -- origin at the optical centre, **+z along the optical
axis** (into the scene), **+x to the right** of the image and **+y down** the image. ``X_WC`` is the pose
of that frame in the world (a point in the camera frame p_C maps to p_W = R_WC p_C + p_WC). A ROS
``*_optical_frame`` uses the same axes; a ROS body frame (x forward, z up) does not and must be rotated
first.

Pixels: (u, v) = (column, row), the centre of pixel (u, v) at those integer coordinates, so a pixel at
depth z is p_C = ((u - cx) z / fx, (v - cy) z / fy, z) -- Open3D's and Drake's
``DepthImageToPointCloud`` convention (an image of width W centred on its axis has cx = (W - 1) / 2).

Depth is the z coordinate in the camera frame (not the range along the ray).
"""

from __future__ import annotations

import dataclasses as dc
import json
import math
import numbers
from pathlib import Path

import numpy as np

ROTATION_TOLERANCE = 1e-6  # max |R^T R - I| entry of an accepted rotation
LAST_ROW_TOLERANCE = 1e-9
POSE_FILE_SUFFIXES = (".txt", ".csv", ".json", ".npy")
DEPTH_SUFFIXES = (".png", ".npy")
MAX_PLAUSIBLE_DEPTH = 100.0  # metres; a .npy whose median depth is beyond this is in millimetres


# --------------------------------------------------------------------------------------------------
# Camera pose
# --------------------------------------------------------------------------------------------------

def pose_from_xyz_wxyz(values) -> np.ndarray:
    """X_WC (4, 4) from seven numbers ``x y z qw qx qy qz`` (translation in metres, quaternion scalar
    first; normalised here)."""
    values = np.asarray(values, float).reshape(-1)
    if values.shape != (7,):
        raise ValueError(f"camera pose: expected 7 numbers 'x y z qw qx qy qz', got {values.size}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"camera pose: NaN or infinite value in 'x y z qw qx qy qz' = {values.tolist()}")
    q_wxyz = values[3:]
    norm = float(np.linalg.norm(q_wxyz))
    if norm < 1e-12:
        raise ValueError("camera pose: the quaternion (qw qx qy qz) is zero; it cannot be normalised")
    from scipy.spatial.transform import Rotation

    X = np.eye(4)
    X[:3, :3] = Rotation.from_quat(q_wxyz / norm, scalar_first=True).as_matrix()
    X[:3, 3] = values[:3]
    return X


def check_rigid_transform(X, what: str = "camera pose") -> np.ndarray:
    """``X`` as a float (4, 4) array if it is a rigid transform, else a ValueError naming the problem.

    A rigid transform has finite entries, an orthonormal rotation block (|R^T R - I| <= 1e-6),
    det(R) = +1 and the last row 0 0 0 1.
    """
    try:
        X = np.array(X, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: not a numeric 4x4 matrix ({e})") from None
    if X.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 matrix, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{what}: the 4x4 matrix holds NaN or infinite entries")
    if np.max(np.abs(X[3] - [0.0, 0.0, 0.0, 1.0])) > LAST_ROW_TOLERANCE:
        raise ValueError(f"{what}: the last row of the 4x4 matrix must be 0 0 0 1, got {X[3].tolist()}")
    R = X[:3, :3]
    error = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if error > ROTATION_TOLERANCE:
        raise ValueError(f"{what}: the rotation block is not orthonormal (max |R^T R - I| = {error:.3g} > "
                         f"{ROTATION_TOLERANCE:g}; scaled or sheared?)")
    det = float(np.linalg.det(R))
    if det < 0:
        raise ValueError(f"{what}: the rotation block has determinant {det:.6g}; a reflection, not a rotation "
                         f"(a left-handed frame?)")
    return X


def _read_pose_file(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            data = np.load(path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any failure to parse is the user's file
            raise ValueError(f"{path}: cannot read the camera pose .npy ({e})") from None
        if data.dtype.kind not in "fiu":
            raise ValueError(f"{path}: camera pose .npy must hold numbers, got dtype {data.dtype}")
        values = np.asarray(data, float)
    elif suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if isinstance(data, dict):
            keys = [k for k in ("X_WC", "matrix", "pose") if k in data]
            if not keys:
                raise ValueError(f"{path}: expected a 4x4 list of lists, or an object with key 'X_WC'")
            data = data[keys[0]]
        try:
            values = np.array(data, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: the camera pose must be a 4x4 list of numbers") from None
    else:  # whitespace or comma separated text
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a text file") from None
        tokens = text.replace(",", " ").split()
        try:
            values = np.array([float(t) for t in tokens])
        except ValueError:
            raise ValueError(f"{path}: the camera pose file must hold 16 numbers (a 4x4 matrix) or 7 "
                             f"('x y z qw qx qy qz')") from None
    if values.size == 7 and values.ndim <= 1:
        return pose_from_xyz_wxyz(values)
    if values.size != 16:
        raise ValueError(f"{path}: expected a 4x4 matrix (16 numbers), got shape {values.shape}")
    return check_rigid_transform(values.reshape(4, 4), what=f"{path}: camera pose")


def parse_camera_pose(pose) -> np.ndarray:
    """X_WC (4, 4): the pose of the camera frame (Drake/OpenCV: +z optical axis, +x right, +y down) in
    the world.

    Parameters
    ----------
    pose : one of

        * a string ``"x y z qw qx qy qz"`` (spaces or commas): the camera position in the world (m) and
          the quaternion of R_WC, scalar first; the quaternion is normalised (a zero one is an error);
        * a path (str or Path) to a file holding the 4x4 X_WC: ``.npy``, ``.json`` (a list of four rows,
          or ``{"X_WC": [[...], ...]}``) or text (16 numbers, row by row; 7 numbers are read as
          ``x y z qw qx qy qz``);
        * a (4, 4) array or a ``pydrake.math.RigidTransform``.

    Raises
    ------
    FileNotFoundError
        A path that does not exist.
    ValueError
        NaN or inf anywhere, a zero quaternion, not 7 numbers / not 4x4, or a matrix that is not a rigid
        transform (rotation not orthonormal within 1e-6, det(R) != +1, last row not 0 0 0 1).
    """
    if hasattr(pose, "GetAsMatrix4"):  # pydrake RigidTransform
        return check_rigid_transform(pose.GetAsMatrix4())
    if isinstance(pose, np.ndarray) or (isinstance(pose, (list, tuple)) and len(pose) != 7):
        return check_rigid_transform(pose)
    if isinstance(pose, (list, tuple)):
        return pose_from_xyz_wxyz(pose)
    if isinstance(pose, Path):
        if not pose.is_file():
            raise FileNotFoundError(f"camera pose file not found: {pose}")
        return _read_pose_file(pose)
    if not isinstance(pose, str):
        raise ValueError(f"camera pose: expected 'x y z qw qx qy qz', a file or a 4x4 matrix, "
                         f"got {type(pose).__name__}")
    text = pose.strip()
    if not text:
        raise ValueError("camera pose: empty; expected 'x y z qw qx qy qz' or a 4x4 matrix file")
    if Path(text).is_file():
        return _read_pose_file(Path(text))
    if Path(text).suffix.lower() in POSE_FILE_SUFFIXES:
        raise FileNotFoundError(f"camera pose file not found: {text}")
    tokens = text.replace(",", " ").split()
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        if len(tokens) == 1:
            raise FileNotFoundError(f"camera pose file not found: {text} (or give 'x y z qw qx qy qz')") from None
        raise ValueError(f"camera pose: expected 7 numbers 'x y z qw qx qy qz', could not read {text!r}") from None
    return pose_from_xyz_wxyz(values)


def cloud_in_world(points_C, X_WC) -> np.ndarray:
    """(N, 3) points p_W = R_WC p_C + p_WC of a camera-frame cloud ``points_C``.

    ``X_WC`` is anything :func:`parse_camera_pose` accepts. Non-finite points stay non-finite.
    """
    X_WC = parse_camera_pose(X_WC)
    points_C = np.asarray(points_C, float)
    if points_C.ndim != 2 or points_C.shape[1] != 3:
        raise ValueError(f"cloud: expected an (N, 3) array of points, got shape {points_C.shape}")
    return points_C @ X_WC[:3, :3].T + X_WC[:3, 3]


# --------------------------------------------------------------------------------------------------
# Intrinsics
# --------------------------------------------------------------------------------------------------

@dc.dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera without distortion: focal lengths and principal point in pixels, image size.

    Validated on construction (all finite and positive, width/height integers, cx in [0, width),
    cy in [0, height)).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"intrinsics: {name} must be an integer, got {value!r}")
            if not math.isfinite(value) or value != int(value):
                raise ValueError(f"intrinsics: {name} must be an integer, got {value!r}")
            if value <= 0:
                raise ValueError(f"intrinsics: {name} must be positive, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"intrinsics: {name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"intrinsics: {name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ValueError(f"intrinsics: {name} must be positive, got {getattr(self, name)!r}")
        if not 0 <= self.cx < self.width:
            raise ValueError(f"intrinsics: cx = {self.cx:g} must be in [0, width = {self.width})")
        if not 0 <= self.cy < self.height:
            raise ValueError(f"intrinsics: cy = {self.cy:g} must be in [0, height = {self.height})")

    @classmethod
    def from_dict(cls, data: dict) -> Intrinsics:
        if not isinstance(data, dict):
            raise ValueError(f"intrinsics: expected a JSON object with keys fx, fy, cx, cy, width, height, "
                             f"got {type(data).__name__}")
        names = [f.name for f in dc.fields(cls)]
        missing = [n for n in names if n not in data]
        if missing:
            raise ValueError(f"intrinsics: missing key(s) {', '.join(missing)} "
                             f"(required: {', '.join(names)})")
        return cls(**{n: data[n] for n in names})

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the depth image."""
        return self.height, self.width

    def to_open3d(self):
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def to_dict(self) -> dict:
        return dc.asdict(self)


def read_intrinsics(path) -> Intrinsics:
    """:class:`Intrinsics` from a JSON object ``{"fx", "fy", "cx", "cy", "width", "height"}`` (pixels;
    other keys are ignored).

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        Not JSON / not an object, a missing key, a value of the wrong type, non-finite or non-positive,
        a non-integer width/height, or a principal point outside the image.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: intrinsics are not valid JSON ({e})") from None
    try:
        return Intrinsics.from_dict(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _as_intrinsics(intrinsics) -> Intrinsics:
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, dict):
        return Intrinsics.from_dict(intrinsics)
    return read_intrinsics(intrinsics)


# --------------------------------------------------------------------------------------------------
# Depth images
# --------------------------------------------------------------------------------------------------

def _check_size(shape, intrinsics: Intrinsics, what) -> None:
    if tuple(shape) != intrinsics.shape:
        h, w = shape
        hint = " (transposed?)" if (w, h) == (intrinsics.height, intrinsics.width) else ""
        raise ValueError(f"{what}: the depth image is {w}x{h} (width x height) but the intrinsics say "
                         f"{intrinsics.width}x{intrinsics.height}{hint}")


def _single_channel(array: np.ndarray, what) -> np.ndarray:
    if array.ndim == 3 and array.shape[2] == 1:  # Drake's ImageDepth32F.data is (H, W, 1)
        array = array[:, :, 0]
    if array.ndim == 3:
        n = array.shape[2]
        kind = {2: " (grey + alpha?)", 3: " (an RGB image?)", 4: " (an RGBA image?)"}.get(n, "")
        raise ValueError(f"{what}: {n} channels{kind}; a depth image has a single channel")
    if array.ndim != 2:
        raise ValueError(f"{what}: expected a 2-D (H, W) depth image, got shape {array.shape}")
    return array


def read_depth_image(path, intrinsics) -> np.ndarray:
    """(H, W) float64 depth in metres, 0 where there is no measurement.

    Parameters
    ----------
    path : a 16-bit single-channel PNG in millimetres (read with Open3D; 0 = no measurement), or a
        ``.npy`` float array in metres, (H, W) or (H, W, 1) as Drake's ``ImageDepth32F`` (0, NaN and
        inf = no measurement).
    intrinsics : :class:`Intrinsics`, a dict of its fields, or a path to its JSON; the image must be
        ``width`` x ``height``.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        Not .png/.npy, unreadable, the wrong pixel type (an 8-bit or RGB PNG, an integer or non-numeric
        .npy), negative depths, metres that look like millimetres, a size that does not match the
        intrinsics, or no valid depth at all.
    """
    intrinsics = _as_intrinsics(intrinsics)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth image not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".png":
        import open3d as o3d

        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            image = o3d.io.read_image(str(path))
        array = np.asarray(image)
        if image.is_empty() or array.size == 0:
            raise ValueError(f"{path}: cannot read the PNG (corrupt or not a PNG)")
        array = _single_channel(array, path)
        if array.dtype != np.uint16:
            bits = array.dtype.itemsize * 8
            raise ValueError(f"{path}: a {bits}-bit PNG ({array.dtype}); depth must be a 16-bit PNG in millimetres")
        _check_size(array.shape, intrinsics, path)
        depth = array.astype(float) / 1000.0
    elif suffix == ".npy":
        try:
            array = np.load(path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any failure to parse is the user's file
            raise ValueError(f"{path}: cannot read the .npy ({e})") from None
        array = _single_channel(np.asarray(array), path)
        if array.dtype.kind != "f":
            hint = " (millimetres? save those as a 16-bit PNG, or divide by 1000)" if array.dtype.kind in "iu" else ""
            raise ValueError(f"{path}: dtype {array.dtype}; a .npy depth image must be float metres{hint}")
        _check_size(array.shape, intrinsics, path)
        depth = array.astype(float)
        depth[~np.isfinite(depth)] = 0.0
        if np.any(depth < 0):
            raise ValueError(f"{path}: {int(np.sum(depth < 0))} negative depth value(s); depth is the camera-frame z "
                             f"(>= 0, 0 = no measurement)")
        valid = depth[depth > 0]
        if valid.size and np.median(valid) > MAX_PLAUSIBLE_DEPTH:
            raise ValueError(f"{path}: median depth {np.median(valid):g} m; a .npy depth image is in metres "
                             f"(these look like millimetres)")
    else:
        raise ValueError(f"{path}: expected a depth image .png (16-bit, millimetres) or .npy (float, metres)")
    if not np.any(depth > 0):
        raise ValueError(f"{path}: no valid depth (every pixel is 0, NaN or inf)")
    return depth


def depth_to_cloud(depth, intrinsics, X_WC, *, max_depth: float | None = None) -> np.ndarray:
    """(N, 3) world-frame points of the valid pixels (depth > 0 and finite) of a depth image, row by row.

    Converted with Open3D's ``PointCloud.create_from_depth_image``: its ``extrinsic`` is the
    world-to-camera transform X_CW = X_WC^-1, its depth scale 1 (``depth`` is already metres), its
    truncation ``max_depth`` (default: keep every depth).

    Parameters
    ----------
    depth : (H, W) depth in metres (camera-frame z), as :func:`read_depth_image` returns; (H, W, 1)
        accepted. 0, NaN, inf = no measurement.
    intrinsics : :class:`Intrinsics` (or a dict / JSON path); must match the image size.
    X_WC : the camera pose, anything :func:`parse_camera_pose` accepts.
    """
    import open3d as o3d

    intrinsics = _as_intrinsics(intrinsics)
    X_WC = parse_camera_pose(X_WC)
    depth = _single_channel(np.asarray(depth), "depth image")
    if depth.dtype.kind not in "fiu":
        raise ValueError(f"depth image: expected numbers (metres), got dtype {depth.dtype}")
    _check_size(depth.shape, intrinsics, "depth image")
    depth = depth.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    if max_depth is not None:
        if not (max_depth > 0 and math.isfinite(max_depth)):
            raise ValueError(f"max_depth must be positive and finite, got {max_depth!r}")
        depth[depth > max_depth] = 0.0
    if not np.any(depth > 0):
        raise ValueError("depth image: no valid depth (every pixel is 0, NaN or inf)")
    trunc = float(depth.max()) * 2.0 + 1.0  # above every depth kept: Open3D drops depth >= depth_trunc
    X_CW = np.linalg.inv(X_WC)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(np.ascontiguousarray(depth)), intrinsics.to_open3d(), X_CW,
        depth_scale=1.0, depth_trunc=trunc, stride=1, project_valid_depth_only=True)
    return np.asarray(cloud.points, float).reshape(-1, 3)


# --------------------------------------------------------------------------------------------------
# Files -> world clouds
# --------------------------------------------------------------------------------------------------

def read_user_cloud(path, camera_pose=None) -> np.ndarray:
    """(N, 3) world-frame points of a PLY/PCD cloud (finite points only).

    Without ``camera_pose`` the file is taken to be in the world frame; with one (anything
    :func:`parse_camera_pose` accepts) it is in the camera frame and is transformed by X_WC.
    """
    from drake_grasp.perception.clouds import read_cloud

    X_WC = None if camera_pose is None else parse_camera_pose(camera_pose)
    points = read_cloud(path)
    return points if X_WC is None else cloud_in_world(points, X_WC)


def read_user_depth(depth_path, intrinsics, camera_pose, *, max_depth: float | None = None) -> np.ndarray:
    """(N, 3) world-frame points from a depth file, its intrinsics (JSON path, dict or :class:`Intrinsics`)
    and the camera pose: :func:`read_depth_image` then :func:`depth_to_cloud`."""
    intrinsics = _as_intrinsics(intrinsics)
    X_WC = parse_camera_pose(camera_pose)
    return depth_to_cloud(read_depth_image(depth_path, intrinsics), intrinsics, X_WC, max_depth=max_depth)
