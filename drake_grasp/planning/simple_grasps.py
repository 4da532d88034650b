"""A simple, model-based grasp for an object at a known pose (a baseline and a physics check).

Tall objects are grasped from the side at the height nearest mid-height where the horizontal section
fits the gripper; short ones from above at the top; objects wider than the opening in every
direction but with an open top (bowls, wide mugs) by pinching the rim nearest the robot. This uses
the true model and pose, so it is ground truth for testing the robot, not a planner.
"""

import dataclasses as dc

import numpy as np
import trimesh

from drake_grasp.objects.models import ObjectModel

#: Widest section the simple grasp attempts (the opening is 0.09 m; keep room to close).
MAX_WIDTH = 0.082
#: Objects shorter than this are grasped from above.
SHORT_HEIGHT = 0.08
#: Distance from the grasp-frame origin back to the palm's front face (the PR2's published geometry).
PALM_SETBACK = 0.042
#: Clearance kept between the palm and the object's near face.
PALM_CLEARANCE = 0.006


@dc.dataclass(frozen=True)
class SimpleGrasp:
    X_WG: np.ndarray  # (4, 4)
    width: float  # opening before closing (m)
    kind: str  # "side", "top" or "rim"
    section_width: float  # object width between the fingers (m)


def _frame(x_axis, y_axis, origin) -> np.ndarray:
    x = np.asarray(x_axis, float) / np.linalg.norm(x_axis)
    y = np.asarray(y_axis, float)
    y = y - (y @ x) * x
    y /= np.linalg.norm(y)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
    X[:3, 3] = origin
    return X


def _section(mesh: trimesh.Trimesh, z: float) -> np.ndarray | None:
    """(K, 2) xy vertices of the horizontal section at height z, or None."""
    path = mesh.section(plane_origin=[0.0, 0.0, z], plane_normal=[0.0, 0.0, 1.0])
    if path is None or len(path.vertices) < 3:
        return None
    return np.asarray(path.vertices)[:, :2]


def _opening(section_width: float) -> float:
    return float(min(0.09, section_width + 0.02))


def _side_candidates(mesh, z0, height, azimuths_deg, pitches_deg):
    for frac in (0.5, 0.6, 0.4, 0.7, 0.3, 0.75, 0.25, 0.2):
        z = z0 + frac * height
        xy = _section(mesh, z)
        if xy is None:
            continue
        for pitch in np.deg2rad(pitches_deg):
            for az in np.deg2rad(azimuths_deg):
                a = np.array([np.cos(az), np.sin(az)])
                y = np.array([-a[1], a[0]])
                along, across = xy @ a, xy @ y
                width = float(np.ptp(across))
                if width > MAX_WIDTH:
                    continue
                depth_centre = (along.min() + along.max()) / 2
                # A pitched approach meets the near face higher up; the palm setback applies along
                # the tilted axis, so keep the horizontal setback conservative.
                depth = min(depth_centre, along.min() + (PALM_SETBACK - PALM_CLEARANCE) * np.cos(pitch))
                centre = depth * a + (across.min() + across.max()) / 2 * y
                approach = [np.cos(pitch) * a[0], np.cos(pitch) * a[1], -np.sin(pitch)]
                X = _frame(approach, [y[0], y[1], 0.0], [centre[0], centre[1], z])
                yield SimpleGrasp(X, _opening(width), "side", width)


def simple_grasps(model: ObjectModel, X_WO: np.ndarray, azimuths_deg=(0, -20, 20, -40, 40),
                  pitches_deg=(0, 20, 35), max_candidates: int = 24) -> list[SimpleGrasp]:
    """Ranked simple grasps of ``model`` at pose ``X_WO`` (4, 4) standing on the table (world).

    Tall objects: side grasps from mid-height outwards, approaching horizontally or tilted down by
    ``pitches_deg`` at ``azimuths_deg`` about world +x (away from the robot); then the top. Short
    objects: the top first. Objects too wide everywhere: a rim pinch if the top is open, else one
    side grasp that cannot fit (so the robot's check reports why).
    """
    mesh = model.load_mesh()
    mesh.apply_transform(np.asarray(X_WO, float))
    z0 = float(X_WO[2, 3])
    height = float(model.dimensions[2])
    side = list(_side_candidates(mesh, z0, height, azimuths_deg, pitches_deg))
    top = _top_candidates(model, mesh, X_WO, z0, height)
    ranked = side + top if height >= SHORT_HEIGHT else top + side
    if ranked:
        return ranked[:max_candidates]
    centre = X_WO[:3, 3] + [0.0, 0.0, height / 2]
    X = _frame([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], centre)
    xy = _section(mesh, z0 + height / 2)
    width = float(np.ptp(xy[:, 1])) if xy is not None else float(model.dimensions[1])
    return [SimpleGrasp(X, 0.09, "side", width)]


def simple_grasp(model: ObjectModel, X_WO: np.ndarray, **kwargs) -> SimpleGrasp:
    """The first of :func:`simple_grasps`."""
    return simple_grasps(model, X_WO, **kwargs)[0]


def _top_candidates(model, mesh, X_WO, z0, height) -> list[SimpleGrasp]:
    top = z0 + height
    z = max(top - 0.02, z0 + 0.012)
    xy = _section(mesh, min(top - 0.004, z + 0.01))
    if xy is None:
        xy = np.asarray(mesh.vertices)[:, :2]
    out = []
    # Overhead across the narrow horizontal directions of the top, narrowest first.
    widths = []
    for az in np.deg2rad(np.arange(0, 180, 10)):
        y = np.array([np.cos(az), np.sin(az)])
        widths.append((float(np.ptp(xy @ y)), az, y))
    widths.sort(key=lambda t: t[0])
    centre = (xy.min(axis=0) + xy.max(axis=0)) / 2
    for width, _, y in widths[:3]:
        if width <= MAX_WIDTH:
            X = _frame([0.0, 0.0, -1.0], [y[0], y[1], 0.0], [centre[0], centre[1], z])
            out.append(SimpleGrasp(X, _opening(width), "top", width))
    meta = model.meta()
    if not meta.get("rim_pinchable"):
        return out
    # Pinch the rim wall, closing radially, at the rim points nearest the robot.
    wall = float(meta.get("wall_thickness") or 0.005)
    c = X_WO[:2, 3]
    radius = np.linalg.norm(xy - c, axis=1)
    for angle in np.deg2rad([180, 150, 210]):
        direction = np.array([np.cos(angle), np.sin(angle)])
        # The section point farthest out in this direction is on the outer rim.
        k = np.argmax((xy - c) @ direction)
        outer = xy[k]
        radial = (outer - c) / max(radius[k], 1e-9)
        p = outer - radial * wall / 2
        X = _frame([0.0, 0.0, -1.0], [radial[0], radial[1], 0.0], [p[0], p[1], top - 0.012])
        out.append(SimpleGrasp(X, 0.04, "rim", wall))
    return out
