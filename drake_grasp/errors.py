"""A world as unforgiving as a real PR2: the error model's draws and their wiring into the station.

A scenario's ``errors:`` section (:class:`~drake_grasp.scenario.ErrorModel`) says how large each error
is; :func:`draw_errors` draws one trial's errors from the trial's seed (a pure function, no Drake), and
the station applies them (:func:`add_objects` before ``Finalize``, :func:`apply_errors` after):

==========================  ==============================================================================
error                       how the world applies it (the robot is never told)
==========================  ==============================================================================
camera-to-arm calibration   the head camera's sensor renders from ``X_PC X_CC_error`` while the cloud is
                            expressed with the believed mounting ``X_PC``
                            (:func:`drake_grasp.perception.camera.add_head_camera`)
arm encoder offsets         :class:`ArmEncoderOffsets` between the plant and the robot: the IK filter and
                            the executive read ``q_true - offset``, and the PD set points the executive
                            streams are shifted by ``+offset`` on their way into the plant, so a commanded
                            q (the IK's) puts the arm at q + offset
object friction             each object's own Coulomb coefficient, set so that Drake's combination with the
                            pads' (``2 mu_o mu_p / (mu_o + mu_p)``) is the drawn effective coefficient
object mass                 each object's mass and rotational inertia scaled (same shape, same centre of
                            mass)
==========================  ==============================================================================

Friction and mass are model parameters Drake fixes when a body is created (a context can change the
mass, but every simulation starts from the default context), so a varied object is parsed from its SDF
with the drawn values written in. All-zero errors add nothing: the station is exactly the error-free one.

Draws
-----
Each error has its own random stream, a child of ``SeedSequence([SALT, scenario.seed, errors.seed])``:
camera, joints, friction, mass. Each stream draws standard variates that are then scaled by the model's
magnitudes, so the same trial seed gives the same *direction* of error at every magnitude (a sweep over
the calibration error's scale compares paired trials), and enabling one error never changes another's
draw. Per-object draws are in object order.

The ``pr2`` preset (:data:`PRESETS`)
------------------------------------
Chosen so that the gripper's error at the object is about the paper's Eq. 4 scale (sigma = 0.47 cm per
axis, sigma points at +-1 cm), from figures a real PR2 plausibly has:

* **camera-to-arm calibration: 3 mm per axis and 0.25 degree per axis.** The head's stereo pair sits
  about 1.0 m from the tabletop objects, so a rotation error moves the perceived object by ~17 mm per
  degree across the line of sight: 0.25 degree is 4.4 mm, which with 3 mm of translation moves the
  perceived object by 3.9-5.2 mm (rms) along each world axis, 7 mm on average in all. (The 5 mm and
  1 degree the issue offers as an example would be ~18 mm per axis at 1 m, four times the error Eq. 4 is
  built for and more than a calibrated PR2 shows; a kinematic calibration of the PR2's head and arms
  leaves a few millimetres.)
* **arm joint encoder offsets: 0.003 rad (0.17 degree) per joint.** The PR2 homes each joint on an
  optical flag, repeatable to a fraction of a degree; over the 0.7 m from the shoulder to the tool frame
  this moves the gripper by 1.0-2.2 mm (rms) along each axis, 2.9 mm on average in all (forward kinematics
  at a tabletop side grasp).

Together the gripper misses its planned pose by about 5 mm per axis: the paper's sigma.
* **friction against the pads: uniform in [0.3, 0.9].** The effective dynamic coefficient of the PR2's
  rubber-like fingertip pads on household surfaces: ~0.3-0.4 on smooth, wet or waxy ones (a cold bottle
  with condensation, a polyethylene cup), 0.5-0.7 on painted metal, cardboard and most plastics, up to
  ~0.9 on clean dry glass. (The models' own friction gives 0.57-0.67 with the pads.)
* **mass: a factor uniform in [0.75, 1.5].** The models' masses come from their volume at one density per
  class; real containers are full, half full or empty, and heavier or lighter materials (glass against
  plastic) change the mass by such factors. Every test object stays far below the arm's 1.8 kg payload.

The world's difficulty was then calibrated on the naive planner over the training models (the geometric
errors scaled by 1, 2 and 3 with :func:`scaled`, :func:`drake_grasp.experiments.reality.calibrate_world`):
scale 1 gave 53 of 62 (85 %; 81 % rechecked in the final world) against the real PR2's 84 %, so the
preset is kept as it is.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from drake_grasp.execution.robot import ARM_JOINTS  # the order of DrawnErrors.joint_offsets
from drake_grasp.scenario import ErrorModel, Scenario, validate_error_model

#: Fixed salt of the error streams (keeps them independent of every other use of the trial's seed).
SALT = 20110515

#: Named error models. ``exact``: no error (the default). ``pr2``: realistic magnitudes (module notes).
PRESETS = {
    "exact": ErrorModel(),
    "pr2": ErrorModel(camera_translation_sd=0.003, camera_rotation_sd=math.radians(0.25), joint_offset_sd=0.003,
                      friction_range=[0.3, 0.9], mass_scale_range=[0.75, 1.5]),
}


def error_model_key(errors: ErrorModel) -> str:
    """Short hash of an error model and of this module's source (how its draws are made and applied)."""
    h = hashlib.sha256(Path(__file__).read_bytes())
    h.update(json.dumps(dc.asdict(errors), sort_keys=True).encode())
    return h.hexdigest()[:12]


def preset(name: str, **overrides) -> ErrorModel:
    """A fresh copy of a named error model (:data:`PRESETS`), with fields overridden."""
    if name not in PRESETS:
        raise ValueError(f"unknown error preset {name!r}; known: {', '.join(PRESETS)}")
    model = dc.replace(PRESETS[name], **overrides)
    model.friction_range = list(model.friction_range)
    model.mass_scale_range = list(model.mass_scale_range)
    validate_error_model(model)
    return model


def scaled(errors: ErrorModel, factor: float) -> ErrorModel:
    """The error model with its geometric errors (camera translation and rotation, joint offsets) scaled by
    ``factor``; the physical variation of the objects is unchanged."""
    if not (math.isfinite(factor) and factor >= 0):
        raise ValueError(f"factor must be finite and non-negative, got {factor}")
    return dc.replace(errors, camera_translation_sd=errors.camera_translation_sd * factor,
                      camera_rotation_sd=errors.camera_rotation_sd * factor,
                      joint_offset_sd=errors.joint_offset_sd * factor,
                      friction_range=list(errors.friction_range), mass_scale_range=list(errors.mass_scale_range))


# ---------------------------------------------------------------------------------------------------
# Drawing (pure numpy)


def rotation_matrix(rotation_vector) -> np.ndarray:
    """(3, 3) rotation of a rotation vector (axis times angle, rad), by Rodrigues' formula."""
    w = np.asarray(rotation_vector, float).reshape(3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


@dc.dataclass(frozen=True)
class DrawnErrors:
    """One trial's errors (what the world does and the robot does not know).

    Attributes
    ----------
    camera_translation : (3,) m, the true sensor's origin in the believed camera frame C.
    camera_rotation : (3,) rad, rotation vector of the true sensor frame in C.
    joint_offsets : (7,) rad, per arm joint (:data:`ARM_JOINTS`): the arm is at the believed q + offset.
    friction : per object, the effective dynamic Coulomb coefficient against the pads; empty: the models'
        own friction.
    mass_scale : per object, the factor on its mass and inertia; empty: the models' own masses.
    """

    camera_translation: np.ndarray = dc.field(default_factory=lambda: np.zeros(3))
    camera_rotation: np.ndarray = dc.field(default_factory=lambda: np.zeros(3))
    joint_offsets: np.ndarray = dc.field(default_factory=lambda: np.zeros(7))
    friction: tuple = ()
    mass_scale: tuple = ()

    def __post_init__(self):
        for name, n in (("camera_translation", 3), ("camera_rotation", 3), ("joint_offsets", 7)):
            value = np.array(getattr(self, name), float).reshape(-1)
            if value.shape != (n,) or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be {n} finite numbers, got {getattr(self, name)!r}")
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        for name in ("friction", "mass_scale"):
            value = tuple(float(v) for v in getattr(self, name))
            if any(not (math.isfinite(v) and v > 0) for v in value):
                raise ValueError(f"{name} must be positive numbers, got {value}")
            object.__setattr__(self, name, value)

    @property
    def X_CC(self) -> np.ndarray:
        """(4, 4) the true sensor pose in the believed camera frame (the camera calibration error)."""
        X = np.eye(4)
        X[:3, :3] = rotation_matrix(self.camera_rotation)
        X[:3, 3] = self.camera_translation
        return X

    @property
    def has_camera_error(self) -> bool:
        return bool(np.any(self.camera_translation != 0) or np.any(self.camera_rotation != 0))

    @property
    def has_joint_offsets(self) -> bool:
        return bool(np.any(self.joint_offsets != 0))

    @property
    def has_object_variation(self) -> bool:
        return bool(self.friction or self.mass_scale)

    @property
    def is_zero(self) -> bool:
        """No error at all: the station is the exact world."""
        return not (self.has_camera_error or self.has_joint_offsets or self.has_object_variation)

    def to_dict(self) -> dict:
        """JSON-ready: the draws, and the camera error's size (mm, degrees) for reading."""
        return {
            "camera_translation": [float(v) for v in self.camera_translation],
            "camera_rotation": [float(v) for v in self.camera_rotation],
            "camera_offset_mm": round(1000 * float(np.linalg.norm(self.camera_translation)), 3),
            "camera_angle_deg": round(math.degrees(float(np.linalg.norm(self.camera_rotation))), 4),
            "joint_offsets": [float(v) for v in self.joint_offsets],
            "friction": list(self.friction),
            "mass_scale": list(self.mass_scale),
        }


def _streams(errors: ErrorModel, seed: int) -> list[np.random.Generator]:
    root = np.random.SeedSequence([SALT, int(seed) % 2**64, int(errors.seed)])
    return [np.random.default_rng(s) for s in root.spawn(4)]


def draw_errors(errors: ErrorModel, seed: int, n_objects: int) -> DrawnErrors:
    """Draw one trial's errors.

    Parameters
    ----------
    errors : the error model (magnitudes and its own seed).
    seed : the trial's seed (``Scenario.seed``).
    n_objects : objects in the scene (one friction and one mass factor each).

    Returns
    -------
    DrawnErrors
        The same for the same arguments, bit for bit. Gaussian errors are the model's standard deviation
        times a standard normal of the error's own stream; friction and mass are uniform in their ranges.
    """
    validate_error_model(errors)
    if n_objects < 0:
        raise ValueError(f"n_objects must be non-negative, got {n_objects}")
    camera, joints, friction, mass = _streams(errors, seed)
    unit_camera = camera.standard_normal(6)
    unit_joints = joints.standard_normal(7)
    drawn_friction = ()
    if errors.friction_range:
        low, high = errors.friction_range
        drawn_friction = tuple(low + (high - low) * friction.random(n_objects))
    drawn_mass = ()
    if errors.mass_scale_range:
        low, high = errors.mass_scale_range
        drawn_mass = tuple(low + (high - low) * mass.random(n_objects))
    return DrawnErrors(errors.camera_translation_sd * unit_camera[:3], errors.camera_rotation_sd * unit_camera[3:],
                       errors.joint_offset_sd * unit_joints, drawn_friction, drawn_mass)


def scenario_errors(scenario: Scenario) -> DrawnErrors:
    """The errors of a scenario's trial: its error model drawn with its seed, one draw per object."""
    return draw_errors(scenario.errors, scenario.seed, len(scenario.objects))


# ---------------------------------------------------------------------------------------------------
# Friction arithmetic (Drake's combination of two surfaces' coefficients)


def combined_friction(mu_a: float, mu_b: float) -> float:
    """Drake's coefficient of a contact between two surfaces: ``2 mu_a mu_b / (mu_a + mu_b)``."""
    return 0.0 if mu_a + mu_b == 0 else 2.0 * mu_a * mu_b / (mu_a + mu_b)


def object_friction_for(effective: float, pad: float) -> float:
    """The object's own coefficient that gives ``effective`` against a pad of coefficient ``pad``."""
    if not 0 < effective < 2 * pad:
        raise ValueError(f"an effective coefficient of {effective} against pads of {pad} needs "
                         f"0 < effective < {2 * pad}")
    return effective * pad / (2 * pad - effective)


# ---------------------------------------------------------------------------------------------------
# Drake wiring


def _pad_friction(plant, scene_graph) -> float:
    """The dynamic Coulomb coefficient of the PR2's fingertip pads (from their proximity properties)."""
    from drake_grasp.execution.robot import FINGER_BODIES

    inspector = scene_graph.model_inspector()
    values = []
    for name in FINGER_BODIES:
        body = plant.GetBodyByName(name)
        for gid in plant.GetCollisionGeometriesForBody(body):
            if "pad" in inspector.GetName(gid):
                values.append(inspector.GetProximityProperties(gid).GetProperty("material", "coulomb_friction")
                              .dynamic_friction())
    if not values:
        raise ValueError("the PR2 model has no pad collision geometry (a collision named '*pad*' on the fingers)")
    return float(np.mean(values))


_DRAKE_NS = "http://drake.mit.edu"


def varied_sdf(sdf_path: Path, *, friction: float | None = None, pad_friction: float = 1.0,
               mass_scale: float | None = None) -> str:
    """An object model's SDF text with a drawn friction and mass written in, mesh URIs made absolute.

    ``friction`` is the effective coefficient against the pads (the object's own dynamic coefficient is
    :func:`object_friction_for`; its static one keeps the model's static/dynamic ratio); ``mass_scale``
    multiplies the mass and the inertia tensor.
    """
    sdf_path = Path(sdf_path).resolve()
    ET.register_namespace("drake", _DRAKE_NS)
    root = ET.fromstring(sdf_path.read_text())
    for uri in root.iter("uri"):
        text = (uri.text or "").strip()
        if "://" not in text:
            uri.text = (sdf_path.parent / text).resolve().as_uri()
    if mass_scale is not None:
        for inertial in root.iter("inertial"):
            mass = inertial.find("mass")
            if mass is not None:
                mass.text = repr(float(mass.text) * mass_scale)
            inertia = inertial.find("inertia")
            if inertia is not None:
                for element in inertia:
                    element.text = repr(float(element.text) * mass_scale)
    if friction is not None:
        mu = object_friction_for(friction, pad_friction)
        tags = {t: f"{{{_DRAKE_NS}}}{t}" for t in ("proximity_properties", "mu_dynamic", "mu_static")}
        found = False
        for props in root.iter(tags["proximity_properties"]):
            found = True
            dynamic, static = props.find(tags["mu_dynamic"]), props.find(tags["mu_static"])
            ratio = 1.0
            if dynamic is not None and static is not None and float(dynamic.text) > 0:
                ratio = max(1.0, float(static.text) / float(dynamic.text))
            for tag, value in (("mu_dynamic", mu), ("mu_static", mu * ratio)):
                element = props.find(tags[tag])
                if element is None:
                    element = ET.SubElement(props, tags[tag])
                element.text = repr(value)
        if not found:
            raise ValueError(f"{sdf_path}: no drake:proximity_properties to set the friction in")
    return ET.tostring(root, encoding="unicode")


def add_objects(plant, scene_graph, scenario: Scenario, drawn: DrawnErrors):
    """Add the scenario's objects to an unfinalized plant with their drawn friction and mass.

    Without object variation this is :func:`drake_grasp.world.add_objects` itself; otherwise each object is
    added as that function does (a free body released just above the table), parsed from
    :func:`varied_sdf`. Call it after :func:`drake_grasp.execution.robot.add_pr2` (the pads' friction is
    read from the plant).

    Returns
    -------
    list of :class:`~drake_grasp.world.PlacedObject`
    """
    from drake_grasp import world

    if not drawn.has_object_variation:
        return world.add_objects(plant, scenario)
    n = len(scenario.objects)
    for name in ("friction", "mass_scale"):
        values = getattr(drawn, name)
        if values and len(values) != n:
            raise ValueError(f"drawn {name} has {len(values)} values for {n} objects")
    pad = _pad_friction(plant, scene_graph) if drawn.friction else 1.0

    def model_text(k: int, model) -> str:
        return varied_sdf(model.sdf_path, friction=drawn.friction[k] if drawn.friction else None, pad_friction=pad,
                          mass_scale=drawn.mass_scale[k] if drawn.mass_scale else None)

    return world.add_objects(plant, scenario, model_text=model_text)


class ArmEncoderOffsets(LeafSystem):
    """The arm's encoder offsets between the plant and the robot's software.

    .. pydrake_system::

        name: ArmEncoderOffsets
        input_ports:
        - true_state
        - commanded_state
        output_ports:
        - measured_state
        - motor_command

    ``true_state``: the plant's PR2 instance state [q; v]; ``measured_state`` what the robot reads,
    ``q - offset`` on the arm joints. ``commanded_state``: the executive's PD set points [qd; vd] in
    actuator order; ``motor_command`` the set points the motors really servo to, ``qd + offset`` on the
    arm joints (the encoders read ``q - offset``, so they settle at ``q = qd + offset``). Velocities are
    unchanged. Each output depends on its own input only (no feedthrough between the two paths).

    Parameters
    ----------
    state_offset, command_offset : the offsets on the two vectors (:func:`encoder_offset_vectors`).
    """

    def __init__(self, state_offset: np.ndarray, command_offset: np.ndarray):
        super().__init__()
        self._state_offset = np.asarray(state_offset, float).copy()
        self._command_offset = np.asarray(command_offset, float).copy()
        self.true_state_input_port = self.DeclareVectorInputPort("true_state", len(self._state_offset))
        self.commanded_state_input_port = self.DeclareVectorInputPort("commanded_state", len(self._command_offset))
        self.measured_state_output_port = self.DeclareVectorOutputPort(
            "measured_state", BasicVector(len(self._state_offset)), self._calc_measured,
            prerequisites_of_calc={self.input_port_ticket(self.true_state_input_port.get_index())})
        self.motor_command_output_port = self.DeclareVectorOutputPort(
            "motor_command", BasicVector(len(self._command_offset)), self._calc_command,
            prerequisites_of_calc={self.input_port_ticket(self.commanded_state_input_port.get_index())})

    def _calc_measured(self, context, output):
        output.SetFromVector(self.true_state_input_port.Eval(context) - self._state_offset)

    def _calc_command(self, context, output):
        output.SetFromVector(self.commanded_state_input_port.Eval(context) + self._command_offset)


def encoder_offset_vectors(plant, pr2, joint_offsets) -> tuple[np.ndarray, np.ndarray]:
    """The offsets of :class:`ArmEncoderOffsets`: on the PR2 instance's state [q; v] and on its desired
    state [qd; vd] (actuator order)."""
    offsets = np.asarray(joint_offsets, float).reshape(7)
    nq = plant.num_positions(pr2.instance)
    first = plant.GetJointByName(ARM_JOINTS[0], pr2.instance).position_start()
    state = np.zeros(2 * nq)
    for name, d in zip(ARM_JOINTS, offsets):
        state[pr2.joint(name).position_start() - first] = d
    order = pr2.actuator_order()
    command = np.zeros(2 * len(order))
    for row, name in enumerate(order):
        if name in ARM_JOINTS:
            command[row] = offsets[ARM_JOINTS.index(name)]
    return state, command


@dc.dataclass
class AppliedErrors:
    """What :func:`apply_errors` gives the station builder to wire.

    Attributes
    ----------
    drawn : the trial's errors.
    robot_state_output : the PR2 state the robot *measures* (for the IK filter and the executive): the
        plant's own state port without joint offsets.
    desired_state_input : where the executive's PD set points go: the plant's desired-state port without
        joint offsets.
    X_CC_error : the camera calibration error for ``add_head_camera`` (None without one).
    encoder_offsets : the :class:`ArmEncoderOffsets` system, or None.
    """

    drawn: DrawnErrors
    robot_state_output: object
    desired_state_input: object
    X_CC_error: object = None
    encoder_offsets: object = None


def apply_errors(builder, plant, pr2, drawn: DrawnErrors) -> AppliedErrors:
    """Wire a trial's joint offsets and prepare its camera error (after ``plant.Finalize()``; the objects'
    friction and mass are :func:`add_objects`'s part).

    With zero joint offsets nothing is added (the ports are the plant's own).
    """
    from pydrake.math import RigidTransform, RotationMatrix

    X_CC_error = None
    if drawn.has_camera_error:
        X = drawn.X_CC
        X_CC_error = RigidTransform(RotationMatrix(X[:3, :3]), X[:3, 3])
    if not drawn.has_joint_offsets:
        return AppliedErrors(drawn, plant.get_state_output_port(pr2.instance),
                             plant.get_desired_state_input_port(pr2.instance), X_CC_error)
    state, command = encoder_offset_vectors(plant, pr2, drawn.joint_offsets)
    encoders = builder.AddNamedSystem("arm_encoder_offsets", ArmEncoderOffsets(state, command))
    builder.Connect(plant.get_state_output_port(pr2.instance), encoders.true_state_input_port)
    builder.Connect(encoders.motor_command_output_port, plant.get_desired_state_input_port(pr2.instance))
    return AppliedErrors(drawn, encoders.measured_state_output_port, encoders.commanded_state_input_port, X_CC_error,
                         encoders)
