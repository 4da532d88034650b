"""Offline grasp planning on a database model (paper Sec. IV-B: the precomputed grasp sets G_r).

The original ran GraspIt!'s simulated annealing for 4 hours per model and kept about 539 grasps. This
planner gets a comparable set in well under a minute per model from the explicit quality metric of
:mod:`drake_grasp.planning.grasp_quality`:

1. **antipodal sampling**: surface points p1 with normals n1 (seeded); a ray from p1 into the object along
   -n1 (and along a few directions tilted inside the friction cone) gives every exit point p2 within the
   gripper's reach whose normal lies in the friction cone: across a body, through a thin wall (rims),
   through a handle. The closing axis is p2 - p1, the grasp centre the midpoint;
2. **approach directions** perpendicular to the closing axis: top-down (as close to -z_O as the axis
   allows), the two horizontal ones (side grasps) and evenly spaced angles with a random phase;
3. **screening** with the nominal quality (misses and collisions are 0), near-duplicate pruning, then the
   perturbation-robust quality of Eq. 4 for the best;
4. **local refinement**: seeded hill climbing on the robust quality (small random moves of the pose,
   accepted when they improve it);
5. **diversity**: greedy near-duplicate suppression (``prune_distance``, ``prune_angle``, the jaw's half
   turn counted as no rotation), best first, between ``min_grasps`` and ``max_grasps`` grasps. Grasps with
   a low robust quality stay in the set (they tell the regression where grasps fail).

The seed of each model comes from its name (:func:`model_seed`), so the result does not depend on which
process plans it or in which order.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json
import time

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from drake_grasp.execution import robot
from drake_grasp.core import GraspSet, merge_near_duplicates, perturb
from drake_grasp.core.perturbation import PERTURBATION_WEIGHTS
from drake_grasp.planning.grasp_quality import APPROACH_MARGIN, GraspQualityEvaluator, QualityParams

#: Bump when the planner's algorithm changes (it enters the configuration hash).
PLANNER_VERSION = 1


@dc.dataclass(frozen=True)
class PlannerParams:
    """Parameters of the offline planner (metres, radians).

    Attributes
    ----------
    n_surface : surface points sampled per round.
    tilted_rays : extra rays per surface point, tilted from -n1 inside the friction cone.
    tilt_fraction : largest tilt as a fraction of the friction angle.
    max_span, min_span : object width between the contacts that the gripper can take.
    antipodal_margin : the opposite normal must lie within this fraction of the friction angle.
    n_approach : evenly spaced approach angles about the closing axis (plus top-down and two side).
    max_approach_up : largest upward component of the approach direction (from below is impossible).
    clearance : the opening is the span plus twice this (capped so the approach opening fits).
    n_robust : candidates (after pruning the nominal ones) that get the robust quality.
    negative_fraction : share of the robust pool drawn from nominal failures near good grasps.
    n_refine : best grasps refined by hill climbing.
    refine_rounds, refine_proposals : hill-climbing rounds, and random moves tried per grasp and round.
    refine_step, refine_angle : standard deviation of a move's translation and rotation.
    prune_distance, prune_angle : near-duplicate radius of the final set.
    min_grasps, max_grasps : size of the final set; sampling rounds repeat (up to ``max_rounds``) while
        fewer than ``min_grasps`` grasps have a positive robust quality.
    focus : in the later rounds, surface within ``focus_radius`` of a good grasp is sampled this many
        times more densely (small graspable parts such as handles fill up).
    quality : parameters of the explicit metric.
    """

    n_surface: int = 500
    tilted_rays: int = 1
    tilt_fraction: float = 0.5
    max_span: float = 0.088
    min_span: float = 0.002
    antipodal_margin: float = 0.9
    n_approach: int = 6
    max_approach_up: float = 0.3
    clearance: float = 0.015
    n_robust: int = 900
    negative_fraction: float = 0.15
    n_refine: int = 250
    refine_rounds: int = 2
    refine_proposals: int = 2
    refine_step: float = 0.003
    refine_angle: float = np.deg2rad(6.0)
    prune_distance: float = 0.005
    prune_angle: float = np.deg2rad(10.0)
    min_grasps: int = 300
    max_grasps: int = 800
    max_rounds: int = 4
    focus: float = 8.0
    focus_radius: float = 0.03
    quality: QualityParams = QualityParams()

    def to_dict(self) -> dict:
        d = dc.asdict(self)
        d["quality"] = dc.asdict(self.quality)
        return d

    def digest(self) -> str:
        """Stable hash of the parameters and :data:`PLANNER_VERSION`."""
        text = json.dumps({"params": self.to_dict(), "version": PLANNER_VERSION}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dc.dataclass
class PlannedGrasps:
    """Result of :func:`plan_grasps` for one model (grasps best first).

    Attributes
    ----------
    X_OG : (N, 4, 4) grasp poses in the model frame.
    width : (N,) opening before closing (m).
    quality : (N,) nominal explicit quality.
    quality_perturbed : (N, 7) quality of the grasp and its six perturbations (core ``perturb`` order).
    robust_quality : (N,) Eq. 4 weighted mean of ``quality_perturbed``.
    stats : counts and timings of the stages.
    """

    X_OG: np.ndarray
    width: np.ndarray
    quality: np.ndarray
    quality_perturbed: np.ndarray
    robust_quality: np.ndarray
    stats: dict

    def __len__(self) -> int:
        return len(self.X_OG)

    def grasp_set(self, confidence=None, source: str = "") -> GraspSet:
        """The grasps as a :class:`GraspSet` (confidence default: the robust quality)."""
        c = self.robust_quality if confidence is None else confidence
        return GraspSet(self.X_OG, self.width, c, source)


def model_seed(name: str, salt: int = 0) -> int:
    """Seed (63-bit) of a model's planning: a hash of its name, so it never depends on scheduling."""
    h = hashlib.sha256(f"{name}:{salt}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) perpendicular to unit vectors a (N, 3)."""
    helper = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    return _unit(np.cross(a, helper))


def _rotate(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of vectors v (N, 3) about unit axes (N, 3) by angles (N,)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * (axis * v).sum(1, keepdims=True) * (1 - c)


def antipodal_pairs(mesh: trimesh.Trimesh, scene, rng: np.random.Generator, params: PlannerParams,
                    friction: float, face_weight: np.ndarray | None = None):
    """Antipodal contact pairs on a mesh (surface points drawn by area, times ``face_weight`` (F,) if given).

    Returns
    -------
    p1 : ndarray (K, 3) first contact; axis : (K, 3) unit closing axis from p1 to the second contact;
    span : (K,) distance between the contacts.
    """
    P = params
    weight = None if face_weight is None else np.asarray(mesh.area_faces) * face_weight
    points, faces = trimesh.sample.sample_surface(mesh, P.n_surface, face_weight=weight, seed=rng.integers(2**31))
    n1 = np.asarray(mesh.face_normals)[faces]
    angle = np.arctan(friction)
    dirs = [-n1]
    for _ in range(P.tilted_rays):
        tilt = rng.uniform(0, P.tilt_fraction * angle, len(n1))
        spin = rng.uniform(0, 2 * np.pi, len(n1))
        perp = _rotate(_perpendicular(-n1), -n1, spin)
        dirs.append(_rotate(-n1, perp, tilt))
    d = np.vstack(dirs)
    p1 = np.tile(points, (len(dirs), 1))
    origin = p1 + 1e-5 * d
    travelled = np.zeros(len(d))
    face_normals = np.asarray(mesh.face_normals)
    out_p, out_a, out_s = [], [], []
    alive = np.ones(len(d), bool)
    cos_limit = np.cos(P.antipodal_margin * angle)
    for _ in range(6):  # exits through up to three walls
        if not alive.any():
            break
        rays = np.hstack([origin, d]).astype(np.float32)
        cast = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        t = cast["t_hit"].numpy().astype(np.float64)
        prim = cast["primitive_ids"].numpy().astype(np.int64)
        hit = alive & np.isfinite(t) & (travelled + t <= P.max_span)
        t = np.where(hit, t, 0.0)  # no arithmetic on the misses' infinite distances
        normal = np.zeros_like(d)
        normal[hit] = face_normals[prim[hit]]
        exiting = hit & ((normal * d).sum(1) > 0)
        span = travelled + t
        good = exiting & (span >= P.min_span) & ((normal * d).sum(1) >= cos_limit)
        out_p.append(p1[good])
        out_a.append(d[good])
        out_s.append(span[good])
        alive = hit
        travelled = np.where(hit, span + 1e-5, travelled)
        origin = np.where(hit[:, None], origin + (t[:, None] + 1e-5) * d, origin)
    return np.vstack(out_p), np.vstack(out_a), np.concatenate(out_s)


def candidate_grasps(p1, axis, span, rng: np.random.Generator, params: PlannerParams):
    """Grasp frames for antipodal pairs: top-down, two side and ``n_approach`` evenly spaced approaches.

    Returns
    -------
    X_OG : ndarray (M, 4, 4); width : (M,)
    """
    P = params
    k = len(p1)
    if k == 0:
        return np.zeros((0, 4, 4)), np.zeros(0)
    y = _unit(axis)
    centre = p1 + 0.5 * span[:, None] * y
    down = np.array([0.0, 0.0, -1.0])
    x_top = down - (y @ down)[:, None] * y
    top_ok = np.linalg.norm(x_top, axis=1) > 1e-3
    x_top[~top_ok] = _perpendicular(y[~top_ok])
    x_top = _unit(x_top)
    x_side = np.cross(np.array([0.0, 0.0, 1.0]), y)
    side_ok = np.linalg.norm(x_side, axis=1) > 1e-3
    x_side[~side_ok] = np.cross(y[~side_ok], x_top[~side_ok])
    x_side = _unit(x_side)
    phase = rng.uniform(0, 2 * np.pi, k)
    xs = [x_top, x_side, -x_side]
    for j in range(P.n_approach):
        xs.append(_rotate(x_top, y, phase + 2 * np.pi * j / P.n_approach))
    x = np.concatenate(xs)
    yy = np.tile(y, (len(xs), 1))
    c = np.tile(centre, (len(xs), 1))
    s = np.tile(span, len(xs))
    keep = x[:, 2] <= P.max_approach_up
    x, yy, c, s = x[keep], yy[keep], c[keep], s[keep]
    X = np.tile(np.eye(4), (len(x), 1, 1))
    X[:, :3, 0] = x
    X[:, :3, 1] = yy
    X[:, :3, 2] = np.cross(x, yy)
    X[:, :3, 3] = c
    width = np.minimum(s + 2 * P.clearance, robot.MAX_OPENING - APPROACH_MARGIN)
    return X, width


def _robust_from(evaluator, X, width, nominal=None):
    """Qualities (N, 7) of grasps and their perturbations (centre taken from ``nominal`` if given)."""
    n = len(X)
    if n == 0:
        return np.zeros((0, 7))
    poses, _ = perturb(X)
    if nominal is None:
        q = evaluator.evaluate(poses.reshape(-1, 4, 4), np.repeat(width, 7))
        return q.reshape(n, 7)
    q = evaluator.evaluate(poses[:, 1:].reshape(-1, 4, 4), np.repeat(width, 6)).reshape(n, 6)
    return np.column_stack([nominal, q])


def _random_moves(X, rng, step, angle):
    """Poses X (N, 4, 4) moved by a random translation and rotation in their own frame."""
    n = len(X)
    out = X.copy()
    axis = _unit(rng.normal(size=(n, 3)))
    theta = rng.normal(0, angle, n)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    dR = np.eye(3) + s * K + (1 - c) * (K @ K)
    out[:, :3, :3] = X[:, :3, :3] @ dR
    out[:, :3, 3] = X[:, :3, 3] + np.einsum("nij,nj->ni", X[:, :3, :3], rng.normal(0, step, (n, 3)))
    return out


def _prune(X, width, score, distance, angle, limit=None):
    gs = GraspSet(X, width, score)
    return merge_near_duplicates(gs, distance, angle, max_grasps=limit)


def plan_grasps(model, params: PlannerParams = PlannerParams(), seed: int | None = None) -> PlannedGrasps:
    """Plan the grasp set of one database model.

    Parameters
    ----------
    model : ObjectModel or str
        A database model or its name.
    params : PlannerParams
    seed : int, optional
        Default :func:`model_seed` of the model's name.

    Returns
    -------
    PlannedGrasps
        Best first (robust quality descending, ties by index), at most ``params.max_grasps``.
    """
    from drake_grasp.objects.models import get_model

    if isinstance(model, str):
        model = get_model(model)
    P = params
    t0 = time.perf_counter()
    rng = np.random.default_rng(model_seed(model.name) if seed is None else seed)
    evaluator = GraspQualityEvaluator.from_model(model, params=P.quality, seed=int(rng.integers(2**31)))
    mesh = evaluator.mesh
    friction = evaluator.mu_pad
    stats = {"rounds": 0, "pairs": 0, "candidates": 0, "nominal_positive": 0, "evaluations": 0}

    pool_X, pool_w, pool_q7 = [np.zeros((0, 4, 4))], [np.zeros(0)], [np.zeros((0, 7))]
    face_weight = None
    centroids = np.asarray(mesh.triangles_center)
    for _ in range(P.max_rounds):
        stats["rounds"] += 1
        p1, axis, span = antipodal_pairs(mesh, evaluator._scene, rng, P, friction, face_weight)
        X, width = candidate_grasps(p1, axis, span, rng, P)
        stats["pairs"] += len(p1)
        stats["candidates"] += len(X)
        q = evaluator.evaluate(X, width)
        stats["evaluations"] += len(X)
        pos = np.flatnonzero(q > 0)
        stats["nominal_positive"] += len(pos)
        # Best nominal grasps, de-duplicated, then a share of nearby nominal failures.
        n_neg = int(round(P.negative_fraction * P.n_robust))
        keep = pos[_prune(X[pos], width[pos], q[pos], P.prune_distance, P.prune_angle, P.n_robust - n_neg)]
        neg = np.flatnonzero(q <= 0)
        if len(neg) and len(keep):
            d, _ = cKDTree(X[keep, :3, 3]).query(X[neg, :3, 3], distance_upper_bound=0.015)
            near = neg[np.isfinite(d)]
            if len(near) > n_neg:
                near = np.sort(rng.choice(near, n_neg, replace=False))
            keep = np.concatenate([keep, near])
        q7 = _robust_from(evaluator, X[keep], width[keep], nominal=q[keep])
        stats["evaluations"] += 6 * len(keep)
        pool_X.append(X[keep])
        pool_w.append(width[keep])
        pool_q7.append(q7)
        robust = np.concatenate(pool_q7) @ PERTURBATION_WEIGHTS
        if (robust > 0).sum() >= P.min_grasps:
            break
        good = np.concatenate(pool_X)[robust > 0, :3, 3]
        if len(good):  # focus the next round on the surface near the good grasps found so far
            d, _ = cKDTree(good).query(centroids, distance_upper_bound=P.focus_radius)
            face_weight = np.where(np.isfinite(d), P.focus, 1.0)
    X = np.concatenate(pool_X)
    width = np.concatenate(pool_w)
    q7 = np.concatenate(pool_q7)
    robust = q7 @ PERTURBATION_WEIGHTS
    t_sample = time.perf_counter() - t0

    # Hill climbing on the robust quality from the best grasps.
    order = np.argsort(-robust, kind="stable")
    best = order[:P.n_refine][robust[order[:P.n_refine]] > 0]
    improved = 0
    for _ in range(P.refine_rounds):
        if len(best) == 0:
            break
        for _ in range(P.refine_proposals):
            moved = _random_moves(X[best], rng, P.refine_step, P.refine_angle)
            q7m = _robust_from(evaluator, moved, width[best])
            stats["evaluations"] += 7 * len(best)
            rm = q7m @ PERTURBATION_WEIGHTS
            better = rm > robust[best]
            idx = best[better]
            X[idx], q7[idx], robust[idx] = moved[better], q7m[better], rm[better]
            improved += int(better.sum())
    t_refine = time.perf_counter() - t0 - t_sample

    # Diversity: greedy suppression of near-duplicates, best first; zero-robust grasps after the rest.
    keep = _prune(X, width, robust, P.prune_distance, P.prune_angle, P.max_grasps)
    n_pos = int((robust[keep] > 0).sum())
    if n_pos < P.min_grasps:  # thin sets: accept closer neighbours rather than lose grasps
        keep = _prune(X, width, robust, P.prune_distance / 2, P.prune_angle / 2, P.max_grasps)
    # Cap the failures so good grasps dominate the set.
    pos_k = keep[robust[keep] > 0]
    neg_k = keep[robust[keep] <= 0][: int(P.negative_fraction * max(len(pos_k), 1))]
    keep = np.concatenate([pos_k, neg_k])
    keep = keep[np.argsort(-robust[keep], kind="stable")]
    stats.update({
        "refined_improvements": improved,
        "grasps": int(len(keep)),
        "positive_grasps": int((robust[keep] > 0).sum()),
        "time_sample_s": round(t_sample, 3),
        "time_refine_s": round(t_refine, 3),
        "time_total_s": round(time.perf_counter() - t0, 3),
    })
    return PlannedGrasps(_orthonormalise(X[keep]), width[keep], q7[keep, 0], q7[keep], robust[keep], stats)


def _orthonormalise(X: np.ndarray) -> np.ndarray:
    """Re-orthonormalise the rotation blocks (SVD), so float32 storage stays rigid to 1e-7."""
    U, _, Vt = np.linalg.svd(X[:, :3, :3])
    out = X.copy()
    out[:, :3, :3] = U @ Vt
    return out
