"""Shared helpers for the robot tests: simple object models and grasp poses (no tests here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from pydrake.math import RollPitchYaw

CAN_RADIUS, CAN_HEIGHT, CAN_MASS = 0.033, 0.12, 0.35
BOX_SIZE, BOX_MASS = (0.12, 0.12, 0.10), 0.5
#: Where the tests put objects (object frame origin, on the default table).
X_OBJ, Y_OBJ, TABLE_Z = 0.65, 0.0, 0.72


def write_object_sdf(directory: Path, name: str, mesh: trimesh.Trimesh, mass: float) -> Path:
    """A one-link object like the database's: OBJ mesh visual and rigid-hydroelastic collision."""
    directory.mkdir(parents=True, exist_ok=True)
    mesh.export(directory / f"{name}.obj", include_normals=True)  # VTK rendering needs normals
    inertia = mesh.moment_inertia * (mass / mesh.volume)
    c = mesh.center_mass
    sdf = directory / f"{name}.sdf"
    sdf.write_text(f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu"><model name="{name}"><link name="body">
<inertial><pose>{c[0]} {c[1]} {c[2]} 0 0 0</pose><mass>{mass}</mass><inertia>
<ixx>{inertia[0, 0]}</ixx><ixy>0</ixy><ixz>0</ixz><iyy>{inertia[1, 1]}</iyy><iyz>0</iyz><izz>{inertia[2, 2]}</izz>
</inertia></inertial>
<visual name="visual"><geometry><mesh><uri>{name}.obj</uri></mesh></geometry>
<material><diffuse>0.2 0.4 0.8 1</diffuse></material></visual>
<collision name="collision"><geometry><mesh><uri>{name}.obj</uri></mesh></geometry>
<drake:proximity_properties><drake:rigid_hydroelastic/><drake:mu_dynamic>0.6</drake:mu_dynamic>
<drake:mu_static>0.6</drake:mu_static></drake:proximity_properties></collision>
</link></model></sdf>
""")
    return sdf


def can_sdf(directory: Path) -> Path:
    """A soup can: radius 3.3 cm, height 12 cm, 0.35 kg, frame at the centre of its bottom."""
    mesh = trimesh.creation.cylinder(radius=CAN_RADIUS, height=CAN_HEIGHT, sections=48)
    mesh.apply_translation([0, 0, CAN_HEIGHT / 2])
    return write_object_sdf(directory, "test_can", mesh, CAN_MASS)


def box_sdf(directory: Path) -> Path:
    """A 12 x 12 x 10 cm box, wider than the gripper's 9 cm opening every way across."""
    mesh = trimesh.creation.box(extents=BOX_SIZE)
    mesh.apply_translation([0, 0, BOX_SIZE[2] / 2])
    return write_object_sdf(directory, "test_box", mesh, BOX_MASS)


def side_grasp(p_WG, yaw: float = 0.0) -> np.ndarray:
    """X_WG (4, 4) approaching horizontally along yaw, fingers closing horizontally."""
    X = np.eye(4)
    X[:3, :3] = RollPitchYaw(0.0, 0.0, yaw).ToRotationMatrix().matrix()
    X[:3, 3] = p_WG
    return X


def top_grasp(p_WG, yaw: float = 0.0) -> np.ndarray:
    """X_WG (4, 4) approaching straight down (x_G = -z_W), fingers closing along yaw + 90 deg."""
    X = np.eye(4)
    X[:3, :3] = RollPitchYaw(0.0, np.pi / 2, yaw).ToRotationMatrix().matrix()
    X[:3, 3] = p_WG
    return X


def can_middle_side_grasp(dx: float = 0.0) -> np.ndarray:
    """Side grasp from the front at the middle of the can; ``dx`` moves it back towards the robot."""
    return side_grasp([X_OBJ - dx, Y_OBJ, TABLE_Z + CAN_HEIGHT / 2])
