"""Cluster-based grasp planning (paper Sec. IV-D, after Hsiao et al. 2010).

The cluster representation r_c is the segmented point cluster itself. This planner needs no model
database and no recognition: it proposes grasps from the cluster's geometry and scores any grasp with
the same geometric heuristics (``C(s|g, r_c)``), so the combiner can cross-evaluate proposals of the
other representations.

Candidates (the PR2's published geometry), in the principal bounding box frame B of the cluster (:class:`Cluster`):

* **overhead** grasps (approach straight down the table normal), closing along either axis of the box,
  at positions stepped every 2 cm along the other axis;
* **side** grasps for clusters taller than 5 cm: approaching horizontally through the box's vertical
  axis, at heights stepped every 2 cm, from several azimuths around the direction from the robot's
  right shoulder to the object and along the box axes that face the robot;
* up to 40 overhead grasps centred on the **highest points** (one per 1 cm cell), closing radially
  (pinching a rim or a thin top).

Each candidate starts clear of the cluster and **advances** along its approach axis in 5 mm steps
until the palm or a finger would hit points (or the fingertips the table). The advance is exact and
vectorised: a point at depth x (grasp frame, start pose) inside a box's y-z cross-section is inside
that box for advances in (x - x_hi, x - x_lo), so one pass over the (grasp, point) pairs gives the
collision count at every step.

A grasp is **rejected** with fewer than 15 points between the fingers, with points in the palm or the
fingers, with the table in the way, or when the object is wider than the opening: the fingers ran
into it before enclosing 15 points, or (for a horizontal approach) it widens beyond the opening just
past the fingertips, as at a corner of a large box. Candidates the fingers cannot enclose at the
default opening (8.6 cm) are retried at the maximum (9 cm). Accepted grasps are **scored**
(:class:`ScoreWeights`, on the original's scale: ~50 fair, 200+ very good):

* rewards: points between the fingers (up to 100), an overhead approach, room to spare in the
  opening, the object extending past the fingers on both sides across their width (not grasping at
  an edge), alignment of the closing axis with the box (for elongated footprints);
* penalties: the gap between the palm and the object, the object's lateral offset between the
  fingers, the horizontal distance from the box's centre axis, an object that widens beyond the
  opening just ahead of the fingertips (a tapering part squeezed out), and every colliding point.

The raw score maps to a success probability through the calibration curve
(``models/calibration/cluster.json``, :func:`drake_grasp.curves.load_cluster_calibration`; fitted by
:func:`drake_grasp.calibration.cluster.run_cluster_calibration`); without one, the original's sigmoid
centred at 50 (0.95 at 200) is used.

Pure functions: :func:`plan_cluster_grasps`, :func:`plan_segmentation`, :func:`score_on_cluster`,
:func:`evaluate_on_cluster`, :func:`cluster_evaluator`. The Drake system is
:class:`drake_grasp.planning.systems.ClusterGraspPlanner`; drawing:
:func:`drake_grasp.grasp_drawing.draw_grasps`; the calibration: :mod:`drake_grasp.calibration.cluster`.

Conventions: world frame W (z up), grasp frame G (+x approach, +y closing, origin midway between
the pads; docs/core.md); poses are (N, 4, 4) arrays.
"""

from __future__ import annotations

import dataclasses as dc
import functools
import math
import time
from typing import Callable, Mapping

import numpy as np

from drake_grasp.execution import robot as pr2
from drake_grasp.core import GraspSet, merge_near_duplicates
from drake_grasp.curves import ScoreCalibration, load_cluster_calibration
from drake_grasp.planning._cluster_kernel import advance_counts, fixed_pose_counts
from drake_grasp.perception.segmentation import Cluster, SegmentationResult, TablePlane

# ---------------------------------------------------------------------------------------------------
# Gripper geometry in G (from robot.py; nothing duplicated)

#: Palm front face (x in G): the deepest the object can go into the hand.
PALM_FACE_X = pr2.PALM_BOX_G[0][1]
#: Extent of the fingers along the approach axis (x in G); the fingertips are at the upper bound.
FINGER_X = pr2.FINGER_X_G
#: Lowest point of a side grasp's palm below G (the palm box's half height).
PALM_HALF_Z = pr2.PALM_BOX_G[2][1]

#: Version of the candidate generation and score; bump on any change that alters raw scores (the
#: calibration data are keyed by it).
SCORE_VERSION = 1

#: Candidate kinds (``ClusterPlan.kinds`` holds the names).
OVERHEAD, SIDE, HIGH_POINT, GIVEN = "overhead", "side", "high_point", "given"
_KIND_NAMES = (OVERHEAD, SIDE, HIGH_POINT, GIVEN)

#: Per-candidate outcome codes of :func:`score_on_cluster`.
OK, REJECT_TABLE, REJECT_COLLISION, REJECT_WIDE, REJECT_FEW_POINTS = 0, 1, 2, 3, 4
REJECT_NAMES = {
    OK: "ok",
    REJECT_TABLE: "table in the way",
    REJECT_COLLISION: "points in the palm or fingers",
    REJECT_WIDE: "object wider than the opening",
    REJECT_FEW_POINTS: "too few points between the fingers",
}

#: Reasons for an empty plan (prefixes; a detail follows after a colon).
REASON_NO_CLUSTER = "no cluster"
REASON_TOO_FEW_POINTS = "cluster too small"
REASON_TOO_FLAT = "cluster too flat"
REASON_TOO_WIDE = "object wider than the gripper opening in every direction"
REASON_NO_GRASP = "no candidate grasp passed the checks"

# How the advance stopped (internal).
_STOP_END, _STOP_PALM, _STOP_FINGER, _STOP_TABLE = 0, 1, 2, 3


@dc.dataclass(frozen=True)
class ScoreWeights:
    """Weights of the cluster-grasp score (the original's heuristics; units in the names).

    The scale follows the original: a fair grasp scores about 50 and a very good one 200 or more.
    """

    per_point: float = 1.0  # per point between the fingers ...
    point_cap: int = 100  # ... counted up to this many
    overhead: float = 40.0  # times cos(angle between the approach and straight down), if positive
    fit: float = 30.0  # room to spare in the opening: full reward at fit_margin per side
    fit_margin: float = 0.01
    #: Not at an edge: the object extends beyond G on both sides along z_G (across the fingers' width)
    #: by at least the fingers' half width plus edge_margin for the full reward.
    edge: float = 40.0
    edge_margin: float = 0.015
    #: Alignment with the box: times cos(2 * angle to the nearest box axis) ** alignment_power, for a
    #: footprint at least 1 + elongation long as wide; rounder footprints (whose box axes mean little)
    #: get the full reward in proportion.
    alignment: float = 30.0
    alignment_power: float = 4.0
    elongation: float = 0.2
    #: The object is wider than the opening just ahead of the fingertips (the advance stopped on it,
    #: or points lie there outside the fingers): the pads would squeeze a tapering part.
    widens_ahead: float = 40.0
    palm_per_mm: float = 1.0  # gap between the palm and the object beyond palm_free ...
    palm_free: float = 0.005
    palm_cap: float = 40.0  # ... at most this much penalty
    side_per_mm: float = 1.0  # lateral offset of the object between the fingers
    side_cap: float = 30.0
    centre_per_mm: float = 1.0  # horizontal distance from the box's centre axis beyond centre_free
    centre_free: float = 0.01
    centre_cap: float = 60.0
    per_colliding_point: float = 10.0  # every point in the palm or fingers


@dc.dataclass(frozen=True)
class ClusterPlannerParams:
    """Parameters of the cluster planner (the original implementation's where it had one)."""

    step: float = 0.005  # advance step along the approach
    min_points_between: int = 15
    max_colliding_points: int = 0  # points tolerated in the palm and fingers (each is penalised)
    table_clearance: float = 0.008  # lowest gripper point above the table (the IK keeps 5 mm)
    start_clearance: float = 0.01  # candidates start this far clear of the cluster
    min_cluster_height: float = 0.015  # flatter clusters cannot be held above the table
    overhead_step: float = 0.02
    side_min_height: float = 0.05  # side grasps only for clusters taller than this
    side_height_step: float = 0.02
    side_top_margin: float = 0.01  # highest side grasp: this far below the top
    side_azimuths_deg: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0)
    box_axis_max_angle_deg: float = 75.0  # box-axis approaches this close to the robot-facing one
    duplicate_azimuth_deg: float = 7.5
    #: Side approaches fan out around the direction from here to the object: the PR2's right
    #: shoulder pan joint in W = base footprint (PR2 geometry: (-0.05, -0.188)).
    shoulder_xy: tuple[float, float] = (pr2.p_BT_TORSO_DOWN[0], -0.188)
    max_high_points: int = 40
    high_point_band: float = 0.02  # high points are within this of the top
    high_point_cell: float = 0.01  # at most one high point per cell of this size
    #: Openings tried, narrowest first: a candidate the fingers cannot enclose is retried wider.
    openings: tuple[float, ...] = (pr2.DEFAULT_OPEN, pr2.MAX_OPENING)
    #: The execution opens the gripper to width + this (ik_filter.IkParams.opening_margin), so the
    #: reported width is the checked opening minus it.
    opening_margin: float = 0.01
    duplicate_distance: float = 0.005
    duplicate_angle_deg: float = 10.0
    max_grasps: int = 100
    #: Explicit evaluation with ``advance=True`` searches this far back and forth along the approach.
    evaluation_backoff: float = 0.02
    #: Looking this far past the fingertips for the object widening beyond the opening: a horizontal
    #: approach is then rejected (a corner or a chord of something too wide), an overhead one penalised
    #: (holding a neck above a wider body is fine).
    ahead_lookahead: float = 0.03
    ahead_min_points: int = 3
    #: Approaches within this angle of straight down count as overhead for that test.
    overhead_angle_deg: float = 45.0
    weights: ScoreWeights = ScoreWeights()


# ---------------------------------------------------------------------------------------------------
# Results


@dc.dataclass(frozen=True)
class GraspScores:
    """Per-grasp results of :func:`score_on_cluster` (all arrays (N,), aligned with the input).

    Attributes
    ----------
    X_WG : (N, 4, 4) poses after the advance (the input poses if there was none).
    score : raw score (``-inf`` where rejected).
    confidence : calibrated probability (0 where rejected).
    outcome : ``OK`` or a ``REJECT_*`` code (names in :data:`REJECT_NAMES`).
    opening : opening the checks used (m).
    width : width to execute with (``opening - opening_margin``).
    section_width : extent of the points between the fingers along the closing axis (m).
    n_between, n_colliding : points between the fingers, and in the palm or fingers.
    advance : distance advanced along the approach from the start pose (m).
    terms : score terms by name, (N,) each.
    """

    X_WG: np.ndarray
    score: np.ndarray
    confidence: np.ndarray
    outcome: np.ndarray
    opening: np.ndarray
    width: np.ndarray
    section_width: np.ndarray
    n_between: np.ndarray
    n_colliding: np.ndarray
    advance: np.ndarray
    terms: dict

    @property
    def ok(self) -> np.ndarray:
        return self.outcome == OK

    def __len__(self) -> int:
        return len(self.score)


@dc.dataclass(frozen=True)
class ClusterPlan:
    """Output of :func:`plan_cluster_grasps`.

    Attributes
    ----------
    grasps : GraspSet, sorted by confidence (``source="cluster"``); empty when none passed.
    raw_scores, kinds, section_width : (N,) aligned with ``grasps``.
    reason : why there is no grasp ("" when there is one).
    n_candidates : candidates generated (all openings counted once).
    rejections : candidates rejected, by reason name.
    plan_s : wall time (s).
    """

    grasps: GraspSet
    raw_scores: np.ndarray
    kinds: np.ndarray
    section_width: np.ndarray
    reason: str = ""
    n_candidates: int = 0
    rejections: Mapping[str, int] = dc.field(default_factory=dict)
    plan_s: float = 0.0

    @property
    def ok(self) -> bool:
        return len(self.grasps) > 0

    @staticmethod
    def empty(reason: str, n_candidates: int = 0, rejections=None, plan_s: float = 0.0) -> "ClusterPlan":
        return ClusterPlan(GraspSet.empty(), np.zeros(0), np.zeros(0, "<U10"), np.zeros(0), reason,
                           n_candidates, dict(rejections or {}), plan_s)


# ---------------------------------------------------------------------------------------------------
# Candidates


@dc.dataclass
class _Candidates:
    """Start poses: rotations R (K, 3, 3) (columns = G's axes in W), start origins p0 (K, 3), how far
    each may advance (K,), kind indices (K,)."""

    R: np.ndarray
    p0: np.ndarray
    travel: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.p0)

    @staticmethod
    def concatenate(parts: list["_Candidates"]) -> "_Candidates":
        parts = [p for p in parts if len(p)]
        if not parts:
            return _Candidates(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))
        return _Candidates(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("R", "p0", "travel", "kind")))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frames(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations with columns x, y (orthogonalised), z = x cross y."""
    x = _unit(np.atleast_2d(x))
    y = np.atleast_2d(y)
    y = _unit(y - np.sum(y * x, axis=1, keepdims=True) * x)
    return np.stack([x, y, np.cross(x, y)], axis=2)


def _symmetric_steps(half_length: float, step: float) -> np.ndarray:
    """0, +-step, +-2 step, ... within +-half_length (0 always included), in increasing |t|."""
    n = int(math.floor(max(half_length, 0.0) / step + 1e-9))
    t = [0.0]
    for i in range(1, n + 1):
        t += [i * step, -i * step]
    return np.array(t)


def generate_candidates(cluster: Cluster, table: TablePlane,
                        params: ClusterPlannerParams = ClusterPlannerParams()) -> _Candidates:
    """The start poses of the planner's candidate grasps for one cluster (see the module docstring).

    Parameters
    ----------
    cluster : the segmented cluster (world frame).
    table : its table plane.
    params : planner parameters.

    Returns
    -------
    _Candidates with K start poses, each clear of the cluster, and how far each may advance.
    """
    P = np.asarray(cluster.points, float)
    n = np.asarray(table.normal, float)
    X_WB = np.asarray(cluster.X_WB, float)
    o_B, ex, ey = X_WB[:3, 3], X_WB[:3, 0], X_WB[:3, 1]
    heights = table.height_above(P)
    top = float(heights.max())
    a, b, _ = (float(v) for v in cluster.extents)
    tip = FINGER_X[1]
    parts = []

    # Overhead, aligned with each box axis, stepped along the other one. The fingertips start above
    # the top; the advance may take them down to the table.
    start_h = top + tip + params.start_clearance
    down = np.broadcast_to(-n, (1, 3))
    for closing, along, length in ((ey, ex, a), (ex, ey, b)):
        t = _symmetric_steps(length / 2 - params.overhead_step / 4, params.overhead_step)
        p0 = o_B + t[:, None] * along + start_h * n
        R = np.repeat(_frames(down, closing[None]), len(t), axis=0)
        parts.append(_Candidates(R, p0, np.full(len(t), start_h), np.zeros(len(t), int)))

    # Side grasps: horizontal approaches through the box's vertical axis.
    if top > params.side_min_height:
        z_lo = params.table_clearance + PALM_HALF_Z
        z_hi = top - params.side_top_margin
        zs = np.arange(z_lo, z_hi + 1e-9, params.side_height_step) if z_hi >= z_lo else np.zeros(0)
        if len(zs):
            dirs = _side_directions(o_B, ex, ey, n, params)
            # Start with the fingertips outside the cluster's extent towards the gripper.
            rel = P - o_B
            R_list, p_list, travel = [], [], []
            for d in dirs:
                along = rel @ d
                back, front = max(float(-along.min()), 0.0), max(float(along.max()), 0.0)
                start = back + tip + params.start_clearance
                R = _frames(d[None], np.cross(n, d)[None])[0]
                for z in zs:
                    R_list.append(R)
                    p_list.append(o_B + z * n - start * d)
                    travel.append(start + front)
            k = len(p_list)
            parts.append(_Candidates(np.array(R_list), np.array(p_list), np.array(travel), np.ones(k, int)))

    # Highest points: one per cell among the points near the top, overhead, closing radially about
    # the centre of that band (a rim's axis even when a handle shifts the box).
    band = P[heights >= top - params.high_point_band]
    if len(band) and params.max_high_points > 0:
        cells = np.floor((band - o_B) @ np.column_stack([ex, ey]) / params.high_point_cell).astype(np.int64)
        h_band = table.height_above(band)
        order = np.lexsort((band[:, 1], band[:, 0], -h_band))  # highest first, ties by position
        _, first = np.unique(cells[order], axis=0, return_index=True)
        picks = order[np.sort(first)][: params.max_high_points]  # highest cells first
        pts = band[picks]
        centre = band.mean(axis=0)
        radial = (pts - centre) - np.outer((pts - centre) @ n, n)
        r_norm = np.linalg.norm(radial, axis=1)
        radial = np.where(r_norm[:, None] > 1e-3, radial / np.maximum(r_norm, 1e-12)[:, None], ey)
        p0 = pts - np.outer(table.height_above(pts), n) + start_h * n
        R = _frames(np.broadcast_to(-n, radial.shape), radial)
        parts.append(_Candidates(R, p0, np.full(len(pts), start_h), np.full(len(pts), 2)))
    return _Candidates.concatenate(parts)


def _side_directions(o_B, ex, ey, n, params) -> np.ndarray:
    """Horizontal approach directions (M, 3): fanned around the shoulder-to-object direction, then the
    box axes within ``box_axis_max_angle_deg`` of it; near-duplicates dropped."""
    base = np.array([o_B[0] - params.shoulder_xy[0], o_B[1] - params.shoulder_xy[1], 0.0])
    base = base - (base @ n) * n
    base = _unit(base) if np.linalg.norm(base) > 1e-9 else _unit(ex - (ex @ n) * n)
    side = np.cross(n, base)
    dirs = [math.cos(math.radians(t)) * base + math.sin(math.radians(t)) * side for t in params.side_azimuths_deg]
    cos_max = math.cos(math.radians(params.box_axis_max_angle_deg))
    for axis in (ex, -ex, ey, -ey):
        if axis @ base >= cos_max:
            dirs.append(axis)
    kept = []
    cos_dup = math.cos(math.radians(params.duplicate_azimuth_deg))
    for d in dirs:
        if all(d @ k < cos_dup for k in kept):
            kept.append(d)
    return np.array(kept)


# ---------------------------------------------------------------------------------------------------
# The geometric test and the score (vectorised over grasps)


def _check_symmetric_boxes() -> float:
    """The palm's half width; the vectorised tests rely on boxes symmetric about y = 0 and z = 0."""
    (_, lo_p, hi_p), (_, lo_l, hi_l), (_, lo_r, hi_r) = pr2.gripper_boxes(0.0)
    assert np.allclose(lo_p[1:], -hi_p[1:]) and np.allclose(lo_l[2], -hi_l[2])
    assert np.allclose([lo_r[1], hi_r[1]], [-hi_l[1], -lo_l[1]]) and np.isclose(hi_l[1] - lo_l[1], pr2.FINGER_THICKNESS)
    assert np.isclose(hi_l[2], pr2.FINGER_HALF_Z) and np.allclose([lo_l[0], hi_l[0]], FINGER_X)
    return float(hi_p[1])


_PALM_HALF_Y = _check_symmetric_boxes()


def _box_corners_G(opening: np.ndarray) -> np.ndarray:
    """(K, 24, 3) corners of the three gripper boxes in G for each opening (K,)."""
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1  # (8, 3): which bound per axis
    corners, finger_sign = [], []
    for name, lo, hi in pr2.gripper_boxes(0.0):
        corners.append(np.where(bits == 1, hi, lo))
        finger_sign += [{"left_finger": 1.0, "right_finger": -1.0}.get(name, 0.0)] * 8
    base = np.concatenate(corners)  # (24, 3) at opening 0; the fingers move out by opening / 2
    out = np.repeat(base[None], len(opening), axis=0)
    out[:, :, 1] += np.asarray(finger_sign)[None, :] * (np.asarray(opening, float)[:, None] / 2)
    return out


#: OpenBLAS runs a matrix product single-threaded below this many multiply-adds (M * N * K); the
#: projections are chunked under it, since on a shared machine threads contend and slow it down.
_BLAS_SINGLE_THREAD_MNK = 262144


def _score_candidates(points: np.ndarray, table: TablePlane, centre_W: np.ndarray, box_axes: np.ndarray,
                      extents: np.ndarray, cand: _Candidates, opening: np.ndarray,
                      params: ClusterPlannerParams) -> dict:
    """Advance each candidate and score it at its final pose.

    Parameters
    ----------
    points : (N, 3) cluster points (W).
    table : the table plane.
    centre_W : (3,) a point on the box's vertical centre axis.
    box_axes : (2, 3) the box's horizontal axes (W).
    extents : (3,) the box's size (a >= b, h).
    cand : K start poses and travels.
    opening : (K,) gripper opening of each candidate.

    Returns
    -------
    dict of (K,) arrays: ``advance``, ``outcome``, ``score``, ``n_between``, ``n_colliding``,
    ``section_width``, ``stop``, ``p_final`` and the score terms.
    """
    K, step = len(cand), params.step
    R, p0 = cand.R, cand.p0
    M = np.floor(np.maximum(cand.travel, 0.0) / step + 1e-9).astype(np.int64)
    table_start, j_limit = _table_steps(table, R, p0, opening, M, params)
    # The advance and the points at the final pose, over (grasp, point) pairs in one compiled pass per
    # grasp (see _cluster_kernel.advance_counts).
    Pc, offsets, half_open, y_reach, edge_window, z_reach = _pass_inputs(points, R, p0, opening, params)
    j_eval, stop, start_collision, *counts = advance_counts(
        Pc, np.ascontiguousarray(R, dtype=float), offsets, half_open, y_reach, np.ascontiguousarray(M, dtype=np.int64),
        np.ascontiguousarray(j_limit, dtype=np.int64), float(step), int(params.max_colliding_points),
        float(_PALM_HALF_Y), float(PALM_HALF_Z), tuple(map(float, pr2.PALM_BOX_G[0])), float(pr2.FINGER_HALF_Z),
        float(pr2.FINGER_THICKNESS), (float(FINGER_X[0]), float(FINGER_X[1])), float(z_reach), float(edge_window),
        float(params.ahead_lookahead))
    s = j_eval * step
    outcome, score, terms, p_final, section = _judge(R, p0, opening, s, stop, start_collision, table_start, j_limit,
                                                     counts, table, centre_W, box_axes, extents, params)
    return dict(advance=s, outcome=outcome, score=score, n_between=counts[1], n_colliding=counts[0],
                section_width=section, stop=stop, p_final=p_final, terms=terms)


def _table_steps(table: TablePlane, R: np.ndarray, p0: np.ndarray, opening: np.ndarray, M: np.ndarray,
                 params: ClusterPlannerParams) -> tuple[np.ndarray, np.ndarray]:
    """(K,) whether each gripper starts too close to the table, and the last step (of M) its lowest corner
    stays clear of it (-1: none): the lowest corner rises or sinks linearly with the advance."""
    n = np.asarray(table.normal, float)
    corners = _box_corners_G(opening)  # (K, 24, 3)
    h_corner = corners @ (R.transpose(0, 2, 1) @ n)[:, :, None]  # (K, 24, 1): heights above p0
    h_corner = h_corner[:, :, 0] + (table.height_above(p0))[:, None]
    h0 = h_corner.min(axis=1)
    rate = R[:, :, 0] @ n
    table_start = h0 < params.table_clearance - 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        j_table = np.where(rate < -1e-12, np.floor((h0 - params.table_clearance) / (-rate * params.step) + 1e-9),
                           np.inf)
    j_limit = np.minimum(M, np.where(np.isfinite(j_table), np.maximum(j_table, -1), M)).astype(np.int64)
    return table_start, j_limit


def _pass_inputs(points: np.ndarray, R: np.ndarray, p0: np.ndarray, opening: np.ndarray,
                 params: ClusterPlannerParams):
    """The compiled passes' point and grasp arguments: the points (N, 3) and the grasp origins' offsets
    (K, 3) along the grasps' axes, both relative to the points' mean (small magnitudes, for accuracy); half
    the openings; the y reach (the palm's half width or the finger's outer face); the edge slab's and the
    region's half heights."""
    P = np.asarray(points, float)
    ref = P.mean(axis=0) if len(P) else np.zeros(3)
    half_open = np.ascontiguousarray(opening / 2, dtype=float)
    y_reach = np.ascontiguousarray(np.maximum(_PALM_HALF_Y, half_open + pr2.FINGER_THICKNESS), dtype=float)
    edge_window = pr2.FINGER_HALF_Z + params.weights.edge_margin + 0.01  # how far along z_G the edge test looks
    z_reach = max(PALM_HALF_Z, pr2.FINGER_HALF_Z, edge_window)
    offsets = np.ascontiguousarray(np.einsum("kji,kj->ki", R, p0 - ref))
    return np.ascontiguousarray(P - ref), offsets, half_open, y_reach, edge_window, z_reach


def _judge(R, p0, opening, s, stop, start_collision, table_start, j_limit, counts, table: TablePlane,
           centre_W, box_axes, extents, params: ClusterPlannerParams):
    """Outcome and score of each grasp at its final pose p0 + s x_G from the compiled pass's counts
    (n_colliding, n_between, n_ahead, y_min, y_max, x_min, z_lo, z_hi): (outcome, score (-inf unless OK),
    terms, p_final, section width)."""
    n_colliding, n_between, n_ahead, y_min, y_max, x_min, z_lo, z_hi = counts
    K, w = len(p0), params.weights
    n = np.asarray(table.normal, float)
    x_G, y_G = R[:, :, 0], R[:, :, 1]
    has = n_between > 0
    section = y_max - y_min
    # The object's extent along z_G on either side of G, in the slab the fingers close on.
    edge_extent = np.minimum(z_hi, -z_lo)
    # Points just past the fingertips and outside the opening: the object widens beyond it ahead.
    widens = n_ahead >= params.ahead_min_points
    overhead = -(x_G @ n) >= math.cos(math.radians(params.overhead_angle_deg))

    p_final = p0 + s[:, None] * x_G
    terms = {}
    terms["points"] = w.per_point * np.minimum(n_between, w.point_cap)
    terms["overhead"] = w.overhead * np.clip(-(x_G @ n), 0.0, 1.0)
    clearance = np.where(has, (opening - section) / 2, 0.0)
    terms["fit"] = w.fit * np.clip(clearance / w.fit_margin, 0.0, 1.0)
    terms["edge"] = w.edge * np.clip(edge_extent / (pr2.FINGER_HALF_Z + w.edge_margin), 0.0, 1.0)
    # Alignment of the closing axis (or, if it is nearly vertical, the approach) with the box axes.
    def horizontal(v):
        return v - np.outer(v @ n, n)
    y_h, x_h = horizontal(y_G), horizontal(x_G)
    use_y = np.linalg.norm(y_h, axis=1) >= 0.5
    v = np.where(use_y[:, None], y_h, x_h)
    v_norm = np.linalg.norm(v, axis=1)
    c1, c2 = np.abs(v @ box_axes[0]), np.abs(v @ box_axes[1])
    cos_d = np.where(v_norm > 1e-9, np.maximum(c1, c2) / np.maximum(v_norm, 1e-12), 1.0)
    aligned = np.clip(2 * cos_d**2 - 1, 0.0, 1.0) ** w.alignment_power  # cos(2 * angle) ** power
    a, b = float(extents[0]), float(extents[1])
    e = float(np.clip((a - b) / max(w.elongation * a, 1e-9), 0.0, 1.0))
    terms["alignment"] = w.alignment * (e * aligned + (1.0 - e))
    palm_gap = np.where(has, x_min - PALM_FACE_X, 0.0)
    terms["palm"] = -np.minimum(w.palm_per_mm * 1000 * np.maximum(palm_gap - w.palm_free, 0.0), w.palm_cap)
    side_offset = np.where(has, np.abs(y_max + y_min) / 2, 0.0)
    terms["side"] = -np.minimum(w.side_per_mm * 1000 * side_offset, w.side_cap)
    d_centre = np.linalg.norm(horizontal(p_final - centre_W), axis=1)
    terms["centre"] = -np.minimum(w.centre_per_mm * 1000 * np.maximum(d_centre - w.centre_free, 0.0), w.centre_cap)
    terms["widens_ahead"] = -w.widens_ahead * ((stop == _STOP_FINGER) | widens)
    terms["collisions"] = -w.per_colliding_point * n_colliding
    score = sum(terms.values())

    outcome = np.full(K, OK)
    few = n_between < params.min_points_between
    outcome[few] = REJECT_FEW_POINTS
    outcome[few & (stop == _STOP_FINGER)] = REJECT_WIDE
    outcome[widens & ~overhead] = REJECT_WIDE
    outcome[n_colliding > params.max_colliding_points] = REJECT_COLLISION
    outcome[start_collision] = REJECT_COLLISION
    outcome[table_start | (j_limit < 0)] = REJECT_TABLE
    return outcome, np.where(outcome == OK, score, -np.inf), terms, p_final, section


def _check_cluster(cluster: Cluster, table: TablePlane | None, params: ClusterPlannerParams) -> str:
    """Why a cluster cannot be grasped at all (before any candidate), or ""."""
    if table is None or cluster is None:
        return f"{REASON_NO_CLUSTER}: no table plane or cluster"
    n_pts = len(cluster.points)
    if n_pts < params.min_points_between:
        return (f"{REASON_TOO_FEW_POINTS}: {n_pts} points, fewer than the {params.min_points_between} a "
                "grasp needs between the fingers")
    h = float(table.height_above(np.asarray(cluster.points, float)).max())
    if h < params.min_cluster_height:
        return (f"{REASON_TOO_FLAT}: its top is {100 * h:.1f} cm above the table, below the "
                f"{100 * params.min_cluster_height:.1f} cm the fingertips need")
    return ""


def _box_geometry(cluster: Cluster, table: TablePlane):
    X_WB = np.asarray(cluster.X_WB, float)
    return X_WB[:3, 3], np.stack([X_WB[:3, 0], X_WB[:3, 1]])


def _poses(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    X = np.tile(np.eye(4), (len(p), 1, 1))
    X[:, :3, :3] = R
    X[:, :3, 3] = p
    return X


def _score_with_openings(points, table, centre, axes, extents, cand: _Candidates, params: ClusterPlannerParams,
                         opening0: np.ndarray | None = None) -> tuple[dict, np.ndarray]:
    """Score at the first opening; retry wider those the fingers could not enclose. Returns the merged
    result dict and the opening of each candidate."""
    K = len(cand)
    openings = list(params.openings)
    opening = np.full(K, openings[0]) if opening0 is None else np.asarray(opening0, float).copy()
    res = _score_candidates(points, table, centre, axes, extents, cand, opening, params)
    for o in openings[1:]:
        retry = np.flatnonzero((res["outcome"] == REJECT_WIDE) & (opening < o - 1e-12))
        if not len(retry):
            break
        sub = _Candidates(cand.R[retry], cand.p0[retry], cand.travel[retry], cand.kind[retry])
        wide = _score_candidates(points, table, centre, axes, extents, sub, np.full(len(retry), o), params)
        better = wide["outcome"] == OK
        idx = retry[better]
        opening[idx] = o
        for key, val in wide.items():
            if key == "terms":
                for t, arr in val.items():
                    res["terms"][t][idx] = arr[better]
            else:
                res[key][idx] = val[better]
    return res, opening


def plan_cluster_grasps(cluster: Cluster, table: TablePlane,
                        params: ClusterPlannerParams = ClusterPlannerParams(),
                        calibration: ScoreCalibration | None = None) -> ClusterPlan:
    """Plan grasps on one point cluster.

    Parameters
    ----------
    cluster : Cluster
        Segmented points (world frame) with their principal bounding box.
    table : TablePlane
        The table the cluster stands on.
    params : ClusterPlannerParams
    calibration : ScoreCalibration, optional
        Raw score -> confidence; default :func:`load_calibration`.

    Returns
    -------
    ClusterPlan
        Grasps sorted by confidence (near-duplicates merged, at most ``params.max_grasps``) with
        ``source="cluster"``, their raw scores, kinds and section widths; empty with a ``reason`` when
        nothing passed (too few points, too flat, wider than the opening in every direction, ...).
    """
    start = time.perf_counter()
    why = _check_cluster(cluster, table, params)
    if why:
        return ClusterPlan.empty(why, plan_s=time.perf_counter() - start)
    calibration = calibration if calibration is not None else load_cluster_calibration()
    cand = generate_candidates(cluster, table, params)
    centre, axes = _box_geometry(cluster, table)
    res, opening = _score_with_openings(np.asarray(cluster.points, float), table, centre, axes, cluster.extents, cand, params)
    outcome = res["outcome"]
    counts = {REJECT_NAMES[c]: int(np.sum(outcome == c)) for c in REJECT_NAMES if c != OK and np.any(outcome == c)}
    ok = np.flatnonzero(outcome == OK)
    if not len(ok):
        return ClusterPlan.empty(_no_grasp_reason(cluster, counts, len(cand), params), len(cand), counts,
                                 time.perf_counter() - start)
    X = _poses(cand.R[ok], res["p_final"][ok])
    raw = res["score"][ok]
    width = opening[ok] - params.opening_margin
    conf = calibration.probability(raw)
    grasps = GraspSet(X, width, conf, "cluster")
    # Sort by raw score (ties: candidate order), then merge near-duplicates keeping the best.
    order = np.argsort(-raw, kind="stable")
    grasps = grasps[order]
    # merge_near_duplicates ranks by confidence; rank by raw score instead so saturated confidences
    # still keep the better grasp.
    keep = merge_near_duplicates(grasps.with_confidence(raw[order]), params.duplicate_distance,
                                 math.radians(params.duplicate_angle_deg), params.max_grasps)
    sel = order[keep]
    return ClusterPlan(
        grasps=grasps[keep], raw_scores=raw[sel], kinds=np.array([_KIND_NAMES[k] for k in cand.kind[ok][sel]]),
        section_width=res["section_width"][ok][sel], reason="", n_candidates=len(cand), rejections=counts,
        plan_s=time.perf_counter() - start,
    )


def _no_grasp_reason(cluster: Cluster, counts: dict, n_candidates: int, params: ClusterPlannerParams) -> str:
    a, b, h = (float(v) for v in cluster.extents)
    widest = max(params.openings)
    summary = ", ".join(f"{v} {k}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
    wide = counts.get(REJECT_NAMES[REJECT_WIDE], 0)
    if b > widest and wide >= max(counts.values()):
        return (f"{REASON_TOO_WIDE}: footprint {100 * a:.1f} x {100 * b:.1f} cm, opening at most "
                f"{100 * widest:.1f} cm ({summary} of {n_candidates} candidates)")
    return f"{REASON_NO_GRASP}: {summary} of {n_candidates} candidates"


# ---------------------------------------------------------------------------------------------------
# Explicit evaluation of any grasp


def _grasp_poses(X_WG) -> np.ndarray:
    """(N, 4, 4) float poses from (N, 4, 4) or (4, 4); ValueError otherwise."""
    X = np.asarray(X_WG, float)
    if X.ndim == 2:
        X = X[None]
    if X.ndim != 3 or X.shape[1:] != (4, 4):
        raise ValueError(f"X_WG must have shape (N, 4, 4), got {X.shape}")
    return X


def _evaluation_start(X: np.ndarray, widths, advance: bool, params: ClusterPlannerParams):
    """Start poses and travels of evaluated grasps (``evaluation_backoff`` back with ``advance``), and
    the opening each is checked at when ``widths`` are given (None: the planner's openings in turn)."""
    N = len(X)
    R, p = X[:, :3, :3], X[:, :3, 3]
    if advance:
        back = params.evaluation_backoff
        cand = _Candidates(R, p - back * R[:, :, 0], np.full(N, 2 * back), np.full(N, 3))
    else:
        cand = _Candidates(R, p, np.zeros(N), np.full(N, 3))
    if widths is None:
        return cand, None
    wid = np.broadcast_to(np.asarray(widths, float), (N,))
    return cand, np.clip(wid + params.opening_margin, min(params.openings), max(params.openings))


def score_on_cluster(X_WG, cluster: Cluster, table: TablePlane, *, widths=None, advance: bool = False,
                     params: ClusterPlannerParams = ClusterPlannerParams(),
                     calibration: ScoreCalibration | None = None) -> GraspScores:
    """The planner's geometric checks and score for given grasps, with every detail.

    Parameters
    ----------
    X_WG : (N, 4, 4) or (4, 4)
        Grasp poses in the world.
    cluster, table : the cluster representation.
    widths : (N,) or scalar, optional
        Widths the grasps would be executed with; the checks use the execution's opening
        ``clip(width + opening_margin, openings[0], openings[-1])``. Without widths each grasp is
        checked at the narrowest opening and, if the fingers cannot enclose the object, the widest.
    advance : bool
        Search along each grasp's approach axis like the planner: start ``evaluation_backoff`` back
        and advance in 5 mm steps until contact, at most ``evaluation_backoff`` past the given pose.
        Without it the grasp is judged exactly where it is (points in the fingers reject it).
    params, calibration : as :func:`plan_cluster_grasps`.

    Returns
    -------
    GraspScores aligned with the input.
    """
    X = _grasp_poses(X_WG)
    N = len(X)
    calibration = calibration if calibration is not None else load_cluster_calibration()
    R = X[:, :3, :3]
    cand, opening0 = _evaluation_start(X, widths, advance, params)
    fail = _check_cluster(cluster, table, params) if N else ""
    if N == 0 or fail:
        zeros = np.zeros(N)
        outcome = np.full(N, REJECT_FEW_POINTS)
        return GraspScores(X.copy(), np.full(N, -np.inf), zeros, outcome, zeros, zeros, zeros,
                           np.zeros(N, int), np.zeros(N, int), zeros, {})
    centre, axes = _box_geometry(cluster, table)
    pts = np.asarray(cluster.points, float)
    if opening0 is None:
        res, opening = _score_with_openings(pts, table, centre, axes, cluster.extents, cand, params)
    else:
        res, opening = _score_candidates(pts, table, centre, axes, cluster.extents, cand, opening0, params), opening0
    ok = res["outcome"] == OK
    conf = np.where(ok, calibration.probability(np.where(ok, res["score"], 0.0)), 0.0)
    X_out = _poses(R, res["p_final"])
    advanced = res["advance"] - (params.evaluation_backoff if advance else 0.0)
    return GraspScores(X_out, res["score"], conf, res["outcome"], opening, opening - params.opening_margin,
                       res["section_width"], res["n_between"], res["n_colliding"], advanced, res["terms"])


def _float_threshold(f, x0: float, x1: float) -> float:
    """The smallest float x in [x0, x1] with f(x) True, for f monotone (False, then True) on it.

    Monotone float expressions such as ``(x - c) / step + 1e-9 >= 0`` reduce to one comparison with
    this threshold, with exactly the same verdict for every float x (bisection over the floats)."""
    lo, hi = float(x0), float(x1)
    assert not f(lo) and f(hi)
    while True:
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:  # lo and hi are adjacent floats
            return hi
        if f(mid):
            hi = mid
        else:
            lo = mid


@functools.lru_cache(maxsize=8)
def _fixed_thresholds(step: float) -> tuple[float, float, float, float]:
    """Depth thresholds of the collision test at the start pose (no advance), equal to
    :func:`_score_candidates`' step-0 test: a point at depth x in a box's cross-section collides iff
    floor((x - x_hi) / step + 1e-9) + 1 <= 0 and ceil((x - x_lo) / step - 1e-9) - 1 >= 0, i.e.
    (x - x_hi) / step + 1e-9 < 0 and (x - x_lo) / step - 1e-9 > 0 (both monotone in x)."""
    (p_lo, p_hi), f_lo_hi = pr2.PALM_BOX_G[0], FINGER_X
    out = []
    for x_lo, x_hi in ((p_lo, p_hi), f_lo_hi):
        below = _float_threshold(lambda x, h=x_hi: not (x - h) / step + 1e-9 < 0, x_hi - 1.0, x_hi + 1.0)
        above = _float_threshold(lambda x, l=x_lo: (x - l) / step - 1e-9 > 0, x_lo - 1.0, x_lo + 1.0)
        out += [above, below]  # collides iff above <= x < below
    return tuple(out)


#: Without tolerated collisions the fixed-pose score looks for them on every this-many-th point first.
_COLLISION_STRIDE = 16


def _fixed_scores(points: np.ndarray, table: TablePlane, centre_W: np.ndarray, box_axes: np.ndarray,
                  extents: np.ndarray, R: np.ndarray, p0: np.ndarray, opening: np.ndarray,
                  params: ClusterPlannerParams) -> tuple[np.ndarray, np.ndarray]:
    """(outcome, score) of grasps judged where they are (no advance): the same verdicts and scores as
    :func:`_score_candidates` with zero travel, the (grasp, point) pass compiled
    (:func:`~drake_grasp.planning._cluster_kernel.fixed_pose_counts`).

    With no advance every step-dependent quantity of :func:`_score_candidates` is that of step 0: the
    collision count is the number of points in the palm's or a finger's box at the start pose (depth
    tests through :func:`_fixed_thresholds`), the advance never stops on contact, the final pose is the
    start pose. The points, projections and per-grasp formulas are those of :func:`_score_candidates`
    (same reference point, the same three-term products), term by term in the same order.
    """
    K, step = len(p0), params.step
    M = np.zeros(K, np.int64)
    table_start, j_limit = _table_steps(table, R, p0, opening, M, params)
    Pc, offsets, half_open, y_reach, edge_window, z_reach = _pass_inputs(points, R, p0, opening, params)
    lo = pr2.PALM_BOX_G[0][0]
    hi = FINGER_X[1] + params.ahead_lookahead + M * step  # as the advance pass's region
    palm_above, palm_below, finger_above, finger_below = _fixed_thresholds(step)
    # Each test of the pass is the advance pass's region (|z| < z_reach, |y| < y_reach, lo < x < hi) and
    # a box; where the box lies inside the region the region test is left out (checked here).
    assert (PALM_HALF_Z <= z_reach and pr2.FINGER_HALF_Z <= z_reach and lo < palm_above
            and finger_below < hi.min(initial=np.inf) and lo < FINGER_X[0]
            and FINGER_X[1] < hi.min(initial=np.inf)) or K == 0
    # The counts and extremes over (grasp, point) pairs, in one compiled pass (see _cluster_kernel).
    counts = fixed_pose_counts(
        Pc, np.ascontiguousarray(R, dtype=float), offsets, half_open, y_reach, np.ascontiguousarray(hi, dtype=float),
        float(_PALM_HALF_Y), float(PALM_HALF_Z), (palm_above, palm_below), float(pr2.FINGER_HALF_Z),
        float(pr2.FINGER_THICKNESS), (finger_above, finger_below), (float(FINGER_X[0]), float(FINGER_X[1])),
        float(edge_window), float(z_reach), params.max_colliding_points > 0, _COLLISION_STRIDE)
    # With no advance the stop is the end of travel, or the table's when it allows no step.
    stop = np.where(j_limit < M, _STOP_TABLE, _STOP_END)
    outcome, score, *_ = _judge(R, p0, opening, np.zeros(K), stop, counts[0] > params.max_colliding_points,
                                table_start, j_limit, counts, table, centre_W, box_axes, extents, params)
    return outcome, score


def _fixed_confidence(X: np.ndarray, cluster: Cluster, table: TablePlane, widths, params: ClusterPlannerParams,
                      calibration: ScoreCalibration) -> np.ndarray:
    """:func:`score_on_cluster`'s ``confidence`` without advance, through :func:`_fixed_scores` (the
    openings as :func:`_score_with_openings` tries them when no widths are given)."""
    N = len(X)
    if N == 0:
        return np.zeros(0)
    if _check_cluster(cluster, table, params):
        return np.zeros(N)
    cand, opening0 = _evaluation_start(X, widths, False, params)
    centre, axes = _box_geometry(cluster, table)
    pts = np.asarray(cluster.points, float)
    R, p = cand.R, cand.p0
    if opening0 is None:
        openings = list(params.openings)
        opening = np.full(N, openings[0])
        outcome, score = _fixed_scores(pts, table, centre, axes, cluster.extents, R, p, opening, params)
        for o in openings[1:]:
            retry = np.flatnonzero((outcome == REJECT_WIDE) & (opening < o - 1e-12))
            if not len(retry):
                break
            out_w, score_w = _fixed_scores(pts, table, centre, axes, cluster.extents, R[retry], p[retry],
                                           np.full(len(retry), o), params)
            better = out_w == OK
            idx = retry[better]
            opening[idx] = o
            outcome[idx], score[idx] = out_w[better], score_w[better]
    else:
        outcome, score = _fixed_scores(pts, table, centre, axes, cluster.extents, R, p, opening0, params)
    ok = outcome == OK
    return np.where(ok, calibration.probability(np.where(ok, score, 0.0)), 0.0)


#: Margin (m) by which :func:`_surely_rejected` shrinks the gripper boxes (and grows the region between
#: the fingers): far above float32 rounding of centimetre-scale coordinates (~1e-8 m), so its verdicts
#: always agree with the exact test.
_PREFILTER_MARGIN = 1e-6


def _surely_rejected(points: np.ndarray, R: np.ndarray, p: np.ndarray, opening: np.ndarray, travel: float,
                     params: ClusterPlannerParams, stride: int = 8) -> np.ndarray:
    """(K,) bool: grasps the exact score is certain to reject, found by a cheaper conservative test.

    A grasp starting at pose (R, p) with the given opening is rejected if more than
    ``max_colliding_points`` cluster points are inside the palm or a finger at the start, or if fewer
    than ``min_points_between`` lie where the fingers could close on them (between the fingertips at
    the widest opening, anywhere along the ``travel`` the advance may cover). Both are counted on
    float32 dense products with :data:`_PREFILTER_MARGIN` in the safe direction, first on every
    ``stride``-th point for the collisions (colliding grasps hold many points), then on all points for
    the grasps still undecided.
    """
    K, N = len(p), len(points)
    out = np.zeros(K, bool)
    if K == 0 or N == 0:
        return out
    m = _PREFILTER_MARGIN
    (px_lo, px_hi), _, _ = pr2.PALM_BOX_G
    fx_lo, fx_hi = FINGER_X
    widest = max(params.openings) / 2 + m
    ref = points.mean(axis=0)
    Pc = (points - ref).astype(np.float32)
    offsets = np.einsum("kji,kj->ki", R, p - ref).astype(np.float32)
    axes = [np.ascontiguousarray(R[:, :, i], dtype=np.float32) for i in range(3)]
    half = (np.asarray(opening, float) / 2).astype(np.float32)
    stages = ((Pc[::stride], False), (Pc, True)) if stride > 1 else ((Pc, True),)
    for subset, count_between in stages:
        todo = np.flatnonzero(~out)
        PT = np.ascontiguousarray(subset.T)
        chunk = int(max(1, min(512, _BLAS_SINGLE_THREAD_MNK // max(3 * len(subset), 1))))
        for start in range(0, len(todo), chunk):
            g = todo[start:start + chunk]
            X = axes[0][g] @ PT - offsets[g, 0][:, None]
            Y = np.abs(axes[1][g] @ PT - offsets[g, 1][:, None])
            Z = np.abs(axes[2][g] @ PT - offsets[g, 2][:, None])
            in_palm = (Z < PALM_HALF_Z - m) & (Y < _PALM_HALF_Y - m) & (X > px_lo + m) & (X < px_hi - m)
            hg = half[g][:, None]
            in_finger = ((Z < pr2.FINGER_HALF_Z - m) & (Y > hg + m) & (Y < hg + (pr2.FINGER_THICKNESS - m))
                         & (X > fx_lo + m) & (X < fx_hi - m))
            reject = np.count_nonzero(in_palm | in_finger, axis=1) > params.max_colliding_points
            if count_between:
                between = (Z < pr2.FINGER_HALF_Z + m) & (Y < widest) & (X > fx_lo - m) & (X < fx_hi + travel + m)
                reject |= np.count_nonzero(between, axis=1) < params.min_points_between
            out[g] = reject
    return out


def evaluate_on_cluster(X_WG, cluster: Cluster, table: TablePlane, *, widths=None, advance: bool = False,
                        params: ClusterPlannerParams = ClusterPlannerParams(),
                        calibration: ScoreCalibration | None = None) -> np.ndarray:
    """C(s | g, r_c): the calibrated confidence of each grasp on the cluster (0 where rejected).

    Parameters and checks as :func:`score_on_cluster`; returns an (N,) array, equal to its
    ``confidence``. Without ``advance`` the grasps are scored by :func:`_fixed_scores` (the same score on
    dense blocks, colliding grasps found first on a subset of the points); with ``advance``, grasps a
    cheaper conservative test finds certainly rejected (:func:`_surely_rejected`: points in the gripper at
    the start pose, or too few between the fingers) are set to 0 first and only the rest are scored.
    """
    X = _grasp_poses(X_WG)
    N = len(X)
    if cluster is None or N == 0:
        return score_on_cluster(X, cluster, table, widths=widths, advance=advance, params=params,
                                calibration=calibration).confidence
    calibration = calibration if calibration is not None else load_cluster_calibration()
    if not advance:  # judged where they are: the dense fixed-pose score (same values)
        return _fixed_confidence(X, cluster, table, widths, params, calibration)
    todo = np.flatnonzero(~_prefilter(X, cluster, widths, advance, params))
    confidence = np.zeros(N)
    if len(todo):
        wid = None if widths is None else np.broadcast_to(np.asarray(widths, float), (N,))[todo]
        confidence[todo] = score_on_cluster(X[todo], cluster, table, widths=wid, advance=True, params=params,
                                            calibration=calibration).confidence
    return confidence


def cluster_evaluator(cluster: Cluster, table: TablePlane, *, advance: bool = False,
                      params: ClusterPlannerParams = ClusterPlannerParams(),
                      calibration: ScoreCalibration | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """``f(X_WG (K, 4, 4)) -> (K,)``: :func:`evaluate_on_cluster` bound to one cluster, in the form the
    combiner (``drake_grasp.core.combine``, ``robust``) expects.

    For the combiner's exact pruning it also offers ``max_confidence`` (the probability of the largest
    score any grasp can get) and ``upper_bound(X_WG)``: 0 where the cheap conservative test of
    :func:`evaluate_on_cluster` (:func:`_surely_rejected`) already rejects the grasp, ``max_confidence``
    elsewhere."""
    calibration = calibration if calibration is not None else load_cluster_calibration()
    return _ClusterEvaluator(cluster, table, advance, params, calibration)


class _ClusterEvaluator:
    """The callable of :func:`cluster_evaluator`: :func:`evaluate_on_cluster`, remembering its values
    (the combiner asks for a grasp's tight bound, which is its value here, and later for the value)."""

    #: ``upper_bound(X, tight=True)`` is the value itself (drake_grasp.core.combine computes it only
    #: on the grasps that can still matter, first of all the representations).
    tight_bound = True
    #: Relative cost per grasp, for the combiner's order (regression on a non-symmetric model is 1).
    cost = 4.0

    def __init__(self, cluster, table, advance, params, calibration):
        self.cluster, self.table, self.advance = cluster, table, bool(advance)
        self.params, self.calibration = params, calibration
        self.max_confidence = _max_confidence(params, calibration)
        self._values: dict[bytes, float] = {}

    def _trivial(self, X) -> bool:
        return self.cluster is None or not len(X) or bool(_check_cluster(self.cluster, self.table, self.params))

    def __call__(self, X_WG: np.ndarray) -> np.ndarray:
        X = _grasp_poses(X_WG)
        if self._trivial(X):
            return evaluate_on_cluster(X, self.cluster, self.table, advance=self.advance, params=self.params,
                                       calibration=self.calibration)
        keys = [row.tobytes() for row in np.ascontiguousarray(X).reshape(len(X), 16)]
        seen = [self._values.get(k) for k in keys]
        new = np.flatnonzero([v is None for v in seen])
        out = np.array([0.0 if v is None else v for v in seen])
        if len(new):
            out[new] = evaluate_on_cluster(X[new], self.cluster, self.table, advance=self.advance,
                                           params=self.params, calibration=self.calibration)
            for i in new:
                self._values[keys[i]] = float(out[i])
        return out

    def upper_bound(self, X_WG: np.ndarray, tight: bool = False) -> np.ndarray:
        """(N,) bounds: 0 where every grasp is rejected (no usable cluster), else ``max_confidence``;
        with ``tight`` the value itself."""
        X = _grasp_poses(X_WG)
        if self._trivial(X):
            return np.zeros(len(X))  # score_on_cluster rejects every grasp (or there is none)
        if tight:
            return self(X)
        return np.full(len(X), self.max_confidence)


def _prefilter(X: np.ndarray, cluster: Cluster, widths, advance: bool, params: ClusterPlannerParams) -> np.ndarray:
    """(N,) bool: grasps :func:`_surely_rejected` rejects at their evaluation start and opening."""
    N = len(X)
    cand, opening0 = _evaluation_start(X, widths, advance, params)
    # Without widths the exact score starts at openings[0] (_score_with_openings).
    opening = np.full(N, params.openings[0]) if opening0 is None else opening0
    return _surely_rejected(np.asarray(cluster.points, float), cand.R, cand.p0, opening, float(cand.travel.max()),
                            params)


def _max_confidence(params: ClusterPlannerParams, calibration: ScoreCalibration) -> float:
    """Probability of the largest raw score any grasp can get: every reward term at its cap, every
    penalty 0 (the calibration is increasing); the calibration's ceiling if a weight is negative."""
    w = params.weights
    rewards = (w.per_point * w.point_cap, w.overhead, w.fit, w.edge, w.alignment)
    penalties = (w.widens_ahead, w.palm_per_mm, w.palm_cap, w.side_per_mm, w.side_cap, w.centre_per_mm,
                 w.centre_cap, w.per_colliding_point)
    if min(*rewards, *penalties) < 0 or w.point_cap < 0:
        return float(calibration.parameters["k"])
    return float(calibration.probability(float(sum(rewards))))


# ---------------------------------------------------------------------------------------------------
# All clusters of a segmentation


@dc.dataclass(frozen=True)
class SegmentationPlan:
    """Grasps for every cluster of a segmentation.

    Attributes
    ----------
    grasps : all clusters' grasps, sorted by confidence.
    cluster_index, raw_scores, kinds, section_width : (N,) aligned with ``grasps``.
    plans : one :class:`ClusterPlan` per cluster.
    reason : why there is no grasp at all ("" otherwise).
    """

    grasps: GraspSet
    cluster_index: np.ndarray
    raw_scores: np.ndarray
    kinds: np.ndarray
    section_width: np.ndarray
    plans: list
    reason: str = ""


def plan_segmentation(segmentation: SegmentationResult,
                      params: ClusterPlannerParams = ClusterPlannerParams(),
                      calibration: ScoreCalibration | None = None) -> SegmentationPlan:
    """Plan on every cluster of a segmentation and pool the grasps (sorted by confidence)."""
    if not segmentation.clusters:
        return SegmentationPlan(GraspSet.empty(), np.zeros(0, int), np.zeros(0), np.zeros(0, "<U10"), np.zeros(0),
                                [], f"{REASON_NO_CLUSTER}: {segmentation.reason or 'nothing segmented'}")
    calibration = calibration if calibration is not None else load_cluster_calibration()
    plans = [plan_cluster_grasps(c, segmentation.table, params, calibration) for c in segmentation.clusters]
    grasps = GraspSet.concatenate([p.grasps for p in plans])
    index = np.concatenate([np.full(len(p.grasps), i) for i, p in enumerate(plans)]).astype(int)
    raw = np.concatenate([p.raw_scores for p in plans])
    kinds = np.concatenate([p.kinds for p in plans]).astype(str)
    section = np.concatenate([p.section_width for p in plans])
    order = np.argsort(-raw, kind="stable")
    if len(plans) == 1:
        reason = plans[0].reason
    else:
        reason = "" if len(grasps) else "; ".join(f"cluster {i}: {p.reason}" for i, p in enumerate(plans))
    return SegmentationPlan(grasps[order], index[order], raw[order], kinds[order], section[order], plans, reason)

