"""Quality -> success calibration (drake_grasp.calibration.grasps): the curve, the fit, the physics."""

import json

import numpy as np
import pytest

from drake_grasp import curves
from drake_grasp.calibration import grasps as gc
from drake_grasp.core import PERTURBATION_WEIGHTS


def test_curve_is_zero_at_zero_and_bounded():
    cal = curves.GraspCalibration(0.9, 0.03, 0.01)
    q = np.array([-1.0, 0.0, 0.01, 0.03, 1.0])
    p = cal.probability(q)
    assert p[0] == p[1] == 0.0
    assert np.all(np.diff(p) >= 0) and p[-1] == pytest.approx(0.9)
    assert p[3] == pytest.approx(0.45)
    q7 = np.array([[0.03, 0, 0.03, 0.03, 0.03, 0.03, 0.03]])
    assert curves.robust_probability(q7, cal)[0] == pytest.approx(cal.probability(q7[0]) @ PERTURBATION_WEIGHTS)


def test_fit_recovers_a_known_curve():
    rng = np.random.default_rng(0)
    truth = curves.GraspCalibration(0.93, 0.03, 0.008)
    q = rng.uniform(0.0, 0.1, 2000)
    y = rng.uniform(size=q.size) < truth.probability(q)
    fit = gc.fit_curve(q, y)
    grid = np.linspace(0.001, 0.1, 50)
    assert np.max(np.abs(fit.probability(grid) - truth.probability(grid))) < 0.06


def test_curve_band_and_flatness_test():
    rng = np.random.default_rng(2)
    graded = curves.GraspCalibration(0.95, 0.03, 0.01)
    q = rng.uniform(0.001, 0.1, 400)
    y = rng.uniform(size=q.size) < graded.probability(q)
    fit = gc.fit_curve(q, y)
    test = gc.flatness_test(q, y, fit)
    assert test["n"] == 400 and test["p_value"] < 1e-6 and test["log_loss_fit"] < test["log_loss_constant"]
    grid = np.array([0.01, 0.03, 0.06])
    low, high = gc.curve_band(q, y, grid, resamples=60, seed=3)
    assert np.all(low <= fit.probability(grid) + 1e-9) and np.all(fit.probability(grid) <= high + 1e-9)
    assert np.all(low <= graded.probability(grid) + 0.05) and np.all(graded.probability(grid) <= high + 0.05)
    assert np.array_equal(gc.curve_band(q, y, grid, resamples=60, seed=3)[0], low)  # seeded
    # A constant world: the curve cannot beat a constant by much.
    flat_y = rng.uniform(size=q.size) < 0.9
    flat = gc.flatness_test(q, flat_y, gc.fit_curve(q, flat_y))
    assert flat["p_value"] > 0.01 and flat["deviance"] >= 0
    with pytest.raises(ValueError, match="q > 0"):
        gc.flatness_test(np.zeros(3), np.ones(3, bool), fit)


def test_bins_have_bootstrap_intervals():
    rng = np.random.default_rng(1)
    q = np.r_[np.zeros(20), rng.uniform(0.01, 0.1, 200)]
    y = np.r_[np.zeros(20, bool), rng.uniform(size=200) < 0.8]
    bins = gc.binned(q, y, n_bins=4, n_boot=500)
    assert len(bins) == 5 and bins[0]["q_high"] == 0 and bins[0]["success_rate"] == 0
    assert sum(b["n"] for b in bins) == 220
    for b in bins:
        assert b["ci95"][0] <= b["success_rate"] <= b["ci95"][1]


def test_missing_or_broken_file_gives_the_provisional_curve(tmp_path):
    assert curves.load_grasp_calibration(tmp_path / "none.json") is curves.PROVISIONAL
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert curves.load_grasp_calibration(bad) is curves.PROVISIONAL
    good = tmp_path / "grasps.json"
    good.write_text(json.dumps({"parameters": {"a": 0.8, "m": 0.01, "s": 0.005}}))
    cal = curves.load_grasp_calibration(good)
    assert (cal.a, cal.m, cal.s) == (0.8, 0.01, 0.005)


def test_floating_gripper_model_comes_from_the_arm():
    text = gc.floating_gripper_sdf(gc.CALIBRATION_GRIPPER)
    for name in ("r_gripper_palm_link", "r_gripper_l_finger_link", "l_pad_collision", "grasp_frame",
                 "compliant_hydroelastic", "fg_rz"):
        assert name in text
    assert "r_shoulder_pan_link" not in text


def side_grasp(z, along=0.0):
    X = np.eye(4)
    X[:3, 3] = [along, 0.0, z]  # approach +x_O towards the axis, closing along y_O
    return X


@pytest.mark.slow  # two physics runs, ~8 s on an idle core
def test_floating_gripper_lifts_a_can_and_misses_beside_it():
    lifted = gc.simulate_grasp("can_soup", side_grasp(0.05), 0.08, params=gc.CALIBRATION_GRIPPER)
    assert lifted["success"] and lifted["held"] and lifted["lift_height"] > 0.1
    missed = gc.simulate_grasp("can_soup", side_grasp(0.05, along=-0.12), 0.08, params=gc.CALIBRATION_GRIPPER)
    assert not missed["success"] and missed["reason"] == "missed"


def rim_pinch(model_name: str):
    """(X_OG, width): a top-down pinch of an open container's rim, one finger inside, closing radially."""
    from drake_grasp.objects.models import get_model

    mesh = get_model(model_name).load_mesh()
    v = np.asarray(mesh.vertices)
    top = v[:, 2].max()
    rim = v[v[:, 2] > top - 0.002]
    r_out = np.hypot(rim[:, 0], rim[:, 1]).max()
    r_in = np.hypot(rim[:, 0], rim[:, 1]).min()
    X = np.eye(4)
    X[:3, 0] = [0.0, 0.0, -1.0]  # approach down
    X[:3, 1] = [1.0, 0.0, 0.0]  # close across the wall
    X[:3, 2] = np.cross(X[:3, 0], X[:3, 1])
    X[:3, 3] = [(r_out + r_in) / 2, 0.0, top - 0.015]
    return X, r_out - r_in


@pytest.mark.slow  # one physics run, ~3 s on an idle core
def test_floating_gripper_lifts_a_bowl_by_its_rim():
    # The inner finger enters the bowl: the gripper links are hydroelastic and meet the bowl's true
    # surface (with point contact they would meet its convex hull, which fills the bowl).
    X, wall = rim_pinch("bowl_small")
    assert wall < 0.02
    out = gc.simulate_grasp("bowl_small", X, wall, params=gc.CALIBRATION_GRIPPER)
    assert out["success"] and out["held"], out


@pytest.mark.slow  # two PR2 executions through the station
def test_station_executor_runs_grasps_with_the_arm(tmp_path):
    """calibrate grasps --executor station: each sampled grasp is executed by the PR2 arm through the station;
    the curve is fitted on the executed ones."""
    items = gc.calibration_grasps(["can_soda"], n_grasps=2, n_bins=1, zero_fraction=0.0, seed=0)
    rows = [gc._execute_in_station(item) for item in items]
    assert [r["id"] for r in rows] == [i["id"] for i in items]
    for r in rows:
        assert set(r) >= {"feasible", "success", "reason", "lift_height", "quality"}
        assert r["errors"]["camera_offset_mm"] == 0.0 and not r["errors"]["friction"]  # the exact world
    assert any(r["feasible"] for r in rows)


def test_the_station_object_faces_its_grasp_to_the_arm():
    """The station calibration turns each object so the grasp's approach points away from the right
    shoulder (within the jitter); a top grasp gets any yaw; the same grasp id always gets the same yaw."""
    away = np.arctan2(gc.STATION_POSE[1] - gc.SHOULDER_XY[1], gc.STATION_POSE[0] - gc.SHOULDER_XY[0])
    rng = np.random.default_rng(3)
    for _ in range(50):
        heading = rng.uniform(-np.pi, np.pi)
        tilt = rng.uniform(0.0, np.radians(60.0))  # approach below horizontal, as side grasps are
        X = np.eye(4)
        X[:3, 0] = [np.cos(heading) * np.cos(tilt), np.sin(heading) * np.cos(tilt), -np.sin(tilt)]
        seed = int(rng.integers(1 << 31))
        yaw = gc.station_yaw(X, seed)
        assert yaw == gc.station_yaw(X, seed)
        world_heading = heading + yaw
        off = np.arctan2(np.sin(world_heading - away), np.cos(world_heading - away))
        assert abs(off) <= gc.YAW_JITTER + 1e-9
    top = np.eye(4)
    top[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # approach straight down
    yaws = {round(gc.station_yaw(top, s), 6) for s in range(20)}
    assert len(yaws) == 20 and max(abs(y) for y in yaws) > gc.YAW_JITTER  # not tied to the arm


def test_the_calibration_tops_up_until_enough_grasps_were_executed(tmp_path, monkeypatch):
    """The paper's 490 counts executions: when the arm cannot reach some sampled grasps, further stratified
    samples (grasps not drawn before) are executed until the count is reached."""
    import zlib

    def half_reachable(item, errors=None):
        feasible = zlib.crc32(item["id"].encode()) % 2 == 0
        return {"id": item["id"], "model": item["model"], "index": item["index"], "quality": item["quality"],
                "robust_quality": item["robust_quality"], "feasible": feasible,
                "success": feasible and item["quality"] > 0.01, "reason": "", "lift_height": 0.0, "held": feasible,
                "wall_s": 0.0, "errors": {}}

    monkeypatch.setattr(gc, "_execute_in_station", half_reachable)
    models = ["can_soda", "mug_barrel", "bottle_wine"]
    result = gc.run_grasp_calibration(models, 30, executor="station", min_executions=30, progress=False,
                                      work_file=tmp_path / "rows.jsonl", out_dir=tmp_path)
    rows = [json.loads(line) for line in (tmp_path / "rows.jsonl").read_text().splitlines()]
    assert len({r["id"] for r in rows}) == len(rows) == result["n_sampled"] > 30  # each grasp once
    assert result["n_grasps"] == sum(r["feasible"] for r in rows) >= 30
    assert result["n_infeasible"] == result["n_sampled"] - result["n_grasps"]
    assert "topped up" in result["method"]["grasps"]
    plain = gc.run_grasp_calibration(models, 30, executor="station", progress=False,
                                     work_file=tmp_path / "rows.jsonl", out_dir=tmp_path)
    assert plain["n_sampled"] == 30 and plain["n_grasps"] < 30  # without a minimum, the sample alone
