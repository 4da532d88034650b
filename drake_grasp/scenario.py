"""Scenario dataclasses: everything that defines a tabletop scene, loadable from YAML.

The defaults place a PR2-like robot at the world origin (base footprint frame = W), a table in
front of it and one object on the table, seen by the PR2 head narrow-stereo camera. The numbers
follow the PR2's published geometry; the table and torso heights are chosen so that grasps from above and
from the side are reachable by the right arm.

A scenario is read with :func:`load_scenario` (``pydrake.common.yaml.yaml_load_typed``) and can be
written back with :func:`save_scenario`, so every experiment records exactly what it ran.
"""


import dataclasses as dc
import math
from pathlib import Path
from typing import List

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed


@dc.dataclass
class ObjectPlacement:
    """One object standing on the table.

    Exactly one of ``model`` (a database model name) and ``mesh`` (a path to the user's own mesh)
    is set. ``x``, ``y`` are the position of the object-frame origin (the centre of its footprint) in
    the world, ``yaw`` its rotation about the world z axis; z follows from the table.
    """

    model: str = ""
    mesh: str = ""
    x: float = 0.65
    y: float = 0.0
    yaw: float = 0.0


@dc.dataclass
class TableConfig:
    """An axis-aligned table top in front of the robot (world frame, metres)."""

    height: float = 0.72  # top surface above the floor
    near_edge_x: float = 0.45  # distance of the near edge from the base centre
    depth: float = 0.6  # extent along x
    width: float = 1.2  # extent along y
    thickness: float = 0.04
    friction: float = 0.6
    #: Contact of the table (and the floor) with what stands on it. False (the default): point contact
    #: with the objects' convex hulls, which holds a resting object as well and costs a sixth of the
    #: simulation time per object; True: compliant hydroelastic with the modulus and dissipation below
    #: (the gripper's pads are compliant hydroelastic either way).
    hydroelastic: bool = False
    hydroelastic_modulus: float = 1.0e7  # Pa
    hunt_crossley_dissipation: float = 5.0


@dc.dataclass
class CameraConfig:
    """The PR2 head narrow-stereo camera and its stereo-noise model.

    The head pans and tilts so that the optical axis passes through ``look_at`` (world frame).
    """

    width: int = 640
    height: int = 480
    focal_length_px: float = 772.0  # 45 degree horizontal field of view at 640 px
    baseline: float = 0.09
    mount_height: float = 1.29  # above the floor with the torso down; the torso adds to it
    mount_forward: float = 0.07  # ahead of the base centre
    look_at: List[float] = dc.field(default_factory=lambda: [0.65, 0.0, 0.72])
    near: float = 0.2
    far: float = 3.0
    # Stereo noise: sigma_z = z^2 * disparity_noise_px / (f * b).
    disparity_noise_px: float = 0.2
    # Stereo matching fails near depth discontinuities: pixels within this many pixels of a depth
    # jump larger than edge_jump are dropped.
    edge_jump: float = 0.02
    edge_dropout_px: int = 2
    # Independent random dropouts (untextured patches, specularities).
    random_dropout: float = 0.02


@dc.dataclass
class ErrorModel:
    """What a real PR2 gets wrong, drawn afresh for every trial (issue 15; drake_grasp/errors.py).

    Every error is drawn by :func:`drake_grasp.errors.draw_errors` from the trial's ``Scenario.seed`` and
    this model's own ``seed``, so a trial is reproducible; the planners, the IK filter and the executive
    are never told the draws (the run report records them). The defaults are all zero: the exact world,
    the simulation as it was before the error model existed. ``drake_grasp.errors.PRESETS["pr2"]`` holds
    realistic magnitudes (see :mod:`drake_grasp.errors` for why).

    Attributes
    ----------
    camera_translation_sd : float
        Head-camera-to-arm calibration error, translation: standard deviation per axis of the camera
        frame (m). The sensor renders from the true (offset) pose; the cloud is expressed with the
        believed one.
    camera_rotation_sd : float
        The same calibration error, rotation: standard deviation of each component of the rotation
        vector, about the camera frame's axes (rad).
    joint_offset_sd : float
        Arm joint encoder offsets: standard deviation of each of the 7 arm joints' offset (rad). The robot
        believes its arm is at q; it is at q + offset (so it lands where it did not plan to).
    friction_range : list of float
        ``[low, high]``: the effective (dynamic) Coulomb coefficient between the object and the gripper
        pads, drawn uniformly per object; the object's own coefficient is set so that Drake's combination
        with the pads' gives it. Empty: each model's own friction.
    mass_scale_range : list of float
        ``[low, high]``: factor on each object's mass and rotational inertia (same shape and centre of
        mass), drawn uniformly per object. Empty: each model's own mass.
    seed : int
        Salt of the error stream, combined with ``Scenario.seed`` (non-negative).
    """

    camera_translation_sd: float = 0.0
    camera_rotation_sd: float = 0.0
    joint_offset_sd: float = 0.0
    friction_range: List[float] = dc.field(default_factory=list)
    mass_scale_range: List[float] = dc.field(default_factory=list)
    seed: int = 0


def validate_error_model(errors: ErrorModel) -> None:
    """Raise ``ValueError`` with a readable message if an error model is not usable."""
    for name in ("camera_translation_sd", "camera_rotation_sd", "joint_offset_sd"):
        value = getattr(errors, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"errors.{name} must be finite and non-negative, got {value}")
    if errors.camera_translation_sd > 0.1 or errors.camera_rotation_sd > 0.2 or errors.joint_offset_sd > 0.2:
        raise ValueError("errors: calibration errors above 10 cm or 0.2 rad standard deviation are not a "
                         "miscalibrated robot but a broken one")
    for name, upper in (("friction_range", 2.0), ("mass_scale_range", 10.0)):
        values = list(getattr(errors, name))
        if not values:
            continue
        if len(values) != 2 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"errors.{name} must be empty or [low, high], got {values}")
        low, high = values
        if not 0 < low <= high < upper:
            raise ValueError(f"errors.{name} needs 0 < low <= high < {upper}, got {values}")
    if errors.seed < 0:
        raise ValueError(f"errors.seed must be non-negative, got {errors.seed}")


@dc.dataclass
class Scenario:
    """A complete tabletop scene."""

    objects: List[ObjectPlacement] = dc.field(default_factory=list)
    table: TableConfig = dc.field(default_factory=TableConfig)
    camera: CameraConfig = dc.field(default_factory=CameraConfig)
    torso_height: float = 0.25  # PR2 torso lift, within [0, 0.33]
    # 2 ms: the floating-gripper calibration's step; on the same grasps the PR2's outcomes and lift heights
    # match those at 1 ms (docs/reality.md, "The physics step") and the simulation runs about 1.6x faster.
    time_step: float = 0.002
    settle_time: float = 0.3  # simulated before the camera looks, so objects rest on the table
    seed: int = 0  # seeds the stereo noise and the error draws; the same seed gives the same cloud
    errors: ErrorModel = dc.field(default_factory=ErrorModel)  # execution and calibration errors (all zero: exact)


def validate_scenario(scenario: Scenario) -> None:
    """Raise ``ValueError`` with a readable message if the scenario is not physically sensible."""
    if not 0.0 <= scenario.torso_height <= 0.33:
        raise ValueError(f"torso_height {scenario.torso_height} is outside the PR2 range [0, 0.33]")
    if scenario.time_step <= 0:
        raise ValueError("time_step must be positive")
    if scenario.settle_time < 0:
        raise ValueError("settle_time must be non-negative")
    table = scenario.table
    if min(table.height, table.depth, table.width, table.thickness) <= 0:
        raise ValueError("table dimensions must be positive")
    for i, obj in enumerate(scenario.objects):
        if bool(obj.model) == bool(obj.mesh):
            raise ValueError(f"objects[{i}]: set exactly one of 'model' and 'mesh'")
        values = (obj.x, obj.y, obj.yaw)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"objects[{i}]: pose {values} is not finite")
        inside_x = table.near_edge_x <= obj.x <= table.near_edge_x + table.depth
        inside_y = abs(obj.y) <= table.width / 2
        if not (inside_x and inside_y):
            raise ValueError(
                f"objects[{i}] at (x={obj.x}, y={obj.y}) is not above the table "
                f"(x in [{table.near_edge_x}, {table.near_edge_x + table.depth}], "
                f"|y| <= {table.width / 2})"
            )
    cam = scenario.camera
    if cam.width <= 0 or cam.height <= 0 or cam.focal_length_px <= 0 or cam.baseline <= 0:
        raise ValueError("camera intrinsics must be positive")
    if not 0.0 <= cam.random_dropout < 1.0:
        raise ValueError("camera.random_dropout must be in [0, 1)")
    validate_error_model(scenario.errors)


def load_scenario(path: str | Path | None = None, *, data: str | None = None) -> Scenario:
    """Load a :class:`Scenario` from a YAML file or string; missing fields take their defaults."""
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"scenario file not found: {path}")
        scenario = yaml_load_typed(schema=Scenario, filename=str(path), defaults=Scenario())
    else:
        scenario = yaml_load_typed(schema=Scenario, data=data or "{}", defaults=Scenario())
    validate_scenario(scenario)
    return scenario


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    """Write a scenario as YAML (readable by :func:`load_scenario`)."""
    Path(path).write_text(yaml_dump_typed(scenario))


def camera_height(scenario: Scenario) -> float:
    """Height of the head camera above the floor for the scenario's torso height."""
    return scenario.camera.mount_height + scenario.torso_height


def camera_pose(scenario: Scenario) -> np.ndarray:
    """X_WC (4, 4): the camera frame (Drake convention: +z optical axis, +x right, +y down)."""
    cam = scenario.camera
    return look_at_pose([cam.mount_forward, 0.0, camera_height(scenario)], cam.look_at)


def look_at_pose(p_WC, p_WT) -> np.ndarray:
    """X_WC (4, 4) of a camera at ``p_WC`` whose optical axis (+z) passes through ``p_WT``, image rows
    (+y) pointing down as much as possible, +x right."""
    p_WC = np.asarray(p_WC, float)
    z = np.asarray(p_WT, float) - p_WC
    if not np.linalg.norm(z) > 1e-9:
        raise ValueError("the camera and the point it looks at coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight down: any right vector will do
        x = np.array([0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, y, z])
    X[:3, 3] = p_WC
    return X
