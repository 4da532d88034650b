"""The drake-grasp command line: JSON contracts and clear errors."""

import json

import pytest

from drake_grasp.cli import main
from drake_grasp.objects import models as object_models
from drake_grasp.objects.models import load_database


def test_models_json(capsys):
    assert main(["models", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["models"]
    assert len(rows) >= 70
    assert {"name", "class", "dimensions", "symmetric", "test_set"} <= set(rows[0])
    assert sum(r["test_set"] for r in rows) == 25


def test_models_table(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "25 in the test set" in out


def test_scene_json_report(tmp_path, capsys):
    name = sorted(object_models.test_set())[0]
    out = tmp_path / "scene.json"
    cloud = tmp_path / "cloud.ply"
    assert main(["scene", "--object", name, "--x", "0.68", "--y", "0.05", "--yaw", "0.3",
                 "--seed", "2", "--json", str(out), "--save-cloud", str(cloud)]) == 0
    report = json.loads(out.read_text())
    assert report == json.loads(capsys.readouterr().out)
    assert report["object"] == name
    assert set(report["true_pose"]) == {"x", "y", "z", "yaw"}
    assert report["true_pose"]["x"] == pytest.approx(0.68, abs=0.003)
    assert report["table_height"] == 0.72
    assert report["n_cloud_points"] > 1000
    (cluster,) = report["clusters"]
    assert cluster["n_points"] >= 300 and len(cluster["centroid"]) == 3 and len(cluster["extents"]) == 3
    assert {"render_s", "segment_s"} <= set(report["timings"])
    import open3d as o3d

    assert len(o3d.io.read_point_cloud(str(cloud)).points) == report["n_cloud_points"]


def test_scene_meshcat_draws_clusters(tmp_path):
    from pydrake.geometry import Meshcat

    from drake_grasp.cli import run_scene
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=sorted(object_models.test_set())[0])]
    meshcat = Meshcat()
    report = run_scene(scenario, meshcat=meshcat)
    assert len(report["clusters"]) == 1
    assert meshcat.HasPath("/drake/perception/cloud")
    assert meshcat.HasPath("/drake/perception/clusters/0/points")
    assert meshcat.HasPath("/drake/perception/clusters/0/box")
    assert meshcat.HasPath("/drake/visualizer")  # the scene itself
    html = meshcat.StaticHtml()
    assert len(html) > 10000


def test_unknown_object_is_a_clear_error(capsys):
    assert main(["scene", "--object", "no_such_model"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "no_such_model" in err


def test_unreadable_mesh_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    assert main(["scene", "--object-mesh", str(bad)]) == 2
    assert "error:" in capsys.readouterr().err


def test_missing_mesh_file(tmp_path, capsys):
    assert main(["scene", "--object-mesh", str(tmp_path / "nope.stl")]) == 2
    assert "mesh file not found" in capsys.readouterr().err


def test_object_off_the_table(capsys):
    name = sorted(load_database())[0]
    assert main(["scene", "--object", name, "--x", "3.0"]) == 2
    assert "not above the table" in capsys.readouterr().err


def test_scene_needs_an_object(capsys):
    assert main(["scene"]) == 2
    assert "--object" in capsys.readouterr().err


def test_execute_one_side_grasp(tmp_path, capsys):
    out = tmp_path / "exec.json"
    # A side grasp at mid-height of the soup can, approaching along +x, fingers closing along y.
    status = main(["execute", "--object", "can_soup", "--grasp", "0.65 0 0.77 1 0 0 0 0.07",
                   "--json", str(out)])
    report = json.loads(out.read_text())
    assert status == 0, report["reason"]
    assert report["success"] and report["executed_index"] == 0 and report["tried"] == 1
    assert report["lift_height"] >= 0.05
    assert {"ik_s", "execute_s", "sim_time_s"} <= set(report["timings"])
    assert {"object", "true_pose", "table_height", "ik_failures", "reason"} <= set(report)


@pytest.mark.parametrize("grasp", ["1 2 3", "0.65 0 0.77 0 0 0 0 0.07", "0.65 0 nan 1 0 0 0 0.07"])
def test_execute_rejects_malformed_grasps(grasp, capsys):
    assert main(["execute", "--object", "can_soup", "--grasp", grasp]) == 2
    assert "error:" in capsys.readouterr().err


def test_execute_missing_grasp_file(tmp_path, capsys):
    assert main(["execute", "--object", "can_soup", "--grasps", str(tmp_path / "none.npz")]) == 2
    assert "grasp file not found" in capsys.readouterr().err


def test_recognize_json(tmp_path, capsys):
    out = tmp_path / "rec.json"
    assert main(["recognize", "--object", "can_soup", "--top", "5", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["true_model"] == "can_soup"
    assert 1 <= len(report["detections"]) <= 5
    for d in report["detections"]:
        assert {"model", "pose", "score", "probability"} <= set(d)
        assert 0.0 <= d["probability"] <= 1.0
    scores = [d["score"] for d in report["detections"]]
    assert scores == sorted(scores)
    assert "recognize_s" in report["timings"]


def test_recognize_exclude_self_leaves_the_true_model_out(tmp_path, capsys):
    out = tmp_path / "rec.json"
    assert main(["recognize", "--object", "can_soup", "--exclude-self", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert all(d["model"] != "can_soup" for d in report["detections"])


def test_recognize_saved_cloud(tmp_path, capsys):
    cloud = tmp_path / "cloud.ply"
    assert main(["scene", "--object", "mug_tall", "--save-cloud", str(cloud)]) == 0
    capsys.readouterr()
    assert main(["recognize", "--cloud", str(cloud), "--top", "3"]) == 0
    assert len(json.loads(capsys.readouterr().out)["detections"]) == 3


def test_recognize_missing_cloud(tmp_path, capsys):
    assert main(["recognize", "--cloud", str(tmp_path / "none.ply")]) == 2
    assert "cloud file not found" in capsys.readouterr().err


def test_db_status_lists_every_model(capsys):
    assert main(["db", "status", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["models"]
    assert len(rows) == len(load_database())
    assert {"model", "grasps", "config_hash", "up_to_date"} <= set(rows[0])


def test_database_planner_needs_an_object_not_a_cloud(tmp_path, capsys):
    cloud = tmp_path / "c.ply"
    cloud.write_text("ply\n")
    assert main(["plan", "--planner", "database", "--cloud", str(cloud)]) == 2
    assert "--planner database needs --object" in capsys.readouterr().err


def test_calibrate_cluster_and_grasps_reach_their_runners(monkeypatch, capsys):
    """The long calibrations are wired to their library functions with the options given (the runs
    themselves write models/calibration and are not repeated in the test suite)."""
    from drake_grasp.calibration import cluster as cluster_calibration
    from drake_grasp.calibration import grasps as grasp_calibration

    import inspect

    seen = {}

    def stand_in(key, real, result):
        def run(*args, **kw):
            inspect.signature(real).bind(*args, **kw)  # the CLI calls the real function's parameters
            seen[key] = kw
            return result
        return run

    monkeypatch.setattr(cluster_calibration, "run_cluster_calibration",
                        stand_in("cluster", cluster_calibration.run_cluster_calibration,
                                 {"json": "j", "png": "p", "summary": {}}))
    monkeypatch.setattr(grasp_calibration, "run_grasp_calibration",
                        stand_in("grasps", grasp_calibration.run_grasp_calibration,
                                 {"parameters": {}, "n_grasps": 1, "success_rate": 1.0, "success_rate_q0": None}))
    assert main(["calibrate", "cluster", "--scenes-per-object", "1", "--executions-per-scene", "2",
                 "--workers", "2", "--seed", "5", "--analyse-only"]) == 0
    assert seen["cluster"] == {"scenes_per_object": 1, "seed": 5, "workers": 2, "scheduler": None,
                               "executions_per_scene": 2, "analyse_only": True}
    assert main(["calibrate", "grasps", "--grasps", "400", "--scheduler", "tcp://h:1"]) == 0
    assert seen["grasps"] == {"n_grasps": 400, "workers": 1, "scheduler": "tcp://h:1", "seed": 0}


def test_calibrate_grasps_refuses_too_few(capsys):
    assert main(["calibrate", "grasps", "--grasps", "5"]) == 2
    assert "at least 20" in capsys.readouterr().err


def test_bench_cluster_times_planning_and_evaluation(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "cluster", "--objects", "can_soup", "--json", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["clusters"] == 1 and summary["n_eval"] == 1000
    for key in ("plan_ms_cpu_median", "eval_ms_cpu_median", "eval_near_plan_ms_cpu_median"):
        assert summary[key] > 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["object"] == "can_soup" and row["n_grasps"] > 0 and row["near_plan_accepted"] > 0


def test_bench_unknown_object_is_a_clear_error(capsys):
    assert main(["bench", "database", "--objects", "no_such_model"]) == 2
    assert "no_such_model" in capsys.readouterr().err


def test_plan_keeps_a_scenario_files_seed(tmp_path, capsys):
    path = tmp_path / "scene.yaml"
    path.write_text("objects:\n  - {model: can_soup, x: 0.65, y: 0.0}\nseed: 7\n")

    def cloud_size(*extra):
        main(["plan", "--planner", "cluster", "--scenario", str(path), *extra])
        return json.loads(capsys.readouterr().out)["n_cloud_points"]

    own = cloud_size()
    assert own == cloud_size("--seed", "7")  # the file's seed is used when --seed is not given
    assert own != cloud_size("--seed", "0")  # and --seed overrides it (other stereo noise)


def test_run_needs_an_object_or_a_scenario(capsys):
    assert main(["run", "--planner", "cluster"]) == 2
    assert "--scenario" in capsys.readouterr().err


def test_collaborative_plan_in_the_novel_condition_leaves_the_object_out(tmp_path, capsys):
    out = tmp_path / "plan.json"
    assert main(["plan", "--planner", "collaborative", "--object", "can_soup", "--novel", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["condition"] == "novel" and report["n_grasps"] > 0
    assert "can_soup" not in [d["model"] for d in report["detections"]]
    assert report["representations"][0] == "cluster" and abs(sum(report["weights"]) - 1.0) < 1e-3
    confidences = [g["confidence"] for g in report["grasps"]]
    assert confidences == sorted(confidences, reverse=True) and min(confidences) >= 0.3


def test_collaborative_conditions_exclude_each_other(capsys):
    assert main(["plan", "--planner", "collaborative", "--object", "can_soup", "--novel", "--oracle"]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_bench_planners_reaches_its_runner(monkeypatch, capsys):
    import inspect

    from drake_grasp.planning import collaborative as collaborative_planner

    real, seen = collaborative_planner.compare_planners, {}

    def stand_in(*args, **kw):
        inspect.signature(real).bind(*args, **kw)
        seen["call"] = (args, kw)
        return {"summary": {"objects": 1, "novel/naive": 0}, "rows": []}

    monkeypatch.setattr(collaborative_planner, "compare_planners", stand_in)
    assert main(["bench", "planners", "--objects", "can_soup", "--workers", "2"]) == 0
    assert seen["call"] == ((["can_soup"],), {"seed": 0, "workers": 2})
    assert json.loads(capsys.readouterr().out)["novel/naive"] == 0
