"""The compiled passes (drake_grasp.compiled): the list is complete, and the set-up's warm-up compiles
them with the argument types the pipeline itself uses (so the first real run compiles nothing)."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
from numba.core.registry import CPUDispatcher

from drake_grasp import compiled

sys.path.insert(0, str(Path(__file__).parent))
from test_collaborative_record import inputs  # noqa: E402  (the recorded planner inputs)

PACKAGE = Path(compiled.__file__).parent


def _public_dispatchers():
    """Every public numba dispatcher defined in a module of the package's kernel modules."""
    found = set()
    for path in PACKAGE.rglob("_*kernel*.py"):
        name = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and not attr.startswith("_") and value.__module__ == name:
                found.add((name, attr))
    return found


def test_every_compiled_pass_is_listed():
    assert _public_dispatchers() == set(compiled.KERNELS)


def test_the_warm_up_compiles_what_the_pipeline_calls():
    from drake_grasp.perception.segmentation import segment_cloud
    from drake_grasp.planning.collaborative import plan_collaborative
    from drake_grasp.recognition.recognizer import recognize_cluster

    counts = compiled.warm_up()
    assert all(n >= 1 for n in counts.values()), counts
    before = {name: list(d.signatures) for name, d in compiled.dispatchers().items()}
    # The real pipeline: a float32 cloud through the segmenter, a recorded cluster through recognition
    # with the database, and the recorded plan with its seven symmetric detections.
    cloud = compiled._synthetic_scene(np.random.default_rng(5)).astype(np.float32)
    assert segment_cloud(cloud).clusters
    cluster, table, dets = inputs("tumbler_water", "database")
    assert recognize_cluster(cluster, table)
    assert len(plan_collaborative(cluster, table, dets).grasps) > 0
    after = {name: list(d.signatures) for name, d in compiled.dispatchers().items()}
    assert after == before  # nothing compiled beyond the warm-up's signatures


def test_the_closed_form_bound_keeps_negative_confidences_when_every_known_grasp_is_near():
    """As numpy's max(where(near, c, 0)): with every known grasp equally similar, the largest of their
    (negative) confidences, not 0."""
    from drake_grasp.core._symmetry_kernels import sup_bounds

    Kf = np.zeros((19, 3))
    out = sup_bounds(np.zeros((1, 19)), Kf, np.array([-0.5, -0.2, -0.7]), 2.5, 1e-9, -8.0, 0.0)
    np.testing.assert_allclose(out, [-0.2 * np.exp(1e-9)])
    # One known grasp far below the best: 0 enters the maximum.
    Kf[0, 2] = -100.0  # k0 of the third pair (query factor q[0] = 1)
    Qf = np.zeros((1, 19))
    Qf[0, 0] = 1.0
    out = sup_bounds(Qf, Kf, np.array([-0.5, -0.2, -0.7]), 2.5, 1e-9, -8.0, 0.0)
    np.testing.assert_allclose(out, [0.0])
