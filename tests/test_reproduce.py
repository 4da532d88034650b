"""drake-grasp reproduce (issue 12): the ground truth, the Fig. 8/9 statistics, and the quick run end to end."""

import json
import shutil

import numpy as np
import pytest

from drake_grasp.curves import GraspCalibration
from drake_grasp.experiments import reproduce as R

#: P = 1 for every positive quality, 0 otherwise (a step like the committed curve, ceiling 1).
STEP = GraspCalibration(1.0, -0.2, 1e-4, "test")


def _pose(x=0.66, y=-0.04, yaw=0.7, z=0.72):
    X = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    X[:2, :2] = [[c, -s], [s, c]]
    X[:3, 3] = [x, y, z]
    return X


# ---------------------------------------------------------------------------------------------------
# Ground truth


@pytest.fixture(scope="module")
def can_grasps():
    from drake_grasp.planning.grasp_database import load_model_grasps

    g = load_model_grasps("can_soup")
    best = np.flatnonzero(g.confidence >= 0.99)[:6]
    assert len(best) == 6
    return g, best


def test_ground_truth_of_stored_grasps_on_the_true_model_is_high_and_equals_eq4(can_grasps):
    g, best = can_grasps
    X_WO = _pose()
    truth = R.ground_truth(X_WO @ g.X_OG[best], g.width[best], "can_soup", X_WO)
    assert truth.shape == (6,)
    assert np.all(truth > 0.9)
    # The database's confidences are Eq. 4 on the model: the same computation at any pose.
    np.testing.assert_allclose(truth, g.confidence[best], atol=1e-4)
    again, quality = R.ground_truth(X_WO @ g.X_OG[best], g.width[best], "can_soup", X_WO, return_quality=True)
    assert quality.shape == (6, 7) and np.all(quality[:, 0] > 0)
    np.testing.assert_allclose(R.ground_truth_from_qualities(quality), again)


@pytest.mark.parametrize("shift", [(0.05, 0, 0), (-0.05, 0, 0), (0, 0.05, 0), (0, -0.05, 0)])
def test_ground_truth_of_a_grasp_shifted_5cm_off_the_object_is_zero(can_grasps, shift):
    g, best = can_grasps
    X_WO = _pose()
    X_WG = X_WO @ g.X_OG[best]
    X_WG[:, :3, 3] += shift  # 5 cm sideways in the world: off the 6.7 cm can
    truth = R.ground_truth(X_WG, g.width[best], "can_soup", X_WO)
    assert np.all(truth < 0.02)


def test_ground_truth_depends_on_the_true_pose(can_grasps):
    g, best = can_grasps
    X_WO = _pose()
    elsewhere = _pose(x=0.80)  # the object is really 14 cm further away: every grasp misses
    assert np.all(R.ground_truth(X_WO @ g.X_OG[best], g.width[best], "can_soup", elsewhere) < 0.02)


def test_ground_truth_bad_input():
    X = np.eye(4)[None]
    with pytest.raises(ValueError, match="shape"):
        R.ground_truth(np.eye(3), None, "can_soup", np.eye(4))
    with pytest.raises(ValueError, match="X_WO"):
        R.ground_truth(X, None, "can_soup", np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        R.ground_truth(np.full((1, 4, 4), np.nan), None, "can_soup", np.eye(4))
    with pytest.raises(ValueError, match="widths"):
        R.ground_truth(X, -1.0, "can_soup", np.eye(4))
    assert R.ground_truth(np.zeros((0, 4, 4)), None, "can_soup", np.eye(4)).shape == (0,)


def test_ground_truth_from_qualities_by_hand():
    q = np.array([[0.1] * 7, [0.1, 0, 0, 0, 0, 0, 0], [0, 0.1, 0.1, 0, 0, 0, 0], [0.0] * 7])
    np.testing.assert_allclose(R.ground_truth_from_qualities(q, STEP), [1.0, 3 / 9, 2 / 9, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        R.ground_truth_from_qualities(np.zeros((2, 6)), STEP)
    with pytest.raises(ValueError, match="non-finite"):
        R.ground_truth_from_qualities(np.full((1, 7), np.inf), STEP)


# ---------------------------------------------------------------------------------------------------
# Statistics on synthetic arrays (answers worked out by hand)

CONF = [0.2, 0.5, 0.7, 0.9]
TRUTH = [0.9, 0.1, 0.85, 0.95]


def test_threshold_curve_fig8():
    th = [0.0, 0.6, 0.8, 0.95]
    # t = 0.8: all four -> 3 good; >= 0.6: {0.7, 0.9} both good; >= 0.8: {0.9} good; >= 0.95: none.
    np.testing.assert_allclose(R.threshold_curve(CONF, TRUTH, th, 0.8), [0.75, 1.0, 1.0, np.nan])
    # t = 0.9: ground truths 0.9 and 0.95 count (inclusive).
    np.testing.assert_allclose(R.threshold_curve(CONF, TRUTH, th, 0.9), [0.5, 0.5, 1.0, np.nan])
    with pytest.raises(ValueError, match="same length"):
        R.threshold_curve([0.1, 0.2], [0.3], th, 0.8)
    with pytest.raises(ValueError, match="finite"):
        R.threshold_curve([np.nan], [0.3], th, 0.8)


def test_fraction_confident_good_fig9():
    assert R.fraction_confident_good(CONF, TRUTH) == 1.0
    # Boundaries are inclusive: 0.6 counts as confident and 0.8 as good; 0.59 is left out.
    assert R.fraction_confident_good([0.6, 0.61, 0.59], [0.8, 0.79, 1.0]) == 0.5
    assert np.isnan(R.fraction_confident_good([0.1, 0.2], [1.0, 1.0]))


def test_bootstrap_over_objects():
    conf = [0.9, 0.9, 0.9, 0.9, 0.1]
    truth = [1.0, 0.9, 0.1, 0.2, 1.0]
    groups = ["a", "a", "b", "b", "b"]
    out = R.bootstrap_over_objects(conf, truth, groups, n_boot=4000, seed=1)
    # a: 2 confident, 2 good; b: 2 confident, 0 good (its unconfident good grasp does not count).
    assert out["value"] == 0.5 and out["n"] == 4 and out["n_groups"] == 2
    # Resamples are aa (1), bb (0) or ab (0.5), a quarter, a quarter and a half of the time.
    assert out["low"] == 0.0 and out["high"] == 1.0
    assert out == R.bootstrap_over_objects(conf, truth, groups, n_boot=4000, seed=1)  # deterministic
    one = R.bootstrap_over_objects([0.9, 0.7], [0.9, 0.1], ["a", "a"], n_boot=50)
    assert one["value"] == one["low"] == one["high"] == 0.5
    none = R.bootstrap_over_objects([0.1], [0.9], ["a"], n_boot=50)
    assert np.isnan(none["value"]) and np.isnan(none["low"]) and none["n"] == 0
    with pytest.raises(ValueError, match="groups"):
        R.bootstrap_over_objects(conf, truth, ["a"], n_boot=10)


def test_agreement_by_hand():
    a = R.agreement([0.9, 0.8, 0.2, 0.1], [True, False, True, False])
    # Lifted {0.9, 0.2} against dropped {0.8, 0.1}: 3 of 4 pairs ordered right.
    assert a["auc"] == pytest.approx(0.75)
    assert a["brier"] == pytest.approx((0.01 + 0.64 + 0.64 + 0.01) / 4)
    assert a["accuracy"] == 0.5 and a["lifted_rate"] == 0.5 and a["mean_probability"] == pytest.approx(0.5)
    assert (a["predicted_lift_and_lifted"], a["predicted_lift_not_lifted"], a["predicted_fail_lifted"],
            a["predicted_fail_not_lifted"]) == (1, 1, 1, 1)
    assert np.isnan(R.agreement([0.5, 0.6], [True, True])["auc"])  # no dropped grasp to compare
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        R.agreement([1.5], [True])
    with pytest.raises(ValueError, match="booleans"):
        R.agreement([0.5], [2])


def test_physics_fig9_weights_each_execution_by_its_stratum():
    cell = "novel/naive"
    # Returned: 8 grasps of ground truth 0.1 (stratum 0) and 2 of 0.9 (stratum 3), all confident.
    scenes = [{"object": "a", "cells": {cell: {"n": 5, "confidence": [0.95] * 5, "ground_truth": [0.1] * 4 + [0.9]}}},
              {"object": "b", "cells": {cell: {"n": 5, "confidence": [0.95] * 4 + [0.5],
                                               "ground_truth": [0.1] * 4 + [0.9]}}}]
    # Executed: two of stratum 0 (one lifted) and both of stratum 3 (lifted, one of them not confident).
    physics = [{"cell": cell, "model": "a", "ground_truth": 0.1, "confidence": 0.95, "success": True},
               {"cell": cell, "model": "b", "ground_truth": 0.1, "confidence": 0.95, "success": False},
               {"cell": cell, "model": "a", "ground_truth": 0.9, "confidence": 0.95, "success": True},
               {"cell": cell, "model": "b", "ground_truth": 0.9, "confidence": 0.5, "success": True},
               {"cell": "novel/collaborative", "model": "a", "ground_truth": 0.9, "confidence": 0.9, "success": False}]
    d = R.physics_fig9(scenes, physics, cell, n_boot=200)
    # Weights 8/2 = 4 (stratum 0) and 2/2 = 1 (stratum 3); confident: 4 lifted + 4 not + 1 lifted.
    assert d["value"] == pytest.approx(5 / 9) and d["unweighted"] == pytest.approx(2 / 3)
    assert (d["n"], d["n_executed"], d["n_groups"]) == (3, 4, 2)
    assert d["low"] <= d["value"] <= d["high"]
    assert (d["low"], d["high"]) == (0.0, 1.0)  # object a twice: 10 / 10; b twice: 0 / 8
    none = R.physics_fig9(scenes, [], cell)
    assert none["n"] == 0 and np.isnan(none["value"])


def test_perturbation_mask_and_stats():
    q = np.array([[0.1, 0.1, 0.1, 0.0, 0.0, 0.1, 0.1], [0.1] * 7, [0.0, 0.1, 0, 0, 0.1, 0, 0]])
    masks = R.perturbation_mask(q)
    np.testing.assert_array_equal(masks, [0b1100111, 0b1111111, 0b0010010])
    st = R.perturbation_stats(masks)
    np.testing.assert_allclose(st["accepted"], [2 / 3, 1, 2 / 3, 1 / 3, 2 / 3, 2 / 3, 2 / 3])
    assert st["closing_axis_both_rejected"] == pytest.approx(1 / 3) and st["n"] == 3
    assert R.perturbation_stats([])["n"] == 0


def test_stratified_sample_covers_every_bin():
    values = [0.05, 0.1, 0.15, 0.3, 0.6, 0.61, 0.62, 0.9]
    picked = R.stratified_sample(values, 4, seed=3)
    bins = np.searchsorted([0.25, 0.5, 0.75], np.asarray(values)[picked])
    assert sorted(bins.tolist()) == [0, 1, 2, 3]
    np.testing.assert_array_equal(picked, R.stratified_sample(values, 4, seed=3))
    assert len(R.stratified_sample(values, 20)) == len(values)


def test_physics_jobs_split_between_planners():
    def cell(n, gt):
        return {"n": n, "confidence": [0.9] * n, "ground_truth": [gt] * n, "width": [0.08] * n,
                "X_WG": [list(np.eye(4).reshape(-1))] * n, "source": ["x"] * n}

    row = {"key": "k", "object": "can_soup", "X_WO": list(np.eye(4).reshape(-1)), "X_WC": list(np.eye(4).reshape(-1)),
           "cells": {"database/collaborative": cell(2, 0.9), "database/naive": cell(50, 0.5),
                     "novel/collaborative": cell(0, 0.0), "novel/naive": cell(10, 0.2)}}
    jobs = R.physics_jobs([row], 6, "pr2", 0)
    cells = [j.cell for j in jobs]
    # database: collaborative has only 2, the naive planner takes the other 4; novel: naive alone, 6.
    assert cells.count("database/collaborative") == 2 and cells.count("database/naive") == 4
    assert cells.count("novel/naive") == 6 and "novel/collaborative" not in cells
    assert len({j.key for j in jobs}) == len(jobs)
    assert jobs == R.physics_jobs([row], 6, "pr2", 0)
    # Another grasp at the same rank (the scene planned again by changed code) is another job.
    moved = json.loads(json.dumps(row))
    moved["cells"]["database/collaborative"]["X_WG"][0][3] = 0.01
    again = {j.key: j for j in R.physics_jobs([moved], 6, "pr2", 0)}
    before = {j.key: j for j in jobs}
    changed = set(before) - set(again)
    assert len(changed) == 1 and before[changed.pop()].cell == "database/collaborative"


def test_executed_grasp_moves_by_the_camera_error():
    X_WG = _pose()
    assert np.allclose(R.executed_grasp(X_WG, _pose(0.1, 0.2, 1.0, 1.3), np.eye(4)), X_WG)
    X_CC = np.eye(4)
    X_CC[:3, 3] = [0.003, -0.002, 0.001]
    # The camera at the world origin, axes aligned: the perceived world (and the grasp) moves by -t.
    out = R.executed_grasp(X_WG, np.eye(4), X_CC)
    np.testing.assert_allclose(out[:3, 3], X_WG[:3, 3] - X_CC[:3, 3])
    np.testing.assert_allclose(out[:3, :3], X_WG[:3, :3])


def test_config_errors():
    with pytest.raises(ValueError, match="poses"):
        R.ReproduceConfig(poses=0)
    with pytest.raises(ValueError, match="objects"):
        R.ReproduceConfig(objects=())
    with pytest.raises(ValueError, match="explicit"):
        R.ReproduceConfig(explicit="fast")


# ---------------------------------------------------------------------------------------------------
# The quick run end to end


def _table_rows(path):
    rows = []
    for i, name in enumerate(["can_soup", "mug_tall", "jar_mason"]):
        rows.append({"key": f"{name}/0/{i}", "object": name, "results": {
            "database/collaborative": {"success": True, "reason": ""},
            "database/naive": {"success": i != 1, "reason": "" if i != 1 else "missed"},
            "novel/collaborative": {"success": True, "reason": ""},
            "novel/naive": {"success": i == 0, "reason": ""}}})
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")


EXPECTED_FILES = ["fig7_confidence_vs_truth.png", "fig8_threshold.png", "fig9_conditions.png", "physics_agreement.png",
                  "runtimes.png", "table_one.png", "fig3_recognition.png", "fig5_grasp_quality.png", "scenes.json",
                  "physics.json", "latency.json", "grasps.csv", "results.json", "report.md"]


def test_reproduce_quick_end_to_end(tmp_path, capsys):
    from drake_grasp.cli import main

    table = tmp_path / "trials.jsonl"
    _table_rows(table)
    out = tmp_path / "repro"
    assert main(["reproduce", "--quick", "--out", str(out), "--objects", "can_soup", "jar_mason", "--physics", "3",
                 "--table-one", str(table), "--json", str(tmp_path / "r.json")]) == 0
    result = json.loads((out / "results.json").read_text())
    assert sorted(result["files"]) == sorted(EXPECTED_FILES)
    for name in EXPECTED_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    s = result["summary"]
    scenes = json.loads((out / "scenes.json").read_text())
    assert [r["object"] for r in scenes] == ["can_soup", "jar_mason"]
    n_grasps = 0
    for cell in R.CELLS:  # every figure has data in every cell
        assert s["fig7"][cell]["n"] > 0, cell
        n_grasps += s["fig7"][cell]["n"]
        for t in ("0.7", "0.8", "0.9"):
            assert s["fig8"]["cells"][cell][t][0] is not None  # threshold 0: every returned grasp
        assert np.isfinite(s["fig9"]["cells"][cell]["value"]), cell
        assert s["fig9"]["cells"][cell]["n_groups"] == 2
        assert s["fig7"][cell]["perturbations"]["n"] == s["fig7"][cell]["n"]
    for r in scenes:
        for cell, cr in r["cells"].items():
            assert len(cr["confidence"]) == len(cr["ground_truth"]) == cr["n"]
            assert all(0.0 <= g <= 1.0 for g in cr["ground_truth"])
    # The naive planner's confidence is the Fig. 5 probability above 0.9.
    assert all(c > 0.9 for r in scenes for c in r["cells"]["database/naive"]["confidence"])
    assert len((out / "grasps.csv").read_text().splitlines()) == n_grasps + 1
    physics = json.loads((out / "physics.json").read_text())
    assert len(physics) == 6 and s["agreement"]["all"]["n"] == 6
    assert {p["cell"].split("/")[0] for p in physics} == {"database", "novel"}
    assert all(isinstance(p["success"], bool) and p["errors"]["friction"] for p in physics)
    rt = s["runtime"]
    for condition in ("database", "novel"):
        assert rt[condition]["plan"]["n"] == 2 and rt[condition]["plan"]["median"] > 0
        assert rt[condition]["explicit_plan_s"]["median"] > 0
    assert rt["offline"]["models"] >= 80
    table_cells = result["table_one"]["cells"]
    assert table_cells["database/naive"]["successes"] == 2 and table_cells["novel/naive"]["successes"] == 1
    report = (out / "report.md").read_text()
    for name in EXPECTED_FILES:
        if name.endswith(".png"):
            assert f"({name})" in report, name
    assert "quick run" in report and "Protocol differences" in report and "22/25" in report
    assert "Fig. 9" in capsys.readouterr().err

    # Resumable: a rerun reuses every piece (the work files do not grow) and gives the same figures' data.
    work = {p.name: p.read_text() for p in (out / "work").glob("*.jsonl")}
    assert len(work) == 3
    again = R.reproduce(out, R.ReproduceConfig.quick(["can_soup", "jar_mason"], physics_per_condition=3,
                                                     table_one=str(table)), progress=False)
    assert {p.name: p.read_text() for p in (out / "work").glob("*.jsonl")} == work
    assert json.dumps(again["summary"], default=R._plain, sort_keys=True) == json.dumps(s, sort_keys=True)

    # --replot redraws the figures and the report from the saved data alone: nothing runs again.
    report_before = (out / "report.md").read_text()
    for name in EXPECTED_FILES:
        if name.endswith(".png"):
            (out / name).unlink()
    (out / "report.md").write_text("")
    shutil.rmtree(out / "work")
    assert main(["reproduce", "--out", str(out), "--replot"]) == 0
    assert (out / "report.md").read_text() == report_before
    assert all((out / name).is_file() for name in EXPECTED_FILES) and not (out / "work").exists()
    replotted = json.loads((out / "results.json").read_text())
    assert replotted["calibration"]["grasps"].get("band95") and replotted["replotted_at"] is not None
    # A committed curve other than the one the grasps were scored with is not put in their report.
    replotted["calibration"]["grasps"]["parameters"] = {"a": 0.5, "m": 0.01, "s": 0.002}
    (out / "results.json").write_text(json.dumps(replotted))
    assert R.render(out)["calibration"]["grasps"] == replotted["calibration"]["grasps"]  # kept as stored
    assert main(["reproduce", "--out", str(tmp_path / "nothing"), "--replot"]) == 2
    assert "holds no finished reproduce run" in capsys.readouterr().err


def test_reproduce_cli_errors(tmp_path, capsys):
    from drake_grasp.cli import main

    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--objects", "no_such_model"]) == 2
    assert "unknown object model" in capsys.readouterr().err
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--poses", "0"]) == 2
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--table-one", str(tmp_path / "none.json")]) == 2


def test_explicit_planner_condition(tmp_path):
    """Fig. 9's extra condition: the collaborative planner evaluating the detections explicitly."""
    from drake_grasp.experiments import reproduce_plots
    from drake_grasp.experiments.trials import make_jobs

    (job,) = make_jobs(["can_soup"], 1, 0, salt="reproduce")
    row = R.run_scene(job, explicit_planner=True)
    explicit, regression = row["cells"]["database/collaborative_explicit"], row["cells"]["database/collaborative"]
    assert explicit["n"] > 0 and len(explicit["ground_truth"]) == explicit["n"]
    # Explicit and regression evaluation agree on the best grasps' neighbourhood: both rank high-truth grasps.
    assert np.mean(explicit["ground_truth"]) > 0.5 and np.mean(regression["ground_truth"]) > 0.5
    summary = R.summarize([row], [], [], n_boot=50)
    assert "database/collaborative_explicit" in summary["fig9"]["cells"]
    assert set(summary["fig9"]["cells"]) >= set(R.CELLS)
    files = reproduce_plots.write_all(tmp_path, [row], [], summary, None, {})
    assert all((tmp_path / f).stat().st_size > 0 for f in files)
