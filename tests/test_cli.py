"""The drake-grasp command line: JSON contracts, one --json convention, and clear errors."""

import json

import numpy as np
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
    assert capsys.readouterr().out == ""  # --json FILE writes the file, not stdout
    assert report["objects"] == [name]
    (pose,) = report["true_poses"]
    assert set(pose) == {"x", "y", "z", "yaw"}
    assert pose["x"] == pytest.approx(0.68, abs=0.003)
    assert report["table_height"] == 0.72
    assert report["n_cloud_points"] > 1000
    (cluster,) = report["clusters"]
    assert cluster["n_points"] >= 300 and len(cluster["centroid"]) == 3 and len(cluster["extents"]) == 3
    assert {"render_s", "segment_s"} <= set(report["timings"])
    import open3d as o3d

    assert len(o3d.io.read_point_cloud(str(cloud)).points) == report["n_cloud_points"]


def test_scene_meshcat_draws_clusters(tmp_path):
    from pydrake.geometry import Meshcat

    from drake_grasp.cli.main import scene_report
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=sorted(object_models.test_set())[0])]
    meshcat = Meshcat()
    report = scene_report(scenario, meshcat=meshcat)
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
    # A side grasp 6 cm up the soup can (10 cm tall), approaching along +x, fingers closing along y. Lower,
    # the forearm passes within millimetres of the perceived table and only some IK seeds clear it.
    status = main(["execute", "--object", "can_soup", "--grasp", "0.65 0 0.78 1 0 0 0 0.07",
                   "--json", str(out)])
    report = json.loads(out.read_text())
    assert status == 0, report["reason"]
    assert report["success"] and report["reason"] == ""
    (attempt,) = report["attempts"]
    assert attempt["grasp"]["rank"] == 0 and attempt["tried"] == 1 and attempt["lift_height"] >= 0.05
    assert {"look_s", "ik_s"} <= set(attempt["timings"]) and {"sim_time_s", "realtime_factor"} <= set(report["timings"])
    assert {"objects", "attempts", "left", "plan", "stopped"} <= set(report)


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
    assert main(["recognize", "--cloud", str(cloud), "--top", "3", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["detections"]) == 3


def test_recognize_missing_cloud(tmp_path, capsys):
    assert main(["recognize", "--cloud", str(tmp_path / "none.ply")]) == 2
    assert "cloud file not found" in capsys.readouterr().err


def test_db_status_lists_every_model(capsys):
    assert main(["db", "status", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["models"]
    assert len(rows) == len(load_database())
    assert {"model", "grasps", "config_hash", "up_to_date"} <= set(rows[0])


def test_every_planner_plans_a_saved_cloud(tmp_path, capsys):
    cloud = tmp_path / "cloud.ply"
    assert main(["scene", "--object", "can_soup", "--save-cloud", str(cloud)]) == 0
    for planner in ("cluster", "database", "naive", "collaborative"):
        capsys.readouterr()
        status = main(["plan", "--planner", planner, "--cloud", str(cloud), "--json"])
        report = json.loads(capsys.readouterr().out)
        assert report["planner"] == planner and len(report["objects"]) == 1
        assert status == (0 if report["n_grasps"] else 1)
    # A page of the plan on one's own cloud (tests/test_browser.py opens such pages in a browser).
    page = tmp_path / "plan.html"
    assert main(["plan", "--planner", "cluster", "--cloud", str(cloud), "--meshcat", "--html", str(page)]) == 0
    assert page.stat().st_size > 1_000_000
    # The novel condition for a cloud names the models to leave out.
    assert main(["plan", "--planner", "collaborative", "--cloud", str(cloud), "--exclude", "can_soup", "--json"]) in (0, 1)
    report = json.loads(capsys.readouterr().out)
    assert "can_soup" not in [d["model"] for d in report["objects"][0]["detections"]]


@pytest.mark.parametrize("argv, message", [
    (["plan", "--planner", "cluster", "--object", "can_soup", "--oracle"], "does not use"),
    (["run", "--planner", "cluster", "--object", "can_soup", "--novel"], "does not use"),
    (["plan", "--planner", "cluster", "--cloud", "x.ply", "--exclude", "can_soup"], "does not use"),
    (["plan", "--planner", "collaborative", "--object", "can_soup", "--exclude", "can_soup"], "--exclude is for --cloud"),
    (["scene", "--scenario", "three_objects.yaml", "--x", "0.6"], "places its own objects"),
    (["scene", "--object", "can_soup", "--html", "x.html"], "give --meshcat"),
    (["models", "--out", "somewhere"], "--regenerate"),
    (["db", "status", "--force"], "db build"),
])
def test_options_that_do_not_apply_are_errors(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_bench_and_calibrate_take_only_their_own_options(capsys):
    with pytest.raises(SystemExit):  # argparse: --grasps belongs to `calibrate grasps`
        main(["calibrate", "cluster", "--grasps", "400"])
    with pytest.raises(SystemExit):  # `bench core` takes no --objects
        main(["bench", "core", "--objects", "can_soup"])
    with pytest.raises(SystemExit):
        main(["bench", "no_such_target"])
    capsys.readouterr()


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
    from drake_grasp.errors import preset

    # The calibrations are made in the world the experiments measure in: the pr2 error model by default.
    assert seen["cluster"] == {"scenes_per_object": 1, "seed": 5, "workers": 2, "scheduler": None,
                               "executions_per_scene": 2, "analyse_only": True, "errors": preset("pr2")}
    assert main(["calibrate", "cluster", "--errors", "exact"]) == 0
    assert seen["cluster"]["errors"] == preset("exact")
    assert main(["calibrate", "grasps", "--grasps", "400", "--scheduler", "tcp://h:1"]) == 0
    assert seen["grasps"] == {"n_grasps": 400, "workers": 1, "scheduler": "tcp://h:1", "seed": 0,
                              "executor": "station", "errors": preset("pr2"), "min_executions": 490}
    assert main(["calibrate", "grasps", "--executor", "station", "--errors", "exact"]) == 0
    assert seen["grasps"]["errors"] == preset("exact")
    assert main(["calibrate", "grasps", "--executor", "floating"]) == 0
    assert seen["grasps"]["executor"] == "floating" and seen["grasps"]["errors"] is None
    assert main(["calibrate", "grasps", "--executor", "floating", "--errors", "pr2"]) == 2  # it executes exactly


def test_calibrate_grasps_refuses_too_few(capsys):
    assert main(["calibrate", "grasps", "--grasps", "5"]) == 2
    assert "at least 20" in capsys.readouterr().err


def test_bench_cluster_times_planning_and_evaluation(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "cluster", "--objects", "can_soup", "--json", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)  # the summary is always printed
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
        main(["plan", "--planner", "cluster", "--scenario", str(path), "--json", *extra])
        return json.loads(capsys.readouterr().out)["objects"][0]["n_points"]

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
    (obj,) = report["objects"]
    assert obj["detections"] and "can_soup" not in [d["model"] for d in obj["detections"]]
    confidences = [g["confidence"] for g in report["grasps"]]
    assert confidences == sorted(confidences, reverse=True) and min(confidences) >= 0.3


def test_collaborative_conditions_exclude_each_other(capsys):
    assert main(["plan", "--planner", "collaborative", "--object", "can_soup", "--novel", "--oracle"]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_bench_planners_reaches_its_runner(monkeypatch, capsys):
    import inspect

    from drake_grasp.errors import preset
    from drake_grasp.experiments import reality

    real, seen = reality.table_one, {}
    cell = {"successes": 0, "trials": 1, "rate": 0.0, "wilson95": [0.0, 0.79], "failures": []}

    def stand_in(*args, **kw):
        inspect.signature(real).bind(*args, **kw)
        seen["call"] = (args, kw)
        return {"errors": {}, "cells": {"novel/naive": cell, "novel/cluster": cell}, "mcnemar": {}, "rows": []}

    monkeypatch.setattr(reality, "table_one", stand_in)
    assert main(["bench", "planners", "--objects", "can_soup", "--workers", "2", "--planners", "cluster", "naive",
                 "--conditions", "novel", "--errors", "pr2"]) == 0
    assert seen["call"] == ((preset("pr2"),), {"names": ["can_soup"], "poses_per_object": 4, "planners": ("cluster", "naive"),
                                                "conditions": ("novel",), "seed": 0, "workers": 2, "scheduler": None,
                                                "hard": False, "out_dir": None})
    assert json.loads(capsys.readouterr().out)["cells"]["novel/naive"]["trials"] == 1


@pytest.mark.slow  # one PR2 execution through the station
def test_demo_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--object", "can_soup", "--out", str(out), "--meshcat"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["success"] and report["planner"] == "collaborative" and len(report["attempts"]) == 1
    assert (out / "segmentation.png").stat().st_size > 10000
    dot = (out / "station.dot").read_text()
    for system in ("segmenter", "recognizer", "cluster_planner", "database_planner", "collaborative_planner",
                   "ik_filter", "grasp_executive", "outcome_monitor", "head_camera", "stereo_noise"):
        assert system in dot
    err = capsys.readouterr().err
    assert "attempt 1: can_soup" in err and "LIFTED" in err
    # One self-contained recording of the run (its content is checked in tests/test_station.py).
    assert (out / "run.html").stat().st_size > 1_000_000


@pytest.mark.slow  # one station run
def test_bench_database_physics_runs_through_the_station(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DRAKE_GRASP_CACHE", str(tmp_path / "cache"))
    assert main(["bench", "database-physics", "--objects", "can_soup"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"objects": 1, "lifted": 1, "failures": []}


def test_plan_from_a_depth_image_of_your_own(tmp_path, capsys):
    """The station's head camera as a user's sensor: its depth image (.npy, metres), intrinsics and pose go
    through `plan --depth`; the object is found where it stands, and the collaborative planner returns the
    grasps the station planned from the same image (tolerance: 0.1 mm, confidence 1e-6)."""
    from drake_grasp.perception.camera import head_camera_info
    from drake_grasp.scenario import ObjectPlacement, load_scenario
    from drake_grasp.station import build_station, observe

    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model="can_soup", x=0.66, y=-0.03)]
    station = build_station(scenario, planner="collaborative")
    _, context = observe(station)
    noise = station.camera.noise
    depth = noise.noisy_depth_image_output_port.Eval(noise.GetMyContextFromRoot(context))
    np.save(tmp_path / "depth.npy", np.asarray(depth.data, float)[:, :, 0])
    info = head_camera_info(scenario)
    (tmp_path / "k.json").write_text(json.dumps({"fx": info.focal_x(), "fy": info.focal_y(), "cx": info.center_x(),
                                                 "cy": info.center_y(), "width": info.width(), "height": info.height()}))
    pose = station.camera.pose
    X_WC = pose.X_WC_output_port.Eval(pose.GetMyContextFromRoot(context)).GetAsMatrix4()
    np.save(tmp_path / "X_WC.npy", X_WC)
    argv = ["plan", "--planner", "cluster", "--depth", str(tmp_path / "depth.npy"), "--intrinsics",
            str(tmp_path / "k.json"), "--camera-pose", str(tmp_path / "X_WC.npy"), "--json",
            "--save-grasps", str(tmp_path / "g.npz")]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    (obj,) = report["objects"]
    assert np.hypot(obj["box_center"][0] - 0.66, obj["box_center"][1] + 0.03) < 0.02 and report["n_grasps"] > 0
    from drake_grasp.core import GraspSet

    assert len(GraspSet.load(tmp_path / "g.npz")) == report["n_grasps"]
    # The collaborative plan from the depth file equals the station's (the scene path) on the same image.
    assert main(["plan", "--planner", "collaborative", *argv[3:9], "--save-grasps", str(tmp_path / "c.npz")]) == 0
    capsys.readouterr()
    ours, scene = GraspSet.load(tmp_path / "c.npz"), station.plan(context).grasps
    assert len(ours) == len(scene) > 0
    np.testing.assert_allclose(ours.positions, scene.positions, atol=1e-4)
    np.testing.assert_allclose(ours.confidence, scene.confidence, atol=1e-6)
    assert list(ours.source) == list(scene.source)
    # Missing pieces are clear errors.
    assert main(argv[:5]) == 2
    assert "--depth needs --intrinsics FILE.json and --camera-pose" in capsys.readouterr().err
    assert main(["plan", "--object", "can_soup", "--camera-pose", "0 0 1 1 0 0 0"]) == 2
    assert "places a --cloud or a --depth" in capsys.readouterr().err
    np.save(tmp_path / "bad.npy", np.zeros((480, 640)))
    assert main(["plan", "--depth", str(tmp_path / "bad.npy"), "--intrinsics", str(tmp_path / "k.json"),
                 "--camera-pose", str(tmp_path / "X_WC.npy")]) == 2
    assert "no valid depth" in capsys.readouterr().err


@pytest.mark.slow  # plans the new model's offline grasps (~30 s)
def test_models_add_list_and_remove_your_own_object(tmp_path, capsys, monkeypatch):
    import trimesh

    monkeypatch.setenv("DRAKE_GRASP_USER_MODELS", str(tmp_path / "user"))
    mesh = trimesh.creation.box(extents=(60.0, 100.0, 45.0))  # millimetres, y up
    mesh.apply_translation([0.0, 50.0, 0.0])
    path = tmp_path / "block.stl"
    mesh.export(path)
    assert main(["models", "add", str(path), "--name", "my_block", "--class", "box", "--scale", "0.001",
                 "--up-axis", "y", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["name"] == "my_block" and row["grasps"] > 0
    assert sorted(round(d, 3) for d in row["dimensions"]) == [0.045, 0.06, 0.1]
    assert main(["models", "list", "--user", "--json"]) == 0
    assert [r["name"] for r in json.loads(capsys.readouterr().out)["models"]] == ["my_block"]
    assert main(["models", "--json"]) == 0
    assert "my_block" in [r["name"] for r in json.loads(capsys.readouterr().out)["models"]]
    assert main(["models", "add", str(path), "--name", "can_soup", "--class", "box"]) == 2
    assert "built-in" in capsys.readouterr().err
    assert main(["models", "remove", "my_block"]) == 0
    assert main(["models", "list", "--user", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["models"] == []


def test_models_options_belong_to_their_action(capsys):
    assert main(["models", "list", "--name", "x"]) == 2
    assert "for `models add`" in capsys.readouterr().err
    assert main(["models", "add", "--name", "x", "--class", "box"]) == 2
    assert "needs the mesh file" in capsys.readouterr().err
