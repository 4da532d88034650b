"""The PR2 head narrow-stereo camera, mounted on the robot.

:func:`add_head_camera` adds the camera chain to a station diagram:

``RgbdSensor`` (VTK, headless; rigidly attached to the torso, so the torso height moves it) ->
:class:`~drake_grasp.perception.stereo_noise.StereoNoise` -> ``DepthImageToPointCloud`` (world frame).

The cloud is expressed in the world with the pose the *robot believes* its camera has:
:class:`CameraPose` composes the torso's pose from the plant's kinematics with the nominal head
mounting (pan and tilt towards the scenario's ``look_at``). With an exact calibration that is where
the sensor renders from; a camera-to-arm calibration error moves the sensor, not the belief.
"""

from __future__ import annotations

import dataclasses as dc

from pydrake.common.value import AbstractValue
from pydrake.geometry import (ClippingRange, DepthRange, DepthRenderCamera, MakeRenderEngineVtk, RenderCameraCore,
                              RenderEngineVtkParams, SceneGraph)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.perception import BaseField, DepthImageToPointCloud
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.sensors import CameraInfo, PixelType, RgbdSensor

from drake_grasp.perception.stereo_noise import StereoNoise
from drake_grasp.scenario import Scenario, camera_pose

RENDERER_NAME = "vtk"


@dc.dataclass
class HeadCamera:
    """The systems of the head camera chain and its mounting."""

    sensor: RgbdSensor
    noise: StereoNoise
    to_point_cloud: DepthImageToPointCloud
    pose: "CameraPose"
    X_PC: RigidTransform  # believed camera pose in its parent body (the torso)
    X_PC_true: RigidTransform  # where the sensor really is on that body
    camera_info: CameraInfo


def head_camera_info(scenario: Scenario) -> CameraInfo:
    cam = scenario.camera
    return CameraInfo(cam.width, cam.height, cam.focal_length_px, cam.focal_length_px,
                      (cam.width - 1) / 2, (cam.height - 1) / 2)


class CameraPose(LeafSystem):
    """X_WC of a camera rigidly mounted on a body, from the plant's body poses.

    .. pydrake_system::

        name: CameraPose
        input_ports:
        - body_poses
        output_ports:
        - X_WC

    ``body_poses`` is ``MultibodyPlant.get_body_poses_output_port()``; ``X_WC`` (a ``RigidTransform``)
    is the pose of the body ``body_index`` composed with the mounting ``X_BC``.
    """

    def __init__(self, body_index, X_BC: RigidTransform):
        super().__init__()
        self._body_index = int(body_index)
        self._X_BC = RigidTransform(X_BC)
        self.body_poses_input_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()]))
        self.X_WC_output_port = self.DeclareAbstractOutputPort(
            "X_WC", lambda: AbstractValue.Make(RigidTransform()), self._calc_X_WC)

    def _calc_X_WC(self, context, output):
        X_WB = self.body_poses_input_port.Eval(context)[self._body_index]
        output.set_value(X_WB @ self._X_BC)


def intrinsics_dict(info: CameraInfo) -> dict:
    """A camera's fx, fy, cx, cy, width and height, as the user-facing intrinsics files hold them."""
    return {"fx": info.focal_x(), "fy": info.focal_y(), "cx": info.center_x(), "cy": info.center_y(),
            "width": info.width(), "height": info.height()}


def head_mounting(scenario: Scenario, X_WP: RigidTransform) -> RigidTransform:
    """X_PC: the camera frame in its parent body P (at X_WP) that points the head at ``look_at``."""
    return X_WP.inverse() @ RigidTransform(camera_pose(scenario))


def add_head_camera(builder: DiagramBuilder, plant: MultibodyPlant, scene_graph: SceneGraph, scenario: Scenario,
                    parent_body, X_WP: RigidTransform, *, X_CC_error: RigidTransform | None = None,
                    seed: int | None = None) -> HeadCamera:
    """Add the head camera chain, mounted on ``parent_body`` (welded at ``X_WP``).

    Parameters
    ----------
    builder, plant, scene_graph : the station's, with ``plant`` finalized.
    parent_body : the body the head is mounted on (the PR2 torso).
    X_WP : the parent body's pose, to compute the head's pan and tilt towards ``scenario.camera.look_at``.
    X_CC_error : the true sensor pose in the believed camera frame (a calibration error; identity when
        None). The cloud is still expressed with the believed pose.
    seed : stereo-noise seed (default ``scenario.seed``).

    Returns
    -------
    HeadCamera
    """
    cam = scenario.camera
    if not scene_graph.HasRenderer(RENDERER_NAME):
        scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
    info = head_camera_info(scenario)
    core = RenderCameraCore(RENDERER_NAME, info, ClippingRange(cam.near, cam.far), RigidTransform())
    depth_camera = DepthRenderCamera(core, DepthRange(cam.near, cam.far))
    X_PC = head_mounting(scenario, X_WP)
    X_PC_true = X_PC if X_CC_error is None else X_PC @ X_CC_error
    frame_id = plant.GetBodyFrameIdOrThrow(parent_body.index())
    sensor = builder.AddNamedSystem("head_camera", RgbdSensor(frame_id, X_PC_true, depth_camera))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    noise = builder.AddNamedSystem("stereo_noise", StereoNoise(cam, seed=scenario.seed if seed is None else seed))
    builder.Connect(sensor.depth_image_32F_output_port(), noise.depth_image_input_port)
    to_cloud = builder.AddNamedSystem(
        "depth_to_cloud", DepthImageToPointCloud(info, PixelType.kDepth32F, 1.0, BaseField.kXYZs))
    builder.Connect(noise.noisy_depth_image_output_port, to_cloud.GetInputPort("depth_image"))
    pose = builder.AddNamedSystem("head_camera_pose", CameraPose(parent_body.index(), X_PC))
    builder.Connect(plant.get_body_poses_output_port(), pose.body_poses_input_port)
    builder.Connect(pose.X_WC_output_port, to_cloud.GetInputPort("camera_pose"))
    return HeadCamera(sensor, noise, to_cloud, pose, X_PC, X_PC_true, info)

