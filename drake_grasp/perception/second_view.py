"""A second look from another viewpoint, fused with the first (beyond the paper: its Sec. VI).

When nothing is trusted and the object needs another view (:mod:`drake_grasp.planning.diagnosis`), the PR2
can raise its torso (up to 33 cm) and point its head at the object: from higher up the camera sees more
of the object's top and inside, and an object cut by the image border comes into the middle of the view.
This module renders that view with the station's own head camera model and fuses the two clouds:

* :func:`second_view_pose` picks the viewpoint: the first camera raised by ``raise_by`` and aimed at
  the target;
* :func:`render_view` renders the station's scene from a camera pose in the middle of a run (the same
  intrinsics, the same stereo-noise model, the same camera-to-arm calibration error as the head camera:
  the cloud is expressed with the pose the robot *believes*, as the first one is);
* :func:`fuse_clouds` merges world-frame clouds on a voxel grid (Open3D);
* :func:`surface_coverage` measures, against a true mesh, how much of the object a cloud covers.

What is not built yet: the executive deciding on its own to take the second view in a run; today
:func:`drake_grasp.station.look_again` does it on request.
"""

from __future__ import annotations

import numpy as np

from drake_grasp.execution import robot as pr2
from drake_grasp.perception.stereo_noise import apply_stereo_noise
from drake_grasp.scenario import look_at_pose

#: How far the torso rises for the second view (m; the PR2's travel is 0.33 m).
RAISE = 0.25
#: Voxel size of the fused cloud (m): about the stereo noise, so overlapping views do not double points.
FUSION_VOXEL = 0.002


def second_view_pose(X_WC, p_WT, *, raise_by: float = RAISE) -> np.ndarray:
    """X_WC (4, 4) of the second view: the first camera ``X_WC`` raised by ``raise_by`` along world z and
    aimed at the target point ``p_WT`` (3,)."""
    X_WC = np.asarray(X_WC, float)
    if not 0.0 <= raise_by <= pr2.TORSO_RANGE[1] - pr2.TORSO_RANGE[0]:
        raise ValueError(f"the torso rises at most {pr2.TORSO_RANGE[1]:.2f} m, asked {raise_by}")
    return look_at_pose(X_WC[:3, 3] + [0.0, 0.0, raise_by], p_WT)


def render_view(station, context, X_WC, *, seed: int = 0) -> np.ndarray:
    """(N, 3) world-frame points seen by the head camera moved to the believed pose ``X_WC`` (4, 4), at the
    state of ``context``: the sensor sits at that pose composed with the head camera's calibration error,
    the depth gets the station's stereo noise (seeded by ``seed``), and the cloud is expressed with the
    believed pose."""
    from pydrake.math import RigidTransform

    from drake_grasp.perception.sensor_input import Intrinsics, depth_to_cloud

    camera, scene_graph = station.camera, station.scene_graph
    X_CC_error = camera.X_PC.inverse() @ camera.X_PC_true
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    image = query.RenderDepthImage(camera.sensor.default_depth_render_camera(), scene_graph.world_frame_id(),
                                   RigidTransform(np.asarray(X_WC, float)) @ X_CC_error)
    depth = apply_stereo_noise(np.array(image.data, copy=True)[:, :, 0], station.scenario.camera,
                               np.random.default_rng(seed))
    info = camera.camera_info
    intrinsics = Intrinsics(info.focal_x(), info.focal_y(), info.center_x(), info.center_y(), info.width(),
                            info.height())
    return depth_to_cloud(depth, intrinsics, np.asarray(X_WC, float))


def fuse_clouds(*clouds, voxel: float = FUSION_VOXEL) -> np.ndarray:
    """(M, 3) the union of world-frame clouds (N_i, 3) on a voxel grid (non-finite points dropped)."""
    import open3d as o3d

    points = np.vstack([np.asarray(c, float).reshape(-1, 3) for c in clouds]) if clouds else np.zeros((0, 3))
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0:
        return points
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(cloud.voxel_down_sample(voxel).points, float)


def surface_coverage(points, mesh, X_WO, *, radius: float = 0.005, n_samples: int = 3000, seed: int = 0) -> float:
    """Fraction of a mesh's surface (uniform samples, at ``X_WO``) within ``radius`` of a cloud point."""
    import trimesh
    from scipy.spatial import cKDTree

    points = np.asarray(points, float).reshape(-1, 3)
    if len(points) == 0:
        return 0.0
    X_WO = np.asarray(X_WO, float)
    samples = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)[0] @ X_WO[:3, :3].T + X_WO[:3, 3]
    distance = cKDTree(points).query(samples, distance_upper_bound=radius)[0]
    return float(np.mean(np.isfinite(distance)))
