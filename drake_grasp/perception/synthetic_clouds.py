"""Synthetic tabletop point clouds with known ground truth, for tests and benchmarks.

A cloud is a table-top plane sampled on a grid plus the upper surfaces of simple shapes standing on
it (boxes and cylinders), with Gaussian noise and uniform outliers. Everything is seeded.
"""

import dataclasses as dc

import numpy as np
import trimesh


@dc.dataclass(frozen=True)
class ShapeSpec:
    """A box (``size`` = (dx, dy, dz)) or a cylinder (``size`` = (diameter, diameter, height))."""

    kind: str  # "box" or "cylinder"
    x: float
    y: float
    size: tuple[float, float, float]
    yaw: float = 0.0


def shape_mesh(spec: ShapeSpec, table_height: float) -> trimesh.Trimesh:
    """The shape as a mesh standing on the table (bottom face at ``table_height``)."""
    dx, dy, dz = spec.size
    if spec.kind == "box":
        mesh = trimesh.creation.box(extents=(dx, dy, dz))
    elif spec.kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=dx / 2, height=dz, sections=64)
    else:
        raise ValueError(f"unknown shape kind {spec.kind!r}; expected 'box' or 'cylinder'")
    transform = trimesh.transformations.rotation_matrix(spec.yaw, [0, 0, 1])
    transform[:3, 3] = (spec.x, spec.y, table_height + dz / 2)
    mesh.apply_transform(transform)
    return mesh


def _in_footprint(spec: ShapeSpec, points: np.ndarray) -> np.ndarray:
    c, s = np.cos(spec.yaw), np.sin(spec.yaw)
    dx, dy = points[:, 0] - spec.x, points[:, 1] - spec.y
    u, v = c * dx + s * dy, -s * dx + c * dy  # in the shape's frame
    if spec.kind == "box":
        return (np.abs(u) <= spec.size[0] / 2) & (np.abs(v) <= spec.size[1] / 2)
    return u**2 + v**2 <= (spec.size[0] / 2) ** 2


def tabletop_cloud(
    shapes: list[ShapeSpec],
    *,
    table_height: float = 0.72,
    table_x: tuple[float, float] = (0.45, 1.05),
    table_y: tuple[float, float] = (-0.4, 0.4),
    spacing: float = 0.003,
    noise: float = 0.002,
    outlier_fraction: float = 0.0,
    view_from: tuple[float, float, float] | None = (0.07, 0.0, 1.54),
    seed: int = 0,
) -> np.ndarray:
    """A noisy tabletop cloud.

    Parameters
    ----------
    shapes : objects standing on the table.
    table_height : z of the table top.
    table_x, table_y : extent of the table patch (world frame).
    spacing : grid spacing of the table samples and approximate spacing on the shapes (m).
    noise : standard deviation of the isotropic Gaussian noise (m).
    outlier_fraction : fraction of extra points drawn uniformly in the bounding box of the scene.
    view_from : keep only shape samples whose normal faces this point (a crude single view), or
        ``None`` for the whole surface.
    seed : random seed.

    Returns
    -------
    (N, 3) points, world frame.
    """
    rng = np.random.default_rng(seed)
    gx = np.arange(table_x[0], table_x[1], spacing)
    gy = np.arange(table_y[0], table_y[1], spacing)
    xx, yy = np.meshgrid(gx, gy)
    table = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, table_height)])
    parts = [table]
    for spec in shapes:
        mesh = shape_mesh(spec, table_height)
        # A footprint-free, outward-facing sample; the bottom face is on the table and unseen.
        count = int(mesh.area / spacing**2)
        pts, faces = trimesh.sample.sample_surface_even(mesh, count, seed=int(rng.integers(2**31)))
        normals = mesh.face_normals[faces]
        keep = normals[:, 2] > -0.5
        if view_from is not None:
            keep &= np.einsum("ij,ij->i", normals, np.asarray(view_from) - pts) > 0
        parts.append(pts[keep])
        parts[0] = parts[0][~_in_footprint(spec, parts[0])]  # the table under the object is hidden
    points = np.concatenate(parts)
    points = points + rng.normal(0.0, noise, points.shape)
    n_out = int(outlier_fraction * len(points))
    if n_out:
        lo, hi = points.min(axis=0), points.max(axis=0) + [0.0, 0.0, 0.2]
        points = np.concatenate([points, rng.uniform(lo, hi, (n_out, 3))])
    return points
