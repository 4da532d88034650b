"""Explicit grasp quality of the PR2 parallel gripper on a mesh (paper Sec. IV-B and IV-C).

This is the project's stand-in for GraspIt!'s explicit evaluation: given a model mesh in its frame O
(standing on the table, the table top is the plane z_O = 0) and grasp poses X_OG with openings, it

1. **checks the approach**: the palm and the open fingers (at the approach opening
   ``min(width + APPROACH_MARGIN, MAX_OPENING)``), swept back along -x_G over the pregrasp distance, must
   contain no object surface point, must not start inside the object, and must stay above the table;
2. **closes the fingers**: rays are cast from a grid on each pad (and on the recessed proximal finger)
   inward along the closing axis y_G; each finger stops at its first contact (the coupled PR2 fingers
   push the object until both touch, so each side closes independently), and every ray within the pad
   compliance of that stop is a contact, with the surface normal of the triangle it hit;
3. **scores the contacts** with the Ferrari-Canny epsilon: the radius of the largest ball about the
   origin inside the convex hull of the friction-pyramid wrenches (unit normal force per contact, L1),
   torques about the object's centre of mass divided by the object's radius about it; 0 without force
   closure;
4. **penalises** poor pad contact (the smaller side's pad coverage below ``QualityParams.full_coverage``
   scales the quality down; no pad contact on a side is 0) and off-centre grasps (the object must be
   pushed ``|d_left - d_right| / 2`` along y_G before both fingers hold it).

A grasp that misses (a side closes on nothing) or collides scores exactly 0. Everything except the
convex hulls (one small 6-D hull per surviving grasp) is vectorised over the grasps.

:meth:`GraspQualityEvaluator.robust` is the perturbation-robust quality of Eq. 4: the weighted mean over
the grasp and its six +-1 cm shifts along its own axes (:func:`drake_grasp.core.perturb`).

The raw quality is not a probability; :mod:`drake_grasp.calibration.grasps` maps it to one (Fig. 5).
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import ConvexHull, QhullError

from drake_grasp.execution import robot
from drake_grasp.core import perturb

#: Fingertip pad in G (PR2 geometry: about 0.036 along x by 0.022 along z, centred on G).
PAD_X_G = (robot.FINGER_X_G[1] - 0.036, robot.FINGER_X_G[1])
PAD_HALF_Z = 0.011
#: Thickness of the compliant pad layer; the rigid fingertip behind it starts there (generate_pr2_sdf.py).
PAD_THICKNESS = 0.006
#: The proximal finger (between the palm and the pad) is recessed this far behind the pad face.
PROXIMAL_X_G = (robot.FINGER_X_G[0], PAD_X_G[0])
PROXIMAL_RECESS = 0.002
#: Friction coefficients of the pads and of the other gripper links (models/pr2/generate_pr2_sdf.py:
#: PAD_MU, LINK_MU); combined with the object's like Drake does, 2 a b / (a + b).
PAD_FRICTION = 1.0
LINK_FRICTION = 0.5
#: Extra opening during the approach, as the IK filter and the executive use it
#: (:attr:`drake_grasp.execution.ik_filter.IkParams.opening_margin`).
APPROACH_MARGIN = 0.01
#: Pregrasp distance back along -x_G (:attr:`drake_grasp.execution.ik_filter.IkParams.pregrasp_distance`).
PREGRASP_DISTANCE = 0.10

#: Reason codes of :meth:`GraspQualityEvaluator.evaluate` (``details["reason"]``).
OK, MISS, COLLISION, TABLE, NO_PAD_CONTACT, NO_FORCE_CLOSURE = range(6)
REASONS = ("ok", "miss", "collision", "table", "no pad contact", "no force closure")


@dc.dataclass(frozen=True)
class QualityParams:
    """Parameters of the explicit quality metric (metres, unless noted).

    Attributes
    ----------
    pad_grid : (nx, nz) rays across each pad (x along the approach, z across the finger).
    proximal_grid : (nx, nz) rays across each proximal finger face.
    compliance : rays within this distance of a finger's first contact touch too (pad deformation).
    cone_edges : edges of the friction pyramid at each contact.
    contact_points : at most this many contacts per side enter the hull (the patch's extreme points).
    palm_clearance : the palm's front face must stay this far from the object.
    table_clearance : the gripper's lowest point must stay this far above the table (z_O = 0).
    pregrasp_distance : the approach sweep checked for collisions (back along -x_G).
    full_coverage : pad coverage (fraction of a pad's rays in contact, the worse side) at which the
        coverage penalty vanishes; below it the quality scales linearly down to 0.
    centre_sigma : off-centre penalty exp(-offset^2 / (2 centre_sigma^2)), offset the object's push.
    surface_spacing : spacing of the surface samples used for the collision checks.
    max_surface_points : cap on the number of those samples.
    friction : contact friction coefficient with the pads; None combines :data:`PAD_FRICTION` with the
        model's dynamic friction (Drake's discrete solver uses the dynamic coefficient).
    hull_obstacle : let the gripper's links other than the pads (palm, fingertips behind the pads,
        proximal fingers) collide with the object's **convex hull** instead of its mesh. This is what
        Drake's point contact does with a mesh, so it is the right model for a gripper whose links are
        point contact (a finger inside a container, as in a rim pinch, is then blocked). The PR2 model's
        gripper links are compliant hydroelastic (models/pr2/generate_pr2_sdf.py) and meet the object's
        true surface, hence the default False.
    """

    pad_grid: tuple[int, int] = (7, 4)
    proximal_grid: tuple[int, int] = (3, 3)
    compliance: float = 0.0015
    cone_edges: int = 4
    contact_points: int = 4
    palm_clearance: float = 0.002
    table_clearance: float = 0.003
    pregrasp_distance: float = PREGRASP_DISTANCE
    full_coverage: float = 0.25
    centre_sigma: float = 0.015
    surface_spacing: float = 0.003
    max_surface_points: int = 12000
    friction: float | None = None
    hull_obstacle: bool = False

    def digest(self) -> str:
        """Stable hash of the parameters (for configuration hashes)."""
        text = json.dumps(dc.asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def combined_friction(a: float, b: float) -> float:
    """Drake's combination of two friction coefficients, 2 a b / (a + b)."""
    return 0.0 if a + b == 0 else 2.0 * a * b / (a + b)


def approach_opening(widths, n: int) -> np.ndarray:
    """Opening (n,) of the fingers during the approach for grasp widths (None: the maximum opening)."""
    if widths is None:
        return np.full(n, robot.MAX_OPENING)
    w = np.broadcast_to(np.asarray(widths, dtype=np.float64), (n,))
    return np.minimum(w + APPROACH_MARGIN, robot.MAX_OPENING)


def _grid(lo, hi, n, inset):
    if n == 1:
        return np.array([(lo + hi) / 2])
    return np.linspace(lo + inset, hi - inset, n)


def _finger_rays(params: QualityParams):
    """Ray origins of one finger in G at zero opening (y = 0), with flags.

    Returns
    -------
    xz : ndarray (R, 2) -- x and z of each ray origin.
    y0 : ndarray (R,) -- offset of the ray origin's face outward from the pad face (0 or the recess).
    on_pad : ndarray (R,) bool
    """
    nx, nz = params.pad_grid
    px = _grid(*PAD_X_G, nx, 0.0015)
    pz = _grid(-PAD_HALF_Z, PAD_HALF_Z, nz, 0.0015)
    mx, mz = params.proximal_grid
    qx = _grid(*PROXIMAL_X_G, mx, 0.002)
    qz = _grid(-robot.FINGER_HALF_Z, robot.FINGER_HALF_Z, mz, 0.002)
    pad = np.array([(x, z) for x in px for z in pz])
    prox = np.array([(x, z) for x in qx for z in qz]).reshape(-1, 2)
    xz = np.vstack([pad, prox])
    y0 = np.r_[np.zeros(len(pad)), np.full(len(prox), PROXIMAL_RECESS)]
    on_pad = np.r_[np.ones(len(pad), bool), np.zeros(len(prox), bool)]
    return xz, y0, on_pad


def _friction_pyramid(k: int) -> np.ndarray:
    """(k, 2) unit tangential directions of a k-edge friction pyramid."""
    phi = 2 * np.pi * np.arange(k) / k
    return np.column_stack([np.cos(phi), np.sin(phi)])


def ferrari_canny(wrenches: np.ndarray) -> float:
    """Ferrari-Canny epsilon of a wrench set (K, 6): distance from the origin to the boundary of its
    convex hull, 0 if the origin is not strictly inside (no force closure) or the hull is flat."""
    try:
        # Joggled input (QJ): about twice as fast as exact merging and within 1e-10 of it here.
        hull = ConvexHull(wrenches, qhull_options="QJ")
    except (QhullError, ValueError):
        return 0.0
    offsets = hull.equations[:, -1]  # facet normals point outward: n . x + offset <= 0 inside
    eps = -float(offsets.max())
    return eps if eps > 0 else 0.0


def _box_corners_min_z(R: np.ndarray, p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Lowest z_O (N,) of boxes [lo, hi] (N, 3) given in G, for poses (R (N,3,3), p (N,3))."""
    r = R[:, 2, :]  # z_O = p_z + r . c_G
    return p[:, 2] + np.minimum(r * lo, r * hi).sum(axis=1)


class GraspQualityEvaluator:
    """The explicit quality metric for one mesh, with its ray-casting scene and samples built once.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Watertight surface in the object frame O (metres).
    center_of_mass : array_like (3,), optional
        Torque reference in O; default the mesh's volume centroid.
    friction : float, optional
        The object's dynamic friction coefficient (combined with the pads'); ignored when
        ``params.friction`` is set. Default 0.5.
    table : bool
        Whether the table plane z_O = 0 is an obstacle (objects standing on it: yes).
    params : QualityParams
    seed : int
        Seeds the surface samples of the collision check.

    Notes
    -----
    An instance is an evaluator ``f(X_OG (N,4,4)) -> (N,)`` (maximum opening) for
    :func:`drake_grasp.core.robust` and :func:`drake_grasp.core.in_model_frame`.
    """

    def __init__(self, mesh: trimesh.Trimesh, center_of_mass=None, friction: float = 0.5, *,
                 table: bool = True, params: QualityParams = QualityParams(), seed: int = 0):
        self.params = params
        self.mesh = mesh
        self.table = bool(table)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.com = np.asarray(mesh.center_mass if center_of_mass is None else center_of_mass, float)
        # Torque scale: the object's radius about the torque reference (Ferrari-Canny's choice, which
        # makes epsilon independent of the object's size).
        self.torque_scale = float(np.max(np.linalg.norm(vertices - self.com, axis=1)))
        mu = params.friction if params.friction is not None else combined_friction(PAD_FRICTION, friction)
        self.mu_pad = float(mu)
        self.mu_link = float(combined_friction(LINK_FRICTION, friction) if params.friction is None else mu)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                  o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        n_points = int(np.clip(mesh.area / params.surface_spacing**2, 500, params.max_surface_points))
        points, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
        self.surface_points = np.vstack([np.asarray(points, np.float64), vertices])
        # What the rigid links collide with: the convex hull (see QualityParams.hull_obstacle) or the mesh.
        if params.hull_obstacle:
            hull = mesh.convex_hull
            self._hull_scene = o3d.t.geometry.RaycastingScene()
            self._hull_scene.add_triangles(o3d.core.Tensor(np.asarray(hull.vertices, np.float32)),
                                           o3d.core.Tensor(np.asarray(hull.faces, dtype=np.uint32)))
            self._hull_normals = np.asarray(hull.face_normals, dtype=np.float64)
            n_hull = int(np.clip(hull.area / params.surface_spacing**2, 300, params.max_surface_points))
            hp, _ = trimesh.sample.sample_surface(hull, n_hull, seed=seed + 1)
            self.link_points = np.vstack([np.asarray(hp, np.float64), np.asarray(hull.vertices, np.float64)])
        else:
            self._hull_scene, self._hull_normals = self._scene, self.face_normals
            self.link_points = self.surface_points
        self._xz, self._y0, self._on_pad = _finger_rays(params)
        self._tangents = _friction_pyramid(params.cone_edges)

    @classmethod
    def from_model(cls, model, *, params: QualityParams = QualityParams(), seed: int = 0) -> "GraspQualityEvaluator":
        """Evaluator for a database :class:`~drake_grasp.objects.models.ObjectModel` (its mesh, centre of
        mass and dynamic friction from its meta.json)."""
        meta = model.meta()
        friction = float(meta.get("friction", {}).get("mu_dynamic", 0.5))
        return cls(model.load_mesh(), meta.get("center_of_mass"), friction, params=params, seed=seed)

    # -- the evaluator protocol ---------------------------------------------------------------
    def __call__(self, X_OG) -> np.ndarray:
        return self.evaluate(X_OG)

    def robust(self, X_OG, widths=None, d: float = 0.01) -> np.ndarray:
        """Perturbation-robust quality (Eq. 4) of grasps (N, 4, 4) with widths (N,): (N,)."""
        X = np.asarray(X_OG, dtype=np.float64).reshape(-1, 4, 4)
        poses, w = perturb(X, d)
        n = len(X)
        if n == 0:
            return np.zeros(0)
        wid = None if widths is None else np.repeat(np.broadcast_to(np.asarray(widths, float), (n,)), 7)
        q = self.evaluate(poses.reshape(n * 7, 4, 4), wid)
        return q.reshape(n, 7) @ w

    # -- the metric ---------------------------------------------------------------------------
    def evaluate(self, X_OG, widths=None, *, return_details: bool = False):
        """Quality of grasps X_OG (N, 4, 4) with widths (N,) (None: the maximum opening).

        Returns
        -------
        quality : ndarray (N,)
            >= 0; exactly 0 for a grasp that misses, collides or has no force closure.
        details : dict, only with ``return_details``
            ``reason`` (N,) int (index into :data:`REASONS`), ``epsilon`` (N,), ``coverage`` (N,)
            (worse side's pad coverage), ``offset`` (N,) (object push along y_G, m), ``span`` (N,)
            (distance between the two fingers' contacts, m; NaN on a miss), ``opening`` (N,) (approach
            opening), ``contacts`` (N, 2) number of contact rays per side.
        """
        X = np.asarray(X_OG, dtype=np.float64).reshape(-1, 4, 4)
        n = len(X)
        if n == 0:
            empty = np.zeros(0)
            details = {"reason": np.zeros(0, np.int8), "epsilon": empty, "coverage": empty, "offset": empty,
                       "span": empty, "opening": empty, "contacts": np.zeros((0, 2), int)}
            return (empty, details) if return_details else empty
        P = self.params
        R, p = X[:, :3, :3], X[:, :3, 3]
        w_a = approach_opening(widths, n)
        reason = np.full(n, OK, dtype=np.int8)

        # 1. Approach: table, surface points in the swept palm and finger boxes.
        if self.table:
            reason[self._table_collision(R, p, w_a)] = TABLE
        hit = self._swept_collision(R, p, w_a, reason == OK)
        reason[hit] = COLLISION

        # 2. Close: rays from both fingers inward along y_G.
        n_side = len(self._xz)
        sign = np.array([1.0, -1.0])  # left finger at +y closes along -y; right finger mirrored
        o_G = np.zeros((n, 2, n_side, 3))
        o_G[..., 0] = self._xz[:, 0]
        o_G[..., 2] = self._xz[:, 1]
        o_G[..., 1] = sign[None, :, None] * (w_a[:, None, None] / 2 + self._y0)
        o_O = np.einsum("nij,nsrj->nsri", R, o_G) + p[:, None, None, :]
        d_O = -sign[None, :, None] * R[:, :, 1][:, None, :]  # (n, 2, 3)
        d_O = np.broadcast_to(d_O[:, :, None, :], o_O.shape)
        rays = np.concatenate([o_O, d_O], axis=-1).astype(np.float32)
        t = np.full((n, 2, n_side), np.inf)
        normals = np.zeros((n, 2, n_side, 3))
        # Pad rays meet the mesh; the proximal finger is a rigid link and meets what links meet.
        for scene, face_normals, sel in ((self._scene, self.face_normals, self._on_pad),
                                         (self._hull_scene, self._hull_normals, ~self._on_pad)):
            if not sel.any():
                continue
            cast = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays[:, :, sel].reshape(-1, 6))), nthreads=1)
            ts = cast["t_hit"].numpy().astype(np.float64).reshape(n, 2, -1)
            prim = cast["primitive_ids"].numpy().astype(np.int64).reshape(n, 2, -1)
            hit = np.isfinite(ts)
            ns = np.zeros(ts.shape + (3,))
            ns[hit] = face_normals[prim[hit]]
            t[:, :, sel], normals[:, :, sel] = ts, ns
        t_max = (w_a[:, None, None] + self._y0)
        valid = np.isfinite(t) & (t <= t_max)
        normals[~valid] = 0.0
        facing = np.einsum("nsri,nsi->nsr", normals, d_O[:, :, 0, :])
        # A first hit on a back face means the ray started inside the object (the finger is in it), or
        # grazed a facet of a curved surface: the origin's occupancy tells them apart.
        back = valid & (facing >= 0)
        if back.any():
            inside = np.zeros(n, dtype=bool)
            for scene, sel in ((self._scene, self._on_pad), (self._hull_scene, ~self._on_pad)):
                b = back & sel
                if b.any():
                    occ = scene.compute_occupancy(o3d.core.Tensor(o_O[b].astype(np.float32)), nthreads=1).numpy() > 0
                    inside[np.nonzero(b)[0][occ]] = True
            reason[(reason == OK) & inside] = COLLISION
        valid &= facing < 0
        # Each finger stops at its first contact: travel measured from its pad face.
        travel = np.where(valid, t - self._y0, np.inf)
        stop = travel.min(axis=2)  # (n, 2)
        missed = ~np.isfinite(stop).all(axis=1)
        reason[(reason == OK) & missed] = MISS
        stop_f = np.where(np.isfinite(stop), stop, 0.0)
        contact = valid & (travel <= stop_f[:, :, None] + P.compliance)
        pad_cov = (contact & self._on_pad).sum(axis=2) / self._on_pad.sum()  # (n, 2)
        coverage = pad_cov.min(axis=1)
        reason[(reason == OK) & (coverage <= 0)] = NO_PAD_CONTACT
        span = np.where(missed, np.nan, w_a - stop_f.sum(axis=1))
        offset = np.abs(stop_f[:, 0] - stop_f[:, 1]) / 2

        # 3. Wrenches of the extreme contacts of each side, then one hull per surviving grasp.
        eps = np.zeros(n)
        todo = np.flatnonzero(reason == OK)
        if len(todo):
            W, used = self._wrenches(o_O[todo], d_O[todo], t[todo], normals[todo], contact[todo])
            for row, g in enumerate(todo):
                eps[g] = ferrari_canny(W[row][used[row]].reshape(-1, 6))
            reason[todo[eps[todo] <= 0]] = NO_FORCE_CLOSURE

        f_cov = np.clip(coverage / P.full_coverage, 0.0, 1.0)
        f_centre = np.exp(-0.5 * (offset / P.centre_sigma) ** 2)
        quality = np.where(reason == OK, eps * f_cov * f_centre, 0.0)
        if not return_details:
            return quality
        return quality, {
            "reason": reason, "epsilon": eps, "coverage": coverage, "offset": offset, "span": span,
            "opening": w_a, "contacts": contact.sum(axis=2),
        }

    def _extreme_contacts(self, contact: np.ndarray) -> np.ndarray:
        """Indices (m, 2, k) of up to k extreme contact rays per side (min/max x, min/max z, ...)."""
        k = self.params.contact_points
        x, z = self._xz[:, 0], self._xz[:, 1]
        keys = [x, -x, z, -z, x + z, -x - z, x - z, z - x][:k]
        out = np.full(contact.shape[:2] + (k,), -1, dtype=np.int64)
        for j, key in enumerate(keys):
            score = np.where(contact, key, np.inf)
            idx = np.argmin(score, axis=2)
            ok = np.take_along_axis(contact, idx[..., None], axis=2)[..., 0]
            out[..., j] = np.where(ok, idx, -1)
        return out

    def _wrenches(self, o_O, d_O, t, normals, contact):
        """Friction-pyramid wrenches of the extreme contacts of m grasps.

        Returns
        -------
        W : ndarray (m, 2 * k, E, 6) -- wrenches of up to k contacts per side, E pyramid edges each.
        used : ndarray (m, 2 * k) bool -- which contacts are real (distinct contact rays).
        """
        picks = self._extreme_contacts(contact)  # (m, 2, k)
        m, _, k = picks.shape
        used = picks >= 0
        for j in range(1, k):  # the same ray picked twice enters once
            used[..., j] &= ~(picks[..., :j] == picks[..., j:j + 1]).any(axis=-1)
        idx = np.maximum(picks, 0)
        take = lambda a: np.take_along_axis(a, idx[..., None], axis=2)  # noqa: E731
        c = take(o_O + np.where(np.isfinite(t), t, 0.0)[..., None] * d_O)  # (m, 2, k, 3) contact points
        f_n = -take(normals)  # the finger pushes into the surface
        mu = np.where(self._on_pad, self.mu_pad, self.mu_link)[idx]  # (m, 2, k)
        helper = np.where(np.abs(f_n[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        t1 = np.cross(f_n, helper)
        t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
        t2 = np.cross(f_n, t1)
        tc, ts = self._tangents[:, 0], self._tangents[:, 1]
        f = f_n[..., None, :] + mu[..., None, None] * (tc[:, None] * t1[..., None, :] + ts[:, None] * t2[..., None, :])
        r = (c - self.com)[..., None, :]
        tau = np.cross(np.broadcast_to(r, f.shape), f) / self.torque_scale
        W = np.concatenate([f, tau], axis=-1)  # (m, 2, k, E, 6)
        return W.reshape(m, 2 * k, -1, 6), used.reshape(m, 2 * k)

    def _table_collision(self, R, p, w_a) -> np.ndarray:
        """(N,) the palm or a finger goes below the table clearance at the grasp or the pregrasp."""
        z_min = np.full(len(R), np.inf)
        for lo, hi in self._boxes(w_a):
            z = _box_corners_min_z(R, p, lo, hi)
            z_pre = z - self.params.pregrasp_distance * R[:, 2, 0]  # shifted back along -x_G
            z_min = np.minimum(z_min, np.minimum(z, z_pre))
        return z_min < self.params.table_clearance

    def _boxes(self, w_a):
        """Palm and finger boxes (lo (N,3), hi (N,3)) in G at approach openings w_a (N,)."""
        n = len(w_a)
        palm = np.array(robot.PALM_BOX_G, float)
        lo_p = np.tile(palm[:, 0], (n, 1))
        hi_p = np.tile(palm[:, 1], (n, 1))
        h = w_a / 2
        fx, fz = robot.FINGER_X_G, robot.FINGER_HALF_Z
        lo_l = np.column_stack([np.full(n, fx[0]), h, np.full(n, -fz)])
        hi_l = np.column_stack([np.full(n, fx[1]), h + robot.FINGER_THICKNESS, np.full(n, fz)])
        lo_r = np.column_stack([np.full(n, fx[0]), -h - robot.FINGER_THICKNESS, np.full(n, -fz)])
        hi_r = np.column_stack([np.full(n, fx[1]), -h, np.full(n, fz)])
        return [(lo_p, hi_p), (lo_l, hi_l), (lo_r, hi_r)]

    def _swept_collision(self, R, p, w_a, todo, chunk_elements: int = 1 << 21) -> np.ndarray:
        """(N,) an object surface point lies in the palm or a finger box swept over the approach."""
        P = self.params
        out = np.zeros(len(R), dtype=bool)
        idx = np.flatnonzero(todo)
        if len(idx) == 0:
            return out
        palm = np.array(robot.PALM_BOX_G, float)
        back = P.pregrasp_distance
        fx, fz = robot.FINGER_X_G, robot.FINGER_HALF_Z
        tol = 5e-4  # points on the pad face plane itself are the object between the fingers
        # (points, part of the finger checked: inner offset from the pad face, x range) -- the pads and
        # everything else meet the mesh; the rigid links also meet the convex hull (hull_obstacle).
        sets = [(self.surface_points, [(tol, fx)])]
        if P.hull_obstacle:
            sets.append((self.link_points, [(PAD_THICKNESS, PAD_X_G), (PROXIMAL_RECESS, PROXIMAL_X_G)]))
        for points, finger_parts in sets:
            pts = points.astype(np.float32)
            step = max(1, chunk_elements // max(1, len(pts)))
            for start in range(0, len(idx), step):
                g = idx[start:start + step]
                g = g[~out[g]]
                if len(g) == 0:
                    continue
                Rg = R[g].astype(np.float32)
                q = np.matmul(pts, Rg) - np.matmul(p[g, None, :].astype(np.float32), Rg)
                x, y, z = q[..., 0], q[..., 1], q[..., 2]
                hit = ((x >= palm[0, 0] - back) & (x <= palm[0, 1] + P.palm_clearance)
                       & (np.abs(y) <= palm[1, 1]) & (np.abs(z) <= palm[2, 1]))
                h = (w_a[g] / 2)[:, None]
                ay = np.abs(y)
                for inner, (x0, x1) in finger_parts:
                    # The sweep trails behind the finger; the fingertip's trail is inside the proximal part's.
                    x_lo = x0 - back if x0 == fx[0] else x0
                    hit |= ((x >= x_lo) & (x <= x1) & (ay >= h + inner)
                            & (ay <= h + robot.FINGER_THICKNESS) & (np.abs(z) <= fz))
                out[g] = hit.any(axis=1)
        # A box entirely inside a thick solid holds no surface point: test the box centres too.
        rest = np.flatnonzero(todo & ~out)
        if len(rest):
            centres = []
            for lo, hi in self._boxes(w_a[rest]):
                centres.append(np.einsum("nij,nj->ni", R[rest], (lo + hi) / 2) + p[rest])
            c = np.stack(centres, axis=1).reshape(-1, 3).astype(np.float32)
            occ = self._hull_scene.compute_occupancy(o3d.core.Tensor(c), nthreads=1).numpy().reshape(len(rest), -1)
            out[rest] = occ.any(axis=1)
        return out


def grasp_quality(mesh: trimesh.Trimesh, X_OG, widths=None, *, center_of_mass=None, friction: float = 0.5,
                  params: QualityParams = QualityParams(), robust: bool = False, seed: int = 0) -> np.ndarray:
    """One-shot explicit quality of grasps X_OG (N, 4, 4) with widths (N,) on ``mesh``: (N,).

    With ``robust`` the perturbation-robust version (Eq. 4). Builds the evaluator each call; keep a
    :class:`GraspQualityEvaluator` for repeated use.
    """
    ev = GraspQualityEvaluator(mesh, center_of_mass, friction, params=params, seed=seed)
    return ev.robust(X_OG, widths) if robust else ev.evaluate(X_OG, widths)
