"""A simple, model-based grasp for an object at a known pose (a baseline and a physics check).

Tall objects are grasped from the side at the height nearest mid-height where the horizontal section
fits the gripper; short ones from above at the top; objects wider than the opening in every
direction but with an open top (bowls, wide mugs) by pinching the rim nearest the robot. This uses
the true model and pose, so it is ground truth for testing the robot, not a planner.
"""

import dataclasses as dc

import numpy as np
import trimesh

from drake_grasp.object_models import ObjectModel

#: Widest section the simple grasp attempts (the opening is 0.09 m; keep room to close).
MAX_WIDTH = 0.082
#: Objects shorter than this are grasped from above.
SHORT_HEIGHT = 0.08
#: Distance from the grasp-frame origin back to the palm's front face (DESIGN.md section 6).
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


def simple_grasp(model: ObjectModel, X_WO: np.ndarray, azimuths_deg=(0, -20, 20, -40, 40)) -> SimpleGrasp:
    """A simple grasp of ``model`` at pose ``X_WO`` (4, 4) standing on the table (world frame).

    Side grasps approach horizontally at one of ``azimuths_deg`` about world +x (away from the
    robot), preferring the first that fits.
    """
    mesh = model.load_mesh()
    mesh.apply_transform(np.asarray(X_WO, float))
    z0 = float(X_WO[2, 3])
    height = float(model.dimensions[2])
    if height >= SHORT_HEIGHT:
        # Heights from mid-height outwards; for each, the first azimuth whose section fits.
        for frac in (0.5, 0.45, 0.55, 0.4, 0.6, 0.35, 0.65, 0.3, 0.25, 0.2):
            z = z0 + frac * height
            xy = _section(mesh, z)
            if xy is None:
                continue
            for az in np.deg2rad(azimuths_deg):
                a = np.array([np.cos(az), np.sin(az)])
                y = np.array([-a[1], a[0]])
                along, across = xy @ a, xy @ y
                width = float(np.ptp(across))
                if width > MAX_WIDTH:
                    continue
                depth_centre = (along.min() + along.max()) / 2
                depth = min(depth_centre, along.min() + PALM_SETBACK - PALM_CLEARANCE)
                centre = depth * a + (across.min() + across.max()) / 2 * y
                X = _frame([a[0], a[1], 0.0], [y[0], y[1], 0.0], [centre[0], centre[1], z])
                return SimpleGrasp(X, _opening(width), "side", width)
    top = z0 + height
    z = max(top - 0.02, z0 + 0.012)
    xy = _section(mesh, min(top - 0.004, z + 0.01))
    if xy is None:
        xy = np.asarray(mesh.vertices)[:, :2]
    # Overhead across the narrowest horizontal direction of the top.
    best = None
    for az in np.deg2rad(np.arange(0, 180, 10)):
        y = np.array([np.cos(az), np.sin(az)])
        width = float(np.ptp(xy @ y))
        if best is None or width < best[0]:
            best = (width, y)
    width, y = best
    if width <= MAX_WIDTH:
        centre = (xy.min(axis=0) + xy.max(axis=0)) / 2
        X = _frame([0.0, 0.0, -1.0], [y[0], y[1], 0.0], [centre[0], centre[1], z])
        return SimpleGrasp(X, _opening(width), "top", width)
    # Too wide: pinch the rim wall nearest the robot, closing radially.
    centre = X_WO[:2, 3]
    near = xy[np.argmin(xy[:, 0])]
    radial = near - centre
    radial /= np.linalg.norm(radial)
    if not model.meta().get("rim_pinchable"):
        # Nothing fits the opening: return the side grasp at mid-height, which must fail.
        a, y = np.array([1.0, 0.0]), np.array([0.0, 1.0])
        X = _frame([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [centre[0], centre[1], z0 + height / 2])
        return SimpleGrasp(X, 0.09, "side", float(np.ptp(xy @ y)))
    wall = float(model.meta().get("wall_thickness") or 0.005)
    p = near - radial * wall / 2
    X = _frame([0.0, 0.0, -1.0], [radial[0], radial[1], 0.0], [p[0], p[1], top - 0.015])
    return SimpleGrasp(X, 0.05, "rim", wall)
