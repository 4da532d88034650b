"""Primitive shapes fitted to a segmented cluster standing on the table: an upright cylinder, a box, a sphere.

The paper's Sec. VI names primitive shapes as the next representation to add beside the raw cluster and the
database models. Each fit is constrained by the table: the shape stands on the plane (a cylinder's axis and
a box's vertical edges along the plane's normal, a sphere touching it), so a partial view, which sees the
object from one side only, still fixes it. Fits are robust least squares (``scipy.optimize.least_squares``
with a soft-L1 loss, so stray points from a neighbour or the table edge do not pull the surface).

Each :class:`PrimitiveFit` carries

* ``residual``: the robust RMS distance (m) of the cluster's points to the fitted surface, what the
  adequacy calibration reads (a can fits a cylinder to about a millimetre, a mug's handle or a bottle's
  neck leave more);
* ``coverage``: the fraction of the shape's surface (uniform samples) within :data:`COVERAGE_RADIUS` of a
  cluster point: about half for one view of a whole object, less when it is truncated or occluded.

Frames: the primitive frame P has its origin on the table at the centre of the shape's footprint, z along
the table normal, x along the cluster box's major axis (:class:`~drake_grasp.perception.segmentation.Cluster`'s
``X_WB``). Its :meth:`PrimitiveFit.mesh` is in P with the base at z = 0, as the object models' meshes are.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from drake_grasp.perception.segmentation import Cluster, TablePlane

#: The shapes fitted, in this order.
KINDS = ("cylinder", "box", "sphere")
#: Scale of the soft-L1 loss (m): points farther than this from the surface count less and less.
LOSS_SCALE = 0.002
#: A surface sample is covered when a cluster point lies within this distance (m).
COVERAGE_RADIUS = 0.005
#: Uniform random surface samples for the coverage measure (its standard error is under 1.3 %).
COVERAGE_SAMPLES = 1500
#: Points closer than this to the table (m) are the table's edge, not the object's side.
BASE_CLEARANCE = 0.004
#: The cylinder's circle is fitted to the side points below this fraction of the height.
SIDE_FRACTION = 0.6
#: Largest size a fit may take (m), and how far beyond the cluster's own footprint and height a fitted
#: shape may reach (a factor): a flat face is fitted "well" by a cylinder or sphere of huge radius,
#: which has nothing to do with the object, so such fits are dropped.
MAX_SIZE = 1.0
MAX_OVERREACH = 1.5
#: A cluster lower than this above the table (m) is too flat to fit.
MIN_HEIGHT = 0.005
#: Points are drawn from at most this many (the fits need the shape, not every point).
MAX_POINTS = 3000


class PrimitiveError(ValueError):
    """The cluster cannot be fitted (too few points, no table)."""


@dc.dataclass(frozen=True, eq=False)
class PrimitiveFit:
    """One primitive fitted to a cluster.

    Attributes
    ----------
    kind : "cylinder", "box" or "sphere".
    X_WP : (4, 4) the primitive frame in the world (origin on the table at the footprint's centre).
    dimensions : cylinder (radius, height); box (a, b, h) along x_P, y_P, z_P; sphere (radius,).
    residual : robust RMS point-to-surface distance (m).
    coverage : fraction of the surface within :data:`COVERAGE_RADIUS` of a point, in [0, 1].
    n_points : points used.
    """

    kind: str
    X_WP: np.ndarray
    dimensions: np.ndarray
    residual: float
    coverage: float
    n_points: int

    @property
    def height(self) -> float:
        d = self.dimensions
        return float(d[1] if self.kind == "cylinder" else d[2] if self.kind == "box" else 2 * d[0])

    @property
    def width(self) -> float:
        """The narrowest horizontal extent (m): what a side grasp must span."""
        return float(2 * self.dimensions[0] if self.kind != "box" else min(self.dimensions[:2]))

    def mesh(self):
        """The shape as a watertight ``trimesh.Trimesh`` in P (base at z = 0)."""
        return primitive_mesh(self.kind, self.dimensions)

    def distances(self, p_P: np.ndarray) -> np.ndarray:
        """(N,) unsigned distances of points (N, 3) in P to the surface."""
        return surface_distance(self.kind, self.dimensions, p_P)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "dimensions": [round(float(d), 5) for d in self.dimensions],
                "residual_mm": round(self.residual * 1000, 3), "coverage": round(self.coverage, 3),
                "p_WP": [round(float(v), 5) for v in self.X_WP[:3, 3]], "n_points": self.n_points}


def primitive_mesh(kind: str, dimensions):
    """A watertight mesh of the shape in its frame P (base on z = 0, axis along z)."""
    import trimesh

    d = np.asarray(dimensions, float)
    if kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=d[0], height=d[1], sections=64)
        mesh.apply_translation([0.0, 0.0, d[1] / 2])
    elif kind == "box":
        mesh = trimesh.creation.box(extents=d[:3])
        mesh.apply_translation([0.0, 0.0, d[2] / 2])
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=d[0])
        mesh.apply_translation([0.0, 0.0, d[0]])
    else:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return mesh


def surface_distance(kind: str, dimensions, p_P: np.ndarray) -> np.ndarray:
    """(N,) unsigned distance of points (N, 3), in the primitive's frame, to the closed surface."""
    d = np.asarray(dimensions, float)
    p = np.asarray(p_P, float).reshape(-1, 3)
    if kind == "sphere":
        return np.abs(np.linalg.norm(p - [0.0, 0.0, d[0]], axis=1) - d[0])
    if kind == "cylinder":
        # In (radial, height) coordinates the solid is the rectangle [0, r] x [0, h], whose side at
        # radial 0 is the axis, not a surface.
        rho, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
        gap = np.stack([rho - d[0], -z, z - d[1]], axis=1)  # > 0 outside that face
    elif kind == "box":
        q = p - [0.0, 0.0, d[2] / 2]
        gap = np.abs(q) - d[:3] / 2
    else:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind == "cylinder":
        outside = np.hypot(np.maximum(gap[:, 0], 0.0), np.maximum(np.maximum(gap[:, 1], gap[:, 2]), 0.0))
    else:
        outside = np.linalg.norm(np.maximum(gap, 0.0), axis=1)
    inside = -gap.max(axis=1)  # the nearest face's depth, for points within the solid
    return np.where(outside > 0, outside, inside)


def _robust_rms(r: np.ndarray) -> float:
    """RMS of residuals under the soft-L1 loss's weighting (large residuals count linearly, not squared)."""
    z = (np.asarray(r) / LOSS_SCALE) ** 2
    return float(LOSS_SCALE * np.sqrt(np.mean(2.0 * (np.sqrt(1.0 + z) - 1.0))))


def _coverage(kind: str, dimensions, p_P: np.ndarray, seed: int = 0) -> float:
    import trimesh

    samples, _ = trimesh.sample.sample_surface(primitive_mesh(kind, dimensions), COVERAGE_SAMPLES, seed=seed)
    near = cKDTree(p_P).query(samples, distance_upper_bound=COVERAGE_RADIUS)[0]
    return float(np.mean(np.isfinite(near)))


def _frame(X_WB: np.ndarray, xy_B) -> np.ndarray:
    """The primitive frame: the cluster box frame moved by (x, y) in its own table-plane coordinates."""
    X = np.array(X_WB, float)
    X[:3, 3] = X_WB[:3, 3] + X_WB[:3, :2] @ np.asarray(xy_B, float)
    return X


def _in_box_frame(cluster: Cluster, table: TablePlane, rng: np.random.Generator) -> np.ndarray:
    points = np.asarray(cluster.points, float)
    if len(points) > MAX_POINTS:
        points = points[np.sort(rng.choice(len(points), MAX_POINTS, replace=False))]
    X_WB = np.asarray(cluster.X_WB, float)
    p_B = (points - X_WB[:3, 3]) @ X_WB[:3, :3]
    # Heights from the table plane itself (the box frame's origin lies on it).
    p_B[:, 2] = table.height_above(points)
    return p_B


def fit_cylinder(p_B: np.ndarray, X_WB: np.ndarray) -> PrimitiveFit:
    """An upright cylinder (axis along the table normal, base on the table) fitted to points in the box frame."""
    height = float(np.quantile(p_B[:, 2], 0.995))
    # The circle is fitted to the lower part of the side: a bottle's neck and shoulders or a cup's rim
    # would pull it in.
    side = p_B[(p_B[:, 2] > BASE_CLEARANCE) & (p_B[:, 2] < min(SIDE_FRACTION * height, height - 0.01))]
    if len(side) < 10:
        side = p_B
    xy = side[:, :2]
    # Algebraic circle (Kasa) as the start: x^2 + y^2 = 2 a x + 2 b y + c.
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    (a, b, c), *_ = np.linalg.lstsq(A, (xy ** 2).sum(1), rcond=None)
    r0 = float(np.sqrt(max(c + a * a + b * b, 1e-6)))

    def residuals(v):
        return np.hypot(xy[:, 0] - v[0], xy[:, 1] - v[1]) - v[2]

    fit = least_squares(residuals, [a, b, float(np.clip(r0, 2e-3, MAX_SIZE / 2))], loss="soft_l1",
                        f_scale=LOSS_SCALE, bounds=([-np.inf, -np.inf, 1e-3], [np.inf, np.inf, MAX_SIZE / 2]))
    cx, cy, r = fit.x
    dims = np.array([r, height])
    p_P = p_B - [cx, cy, 0.0]
    return PrimitiveFit("cylinder", _frame(X_WB, [cx, cy]), dims, _robust_rms(surface_distance("cylinder", dims, p_P)),
                        _coverage("cylinder", dims, p_P), len(p_B))


def fit_box(p_B: np.ndarray, X_WB: np.ndarray, extents) -> PrimitiveFit:
    """A box standing on the table, aligned with the cluster's footprint rectangle, refined by least squares
    over its centre and its three sizes."""
    a0, b0, _ = np.asarray(extents, float)
    h0 = float(np.quantile(p_B[:, 2], 0.995))

    def residuals(v):
        return surface_distance("box", v[2:], p_B - [v[0], v[1], 0.0])

    start = [0.0, 0.0, *np.clip([a0, b0, h0], 2e-3, MAX_SIZE)]
    fit = least_squares(residuals, start, loss="soft_l1", f_scale=LOSS_SCALE,
                        bounds=([-np.inf, -np.inf, 1e-3, 1e-3, 1e-3], [np.inf, np.inf, MAX_SIZE, MAX_SIZE, MAX_SIZE]))
    cx, cy, a, b, h = fit.x
    dims = np.array([a, b, h])
    p_P = p_B - [cx, cy, 0.0]
    return PrimitiveFit("box", _frame(X_WB, [cx, cy]), dims, _robust_rms(surface_distance("box", dims, p_P)),
                        _coverage("box", dims, p_P), len(p_B))


def fit_sphere(p_B: np.ndarray, X_WB: np.ndarray) -> PrimitiveFit:
    """A sphere resting on the table (centre at its radius above the plane) fitted to points in the box frame."""
    r0 = float(np.clip(np.quantile(p_B[:, 2], 0.995) / 2, 5e-3, MAX_SIZE / 2))

    def residuals(v):
        return np.linalg.norm(p_B - [v[0], v[1], v[2]], axis=1) - v[2]

    fit = least_squares(residuals, [0.0, 0.0, r0], loss="soft_l1", f_scale=LOSS_SCALE,
                        bounds=([-np.inf, -np.inf, 1e-3], [np.inf, np.inf, MAX_SIZE / 2]))
    cx, cy, r = fit.x
    dims = np.array([r])
    p_P = p_B - [cx, cy, 0.0]
    return PrimitiveFit("sphere", _frame(X_WB, [cx, cy]), dims, _robust_rms(surface_distance("sphere", dims, p_P)),
                        _coverage("sphere", dims, p_P), len(p_B))


def fit_primitives(cluster: Cluster, table: TablePlane | None, *, kinds=KINDS, seed: int = 0,
                   min_points: int = 30) -> list[PrimitiveFit]:
    """Fit each of ``kinds`` to a cluster on the table; best (smallest residual) first.

    Raises
    ------
    PrimitiveError
        Without a table plane, with fewer than ``min_points`` finite points, or with an unknown kind.
    """
    if table is None:
        raise PrimitiveError("primitives stand on the table: no table plane was found")
    unknown = set(kinds) - set(KINDS)
    if unknown:
        raise PrimitiveError(f"unknown primitive kinds {sorted(unknown)}; known: {KINDS}")
    points = np.asarray(cluster.points, float)
    if len(points) < min_points or not np.all(np.isfinite(points)):
        raise PrimitiveError(f"a primitive needs at least {min_points} finite points, the cluster has "
                             f"{int(np.isfinite(points).all(axis=1).sum()) if points.ndim == 2 else 0}")
    p_B = _in_box_frame(cluster, table, np.random.default_rng(seed))
    if np.quantile(p_B[:, 2], 0.995) < MIN_HEIGHT:
        raise PrimitiveError(f"the cluster is flat (lower than {MIN_HEIGHT * 1000:.0f} mm above the table)")
    X_WB = np.asarray(cluster.X_WB, float)
    fits = []
    for kind in kinds:
        if kind == "cylinder":
            fits.append(fit_cylinder(p_B, X_WB))
        elif kind == "box":
            fits.append(fit_box(p_B, X_WB, cluster.extents))
        else:
            fits.append(fit_sphere(p_B, X_WB))
    return sorted([f for f in fits if plausible(f, cluster.extents)], key=lambda f: f.residual)


def plausible(fit: PrimitiveFit, extents) -> bool:
    """Whether a fit stays within :data:`MAX_OVERREACH` times the cluster's footprint and height (``extents``
    (a, b, h) of its box) and off its size bounds. A wall seen face-on fits a cylinder of a metre's radius
    with a residual as small as a can's: such a shape says nothing about the object."""
    a, b, h = (float(v) for v in extents)
    d = fit.dimensions
    if fit.kind == "box":  # footprint sizes compared longer with longer
        sizes = np.array([max(d[0], d[1]), min(d[0], d[1]), d[2]])
        limits = np.array([max(a, b), min(a, b), h]) * MAX_OVERREACH + 0.01
    else:
        sizes = np.array([2 * d[0], fit.height])
        limits = np.array([max(a, b), h]) * MAX_OVERREACH + 0.01
    return bool(np.all(sizes <= limits) and np.all(d < 0.99 * (MAX_SIZE if fit.kind == "box" else MAX_SIZE / 2)))
