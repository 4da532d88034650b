"""Tabletop segmentation: find the table plane and the clusters of points standing on it.

The pipeline follows the original ROS tabletop segmenter (the PR2's published geometry): crop to the
workspace, voxel-downsample (3 mm), fit the table plane with RANSAC, keep the points above the
table top, and split them into Euclidean clusters (3 cm tolerance, at least 300 points).

:func:`segment_cloud` is the pure algorithm; :class:`PointCloudSegmenter` is its Drake system.
Failure is never an exception for a bad cloud: the result carries no clusters and a ``reason``.
"""

import dataclasses as dc

import numpy as np
import open3d as o3d
import trimesh
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from drake_grasp.perception._cloud_kernels import converge_plane, crop_box


@dc.dataclass(frozen=True)
class SegmenterParams:
    """Parameters of :func:`segment_cloud` (defaults: the original implementation's)."""

    workspace_min: tuple[float, float, float] = (0.2, -0.7, 0.3)  # world frame crop box (m)
    workspace_max: tuple[float, float, float] = (1.3, 0.7, 1.6)
    voxel_size: float = 0.003
    plane_voxel_size: float = 0.01  # RANSAC runs on this coarser cloud, then is refined
    plane_distance: float = 0.01  # RANSAC inlier threshold
    plane_iterations: int = 500
    max_table_tilt_deg: float = 15.0  # a plane steeper than this is a wall, not the table
    plane_max_points: int = 40000  # the table is fitted on at most about this many points
    min_table_area: float = 0.04  # m^2; a table is larger than what stands on it
    max_plane_attempts: int = 3
    # Points closer to the plane than this belong to the table: about 4 sigma of the stereo noise
    # at 1 m, so the noisy table top does not leak into the clusters.
    above_table_margin: float = 0.012
    # Isolated noise points above the table (fewer than outlier_neighbors within outlier_radius)
    # are dropped before clustering, so they neither form clusters nor bridge two objects.
    outlier_radius: float = 0.01
    outlier_neighbors: int = 6
    cluster_tolerance: float = 0.03
    min_cluster_points: int = 300
    seed: int = 0


@dc.dataclass(frozen=True)
class TablePlane:
    """The table top: unit ``normal`` (pointing up) and ``offset`` so that n . p + offset = 0."""

    normal: np.ndarray  # (3,)
    offset: float
    hull_xy: np.ndarray  # (K, 2) convex hull of the table points in the world xy plane
    n_points: int  # plane inliers on the coarse grid the plane was fitted on

    def height_above(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m) of (N, 3) points above the plane."""
        return points @ self.normal + self.offset

    @property
    def height(self) -> float:
        """Height of the plane at the world origin's vertical (exact for a level table)."""
        return float(-self.offset / self.normal[2])


@dc.dataclass(frozen=True)
class Cluster:
    """Points of one object candidate, in the world frame.

    ``X_WB`` is the principal bounding box frame: origin at the centre of the box's footprint on
    the table plane, z along the table normal, x along the major axis of the points projected on
    the plane. ``extents`` is (a, b, h): the box size along x (a >= b), y, and its height above the
    table.
    """

    points: np.ndarray  # (N, 3)
    centroid: np.ndarray  # (3,)
    X_WB: np.ndarray  # (4, 4)
    extents: np.ndarray  # (3,)

    @property
    def n_points(self) -> int:
        return len(self.points)


@dc.dataclass(frozen=True)
class SegmentationResult:
    """The output of :func:`segment_cloud`. No clusters means nothing found; ``reason`` says why."""

    table: TablePlane | None
    clusters: list[Cluster]
    reason: str = ""
    n_input_points: int = 0
    n_valid_points: int = 0

    @property
    def ok(self) -> bool:
        return len(self.clusters) > 0


def nearest_cluster(segmentation: SegmentationResult, xy) -> int | None:
    """Index of the cluster whose box centre is nearest ``xy`` (2,) in the table plane, or None without clusters."""
    if not segmentation.clusters:
        return None
    d = [float(np.hypot(*(np.asarray(c.X_WB)[:2, 3] - np.asarray(xy, float)[:2]))) for c in segmentation.clusters]
    return int(np.argmin(d))


def principal_box(points: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Principal bounding box of points standing on a plane.

    The footprint is the minimum-area rectangle around the points projected on the plane (exact for
    a box seen from any side, unlike the principal axes of a partial view); its longer side is x.

    Parameters
    ----------
    points : (N, 3) points above the plane.
    normal, offset : the plane n . p + offset = 0 with n pointing up.

    Returns
    -------
    X_WB : (4, 4) box frame (origin on the plane below the box centre, z = normal).
    extents : (3,) box size (a, b, h) with a >= b.
    """
    z = normal / np.linalg.norm(normal)
    # An in-plane basis (u, v) fixed by the world x axis, so results do not depend on point order.
    u = np.array([1.0, 0.0, 0.0]) - z[0] * z
    u /= np.linalg.norm(u)
    v = np.cross(z, u)
    uv = points @ np.column_stack([u, v])
    T_RP, (a, b) = trimesh.bounds.oriented_bounds_2D(uv)  # T_RP maps plane coords to the rectangle's
    R_PR = T_RP[:2, :2].T
    centre = -R_PR @ T_RP[:2, 2]
    major, minor = (R_PR[:, 0], R_PR[:, 1]) if a >= b else (R_PR[:, 1], -R_PR[:, 0])
    if major[0] < 0 or (major[0] == 0 and major[1] < 0):  # fix the sign: x points away from the robot
        major, minor = -major, -minor
    x_axis = major[0] * u + major[1] * v
    y_axis = np.cross(z, x_axis)
    centre_3d = centre[0] * u + centre[1] * v
    origin = centre_3d - (centre_3d @ z + offset) * z  # project onto the plane
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x_axis, y_axis, z])
    X[:3, 3] = origin
    heights = points @ z + offset
    extents = np.array([max(a, b), min(a, b), max(float(heights.max()), 0.0)])
    return X, extents


def _crop(points: np.ndarray, params: SegmenterParams) -> np.ndarray:
    """The points inside the workspace box (bounds included), in their order; non-finite rows are outside
    (one compiled pass: :func:`._cloud_kernels.crop_box`)."""
    return crop_box(np.ascontiguousarray(points, dtype=float), np.asarray(params.workspace_min, float),
                    np.asarray(params.workspace_max, float))


def _finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) bool: rows whose three coordinates are finite."""
    # Column by column, as in _crop.
    ok = np.isfinite(points[:, 0])
    ok &= np.isfinite(points[:, 1])
    ok &= np.isfinite(points[:, 2])
    return ok


def _radius_inliers(points: np.ndarray, radius: float, neighbors: int) -> np.ndarray:
    """(K,) sorted indices of the (N, 3) points with more than ``neighbors`` points (themselves
    included) within ``radius``: Open3D's ``remove_radius_outlier(neighbors, radius)``, from scipy's
    k-d tree pairs."""
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    counts = 1 + np.bincount(pairs.ravel(), minlength=len(points))
    return np.flatnonzero(counts > neighbors)


#: :func:`_euclidean_clusters` joins the components found at half the tolerance pairwise while there are at
#: most this many of them (a scene's objects and a few fragments); beyond, it builds the whole graph too.
_MAX_JOINED_COMPONENTS = 24


def _euclidean_clusters(points: np.ndarray, tolerance: float) -> np.ndarray:
    """(N,) component label of each of the (N, 3) points in the graph joining points within
    ``tolerance``: Euclidean clustering, i.e. DBSCAN with min_points 1 (Open3D's
    ``cluster_dbscan(tolerance, 1)`` gives the same partition). Labels are numbered in order of each
    component's first point.

    On the 3 mm voxel grid a point of an object's surface has ~500 neighbours within 3 cm, and building that
    whole graph cost 40-190 ms per scene. The components at half the tolerance (about a quarter of the pairs
    on these clouds) are pieces of the true ones, and every edge of the full graph either lies inside a piece
    or links two pieces; so the true components are those of the graph of pieces linked by at least one
    point pair within ``tolerance``. Each pair of pieces is decided by a nearest-neighbour query of the
    smaller one's points against the larger one's k-d tree (pieces whose bounding boxes are farther apart
    are skipped), confirmed by the same inclusive distance test as ``query_pairs``
    (``query_ball_point``). With more than :data:`_MAX_JOINED_COMPONENTS` pieces (noise, heavy clutter) the
    whole graph is built after all, at the old cost plus the half-tolerance graph's.
    """
    n = len(points)
    tree = cKDTree(points)
    labels = _components(n, tree.query_pairs(0.5 * tolerance, output_type="ndarray"))
    k = int(labels.max()) + 1 if n else 0
    if 1 < k <= _MAX_JOINED_COMPONENTS:
        members = [np.flatnonzero(labels == c) for c in range(k)]
        lo = np.array([points[m].min(axis=0) for m in members])
        hi = np.array([points[m].max(axis=0) for m in members])
        trees: dict[int, cKDTree] = {}
        reach = tolerance * (1 + 1e-6)  # the prefilter's slack: the confirmation below is exact
        joins = []
        for a in range(k):
            for b in range(a + 1, k):
                if np.any(lo[b] - hi[a] > reach) or np.any(lo[a] - hi[b] > reach):
                    continue  # farther apart than the tolerance along an axis
                small, big = (a, b) if len(members[a]) <= len(members[b]) else (b, a)
                if big not in trees:
                    trees[big] = cKDTree(points[members[big]])
                q = points[members[small]]
                d, _ = trees[big].query(q, k=1, distance_upper_bound=reach)
                near = np.isfinite(d)
                if near.any() and trees[big].query_ball_point(q[near], tolerance, return_length=True).any():
                    joins.append((a, b))
        labels = _components(k, np.array(joins, np.intp).reshape(-1, 2))[labels]
    elif k > _MAX_JOINED_COMPONENTS:
        labels = _components(n, tree.query_pairs(tolerance, output_type="ndarray"))
    # A guard: scipy numbers components by their first node, which makes both paths number them by first
    # point, but does not document it.
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    return np.argsort(np.argsort(first))[inverse]


def _components(n: int, pairs: np.ndarray) -> np.ndarray:
    """(n,) connected-component labels of the graph on n nodes with edges ``pairs`` (P, 2)."""
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    # Weak components of the one-way edges are the undirected components, without symmetrising.
    return connected_components(graph, directed=True, connection="weak")[1]


def _voxels(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-downsampled points in lexicographic order.

    Open3D's output order follows a hash map; sorting makes every later step independent of it.
    """
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    down = np.asarray(pcd.voxel_down_sample(voxel_size).points)
    return down[np.lexsort(down.T[::-1])]


def _refit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through points: (unit normal pointing up, offset)."""
    centre = points.mean(axis=0)
    # The smallest principal direction, from the 3 x 3 scatter matrix (the SVD of the (N, 3) centred
    # points gives the same direction, to rounding, at ~15 times the cost).
    d = points - centre
    normal = np.linalg.eigh(d.T @ d)[1][:, 0]
    if normal[2] < 0:
        normal = -normal
    return normal, float(-normal @ centre)


def _converge_plane(points: np.ndarray, normal: np.ndarray, offset: float, band: float,
                    max_iterations: int = 20) -> tuple[np.ndarray, float]:
    """Refit the plane by least squares to the points within ``band`` of it until that set stops changing
    (a compiled pass per refit: :mod:`._cloud_kernels`)."""
    normal, offset = converge_plane(np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(normal, float),
                                    float(offset), float(band), int(max_iterations))
    return normal, float(offset)


def _hull_area(points: np.ndarray) -> float:
    """Area (m^2) of the convex hull of the (N, 3) points' xy projection; 0 where it is degenerate."""
    try:
        return float(ConvexHull(points[:, :2]).volume) if len(points) >= 3 else 0.0  # a 2D hull's "volume"
    except QhullError:
        return 0.0


def _find_table(points: np.ndarray, params: SegmenterParams):
    """Largest near-horizontal plane of table size: (normal, offset, inliers (K, 3)) or None.

    RANSAC runs on a coarse voxel grid (the plane needs no detail, and the table is most of the
    cloud); the plane is then refitted by least squares to the points near it, twice with a
    shrinking band so that object bases and noise tails do not tilt or lift it.
    """
    o3d.utility.random.seed(params.seed)
    coarse = _voxels(points, params.plane_voxel_size)
    cos_tilt = np.cos(np.deg2rad(params.max_table_tilt_deg))
    for _ in range(params.max_plane_attempts):
        if len(coarse) < 3:
            break
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(coarse))
        model, inliers = pcd.segment_plane(
            distance_threshold=params.plane_distance,
            ransac_n=3,
            num_iterations=params.plane_iterations,
        )
        inliers = np.asarray(inliers, dtype=int)
        if len(inliers) < 3:
            break
        normal = np.asarray(model[:3], float)
        normal /= np.linalg.norm(normal)
        if abs(normal[2]) >= cos_tilt:
            # Open3D's RANSAC is multithreaded: with the same seed its best hypothesis can still differ
            # from run to run. Refitting to a fixed point of "the points near the plane" makes the result
            # depend on that set of points only, so every run that lands near the same plane returns
            # exactly the same one.
            normal, offset = _converge_plane(coarse, *_refit_plane(coarse[inliers]), params.plane_distance)
            on_plane = coarse[np.abs(coarse @ normal + offset) < params.plane_distance]
            if _hull_area(on_plane) >= params.min_table_area:
                for band in (params.plane_distance, params.plane_distance / 2):
                    normal, offset = _converge_plane(points, normal, offset, band)
                # The table's points on the coarse grid, near the final plane: the coarse fit above is a fixed
                # point that can depend (by a point or so) on where RANSAC landed; the final plane does not.
                final = coarse[np.abs(coarse @ normal + offset) < params.plane_distance]
                return normal, offset, final if _hull_area(final) > 0 else on_plane
        coarse = np.delete(coarse, inliers, axis=0)  # a wall or an object's side: look again
    return None


def segment_cloud(points: np.ndarray, params: SegmenterParams = SegmenterParams()) -> SegmentationResult:
    """Segment a tabletop cloud into the table plane and object clusters.

    Parameters
    ----------
    points : (N, 3) points in the world frame (z up); rows with NaN or inf are ignored.
    params : segmentation parameters.

    Returns
    -------
    SegmentationResult with clusters sorted by size (largest first). It has no clusters, and a
    ``reason``, for an empty or all-invalid cloud, a cloud with no table, or when every cluster is
    below ``params.min_cluster_points``.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    n_input = len(points)
    finite = _finite_rows(points)
    n_valid = int(np.count_nonzero(finite))  # (the crop leaves the others out)
    counts = dict(n_input_points=n_input, n_valid_points=n_valid)
    if n_input == 0:
        return SegmentationResult(None, [], "empty cloud", **counts)
    if n_valid == 0:
        return SegmentationResult(None, [], "no finite points in the cloud", **counts)
    points = _crop(points, params)
    if len(points) == 0:
        return SegmentationResult(None, [], "no points inside the workspace", **counts)
    # The table is found on a decimated copy: a plane needs no detail, and converting the whole
    # cloud to Open3D would cost more than everything else together.
    step = max(1, len(points) // params.plane_max_points)
    found = _find_table(points[::step], params)
    if found is None:
        return SegmentationResult(None, [], "no table plane found", **counts)
    normal, offset, on_plane = found
    hull = ConvexHull(on_plane[:, :2])
    table = TablePlane(normal, offset, on_plane[hull.vertices, :2], len(on_plane))

    above = points[points @ normal + offset > params.above_table_margin]
    # Standing on the table: inside every edge of its hull (Qhull's facets a.x + b.y + c <= 0).
    above = above[np.all(above[:, :2] @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1)]
    candidates = _voxels(above, params.voxel_size) if len(above) else above
    if len(candidates) > 0 and params.outlier_neighbors > 0:
        candidates = candidates[_radius_inliers(candidates, params.outlier_radius, params.outlier_neighbors)]
    if len(candidates) == 0:
        return SegmentationResult(table, [], "nothing above the table", **counts)

    # Euclidean clustering = DBSCAN with min_points 1 (connected components at the tolerance).
    labels = _euclidean_clusters(candidates, params.cluster_tolerance)
    clusters = []
    sizes = np.bincount(labels[labels >= 0]) if np.any(labels >= 0) else np.zeros(0, int)
    for label in np.flatnonzero(sizes >= params.min_cluster_points):
        pts = candidates[labels == label]
        X_WB, extents = principal_box(pts, normal, offset)
        clusters.append(Cluster(pts, pts.mean(axis=0), X_WB, extents))
    if not clusters:
        largest = int(sizes.max()) if len(sizes) else 0
        return SegmentationResult(
            table, [],
            f"every cluster is below the minimum size of {params.min_cluster_points} points "
            f"(largest has {largest})",
            **counts,
        )
    clusters.sort(key=lambda c: (-c.n_points, *np.round(c.centroid, 6)))
    return SegmentationResult(table, clusters, "", **counts)


def point_cloud_to_numpy(cloud: PointCloud) -> np.ndarray:
    """(N, 3) points of a Drake PointCloud, invalid (non-finite) pixels included."""
    return np.asarray(cloud.xyzs()).T.copy()


class PointCloudSegmenter(LeafSystem):
    """Segments the table and the objects on it from a world-frame point cloud.

    .. pydrake_system::

        name: PointCloudSegmenter
        input_ports:
        - point_cloud
        output_ports:
        - segmentation

    ``segmentation`` is a :class:`SegmentationResult` (abstract value).
    """

    def __init__(self, params: SegmenterParams = SegmenterParams()):
        super().__init__()
        self._params = params
        self.point_cloud_input_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(PointCloud())
        )
        self.segmentation_output_port = self.DeclareAbstractOutputPort(
            "segmentation",
            lambda: AbstractValue.Make(SegmentationResult(None, [], "not evaluated")),
            self._calc_segmentation,
        )

    @property
    def params(self) -> SegmenterParams:
        return self._params

    def _calc_segmentation(self, context, output):
        cloud = self.point_cloud_input_port.Eval(context)
        output.set_value(segment_cloud(point_cloud_to_numpy(cloud), self._params))
