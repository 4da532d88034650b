"""Benchmark of the regression kernel (Eq. 2-3): ``python -m drake_grasp.core.bench``.

Times :class:`~drake_grasp.core.GraspRegressor` on synthetic but object-like data: known grasps
with uniformly random orientations spread over a box, queries obtained by perturbing randomly
chosen known grasps (1 cm positional noise, ~0.3 rad orientational noise), confidences uniform in
[0, 1]. Layouts:

``object``
    Every known grasp on one object-sized region (a 0.2 m cube). The density grows with the
    number of known grasps, so does the number of kernel pairs within the cutoff, and so does
    the cost of the exact truncated path: a stress test (100,000 grasps on one object is ~200x
    the paper's 539 per model).
``scene``
    Constant, object-scale density: 1,000 grasps per (0.2 m)^3, i.e. the cube side grows as
    0.2 m * (n_known / 1000)^(1/3) -- like a database of many object-sized models. The number of
    pairs per query stays bounded, so the cost grows only with the tree depth.
``can (symmetric)``
    A rotationally symmetric can-like model (radius 3.3 cm, height 12 cm, 539 known grasps:
    side grasps at every depth and height, top grasps over the rim) regressed with its
    symmetry axis; queries are perturbed known grasps turned to random azimuths.

Methods: ``truncated`` (the default, exact Eq. 2-3 up to the e^-8 truncation), ``dense`` (every
pair, the reference) and ``capped K=..`` (the optional ``max_neighbors`` cap; its rows report
the largest difference from the truncated result and the largest per-query bound).

The index is built once per known set, as in use, and its build time is reported separately
(``build_s``); ``median_s`` (wall clock) and ``cpu_median_s`` (process CPU time, less sensitive
to other processes on a shared machine) are medians over one evaluation of all queries, and
``load1`` is the 1-minute load average when the row was measured. Timing is single-core: k-d
tree queries use one worker, and :func:`single_thread` pins the process to one CPU and limits
OpenBLAS (used by the dense path's matrix products) to one thread.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import time

import numpy as np
from scipy.spatial.transform import Rotation

from .regression import GraspRegressor

#: Realistic density of the ``scene`` layout: grasps per object-sized cube of side 0.2 m.
GRASPS_PER_OBJECT = 1000
OBJECT_SIZE = 0.2

_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                 "openblas_set_num_threads64_", "openblas_set_num_threads")


def _blas_libraries():
    """(setter, getter) pairs of every OpenBLAS loaded in this process (Linux only)."""
    found = []
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower()}
    except OSError:
        return found
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SETTERS:
            if hasattr(lib, name):
                getter = getattr(lib, name.replace("set", "get"), None)
                found.append((getattr(lib, name), getter))
                break
    return found


@contextlib.contextmanager
def single_thread():
    """Pin to one CPU and limit OpenBLAS to one thread; yields a description of what applied."""
    notes = []
    old_aff = None
    if hasattr(os, "sched_getaffinity"):
        old_aff = os.sched_getaffinity(0)
        cpu = min(old_aff)
        os.sched_setaffinity(0, {cpu})
        notes.append(f"pinned to CPU {cpu}")
    restore = []
    for setter, getter in _blas_libraries():
        prev = getter() if getter is not None else None
        setter(1)
        restore.append((setter, prev))
    notes.append(f"OpenBLAS threads=1 ({len(restore)} libraries)" if restore
                 else "OpenBLAS thread limit unavailable")
    try:
        yield "; ".join(notes)
    finally:
        for setter, prev in restore:
            if prev is not None and prev > 0:
                setter(int(prev))
        if old_aff is not None:
            os.sched_setaffinity(0, old_aff)


def make_data(n_known: int, n_query: int, side: float, rng: np.random.Generator):
    """Known poses (n_known, 4, 4), confidences (n_known,) and query poses (n_query, 4, 4)."""
    X_known = np.tile(np.eye(4), (n_known, 1, 1))
    X_known[:, :3, :3] = Rotation.random(n_known, random_state=rng).as_matrix()
    X_known[:, :3, 3] = rng.uniform(0.0, side, (n_known, 3))
    c_known = rng.uniform(0.0, 1.0, n_known)
    src = rng.integers(0, n_known, n_query)
    X_query = X_known[src].copy()
    X_query[:, :3, 3] += rng.normal(0.0, 0.01, (n_query, 3))
    tilt = Rotation.from_rotvec(rng.normal(0.0, 0.3, (n_query, 3)))
    X_query[:, :3, :3] = (Rotation.from_matrix(X_query[:, :3, :3]) * tilt).as_matrix()
    return X_known, c_known, X_query


def make_symmetric_data(n_known: int, n_query: int, rng: np.random.Generator,
                        radius: float = 0.033, height: float = 0.12):
    """Known grasps of a can-like model (axis z through the origin) and azimuth-turned queries.

    65 % side grasps (approaching the axis, pitched by up to 0.5 rad, rolled 0 or 90 degrees,
    origin anywhere from the surface to the axis) and 35 % top grasps over the rim (approach
    down, tilted by up to 0.4 rad, any roll). Queries perturb random known grasps (1 cm, ~0.3
    rad) and turn them to a random azimuth. Returns (X_known, c_known, X_query).
    """
    n_side = int(round(0.65 * n_known))
    n_top = n_known - n_side
    X = np.tile(np.eye(4), (n_known, 1, 1))
    phi = rng.uniform(-np.pi, np.pi, n_side)
    h = rng.uniform(0.015, height - 0.015, n_side)
    depth = rng.uniform(0.0, radius, n_side)
    pitch = rng.uniform(-0.5, 0.5, n_side)
    roll = rng.choice([0.0, np.pi / 2], n_side) + rng.normal(0.0, 0.1, n_side)
    R = (Rotation.from_euler("z", (phi + np.pi)[:, None]) * Rotation.from_euler("y", pitch[:, None])
         * Rotation.from_euler("x", roll[:, None]))
    X[:n_side, :3, :3] = R.as_matrix()
    X[:n_side, :3, 3] = np.c_[(radius - depth) * np.cos(phi), (radius - depth) * np.sin(phi), h]
    phi = rng.uniform(-np.pi, np.pi, n_top)
    rho = rng.uniform(0.0, radius, n_top)
    tilt = rng.uniform(-0.4, 0.4, n_top)
    roll = rng.uniform(-np.pi, np.pi, n_top)
    R = (Rotation.from_euler("z", phi[:, None])
         * Rotation.from_euler("y", (np.pi / 2 + tilt)[:, None])
         * Rotation.from_euler("x", roll[:, None]))
    X[n_side:, :3, :3] = R.as_matrix()
    X[n_side:, :3, 3] = np.c_[rho * np.cos(phi), rho * np.sin(phi),
                              height - rng.uniform(0.0, 0.02, n_top)]
    c = rng.uniform(0.0, 1.0, n_known)
    src = rng.integers(0, n_known, n_query)
    Xq = X[src].copy()
    Xq[:, :3, 3] += rng.normal(0.0, 0.01, (n_query, 3))
    Xq[:, :3, :3] = (Rotation.from_matrix(Xq[:, :3, :3])
                     * Rotation.from_rotvec(rng.normal(0.0, 0.3, (n_query, 3)))).as_matrix()
    T = np.tile(np.eye(4), (n_query, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(
        np.outer(rng.uniform(-np.pi, np.pi, n_query), [0.0, 0.0, 1.0])).as_matrix()
    return X, c, T @ Xq


def _median_time(fn, repeats: int):
    """(median wall seconds, median CPU seconds, last output) over ``repeats`` calls."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    return float(np.median(wall)), float(np.median(cpu)), out


def _load1() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:  # pragma: no cover - platform without getloadavg
        return float("nan")


def run_core_benchmark(n_query: int = 1000, n_known=(1000, 10000, 100000), repeats: int = 5,
                       seed: int = 0, layouts=("object", "scene"),
                       methods=("truncated", "dense"), dense_max_known: int = 100000,
                       pin: bool = True, max_neighbors=(64,), symmetric_known=(539,)
                       ) -> list[dict]:
    """Time truncated, dense and (optionally) capped regression.

    Parameters
    ----------
    n_query : int
        Number of query grasps.
    n_known : sequence of int
        Sizes of the known set (``object`` and ``scene`` layouts).
    repeats : int
        Timed evaluations per configuration (the median is reported; the dense path at most
        3).
    seed : int
        Seed of the data generator (same seed, same data).
    layouts : sequence of {"object", "scene"}
        See the module docstring.
    methods : sequence of {"truncated", "dense"}
    dense_max_known : int
        The dense path is skipped above this size (it runs in bounded-memory chunks, but its
        time grows with n_query * n_known).
    pin : bool
        Run under :func:`single_thread`.
    max_neighbors : sequence of int
        Caps to time as extra ``capped K=..`` rows (empty: none).
    symmetric_known : sequence of int
        Sizes of the can-like symmetric model's known set (empty: no symmetric rows).

    Returns
    -------
    list of dict
        One row per (layout, n_known, method) with keys ``n_query``, ``n_known``, ``method``,
        ``median_s``, ``cpu_median_s``, ``load1``, ``layout``, ``side_m`` (box side, or the
        can's height), ``pairs_per_query`` (kernel pairs evaluated per query), ``build_s``
        (index build, truncated rows) and ``max_abs_diff`` with ``reference`` (truncated vs
        dense; capped vs truncated). Capped rows add ``max_neighbors``, ``max_bound`` (largest
        per-query bound) and ``exact_fraction`` (queries with bound 0). All values are plain
        floats, ints and strings (JSON-serialisable).
    """
    rows: list[dict] = []
    ctx = single_thread() if pin else contextlib.nullcontext("not pinned")
    with ctx:
        for layout in layouts:
            for nk in n_known:
                if layout == "object":
                    side = OBJECT_SIZE
                elif layout == "scene":
                    side = OBJECT_SIZE * (nk / GRASPS_PER_OBJECT) ** (1.0 / 3.0)
                else:
                    raise ValueError(f"unknown layout {layout!r}")
                rng = np.random.default_rng([seed, nk, layouts.index(layout)])
                Xk, ck, Xq = make_data(nk, n_query, side, rng)
                rows += _time_configuration(layout, side, Xk, ck, Xq, methods, repeats,
                                            nk <= dense_max_known, max_neighbors, {})
        for nk in symmetric_known:
            rng = np.random.default_rng([seed, nk, 7])
            Xk, ck, Xq = make_symmetric_data(nk, n_query, rng)
            rows += _time_configuration("can (symmetric)", 0.12, Xk, ck, Xq, methods, repeats,
                                        True, (), {"symmetry_axis": (0.0, 0.0, 1.0)})
    return rows


def _time_configuration(layout, side, Xk, ck, Xq, methods, repeats, dense_ok, caps, kwargs):
    nk, n_query = len(Xk), len(Xq)
    t0 = time.perf_counter()
    reg = GraspRegressor(Xk, ck, **kwargs).build_index()
    build = time.perf_counter() - t0
    rows, results = [], {}
    for method in methods:
        if method == "dense" and not dense_ok:
            continue
        reps = repeats if method == "truncated" else max(1, min(repeats, 3))
        load = _load1()
        med, cpu, out = _median_time(lambda: reg(Xq, method=method), reps)
        results[method] = out
        row = dict(n_query=int(n_query), n_known=int(nk), method=method, median_s=med,
                   cpu_median_s=cpu, load1=load, layout=layout, side_m=float(side),
                   pairs_per_query=float(reg.last_pairs / n_query))
        if method == "truncated":
            row["build_s"] = float(build)
        rows.append(row)
    if "truncated" in results and "dense" in results:
        diff = float(np.abs(results["truncated"] - results["dense"]).max())
        for row in rows:
            row["max_abs_diff"] = diff
            row["reference"] = "dense"
    for K in caps:
        capped = GraspRegressor(Xk, ck, max_neighbors=int(K), **kwargs).build_index()
        load = _load1()
        med, cpu, (out, bound) = _median_time(lambda: capped(Xq, return_bound=True), repeats)
        row = dict(n_query=int(n_query), n_known=int(nk), method=f"capped K={int(K)}",
                   median_s=med, cpu_median_s=cpu, load1=load, layout=layout,
                   side_m=float(side), pairs_per_query=float(capped.last_pairs / n_query),
                   max_neighbors=int(K), max_bound=float(bound.max()),
                   exact_fraction=float(np.mean(bound == 0.0)))
        if "truncated" in results:
            row["max_abs_diff"] = float(np.abs(out - results["truncated"]).max())
            row["reference"] = "truncated"
        rows.append(row)
    return rows


def _pairs_per_query(reg: GraspRegressor, Xq: np.ndarray) -> float:
    return len(reg.pairs(Xq)[0]) / len(Xq)


def format_table(rows: list[dict]) -> str:
    """Render benchmark rows as a markdown table."""
    head = ("| layout | n_known | method | median (ms) | CPU median (ms) | load | pairs/query "
            "| index build (ms) | max \\|diff\\| (vs) | max bound |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        ppq = f"{r['pairs_per_query']:.0f}" if "pairs_per_query" in r else ""
        build = f"{r['build_s'] * 1e3:.1f}" if "build_s" in r else ""
        diff = (f"{r['max_abs_diff']:.1e} ({r.get('reference', '')})"
                if "max_abs_diff" in r else "")
        bound = f"{r['max_bound']:.1e}" if "max_bound" in r else ""
        cpu = f"{r['cpu_median_s'] * 1e3:.2f}" if "cpu_median_s" in r else ""
        load = f"{r['load1']:.1f}" if "load1" in r else ""
        lines.append(f"| {r['layout']} | {r['n_known']} | {r['method']} | "
                     f"{r['median_s'] * 1e3:.2f} | {cpu} | {load} | {ppq} | {build} | {diff} | "
                     f"{bound} |")
    return "\n".join(lines)


def summarize(rows: list[dict]) -> str:
    """Per layout and method: time at 10k known and the 1k -> 100k cost ratio, from the wall
    clock and from the process CPU time (the latter is less disturbed by other processes)."""
    out = []
    for layout in dict.fromkeys(r["layout"] for r in rows):
        for method in dict.fromkeys(r["method"] for r in rows if r["layout"] == layout):
            if method == "dense":
                continue
            sel = [r for r in rows if r["layout"] == layout and r["method"] == method]
            wall = {r["n_known"]: r["median_s"] for r in sel}
            cpu = {r["n_known"]: r.get("cpu_median_s", float("nan")) for r in sel}
            parts = [f"{layout}, {method}:"]
            if 10000 in wall:
                parts.append(f"10k known {wall[10000] * 1e3:.1f} ms wall / "
                             f"{cpu[10000] * 1e3:.1f} ms CPU (target <= 20 ms);")
            if 1000 in wall and 100000 in wall:
                parts.append(f"100k/1k cost ratio {wall[100000] / wall[1000]:.1f} wall / "
                             f"{cpu[100000] / cpu[1000]:.1f} CPU (target <= 5)")
            if len(parts) == 1:
                parts += [f"{nk} known {v * 1e3:.1f} ms wall / {cpu[nk] * 1e3:.1f} ms CPU"
                          for nk, v in wall.items()]
            out.append(" ".join(parts))
    return "\n".join(out)


def print_table(rows: list[dict]) -> None:
    """Print the rows of :func:`run_core_benchmark` as a markdown table plus a summary."""
    print(format_table(rows))
    print(summarize(rows))


def main(argv=None) -> int:
    """Command-line entry point: print the benchmark table."""
    ap = argparse.ArgumentParser(prog="drake-grasp bench core", description=__doc__.split("\n")[0])
    ap.add_argument("--n-query", type=int, default=1000)
    ap.add_argument("--n-known", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--layout", choices=["object", "scene"], nargs="+",
                    default=["object", "scene"])
    ap.add_argument("--no-dense", action="store_true", help="time the truncated path only")
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    ap.add_argument("--max-neighbors", type=int, nargs="*", default=[64],
                    help="caps to time as extra rows (none: no capped rows)")
    ap.add_argument("--symmetric-known", type=int, nargs="*", default=[539],
                    help="known-set sizes of the symmetric can-like model (none: no rows)")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    methods = ("truncated",) if args.no_dense else ("truncated", "dense")
    with (single_thread() if not args.no_pin else contextlib.nullcontext("not pinned")) as note:
        rows = run_core_benchmark(args.n_query, tuple(args.n_known), args.repeats, args.seed,
                                  layouts=tuple(args.layout), methods=methods, pin=False,
                                  max_neighbors=tuple(args.max_neighbors),
                                  symmetric_known=tuple(args.symmetric_known))
    print(f"core regression benchmark ({note}; k-d tree workers=1)")
    print_table(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
