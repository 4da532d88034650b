"""The physical world of a scenario: the table, the floor, the drop zone and the objects.

Each ``add_*`` function adds its part to an unfinalized ``MultibodyPlant`` and returns what it added,
so the station builder (:mod:`drake_grasp.station`) and the planning scenes reuse them piecewise. These
are the *true* bodies: perception sees them through the camera, and only the outcome judge reads their
poses (:mod:`drake_grasp.execution.outcome`).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.geometry import AddCompliantHydroelasticProperties, Box, ProximityProperties
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex

from drake_grasp.objects.models import ObjectModel, get_model
from drake_grasp.scenario import ObjectPlacement, Scenario

#: Height above the table at which objects are released; they settle during ``settle_time``.
DROP_CLEARANCE = 0.001
TABLE_COLOUR = np.array([0.55, 0.4, 0.28, 1.0])
FLOOR_COLOUR = np.array([0.78, 0.78, 0.75, 1.0])


@dc.dataclass
class PlacedObject:
    """An object added to the plant: its model, its instance and its body (frame O)."""

    model: ObjectModel
    instance: ModelInstanceIndex
    body_name: str
    X_WO: RigidTransform  # where it was released

    @property
    def name(self) -> str:
        return self.model.name


def _support(table, dissipation: float, resolution: float) -> ProximityProperties:
    """Contact properties of a support surface (the table, the floor): point contact with friction, or
    compliant hydroelastic with ``table.hydroelastic``."""
    props = ProximityProperties()
    if table.hydroelastic:
        AddCompliantHydroelasticProperties(resolution_hint=resolution, hydroelastic_modulus=table.hydroelastic_modulus,
                                           properties=props)
        props.AddProperty("material", "hunt_crossley_dissipation", dissipation)
    props.AddProperty("material", "coulomb_friction", CoulombFriction(table.friction, table.friction))
    return props


def table_pose(scenario: Scenario) -> RigidTransform:
    """X_WT of the table top's centre (the box's centre is half a thickness below the top surface)."""
    table = scenario.table
    return RigidTransform([table.near_edge_x + table.depth / 2, 0.0, table.height - table.thickness / 2])


def add_table(plant: MultibodyPlant, scenario: Scenario) -> str:
    """Weld the table top to the world (contact: :attr:`~drake_grasp.scenario.TableConfig.hydroelastic`);
    returns the geometry name."""
    table = scenario.table
    shape = Box(table.depth, table.width, table.thickness)
    props = _support(table, table.hunt_crossley_dissipation, max(table.depth, table.width))
    X_WT = table_pose(scenario)
    world = plant.world_body()
    plant.RegisterCollisionGeometry(world, X_WT, shape, "table_collision", props)
    plant.RegisterVisualGeometry(world, X_WT, shape, "table_visual", TABLE_COLOUR)
    return "table"


def add_floor(plant: MultibodyPlant, scenario: Scenario, size: float = 4.0) -> str:
    """Weld a floor (top at z = 0) under everything, where the drop zone's objects land (contact as the table's)."""
    table = scenario.table
    shape = Box(size, size, 0.05)
    props = _support(table, 50.0, 0.5)
    X_WF = RigidTransform([0.0, 0.0, -0.025])
    world = plant.world_body()
    plant.RegisterCollisionGeometry(world, X_WF, shape, "floor_collision", props)
    plant.RegisterVisualGeometry(world, X_WF, shape, "floor_visual", FLOOR_COLOUR)
    return "floor"


def resolve_object(placement: ObjectPlacement) -> ObjectModel:
    """The ObjectModel of a placement: a database model, or the user's mesh prepared on the fly."""
    if placement.model:
        return get_model(placement.model)
    from drake_grasp.objects.user_mesh import prepare_user_mesh  # only needed for user meshes

    return prepare_user_mesh(placement.mesh)


def add_objects(plant: MultibodyPlant, scenario: Scenario, model_text=None) -> list[PlacedObject]:
    """Add every object of the scenario as a free body released just above the table.

    Parameters
    ----------
    model_text : optional callable ``(index, ObjectModel) -> str``: the SDFormat text to parse for object
        ``index`` instead of its file (e.g. with a trial's friction and mass, :mod:`drake_grasp.errors`).
    """
    parser = Parser(plant)
    parser.SetAutoRenaming(True)  # the same model may appear several times
    placed = []
    for k, placement in enumerate(scenario.objects):
        model = resolve_object(placement)
        if model_text is None:
            (instance,) = parser.AddModels(str(model.sdf_path))
        else:
            (instance,) = parser.AddModelsFromString(model_text(k, model), "sdf")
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
