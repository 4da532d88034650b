"""Drawing clouds, clusters and tables: Meshcat for interactive views, matplotlib for files."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Rgba
from pydrake.math import RigidTransform
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import LeafSystem

from drake_grasp.execution.executive import ExecutiveStatus
from drake_grasp.perception.segmentation import SegmentationResult

#: Distinct colours for clusters (tab10 without grey), RGB in [0, 1].
CLUSTER_COLOURS = np.array(
    [
        [0.12, 0.47, 0.71], [1.00, 0.50, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
        [0.58, 0.40, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.74, 0.74, 0.13],
        [0.09, 0.75, 0.81],
    ]
)


#: Where the viewer's camera starts, relative to the point it looks at (world frame, m): in front of
#: the table and to the robot's right, above it, so that the arm, the table top and the target object
#: are all in view (Meshcat's own default looks at the world origin from metres away).
VIEW_OFFSET = np.array([0.75, -0.75, 0.6])

#: Height above the table top that the view aims at (m): about the middle of a household object.
VIEW_AIM_HEIGHT = 0.06


def aim_view(meshcat: Meshcat, p_WT, offset=VIEW_OFFSET) -> None:
    """Point Meshcat's camera at ``p_WT`` (3,) from ``p_WT + offset``; saved pages open with this view."""
    p_WT = np.asarray(p_WT, float).reshape(3)
    if not np.all(np.isfinite(p_WT)):
        raise ValueError(f"the view target must be finite, got {p_WT}")
    meshcat.SetCameraPose(p_WT + np.asarray(offset, float), p_WT)


def view_target(result: SegmentationResult, points: np.ndarray | None = None) -> np.ndarray | None:
    """Where to aim the view for a segmented cloud: the first cluster's box centre, else the cloud's
    median point, else None (nothing to look at)."""
    if result.clusters:
        c = result.clusters[0]
        return np.asarray(c.X_WB)[:3, 3] + [0.0, 0.0, c.extents[2] / 2]
    if points is not None and len(points):
        return np.median(np.asarray(points, float), axis=0)
    return None


def cluster_colour(index: int) -> np.ndarray:
    return CLUSTER_COLOURS[index % len(CLUSTER_COLOURS)]


def draw_points(meshcat: Meshcat, path: str, points: np.ndarray, rgb, point_size: float = 0.003) -> None:
    """Show (N, 3) points in one colour (``rgb`` (3,)) or per point (``rgb`` (N, 3)), in [0, 1]."""
    points = np.asarray(points, float)
    cloud = PointCloud(len(points), Fields(BaseField.kXYZs | BaseField.kRGBs))
    cloud.mutable_xyzs()[:] = points.T
    colours = np.broadcast_to(np.asarray(rgb, float), points.shape)
    cloud.mutable_rgbs()[:] = np.clip(colours * 255, 0, 255).astype(np.uint8).T
    meshcat.SetObject(path, cloud, point_size)


def draw_segmentation(meshcat: Meshcat, points: np.ndarray, result: SegmentationResult, prefix: str = "perception") -> None:
    """Show the full cloud in grey and each cluster in a distinct colour with its bounding box."""
    from pydrake.geometry import Box

    meshcat.Delete(prefix)
    if len(points):
        draw_points(meshcat, f"{prefix}/cloud", points, [0.6, 0.6, 0.6], point_size=0.002)
    for i, cluster in enumerate(result.clusters):
        colour = cluster_colour(i)
        draw_points(meshcat, f"{prefix}/clusters/{i}/points", cluster.points, colour, point_size=0.004)
        a, b, h = cluster.extents
        X_WB = RigidTransform(cluster.X_WB) @ RigidTransform([0.0, 0.0, h / 2])
        meshcat.SetObject(f"{prefix}/clusters/{i}/box", Box(a, b, h), Rgba(*colour, 0.25))
        meshcat.SetTransform(f"{prefix}/clusters/{i}/box", X_WB)


def plot_segmentation(points: np.ndarray, result: SegmentationResult, path, title: str = "") -> None:
    """Write a PNG: top view and side view of the cloud with the clusters and their boxes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, side) = plt.subplots(1, 2, figsize=(11, 5))
    step = max(1, len(points) // 30000)  # keep the figure light
    for ax, (i, j), label in ((top, (0, 1), "y"), (side, (0, 2), "z")):
        ax.scatter(points[::step, i], points[::step, j], s=0.3, c="0.7", rasterized=True)
        for k, cluster in enumerate(result.clusters):
            ax.scatter(cluster.points[:, i], cluster.points[:, j], s=1.0, color=cluster_colour(k),
                       label=f"cluster {k}: {cluster.n_points} pts", rasterized=True)
        ax.set_xlabel("x (m)")
        ax.set_ylabel(f"{label} (m)")
        ax.set_aspect("equal")
    for k, cluster in enumerate(result.clusters):
        a, b, _ = cluster.extents
        corners = np.array([[a, b], [-a, b], [-a, -b], [a, -b], [a, b]]) / 2
        R, p = cluster.X_WB[:2, :2], cluster.X_WB[:2, 3]
        ring = corners @ R.T + p
        top.plot(ring[:, 0], ring[:, 1], color=cluster_colour(k), lw=1.5)
    if result.clusters:
        centre = np.mean([c.centroid for c in result.clusters], axis=0)
        top.set_xlim(centre[0] - 0.3, centre[0] + 0.3)
        top.set_ylim(centre[1] - 0.3, centre[1] + 0.3)
        side.set_xlim(centre[0] - 0.3, centre[0] + 0.3)
        side.set_ylim(centre[2] - 0.25, centre[2] + 0.25)
        top.legend(loc="upper right", fontsize=8, markerscale=6)
    top.set_title("top view")
    side.set_title("side view")
    fig.suptitle(title or (result.reason or "segmentation"))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class LookDrawer(LeafSystem):
    """Draws in Meshcat what the robot perceived and planned at each look of the executive.

    .. pydrake_system::

        name: LookDrawer
        input_ports:
        - status

    ``status``: the :class:`~drake_grasp.execution.executive.GraspExecutive`'s. Each new look is drawn under
    ``looks/<k>``: the segmented clusters (one colour each), the trusted detected models as translucent
    ghosts at their fitted poses, and the best ranked grasps coloured by confidence (viridis: yellow is
    high) with the chosen one drawn thick. In a recording only the latest look is visible at each time.
    """

    def __init__(self, meshcat: Meshcat, max_grasps: int = 30, period: float = 0.05):
        super().__init__()
        self._meshcat, self._max_grasps = meshcat, int(max_grasps)
        self._drawn = [0]  # looks drawn so far (publish events cannot change state)
        self.status_input_port = self.DeclareAbstractInputPort("status", AbstractValue.Make(ExecutiveStatus()))
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        meshcat.Delete("looks")

    def _publish(self, context):
        status = self.status_input_port.Eval(context)
        looks = [(a.choice, a.choice.result.index) for a in getattr(status, "attempts", ())]
        if getattr(status, "final_choice", None) is not None:
            looks.append((status.final_choice, -1))
        t = context.get_time()
        for k in range(self._drawn[0], len(looks)):
            choice, chosen = looks[k]
            if k > 0:
                self._meshcat.SetProperty(f"looks/{k - 1}", "visible", False, t)
            draw_look(self._meshcat, f"looks/{k}", choice, chosen, self._max_grasps)
            self._meshcat.SetProperty(f"looks/{k}", "visible", True, t)
        self._drawn[0] = len(looks)


def draw_look(meshcat: Meshcat, prefix: str, choice, chosen: int = -1, max_grasps: int = 30) -> None:
    """Draw one look: clusters, trusted detections as ghosts, ranked grasps, the chosen grasp."""
    from pydrake.geometry import Mesh

    from drake_grasp.grasp_drawing import draw_grasps
    from drake_grasp.objects.models import get_model

    meshcat.Delete(prefix)
    world = choice.world
    for i, obj in enumerate(world.objects if world is not None else ()):
        draw_points(meshcat, f"{prefix}/clusters/{i}", obj.points, cluster_colour(i), point_size=0.004)
        if obj.detection is not None:
            path = f"{prefix}/detections/{i}_{obj.detection.model}"
            meshcat.SetObject(path, Mesh(str(get_model(obj.detection.model).mesh_path)), Rgba(0.1, 0.75, 0.25, 0.3))
            meshcat.SetTransform(path, RigidTransform(np.asarray(obj.detection.X_WO)))
    grasps = choice.grasps
    if grasps is not None and len(grasps):
        draw_grasps(meshcat, grasps, prefix=f"{prefix}/grasps", max_grasps=max_grasps)
        if chosen >= 0:
            draw_grasps(meshcat, grasps[[chosen]], prefix=f"{prefix}/chosen", max_grasps=1, thickness=0.008)
