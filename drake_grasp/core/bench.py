"""Benchmark of the regression kernel (Eq. 2-3): ``python -m drake_grasp.core.bench``.

Times :class:`~drake_grasp.core.GraspRegressor` on synthetic but object-like data: known grasps
with uniformly random orientations spread over a box, queries obtained by perturbing randomly
chosen known grasps (1 cm positional noise, ~0.3 rad orientational noise), confidences uniform in
[0, 1]. Two layouts:

``object``
    Every known grasp on one object-sized region (a 0.2 m cube). The density grows with the
    number of known grasps, so does the number of kernel pairs within the cutoff, and so does
    the cost: a stress test (100,000 grasps on one object is ~200x the paper's 539 per model).
``scene``
    Constant, object-scale density: 1,000 grasps per (0.2 m)^3, i.e. the cube side grows as
    0.2 m * (n_known / 1000)^(1/3) -- like a database of many object-sized models. The number of
    pairs per query stays bounded, so the cost grows only with the tree depth.

The index (k-d tree over the known grasps) is built once per known set, as in use, and its build
time is reported separately (``build_s``); ``median_s`` is one evaluation of all queries.
Timing is single-core: k-d tree queries use one worker, and :func:`single_thread` pins the
process to one CPU and limits OpenBLAS (used by the dense path's matrix products) to one thread.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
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


def _median_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def run_core_benchmark(n_query: int = 1000, n_known=(1000, 10000, 100000), repeats: int = 5,
                       seed: int = 0, layouts=("object", "scene"),
                       methods=("truncated", "dense"), dense_max_known: int = 100000,
                       pin: bool = True) -> list[dict]:
    """Time truncated and dense regression.

    Parameters
    ----------
    n_query : int
        Number of query grasps.
    n_known : sequence of int
        Sizes of the known set.
    repeats : int
        Timed evaluations per configuration (the median is reported).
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

    Returns
    -------
    list of dict
        One row per (layout, n_known, method) with keys ``n_query``, ``n_known``, ``method``,
        ``median_s``, plus ``layout``, ``side_m`` (box side), ``pairs_per_query`` (truncated:
        kernel pairs evaluated per query), ``build_s`` (index build, truncated) and
        ``max_abs_diff`` (truncated vs dense on the same data, when both ran).
    """
    rows = []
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
                t0 = time.perf_counter()
                reg = GraspRegressor(Xk, ck).build_index()
                build = time.perf_counter() - t0
                results = {}
                for method in methods:
                    if method == "dense" and nk > dense_max_known:
                        continue
                    reps = repeats if method == "truncated" else max(1, min(repeats, 3))
                    med, out = _median_time(lambda: reg(Xq, method=method), reps)
                    results[method] = out
                    row = dict(n_query=n_query, n_known=nk, method=method, median_s=med,
                               layout=layout, side_m=side)
                    if method == "truncated":
                        row["build_s"] = build
                        row["pairs_per_query"] = _pairs_per_query(reg, Xq)
                    rows.append(row)
                if "truncated" in results and "dense" in results:
                    diff = float(np.abs(results["truncated"] - results["dense"]).max())
                    for row in rows[-len(results):]:
                        row["max_abs_diff"] = diff
    return rows


def _pairs_per_query(reg: GraspRegressor, Xq: np.ndarray) -> float:
    return len(reg.pairs(Xq)[0]) / len(Xq)


def format_table(rows: list[dict]) -> str:
    """Render benchmark rows as a markdown table."""
    head = ("| layout | box side (m) | n_query | n_known | method | median (ms) | pairs/query "
            "| index build (ms) | max |trunc - dense| |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        ppq = f"{r['pairs_per_query']:.0f}" if "pairs_per_query" in r else ""
        build = f"{r['build_s'] * 1e3:.1f}" if "build_s" in r else ""
        diff = f"{r['max_abs_diff']:.1e}" if "max_abs_diff" in r else ""
        lines.append(f"| {r['layout']} | {r['side_m']:.2f} | {r['n_query']} | {r['n_known']} | "
                     f"{r['method']} | {r['median_s'] * 1e3:.2f} | {ppq} | {build} | {diff} |")
    return "\n".join(lines)


def summarize(rows: list[dict]) -> str:
    """One line per layout: truncated time at 10k known and the 1k -> 100k cost ratio."""
    out = []
    for layout in dict.fromkeys(r["layout"] for r in rows):
        t = {r["n_known"]: r["median_s"] for r in rows
             if r["layout"] == layout and r["method"] == "truncated"}
        parts = [f"{layout}:"]
        if 10000 in t:
            parts.append(f"10k known {t[10000] * 1e3:.1f} ms (target <= 20 ms)")
        if 1000 in t and 100000 in t:
            parts.append(f"100k/1k cost ratio {t[100000] / t[1000]:.2f} (target <= 5)")
        out.append(" ".join(parts))
    return "\n".join(out)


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
    args = ap.parse_args(argv)
    methods = ("truncated",) if args.no_dense else ("truncated", "dense")
    with (single_thread() if not args.no_pin else contextlib.nullcontext("not pinned")) as note:
        rows = run_core_benchmark(args.n_query, tuple(args.n_known), args.repeats, args.seed,
                                  layouts=tuple(args.layout), methods=methods, pin=False)
    print(f"core regression benchmark ({note}; k-d tree workers=1)")
    print(format_table(rows))
    print(summarize(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
