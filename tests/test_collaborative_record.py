"""The collaborative planner's answers on the 25 test objects, against a record of the exact path.

``tests/data/collaborative_record.npz`` (made by ``tests/data/make_collaborative_record.py`` with the
exact planner of the commit it names, before the speed-ups of issue 13) holds, per test object at the
default pose (0.65, -0.05, yaw 0.4, seed 0), the segmented cluster and table plane the planner saw and,
per condition (``database``; ``novel``: the object's own model left out of recognition), the detections
and the ranked grasps of :func:`~drake_grasp.planning.collaborative.plan_collaborative`.

This test replays the planner on the stored inputs (no rendering) and checks the answer, issue 13's
tolerance: every returned grasp is a recorded grasp (same pose, width, source) with a consensus
confidence within ``TOLERANCE`` (0.01) of the record's, the two rankings agree wherever the recorded
confidences differ by more than the tolerance (top 20: a swap is allowed only between grasps whose
recorded confidences are within ``TOLERANCE``), and a grasp present in only one of the two lists is one
whose presence legitimately hinges on a difference below the tolerance: its confidence is within
``TOLERANCE`` of the 0.3 threshold or of the last grasp kept when the list is full, or one whose place a
near-duplicate at least about as confident took in the greedy merge (within twice the tolerance, or more
confident: merges chain).

Run as a script it prints the largest differences per object.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from drake_grasp.core.combiner import pair_overlap
from drake_grasp.perception.segmentation import Cluster, TablePlane
from drake_grasp.planning.collaborative import plan_collaborative
from drake_grasp.recognition.recognizer import Detection

RECORD = Path(__file__).parent / "data" / "collaborative_record.npz"
TOLERANCE = 0.01
TOP_RANKED = 20
#: The combiner's defaults (docs/core.md): threshold, merge radius and angle, list length.
MIN_CONFIDENCE, MERGE_DISTANCE, MERGE_ANGLE, MAX_GRASPS = 0.3, 0.01, np.deg2rad(15), 100
#: Poses of one grasp computed along two paths agree to rounding (the planner moves them only by
#: composing rigid transforms).
POSE_ATOL = 1e-9


@lru_cache(maxsize=1)
def record():
    data = np.load(RECORD)
    arrays = {k: data[k] for k in data.files}
    return arrays, json.loads(str(arrays.pop("meta")))


def cases():
    _, meta = record()
    return [(name, cond) for name in meta["objects"] for cond in meta["conditions"]]


def inputs(name: str, condition: str):
    """(cluster, table, detections) exactly as the planner saw them when the record was made."""
    a, meta = record()
    cluster = Cluster(a[f"{name}/points"], a[f"{name}/centroid"], a[f"{name}/X_WB"], a[f"{name}/extents"])
    table = TablePlane(a[f"{name}/table_normal"], float(a[f"{name}/table_offset"]), a[f"{name}/table_hull_xy"],
                       int(a[f"{name}/table_n_points"]))
    dets = [Detection(model=d["model"], object_class=d["object_class"], X_WO=X, x=d["x"], y=d["y"], yaw=d["yaw"],
                      score=d["score"], probability=d["probability"], iterations=d["iterations"])
            for d, X in zip(meta["detections"][f"{name}/{condition}"], a[f"{name}/{condition}/det_X_WO"])]
    return cluster, table, dets


def recorded(name: str, condition: str) -> dict:
    a, _ = record()
    p = f"{name}/{condition}/"
    return {k: a[p + k] for k in ("X", "width", "confidence", "source", "weights", "components", "representations")}


def _match(X_a, src_a, w_a, X_b, src_b, w_b) -> np.ndarray:
    """For each grasp of a, the index of the same grasp (pose, source, width) in b, or -1."""
    out = np.full(len(X_a), -1)
    if not len(X_a) or not len(X_b):
        return out
    d = np.abs(X_a[:, None] - X_b[None]).reshape(len(X_a), len(X_b), -1).max(axis=2)
    same = (d <= POSE_ATOL) & (src_a[:, None] == src_b[None]) & (np.abs(w_a[:, None] - w_b[None]) <= POSE_ATOL)
    for i in range(len(X_a)):
        j = np.flatnonzero(same[i])
        if len(j):
            out[i] = j[0]
    return out


def _near_duplicates(X_a, X_b) -> np.ndarray:
    """(len a, len b) bool: the combiner's merge test (1 cm, 15 degrees, half turn included)."""
    if not len(X_a) or not len(X_b):
        return np.zeros((len(X_a), len(X_b)), bool)
    close = np.linalg.norm(X_a[:, None, :3, 3] - X_b[None, :, :3, 3], axis=2) <= MERGE_DISTANCE
    na, nb = len(X_a), len(X_b)
    Ra = np.repeat(X_a[:, :3, :3], nb, axis=0)
    Rb = np.tile(X_b[:, :3, :3], (na, 1, 1))
    s_min = np.cos(0.5 * MERGE_ANGLE) ** 2
    return close & (pair_overlap(Ra, Rb).reshape(na, nb) >= s_min - 1e-12)


def compare(got, want) -> dict:
    """Differences between a plan (a GraspSet) and a recorded one; ``problems`` lists violations."""
    X, c, w, s = got.X, got.confidence, got.width, np.asarray(got.source, str)
    Xr, cr, wr, sr = want["X"], want["confidence"], want["width"], want["source"]
    m = _match(X, s, w, Xr, sr, wr)
    back = _match(Xr, sr, wr, X, s, w)
    problems = []
    hit = m >= 0
    dc = np.abs(c[hit] - cr[m[hit]])
    max_dc = float(dc.max()) if len(dc) else 0.0
    if max_dc > TOLERANCE:
        problems.append(f"confidence differs by {max_dc:.4g} > {TOLERANCE}")
    full_got, full_want = len(c) >= MAX_GRASPS, len(cr) >= MAX_GRASPS

    def explained(conf, X_one, other_X, other_c, full_other):
        if abs(conf - MIN_CONFIDENCE) <= TOLERANCE:
            return True  # at the threshold
        if full_other and conf <= other_c[-1] + TOLERANCE:
            return True  # at the end of a full list
        dup = _near_duplicates(X_one[None], other_X)[0]
        # The greedy merge keeps the most confident of near-duplicates: the other list kept a near-duplicate
        # at least about as confident instead (directly, or at the end of a chain of merges that a
        # difference below the tolerance sent another way).
        return bool(np.any(dup & (other_c >= conf - 2 * TOLERANCE)))

    for i in np.flatnonzero(~hit):
        if not explained(c[i], X[i], Xr, cr, full_want):
            problems.append(f"returned grasp {i} (confidence {c[i]:.4f}, {s[i]}) is not in the record")
    for j in np.flatnonzero(back < 0):
        if not explained(cr[j], Xr[j], X, c, full_got):
            problems.append(f"recorded grasp {j} (confidence {cr[j]:.4f}, {sr[j]}) is missing")
    # Ranking of the recorded top 20 among the grasps present in both lists.
    top = [j for j in range(min(TOP_RANKED, len(cr))) if back[j] >= 0]
    for a_ in range(len(top)):
        for b_ in range(a_ + 1, len(top)):
            ja, jb = top[a_], top[b_]
            if back[ja] > back[jb] and cr[ja] - cr[jb] > TOLERANCE:
                problems.append(f"recorded ranks {ja} and {jb} swapped (confidences {cr[ja]:.4f}, {cr[jb]:.4f})")
    return {"n": len(c), "n_record": len(cr), "matched": int(hit.sum()), "max_dc": max_dc,
            "same_order": bool(len(c) == len(cr) and np.array_equal(m, np.arange(len(cr)))), "problems": problems}


@pytest.mark.parametrize("name,condition", cases())
def test_plan_matches_the_record(name, condition):
    cluster, table, dets = inputs(name, condition)
    plan = plan_collaborative(cluster, table, dets)
    want = recorded(name, condition)
    assert tuple(plan.representations) == tuple(want["representations"])
    np.testing.assert_allclose(plan.weights, want["weights"], rtol=0, atol=1e-12)
    diff = compare(plan.grasps, want)
    assert not diff["problems"], f"{name}/{condition}: " + "; ".join(diff["problems"][:5])


def test_compare_flags_real_differences():
    """The checker itself: a moved confidence, a dropped grasp and a swapped pair are reported."""
    from drake_grasp.core import GraspSet

    want = recorded("can_soup", "database")
    g = GraspSet(want["X"], want["width"], want["confidence"], want["source"])
    assert compare(g, want)["problems"] == [] and compare(g, want)["same_order"]
    c = want["confidence"].copy()
    c[3] += 0.02
    assert compare(g.with_confidence(c), want)["problems"]
    keep = np.r_[0, 2:len(g)]  # the second grasp (well above the threshold) dropped
    assert compare(g[keep], want)["problems"]
    order = np.r_[len(g) - 1, 1:len(g) - 1, 0]  # best and worst swapped
    if want["confidence"][0] - want["confidence"][-1] > TOLERANCE:
        assert compare(g[order], want)["problems"]


if __name__ == "__main__":
    import time

    worst = 0.0
    for name, cond in cases():
        cluster, table, dets = inputs(name, cond)
        t0 = time.perf_counter()
        plan = plan_collaborative(cluster, table, dets)
        dt = time.perf_counter() - t0
        d = compare(plan.grasps, recorded(name, cond))
        worst = max(worst, d["max_dc"])
        print(f"{name:18s} {cond:8s} {d['n']:3d}/{d['n_record']:3d} grasps, matched {d['matched']:3d}, "
              f"same order {d['same_order']!s:5s}, max |dc| {d['max_dc']:.2e}, {1e3 * dt:7.1f} ms "
              f"{'; '.join(d['problems'])}")
    print(f"largest confidence difference {worst:.3e}")
