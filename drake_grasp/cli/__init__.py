"""The ``drake-grasp`` command line.

Each sub-command parses its options, calls library functions and reports: a human summary on
standard error and JSON (also written to ``--json FILE``) on standard output.
"""

import argparse
import os
import sys
import time
from pathlib import Path

DEFAULT_X, DEFAULT_Y, DEFAULT_YAW = 0.65, 0.0, 0.0


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class CliError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


# --- models ------------------------------------------------------------------------------------


def cmd_models(args) -> int:
    from drake_grasp.objects import models as object_models

    if args.regenerate:
        out = Path(args.out) if args.out else None
        start = time.perf_counter()
        models = object_models.generate_database(out) if out else object_models.generate_database()
        _log(f"regenerated {len(models)} models in {time.perf_counter() - start:.1f} s")
        return 0
    database = object_models.load_database()
    rows = []
    for name in sorted(database):
        m = database[name]
        rows.append({
            "name": m.name, "class": m.object_class, "dimensions": [round(d, 4) for d in m.dimensions],
            "symmetric": m.symmetric, "mass": round(m.mass, 4), "test_set": m.test_set,
        })
    if args.json is not None:
        _emit_json({"models": rows}, args.json)
        return 0
    print(f"{'name':<22} {'class':<11} {'dx':>6} {'dy':>6} {'dz':>6} {'sym':>4} {'mass':>6} test")
    for r in rows:
        dx, dy, dz = r["dimensions"]
        print(f"{r['name']:<22} {r['class']:<11} {dx:6.3f} {dy:6.3f} {dz:6.3f} "
              f"{'yes' if r['symmetric'] else 'no':>4} {r['mass']:6.3f} {'*' if r['test_set'] else ''}")
    n_test = sum(r["test_set"] for r in rows)
    print(f"{len(rows)} models, {len({r['class'] for r in rows})} classes, {n_test} in the test set")
    return 0


# --- scene -------------------------------------------------------------------------------------


def _scenario_from_args(args):
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    scenario_file = getattr(args, "scenario", None)
    scenario = load_scenario(scenario_file) if scenario_file else load_scenario()
    if args.object or args.object_mesh:
        if args.object_mesh and not Path(args.object_mesh).is_file():
            raise CliError(f"mesh file not found: {args.object_mesh}")
        scenario.objects = [ObjectPlacement(
            model=args.object or "", mesh=str(args.object_mesh or ""),
            x=DEFAULT_X if args.x is None else args.x,
            y=DEFAULT_Y if args.y is None else args.y,
            yaw=DEFAULT_YAW if args.yaw is None else args.yaw,
        )]
    if not scenario.objects:
        raise CliError("give --object NAME, --object-mesh PATH or a --scenario file with objects")
    if args.seed is not None:
        scenario.seed = args.seed
    from drake_grasp.scenario import validate_scenario

    validate_scenario(scenario)
    return scenario


def _emit_json(data: dict, target: str) -> None:
    """``--json [FILE]``: write to FILE, or print with "-" (the flag given without a file)."""
    from drake_grasp.reports import write_json

    text = write_json(data, None if target == "-" else target)
    if target == "-":
        print(text)


def _start_meshcat(enabled: bool):
    if not enabled:
        return None
    from pydrake.geometry import Meshcat

    meshcat = Meshcat()
    _log(f"Meshcat: {meshcat.web_url()}")
    return meshcat


def _finish_meshcat(meshcat, html: str | None) -> None:
    if meshcat is None:
        return
    if html:
        Path(html).write_text(meshcat.StaticHtml())
        _log(f"saved Meshcat page to {html}")
    if sys.stdin.isatty():
        input(f"Meshcat is serving {meshcat.web_url()}; press Enter to exit. ")


def run_scene(scenario, *, meshcat=None, save_cloud=None, plot=None) -> dict:
    """Build the scene, let it settle, render, segment; return the JSON report."""
    from drake_grasp.reports import pose_summary, segmentation_summary
    from drake_grasp.perception.scene import build_scene, observe

    start = time.perf_counter()
    scene = build_scene(scenario, meshcat=meshcat)
    build_s = time.perf_counter() - start
    obs, simulator = observe(scene)
    if meshcat is not None:
        from drake_grasp.visualization import draw_segmentation

        scene.diagram.ForcedPublish(simulator.get_context())
        draw_segmentation(meshcat, obs.points, obs.segmentation)
    if save_cloud:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(obs.points))
        if not o3d.io.write_point_cloud(str(save_cloud), pcd):
            raise CliError(f"could not write the cloud to {save_cloud}")
    if plot:
        from drake_grasp.visualization import plot_segmentation

        names = ", ".join(o.model.name for o in scene.objects)
        plot_segmentation(obs.points, obs.segmentation, plot, title=names)
    report = {
        "object": scene.objects[0].model.name,
        "objects": [o.model.name for o in scene.objects],
        "true_pose": pose_summary(obs.true_poses[0]),
        "true_poses": [pose_summary(p) for p in obs.true_poses],
        "seed": scenario.seed,
        "n_cloud_points": int(len(obs.points)),
        "table_height": scenario.table.height,
    }
    report.update(segmentation_summary(obs.segmentation))
    report["timings"] = {"build_s": round(build_s, 4), "settle_s": round(obs.settle_s, 4),
                         "render_s": round(obs.render_s, 4), "segment_s": round(obs.segment_s, 4)}
    return report


def cmd_scene(args) -> int:
    from drake_grasp.reports import write_json

    scenario = _scenario_from_args(args)
    meshcat = _start_meshcat(args.meshcat)
    report = run_scene(scenario, meshcat=meshcat, save_cloud=args.save_cloud, plot=args.plot)
    print(write_json(report, args.json))
    n = len(report["clusters"])
    _log(f"{report['object']}: {report['n_cloud_points']} cloud points, {n} cluster(s)"
         + (f" ({report['reason']})" if report["reason"] else ""))
    _finish_meshcat(meshcat, args.html)
    return 0


# --- recognize ---------------------------------------------------------------------------------


def cmd_recognize(args) -> int:
    from drake_grasp.recognition.recognizer import recognize_report
    from drake_grasp.reports import write_json

    if args.cloud:
        if not Path(args.cloud).is_file():
            raise CliError(f"cloud file not found: {args.cloud}")
        source = args.cloud
    else:
        source = _scenario_from_args(args)
    meshcat = _start_meshcat(args.meshcat)
    # seed None keeps a scenario file's own noise seed; a cloud's true model comes from --object.
    report = recognize_report(source, exclude_self=args.exclude_self, top=args.top, seed=args.seed,
                              true_model=args.object if args.cloud else None, meshcat=meshcat)
    report.pop("cluster", None)  # the points are for drawing, not for the report
    print(write_json(report, args.json))
    if report["detections"]:
        best = report["detections"][0]
        _log(f"best: {best['model']} (score {best['score'] * 1000:.2f} mm, P = {best['probability']:.2f})"
             + (f"; true model {report['true_model']} ranked {report['true_rank']}" if report.get("true_model") else ""))
    _finish_meshcat(meshcat, args.html)
    return 0


def cmd_calibrate(args) -> int:
    from drake_grasp.reports import write_json

    if args.what == "recognition":
        from drake_grasp.calibration.recognition import run_recognition_calibration

        out = run_recognition_calibration(
            clouds_per_object=args.clouds_per_object, seed=args.seed, workers=args.workers,
            scheduler=args.scheduler, rerecognize=args.rerecognize, include_novel=not args.database_only,
        )
        print(write_json({k: str(v) if isinstance(v, Path) else v for k, v in out.items()}, None))
        return 0
    if args.what == "cluster":
        from drake_grasp.calibration.cluster import run_cluster_calibration

        out = run_cluster_calibration(scenes_per_object=args.scenes_per_object, seed=args.seed,
                                      workers=args.workers, scheduler=args.scheduler,
                                      executions_per_scene=args.executions_per_scene,
                                      analyse_only=args.analyse_only)
        print(write_json(out, None))
        return 0
    if args.what == "grasps":
        from drake_grasp.calibration.grasps import run_grasp_calibration

        if args.grasps < 20:
            raise CliError("--grasps must be at least 20 (ten quality bins need a few grasps each)")
        out = run_grasp_calibration(n_grasps=args.grasps, workers=args.workers, scheduler=args.scheduler,
                                    seed=args.seed)
        print(write_json({k: out[k] for k in ("parameters", "n_grasps", "success_rate", "success_rate_q0")}, None))
        return 0
    raise CliError(f"unknown calibration {args.what!r}")


# --- plan and run --------------------------------------------------------------------------------


PLANNERS = ("cluster", "database", "collaborative")


def _plan_source(args):
    if getattr(args, "cloud", None):
        if not Path(args.cloud).is_file():
            raise CliError(f"cloud file not found: {args.cloud}")
        return args.cloud
    return _scenario_from_args(args)


def _seed(args, source) -> int:
    """--seed if given, else a scenario's own seed (a scenario file keeps its noise), else 0."""
    if args.seed is not None:
        return int(args.seed)
    return int(getattr(source, "seed", 0) or 0)


def _condition(args) -> str:
    """Detection condition of the collaborative planner from --oracle / --novel."""
    if args.oracle and args.novel:
        raise CliError("--oracle and --novel exclude each other")
    return "oracle" if args.oracle else ("novel" if args.novel else "database")


def cmd_plan(args) -> int:
    from drake_grasp.reports import write_json

    source = _plan_source(args)
    meshcat = _start_meshcat(args.meshcat)
    seed = _seed(args, source)
    if args.planner == "database":
        from drake_grasp.planning.database import plan_report as database_plan_report

        if isinstance(source, (str, Path)):
            raise CliError("--planner database needs --object or --object-mesh (recognition of a saved "
                           "cloud is `drake-grasp recognize --cloud`)")
        report = database_plan_report(source, oracle=args.oracle, seed=seed)
        report.pop("grasps", None)  # the GraspSet itself; top_grasps lists them
    elif args.planner == "collaborative":
        from drake_grasp.planning.collaborative import plan_scenario

        if isinstance(source, (str, Path)):
            raise CliError("--planner collaborative needs --object, --object-mesh or --scenario")
        report, grasps = plan_scenario(source, condition=_condition(args), seed=seed)
        if meshcat is not None:
            from drake_grasp.grasp_drawing import draw_grasps

            draw_grasps(meshcat, grasps)
    else:
        from drake_grasp.planning.cluster import plan_report

        report = plan_report(source, seed=seed, meshcat=meshcat)
    print(write_json(report, args.json))
    _log(f"{args.planner} planner: {report['n_grasps']} grasps"
         + (f" ({report['reason']})" if report.get("reason") else "")
         + f" in {report['timings']['plan_s']:.3f} s")
    _finish_meshcat(meshcat, args.html)
    return 0 if report["n_grasps"] else 1


def cmd_run(args) -> int:
    from drake_grasp.reports import write_json

    scenario = _scenario_from_args(args)
    meshcat = _start_meshcat(args.meshcat)
    seed = _seed(args, scenario)
    if args.planner == "database":
        from drake_grasp.planning.database import run_database_pipeline

        report = run_database_pipeline(scenario, oracle=args.oracle, seed=seed, meshcat=meshcat)
        outcome = report["execution"]
    elif args.planner == "collaborative":
        from drake_grasp.planning.collaborative import run_scenario

        report = outcome = run_scenario(scenario, condition=_condition(args), seed=seed, meshcat=meshcat)
    else:
        from drake_grasp.planning.cluster import run_cluster_pipeline

        report = outcome = run_cluster_pipeline(scenario, seed=seed, meshcat=meshcat)
    print(write_json(report, args.json))
    _log(f"{outcome['object']}: {'success' if outcome['success'] else 'failure'} ({outcome['reason']}), "
         f"tried {outcome['tried']}, executed index {outcome['executed_index']}")
    _finish_meshcat(meshcat, args.html)
    return 0 if outcome["success"] else 1


# --- grasp database --------------------------------------------------------------------------------


def cmd_db(args) -> int:
    from drake_grasp.planning import grasp_database

    if args.action == "build":
        out = grasp_database.build_database(args.models, workers=args.workers, scheduler=args.scheduler,
                                            force=args.force)
        _log(f"built {len(out['built'])}, relabelled {len(out['relabelled'])}, "
             f"up to date {len(out['skipped'])} (in {out['out_dir']})")
        return 0
    rows = grasp_database.database_status(args.models)
    if args.json is not None:
        _emit_json({"models": rows}, args.json)
        return 0
    print(f"{'model':<22} {'grasps':>6} {'hash':<14} up to date")
    for r in rows:
        print(f"{r['model']:<22} {r['grasps']:>6} {str(r['config_hash'])[:12]:<14} "
              f"{'yes' if r['up_to_date'] else 'no (' + r['needs'] + ')'}")
    print(f"{sum(r['up_to_date'] for r in rows)} of {len(rows)} up to date")
    return 0


# --- execute -----------------------------------------------------------------------------------


def cmd_execute(args) -> int:
    from drake_grasp.execution.run import execute_grasps, load_grasps, parse_grasp
    from drake_grasp.reports import write_json

    scenario = _scenario_from_args(args)
    if args.grasps:
        if not Path(args.grasps).is_file():
            raise CliError(f"grasp file not found: {args.grasps}")
        X_WG, widths, confidence = load_grasps(args.grasps)
    else:
        X, width = parse_grasp(args.grasp)
        X_WG, widths, confidence = X[None], [width], None
    meshcat = _start_meshcat(args.meshcat)
    report = execute_grasps(scenario, X_WG, widths, confidence=confidence,
                            seed=0 if args.seed is None else args.seed, meshcat=meshcat)
    print(write_json(report, args.json))
    _log(f"{report['object']}: {'success' if report['success'] else 'failure'} ({report['reason']}), "
         f"tried {report['tried']}, executed index {report['executed_index']}, "
         f"lift {report['lift_height']:.3f} m")
    _finish_meshcat(meshcat, args.html)
    return 0 if report["success"] else 1


# --- bench -------------------------------------------------------------------------------------


def cmd_bench(args) -> int:
    from drake_grasp.reports import write_json

    if args.what == "core":
        from drake_grasp.core import bench

        rows = bench.run_core_benchmark()
        bench.print_table(rows)
        if args.json:
            write_json({"rows": rows}, args.json)
        return 0
    if args.what == "scene":
        from drake_grasp.experiments.scene_bench import print_summary, run_scene_benchmark
        from drake_grasp.objects.models import test_set

        names = args.objects or test_set()
        result = run_scene_benchmark(names, poses_per_object=args.poses or 3, seed=args.seed)
        print_summary(result["summary"])
        if args.json:
            write_json(result, args.json)
        return 0
    if args.what == "execute":
        from drake_grasp.experiments.execution_bench import print_summary, run_execution_benchmark
        from drake_grasp.objects.models import test_set

        result = run_execution_benchmark(args.objects or test_set(), seed=args.seed)
        print_summary(result["summary"])
        if args.json:
            write_json(result, args.json)
        return 0
    if args.what == "recognition":
        from drake_grasp.calibration.recognition import evaluate_recognition

        result = evaluate_recognition(names=args.objects, poses_per_object=args.poses or 4,
                                      seed=args.seed, workers=args.workers,
                                      json_path=Path(args.json) if args.json else None)
        print(write_json(result["summary"], None))
        return 0
    if args.what == "cluster":
        from drake_grasp.calibration.cluster import benchmark_planner

        result = benchmark_planner(args.objects, seed=args.seed)
    elif args.what == "cluster-pipeline":
        from drake_grasp.calibration.cluster import evaluate_pipeline

        result = evaluate_pipeline(args.objects, seed=args.seed, workers=args.workers)
    elif args.what == "planners":
        from drake_grasp.planning.collaborative import compare_planners

        result = compare_planners(args.objects, seed=args.seed, workers=args.workers)
    elif args.what == "database":
        from drake_grasp.planning.database import compare_regression_explicit
        from drake_grasp.objects.models import test_set

        result = compare_regression_explicit(args.objects or test_set(), seed=args.seed)
        result["summary"] = {k: result[k] for k in ("pooled", "regression_ms_per_grasp", "explicit_ms_per_grasp")}
    elif args.what == "database-physics":
        from drake_grasp.planning.database import physics_check

        result = physics_check(args.objects, seed=args.seed)
    else:
        raise CliError(f"unknown benchmark {args.what!r}")
    if args.json:
        write_json(result, args.json)
    print(write_json(result["summary"], None))
    return 0


# --- demo --------------------------------------------------------------------------------------


def cmd_demo(args) -> int:
    """Perceive an object as the PR2 would, recognise it, plan grasps on its cluster, execute one."""
    from drake_grasp.reports import write_json
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario()
    scenario.objects = [ObjectPlacement(model=args.object, x=DEFAULT_X, y=DEFAULT_Y, yaw=0.4)]
    scenario.seed = args.seed
    meshcat = _start_meshcat(args.meshcat)

    _log(f"1. perception: {args.object} on the table, seen by the PR2 head camera")
    scene = run_scene(scenario, meshcat=meshcat, save_cloud=out / "cloud.ply", plot=out / "segmentation.png")
    write_json(scene, out / "scene.json")
    t = scene["timings"]
    _log(f"   rendered {scene['n_cloud_points']} points in {t['render_s']:.2f} s, segmented in {t['segment_s']:.2f} s")
    for i, c in enumerate(scene["clusters"]):
        _log(f"   cluster {i}: {c['n_points']} points, extents {c['extents']}")
    if not scene["clusters"]:
        _log(f"   no object found: {scene['reason']}")
        return 1

    from drake_grasp.recognition.recognizer import recognize_report

    _log("2. recognition against the model database")
    recognition = recognize_report(scenario, top=5, seed=args.seed)
    recognition.pop("cluster", None)
    write_json(recognition, out / "recognition.json")
    for d in recognition["detections"][:3]:
        _log(f"   {d['model']:<20} score {d['score'] * 1000:5.2f} mm   P(correct) {d['probability']:.2f}")
    _log(f"   true model ranked {recognition['true_rank']} ({recognition['timings']['recognize_s']:.2f} s)")

    from drake_grasp.planning.cluster import run_cluster_pipeline

    _log("3. cluster planner + PR2 execution in hydroelastic physics")
    run = run_cluster_pipeline(scenario, seed=args.seed, meshcat=meshcat)
    write_json(run, out / "execution.json")
    _log(f"   {run['planner']['n_grasps']} grasps planned; tried {run['tried']}, executed index "
         f"{run['executed_index']}: {'SUCCESS' if run['success'] else 'failure'}"
         + (f" ({run['reason']})" if run["reason"] else "")
         + f", object lifted {run['lift_height']:.3f} m")
    _log(f"wrote {out}/scene.json, recognition.json, execution.json, cloud.ply, segmentation.png")
    _finish_meshcat(meshcat, args.html)
    return 0 if run["success"] else 1


# --- parser ------------------------------------------------------------------------------------


def _add_object_options(p, required: bool = False) -> None:
    group = p.add_mutually_exclusive_group(required=required)
    group.add_argument("--object", metavar="NAME", help="a database model (see `drake-grasp models`)")
    group.add_argument("--object-mesh", metavar="PATH", help="your own mesh (OBJ, STL, PLY, glTF; metres, z up)")
    p.add_argument("--x", type=float, help=f"object position on the table (default {DEFAULT_X})")
    p.add_argument("--y", type=float, help=f"(default {DEFAULT_Y})")
    p.add_argument("--yaw", type=float, help=f"object yaw in radians (default {DEFAULT_YAW})")


def _add_condition_options(p) -> None:
    p.add_argument("--oracle", action="store_true",
                   help="database, collaborative: the true model at its true pose, no recognition")
    p.add_argument("--novel", action="store_true",
                   help="collaborative: recognise with the object's own model left out (novel-object condition)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drake-grasp",
        description="Collaborative grasp planning with multiple object representations, in Drake.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("models", help="list the object model database")
    p.add_argument("--json", nargs="?", const="-", metavar="FILE", help="write JSON (to stdout without FILE)")
    p.add_argument("--regenerate", action="store_true", help="regenerate the database deterministically")
    p.add_argument("--out", metavar="DIR", help="with --regenerate: write here instead of models/objects")
    p.set_defaults(func=cmd_models)

    p = sub.add_parser("scene", help="build a tabletop scene, render the head camera cloud, segment it")
    _add_object_options(p)
    p.add_argument("--scenario", metavar="FILE.yaml", help="a scenario file (several objects, camera, table)")
    p.add_argument("--seed", type=int, help="stereo-noise seed (default 0)")
    p.add_argument("--meshcat", action="store_true", help="show the scene, cloud and clusters in Meshcat")
    p.add_argument("--html", metavar="FILE.html", help="with --meshcat: save a self-contained page")
    p.add_argument("--save-cloud", metavar="FILE.ply", help="write the noisy cloud (PLY or PCD)")
    p.add_argument("--plot", metavar="FILE.png", help="write a top/side view of the segmentation")
    p.add_argument("--json", metavar="FILE", help="also write the JSON report to FILE")
    p.set_defaults(func=cmd_scene)

    p = sub.add_parser("plan", help="plan grasps from the head camera cloud (or your own cloud)")
    p.add_argument("--planner", choices=PLANNERS, required=True)
    _add_object_options(p)
    p.add_argument("--cloud", metavar="FILE.ply", help="your own tabletop cloud (PLY or PCD, world frame, z up)")
    p.add_argument("--scenario", metavar="FILE.yaml", help="a scenario file (the first object is planned for)")
    p.add_argument("--seed", type=int, help="stereo-noise seed (default: the scenario's, else 0)")
    p.add_argument("--meshcat", action="store_true", help="draw the grasps as grippers coloured by confidence")
    p.add_argument("--html", metavar="FILE.html", help="with --meshcat: save a self-contained page")
    p.add_argument("--json", metavar="FILE", help="also write the JSON report to FILE")
    _add_condition_options(p)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("run", help="perceive, plan, and execute with the PR2, as one pipeline")
    p.add_argument("--planner", choices=PLANNERS, required=True)
    _add_condition_options(p)
    _add_object_options(p)
    p.add_argument("--scenario", metavar="FILE.yaml", help="a scenario file (its first object is grasped)")
    p.add_argument("--seed", type=int, help="stereo noise and IK seed (default: the scenario's, else 0)")
    p.add_argument("--meshcat", action="store_true", help="show and record the execution")
    p.add_argument("--html", metavar="FILE.html", help="with --meshcat: save the recording as a page")
    p.add_argument("--json", metavar="FILE", help="also write the JSON report to FILE")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("db", help="the offline grasp database (models/database)")
    p.add_argument("action", choices=["build", "status"])
    p.add_argument("--models", nargs="+", metavar="NAME", help="only these models (default: all)")
    p.add_argument("--workers", type=int, help="build: local dask workers (default: all cores; 0: in process)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="build: an existing dask scheduler")
    p.add_argument("--force", action="store_true", help="build: replan models that are up to date")
    p.add_argument("--json", nargs="?", const="-", metavar="FILE", help="status: write JSON")
    p.set_defaults(func=cmd_db)

    p = sub.add_parser("recognize", help="fit every database model to the object's cluster")
    _add_object_options(p)
    p.add_argument("--cloud", metavar="FILE.ply", help="your own tabletop cloud (PLY or PCD, world frame, z up)")
    p.add_argument("--exclude-self", action="store_true", help="leave the true model out (novel-object condition)")
    p.add_argument("--top", type=int, default=10, help="detections reported (default 10)")
    p.add_argument("--seed", type=int, help="stereo noise and recognizer seed (default 0)")
    p.add_argument("--meshcat", action="store_true", help="show the detected models as ghosts")
    p.add_argument("--html", metavar="FILE.html", help="with --meshcat: save a self-contained page")
    p.add_argument("--json", metavar="FILE", help="also write the JSON report to FILE")
    p.set_defaults(func=cmd_recognize)

    p = sub.add_parser("calibrate", help="physics/recognition calibrations (long)")
    p.add_argument("what", choices=["recognition", "cluster", "grasps"],
                   help="recognition: score -> P(correct) (Fig. 3); cluster: cluster planner score -> "
                        "P(success) from PR2 executions; grasps: database grasp quality -> P(success) (Fig. 5)")
    p.add_argument("--clouds-per-object", type=int, default=13, help="recognition: clouds per training model")
    p.add_argument("--rerecognize", action="store_true", help="recognition: redo recognition on saved clusters")
    p.add_argument("--database-only", action="store_true",
                   help="recognition: fit on the database condition alone (default: database and novel pooled)")
    p.add_argument("--scenes-per-object", type=int, default=2, help="cluster: random poses per training model")
    p.add_argument("--executions-per-scene", type=int, default=3, help="cluster: grasps executed per scene")
    p.add_argument("--analyse-only", action="store_true",
                   help="cluster: refit from the executions already made (e.g. after an interrupted run)")
    p.add_argument("--grasps", type=int, default=440, help="grasps: executions (default 440; the paper: 490)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="local dask workers (default 1: in process)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing dask scheduler")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("execute", help="execute world-frame grasps with the simulated PR2")
    _add_object_options(p, required=True)
    grasps = p.add_mutually_exclusive_group(required=True)
    grasps.add_argument("--grasps", metavar="FILE.npz", help="a saved GraspSet (or npz with X, width)")
    grasps.add_argument("--grasp", metavar='"x y z qw qx qy qz width"', help="one grasp frame X_WG")
    p.add_argument("--seed", type=int, help="IK seed (default 0); the same seed, the same outcome")
    p.add_argument("--meshcat", action="store_true", help="show the execution and record it")
    p.add_argument("--html", metavar="FILE.html", help="with --meshcat: save the recording as a page")
    p.add_argument("--json", metavar="FILE", help="also write the JSON report to FILE")
    p.set_defaults(func=cmd_execute)

    p = sub.add_parser("bench", help="benchmarks")
    p.add_argument("what", choices=["core", "scene", "execute", "recognition", "cluster", "cluster-pipeline",
                                    "database", "database-physics", "planners"],
                   help="core: regression speed; scene: render and segment the test objects; "
                        "execute: a simple grasp of each test object with the PR2 in physics; "
                        "recognition: top-1/top-5 accuracy, novel-condition siblings, speed, memory; "
                        "cluster: planning and explicit evaluation times; cluster-pipeline: perceive, plan "
                        "and execute each test object with the cluster planner; database: regression versus "
                        "explicit evaluation (agreement, times); database-physics: the best database grasp "
                        "of each test object (true model and pose) executed by the PR2; planners: "
                        "collaborative vs naive, database and novel conditions, each test object grasped (Table I)")
    p.add_argument("--poses", type=int, help="scene, recognition: random poses per object (default 3, 4)")
    p.add_argument("--objects", nargs="+", metavar="NAME", help="models (default: the test set)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="recognition, cluster-pipeline, planners: local dask workers")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", help="the main job: perceive, recognise, plan and grasp an object")
    p.add_argument("--object", default="can_soup", help="database model (default can_soup)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--meshcat", action="store_true")
    p.add_argument("--html", metavar="FILE.html")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CliError as e:
        _log(f"error: {e}")
        return 2
    except (KeyError, ValueError, FileNotFoundError, OSError) as e:
        # Library errors are written for users (unknown model, bad mesh, bad scenario);
        # DRAKE_GRASP_DEBUG=1 shows the traceback instead.
        if os.environ.get("DRAKE_GRASP_DEBUG"):
            raise
        message = e.args[0] if isinstance(e, KeyError) and e.args else e
        _log(f"error: {message}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
