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

In a run, :class:`ViewFusion` sits between the head camera's cloud and the segmenter: while the
executive asks for no second view its output is the head camera's cloud; when it asks (a
:class:`ViewRequest` with a target), the output is the fused cloud, so the whole pipeline (segmentation,
recognition, planning, the IK filter) works on both views. :func:`drake_grasp.station.look_again` takes
a second view on request outside a run.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject, SceneGraph
from pydrake.math import RigidTransform
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import LeafSystem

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


def render_cloud(query, depth_camera, world_frame_id, X_WC, X_CC_error, config, intrinsics,
                 rng: np.random.Generator) -> np.ndarray:
    """(N, 3) world-frame points of one rendered depth view: the sensor at the believed pose ``X_WC`` (4, 4)
    composed with the calibration error ``X_CC_error`` (RigidTransform), the depth with the stereo noise of
    ``config`` (a :class:`~drake_grasp.scenario.CameraConfig`), expressed with the believed pose."""
    from pydrake.math import RigidTransform

    from drake_grasp.perception.sensor_input import depth_to_cloud

    image = query.RenderDepthImage(depth_camera, world_frame_id, RigidTransform(np.asarray(X_WC, float)) @ X_CC_error)
    depth = apply_stereo_noise(np.array(image.data, copy=True)[:, :, 0], config, rng)
    return depth_to_cloud(depth, intrinsics, np.asarray(X_WC, float))


def _intrinsics(info):
    from drake_grasp.perception.sensor_input import Intrinsics

    return Intrinsics(info.focal_x(), info.focal_y(), info.center_x(), info.center_y(), info.width(), info.height())


def render_view(station, context, X_WC, *, seed: int = 0) -> np.ndarray:
    """(N, 3) world-frame points seen by the head camera moved to the believed pose ``X_WC`` (4, 4), at the
    state of ``context``: the sensor sits at that pose composed with the head camera's calibration error,
    the depth gets the station's stereo noise (seeded by ``seed``), and the cloud is expressed with the
    believed pose."""
    camera, scene_graph = station.camera, station.scene_graph
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    return render_cloud(query, camera.sensor.default_depth_render_camera(), scene_graph.world_frame_id(), X_WC,
                        camera.X_PC.inverse() @ camera.X_PC_true, station.scenario.camera,
                        _intrinsics(camera.camera_info), np.random.default_rng(seed))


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


@dc.dataclass(frozen=True)
class ViewRequest:
    """What the executive asks of :class:`ViewFusion`: ``p_WT`` (3,) to look at from the second viewpoint,
    or None for the head camera's view alone."""

    p_WT: tuple | None = None


class ViewFusion(LeafSystem):
    """The head camera's cloud, or (on request) that cloud fused with a second view.

    .. pydrake_system::

        name: ViewFusion
        input_ports:
        - point_cloud
        - query_object
        - camera_pose
        - view_request
        output_ports:
        - point_cloud

    ``point_cloud``: the head camera's (world frame, ``DepthImageToPointCloud``'s). ``query_object``: the
    scene graph's, to render the second view. ``camera_pose``: X_WC the robot believes (a
    ``RigidTransform``, the head camera's ``CameraPose``). ``view_request``: a :class:`ViewRequest`
    (unconnected: none). The second view is :func:`second_view_pose` from the current camera pose, rendered
    with the head camera's intrinsics, calibration error and stereo noise, fused by :func:`fuse_clouds`.
    """

    def __init__(self, camera, config, *, seed: int = 0, raise_by: float = RAISE):
        super().__init__()
        self._depth_camera = camera.sensor.default_depth_render_camera()
        self._X_CC_error = camera.X_PC.inverse() @ camera.X_PC_true
        self._config, self._intrinsics = config, _intrinsics(camera.camera_info)
        self._seed, self._raise_by = int(seed), float(raise_by)
        self.point_cloud_input_port = self.DeclareAbstractInputPort("point_cloud", AbstractValue.Make(PointCloud()))
        self.query_object_input_port = self.DeclareAbstractInputPort("query_object", AbstractValue.Make(QueryObject()))
        self.camera_pose_input_port = self.DeclareAbstractInputPort("camera_pose", AbstractValue.Make(RigidTransform()))
        self.view_request_input_port = self.DeclareAbstractInputPort("view_request", AbstractValue.Make(ViewRequest()))
        self.point_cloud_output_port = self.DeclareAbstractOutputPort(
            "point_cloud", lambda: AbstractValue.Make(PointCloud()), self._calc_cloud)

    def _calc_cloud(self, context, output):
        first = self.point_cloud_input_port.Eval(context)
        request = (self.view_request_input_port.Eval(context) if self.view_request_input_port.HasValue(context)
                   else ViewRequest())
        if request.p_WT is None:
            output.set_value(first)
            return
        from drake_grasp.perception.segmentation import point_cloud_to_numpy

        X_WC = self.camera_pose_input_port.Eval(context).GetAsMatrix4()
        X_WC2 = second_view_pose(X_WC, request.p_WT, raise_by=self._raise_by)
        second = render_cloud(self.query_object_input_port.Eval(context), self._depth_camera,
                              SceneGraph.world_frame_id(), X_WC2, self._X_CC_error, self._config, self._intrinsics,
                              np.random.default_rng(self._seed + 1))
        fused = fuse_clouds(point_cloud_to_numpy(first), second)
        cloud = PointCloud(len(fused), Fields(BaseField.kXYZs))
        cloud.mutable_xyzs()[:] = fused.T
        output.set_value(cloud)
