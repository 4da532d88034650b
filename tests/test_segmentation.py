"""PointCloudSegmenter on synthetic tabletop clouds with known ground truth."""

import numpy as np
import pytest

from drake_grasp.perception.segmentation import SegmenterParams, principal_box, segment_cloud
from drake_grasp.perception.synthetic_clouds import ShapeSpec, tabletop_cloud

TABLE_Z = 0.72


def _yaw_of(X):
    return np.arctan2(X[1, 0], X[0, 0])


def _axis_angle_error(yaw_a, yaw_b):
    """Angle between two undirected in-plane axes, in [0, pi/2]."""
    d = (yaw_a - yaw_b) % np.pi
    return min(d, np.pi - d)


def _match(clusters, spec):
    return min(clusters, key=lambda c: np.hypot(c.X_WB[0, 3] - spec.x, c.X_WB[1, 3] - spec.y))


SHAPES = [
    ShapeSpec("box", 0.60, -0.12, (0.05, 0.08, 0.15), yaw=0.3),
    ShapeSpec("cylinder", 0.75, 0.15, (0.07, 0.07, 0.12)),
    ShapeSpec("box", 0.85, -0.20, (0.04, 0.12, 0.06), yaw=-1.0),
]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_plane_and_shapes_with_noise_and_outliers(seed):
    cloud = tabletop_cloud(SHAPES, noise=0.0015, outlier_fraction=0.01, seed=seed)
    result = segment_cloud(cloud)
    assert result.ok, result.reason
    assert abs(result.table.height - TABLE_Z) < 0.003
    assert result.table.normal[2] > np.cos(np.deg2rad(1.0))
    assert len(result.clusters) == len(SHAPES)
    for spec in SHAPES:
        cluster = _match(result.clusters, spec)
        # Footprint centre and size: within a few noise widths of the truth.
        assert np.hypot(cluster.X_WB[0, 3] - spec.x, cluster.X_WB[1, 3] - spec.y) < 0.01
        a, b, h = cluster.extents
        assert a >= b
        true_a, true_b = max(spec.size[:2]), min(spec.size[:2])
        assert abs(a - true_a) < 0.012 and abs(b - true_b) < 0.012
        assert abs(h - spec.size[2]) < 0.012
        assert abs(cluster.X_WB[2, 3] - TABLE_Z) < 0.003
        # No table points leak into the clusters.
        assert result.table.height_above(cluster.points).min() > 0.008


def test_box_axes_follow_the_box():
    spec = ShapeSpec("box", 0.7, 0.0, (0.04, 0.10, 0.10), yaw=0.5)
    cluster = segment_cloud(tabletop_cloud([spec], noise=0.001, seed=3)).clusters[0]
    # The long side (0.10) lies along the box's y axis, i.e. at yaw + 90 degrees.
    assert _axis_angle_error(_yaw_of(cluster.X_WB), spec.yaw + np.pi / 2) < np.deg2rad(3)
    R = cluster.X_WB[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_clusters_sorted_by_size_and_centroids_inside():
    result = segment_cloud(tabletop_cloud(SHAPES, seed=4))
    sizes = [c.n_points for c in result.clusters]
    assert sizes == sorted(sizes, reverse=True)
    for c in result.clusters:
        assert np.all(c.centroid >= c.points.min(axis=0)) and np.all(c.centroid <= c.points.max(axis=0))


def test_deterministic():
    cloud = tabletop_cloud(SHAPES, noise=0.002, outlier_fraction=0.02, seed=5)
    a, b = segment_cloud(cloud), segment_cloud(cloud.copy())
    assert len(a.clusters) == len(b.clusters)
    for ca, cb in zip(a.clusters, b.clusters):
        np.testing.assert_array_equal(ca.points, cb.points)
        np.testing.assert_array_equal(ca.X_WB, cb.X_WB)


def test_point_order_does_not_matter():
    cloud = tabletop_cloud(SHAPES, noise=0.0015, seed=6)
    shuffled = np.random.default_rng(0).permutation(cloud)
    a, b = segment_cloud(cloud), segment_cloud(shuffled)
    assert [c.n_points for c in a.clusters] == [c.n_points for c in b.clusters]
    for ca, cb in zip(a.clusters, b.clusters):
        np.testing.assert_allclose(ca.centroid, cb.centroid, atol=1e-9)


def test_touching_objects_merge_and_separated_objects_do_not():
    close = [ShapeSpec("box", 0.7, 0.0, (0.05, 0.05, 0.1)), ShapeSpec("box", 0.7, 0.065, (0.05, 0.05, 0.1))]
    far = [ShapeSpec("box", 0.7, 0.0, (0.05, 0.05, 0.1)), ShapeSpec("box", 0.7, 0.12, (0.05, 0.05, 0.1))]
    assert len(segment_cloud(tabletop_cloud(close, noise=0.001)).clusters) == 1  # 1.5 cm gap < 3 cm
    assert len(segment_cloud(tabletop_cloud(far, noise=0.001)).clusters) == 2  # 7 cm gap


def test_tilted_table_is_found():
    cloud = tabletop_cloud([ShapeSpec("cylinder", 0.7, 0.0, (0.07, 0.07, 0.12))], seed=7, noise=0.001)
    tilt = np.deg2rad(5.0)
    R = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
    pivot = np.array([0.7, 0.0, TABLE_Z])
    result = segment_cloud((cloud - pivot) @ R.T + pivot)
    assert result.ok, result.reason
    assert np.degrees(np.arccos(result.table.normal[2])) == pytest.approx(5.0, abs=0.3)
    assert result.clusters[0].extents[2] == pytest.approx(0.12, abs=0.01)


def test_principal_box_of_exact_rectangle():
    rng = np.random.default_rng(0)
    yaw = 0.4
    local = np.column_stack([rng.uniform(-0.05, 0.05, 2000), rng.uniform(-0.02, 0.02, 2000), rng.uniform(0, 0.1, 2000)])
    c, s = np.cos(yaw), np.sin(yaw)
    world = local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0.6, 0.1, 0.0]
    X, extents = principal_box(world, np.array([0, 0, 1.0]), 0.0)
    np.testing.assert_allclose(extents, [0.1, 0.04, 0.1], atol=2e-3)
    np.testing.assert_allclose(X[:3, 3], [0.6, 0.1, 0.0], atol=2e-3)
    assert _axis_angle_error(_yaw_of(X), yaw) < np.deg2rad(1)


# --- bad input: typed empty results with a reason, never a crash ------------------------------


def test_empty_cloud():
    result = segment_cloud(np.zeros((0, 3)))
    assert not result.ok and result.reason == "empty cloud" and result.table is None


def test_all_nan_cloud():
    result = segment_cloud(np.full((1000, 3), np.nan))
    assert not result.ok and "no finite points" in result.reason
    assert result.n_input_points == 1000 and result.n_valid_points == 0


def test_nans_mixed_in_are_ignored():
    cloud = tabletop_cloud(SHAPES[:1], seed=8)
    dirty = cloud.copy()
    dirty[::7] = np.nan
    dirty[3::11, 2] = np.inf
    result = segment_cloud(dirty)
    assert result.ok and len(result.clusters) == 1
    assert result.n_valid_points < result.n_input_points


def test_no_table():
    # Only an object floating in the workspace: no horizontal plane of table size.
    rng = np.random.default_rng(0)
    blob = rng.normal([0.7, 0.0, 0.9], 0.03, (5000, 3))
    result = segment_cloud(blob)
    assert not result.ok and result.reason == "no table plane found"


def test_wall_is_not_a_table():
    rng = np.random.default_rng(1)
    wall = np.column_stack([np.full(40000, 1.0), rng.uniform(-0.5, 0.5, 40000), rng.uniform(0.4, 1.4, 40000)])
    result = segment_cloud(wall)
    assert not result.ok and result.reason == "no table plane found"


def test_nothing_on_the_table():
    result = segment_cloud(tabletop_cloud([], seed=9))
    assert not result.ok and result.reason == "nothing above the table"
    assert result.table is not None and abs(result.table.height - TABLE_Z) < 0.003


def test_cluster_below_minimum_size():
    tiny = [ShapeSpec("box", 0.7, 0.0, (0.02, 0.02, 0.03))]
    result = segment_cloud(tabletop_cloud(tiny, noise=0.0005, seed=10))
    assert not result.ok
    assert "below the minimum size of 300 points" in result.reason
    relaxed = segment_cloud(tabletop_cloud(tiny, noise=0.0005, seed=10), SegmenterParams(min_cluster_points=20))
    assert relaxed.ok and len(relaxed.clusters) == 1


def test_cloud_outside_workspace():
    result = segment_cloud(tabletop_cloud(SHAPES, seed=11) + [5.0, 0.0, 0.0])
    assert not result.ok and result.reason == "no points inside the workspace"


def test_wrong_shape_raises():
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        segment_cloud(np.zeros((10, 2)))


def test_the_table_plane_does_not_depend_on_where_ransac_landed():
    """Open3D's RANSAC is multithreaded and its best hypothesis can vary between runs with the same seed;
    the refit to a fixed point makes the table the same from any nearby starting plane, bit for bit."""
    from drake_grasp.perception.segmentation import _converge_plane

    rng = np.random.default_rng(3)
    xy = rng.uniform([0.45, -0.5], [1.05, 0.5], (20000, 2))
    z = 0.72 + 0.0008 * xy[:, 0] + rng.normal(0, 0.002, len(xy))
    clutter = rng.uniform([0.6, -0.1, 0.72], [0.7, 0.0, 0.85], (2000, 3))
    points = np.vstack([np.column_stack([xy, z]), clutter])
    starts = [(np.array([0.0, 0.0, 1.0]), -0.72), (np.array([0.003, -0.002, 1.0]), -0.7215),
              (np.array([-0.002, 0.001, 1.0]), -0.7185)]
    fits = []
    for n, o in starts:
        n = n / np.linalg.norm(n)
        fits.append(_converge_plane(points, n, o, 0.01))
    for normal, offset in fits[1:]:
        np.testing.assert_array_equal(normal, fits[0][0])
        assert offset == fits[0][1]
    assert abs(fits[0][1] + 0.72) < 0.002


def test_the_table_points_do_not_depend_on_where_ransac_landed():
    """The table's coarse points (its hull and n_points) come from the final plane, not from the coarse fixed
    point RANSAC's hypothesis led to: RANSAC seeded differently gives the same table, bit for bit."""
    import dataclasses

    from drake_grasp.perception.segmentation import _find_table

    # With this noise the coarse fixed point differed between seeds (6 sizes of the table's point set over 8
    # seeds), while the final plane did not.
    cloud = tabletop_cloud(SHAPES, noise=0.006, outlier_fraction=0.02, seed=0)
    fits = [_find_table(cloud, dataclasses.replace(SegmenterParams(), seed=seed, plane_iterations=40))
            for seed in range(8)]
    for normal, offset, on_plane in fits[1:]:
        np.testing.assert_array_equal(normal, fits[0][0])
        assert offset == fits[0][1]
        np.testing.assert_array_equal(on_plane, fits[0][2])


def _clouds_for_the_library_checks():
    """Object-like candidate clouds: noisy shapes with outliers, touching and separated objects."""
    from drake_grasp.perception.segmentation import _voxels

    out = []
    for seed, shapes in ((0, SHAPES), (1, SHAPES),
                         (2, [ShapeSpec("box", 0.7, 0.0, (0.05, 0.05, 0.1)), ShapeSpec("box", 0.7, 0.065, (0.05, 0.05, 0.1)),
                              ShapeSpec("cylinder", 0.62, -0.2, (0.06, 0.06, 0.1))])):
        cloud = tabletop_cloud(shapes, noise=0.002, outlier_fraction=0.02, seed=seed)
        above = cloud[cloud[:, 2] > TABLE_Z + 0.012]
        out.append(_voxels(above, 0.003))
    return out


def test_radius_outlier_filter_keeps_what_open3d_keeps():
    """_radius_inliers (scipy k-d tree pairs) against Open3D's remove_radius_outlier, which it replaces."""
    import open3d as o3d

    from drake_grasp.perception.segmentation import _radius_inliers

    for pts in _clouds_for_the_library_checks():
        for radius, neighbors in ((0.01, 6), (0.006, 3)):
            _, kept = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).remove_radius_outlier(neighbors, radius)
            ours = _radius_inliers(pts, radius, neighbors)
            assert 0 < len(ours) < len(pts)  # the check means something: some points go, some stay
            np.testing.assert_array_equal(ours, np.sort(np.asarray(kept, dtype=int)))


def test_euclidean_clusters_partition_like_open3d_dbscan():
    """_euclidean_clusters (k-d tree pairs, connected components) gives Open3D's DBSCAN partition with
    min_points 1, which it replaces: the same groups of points, whatever the label numbers."""
    import open3d as o3d

    from drake_grasp.perception.segmentation import _euclidean_clusters

    for pts in _clouds_for_the_library_checks():
        for eps in (0.03, 0.008):
            ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).cluster_dbscan(eps=eps, min_points=1))
            ours = _euclidean_clusters(pts, eps)
            assert len(np.unique(ours)) == len(np.unique(ref)) > 1
            # Same partition: each reference group maps to one of ours and vice versa.
            pairs = np.unique(np.column_stack([ref, ours]), axis=0)
            assert len(pairs) == len(np.unique(ref)) == len(np.unique(ours))


def _full_graph_labels(points, tolerance):
    """The reference: components of the whole graph of point pairs within the tolerance (scipy)."""
    from scipy.spatial import cKDTree

    from drake_grasp.perception.segmentation import _components

    return _components(len(points), cKDTree(points).query_pairs(tolerance, output_type="ndarray"))


def _same_partition(a, b) -> bool:
    return len(np.unique(a)) == len(np.unique(b)) == len(np.unique(np.column_stack([a, b]), axis=0))


def test_euclidean_clusters_joins_pieces_found_at_half_the_tolerance():
    """The half-tolerance pieces are joined exactly where the whole graph joins them, checked against it and
    against Open3D's DBSCAN (min_points 1): two blobs 2.5 cm apart are one cluster at 3 cm and two at 2 cm; a
    chain of ten blobs is one cluster only through its links; a line of points 2 cm apart (40 pieces: the
    whole-graph path) is one cluster at 3 cm; labels are numbered by first point."""
    import open3d as o3d

    from drake_grasp.perception import segmentation as seg

    rng = np.random.default_rng(3)
    g = np.arange(0.0, 0.02, 0.003)
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    blobs = np.concatenate([cube, cube + [0.02 + 0.025, 0, 0], cube + [0.2, 0, 0]])
    chain = np.concatenate([cube[::4] + [i * (0.0195 + 0.025), 0.003 * (i % 3), 0] for i in range(10)])
    line = np.column_stack([np.arange(40) * 0.02, np.zeros(40), np.zeros(40)])
    cases = [(blobs, 0.03, 2), (blobs, 0.02, 3), (chain, 0.03, 1), (chain, 0.02, 10), (line, 0.03, 1),
             (line, 0.01, 40)]
    for pts, eps, n_clusters in cases:
        pts = pts[rng.permutation(len(pts))]
        ours = seg._euclidean_clusters(pts, eps)
        ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).cluster_dbscan(eps=eps, min_points=1))
        assert len(np.unique(ours)) == n_clusters
        assert _same_partition(ours, ref) and _same_partition(ours, _full_graph_labels(pts, eps))
        _, first = np.unique(ours, return_index=True)
        assert np.all(np.diff(first) > 0)  # label 0 holds the first point, label 1 the first point of the rest...
    # The chain's pieces at 1.5 cm are its ten blobs (the pairwise join); the line's are 40 (the whole graph).
    assert len(np.unique(seg._components(len(chain), _pairs_within(chain, 0.015)))) == 10
    assert len(np.unique(seg._components(40, _pairs_within(line, 0.015)))) > seg._MAX_JOINED_COMPONENTS


def test_euclidean_clusters_at_exactly_the_tolerance():
    """A pair whose squared distance is one rounding step above the tolerance's is not joined, on either path
    (the square root rounds it down to the tolerance itself); grid-like clouds full of near-ties partition
    like the whole graph; no points and one point are handled."""
    from drake_grasp.perception import segmentation as seg

    tie = np.array([[0.0, 0.0, 0.0], [0.0033911238465615828, 0.019710410423359567, 0.0]])
    assert np.array_equal(_full_graph_labels(tie, 0.02), [0, 1])
    np.testing.assert_array_equal(seg._euclidean_clusters(tie, 0.02), [0, 1])
    rng = np.random.default_rng(5)
    for _ in range(20):
        pts = rng.integers(0, 12, (150, 3)) * 0.01 + rng.integers(0, 2, (150, 3)) * 1e-17
        for eps in (0.01, 0.02, np.sqrt(2) * 0.01, 0.03):
            assert _same_partition(seg._euclidean_clusters(pts, eps), _full_graph_labels(pts, eps))
    assert seg._euclidean_clusters(np.zeros((0, 3)), 0.03).shape == (0,)
    np.testing.assert_array_equal(seg._euclidean_clusters(np.zeros((1, 3)), 0.03), [0])


def _pairs_within(points, r):
    from scipy.spatial import cKDTree

    return cKDTree(points).query_pairs(r, output_type="ndarray")
