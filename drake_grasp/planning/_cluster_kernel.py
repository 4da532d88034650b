"""The cluster planner's (grasp, point) passes, compiled (numba).

* :func:`advance_counts` (for ``cluster._score_candidates``): each candidate advances along its approach
  until contact, the table or the end of its travel, and is judged at its final pose;
* :func:`fixed_pose_counts` (for ``cluster._fixed_scores``, the combiner's cluster evaluator): thousands
  of pooled grasps judged where they stand, stopping at a grasp's first colliding point when any
  collision rejects it.

Everything the score needs from the points reduces, per grasp, to a few counts and extremes of the
points in gripper-frame boxes. numpy computed them from dense (grasp, point) blocks of projected
coordinates and masks and sparse pair lists (~25 ns per pair on the development VM); these loops take
a few ns per pair. The coordinates are the same three-term dot products, summed left to right, so they
agree with BLAS products to the last bit or two: a verdict could only differ for a point within ~1e-17 m
of a box face. On the 25 recorded test clusters the planner's grasps are identical to the numpy
version's, its scores within 6e-14; ``tests/test_plan_fast_paths.py`` holds the two passes to each
other at zero travel, and the golden scores test holds the planner.
"""

from __future__ import annotations

import numpy as np
from numba import njit


#: Points per chunk of the pass (its three buffers stay in the first-level cache).
_CHUNK = 512


@njit(cache=True, nogil=True, inline="always")
def _frame(R, offsets, k):
    """Grasp k's rotation entries and origin offsets as scalars, for :func:`_project`."""
    return (R[k, 0, 0], R[k, 1, 0], R[k, 2, 0], R[k, 0, 1], R[k, 1, 1], R[k, 2, 1],
            R[k, 0, 2], R[k, 1, 2], R[k, 2, 2], offsets[k, 0], offsets[k, 1], offsets[k, 2])


@njit(cache=True, nogil=True, inline="always")
def _project(f, px, py, pz):
    """A point's coordinates (x, y, z) in the grasp frame ``f`` (:func:`_frame`): each a three-term dot
    product summed left to right, less the origin's offset."""
    x = f[0] * px + f[1] * py + f[2] * pz - f[9]
    y = f[3] * px + f[4] * py + f[5] * pz - f[10]
    z = f[6] * px + f[7] * py + f[8] * pz - f[11]
    return x, y, z


@njit(cache=True, nogil=True)
def _extremes(buf, n, lo, hi):
    """min and max of ``buf[:n]``, folded into the running ``lo`` and ``hi``, four independent lanes
    each (a NaN compares false and leaves them as they are)."""
    a0 = a1 = a2 = a3 = lo
    b0 = b1 = b2 = b3 = hi
    m = n - n % 4
    for j in range(0, m, 4):
        v0, v1, v2, v3 = buf[j], buf[j + 1], buf[j + 2], buf[j + 3]
        a0 = v0 if v0 < a0 else a0
        a1 = v1 if v1 < a1 else a1
        a2 = v2 if v2 < a2 else a2
        a3 = v3 if v3 < a3 else a3
        b0 = v0 if v0 > b0 else b0
        b1 = v1 if v1 > b1 else b1
        b2 = v2 if v2 > b2 else b2
        b3 = v3 if v3 > b3 else b3
    for j in range(m, n):
        v = buf[j]
        a0 = v if v < a0 else a0
        b0 = v if v > b0 else b0
    return min(min(a0, a1), min(a2, a3)), max(max(b0, b1), max(b2, b3))


@njit(cache=True, nogil=True)
def fixed_pose_counts(points, R, offsets, half_open, y_reach, x_ahead_hi, palm_half_y, palm_half_z,
                      palm_x, finger_half_z, finger_thickness, finger_x, finger_span, edge_window, z_reach,
                      count_collisions, stride):
    """Counts and extremes of the cluster points in each grasp's boxes at its start pose.

    Parameters
    ----------
    points : ndarray (N, 3)
        Cluster points, relative to a reference point.
    R : ndarray (K, 3, 3)
        Grasp orientations (columns: approach x, closing y, z).
    offsets : ndarray (K, 3)
        ``R[k].T @ (p0[k] - reference)``: the grasp origins in their own frames.
    half_open, y_reach, x_ahead_hi : ndarray (K,)
        Half the opening; the y reach of the region ahead of the fingertips; its far end in x.
    palm_half_y, palm_half_z : float
        The palm box's half extents in y and z.
    palm_x, finger_x : tuple of float
        [above, below) depth thresholds of the palm's and the fingers' collision boxes.
    finger_half_z, finger_thickness : float
        The fingers' half height and thickness.
    finger_span : tuple of float
        [x0, x1]: the fingers' depth range (between the fingers, inclusive).
    edge_window, z_reach : float
        The edge slab's and the region's half heights.
    count_collisions : bool
        Count colliding points (else only whether there is one; the grasp's other results are then
        left at 0 once one is found).
    stride : int
        Without counting, every ``stride``-th point is checked for collisions first (colliding grasps
        hold many points, so most are found in a fraction of the pass).

    Returns
    -------
    n_col, n_between, n_ahead : ndarray (K,) of int64
        Points in the palm or a finger (a point in both counts twice; 0 or 1 without counting); between
        the fingers; ahead of the fingertips outside the opening.
    y_min, y_max, x_min : ndarray (K,)
        Extremes of the points between the fingers (0 where there are none).
    z_lo, z_hi : ndarray (K,)
        min(0, min z) and max(0, max z) of the points in the enclosed slab.
    """
    K, N = R.shape[0], points.shape[0]
    n_col = np.zeros(K, np.int64)
    n_between = np.zeros(K, np.int64)
    n_ahead = np.zeros(K, np.int64)
    y_min = np.zeros(K)
    y_max = np.zeros(K)
    x_min = np.zeros(K)
    z_lo = np.zeros(K)
    z_hi = np.zeros(K)
    palm_lo, palm_hi = palm_x
    fing_lo, fing_hi = finger_x
    fx0, fx1 = finger_span
    slab = edge_window < z_reach
    buf_y = np.empty(_CHUNK)
    buf_x = np.empty(_CHUNK)
    buf_z = np.empty(_CHUNK)
    xs = np.ascontiguousarray(points[:, 0])
    ys = np.ascontiguousarray(points[:, 1])
    zs = np.ascontiguousarray(points[:, 2])
    for k in range(K):
        f = _frame(R, offsets, k)
        h = half_open[k]
        h_out = h + finger_thickness
        yr = y_reach[k]
        xa = x_ahead_hi[k]
        if not count_collisions and N > stride:
            hit = False
            for j in range(0, N, stride):
                px, py, pz = xs[j], ys[j], zs[j]
                x, y, z = _project(f, px, py, pz)
                az, ay = abs(z), abs(y)
                if ((az < palm_half_z and ay < palm_half_y and x >= palm_lo and x < palm_hi)
                        or (az < finger_half_z and ay > h and ay < h_out and x >= fing_lo and x < fing_hi)):
                    hit = True
                    break
            if hit:
                n_col[k] = 1
                continue
        # The points a chunk at a time, in two loops. The first is branch-free (so it vectorises; a
        # float min or max accumulated in it would stop that): every test as 0/1 arithmetic, the
        # coordinates of the selected points written to buffers (+-inf or 0 elsewhere). The second
        # reduces the buffers, four independent accumulators per extreme, and only runs where the
        # first found something.
        cols = 0
        between = 0
        ahead = 0
        ylo, yhi, xlo = np.inf, -np.inf, np.inf
        zlo, zhi = 0.0, 0.0
        for c0 in range(0, N, _CHUNK):
            c1 = min(N, c0 + _CHUNK)
            n_btw = 0
            n_slab = 0
            for j in range(c0, c1):
                px, py, pz = xs[j], ys[j], zs[j]
                x, y, z = _project(f, px, py, pz)
                az, ay = abs(z), abs(y)
                in_fz = az < finger_half_z
                in_palm = (az < palm_half_z) & (ay < palm_half_y) & (x >= palm_lo) & (x < palm_hi)
                in_finger = in_fz & (ay > h) & (ay < h_out) & (x >= fing_lo) & (x < fing_hi)
                cols += np.int64(in_palm) + np.int64(in_finger)
                inside = ay < h
                enclosed = inside & (x >= fx0) & (x <= fx1)
                btw = enclosed & in_fz
                n_btw += np.int64(btw)
                slab_ok = enclosed & (az < z_reach) & ((not slab) | (az < edge_window))
                n_slab += np.int64(slab_ok)
                ahead += np.int64(in_fz & (not inside) & (x > fx1) & (x < xa) & (ay < yr))
                i = j - c0
                buf_y[i] = y if btw else np.nan
                buf_x[i] = x if btw else np.inf
                buf_z[i] = z if slab_ok else 0.0
            if cols and not count_collisions:
                break
            between += n_btw
            n = c1 - c0
            if n_btw:
                ylo, yhi = _extremes(buf_y, n, ylo, yhi)
                xlo, _ = _extremes(buf_x, n, xlo, -np.inf)
            if n_slab:
                zlo, zhi = _extremes(buf_z, n, zlo, zhi)
        if cols and not count_collisions:
            n_col[k] = 1
            continue
        n_col[k] = cols
        n_between[k] = between
        n_ahead[k] = ahead
        if between:
            y_min[k], y_max[k], x_min[k] = ylo, yhi, xlo
        z_lo[k], z_hi[k] = zlo, zhi
    return n_col, n_between, n_ahead, y_min, y_max, x_min, z_lo, z_hi


@njit(cache=True, nogil=True)
def advance_counts(points, R, offsets, half_open, y_reach, M, j_limit, step, max_colliding, palm_half_y,
                   palm_half_z, palm_x, finger_half_z, finger_thickness, finger_x, z_reach, edge_window,
                   lookahead):
    """Each candidate advanced along its approach in steps until contact, table or travel end, and the
    counts and extremes of the points at its final pose (``cluster._score_candidates``' pairs pass).

    A point at depth x inside a box's y-z cross-section is inside the box for the steps j with
    x - j step in the box's depth range: from floor((x - x_hi) / step + 1e-9) + 1 to
    ceil((x - x_lo) / step - 1e-9) - 1. The first step with more than ``max_colliding`` points in the
    palm and fingers stops the advance one step earlier (or the table's last step ``j_limit``, or the
    travel ``M``); the points are then judged at that pose, in a second pass.

    Parameters
    ----------
    points : ndarray (N, 3)
        Cluster points, relative to a reference point.
    R, offsets, half_open, y_reach : as :func:`fixed_pose_counts`.
    M, j_limit : ndarray (K,) of int64
        Steps of travel; the last step the table allows (-1: none).
    step : float
        Advance per step (m).
    max_colliding : int
        Colliding points tolerated.
    palm_half_y, palm_half_z, finger_half_z, finger_thickness : float
        Box half extents and the fingers' thickness.
    palm_x, finger_x : tuple of float
        (x_lo, x_hi) depth ranges of the palm's and the fingers' boxes.
    z_reach, edge_window, lookahead : float
        The region's half height, the edge slab's half height, the look-ahead past the fingertips.

    Returns
    -------
    j_eval : ndarray (K,) of int64
        The step the candidate is judged at.
    stop : ndarray (K,) of int64
        0 end of travel, 1 palm contact, 2 finger contact, 3 table (``cluster._STOP_*``).
    start_collision : ndarray (K,) of bool
        Too many points in the gripper before any advance.
    n_colliding, n_between, n_ahead : ndarray (K,) of int64
        Points in the palm or a finger at ``j_eval``; between the fingers; just past the fingertips
        outside the opening (both at the final pose).
    y_min, y_max, x_min, z_lo, z_hi : ndarray (K,)
        As :func:`fixed_pose_counts`, at the final pose.
    """
    K, N = R.shape[0], points.shape[0]
    xs = np.ascontiguousarray(points[:, 0])
    ys = np.ascontiguousarray(points[:, 1])
    zs = np.ascontiguousarray(points[:, 2])
    j_eval = np.zeros(K, np.int64)
    stop = np.zeros(K, np.int64)
    start_collision = np.zeros(K, np.bool_)
    n_colliding = np.zeros(K, np.int64)
    n_between = np.zeros(K, np.int64)
    n_ahead = np.zeros(K, np.int64)
    y_min = np.zeros(K)
    y_max = np.zeros(K)
    x_min = np.zeros(K)
    z_lo = np.zeros(K)
    z_hi = np.zeros(K)
    width = 2
    for k in range(K):
        width = max(width, M[k] + 2)
    diff_palm = np.zeros(width, np.int64)
    diff_finger = np.zeros(width, np.int64)
    buf_y = np.empty(_CHUNK)
    buf_x = np.empty(_CHUNK)
    buf_z = np.empty(_CHUNK)
    hit_x = np.empty(N)
    hit_box = np.empty(N, np.int64)
    palm_lo, palm_hi = palm_x
    fx0, fx1 = finger_x
    x_region_lo = palm_lo
    for k in range(K):
        f = _frame(R, offsets, k)
        h = half_open[k]
        h_out = h + finger_thickness
        yr = y_reach[k]
        Mk = M[k]
        x_region_hi = fx1 + lookahead + Mk * step
        x_inside = fx1 + Mk * step + 1e-9
        for j in range(Mk + 2):
            diff_palm[j] = 0
            diff_finger[j] = 0
        # Pass 1: the steps each point spends inside the palm or a finger. The points in either box's
        # cross-section are listed first without a branch (so the loop over all points stays cheap),
        # then their steps are counted.
        m = 0
        for i in range(N):
            px, py, pz = xs[i], ys[i], zs[i]
            x, y, z = _project(f, px, py, pz)
            az, ay = abs(z), abs(y)
            region = (az < z_reach) & (ay < yr) & (x > x_region_lo) & (x < x_region_hi)
            in_palm = region & (ay < palm_half_y) & (az < palm_half_z)
            in_finger = region & (ay > h) & (ay < h_out) & (az < finger_half_z)
            hit_x[m] = x
            hit_box[m] = np.int64(in_palm) + 2 * np.int64(in_finger)
            m += in_palm | in_finger
        for t in range(m):
            x = hit_x[t]
            if hit_box[t] & 1:
                j_in = max(np.int64(np.floor((x - palm_hi) / step + 1e-9)) + 1, 0)
                j_out = min(np.int64(np.ceil((x - palm_lo) / step - 1e-9)) - 1, Mk)
                if j_out >= j_in:
                    diff_palm[j_in] += 1
                    diff_palm[j_out + 1] -= 1
            if hit_box[t] & 2:
                j_in = max(np.int64(np.floor((x - fx1) / step + 1e-9)) + 1, 0)
                j_out = min(np.int64(np.ceil((x - fx0) / step - 1e-9)) - 1, Mk)
                if j_out >= j_in:
                    diff_finger[j_in] += 1
                    diff_finger[j_out + 1] -= 1
        # The first step with too many points in the gripper.
        palm = 0
        finger = 0
        j_bad = -1
        finger_at_bad = 0
        total_at = np.int64(0)
        jl = j_limit[k]
        for j in range(Mk + 1):
            palm += diff_palm[j]
            finger += diff_finger[j]
            if palm + finger > max_colliding:
                j_bad = j
                finger_at_bad = finger
                break
        if j_bad < 0:
            j_final = jl
            by_contact = False
        else:
            j_final = min(j_bad - 1, jl)
            start_collision[k] = j_bad == 0
            by_contact = (j_bad - 1 <= jl) and j_bad != 0
        if by_contact:
            stop[k] = 2 if finger_at_bad > 0 else 1
        elif jl < Mk:
            stop[k] = 3
        je = max(j_final, 0)
        j_eval[k] = je
        palm = 0
        finger = 0
        for j in range(je + 1):
            palm += diff_palm[j]
            finger += diff_finger[j]
        total_at = palm + finger
        n_colliding[k] = total_at
        # Pass 2: the points at the final pose, a chunk at a time as in fixed_pose_counts (branch-free,
        # the selected coordinates to buffers, then reduced).
        s = je * step
        x_ahead_hi = fx1 + lookahead
        between = 0
        ahead = 0
        ylo, yhi, xlo = np.inf, -np.inf, np.inf
        zlo, zhi = 0.0, 0.0
        for c0 in range(0, N, _CHUNK):
            c1 = min(N, c0 + _CHUNK)
            n_btw = 0
            n_slab = 0
            for i in range(c0, c1):
                px, py, pz = xs[i], ys[i], zs[i]
                x, y, z = _project(f, px, py, pz)
                az, ay = abs(z), abs(y)
                inside = ay < h
                in_fz = az < finger_half_z
                front = ((az < z_reach) & (ay < yr) & (x > x_region_lo) & (x < x_region_hi) & (x >= fx0)
                         & ((inside & (x <= x_inside)) | (in_fz & (x > fx1))))
                xf = x - s
                keep = front & (xf >= fx0)
                enclosed = keep & inside & (xf <= fx1)
                btw = enclosed & in_fz
                slab_ok = enclosed & (az < edge_window)
                n_btw += np.int64(btw)
                n_slab += np.int64(slab_ok)
                ahead += np.int64(keep & (not inside) & (xf > fx1) & (xf <= x_ahead_hi) & in_fz)
                j = i - c0
                buf_y[j] = y if btw else np.nan
                buf_x[j] = xf if btw else np.inf
                buf_z[j] = z if slab_ok else 0.0
            between += n_btw
            if n_btw:
                ylo, yhi = _extremes(buf_y, c1 - c0, ylo, yhi)
                xlo, _ = _extremes(buf_x, c1 - c0, xlo, -np.inf)
            if n_slab:
                zlo, zhi = _extremes(buf_z, c1 - c0, zlo, zhi)
        n_between[k] = between
        n_ahead[k] = ahead
        if between:
            y_min[k], y_max[k], x_min[k] = ylo, yhi, xlo
        z_lo[k], z_hi[k] = zlo, zhi
    return j_eval, stop, start_collision, n_colliding, n_between, n_ahead, y_min, y_max, x_min, z_lo, z_hi
