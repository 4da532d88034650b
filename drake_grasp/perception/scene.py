"""The tabletop scene: MultibodyPlant and SceneGraph with a table, objects and the PR2 head camera.

:func:`build_scene` composes the ``add_*`` functions below into one diagram, in the manner of a
station builder: each function adds its part to a ``DiagramBuilder`` and returns the systems it
added, so other builders (the robot station, experiments) can reuse them piecewise.

Camera chain: ``RgbdSensor`` (VTK renderer, headless) -> :class:`~drake_grasp.perception.stereo_noise.StereoNoise`
-> ``DepthImageToPointCloud`` (world frame) -> :class:`~drake_grasp.perception.segmentation.PointCloudSegmenter`.
"""

import dataclasses as dc
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    Box,
    ClippingRange,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    ProximityProperties,
    RenderCameraCore,
    RenderEngineVtkParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.perception import BaseField, DepthImageToPointCloud
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource
from pydrake.systems.sensors import CameraInfo, PixelType, RgbdSensor

from drake_grasp.objects.models import ObjectModel, get_model
from drake_grasp.scenario import Scenario, camera_pose, validate_scenario
from drake_grasp.perception.segmentation import (
    PointCloudSegmenter,
    SegmentationResult,
    SegmenterParams,
    point_cloud_to_numpy,
)
from drake_grasp.perception.stereo_noise import StereoNoise

RENDERER_NAME = "vtk"
#: Height above the table at which objects are released; they settle during ``settle_time``.
DROP_CLEARANCE = 0.001


@dc.dataclass
class PlacedObject:
    """An object added to the plant: its model, its instance and its body (frame O)."""

    model: ObjectModel
    instance: ModelInstanceIndex
    body_name: str
    X_WO: RigidTransform  # where it was released


@dc.dataclass
class HeadCamera:
    """The systems of the head camera chain."""

    sensor: RgbdSensor
    noise: StereoNoise
    to_point_cloud: DepthImageToPointCloud
    X_WC: RigidTransform
    camera_info: CameraInfo


@dc.dataclass
class Scene:
    """A built scene diagram and handles to its parts."""

    scenario: Scenario
    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    objects: list[PlacedObject]
    camera: HeadCamera
    segmenter: PointCloudSegmenter
    meshcat: Meshcat | None = None

    def object_pose(self, context: Context, index: int = 0) -> RigidTransform:
        """X_WO of object ``index`` in a root ``context``."""
        plant_context = self.plant.GetMyContextFromRoot(context)
        obj = self.objects[index]
        body = self.plant.GetBodyByName(obj.body_name, obj.instance)
        return self.plant.EvalBodyPoseInWorld(plant_context, body)

    def point_cloud(self, context: Context) -> np.ndarray:
        """(N, 3) world-frame points of the noisy stereo cloud (invalid pixels are non-finite)."""
        port = self.camera.to_point_cloud.GetOutputPort("point_cloud")
        cloud = port.Eval(self.camera.to_point_cloud.GetMyContextFromRoot(context))
        return point_cloud_to_numpy(cloud)

    def segmentation(self, context: Context) -> SegmentationResult:
        """Segmenter output in a root ``context``."""
        return self.segmenter.segmentation_output_port.Eval(
            self.segmenter.GetMyContextFromRoot(context)
        )


def add_table(plant: MultibodyPlant, scenario: Scenario) -> str:
    """Weld a compliant-hydroelastic table top to the world; returns the geometry name."""
    table = scenario.table
    X_WT = RigidTransform(
        [table.near_edge_x + table.depth / 2, 0.0, table.height - table.thickness / 2]
    )
    shape = Box(table.depth, table.width, table.thickness)
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(
        resolution_hint=max(table.depth, table.width), hydroelastic_modulus=table.hydroelastic_modulus,
        properties=props,
    )
    props.AddProperty("material", "hunt_crossley_dissipation", table.hunt_crossley_dissipation)
    props.AddProperty(
        "material", "coulomb_friction", CoulombFriction(table.friction, table.friction)
    )
    world = plant.world_body()
    plant.RegisterCollisionGeometry(world, X_WT, shape, "table_collision", props)
    plant.RegisterVisualGeometry(world, X_WT, shape, "table_visual", np.array([0.55, 0.4, 0.28, 1.0]))
    return "table"


def resolve_object(placement) -> ObjectModel:
    """The ObjectModel of a placement: a database model, or the user's mesh prepared on the fly."""
    if placement.model:
        return get_model(placement.model)
    from drake_grasp.objects.user_mesh import prepare_user_mesh  # only needed for user meshes

    return prepare_user_mesh(placement.mesh)


def add_objects(plant: MultibodyPlant, scenario: Scenario) -> list[PlacedObject]:
    """Add every object of the scenario as a free body released just above the table."""
    parser = Parser(plant)
    parser.SetAutoRenaming(True)  # the same model may appear several times
    placed = []
    for placement in scenario.objects:
        model = resolve_object(placement)
        (instance,) = parser.AddModels(str(model.sdf_path))
        bodies = plant.GetBodyIndices(instance)
        if len(bodies) != 1:
            raise ValueError(f"object model {model.name} must have exactly one link, has {len(bodies)}")
        body = plant.get_body(bodies[0])
        X_WO = RigidTransform(
            RollPitchYaw(0.0, 0.0, placement.yaw),
            [placement.x, placement.y, scenario.table.height + DROP_CLEARANCE],
        )
        plant.SetDefaultFloatingBaseBodyPose(body, X_WO)
        placed.append(PlacedObject(model, instance, body.name(), X_WO))
    return placed


def head_camera_info(scenario: Scenario) -> CameraInfo:
    cam = scenario.camera
    return CameraInfo(
        cam.width, cam.height, cam.focal_length_px, cam.focal_length_px,
        (cam.width - 1) / 2, (cam.height - 1) / 2,
    )


def add_head_camera(builder: DiagramBuilder, scene_graph: SceneGraph, scenario: Scenario) -> HeadCamera:
    """Add the head stereo camera: RgbdSensor -> StereoNoise -> DepthImageToPointCloud."""
    cam = scenario.camera
    if not scene_graph.HasRenderer(RENDERER_NAME):
        scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
    info = head_camera_info(scenario)
    core = RenderCameraCore(RENDERER_NAME, info, ClippingRange(cam.near, cam.far), RigidTransform())
    depth_camera = DepthRenderCamera(core, DepthRange(cam.near, cam.far))
    X_WC = RigidTransform(camera_pose(scenario))
    sensor = builder.AddNamedSystem(
        "head_camera", RgbdSensor(scene_graph.world_frame_id(), X_WC, depth_camera)
    )
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    noise = builder.AddNamedSystem("stereo_noise", StereoNoise(cam, seed=scenario.seed))
    builder.Connect(sensor.depth_image_32F_output_port(), noise.depth_image_input_port)
    to_cloud = builder.AddNamedSystem(
        "depth_to_cloud", DepthImageToPointCloud(info, PixelType.kDepth32F, 1.0, BaseField.kXYZs)
    )
    builder.Connect(noise.noisy_depth_image_output_port, to_cloud.GetInputPort("depth_image"))
    pose_source = builder.AddNamedSystem(
        "camera_pose", ConstantValueSource(AbstractValue.Make(X_WC))
    )
    builder.Connect(pose_source.get_output_port(), to_cloud.GetInputPort("camera_pose"))
    return HeadCamera(sensor, noise, to_cloud, X_WC, info)


def build_scene(
    scenario: Scenario,
    *,
    meshcat: Meshcat | None = None,
    segmenter_params: SegmenterParams = SegmenterParams(),
) -> Scene:
    """Build the full scene diagram for a scenario (not yet simulated)."""
    validate_scenario(scenario)
    if not scenario.objects:
        raise ValueError("the scenario has no objects")
    builder = DiagramBuilder()
    config = MultibodyPlantConfig(
        time_step=scenario.time_step, contact_model="hydroelastic_with_fallback",
        discrete_contact_approximation="lagged",
    )
    plant, scene_graph = AddMultibodyPlant(config, builder)
    add_table(plant, scenario)
    objects = add_objects(plant, scenario)
    plant.Finalize()
    camera = add_head_camera(builder, scene_graph, scenario)
    segmenter = builder.AddNamedSystem("segmenter", PointCloudSegmenter(segmenter_params))
    builder.Connect(camera.to_point_cloud.GetOutputPort("point_cloud"), segmenter.point_cloud_input_port)
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration)
        )
    diagram = builder.Build()
    diagram.set_name("tabletop_scene")
    return Scene(scenario, diagram, plant, scene_graph, objects, camera, segmenter, meshcat)


@dc.dataclass
class Observation:
    """What the head camera saw after the objects settled."""

    points: np.ndarray  # (N, 3) valid cloud points, world frame
    n_pixels: int
    segmentation: SegmentationResult
    true_poses: list[RigidTransform]
    render_s: float
    segment_s: float
    settle_s: float


def observe(scene: Scene, simulator: Simulator | None = None) -> tuple[Observation, Simulator]:
    """Let the objects settle for ``scenario.settle_time``, render the cloud and segment it."""
    if simulator is None:
        simulator = Simulator(scene.diagram)
        simulator.Initialize()
    context = simulator.get_mutable_context()
    start = time.perf_counter()
    simulator.AdvanceTo(context.get_time() + scene.scenario.settle_time)
    settle_s = time.perf_counter() - start
    start = time.perf_counter()
    points = scene.point_cloud(context)
    render_s = time.perf_counter() - start
    start = time.perf_counter()
    segmentation = scene.segmentation(context)
    segment_s = time.perf_counter() - start
    valid = points[np.all(np.isfinite(points), axis=1)]
    poses = [scene.object_pose(context, i) for i in range(len(scene.objects))]
    return Observation(valid, len(points), segmentation, poses, render_s, segment_s, settle_s), simulator
