"""The ``drake-grasp`` command line.

Every command prints a short human summary on standard error. ``--json`` prints its JSON report on
standard output; ``--json FILE`` writes it to FILE instead. Options that do not apply to the chosen
planner are errors, not silently ignored.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import sys
import time
from pathlib import Path

DEFAULT_X, DEFAULT_Y, DEFAULT_YAW = 0.65, 0.0, 0.0
PLANNERS = ("collaborative", "naive", "cluster", "database", "collaborative+primitives", "collaborative+view")
DETECTION_PLANNERS = ("collaborative", "naive", "database", "collaborative+primitives", "collaborative+view")
#: The paper's four planners: the default rows of bench planners.
PAPER_PLANNERS = ("collaborative", "naive", "cluster", "database")
#: The demo's default table: three test objects to clear.
DEMO_SCENARIO = "three_objects.yaml"


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class CliError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


# --- shared helpers ------------------------------------------------------------------------------


def _emit(report, target: str | None) -> None:
    """``--json [FILE]``: print the report (a dict or a report dataclass) to stdout, or write it to FILE."""
    if target is None:
        return
    from drake_grasp.reports import write_json

    data = report.to_dict() if hasattr(report, "to_dict") else report
    text = write_json(data, None if target == "-" else target)
    if target == "-":
        print(text)
    else:
        _log(f"wrote {target}")


def _add_json(p) -> None:
    p.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="print the JSON report (or write it to FILE)")


def scenarios_dir() -> Path:
    """The shipped scenario files (``scenarios/`` of a checkout, or inside the installed package)."""
    from drake_grasp import paths

    for path in (paths._PACKAGE_DIR.parent / "scenarios", paths._PACKAGE_DIR / "scenarios"):
        if path.is_dir():
            return path
    raise FileNotFoundError("the scenarios/ folder is not installed")


def _resolve_scenario_file(name: str) -> Path:
    path = Path(name)
    if path.is_file():
        return path
    try:
        shipped = scenarios_dir() / path.name
    except FileNotFoundError:
        shipped = None
    if shipped is not None and shipped.is_file():
        return shipped
    raise CliError(f"scenario file not found: {name}")


def _scenario_from_args(args):
    from drake_grasp.scenario import ObjectPlacement, load_scenario, validate_scenario

    scenario_file = getattr(args, "scenario", None)
    scenario = load_scenario(_resolve_scenario_file(scenario_file)) if scenario_file else load_scenario()
    if getattr(args, "object", None) or getattr(args, "object_mesh", None):
        if args.object_mesh and not Path(args.object_mesh).is_file():
            raise CliError(f"mesh file not found: {args.object_mesh}")
        scenario.objects = [ObjectPlacement(
            model=args.object or "", mesh=str(args.object_mesh or ""),
            x=DEFAULT_X if args.x is None else args.x,
            y=DEFAULT_Y if args.y is None else args.y,
            yaw=DEFAULT_YAW if args.yaw is None else args.yaw,
        )]
    elif any(getattr(args, k, None) is not None for k in ("x", "y", "yaw")):
        raise CliError("--x, --y and --yaw place --object or --object-mesh; a scenario file places its own objects")
    if not scenario.objects:
        raise CliError("give --object NAME, --object-mesh PATH or a --scenario file with objects")
    if getattr(args, "seed", None) is not None:
        scenario.seed = args.seed  # otherwise a scenario file keeps its own seed
    if getattr(args, "errors", None):
        from drake_grasp.errors import preset

        scenario.errors = preset(args.errors)  # otherwise a scenario file keeps its own error model
    validate_scenario(scenario)
    return scenario


def _start_meshcat(args):
    if not getattr(args, "meshcat", False):
        if getattr(args, "html", None):
            raise CliError("--html saves the Meshcat page: give --meshcat too")
        return None
    from pydrake.geometry import Meshcat

    meshcat = Meshcat()
    _log(f"Meshcat: {meshcat.web_url()}")
    return meshcat


def _finish_meshcat(meshcat, html: str | Path | None) -> None:
    if meshcat is None:
        return
    if html:
        Path(html).parent.mkdir(parents=True, exist_ok=True)
        Path(html).write_text(meshcat.StaticHtml())
        _log(f"saved the Meshcat page to {html}")
    if sys.stdin.isatty():
        input(f"Meshcat is serving {meshcat.web_url()}; press Enter to exit. ")


def _condition(args) -> str:
    """The detection condition from --oracle / --novel, which only detection-based planners take."""
    if args.oracle and args.novel:
        raise CliError("--oracle and --novel exclude each other")
    condition = "oracle" if args.oracle else ("novel" if args.novel else "database")
    if condition != "database" and args.planner not in DETECTION_PLANNERS:
        raise CliError(f"--{condition} selects the detections, which the {args.planner} planner does not use")
    return condition


def _add_object_options(p, required: bool = False) -> None:
    group = p.add_mutually_exclusive_group(required=required)
    group.add_argument("--object", metavar="NAME", help="a database model (see `drake-grasp models`)")
    group.add_argument("--object-mesh", metavar="PATH", help="your own mesh (OBJ, STL, PLY, glTF; metres, z up)")
    p.add_argument("--x", type=float, help=f"object position on the table (default {DEFAULT_X})")
    p.add_argument("--y", type=float, help=f"(default {DEFAULT_Y})")
    p.add_argument("--yaw", type=float, help=f"object yaw in radians (default {DEFAULT_YAW})")
    p.add_argument("--scenario", metavar="FILE.yaml",
                   help="a scenario file (several objects, camera, table); shipped ones by name, e.g. "
                        "three_objects.yaml")


def _add_meshcat(p, what: str) -> None:
    p.add_argument("--meshcat", action="store_true", help=what)
    p.add_argument("--html", metavar="FILE.html", help="with --meshcat: save a self-contained page")


def _add_errors(p, default: str | None = None) -> None:
    from drake_grasp.errors import PRESETS

    where = (f"default {default}, the world the experiments are measured in" if default
             else "default: the scenario's, else exact")
    p.add_argument("--errors", choices=sorted(PRESETS), default=default,
                   help="the world's error model: exact (none) or pr2 (camera calibration, encoder offsets, object "
                        f"friction and mass; see drake_grasp.errors); {where}")


def _add_planner(p) -> None:
    p.add_argument("--planner", choices=PLANNERS, default="collaborative",
                   help="collaborative (default; cluster + detections, Eq. 1), naive (the top detection's "
                        "grasps above 0.9), cluster (the point cluster alone), database (the top detection's "
                        "grasps with their Eq. 4 confidences)")
    p.add_argument("--oracle", action="store_true", help="detection planners: the true model at its true pose")
    p.add_argument("--novel", action="store_true",
                   help="detection planners: the objects' own models left out of recognition (novel objects)")


# --- models, scene, recognize ------------------------------------------------------------------


def _models_add(args) -> int:
    from drake_grasp.objects.user_models import add_user_model, describe_user_models

    if not args.target:
        raise CliError("models add needs the mesh file: drake-grasp models add MESH --name NAME --class CLASS")
    if not args.name or not args.object_class:
        raise CliError("models add needs --name NAME and --class CLASS")
    start = time.perf_counter()
    model = add_user_model(args.target, args.name, args.object_class, symmetric=args.symmetric, scale=args.scale,
                           up_axis=args.up_axis, workers=args.workers, scheduler=args.scheduler, progress=True)
    row = next(r for r in describe_user_models() if r["name"] == model.name)
    _emit(row, args.json)
    _log(f"added {model.name} ({row['object_class']}, {row['grasps']} grasps, {row['positive']} of positive quality) "
         f"in {time.perf_counter() - start:.1f} s to {row['directory']}")
    return 0


def cmd_models(args) -> int:
    from drake_grasp.objects import models as object_models

    add_options = (args.name, args.object_class, args.symmetric, args.scale != 1.0, args.up_axis != "z",
                   args.workers != 1, args.scheduler)
    if args.action != "add" and any(add_options):
        raise CliError("--name, --class, --symmetric, --scale, --up-axis, --workers and --scheduler are for "
                       "`models add`")
    if args.action == "add":
        return _models_add(args)
    if args.action == "remove":
        from drake_grasp.objects.user_models import remove_user_model

        if not args.target:
            raise CliError("models remove needs the model's name")
        removed = remove_user_model(args.target)
        _log(f"removed {args.target} ({len(removed)} paths)")
        return 0
    if args.target:
        raise CliError(f"models list takes no argument (got {args.target!r})")
    if args.user:
        from drake_grasp.objects.user_models import describe_user_models, user_models_dir

        rows = describe_user_models()
        if args.json is not None:
            _emit({"models": rows}, args.json)
            return 0
        for r in rows:
            print(f"{r['name']:<22} {r['object_class']:<11} {r['grasps']:>4} grasps  {r['directory']}")
        print(f"{len(rows)} user models in {user_models_dir()}")
        return 0
    if args.out and not args.regenerate:
        raise CliError("--out is where --regenerate writes")
    if args.regenerate:
        start = time.perf_counter()
        models = object_models.generate_database(Path(args.out)) if args.out else object_models.generate_database()
        _log(f"regenerated {len(models)} models in {time.perf_counter() - start:.1f} s")
        return 0
    database = object_models.load_database()
    rows = [{"name": m.name, "class": m.object_class, "dimensions": [round(d, 4) for d in m.dimensions],
             "symmetric": m.symmetric, "mass": round(m.mass, 4), "test_set": m.test_set}
            for m in (database[n] for n in sorted(database))]
    if args.json is not None:
        _emit({"models": rows}, args.json)
        return 0
    print(f"{'name':<22} {'class':<11} {'dx':>6} {'dy':>6} {'dz':>6} {'sym':>4} {'mass':>6} test")
    for r in rows:
        dx, dy, dz = r["dimensions"]
        print(f"{r['name']:<22} {r['class']:<11} {dx:6.3f} {dy:6.3f} {dz:6.3f} "
              f"{'yes' if r['symmetric'] else 'no':>4} {r['mass']:6.3f} {'*' if r['test_set'] else ''}")
    n_test = sum(r["test_set"] for r in rows)
    print(f"{len(rows)} models, {len({r['class'] for r in rows})} classes, {n_test} in the test set")
    return 0


def scene_report(scenario, *, meshcat=None, save_cloud=None, plot=None) -> dict:
    """Settle the station, render the head camera's cloud, segment it; the JSON report of ``drake-grasp scene``."""
    from drake_grasp.reports import pose_summary, segmentation_summary
    from drake_grasp.station import look

    start = time.perf_counter()
    obs, station, _ = look(scenario, meshcat=meshcat)
    total_s = time.perf_counter() - start
    if meshcat is not None:
        from drake_grasp.visualization import draw_segmentation

        draw_segmentation(meshcat, obs.points, obs.segmentation)
    if save_cloud:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(obs.points))
        if not o3d.io.write_point_cloud(str(save_cloud), pcd):
            raise CliError(f"could not write the cloud to {save_cloud}")
    if plot:
        from drake_grasp.visualization import plot_segmentation

        plot_segmentation(obs.points, obs.segmentation, plot, title=", ".join(o.name for o in station.objects))
    report = {"objects": [o.name for o in station.objects], "true_poses": [pose_summary(p) for p in obs.true_poses],
              "seed": scenario.seed, "n_cloud_points": int(len(obs.points)), "table_height": scenario.table.height}
    report.update(segmentation_summary(obs.segmentation))
    report["timings"] = {"build_s": round(station.build_s, 4), "settle_s": round(obs.settle_s, 4),
                         "render_s": round(obs.render_s, 4), "segment_s": round(obs.segment_s, 4),
                         "total_s": round(total_s, 4)}
    return report


def cmd_scene(args) -> int:
    scenario = _scenario_from_args(args)
    meshcat = _start_meshcat(args)
    report = scene_report(scenario, meshcat=meshcat, save_cloud=args.save_cloud, plot=args.plot)
    _emit(report, args.json)
    _log(f"{', '.join(report['objects'])}: {report['n_cloud_points']} cloud points, {len(report['clusters'])} "
         f"cluster(s)" + (f" ({report['reason']})" if report["reason"] else ""))
    _finish_meshcat(meshcat, args.html)
    return 0


def cmd_recognize(args) -> int:
    from drake_grasp.cli.recognize import recognize_report

    if args.cloud:
        if args.scenario or args.object_mesh or any(getattr(args, k) is not None for k in ("x", "y", "yaw")):
            raise CliError("--cloud is the input: --scenario, --object-mesh and a pose do not apply "
                           "(--object names the cloud's true model)")
        if not Path(args.cloud).is_file():
            raise CliError(f"cloud file not found: {args.cloud}")
        source = args.cloud
    else:
        source = _scenario_from_args(args)
    meshcat = _start_meshcat(args)
    report = recognize_report(source, exclude_self=args.exclude_self, top=args.top, seed=args.seed,
                              true_model=args.object if args.cloud else None, meshcat=meshcat)
    report.pop("cluster", None)  # the points are for drawing, not for the report
    _emit(report, args.json)
    if report["detections"]:
        best = report["detections"][0]
        _log(f"best: {best['model']} (score {best['score'] * 1000:.2f} mm, P = {best['probability']:.2f})"
             + (f"; true model {report['true_model']} ranked {report['true_rank']}" if report.get("true_model") else ""))
    else:
        _log(f"nothing recognised ({report.get('reason', '')})")
    _finish_meshcat(meshcat, args.html)
    return 0


# --- plan, run, execute ---------------------------------------------------------------------------


def _log_plan(report) -> None:
    _log(f"{report.planner} planner: {report.n_grasps} grasps over {len(report.objects)} object(s)"
         + (f" ({report.reason})" if report.reason else "") + f" in {report.timings.get('plan_s', 0.0):.3f} s")
    for o in report.objects:
        best = o["detections"][0]["model"] if o["detections"] else "-"
        _log(f"  object {o['index']}: {o['n_points']} points, top detection {best}, {o['n_grasps']} grasps"
             + (f" ({o['reason']})" if o["reason"] else ""))


def _user_points(args):
    """The world-frame cloud of ``--cloud`` (with ``--camera-pose`` if it is in the camera frame) or of
    ``--depth`` with ``--intrinsics`` and ``--camera-pose``."""
    from drake_grasp.perception.sensor_input import read_user_cloud, read_user_depth

    if args.cloud and args.depth:
        raise CliError("--cloud and --depth exclude each other")
    if args.intrinsics and not args.depth:
        raise CliError("--intrinsics describes a --depth image")
    if args.cloud:
        return read_user_cloud(args.cloud, camera_pose=args.camera_pose)
    if not (args.intrinsics and args.camera_pose):
        raise CliError("--depth needs --intrinsics FILE.json and --camera-pose")
    return read_user_depth(args.depth, args.intrinsics, args.camera_pose)


def cmd_plan(args) -> int:
    meshcat = _start_meshcat(args)
    if args.camera_pose and not (args.cloud or args.depth):
        raise CliError("--camera-pose places a --cloud or a --depth image")
    if args.cloud or args.depth:
        from drake_grasp.station import plan_cloud

        if args.oracle:
            raise CliError("--oracle needs the true objects: plan a scenario, not a cloud")
        if args.object or args.object_mesh or args.scenario or args.errors:
            raise CliError("--cloud/--depth is the input: --object, --object-mesh, --scenario and --errors do not "
                           "apply")
        if args.exclude and args.planner not in DETECTION_PLANNERS:
            raise CliError(f"--exclude removes models from recognition, which the {args.planner} planner does not use")
        if args.novel:
            raise CliError("for your own data, name the models to leave out with --exclude NAME ...")
        points = _user_points(args)
        report, plan = plan_cloud(points, planner=args.planner, exclude=args.exclude or (), max_grasps=args.show)
        if meshcat is not None:
            from drake_grasp.grasp_drawing import draw_grasps
            from drake_grasp.perception.segmentation import segment_cloud
            from drake_grasp.visualization import aim_view, draw_segmentation, view_target

            segmentation = segment_cloud(points)
            draw_segmentation(meshcat, points, segmentation)
            draw_grasps(meshcat, plan.grasps, per_object=max(1, 50 // max(1, len(segmentation.clusters))))
            if (target := view_target(segmentation, points)) is not None:
                aim_view(meshcat, target)
    else:
        from drake_grasp.station import plan_scenario

        if args.exclude:
            raise CliError("--exclude is for --cloud/--depth; a scenario's novel condition is --novel")
        condition = _condition(args)
        report, plan = plan_scenario(_scenario_from_args(args), planner=args.planner, condition=condition,
                                     max_grasps=args.show, meshcat=meshcat)
    if args.save_grasps:
        if Path(args.save_grasps).suffix == ".npy":  # GraspNet's GraspGroup layout (drake_grasp.interchange)
            from drake_grasp.interchange import save_graspnet

            save_graspnet(plan.grasps, args.save_grasps)
        else:
            plan.grasps.save(args.save_grasps)
        _log(f"saved {len(plan.grasps)} grasps to {args.save_grasps}")
    _emit(report, args.json)
    _log_plan(report)
    _finish_meshcat(meshcat, args.html)
    return 0 if report.n_grasps else 1


def _log_run(report) -> None:
    for a in report.attempts:
        _log(f"  attempt {a.index + 1}: {a.object or '?'} (object {a.perceived_object}), grasp {a.grasp['rank']} "
             f"confidence {a.grasp['confidence']:.2f} from {a.grasp['source']}, {a.tried} checked: "
             + ("LIFTED" if a.success else f"failed ({a.reason})")
             + ("" if a.cleared is None else (", cleared" if a.cleared else ", not cleared")))
    for left in report.left:
        d = left.get("diagnosis")
        _log(f"  left on the table: {left['object']} ({left['reason']})"
             + (f"; {d['kind']}: {'; '.join(d['reasons'])}" if d and d["kind"] != "confident" else ""))
    t = report.timings
    for view in report.second_views:
        after = view["after"]
        _log(f"  second view at look {view['look']} ({'; '.join(view['before']['reasons'])}): "
             + (f"a grasp of confidence {after['confidence']:.2f}" if after["feasible"] else "still nothing feasible"))
    _log(f"{'SUCCESS' if report.success else 'FAILURE'}" + (f" ({report.reason})" if report.reason else "")
         + f"; {report.n_lifted} lifted, {report.n_cleared} cleared; {t['sim_time_s']:.1f} s simulated in "
         f"{t['wall_s']:.1f} s (real-time factor {t['realtime_factor']:.2f})")


def cmd_run(args) -> int:
    from drake_grasp.station import run_scenario

    scenario = _scenario_from_args(args)
    condition = _condition(args)
    meshcat = _start_meshcat(args)
    if args.second_view and args.planner not in ("collaborative", "collaborative+primitives", "collaborative+view"):
        raise CliError("--second-view follows the collaborative planner's diagnosis: use a collaborative planner")
    report = run_scenario(scenario, planner=args.planner, condition=condition, meshcat=meshcat,
                          record=meshcat is not None, clear_table=args.clear, max_attempts=args.max_attempts,
                          progress=_log, second_view=args.second_view)
    _emit(report, args.json)
    _log_run(report)
    _finish_meshcat(meshcat, args.html)
    return 0 if report.success else 1


def cmd_execute(args) -> int:
    from drake_grasp.cli.inputs import load_grasps, parse_grasp
    from drake_grasp.station import execute_grasps

    scenario = _scenario_from_args(args)
    grasps = load_grasps(args.grasps) if args.grasps else parse_grasp(args.grasp)
    meshcat = _start_meshcat(args)
    report = execute_grasps(scenario, grasps, meshcat=meshcat, record=meshcat is not None)
    _emit(report, args.json)
    _log_run(report)
    _finish_meshcat(meshcat, args.html)
    return 0 if report.success else 1


# --- grasp database, calibrations --------------------------------------------------------------------


def cmd_db(args) -> int:
    from drake_grasp.planning import grasp_database

    if args.action == "build":
        if args.json is not None:
            raise CliError("--json is for `db status`")
        out = grasp_database.build_database(args.models, workers=args.workers, scheduler=args.scheduler,
                                            force=args.force)
        _log(f"built {len(out['built'])}, relabelled {len(out['relabelled'])}, "
             f"up to date {len(out['skipped'])} (in {out['out_dir']})")
        return 0
    if args.force or args.scheduler or args.workers != 1:
        raise CliError("--force, --workers and --scheduler are for `db build`")
    rows = grasp_database.database_status(args.models)
    if args.json is not None:
        _emit({"models": rows}, args.json)
        return 0
    print(f"{'model':<22} {'grasps':>6} {'hash':<14} up to date")
    for r in rows:
        print(f"{r['model']:<22} {r['grasps']:>6} {str(r['config_hash'])[:12]:<14} "
              f"{'yes' if r['up_to_date'] else 'no (' + r['needs'] + ')'}")
    print(f"{sum(r['up_to_date'] for r in rows)} of {len(rows)} up to date")
    return 0


def _jsonable(out: dict) -> dict:
    return {k: str(v) if isinstance(v, Path) else v for k, v in out.items()}


def cmd_calibrate_recognition(args) -> int:
    from drake_grasp.calibration.recognition import run_recognition_calibration

    out = run_recognition_calibration(clouds_per_object=args.clouds_per_object, seed=args.seed, workers=args.workers,
                                      scheduler=args.scheduler, rerecognize=args.rerecognize,
                                      include_novel=not args.database_only)
    _emit(_jsonable(out), args.json or "-")
    return 0


def cmd_calibrate_cluster(args) -> int:
    from drake_grasp.calibration.cluster import run_cluster_calibration

    out = run_cluster_calibration(scenes_per_object=args.scenes_per_object, seed=args.seed, workers=args.workers,
                                  scheduler=args.scheduler, executions_per_scene=args.executions_per_scene,
                                  analyse_only=args.analyse_only, errors=_error_model(args))
    _emit(_jsonable(out), args.json or "-")
    return 0


def cmd_calibrate_primitives(args) -> int:
    from drake_grasp.calibration.primitives import run_primitive_calibration

    out = run_primitive_calibration(poses_per_object=args.poses, seed=args.seed, workers=args.workers,
                                    scheduler=args.scheduler)
    out.pop("models", None)
    _emit(_jsonable(out), args.json or "-")
    return 0


def cmd_calibrate_grasps(args) -> int:
    from drake_grasp.calibration.grasps import run_grasp_calibration
    from drake_grasp.errors import preset

    if args.grasps < 20:
        raise CliError("--grasps must be at least 20 (ten quality bins need a few grasps each)")
    if args.executor == "floating" and args.errors not in (None, "exact"):
        raise CliError("the floating gripper executes exactly: --errors needs --executor station")
    # The station executes in the pr2 error model's world unless told otherwise; the floating gripper is exact.
    errors = preset(args.errors or "pr2") if args.executor == "station" else None
    out = run_grasp_calibration(n_grasps=args.grasps, workers=args.workers, scheduler=args.scheduler, seed=args.seed,
                                executor=args.executor, errors=errors, min_executions=args.min_executions)
    _emit({k: out[k] for k in ("parameters", "n_grasps", "success_rate", "success_rate_q0")}, args.json or "-")
    return 0


# --- benchmarks ------------------------------------------------------------------------------------


def _test_set(args) -> list[str]:
    from drake_grasp.objects.models import test_set

    return list(args.objects) if args.objects else test_set()


def _bench_done(result: dict, args) -> int:
    if args.json and args.json != "-":
        _emit(result, args.json)
    print(_summary_text(result.get("summary", result)))
    return 0


def _summary_text(summary) -> str:
    from drake_grasp.reports import write_json

    return write_json(summary, None)


def bench_core(args) -> int:
    from drake_grasp.core import bench

    rows = bench.run_core_benchmark()
    bench.print_table(rows)
    if args.json:
        _emit({"rows": rows}, args.json)
    return 0


def bench_scene(args) -> int:
    from drake_grasp.experiments.scene_bench import print_summary, run_scene_benchmark

    result = run_scene_benchmark(_test_set(args), poses_per_object=args.poses, seed=args.seed, workers=args.workers,
                                 scheduler=args.scheduler)
    print_summary(result["summary"])
    if args.json:
        _emit(result, args.json)
    return 0


def bench_execute(args) -> int:
    from drake_grasp.experiments.execution_bench import print_summary, run_execution_benchmark

    result = run_execution_benchmark(_test_set(args), seed=args.seed, workers=args.workers, scheduler=args.scheduler)
    print_summary(result["summary"])
    if args.json:
        _emit(result, args.json)
    return 0


def bench_recognition(args) -> int:
    from drake_grasp.calibration.recognition import evaluate_recognition

    result = evaluate_recognition(names=args.objects, poses_per_object=args.poses, seed=args.seed, workers=args.workers,
                                  json_path=Path(args.json) if args.json and args.json != "-" else None)
    print(_summary_text(result["summary"]))
    return 0


def bench_cluster(args) -> int:
    from drake_grasp.calibration.cluster import benchmark_planner

    return _bench_done(benchmark_planner(args.objects, seed=args.seed), args)


def _error_model(args):
    from drake_grasp.errors import preset

    return preset(args.errors or "exact")


def _table_summary(result: dict) -> dict:
    return {"errors": result["errors"], "cells": {k: {kk: v[kk] for kk in ("successes", "trials", "rate", "wilson95")}
                                                   for k, v in result["cells"].items()},
            "mcnemar": result["mcnemar"],
            "failures": [{"cell": k, **f} for k, v in result["cells"].items() for f in v["failures"]]}


def bench_cluster_pipeline(args) -> int:
    from drake_grasp.experiments import reality

    result = reality.table_one(_error_model(args), names=args.objects, poses_per_object=1, planners=("cluster",),
                               conditions=("database",), seed=args.seed, workers=args.workers,
                               scheduler=args.scheduler)
    result["summary"] = _table_summary(result)
    return _bench_done(result, args)


def bench_planners(args) -> int:
    from drake_grasp.experiments import reality

    result = reality.table_one(_error_model(args), names=args.objects, poses_per_object=args.poses,
                               planners=tuple(args.planners), conditions=tuple(args.conditions), seed=args.seed,
                               workers=args.workers, scheduler=args.scheduler, hard=args.hard, out_dir=args.out)
    result["summary"] = _table_summary(result)
    print(reality.table_markdown(result, args.planners, args.conditions), file=sys.stderr)
    return _bench_done(result, args)


def bench_world(args) -> int:
    from drake_grasp.experiments import reality

    result = reality.calibrate_world(base=_error_model(args), poses_per_object=args.poses,
                                     seed=args.seed, workers=args.workers, scheduler=args.scheduler)
    return _bench_done(result, args)


def bench_robustness(args) -> int:
    from drake_grasp.experiments import reality

    result = reality.robustness_sweep(base=_error_model(args), names=args.objects,
                                      poses_per_object=args.poses, seed=args.seed, workers=args.workers,
                                      scheduler=args.scheduler, out_dir=args.out)
    return _bench_done(result, args)


def bench_database(args) -> int:
    from drake_grasp.experiments.database_bench import compare_regression_explicit

    result = compare_regression_explicit(_test_set(args), seed=args.seed)
    result["summary"] = {k: result[k] for k in ("pooled", "regression_ms_per_grasp", "explicit_ms_per_grasp")}
    return _bench_done(result, args)


def bench_database_physics(args) -> int:
    from drake_grasp.experiments.database_bench import physics_check

    return _bench_done(physics_check(args.objects, seed=args.seed, workers=args.workers, scheduler=args.scheduler),
                       args)


def bench_latency(args) -> int:
    try:
        from drake_grasp.experiments import latency
    except ImportError as exc:  # the latency benchmark is optional in a trimmed install
        raise CliError(f"the latency benchmark is not available: {exc}") from None
    result = latency.run_latency_benchmark(args.objects)
    latency.print_summary(result)
    if args.json:
        _emit(result, args.json)
    return 0


# --- demo ----------------------------------------------------------------------------------------------


def cmd_demo(args) -> int:
    """Clear a table of test objects with the collaborative planner, printing each attempt."""
    from drake_grasp.scenario import ObjectPlacement, load_scenario

    if args.object:
        scenario = load_scenario()
        scenario.objects = [ObjectPlacement(model=args.object, x=DEFAULT_X, y=-0.05, yaw=0.4)]
    else:
        scenario = load_scenario(_resolve_scenario_file(args.scenario or DEMO_SCENARIO))
    if args.seed is not None:
        scenario.seed = args.seed
    if args.errors:
        from drake_grasp.errors import preset

        scenario.errors = preset(args.errors)
    if args.planner != "cluster":  # recognition needs every model's distance field at the first look
        from drake_grasp.recognition.distance_field import start_database_build

        start_database_build()  # on a first run the missing fields build while the station is built
    from drake_grasp.reports import write_json
    from drake_grasp.station import build_station, run_report, run_station

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meshcat = _start_meshcat(args)
    names = ", ".join(o.model or Path(o.mesh).name for o in scenario.objects)
    _log(f"the PR2 looks at the table ({names}) with its head stereo camera; the {args.planner} planner plans, "
         "the PR2 grasps in decreasing confidence and clears the table")
    station = build_station(scenario, planner=args.planner, meshcat=meshcat)
    (out / "station.dot").write_text(station.graphviz())
    _log(f"   station built in {station.build_s:.2f} s ({len(station.diagram.GetSystems())} systems) -> "
         f"{out / 'station.dot'}")

    def picture(station, context):
        from drake_grasp.visualization import plot_segmentation

        points = station.point_cloud(context)
        segmentation = station.segmentation(context)
        plot_segmentation(points[np.all(np.isfinite(points), axis=1)], segmentation, out / "segmentation.png",
                          title=names)
        _log(f"   first look: {len(segmentation.clusters)} objects segmented -> {out / 'segmentation.png'}")

    run = run_station(station, record=meshcat is not None, progress=lambda m: _log("   " + m), on_settled=picture)
    report = run_report(run)
    write_json(report.to_dict(), out / "report.json")
    _log_run(report)
    files = ["report.json", "segmentation.png", "station.dot"]
    if meshcat is not None:
        html = Path(args.html) if args.html else out / "run.html"
        html.write_text(meshcat.StaticHtml())
        files.append(str(html.relative_to(out)) if html.parent == out else str(html))
    _log(f"wrote {', '.join(files)} in {out}")
    return 0 if report.success else 1


# --- reproduce (issue 12) -------------------------------------------------------------------------------


def cmd_reproduce(args) -> int:
    """The paper's figures and tables from our own data, into --out (resumable)."""
    from drake_grasp.experiments.reproduce import ReproduceConfig, render, reproduce

    if args.replot:
        result = render(args.out)
        _log(f"redrew {len(result['files'])} files in {args.out} from its saved data; see {Path(args.out) / 'report.md'}")
        return 0
    options = {k: v for k, v in (("poses", args.poses), ("physics_per_condition", args.physics),
                                 ("errors", args.errors), ("table_one", args.table_one)) if v is not None}
    if args.explicit_planner:
        options["explicit_planner"] = True
    objects = tuple(args.objects) if args.objects else None
    config = (ReproduceConfig.quick(objects, seed=args.seed, **options) if args.quick
              else ReproduceConfig(objects=objects, seed=args.seed, **options))
    flags = [f"--out {args.out}"] + (["--quick"] if args.quick else []) + \
        ([f"--objects {' '.join(args.objects)}"] if args.objects else []) + \
        [f"--{k.replace('_', '-')} {v}" for k, v in (("poses", args.poses), ("physics", args.physics),
                                                     ("errors", args.errors), ("table_one", args.table_one),
                                                     ("workers", args.workers), ("scheduler", args.scheduler))
         if v is not None and not (k == "workers" and v == 1)] + \
        (["--explicit-planner"] if args.explicit_planner else [])
    result = reproduce(args.out, config, workers=args.workers, scheduler=args.scheduler,
                       command="drake-grasp reproduce " + " ".join(flags))
    for cell, d in result["summary"]["fig9"]["cells"].items():
        _log(f"   Fig. 9 {cell}: {d['value']:.3f} (95 % over objects {d['low']:.3f}-{d['high']:.3f}, "
             f"{d['n']} confident grasps)")
    _log(f"wrote {len(result['files'])} files in {args.out} ({result['wall_s']:.0f} s); see {Path(args.out) / 'report.md'}")
    if args.json:
        _emit({k: result[k] for k in ("config", "summary", "table_one", "wall_s", "files")}, args.json)
    return 0


# --- the parser ------------------------------------------------------------------------------------------


def _add_workers(p) -> None:
    p.add_argument("--workers", type=int, default=1,
                   help="local worker processes (dask.distributed when > 1; default 1: in this process)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing dask scheduler instead")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drake-grasp", description="Collaborative grasp planning with multiple object representations, in Drake.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("models", help="the object model database: list it, or add and remove your own models")
    p.add_argument("action", nargs="?", choices=["list", "add", "remove"], default="list",
                   help="list (default), add MESH, remove NAME")
    p.add_argument("target", nargs="?", metavar="MESH|NAME", help="add: your mesh file; remove: a user model's name")
    _add_json(p)
    p.add_argument("--regenerate", action="store_true", help="regenerate the built-in database deterministically")
    p.add_argument("--out", metavar="DIR", help="with --regenerate: write here instead of models/objects")
    p.add_argument("--user", action="store_true", help="list: only your own models (DRAKE_GRASP_USER_MODELS)")
    p.add_argument("--name", help="add: the new model's name")
    p.add_argument("--class", dest="object_class", help="add: its class (mug, bottle, ..., or other)")
    p.add_argument("--symmetric", action="store_true", default=None,
                   help="add: rotationally symmetric about z (default: detected from the mesh)")
    p.add_argument("--scale", type=float, default=1.0, help="add: scale to metres (0.001 for millimetres)")
    p.add_argument("--up-axis", choices=("x", "y", "z"), default="z", help="add: the mesh's up axis (default z)")
    _add_workers(p)
    p.set_defaults(func=cmd_models)

    p = sub.add_parser("scene", help="settle a tabletop scene, render the head camera's cloud, segment it")
    _add_object_options(p)
    p.add_argument("--seed", type=int, help="stereo-noise seed (default: the scenario's, else 0)")
    _add_meshcat(p, "show the scene, cloud and clusters in Meshcat")
    p.add_argument("--save-cloud", metavar="FILE.ply", help="write the noisy cloud (PLY or PCD)")
    p.add_argument("--plot", metavar="FILE.png", help="write a top/side view of the segmentation")
    _add_json(p)
    p.set_defaults(func=cmd_scene)

    p = sub.add_parser("recognize", help="fit every database model to the object's cluster")
    _add_object_options(p)
    p.add_argument("--cloud", metavar="FILE.ply", help="your own tabletop cloud (PLY or PCD, world frame, z up)")
    p.add_argument("--exclude-self", action="store_true", help="leave the true model out (novel-object condition)")
    p.add_argument("--top", type=int, default=10, help="detections reported (default 10)")
    p.add_argument("--seed", type=int, help="stereo noise seed (default: the scenario's, else 0)")
    _add_meshcat(p, "show the detected models as ghosts")
    _add_json(p)
    p.set_defaults(func=cmd_recognize)

    p = sub.add_parser("plan", help="perceive and plan grasps for every object, without executing")
    _add_planner(p)
    _add_object_options(p)
    _add_errors(p)
    p.add_argument("--cloud", metavar="FILE.ply",
                   help="your own tabletop cloud (PLY or PCD; world frame, z up, unless --camera-pose)")
    p.add_argument("--depth", metavar="FILE.png|.npy",
                   help="your own depth image: 16-bit PNG in millimetres or .npy in metres (with --intrinsics and "
                        "--camera-pose)")
    p.add_argument("--intrinsics", metavar="FILE.json", help="with --depth: fx, fy, cx, cy, width, height")
    p.add_argument("--camera-pose", metavar='"x y z qw qx qy qz"|FILE',
                   help="X_WC of your camera (+z optical axis, +x right, +y down): 7 numbers, or a file with a 4x4 "
                        "matrix (.txt, .json, .npy)")
    p.add_argument("--exclude", nargs="+", metavar="NAME",
                   help="with --cloud/--depth: models left out of recognition")
    p.add_argument("--seed", type=int, help="stereo-noise seed (default: the scenario's, else 0)")
    p.add_argument("--show", type=int, default=20, help="grasps listed in the report (default 20)")
    p.add_argument("--save-grasps", metavar="FILE.npz|FILE.npy", help="save the ranked grasps (world frame): "
                   ".npz a GraspSet, .npy GraspNet's GraspGroup array (N, 17)")
    _add_meshcat(p, "draw the grasps as grippers coloured by confidence")
    _add_json(p)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("run", help="the station: perceive, plan, grasp with the PR2; clear a table of several objects")
    _add_planner(p)
    _add_object_options(p)
    _add_errors(p)
    p.add_argument("--seed", type=int, help="stereo noise and IK seed (default: the scenario's, else 0)")
    p.add_argument("--clear", action=argparse.BooleanOptionalAction, default=None,
                   help="carry each object to the drop zone and look again (default: with several objects)")
    p.add_argument("--max-attempts", type=int, help="attempts at most (default: objects + 2 when clearing, else 1)")
    p.add_argument("--second-view", action="store_true",
                   help="beyond the paper: when nothing is trusted and the object needs another view, raise the "
                        "torso, aim the head at it and look again (collaborative planners)")
    _add_meshcat(p, "show the run and record it")
    _add_json(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("execute", help="try your own world-frame grasps with the PR2 through the station")
    _add_object_options(p)
    _add_errors(p)
    grasps = p.add_mutually_exclusive_group(required=True)
    grasps.add_argument("--grasps", metavar="FILE.npz|FILE.npy", help="a saved GraspSet (or an npz with X, width), "
                        "or a GraspNet GraspGroup .npy")
    grasps.add_argument("--grasp", metavar='"x y z qw qx qy qz width"', help="one grasp frame X_WG")
    p.add_argument("--seed", type=int, help="stereo noise and IK seed (default 0); the same seed, the same outcome")
    _add_meshcat(p, "show the execution and record it")
    _add_json(p)
    p.set_defaults(func=cmd_execute)

    p = sub.add_parser("db", help="the offline grasp database (models/database)")
    p.add_argument("action", choices=["build", "status"])
    p.add_argument("--models", nargs="+", metavar="NAME", help="only these models (default: all)")
    _add_workers(p)
    p.add_argument("--force", action="store_true", help="build: replan models that are up to date")
    _add_json(p)
    p.set_defaults(func=cmd_db)

    cal = sub.add_parser("calibrate", help="the calibration experiments (long)").add_subparsers(
        dest="target", required=True, metavar="TARGET")
    p = cal.add_parser("recognition", help="recognition score -> P(correct) (Fig. 3; renders 806 clouds)")
    p.add_argument("--clouds-per-object", type=int, default=13, help="clouds per training model (default 13)")
    p.add_argument("--rerecognize", action="store_true", help="redo recognition on the saved clusters")
    p.add_argument("--database-only", action="store_true",
                   help="fit on the database condition alone (default: database and novel pooled)")
    p.set_defaults(func=cmd_calibrate_recognition)
    p = cal.add_parser("cluster", help="cluster planner score -> P(success) from PR2 executions")
    p.add_argument("--scenes-per-object", type=int, default=2, help="random poses per training model (default 2)")
    p.add_argument("--executions-per-scene", type=int, default=3, help="grasps executed per scene (default 3)")
    p.add_argument("--analyse-only", action="store_true", help="refit from the executions already made")
    _add_errors(p, default="pr2")
    p.set_defaults(func=cmd_calibrate_cluster)
    p = cal.add_parser("grasps", help="database grasp quality -> P(success) (Fig. 5), PR2 executions in the error "
                       "model's world")
    p.add_argument("--grasps", type=int, default=700,
                   help="grasps sampled (default 700: about 70 %% are reachable by the arm)")
    p.add_argument("--min-executions", type=int, default=490,
                   help="top up with further samples until this many were executed (default 490, the paper's)")
    p.add_argument("--executor", choices=("floating", "station"), default="station",
                   help="station (default): the PR2 arm through the station, as on the real robot (unreachable "
                        "grasps recorded apart), in the pr2 error model's world unless --errors says otherwise; "
                        "floating: a free-floating PR2 gripper, exact")
    _add_errors(p)
    p.set_defaults(func=cmd_calibrate_grasps)
    p = cal.add_parser("primitives", help="primitive fit residual -> P(adequate) (beyond the paper; renders "
                       "the training models)")
    p.add_argument("--poses", type=int, default=2, help="random poses per training model (default 2)")
    p.set_defaults(func=cmd_calibrate_primitives)
    for p in cal.choices.values():
        p.add_argument("--seed", type=int, default=0)
        _add_workers(p)
        _add_json(p)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="target", required=True, metavar="TARGET")
    targets = {
        "core": (bench_core, "regression speed (1,000 queries vs 1k/10k/100k grasps)", ()),
        "scene": (bench_scene, "render and segment every test object at random poses", ("poses", "objects", "workers")),
        "execute": (bench_execute, "a simple grasp of every test object, executed by the PR2",
                    ("objects", "workers")),
        "recognition": (bench_recognition, "top-1/top-5 accuracy, novel-condition siblings, speed",
                        ("poses", "objects", "workers")),
        "cluster": (bench_cluster, "cluster planner: planning and explicit evaluation times", ("objects",)),
        "cluster-pipeline": (bench_cluster_pipeline, "each test object perceived, planned by the cluster planner "
                             "and grasped through the station", ("objects", "workers", "errors")),
        "database": (bench_database, "database planner: regression versus explicit evaluation", ("objects",)),
        "database-physics": (bench_database_physics, "the true model's database grasps, executed by the PR2",
                             ("objects", "workers")),
        "planners": (bench_planners, "planners compared through the station, database and novel conditions "
                     "(Table I, Wilson intervals, exact McNemar tests)", ("poses", "objects", "workers", "planners",
                                                                          "errors")),
        "world": (bench_world, "the error model's scale at which the naive planner succeeds as on the real PR2 "
                  "(training models)", ("poses", "workers", "errors")),
        "robustness": (bench_robustness, "success against the camera calibration error's scale",
                       ("poses", "objects", "workers", "errors")),
        "latency": (bench_latency, "per-stage planning latency, cloud to ranked grasps", ("objects",)),
    }
    for name, (func, help_text, options) in targets.items():
        p = bench.add_parser(name, help=help_text)
        p.add_argument("--seed", type=int, default=0)
        if "poses" in options:
            p.add_argument("--poses", type=int, default={"scene": 3, "recognition": 4, "planners": 4,
                                                         "world": 2, "robustness": 2}.get(name, 1),
                           help="random poses per object")
        if "objects" in options:
            p.add_argument("--objects", nargs="+", metavar="NAME", help="models (default: the test set)")
        if "workers" in options:
            _add_workers(p)
        if "errors" in options:
            _add_errors(p, default="pr2")
        if name in ("planners", "robustness"):
            p.add_argument("--out", metavar="DIR", help="where the result files and the plot go (default: the "
                           "resumable work folder under the cache)")
        if "planners" in options:
            p.add_argument("--planners", nargs="+", choices=PLANNERS, default=list(PAPER_PLANNERS))
            p.add_argument("--conditions", nargs="+", choices=("database", "novel", "oracle"),
                           default=["database", "novel"])
            p.add_argument("--hard", action="store_true",
                           help="the hard set instead of random poses: each object cut by the first view's image "
                                "border, handles hidden and shown edge-on, boxes edge-on (36 scenes)")
        _add_json(p)
        p.set_defaults(func=func)

    p = sub.add_parser("demo", help="the main job: clear a table of three test objects with the collaborative planner")
    p.add_argument("--scenario", metavar="FILE.yaml", help=f"the table to clear (default {DEMO_SCENARIO})")
    p.add_argument("--object", metavar="NAME", help="a single database object instead")
    p.add_argument("--planner", choices=PLANNERS, default="collaborative")
    p.add_argument("--seed", type=int, help="stereo noise and IK seed (default: the scenario's)")
    _add_errors(p)
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    _add_meshcat(p, "show the run and save its recording (out/demo/run.html unless --html)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("reproduce", help="the paper's figures (Fig. 3, 5, 7-9), runtimes and Table I from our data, "
                       "with report.md (resumable; long without --quick)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (its work/ subfolder makes reruns resume)")
    p.add_argument("--quick", action="store_true", help="a few objects at one pose (minutes, not hours)")
    p.add_argument("--replot", action="store_true", help="only redraw DIR's figures and report.md from the data a "
                   "finished run saved there (nothing is run again)")
    p.add_argument("--objects", nargs="+", metavar="NAME", help="test objects (default: the test set; --quick: three)")
    p.add_argument("--poses", type=int, help="random poses per object (default 2; --quick: 1)")
    p.add_argument("--physics", type=int, metavar="N", help="grasps per condition executed in physics "
                   "(default 300; --quick: 8)")
    p.add_argument("--errors", choices=("pr2", "exact"), help="error preset of the physics executions (default pr2)")
    p.add_argument("--table-one", metavar="FILE", help="a bench planners result to re-plot (default: the newest cached)")
    p.add_argument("--explicit-planner", action="store_true",
                   help="also the collaborative planner with explicit evaluation throughout (Fig. 9; slow)")
    p.add_argument("--seed", type=int, default=0)
    _add_workers(p)
    _add_json(p)
    p.set_defaults(func=cmd_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    from drake_grasp.allocator import configure_from_environment

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # Freed numpy temporaries are reused instead of faulted in again (drake_grasp.allocator).
        configure_from_environment()
    except ValueError as e:
        _log(f"error: {e}")
        return 2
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
