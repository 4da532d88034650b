"""Cluster-score calibration: fitting, binning, plotting, job bookkeeping; one slow physics check."""

import json
from pathlib import Path

import numpy as np
import pytest

from drake_grasp.calibration import cluster as cc
from drake_grasp.curves import CLUSTER_FALLBACK as FALLBACK_CALIBRATION, ScoreCalibration, load_cluster_calibration as load_calibration


def _synthetic_rows(n=400, k=0.9, s0=120.0, w=25.0, seed=0):
    rng = np.random.default_rng(seed)
    scores = rng.uniform(0, 250, n)
    success = rng.random(n) < cc.logistic(scores, k, s0, w)
    rows, it = [], iter(zip(scores, success))
    for i in range(n // 4):
        ex = [{"raw_score": float(s), "success": bool(y), "kind": "overhead" if j % 2 else "side",
               "reason": "" if y else "missed"} for j, (s, y) in zip(range(4), it)]
        rows.append({"key": f"m/{i}", "n_grasps": 10, "executions": ex, "ik_infeasible": [{"rank": 9}]})
    return rows, scores, success


def test_logistic_fit_recovers_the_curve():
    _, s, y = _synthetic_rows(n=2000, seed=1)
    fit = cc.fit_logistic(s, y)
    assert fit["converged"]
    assert abs(fit["s0"] - 120) < 10 and abs(fit["w"] - 25) < 10 and abs(fit["k"] - 0.9) < 0.05
    # Bounded even for separable data.
    sep = cc.fit_logistic(np.array([0.0, 10, 20, 200, 210, 220]), np.array([0, 0, 0, 1, 1, 1], bool))
    assert 0.05 <= sep["k"] <= 1 and 1 <= sep["w"] <= 1000


def test_bins_have_bootstrap_intervals_around_the_fraction():
    _, s, y = _synthetic_rows(n=600, seed=2)
    b = cc.binned(s, y, n_bins=6, seed=0)
    assert sum(b["n"]) == 600 and len(b["edges"]) == 7
    for f, lo, hi in zip(b["fraction"], b["ci95_low"], b["ci95_high"]):
        assert lo <= f <= hi and 0 <= lo and hi <= 1
    # Deterministic with the seed.
    assert cc.binned(s, y, n_bins=6, seed=0) == b
    # A bin of identical outcomes gets the rule-of-three bound, not a zero-width interval.
    one = cc.binned(np.array([1.0, 2, 3, 4]), np.array([1, 1, 1, 1], bool), n_bins=1)
    assert one["ci95_low"][0] == pytest.approx(0.25) and one["ci95_high"][0] == 1.0


def test_analysis_and_plot(tmp_path):
    rows, s, y = _synthetic_rows()
    result = cc.analyse(rows, n_bins=8, n_boot=10, seed=0)
    assert result["counts"]["executions"] == 400 and result["counts"]["ik_infeasible"] == len(rows)
    assert set(result["by_kind"]) == {"overhead", "side"}
    band = result["band"]
    assert np.all(np.array(band["low"]) <= np.array(band["high"]) + 1e-12)
    assert result["fit"]["log_loss"] < result["constant_log_loss"]
    path = tmp_path / "cal.png"
    cc.plot_calibration(result, path)
    assert path.stat().st_size > 10_000
    doc = cc.calibration_document(result, rows, {"function": "test"})
    text = json.dumps(doc)
    cal_path = tmp_path / "cluster.json"
    cal_path.write_text(text)
    cal = load_calibration(cal_path)
    assert isinstance(cal, ScoreCalibration) and cal is not FALLBACK_CALIBRATION
    np.testing.assert_allclose(cal.probability(s[:5]), cc.logistic(s[:5], **doc["parameters"]))
    with pytest.raises(ValueError):
        cc.analyse(rows[:1])


def test_grasp_order_starts_with_the_best_and_spans_the_scores():
    scores = np.linspace(240, 10, 30)
    order = cc.grasp_order(scores, 2, np.random.default_rng(0))
    assert order[0] == 0 and sorted(order) == list(range(30))
    assert 1 <= order[1] <= 15 and 15 <= order[2] <= 29  # one from each half of the rest
    np.testing.assert_array_equal(order, cc.grasp_order(scores, 2, np.random.default_rng(0)))
    assert len(cc.grasp_order(np.zeros(0), 2, np.random.default_rng(0))) == 0


def test_jobs_are_stable_and_the_test_set_is_refused(tmp_path):
    a = cc.make_jobs(["can_soda", "mug_thin"], 2, seed=3)
    b = cc.make_jobs(["mug_thin"], 2, seed=3)
    assert a[2:] == b and len({j.key for j in a}) == 4
    assert all(0.58 <= j.x <= 0.75 and abs(j.y) <= 0.15 for j in a)
    with pytest.raises(ValueError, match="test-set"):
        cc.run_cluster_calibration(names=["can_soup"], work_dir=tmp_path, out_dir=tmp_path)


def test_the_calibration_scenes_carry_the_error_model(tmp_path, monkeypatch):
    """With an error model every scene draws its errors (perception and execution see them) and the rows go
    to a file of their own; the exact world keeps the plain keys and file."""
    from drake_grasp.errors import preset

    seen = {}

    class Stop(Exception):
        pass

    def capture(jobs, results_path, function, **kw):
        seen["jobs"], seen["path"] = list(jobs), Path(results_path)
        raise Stop

    monkeypatch.setattr(cc, "run_jobs", capture)
    for errors in (None, preset("exact"), preset("pr2")):
        with pytest.raises(Stop):
            cc.run_cluster_calibration(names=["can_soda"], scenes_per_object=2, errors=errors, work_dir=tmp_path,
                                       out_dir=tmp_path)
        scenarios = [job.scenario() for job in seen["jobs"]]
        if errors is None or errors == preset("exact"):
            assert all(s.errors == preset("exact") for s in scenarios)
            assert all(job.key.count("/") == 2 for job in seen["jobs"]) and seen["path"].name.endswith("-e3.jsonl")
            plain = seen["path"]
        else:
            assert all(s.errors == errors for s in scenarios)
            assert all(job.key.endswith(cc._errors_tag(errors)) for job in seen["jobs"])
            assert seen["path"] != plain and cc._errors_tag(errors) in seen["path"].name


def _fake_job(job, scale=1.0):
    return {"v": cc.ROW_VERSION, "key": job.key, "value": scale * job.x}


def test_run_jobs_resumes(tmp_path):
    jobs = cc.make_jobs(["can_soda", "mug_thin"], 2, seed=0)
    path = tmp_path / "rows.jsonl"
    first = cc.run_jobs(jobs[:2], path, _fake_job, progress=False)
    with open(path, "a") as f:
        f.write('{"v": 1, "key": "truncated"')  # an interrupted write
    calls = []

    def counting(job, scale=1.0):
        calls.append(job.key)
        return _fake_job(job, scale)

    rows = cc.run_jobs(jobs, path, counting, progress=False)
    assert calls == [j.key for j in jobs[2:]]  # only the new ones ran
    assert [r["key"] for r in rows] == [j.key for j in jobs] and rows[:2] == first


def test_random_grasps_are_rigid_and_seeded():
    from drake_grasp.perception.segmentation import Cluster

    X_WB = np.eye(4)
    X_WB[:3, 3] = [0.65, 0.0, 0.72]
    c = Cluster(np.zeros((1, 3)), np.zeros(3), X_WB, np.array([0.1, 0.05, 0.1]))
    X = cc.random_grasps_near(c, 50, np.random.default_rng(1))
    R = X[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_array_equal(X, cc.random_grasps_near(c, 50, np.random.default_rng(1)))


@pytest.mark.slow
def test_cluster_planner_grasps_a_can_through_the_station():
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import run_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="can_soup", x=0.64, y=-0.05, yaw=0.4)]
    report = run_scenario(scenario, planner="cluster", max_tries=5)
    json.dumps(report.to_dict())
    assert report.success, report.reason
    (attempt,) = report.attempts
    assert attempt.grasp["source"] == "cluster" and report.plan["n_grasps"] > 0
    assert attempt.detections == []  # the cluster planner uses no recognition


def test_execution_key_follows_how_grasps_are_executed(monkeypatch):
    from drake_grasp.execution import robot
    from drake_grasp.experiments.trials import execution_key

    before = execution_key()
    assert before == execution_key()
    monkeypatch.setattr(robot, "DEFAULT_GRIP_FORCE", robot.DEFAULT_GRIP_FORCE + 1.0)
    assert execution_key() != before
    monkeypatch.undo()
    monkeypatch.setattr(robot, "model_digest", lambda: "another-robot")
    assert execution_key() != before
