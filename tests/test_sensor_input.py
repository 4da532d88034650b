"""A user's own sensor data -> world-frame clouds (drake_grasp.perception.sensor_input).

Depth images are rendered analytically (ray/plane and ray/box intersections, or Open3D ray casting
for the tabletop), so the world points each valid pixel must give back are known exactly.
"""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from scipy.spatial.transform import Rotation

from drake_grasp.perception import sensor_input as si
from drake_grasp.perception.sensor_input import Intrinsics

TABLE_Z = 0.72
BOX_MIN = np.array([0.60, -0.05, TABLE_Z])
BOX_MAX = np.array([0.75, 0.10, TABLE_Z + 0.13])
MAX_RANGE = 1.2  # the synthetic sensor measures nothing beyond this depth


def look_at(p_WC, target, roll=0.0) -> np.ndarray:
    """X_WC of a camera at p_WC whose optical axis (+z) passes through target, +y pointing down
    (then rolled about the optical axis)."""
    p_WC = np.asarray(p_WC, float)
    z = np.asarray(target, float) - p_WC
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, y, z]) @ Rotation.from_euler("z", roll).as_matrix()
    X[:3, 3] = p_WC
    return X


def pose_string(X) -> str:
    q = Rotation.from_matrix(X[:3, :3]).as_quat(scalar_first=True)
    return " ".join(f"{v:.12g}" for v in (*X[:3, 3], *q))


def pixel_rays(K: Intrinsics, X_WC):
    """Per pixel (row-major), the camera-frame ray with z = 1 (so its parameter is the depth) in the world."""
    v, u = np.mgrid[0:K.height, 0:K.width]
    d_C = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], axis=-1)
    return d_C @ X_WC[:3, :3].T


def render_plane_and_box(K: Intrinsics, X_WC):
    """Depth (H, W) of the plane z = TABLE_Z with an axis-aligned box on it (0 where nothing is hit
    within MAX_RANGE) and the true world point of every pixel (H, W, 3)."""
    d_W = pixel_rays(K, X_WC)
    p = X_WC[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = (TABLE_Z - p[2]) / d_W[..., 2]
        t_plane[~(t_plane > 0)] = np.inf
        # Slab method for the box.
        t0 = (BOX_MIN - p) / d_W
        t1 = (BOX_MAX - p) / d_W
    t_near = np.nanmax(np.minimum(t0, t1), axis=-1)
    t_far = np.nanmin(np.maximum(t0, t1), axis=-1)
    t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    depth = np.minimum(t_plane, t_box)
    depth[depth > MAX_RANGE] = 0.0
    truth = p + depth[..., None] * d_W
    return depth, truth


@pytest.fixture(scope="module")
def camera():
    # Deliberately asymmetric: fx != fy, an off-centre principal point, a rolled, tilted camera.
    K = Intrinsics(fx=70.0, fy=66.0, cx=38.3, cy=27.6, width=80, height=60)
    X_WC = look_at([0.3, -0.25, 1.3], [0.68, 0.03, TABLE_Z], roll=0.35)
    depth, truth = render_plane_and_box(K, X_WC)
    valid = depth > 0
    assert 0.5 < valid.mean() < 1.0  # some pixels see nothing (beyond range)
    return K, X_WC, depth, truth


def write_intrinsics(path, K: Intrinsics, **changes):
    data = {**K.to_dict(), **changes}
    path.write_text(json.dumps(data))
    return path


def write_png(path, array):
    o3d.io.write_image(str(path), o3d.geometry.Image(np.ascontiguousarray(array)))
    return path


# --------------------------------------------------------------------------------------------------
# Depth images -> world points
# --------------------------------------------------------------------------------------------------

def test_the_synthetic_scene_sees_the_box_and_the_plane(camera):
    _, _, depth, truth = camera
    valid = depth > 0
    z = truth[valid][:, 2]
    assert np.sum(np.isclose(z, TABLE_Z)) > 1000  # the plane
    assert np.sum(z > TABLE_Z + 0.01) > 100  # the box


def test_png_millimetres_give_world_points_within_a_millimetre(tmp_path, camera):
    K, X_WC, depth, truth = camera
    png = write_png(tmp_path / "depth.png", np.round(depth * 1000.0).astype(np.uint16))
    read = si.read_depth_image(png, K)
    assert read.shape == (K.height, K.width) and read.dtype == np.float64
    np.testing.assert_array_equal(read > 0, depth > 0)
    np.testing.assert_allclose(read, depth, atol=0.0005 + 1e-9)  # millimetre quantisation
    points = si.depth_to_cloud(read, K, X_WC)
    valid = depth > 0
    assert points.shape == (valid.sum(), 3)
    error = np.linalg.norm(points - truth[valid], axis=1)  # row-major pixel order
    assert error.max() < 1e-3
    # The whole chain from files, as the CLI calls it.
    k_json = write_intrinsics(tmp_path / "k.json", K)
    np.testing.assert_allclose(si.read_user_depth(png, k_json, pose_string(X_WC)), points, atol=1e-7)


def test_npy_metres_with_holes_give_world_points(tmp_path, camera):
    K, X_WC, depth, truth = camera
    d = depth.astype(np.float32)
    d[d == 0] = np.inf  # beyond range, as Drake's depth camera reports it
    d[::7, ::5] = np.nan  # dropouts
    d[3::11, 1::4] = 0.0
    np.save(tmp_path / "depth.npy", d[:, :, None])  # Drake's ImageDepth32F.data layout (H, W, 1)
    read = si.read_depth_image(tmp_path / "depth.npy", K)
    valid = np.isfinite(d) & (d > 0)
    np.testing.assert_array_equal(read > 0, valid)
    points = si.depth_to_cloud(read, K, X_WC)
    assert points.shape == (valid.sum(), 3)
    assert np.linalg.norm(points - truth[valid], axis=1).max() < 1e-5
    # depth_to_cloud itself treats NaN/inf/0 as no measurement.
    np.testing.assert_allclose(si.depth_to_cloud(d, K, X_WC), points, atol=1e-9)
    # max_depth drops the far pixels.
    near = si.depth_to_cloud(read, K, X_WC, max_depth=0.7)
    assert 0 < len(near) < len(points)
    assert np.all((near - X_WC[:3, 3]) @ X_WC[:3, 2] <= 0.7 + 1e-6)  # camera-frame z


def test_depth_to_cloud_uses_the_camera_pose_not_its_inverse(camera):
    X_WC = camera[1]
    # One pixel on the optical axis at a depth of 1 m lands 1 m along the camera's +z from its origin.
    K = Intrinsics(fx=100.0, fy=100.0, cx=2.0, cy=1.0, width=5, height=3)
    d = np.zeros((3, 5))
    d[1, 2] = 1.0
    d[0, 4] = 2.0  # right of and above the centre: +x, -y in the camera
    points = si.depth_to_cloud(d, K, X_WC)
    expected_C = np.array([[(4 - 2) * 2.0 / 100, (0 - 1) * 2.0 / 100, 2.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(points, expected_C @ X_WC[:3, :3].T + X_WC[:3, 3], atol=1e-6)
    np.testing.assert_allclose(points[1], X_WC[:3, 3] + X_WC[:3, 2], atol=1e-6)


def test_a_drake_depth_image_converts_as_drakes_depth_image_to_point_cloud(tmp_path):
    """The head camera's chain (RgbdSensor -> DepthImageToPointCloud): a saved ImageDepth32F with the
    camera's CameraInfo and X_WC gives the same world points (same pixel convention and order)."""
    from pydrake.perception import BaseField, DepthImageToPointCloud
    from pydrake.systems.sensors import CameraInfo, ImageDepth32F, PixelType

    info = CameraInfo(8, 6, 9.0, 8.0, 3.3, 2.6)
    system = DepthImageToPointCloud(info, PixelType.kDepth32F, 1.0, BaseField.kXYZs)
    context = system.CreateDefaultContext()
    image = ImageDepth32F(8, 6)
    depth = np.random.default_rng(0).uniform(0.5, 2.0, (6, 8, 1)).astype(np.float32)
    depth[2, 3], depth[0, 0] = np.inf, 0.0  # too far, too near
    image.mutable_data[:] = depth
    X_WC = drake_pose()
    system.depth_image_input_port().FixValue(context, image)
    system.camera_pose_input_port().FixValue(context, X_WC)
    drake_points = system.point_cloud_output_port().Eval(context).xyzs().T
    drake_points = drake_points[np.all(np.isfinite(drake_points), axis=1)]
    np.save(tmp_path / "depth.npy", image.data)
    K = Intrinsics(info.focal_x(), info.focal_y(), info.center_x(), info.center_y(), info.width(), info.height())
    points = si.read_user_depth(tmp_path / "depth.npy", K, X_WC)
    assert points.shape == (46, 3)
    np.testing.assert_allclose(points, drake_points, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# Poses and camera-frame clouds
# --------------------------------------------------------------------------------------------------

def drake_pose():
    return RigidTransform(RollPitchYaw(0.3, -1.1, 2.4), [0.07, -0.02, 1.54])


def test_a_camera_frame_cloud_plus_pose_is_the_world_cloud():
    rng = np.random.default_rng(0)
    points_W = rng.uniform([0.4, -0.3, 0.7], [1.0, 0.3, 1.0], size=(500, 3))
    X_WC = drake_pose()
    points_C = X_WC.inverse().multiply(points_W.T).T
    np.testing.assert_allclose(si.cloud_in_world(points_C, X_WC.GetAsMatrix4()), points_W, atol=1e-12)
    np.testing.assert_allclose(si.cloud_in_world(points_C, X_WC), points_W, atol=1e-12)
    np.testing.assert_allclose(si.cloud_in_world(points_C, pose_string(X_WC.GetAsMatrix4())), points_W, atol=1e-9)
    assert si.cloud_in_world(np.zeros((0, 3)), X_WC).shape == (0, 3)


def test_pose_strings_are_xyz_then_a_scalar_first_quaternion():
    X = drake_pose()
    q = X.rotation().ToQuaternion()
    # Not normalised, and the sign of a quaternion does not matter.
    for scale in (2.5, -0.1):
        text = " ".join(str(v) for v in (*X.translation(), q.w() * scale, q.x() * scale, q.y() * scale, q.z() * scale))
        np.testing.assert_allclose(si.parse_camera_pose(text), X.GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(si.parse_camera_pose("1, 2, 3, 1, 0, 0, 0"),
                               RigidTransform([1.0, 2.0, 3.0]).GetAsMatrix4())
    # qw qx qy qz = cos 45, 0, 0, sin 45: a quarter turn about z (not about x, as x y z w would read it).
    X90 = si.parse_camera_pose("0 0 0 0.7071067811865476 0 0 0.7071067811865476")
    np.testing.assert_allclose(X90[:3, :3], RotationMatrix.MakeZRotation(np.pi / 2).matrix(), atol=1e-12)
    np.testing.assert_allclose(si.parse_camera_pose([0, 0, 0, 1, 0, 0, 0]), np.eye(4))


@pytest.mark.parametrize("kind", ["txt", "csv", "json", "json_key", "npy", "txt7"])
def test_pose_files(tmp_path, kind):
    X = drake_pose().GetAsMatrix4()
    path = tmp_path / f"pose.{kind.split('_')[0].rstrip('7')}"
    if kind == "txt":
        np.savetxt(path, X)
    elif kind == "csv":
        np.savetxt(path, X, delimiter=",")
    elif kind == "json":
        path.write_text(json.dumps(X.tolist()))
    elif kind == "json_key":
        path.write_text(json.dumps({"X_WC": X.tolist(), "note": "head camera"}))
    elif kind == "npy":
        np.save(path, X)
    else:
        path.write_text(pose_string(X))
    np.testing.assert_allclose(si.parse_camera_pose(path), X, atol=1e-9)
    np.testing.assert_allclose(si.parse_camera_pose(str(path)), X, atol=1e-9)


def test_a_nearly_orthonormal_matrix_is_accepted():
    X = drake_pose().GetAsMatrix4()
    X[:3, :3] *= 1 + 1e-8
    np.testing.assert_array_equal(si.parse_camera_pose(X), X)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_a_cloud_file_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(1)
    points_C = rng.uniform([-0.3, -0.2, 0.6], [0.3, 0.2, 1.2], size=(300, 3))
    path = tmp_path / f"scan{suffix}"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_C)))
    np.testing.assert_allclose(si.read_user_cloud(path), points_C, atol=1e-6)  # world frame as is
    X_WC = drake_pose()
    world = si.read_user_cloud(path, camera_pose=pose_string(X_WC.GetAsMatrix4()))
    np.testing.assert_allclose(world, X_WC.multiply(points_C.T).T, atol=1e-6)
    np.save(tmp_path / "pose.npy", X_WC.GetAsMatrix4())
    np.testing.assert_allclose(si.read_user_cloud(path, camera_pose=tmp_path / "pose.npy"), world, atol=1e-9)


def test_intrinsics_from_json(tmp_path):
    K = si.read_intrinsics(write_intrinsics(tmp_path / "k.json", Intrinsics(525.0, 520.5, 319.5, 239.5, 640, 480),
                                            depth_unit="mm"))
    assert K == Intrinsics(525.0, 520.5, 319.5, 239.5, 640, 480)
    assert isinstance(K.width, int) and isinstance(K.fx, float)
    np.testing.assert_array_equal(K.K, [[525.0, 0, 319.5], [0, 520.5, 239.5], [0, 0, 1]])
    o3d_K = K.to_open3d()
    np.testing.assert_array_equal(o3d_K.intrinsic_matrix, K.K)
    assert (o3d_K.width, o3d_K.height) == (640, 480)
    # An integral float width is an integer.
    (tmp_path / "k2.json").write_text(json.dumps({**K.to_dict(), "width": 640.0}))
    assert si.read_intrinsics(tmp_path / "k2.json").width == 640


# --------------------------------------------------------------------------------------------------
# Bad input: a clear error each
# --------------------------------------------------------------------------------------------------

K_SMALL = Intrinsics(fx=70.0, fy=66.0, cx=38.3, cy=27.6, width=80, height=60)


def _pose_file(name, content):
    def make(tmp_path):
        path = tmp_path / name
        if isinstance(content, np.ndarray):
            np.save(path, content) if name.endswith(".npy") else np.savetxt(path, content)
        else:
            path.write_text(content)
        return path
    return make


def _matrix(change):
    X = drake_pose().GetAsMatrix4()
    change(X)
    return X


def _scale(X):
    X[:3, :3] *= 2.0


def _perturb(X):
    X[0, 1] += 1e-4


def _reflect(X):
    X[:3, 2] *= -1


def _last_row(X):
    X[3] = [0.0, 0.0, 1.0, 1.0]


def _nan(X):
    X[1, 3] = np.nan


BAD_POSES = {
    "three numbers": ("1 2 3", ValueError, "expected 7 numbers"),
    "eight numbers": ("1 2 3 1 0 0 0 5", ValueError, "expected 7 numbers"),
    "zero quaternion": ("0.1 0 1.5 0 0 0 0", ValueError, "quaternion .* is zero"),
    "nan position": ("nan 0 1.5 1 0 0 0", ValueError, "NaN or infinite"),
    "inf quaternion": ("0 0 1.5 1 0 inf 0", ValueError, "NaN or infinite"),
    "words": ("up and to the left a bit", ValueError, "could not read"),
    "empty": ("  ", ValueError, "empty"),
    "missing file": ("no_such_pose.json", FileNotFoundError, "camera pose file not found"),
    "missing bare name": ("pose", FileNotFoundError, "camera pose file not found"),
    "scaled rotation": (_pose_file("p.npy", _matrix(_scale)), ValueError, "not orthonormal"),
    "slightly sheared rotation": (_pose_file("p.txt", _matrix(_perturb)), ValueError, "not orthonormal"),
    "reflection": (_pose_file("p.txt", _matrix(_reflect)), ValueError, "determinant -1.*reflection"),
    "last row": (_pose_file("p.npy", _matrix(_last_row)), ValueError, "last row .* must be 0 0 0 1"),
    "nan in matrix": (_pose_file("p.npy", _matrix(_nan)), ValueError, "NaN or infinite"),
    "nan in text": (_pose_file("p.txt", "1 0 0 0\n0 1 0 nan\n0 0 1 0\n0 0 0 1\n"), ValueError, "NaN or infinite"),
    "3x4 matrix": (_pose_file("p.txt", np.eye(4)[:3]), ValueError, "expected a 4x4 matrix"),
    "text not numbers": (_pose_file("p.txt", "identity"), ValueError, "16 numbers"),
    "bad json": (_pose_file("p.json", "[[1, 0, 0, 0], [0, 1"), ValueError, "not valid JSON"),
    "json without X_WC": (_pose_file("p.json", '{"pose_of_camera": 1}'), ValueError, "key 'X_WC'"),
    "json of strings": (_pose_file("p.json", '[["a", "b"]]'), ValueError, "4x4 list of numbers"),
    "bad npy": (_pose_file("p.npy", "not numpy"), ValueError, "cannot read the camera pose .npy"),
    "array 3x3": (np.eye(3), ValueError, r"expected a 4x4 matrix, got shape \(3, 3\)"),
    "not a pose": (12, ValueError, "expected 'x y z qw qx qy qz', a file or a 4x4 matrix"),
}


@pytest.mark.parametrize("case", list(BAD_POSES))
def test_bad_camera_poses(tmp_path, case, monkeypatch):
    monkeypatch.chdir(tmp_path)
    pose, error, match = BAD_POSES[case]
    if callable(pose):
        pose = pose(tmp_path)
    with pytest.raises(error, match=match):
        si.parse_camera_pose(pose)


GOOD_K = {"fx": 70.0, "fy": 66.0, "cx": 38.3, "cy": 27.6, "width": 80, "height": 60}
BAD_INTRINSICS = {
    "missing cy": ({k: v for k, v in GOOD_K.items() if k != "cy"}, r"missing key\(s\) cy \(required"),
    "missing two": ({k: v for k, v in GOOD_K.items() if k not in ("fx", "width")}, r"missing key\(s\) fx, width"),
    "fx string": ({**GOOD_K, "fx": "70"}, "fx must be a number, got '70'"),
    "fy bool": ({**GOOD_K, "fy": True}, "fy must be a number, got True"),
    "cx null": ({**GOOD_K, "cx": None}, "cx must be a number, got None"),
    "fx negative": ({**GOOD_K, "fx": -70.0}, "fx must be positive"),
    "fy zero": ({**GOOD_K, "fy": 0}, "fy must be positive"),
    "cx nan": ({**GOOD_K, "cx": float("nan")}, "cx must be finite"),
    "fx inf": ({**GOOD_K, "fx": float("inf")}, "fx must be finite"),
    "width fraction": ({**GOOD_K, "width": 80.5}, "width must be an integer, got 80.5"),
    "width string": ({**GOOD_K, "width": "80"}, "width must be an integer"),
    "height zero": ({**GOOD_K, "height": 0}, "height must be positive"),
    "width negative": ({**GOOD_K, "width": -80}, "width must be positive"),
    "cx at width": ({**GOOD_K, "cx": 80.0}, r"cx = 80 must be in \[0, width = 80\)"),
    "cy negative": ({**GOOD_K, "cy": -1.0}, r"cy = -1 must be in \[0, height = 60\)"),
    "a list": ([70, 66, 38.3, 27.6, 80, 60], "expected a JSON object with keys fx, fy"),
}


@pytest.mark.parametrize("case", list(BAD_INTRINSICS))
def test_bad_intrinsics(tmp_path, case):
    data, match = BAD_INTRINSICS[case]
    path = tmp_path / "k.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=match) as info:
        si.read_intrinsics(path)
    assert str(path) in str(info.value)


def test_intrinsics_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="intrinsics file not found"):
        si.read_intrinsics(tmp_path / "k.json")
    (tmp_path / "k.json").write_text("{fx: 70}")
    with pytest.raises(ValueError, match="intrinsics are not valid JSON"):
        si.read_intrinsics(tmp_path / "k.json")


def _depth_file(name, array=None, raw=None, png=False):
    def make(tmp_path):
        path = tmp_path / name
        if raw is not None:
            path.write_bytes(raw)
        elif png:
            write_png(path, array)
        else:
            np.save(path, array, allow_pickle=True)
        return path
    return make


def _depth(dtype=np.float32, shape=(60, 80), value=1.0):
    return np.full(shape, value, dtype=dtype)


_mm = _depth(np.uint16, value=900)
BAD_DEPTHS = {
    "missing": (lambda tmp_path: tmp_path / "none.png", FileNotFoundError, "depth image not found"),
    "corrupt png": (_depth_file("d.png", raw=b"\x89PNG not really"), ValueError, "cannot read the PNG"),
    "8-bit png": (_depth_file("d.png", _depth(np.uint8, value=90), png=True), ValueError,
                  "8-bit PNG.*16-bit PNG in millimetres"),
    "rgb png": (_depth_file("d.png", _depth(np.uint8, (60, 80, 3), 90), png=True), ValueError, r"3 channels \(an RGB"),
    "rgb 16-bit png": (_depth_file("d.png", _depth(np.uint16, (60, 80, 3), 900), png=True), ValueError, "3 channels"),
    "png transposed": (_depth_file("d.png", _depth(np.uint16, (80, 60), 900), png=True), ValueError,
                       r"is 60x80 \(width x height\) but the intrinsics say 80x60 \(transposed\?\)"),
    "png too small": (_depth_file("d.png", _mm[:30, :40], png=True), ValueError, "is 40x30 .* intrinsics say 80x60"),
    "png all zero": (_depth_file("d.png", _depth(np.uint16, value=0), png=True), ValueError, "no valid depth"),
    "npy integers": (_depth_file("d.npy", _mm), ValueError, "dtype uint16.*float metres.*millimetres"),
    "npy all nan": (_depth_file("d.npy", _depth(value=np.nan)), ValueError, "no valid depth"),
    "npy all inf or zero": (_depth_file("d.npy", np.where(np.eye(60, 80) > 0, np.inf, 0.0)), ValueError,
                            "no valid depth"),
    "npy wrong size": (_depth_file("d.npy", _depth(shape=(48, 64))), ValueError, "is 64x48 .* intrinsics say 80x60"),
    "npy negative": (_depth_file("d.npy", _depth(value=-1.0)), ValueError, "4800 negative depth"),
    "npy millimetres as floats": (_depth_file("d.npy", _depth(value=900.0)), ValueError, "look like millimetres"),
    "npy three channels": (_depth_file("d.npy", _depth(shape=(60, 80, 3))), ValueError, "3 channels"),
    "npy 1-D": (_depth_file("d.npy", _depth(shape=(4800,))), ValueError, r"2-D \(H, W\)"),
    "npy objects": (_depth_file("d.npy", np.array([{"depth": 1}], dtype=object)), ValueError, "cannot read the .npy"),
    "npy corrupt": (_depth_file("d.npy", raw=b"nope"), ValueError, "cannot read the .npy"),
    "jpeg": (_depth_file("d.jpg", raw=b"\xff\xd8\xff"), ValueError, r"expected a depth image .png .* or .npy"),
}


@pytest.mark.parametrize("case", list(BAD_DEPTHS))
def test_bad_depth_images(tmp_path, case):
    make, error, match = BAD_DEPTHS[case]
    with pytest.raises(error, match=match):
        si.read_depth_image(make(tmp_path), K_SMALL)


def test_good_depth_files_of_the_bad_cases_sizes_are_read(tmp_path):
    """The bad cases above fail for their stated reason: the same files, made right, are read."""
    assert si.read_depth_image(_depth_file("d.png", _mm, png=True)(tmp_path), K_SMALL).max() == pytest.approx(0.9)
    assert si.read_depth_image(_depth_file("d.npy", _depth())(tmp_path), K_SMALL).max() == 1.0
    assert si.read_depth_image(_depth_file("e.npy", _depth(np.float64, value=50.0))(tmp_path), K_SMALL).max() == 50.0


BAD_CONVERSIONS = {
    "size": (lambda: si.depth_to_cloud(np.ones((60, 81)), K_SMALL, np.eye(4)), "is 81x60 .* intrinsics say 80x60"),
    "pose": (lambda: si.depth_to_cloud(np.ones((60, 80)), K_SMALL, np.diag([1, 1, -1, 1.0])), "reflection"),
    "no depth": (lambda: si.depth_to_cloud(np.full((60, 80), np.nan), K_SMALL, np.eye(4)), "no valid depth"),
    "beyond max_depth": (lambda: si.depth_to_cloud(np.ones((60, 80)), K_SMALL, np.eye(4), max_depth=0.5),
                         "no valid depth"),
    "strings": (lambda: si.depth_to_cloud(np.full((60, 80), "1"), K_SMALL, np.eye(4)), "expected numbers"),
    "cloud shape": (lambda: si.cloud_in_world(np.ones((10, 2)), np.eye(4)),
                    r"\(N, 3\) array of points, got shape \(10, 2\)"),
    "cloud pose": (lambda: si.read_user_cloud("scan.ply", camera_pose="0 0 0 0 0 0 0"), "quaternion .* is zero"),
    "intrinsics dict": (lambda: si.read_user_depth("d.npy", {"fx": 1.0}, np.eye(4)), r"missing key\(s\) fy"),
}


@pytest.mark.parametrize("case", list(BAD_CONVERSIONS))
def test_bad_conversions(case):
    call, match = BAD_CONVERSIONS[case]
    with pytest.raises(ValueError, match=match):
        call()


def test_a_missing_cloud_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="cloud file not found"):
        si.read_user_cloud(tmp_path / "scan.ply", camera_pose="0 0 1 1 0 0 0")


# --------------------------------------------------------------------------------------------------
# End to end: a tabletop depth image -> plan_cloud
# --------------------------------------------------------------------------------------------------

def test_a_tabletop_depth_image_is_planned(tmp_path):
    from drake_grasp.curves import CLUSTER_FALLBACK
    from drake_grasp.station import plan_cloud

    K = Intrinsics(fx=386.0, fy=386.0, cx=159.5, cy=119.5, width=320, height=240)
    X_WC = look_at([0.07, 0.0, 1.54], [0.65, 0.0, TABLE_Z])
    radius, height, centre = 0.035, 0.16, np.array([0.65, 0.02])
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.8, 0.04).translate((0.45, -0.4, TABLE_Z - 0.04))
    cylinder = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=96).translate(
        (*centre, TABLE_Z + height / 2))
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in (table, cylinder):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d_W = pixel_rays(K, X_WC).reshape(-1, 3)
    rays = np.hstack([np.broadcast_to(X_WC[:3, 3], d_W.shape), d_W]).astype(np.float32)
    depth = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(K.height, K.width)  # inf: the floor
    png = write_png(tmp_path / "d.png", np.round(np.where(np.isfinite(depth), depth, 0.0) * 1000).astype(np.uint16))
    points = si.read_user_depth(png, write_intrinsics(tmp_path / "k.json", K), pose_string(X_WC))
    # The points are on the table top or the cylinder (or the table's front edge).
    on_top = np.abs(points[:, 2] - TABLE_Z) < 0.002
    r = np.linalg.norm(points[:, :2] - centre, axis=1)
    on_cylinder = (np.abs(r - radius) < 0.003) | ((np.abs(points[:, 2] - TABLE_Z - height) < 0.002) & (r < radius))
    on_front = np.abs(points[:, 0] - 0.45) < 0.002
    assert np.mean(on_top | on_cylinder | on_front) > 0.999 and on_cylinder.sum() > 1000

    report, _ = plan_cloud(points, planner="cluster", cluster_calibration=CLUSTER_FALLBACK)
    assert report.reason == "" and len(report.objects) == 1
    obj = report.objects[0]
    np.testing.assert_allclose(obj["box_center"][:2], centre, atol=0.01)
    np.testing.assert_allclose(sorted(obj["extents"]), sorted([2 * radius, 2 * radius, height]), atol=0.012)
    assert report.n_grasps > 0 and obj["n_grasps"] == report.n_grasps
    grasp_xy = np.array([g["position"][:2] for g in report.grasps])
    assert np.all(np.linalg.norm(grasp_xy - centre, axis=1) < 0.1)
