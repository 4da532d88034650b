"""The simulated PR2: model files, adding it to a plant, frame and joint names, gripper geometry.

The models (``models/pr2/pr2_base.sdf`` and ``models/pr2/pr2_right_arm.sdf``) are written by
``models/pr2/generate_pr2_sdf.py`` from the PR2's published geometry. :func:`add_pr2` welds the base footprint
to the world (W = base footprint) and the torso at the scenario's torso height, couples the two
fingers and sets the gripper's force limit.

Conventions
-----------
* Arm configuration ``q_arm`` (7,): the joints of :data:`ARM_JOINTS`, in that order.
* Gripper ``opening`` (m): distance between the pads' inner faces; each finger joint is at
  ``opening / 2``.
* Grasp frame G (``grasp_frame``): 0.18 m ahead of ``r_wrist_roll_link``, +x approach, +y closing.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import re
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, Frame, ModelInstanceIndex

from drake_grasp import paths

ARM_JOINTS = (
    "r_shoulder_pan_joint",
    "r_shoulder_lift_joint",
    "r_upper_arm_roll_joint",
    "r_elbow_flex_joint",
    "r_forearm_roll_joint",
    "r_wrist_flex_joint",
    "r_wrist_roll_joint",
)
#: Joints without limits (the IK and the trajectory unwrap them).
CONTINUOUS_JOINTS = ("r_forearm_roll_joint", "r_wrist_roll_joint")
LEFT_FINGER_JOINT = "r_gripper_l_finger_joint"
RIGHT_FINGER_JOINT = "r_gripper_r_finger_joint"
GRASP_FRAME = "grasp_frame"
WRIST_ROLL_LINK = "r_wrist_roll_link"
TORSO_LINK = "torso_lift_link"
BASE_LINK = "base_footprint"
#: Bodies of the hand: allowed to touch the object at the grasp.
GRIPPER_BODIES = ("r_gripper_palm_link", "r_gripper_l_finger_link", "r_gripper_r_finger_link")
FINGER_BODIES = ("r_gripper_l_finger_link", "r_gripper_r_finger_link")

#: Torso frame in the base footprint with the torso down (PR2 geometry: the shoulder pan joint is at
#: (-0.05, -0.188, 0.7907 + torso)).
p_BT_TORSO_DOWN = np.array([-0.05, 0.0, 0.7907])
TORSO_RANGE = (0.0, 0.33)

#: Gripper facts (m).
TOOL_OFFSET = 0.18
MAX_OPENING = 0.09
DEFAULT_OPEN = 0.086
#: Default squeeze force of each pad on the object (N); the real gripper holds a can with ~15 N.
DEFAULT_GRIP_FORCE = 40.0

#: Gripper boxes in the grasp frame G (x range, y range, z range), from the PR2's published geometry (palm) and the
#: model (pads at the fingertip, centred on G). The finger boxes are given at ``opening = 0`` and
#: move outwards by ``opening / 2``; see :func:`gripper_boxes`.
PALM_BOX_G = ((0.04 - TOOL_OFFSET, 0.138 - TOOL_OFFSET), (-0.0755, 0.0755), (-0.026, 0.026))
FINGER_X_G = (0.138 - TOOL_OFFSET, 0.018)
FINGER_THICKNESS = 0.033
FINGER_HALF_Z = 0.0115

#: Arm pose out to the right, away from the table and out of the head camera's view, in the same
#: elbow-out posture the IK finds for tabletop grasps (so the transit is mostly a shoulder pan).
HOME_Q_ARM = np.array([-1.6, 0.2, -1.6, -1.7, 2.5, -1.3, -1.4])


def model_dir() -> Path:
    """Folder of the PR2 model files: ``models/pr2`` of the model database, of a source checkout
    (beside the package) or of an installed wheel (``drake_grasp/models/pr2``), the first that has them.
    """
    package = Path(paths.__file__).resolve().parent
    candidates = []
    try:
        candidates.append(paths.models_dir() / "pr2")
    except FileNotFoundError:  # the object database may not be generated yet
        pass
    candidates += [package.parent / "models" / "pr2", package / "models" / "pr2"]
    for path in candidates:
        if (path / "pr2_right_arm.sdf").is_file():
            return path
    raise FileNotFoundError("PR2 model not found; looked in " + ", ".join(str(p) for p in candidates))


def arm_sdf_path() -> Path:
    return model_dir() / "pr2_right_arm.sdf"


def base_sdf_path() -> Path:
    return model_dir() / "pr2_base.sdf"


def model_digest() -> str:
    """Short hash of the PR2 model files: results of physics runs (calibrations) are keyed by it, so a
    change of the robot's geometry or contact model never reuses executions made with the old one. XML
    comments are left out: they change no physics."""
    h = hashlib.sha256()
    for path in (base_sdf_path(), arm_sdf_path()):
        h.update(re.sub(rb"<!--.*?-->", b"", path.read_bytes(), flags=re.DOTALL))
    return h.hexdigest()[:12]


def torso_pose(torso_height: float) -> RigidTransform:
    """X_WT: the torso frame for a torso lift in [0, 0.33] m."""
    if not TORSO_RANGE[0] <= torso_height <= TORSO_RANGE[1]:
        raise ValueError(f"torso_height {torso_height} is outside the PR2 range {TORSO_RANGE}")
    return RigidTransform(p_BT_TORSO_DOWN + [0.0, 0.0, torso_height])


@dc.dataclass
class Pr2:
    """Handles to a PR2 added to a plant (valid after ``plant.Finalize()``)."""

    plant: MultibodyPlant
    instance: ModelInstanceIndex  # the arm model ("pr2")
    base_instance: ModelInstanceIndex
    torso_height: float

    @property
    def grasp_frame(self) -> Frame:
        return self.plant.GetFrameByName(GRASP_FRAME, self.instance)

    def joint(self, name: str):
        return self.plant.GetJointByName(name, self.instance)

    def arm_position_indices(self) -> np.ndarray:
        """(7,) indices of the arm joints in the plant's full position vector."""
        return np.array([self.joint(n).position_start() for n in ARM_JOINTS])

    def finger_position_indices(self) -> np.ndarray:
        """(2,) indices of the left and right finger joints in the full position vector."""
        return np.array([self.joint(n).position_start() for n in (LEFT_FINGER_JOINT, RIGHT_FINGER_JOINT)])

    def arm_velocity_indices(self) -> np.ndarray:
        return np.array([self.joint(n).velocity_start() for n in ARM_JOINTS])

    def robot_bodies(self) -> list[BodyIndex]:
        return list(self.plant.GetBodyIndices(self.instance)) + list(
            self.plant.GetBodyIndices(self.base_instance)
        )

    def gripper_bodies(self) -> list[BodyIndex]:
        return [self.plant.GetBodyByName(n, self.instance).index() for n in GRIPPER_BODIES]

    def set_configuration(self, context, q_arm, opening: float = DEFAULT_OPEN) -> None:
        """Write the arm configuration (7,) and the gripper opening into a plant context."""
        q = self.plant.GetPositions(context).copy()
        q[self.arm_position_indices()] = q_arm
        q[self.finger_position_indices()] = opening / 2
        self.plant.SetPositions(context, q)

    def arm_configuration(self, context) -> np.ndarray:
        """(7,) arm joint positions in a plant context."""
        return self.plant.GetPositions(context)[self.arm_position_indices()]

    def opening(self, context) -> float:
        """Distance between the pads (m), from the left finger (the right one is coupled)."""
        return 2.0 * float(self.plant.GetPositions(context)[self.finger_position_indices()[0]])

    def actuator_order(self) -> list[str]:
        """Joint names of the PR2's actuators in actuator-index order (the desired-state layout)."""
        return [
            self.plant.get_joint_actuator(i).joint().name()
            for i in self.plant.GetJointActuatorIndices(self.instance)
        ]


def add_pr2(
    plant: MultibodyPlant,
    torso_height: float = 0.25,
    *,
    grip_force: float = DEFAULT_GRIP_FORCE,
    couple_fingers: bool = True,
) -> Pr2:
    """Add the PR2 (base, torso, right arm and gripper) to an unfinalized plant.

    Parameters
    ----------
    plant : MultibodyPlant
        Not yet finalized. PD-controlled actuators need a discrete plant.
    torso_height : float
        Torso lift in [0, 0.33] m (the scenario's ``torso_height``).
    grip_force : float
        Squeeze force (N) of each pad on a held object. The single gripper motor drives the left
        finger and the coupler carries half its effort to the right one, so its effort limit is
        ``2 * grip_force``.
    couple_fingers : bool
        Add the coupler constraint (right finger = left finger). It needs the SAP discrete solver
        (``discrete_contact_approximation`` "sap", "similar" or "lagged"); planning plants that only
        do kinematics can skip it.

    Returns
    -------
    Pr2
    """
    if grip_force <= 0:
        raise ValueError(f"grip_force must be positive, got {grip_force}")
    parser = Parser(plant)
    (base,) = parser.AddModels(str(base_sdf_path()))
    (arm,) = parser.AddModels(str(arm_sdf_path()))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(BASE_LINK, base), RigidTransform())
    plant.WeldFrames(
        plant.GetFrameByName(BASE_LINK, base), plant.GetFrameByName(TORSO_LINK, arm), torso_pose(torso_height)
    )
    left = plant.GetJointByName(LEFT_FINGER_JOINT, arm)
    right = plant.GetJointByName(RIGHT_FINGER_JOINT, arm)
    if couple_fingers:
        plant.AddCouplerConstraint(joint0=right, joint1=left, gear_ratio=1.0, offset=0.0)
    plant.GetJointActuatorByName(LEFT_FINGER_JOINT, arm).set_effort_limit(2.0 * grip_force)
    for joint in (left, right):
        joint.set_default_translation(DEFAULT_OPEN / 2)
    for name, q in zip(ARM_JOINTS, HOME_Q_ARM):
        plant.GetJointByName(name, arm).set_default_angle(q)
    return Pr2(plant, arm, base, torso_height)


def gripper_boxes(opening: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Palm and finger boxes in the grasp frame G for a gripper opening.

    Parameters
    ----------
    opening : float
        Distance between the pads (m).

    Returns
    -------
    list of (name, lower (3,), upper (3,))
        Axis-aligned boxes in G: ``palm``, ``left_finger`` (+y), ``right_finger`` (-y).
    """
    h = opening / 2
    fx = FINGER_X_G
    z = (-FINGER_HALF_Z, FINGER_HALF_Z)
    palm = np.array(PALM_BOX_G).T
    return [
        ("palm", palm[0], palm[1]),
        ("left_finger", np.array([fx[0], h, z[0]]), np.array([fx[1], h + FINGER_THICKNESS, z[1]])),
        ("right_finger", np.array([fx[0], -h - FINGER_THICKNESS, z[0]]), np.array([fx[1], -h, z[1]])),
    ]
