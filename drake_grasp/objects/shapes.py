"""Deterministic mesh generators for the household object classes.

Every generator takes plain numeric parameters (metres) and returns a :class:`Shape`: a watertight,
outward-wound ``trimesh.Trimesh`` in the object frame O (z up, lowest point at z = 0, footprint centred
on x = y = 0) plus a few facts the database records (open top, wall thickness, symmetry).

Rotationally symmetric shapes are built as a 2-D cross-section in the (r, z) half plane and revolved
about z. Cross-sections are built with ``manifold3d.CrossSection`` (Clipper2 polygons: unions,
differences and offsets), so a shell wall is a true inward offset of the outer surface and fillets are
morphological openings/closings; the 3-D revolution, hulls and booleans (mug and pitcher handles) use
``manifold3d.Manifold``, whose results are manifold by construction. Nothing here is random: the same
parameters give the same vertices and faces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import manifold3d as mf
import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

CS = mf.CrossSection
MF = mf.Manifold

#: Facets around the symmetry axis of every revolved shape.
REVOLVE_SEGMENTS = 40
#: Facets per full turn of the rounded corners of cross-sections.
FILLET_SEGMENTS = 16
#: Tiny tolerance (m) for removing collinear cross-section vertices.
_SIMPLIFY_EPS = 1e-4
#: Far-away coordinate used to build half-planes and open-top extensions.
_BIG = 1.0


class ShapeError(ValueError):
    """Raised when generator parameters give an invalid or self-intersecting shape."""


@dataclass(frozen=True)
class Shape:
    """A generated object mesh in the object frame, with the facts the database records."""

    mesh: trimesh.Trimesh
    open_top: bool
    wall_thickness: float | None
    symmetric: bool


# ---------------------------------------------------------------------------------------------------
# 2-D cross-section helpers (x = radius r, y = height z; sections are mirrored about r = 0 so that
# offsets never disturb the axis, and only the r >= 0 half is revolved).


def _section(points: Sequence[Sequence[float]]) -> mf.CrossSection:
    pts = np.asarray(points, dtype=np.float64)
    area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    if area < 0:
        pts = pts[::-1]
    return CS([np.ascontiguousarray(pts)])


def _mirrored(half: Sequence[Sequence[float]]) -> mf.CrossSection:
    """Full cross-section from a half profile that runs from (0, z0) through r > 0 back to (0, z1)."""
    half = np.asarray(half, dtype=np.float64)
    if abs(half[0, 0]) > 1e-12 or abs(half[-1, 0]) > 1e-12:
        raise ShapeError("a half profile must start and end on the axis (r = 0)")
    inner = half[1:-1]
    mirror = inner[::-1] * np.array([-1.0, 1.0])
    return _section(np.vstack([half, mirror]))


def _rect(r0: float, z0: float, r1: float, z1: float) -> mf.CrossSection:
    return _section([[r0, z0], [r1, z0], [r1, z1], [r0, z1]])


def _ellipse(a: float, b: float, zc: float, segments: int = 48) -> mf.CrossSection:
    return CS.circle(1.0, segments).scale((a, b)).translate((0.0, zc))


def _round_convex(cs: mf.CrossSection, radius: float, segments: int = FILLET_SEGMENTS) -> mf.CrossSection:
    """Morphological opening: rounds convex corners with ``radius``."""
    if radius <= 0:
        return cs
    return cs.offset(-radius, mf.JoinType.Round, 2.0, segments).offset(radius, mf.JoinType.Round, 2.0, segments)


def _round_concave(cs: mf.CrossSection, radius: float, segments: int = FILLET_SEGMENTS) -> mf.CrossSection:
    """Morphological closing: fills concave corners with fillets of ``radius``."""
    if radius <= 0:
        return cs
    return cs.offset(radius, mf.JoinType.Round, 2.0, segments).offset(-radius, mf.JoinType.Round, 2.0, segments)


def _round_convex_below(cs: mf.CrossSection, radius: float, z_split: float) -> mf.CrossSection:
    """Round convex corners only below ``z_split`` (e.g. the base edge, keeping the rim sharp)."""
    rounded = _round_convex(cs, radius) ^ _rect(-_BIG, -_BIG, _BIG, z_split)
    return rounded + (cs ^ _rect(-_BIG, z_split, _BIG, _BIG))


def _top_half_width(cs: mf.CrossSection, z_top: float) -> float:
    band = cs ^ _rect(-_BIG, z_top - 1e-5, _BIG, z_top + 1e-5)
    if band.is_empty():
        raise ShapeError("cross-section has no top edge at z = %.4f" % z_top)
    x0, _, x1, _ = band.bounds()
    return 0.5 * (x1 - x0)


def _shell(
    outer: mf.CrossSection,
    height: float,
    wall: float,
    base: float,
    inner_fillet: float,
    rim_round: float,
) -> mf.CrossSection:
    """Open-top shell: the outer solid minus its inward offset by ``wall`` (floor ``base`` thick)."""
    if not 0 < wall < 0.02 or base < wall * 0.5:
        raise ShapeError(f"implausible wall {wall} / base {base}")
    r_top = _top_half_width(outer, height)
    extended = outer + _rect(-r_top, height, r_top, height + _BIG)
    cavity = extended.offset(-wall, mf.JoinType.Round, 2.0, FILLET_SEGMENTS)
    cavity = cavity ^ _rect(-_BIG, base, _BIG, 2 * _BIG)
    cavity = _round_convex(cavity, inner_fillet)
    shell = outer - cavity
    shell = _round_convex(shell, min(rim_round, 0.45 * wall))
    return shell


def _revolve(cs: mf.CrossSection, segments: int = REVOLVE_SEGMENTS) -> MF:
    cs = cs.simplify(_SIMPLIFY_EPS)
    if cs.is_empty():
        raise ShapeError("empty cross-section")
    return MF.revolve(cs, segments)


def _profile_radius(half: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """r(z) of the outer wall of a half profile (the points with r > 0, assumed monotone in z)."""
    wall = half[half[:, 0] > 0]
    order = np.argsort(wall[:, 1], kind="stable")
    z, r = wall[order, 1], wall[order, 0]
    z, idx = np.unique(z, return_index=True)
    r = r[idx]
    return lambda q: np.interp(q, z, r)


def _curve(z_knots: Sequence[float], r_knots: Sequence[float], n: int) -> np.ndarray:
    """Shape-preserving (PCHIP) wall curve r(z) through knots, sampled at n heights."""
    z_knots = np.asarray(z_knots, float)
    r_knots = np.asarray(r_knots, float)
    if np.any(np.diff(z_knots) <= 0) or np.any(r_knots <= 0):
        raise ShapeError("wall knots must have increasing heights and positive radii")
    z = np.linspace(z_knots[0], z_knots[-1], 40 * n)
    r = PchipInterpolator(z_knots, r_knots)(z)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
    pick = np.searchsorted(arc, np.linspace(0.0, arc[-1], n))
    pick = np.unique(np.clip(pick, 0, len(z) - 1))
    return np.column_stack([r[pick], z[pick]])


# ---------------------------------------------------------------------------------------------------
# 3-D helpers


def to_trimesh(man: MF) -> trimesh.Trimesh:
    """Convert a manifold to a trimesh (vertices merged, checked watertight and outward)."""
    if man.status() != mf.Error.NoError:
        raise ShapeError(f"manifold3d error: {man.status()}")
    mesh = man.to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    out = trimesh.Trimesh(verts, faces, process=True)
    if not (out.is_watertight and out.is_winding_consistent and out.volume > 0):
        raise ShapeError("generated mesh is not a closed outward-wound volume")
    return out


def _handle(
    r_outer: Callable[[np.ndarray], np.ndarray],
    wall: float,
    z_top: float,
    z_bottom: float,
    reach: float,
    thickness: float,
    width: float,
    tube_segments: int = 12,
    arc_segments: int = 60,
) -> MF:
    """A C-shaped handle on the +x side whose ends are buried in the middle of the wall.

    The handle's centreline is the circular arc through the two attachment points (mid-wall at
    heights ``z_top`` and ``z_bottom``) and the point ``reach`` beyond the outer wall at mid height. The
    tube's cross-section is an ellipse, ``thickness`` across in the handle plane and ``width`` along y.
    """
    x_t = float(r_outer(z_top)) - wall / 2
    x_b = float(r_outer(z_bottom)) - wall / 2
    z_c = 0.5 * (z_top + z_bottom)
    x_f = float(r_outer(z_c)) + reach
    # circle through three points (x_t, z_top), (x_b, z_bottom), (x_f, z_c)
    pts = np.array([[x_t, z_top], [x_b, z_bottom], [x_f, z_c]])
    a_mat = 2 * (pts[1:] - pts[0])
    b_vec = np.sum(pts[1:] ** 2, axis=1) - np.sum(pts[0] ** 2)
    cx, cz = np.linalg.solve(a_mat, b_vec)
    rho = float(np.hypot(x_f - cx, z_c - cz))
    theta_t = math.atan2(z_top - cz, x_t - cx)
    theta_b = math.atan2(z_bottom - cz, x_b - cx)
    sweep = math.degrees(theta_t - theta_b)
    if not 90.0 < sweep < 340.0:
        raise ShapeError(f"handle arc sweep {sweep:.1f} deg is implausible")
    tube = CS.circle(1.0, tube_segments).scale((thickness / 2, width / 2)).translate((rho, 0.0))
    segs = max(8, int(round(arc_segments * sweep / 360.0)))
    arc = MF.revolve(tube, segs, sweep).rotate((0.0, 0.0, math.degrees(theta_b)))
    # arc plane XY -> object xz plane; revolution axis Z -> object -y (a proper rotation)
    transform = np.array([[1.0, 0.0, 0.0, cx], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, cz]])
    handle = arc.transform(transform)
    # the ends must stay inside the wall, never poke into the cavity
    verts = np.asarray(handle.to_mesh64().vert_properties)[:, :3]
    radial = np.hypot(verts[:, 0], verts[:, 1])
    inner = r_outer(verts[:, 2]) - wall
    if np.any(radial < inner + 0.25 * wall):
        raise ShapeError("handle end reaches into the cavity; use a thicker wall or a thinner handle")
    if verts[:, 2].min() < 0.003:
        raise ShapeError("handle reaches the table")
    return handle


def _finish(man: MF, open_top: bool, wall: float | None, symmetric: bool) -> Shape:
    mesh = to_trimesh(man)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return Shape(mesh=mesh, open_top=open_top, wall_thickness=wall, symmetric=symmetric)


# ---------------------------------------------------------------------------------------------------
# Closed solids


def can(radius: float, height: float, bead: float = 0.003, recess: float = 0.003) -> Shape:
    """Food or drink can: a cylinder with necked, beaded ends and recessed top and bottom."""
    r, h = radius, height
    half = [
        (0.0, recess + 0.001),
        (r - 0.008, recess),
        (r - 0.006, 0.0),
        (r - 0.0035, 0.0),
        (r - 0.0015, 0.0025),
        (r, 0.008),
        (r, h - 0.008),
        (r - 0.0015, h - bead - 0.0015),
        (r - 0.0012, h),
        (r - 0.0012 - bead, h),
        (r - 0.0022 - bead, h - recess),
        (0.0, h - recess),
    ]
    cs = _round_convex(_mirrored(half), 0.0008)
    return _finish(_revolve(cs), open_top=False, wall=None, symmetric=True)


def bottle(
    radius: float,
    height: float,
    shoulder_z: float,
    shoulder_length: float,
    neck_radius: float,
    cap_radius: float,
    cap_height: float,
    waist: float = 0.0,
    base_round: float = 0.006,
) -> Shape:
    """Bottle: a body (optionally waisted), a smooth shoulder, a neck and a cap; a closed solid."""
    if not (neck_radius < radius and shoulder_z + shoulder_length < height - cap_height):
        raise ShapeError("bottle proportions are inconsistent")
    body_z = np.linspace(0.0, shoulder_z, 7)
    body_r = radius - waist * np.sin(np.pi * body_z / shoulder_z) ** 2
    s = np.linspace(0.0, 1.0, 11)
    sh_r = neck_radius + (radius - neck_radius) * 0.5 * (1 + np.cos(np.pi * s))
    sh_z = shoulder_z + shoulder_length * s
    z_cap = height - cap_height
    half = (
        [(0.0, 0.0)]
        + list(zip(body_r, body_z))
        + list(zip(sh_r[1:], sh_z[1:]))
        + [(neck_radius, z_cap), (cap_radius, z_cap), (cap_radius, height), (0.0, height)]
    )
    cs = _mirrored(half)
    cs = _round_convex_below(cs, base_round, 0.5 * shoulder_z)
    cs = _round_convex(cs, 0.0012)
    cs = _round_concave(cs, 0.0015)
    return _finish(_revolve(cs), open_top=False, wall=None, symmetric=True)


def jar(
    radius: float,
    height: float,
    shoulder_z: float,
    neck_radius: float,
    lid_radius: float,
    lid_height: float,
    belly: float = 0.0,
    base_round: float = 0.005,
) -> Shape:
    """Jar: a (possibly bellied) body, a short rounded shoulder, a neck ring and a screw lid."""
    z_lid = height - lid_height
    if not (neck_radius <= radius and shoulder_z < z_lid - 0.004):
        raise ShapeError("jar proportions are inconsistent")
    body_z = np.linspace(0.0, shoulder_z, 7)
    body_r = radius + belly * np.sin(np.pi * body_z / shoulder_z)
    s = np.linspace(0.0, 1.0, 7)[1:]
    neck_z0 = z_lid - 0.004
    sh_r = neck_radius + (radius - neck_radius) * np.cos(0.5 * np.pi * s)
    sh_z = shoulder_z + (neck_z0 - shoulder_z) * np.sin(0.5 * np.pi * s)
    half = (
        [(0.0, 0.0)]
        + list(zip(body_r, body_z))
        + list(zip(sh_r, sh_z))
        + [(neck_radius, z_lid), (lid_radius, z_lid), (lid_radius, height), (0.0, height)]
    )
    cs = _mirrored(half)
    cs = _round_convex_below(cs, base_round, 0.5 * shoulder_z)
    cs = _round_convex(cs, 0.0015)
    cs = _round_concave(cs, 0.001)
    return _finish(_revolve(cs), open_top=False, wall=None, symmetric=True)


def box(dx: float, dy: float, dz: float, edge_radius: float = 0.0) -> Shape:
    """Rectangular box, long side along x; plain or with rounded edges (hull of corner spheres)."""
    if min(dx, dy, dz) <= 2 * edge_radius:
        raise ShapeError("box edge radius too large")
    if edge_radius <= 0:
        man = MF.cube((dx, dy, dz), True).translate((0.0, 0.0, dz / 2))
    else:
        r = edge_radius
        corners = [
            (sx * (dx / 2 - r), sy * (dy / 2 - r), r + sz * (dz - 2 * r))
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (0, 1)
        ]
        man = MF.batch_hull([MF.sphere(r, 16).translate(c) for c in corners])
    return _finish(man, open_top=False, wall=None, symmetric=False)


# ---------------------------------------------------------------------------------------------------
# Open-top shells


def _wall_profile(knots_z: Sequence[float], knots_r: Sequence[float], n: int) -> np.ndarray:
    wall = _curve(knots_z, knots_r, n)
    height = knots_z[-1]
    return np.vstack([[0.0, 0.0], wall, [0.0, height]])


def container(
    knots_z: Sequence[float],
    knots_r: Sequence[float],
    wall: float,
    base: float,
    base_round: float = 0.003,
    inner_fillet: float = 0.004,
    recess: float = 0.0,
    recess_inset: float = 0.004,
    samples: int = 13,
) -> tuple[mf.CrossSection, Callable[[np.ndarray], np.ndarray]]:
    """Cross-section of an open container whose outer wall passes through (r, z) knots.

    Returns the shell cross-section and the outer radius function r(z) (for attaching handles).
    """
    half = _wall_profile(knots_z, knots_r, samples)
    height = float(knots_z[-1])
    outer = _mirrored(half)
    outer = _round_convex_below(outer, base_round, 0.5 * height)
    shell = _shell(outer, height, wall, base, inner_fillet, rim_round=0.45 * wall)
    if recess > 0:
        if recess > base - 0.002:
            raise ShapeError("base recess deeper than the floor allows")
        r_in = float(knots_r[0]) - recess_inset
        shell = _round_convex(shell - _rect(-r_in, -_BIG, r_in, recess), 0.0008)
    return shell, _profile_radius(half)


def open_container(
    knots_z: Sequence[float],
    knots_r: Sequence[float],
    wall: float,
    base: float,
    base_round: float = 0.003,
    inner_fillet: float = 0.004,
    recess: float = 0.0,
    recess_inset: float = 0.004,
) -> Shape:
    """A rotationally symmetric open-top container (cup, tumbler, bowl, vase)."""
    shell, _ = container(knots_z, knots_r, wall, base, base_round, inner_fillet, recess, recess_inset)
    return _finish(_revolve(shell), open_top=True, wall=wall, symmetric=True)


def handled_container(
    knots_z: Sequence[float],
    knots_r: Sequence[float],
    wall: float,
    base: float,
    handle_top: float,
    handle_bottom: float,
    handle_reach: float,
    handle_thickness: float,
    handle_width: float,
    base_round: float = 0.003,
    inner_fillet: float = 0.004,
    recess: float = 0.0,
    recess_inset: float = 0.004,
    spout: float = 0.0,
) -> Shape:
    """An open container with a handle on +x (mug, pitcher) and an optional pulled spout on -x."""
    shell, r_outer = container(knots_z, knots_r, wall, base, base_round, inner_fillet, recess, recess_inset)
    body = _revolve(shell)
    height = float(knots_z[-1])
    if spout > 0:
        z0 = 0.75 * height

        def pull(v: np.ndarray) -> np.ndarray:
            v = np.array(v, dtype=np.float64, copy=True)
            t = np.clip((v[:, 2] - z0) / (height - z0), 0.0, 1.0) ** 2
            phi = np.arctan2(v[:, 1], v[:, 0])
            lobe = np.clip(-np.cos(phi), 0.0, 1.0) ** 6
            v[:, 0] -= spout * t * lobe
            return v

        body = body.warp_batch(pull)
    handle = _handle(r_outer, wall, handle_top, handle_bottom, handle_reach, handle_thickness, handle_width)
    return _finish(body + handle, open_top=True, wall=wall, symmetric=False)


def wine_glass(
    foot_radius: float,
    foot_thickness: float,
    stem_radius: float,
    stem_height: float,
    bowl_radius: float,
    bowl_depth: float,
    rim_fraction: float,
    wall: float = 0.003,
) -> Shape:
    """Wine glass: foot disc, stem and an elliptical bowl cut above its equator (a hollow shell).

    The bowl's outer surface is an ellipse of semi-axes (``bowl_radius``, b) whose bottom sits on top of
    the stem; the rim is at ``rim_fraction`` * b above the ellipse's equator (0 gives a coupe, ~0.6 a
    tulip), so the bowl is ``bowl_depth`` = b * (1 + rim_fraction) deep.
    """
    if not 0.0 <= rim_fraction < 0.9:
        raise ShapeError("rim_fraction must lie in [0, 0.9)")
    b = bowl_depth / (1.0 + rim_fraction)
    z_bowl = foot_thickness + stem_height
    zc = z_bowl + b
    height = zc + rim_fraction * b
    bowl = _ellipse(bowl_radius, b, zc, 40) ^ _rect(-_BIG, -_BIG, _BIG, height)
    foot_edge = 0.4 * foot_thickness
    foot = _mirrored(
        [
            (0.0, 0.0),
            (foot_radius, 0.0),
            (foot_radius, foot_edge),
            (stem_radius + 0.006, foot_thickness),
            (0.0, foot_thickness),
        ]
    )
    stem = _rect(-stem_radius, 0.0, stem_radius, z_bowl + 0.25 * b)
    outer = _round_concave(foot + stem + bowl, 0.004)
    r_top = _top_half_width(bowl, height)
    cavity = (bowl + _rect(-r_top, height, r_top, height + _BIG)).offset(
        -wall, mf.JoinType.Round, 2.0, FILLET_SEGMENTS
    )
    shell = _round_convex(outer - cavity, 0.45 * wall)
    return _finish(_revolve(shell), open_top=True, wall=wall, symmetric=True)
