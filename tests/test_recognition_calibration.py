"""Recognition calibration (Fig. 3): binning, fits, calibration error, resumable jobs, the written curve."""

import json
import math

import numpy as np
import pytest

from drake_grasp.calibration import recognition as rc
from drake_grasp.curves import RecognitionCalibration, load_recognition_calibration as load_calibration


def _synthetic_outcomes(n=4000, seed=0, k=0.9, s0=0.003, w=0.0004):
    rng = np.random.default_rng(seed)
    scores = rng.uniform(0.0005, 0.008, n)
    truth = RecognitionCalibration("logistic", {"k": k, "s0": s0, "w": w})
    correct = rng.random(n) < truth.probability(scores)
    return scores, correct, truth


def _fake_rows(seed=0, n_objects=20, per_object=30):
    """Result rows shaped like process_job's, from a known logistic truth."""
    rng = np.random.default_rng(seed)
    truth = RecognitionCalibration("logistic", {"k": 0.95, "s0": 0.0028, "w": 0.0003})
    names = [f"can_{i:02d}" for i in range(n_objects)]
    rows = []
    for name in names:
        for i in range(per_object):
            s = float(rng.uniform(0.0008, 0.006))
            top = name if rng.random() < truth.probability(s) else "other"
            rows.append({"object": name, "index": i, "seed": i, "key": f"{name}/{i}/{i}",
                         "database": [[top, s, 0.6, 0.0, 0.0]], "novel": [["other", s + 0.001, 0.6, 0.0, 0.0]]})
    return rows, truth


def test_bins_count_and_bound_the_fraction_correct():
    scores = np.array([0.1, 0.2, 0.25, 0.7, 0.9, 1.5])
    correct = np.array([True, False, True, True, True, False])
    b = rc.bin_outcomes(scores, correct, np.array([0.0, 0.5, 1.0]))
    assert b["n"].tolist() == [3, 3]  # 1.5 beyond the last edge joins the last bin
    assert b["n_correct"].tolist() == [2, 2]
    np.testing.assert_allclose(b["fraction"], [2 / 3, 2 / 3])
    assert np.all(b["ci95_low"] < b["fraction"]) and np.all(b["fraction"] < b["ci95_high"])
    # Clopper-Pearson for 2 of 3: [0.094, 0.992]
    assert b["ci95_low"][0] == pytest.approx(0.0943, abs=1e-3) and b["ci95_high"][0] == pytest.approx(0.9916, abs=1e-3)
    all_right = rc.bin_outcomes(np.array([0.1, 0.2]), np.array([True, True]), np.array([0.0, 1.0]))
    assert all_right["ci95_high"][0] == 1.0 and all_right["ci95_low"][0] == pytest.approx(0.025 ** 0.5, abs=1e-6)


def test_logistic_fit_recovers_a_known_curve():
    scores, correct, truth = _synthetic_outcomes()
    params = rc.fit_logistic(scores, correct)
    fitted = RecognitionCalibration("logistic", params)
    s = np.linspace(0.0005, 0.008, 200)
    assert np.max(np.abs(fitted.probability(s) - truth.probability(s))) < 0.06
    assert rc.expected_calibration_error(fitted.probability(scores), correct) < 0.03


def test_two_gaussian_fit_recovers_class_densities():
    rng = np.random.default_rng(1)
    good = rng.normal(0.0023, 0.0006, 3000)
    bad = rng.normal(0.0035, 0.0008, 1000)
    scores = np.concatenate([good, bad])
    correct = np.concatenate([np.ones(3000, bool), np.zeros(1000, bool)])
    p = rc.fit_two_gaussians(scores, correct)
    assert p["correct_mean"] == pytest.approx(0.0023, abs=5e-5)
    assert p["incorrect_sd"] == pytest.approx(0.0008, abs=6e-5)
    assert 0.8 < p["k"] <= 1.0
    with pytest.raises(ValueError, match="at least 3"):
        rc.fit_two_gaussians(scores[:10], correct[:10])


def test_expected_calibration_error():
    p = np.full(1000, 0.7)
    correct = np.arange(1000) < 700
    assert rc.expected_calibration_error(p, correct) == pytest.approx(0.0)
    assert rc.expected_calibration_error(np.full(10, 0.9), np.zeros(10, bool)) == pytest.approx(0.9)
    assert math.isnan(rc.expected_calibration_error(np.zeros(0), np.zeros(0, bool)))


def test_object_split_and_jobs_are_deterministic():
    names = [f"m{i}" for i in range(40)]
    fit, hold = rc.split_objects(names, 0.25, seed=3)
    assert len(hold) == 10 and not set(fit) & set(hold) and set(fit) | set(hold) == set(names)
    assert rc.split_objects(names, 0.25, seed=3) == (fit, hold)
    jobs = rc.make_jobs(["can_soup", "mug_thin"], 3, seed=5)
    assert jobs == rc.make_jobs(["can_soup", "mug_thin"], 3, seed=5)
    alone = rc.make_jobs(["mug_thin"], 3, seed=5)
    assert [j for j in jobs if j.name == "mug_thin"] == alone  # independent of the other models
    assert len({j.key for j in jobs}) == 6
    assert all(0.58 <= j.x <= 0.75 and -0.15 <= j.y <= 0.15 for j in jobs)


def test_analysis_fits_and_reports_holdout_error(tmp_path):
    rows, truth = _fake_rows()
    classes = {r["object"]: "can" for r in rows} | {"other": "box"}
    result = rc.analyse(rows, n_bins=25, holdout_fraction=0.25, seed=0, classes=classes)
    assert result["kind"] in ("logistic", "two_gaussians")
    # Every cloud gives two results: database condition and novel condition (always incorrect).
    assert len(result["bins"]["n"]) == 25 and result["bins"]["n"].sum() == 2 * len(rows)
    assert result["holdout"]["n_clouds"] == 150 and result["holdout"]["n_results"] == 300
    assert len(result["holdout_by_object"]["objects"]) == 5
    assert result["holdout"]["ece"] < 0.1 and result["holdout_by_object"]["ece"] < 0.15
    only = rc.analyse(rows, include_novel=False, classes=classes)
    assert only["bins"]["n"].sum() == len(rows) and only["holdout"]["ece"] < 0.1
    fitted = RecognitionCalibration(only["kind"], only["parameters"])
    s = np.linspace(0.001, 0.005, 50)
    assert np.max(np.abs(fitted.probability(s) - truth.probability(s))) < 0.12
    assert result["novel"]["n_clouds"] == len(rows) and result["novel"]["sibling_rate"] == 0.0
    # The written document is plain JSON and load_calibration reads it back as the same curve.
    doc = rc.calibration_document(result, rows, {"function": "test"})
    path = tmp_path / "recognition.json"
    path.write_text(rc.dump_document(doc))
    assert json.loads(path.read_text())["data"] == json.loads(json.dumps(doc))["data"]
    cal = load_calibration(path)
    s = np.linspace(0.0, 0.01, 50)
    np.testing.assert_allclose(cal.probability(s),
                               RecognitionCalibration(result["kind"], result["parameters"]).probability(s), atol=1e-8)
    assert {d["split"] for d in doc["data"]} == {"fit", "holdout"}
    rc.plot_calibration(result, tmp_path / "recognition.png")
    assert (tmp_path / "recognition.png").stat().st_size > 10_000


def test_run_jobs_resumes_from_its_results_file(tmp_path, monkeypatch):
    calls = []

    def fake_process(job, **kw):
        calls.append(job.key)
        return {"v": rc.ROW_VERSION, "key": job.key, "object": job.name, "index": job.index}

    monkeypatch.setattr(rc, "process_job", fake_process)
    jobs = rc.make_jobs(["can_soup", "mug_thin"], 2)
    path = tmp_path / "rows.jsonl"
    rows = rc.run_jobs(jobs[:3], path, progress=False)
    assert len(rows) == 3 and len(calls) == 3
    with open(path, "a") as f:
        f.write('{"v": 1, "key": "half a li')  # an interrupted write is skipped, not fatal
    rows = rc.run_jobs(jobs, path, progress=False)
    assert [r["key"] for r in rows] == [j.key for j in jobs]
    assert len(calls) == 4  # only the missing job ran


def test_calibration_refuses_test_set_models():
    with pytest.raises(ValueError, match="test-set"):
        rc.run_recognition_calibration(names=["can_soup"], clouds_per_object=1, progress=False)


def test_one_rendered_cloud_end_to_end(tmp_path):
    job = rc.make_jobs(["can_beans"], 1, seed=0)[0]
    row = rc.process_job(job, cloud_dir=str(tmp_path))
    assert row["n_points"] >= 300
    assert row["database"][0][0] == "can_beans"
    assert "can_beans" not in [d[0] for d in row["novel"]]
    tx, ty, _ = row["true_pose"]
    assert math.hypot(row["database"][0][2] - tx, row["database"][0][3] - ty) < 0.006
    again = rc.rerecognize_rows([row], tmp_path, progress=False)[0]
    assert again["database"] == row["database"]  # deterministic from the saved cluster
