"""The hard set (beyond the paper; issue 14): test objects placed so that the head camera's first view
cuts them at the image border.

The exact world's Table I fails only objects that do not fit the gripper or cannot be reached, so it
cannot tell a planner that copes with a partial view from one that is lucky. Here each object stands at
x = :data:`HARD_X` with its centre beyond the image's right-hand border (the robot's right, where its right
arm reaches) by :data:`OUTSIDE_FRACTION` of its half-width: about a quarter of it is in view. The yaw and the
noise seed are drawn per object from the seed, as :func:`drake_grasp.experiments.trials.make_jobs` does.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np

from drake_grasp.experiments.trials import SceneJob

#: Depth of the hard poses (m from the base).
HARD_X = 0.62
#: How far the object's centre lies beyond the image border, as a fraction of its half-width.
OUTSIDE_FRACTION = 0.5


def view_edge_y(scenario, x: float, z: float) -> float:
    """|y| (m) at which the head camera's right-hand image border, along the image's middle row, meets the
    horizontal plane at height ``z``, at depth ``x`` along the world x axis (the view widens with depth)."""
    from drake_grasp.perception.camera import head_camera_info
    from drake_grasp.scenario import camera_pose

    X_WC, info = camera_pose(scenario), head_camera_info(scenario)
    # The border is the plane through the camera centre spanned by the last column's ray and the image's
    # vertical; solve it for y at the given x and z.
    d_W = X_WC[:3, :3] @ np.array([(info.width() - 1 - info.center_x()) / info.focal_x(), 0.0, 1.0])
    n = np.cross(d_W, X_WC[:3, 1])
    p = X_WC[:3, 3]
    if abs(n[1]) < 1e-12:
        raise ValueError("the image border is parallel to the world y axis")
    y = p[1] - (n[0] * (x - p[0]) + n[2] * (z - p[2])) / n[1]
    return float(abs(y))


def make_hard_jobs(names: Sequence[str], seed: int = 0) -> list[SceneJob]:
    """One hard scene per model (see the module notes)."""
    from drake_grasp.objects.models import get_model
    from drake_grasp.scenario import load_scenario

    scenario = load_scenario()
    jobs = []
    for name in names:
        model = get_model(name)
        half_width = float(max(model.dimensions[:2])) / 2
        z = scenario.table.height + float(model.dimensions[2]) / 2
        y = -(view_edge_y(scenario, HARD_X, z) + OUTSIDE_FRACTION * half_width)
        digest = int.from_bytes(hashlib.sha256(f"hard:{name}:{seed}".encode()).digest()[:8], "little")
        rng = np.random.default_rng([seed, digest])
        # The pose enters the key, so results of other hard poses are never reused.
        jobs.append(SceneJob(name, 0, HARD_X, float(y), float(rng.uniform(-np.pi, np.pi)),
                             int(rng.integers(0, 2**31 - 1)), tag=f"hard{y:+.4f}"))
    return jobs
