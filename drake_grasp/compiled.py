"""The compiled (numba) passes, listed in one place, and their compilation ahead of use.

numba compiles a pass on its first call and caches the machine code on disk (in ``__pycache__`` beside
the source, or under ``$NUMBA_CACHE_DIR``); later processes load it in milliseconds. Compiling all of
them takes about 20 s on the development VM, so ``./run.sh setup`` calls :func:`warm_up`, which runs
each pass once on a small synthetic problem through the wrappers the pipeline itself calls (so with
the argument types the pipeline uses), and the first ``drake-grasp demo`` does not wait for it.

``python -m drake_grasp.compiled`` runs :func:`warm_up` and prints what it compiled.
"""

from __future__ import annotations

import importlib
import time

import numpy as np

#: Every pass the pipeline calls from Python: (module, function). Helpers the passes call from compiled
#: code are compiled with them.
KERNELS = (
    ("drake_grasp.perception._cloud_kernels", "crop_box"),
    ("drake_grasp.perception._cloud_kernels", "converge_plane"),
    ("drake_grasp.recognition._fit_kernel", "normal_equations"),
    ("drake_grasp.recognition._fit_kernel", "distances"),
    ("drake_grasp.planning._cluster_kernel", "advance_counts"),
    ("drake_grasp.planning._cluster_kernel", "fixed_pose_counts"),
    ("drake_grasp.core._symmetry_kernels", "sup_bounds"),
    ("drake_grasp.core._symmetry_kernels", "symmetric_brackets"),
    ("drake_grasp.core._symmetry_kernels", "symmetric_pair_terms"),
    ("drake_grasp.core._merge_kernel", "greedy_merge"),
)


def dispatchers() -> dict[str, object]:
    """The numba dispatchers of :data:`KERNELS`, by ``module.function``."""
    return {f"{m}.{f}": getattr(importlib.import_module(m), f) for m, f in KERNELS}


def _synthetic_scene(rng: np.random.Generator):
    """A level table at 0.72 m with a 6 x 6 x 10 cm box of points on it, as a world-frame cloud."""
    table = np.column_stack([rng.uniform(0.45, 1.0, 6000), rng.uniform(-0.35, 0.35, 6000), np.full(6000, 0.72)])
    table[:, 2] += rng.normal(0.0, 0.001, len(table))
    u = rng.uniform(-0.03, 0.03, (3000, 2))
    side = np.column_stack([np.full(1500, -0.03), u[:1500, 0]])  # the face towards the camera (-x)
    top = u[1500:]
    box = np.vstack([np.column_stack([side[:, 0], side[:, 1], rng.uniform(0.0, 0.1, 1500)]),
                     np.column_stack([top[:, 0], top[:, 1], np.full(1500, 0.1)])])
    box += [0.7, 0.0, 0.72]
    return np.vstack([table, box])


def warm_up(seed: int = 0) -> dict[str, int]:
    """Run every pass of :data:`KERNELS` once on a small synthetic problem (compiling it, or loading it
    from numba's cache). Returns the number of compiled signatures of each."""
    import trimesh

    from drake_grasp.core import GraspRegressor, merge_near_duplicates
    from drake_grasp.perception.segmentation import segment_cloud
    from drake_grasp.planning.cluster import evaluate_on_cluster, plan_cluster_grasps
    from drake_grasp.recognition.distance_field import FieldBank, build_distance_field
    from drake_grasp.recognition.recognizer import _mean_distance, _normal_equations

    rng = np.random.default_rng(seed)
    seg = segment_cloud(_synthetic_scene(rng))
    cluster, table = seg.clusters[0], seg.table
    plan = plan_cluster_grasps(cluster, table)
    evaluate_on_cluster(plan.grasps.X, cluster, table)
    merge_near_duplicates(plan.grasps)

    # A symmetric model's regression (brackets, the pair integrals of the queries they leave open) and
    # its closed-form bound.
    X_known = plan.grasps.X.copy()
    X_known[:, :3, 3] -= np.asarray(cluster.centroid)
    reg = GraspRegressor(X_known, rng.uniform(0.2, 0.9, len(X_known)), symmetry_axis=[0.0, 0.0, 1.0])
    queries = X_known.copy()
    queries[:, :3, 3] += rng.normal(0.0, 0.01, (len(queries), 3))
    reg(queries, tolerance=0.0)
    reg.upper_bound(queries, tight=True)

    # The recogniser's passes on a cylinder's distance field.
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.1)
    mesh.apply_translation([0.0, 0.0, 0.05])
    bank = FieldBank.from_fields([build_distance_field(mesh, name="warm_up")])
    q = np.column_stack([rng.normal(0.0, 0.03, (200, 2)), rng.uniform(0.0, 0.1, 200)])
    theta = np.column_stack([rng.normal(0.0, 0.01, (8, 2)), rng.uniform(-np.pi, np.pi, 8)])
    fid = np.zeros(8, np.intp)
    _normal_equations(bank, fid, q, theta, np.ones(8, np.float32))
    _mean_distance(bank, fid, q, theta)
    _mean_distance(bank, fid, q, theta, nearest=True)
    return {name: len(d.signatures) for name, d in dispatchers().items()}


def main() -> None:
    start = time.perf_counter()
    compiled = warm_up()
    print(f"compiled passes ready in {time.perf_counter() - start:.1f} s: "
          + ", ".join(f"{name.rsplit('.', 1)[1]} ({n})" for name, n in compiled.items()))


if __name__ == "__main__":
    main()
