"""The hard set (beyond the paper; issue 14): test objects at poses whose first view misleads.

The exact world's Table I fails only objects that do not fit the gripper or cannot be reached, so it
cannot tell a planner that copes with a partial view from one that is lucky. Three kinds of hard scene
(:data:`HARD_KINDS`):

* ``border`` (every model): the object stands at x = :data:`HARD_X` with its centre beyond the image's
  right-hand border (the robot's right, where its right arm reaches) by :data:`OUTSIDE_FRACTION` of its
  half-width: about a quarter of it is in view;
* ``hidden_handle`` (models with a handle: mugs, pitchers): the handle points straight away from the head
  camera, behind the body, so the cluster looks like a plain cylinder and the handle's grasps are unseen;
* ``edge_on`` (models that are not round): the long horizontal axis lies along the line of sight, so the
  camera sees the narrow end -- for a box its thin face, for a mug or pitcher its handle in front of the
  body -- and the depth of the object is unseen.

The latter two stand at a random reachable position (:func:`drake_grasp.experiments.trials.make_jobs`'s)
with the yaw fixed by the camera, within :data:`YAW_JITTER`. The yaws and noise seeds are drawn per object
from the seed; each scene's kind and pose enter its key, so results of other hard poses are never reused.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from drake_grasp.experiments.trials import SceneJob

#: Depth of the hard poses (m from the base).
HARD_X = 0.62
#: How far the object's centre lies beyond the image border, as a fraction of its half-width.
OUTSIDE_FRACTION = 0.5
#: The kinds of hard scene, in the order they are made.
HARD_KINDS = ("border", "hidden_handle", "edge_on")
#: Object classes whose models carry a handle on their +x side (drake_grasp.objects.shapes).
HANDLED_CLASSES = ("mug", "pitcher")
#: Largest turn off the camera-fixed yaw of the hidden-handle and edge-on poses (rad).
YAW_JITTER = np.radians(10.0)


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


def hard_kinds_of(model) -> tuple[str, ...]:
    """The kinds of hard scene a model gets (see the module notes)."""
    kinds = ["border"]
    if model.object_class in HANDLED_CLASSES:
        kinds.append("hidden_handle")
    if not model.symmetric:
        kinds.append("edge_on")
    return tuple(kinds)


def away_from_camera_yaw(scenario, x: float, y: float) -> float:
    """The yaw (rad) that points an object's +x axis straight away from the head camera, seen from above."""
    from drake_grasp.scenario import camera_pose

    p_WC = camera_pose(scenario)[:3, 3]
    return float(np.arctan2(y - p_WC[1], x - p_WC[0]))


def make_hard_jobs(names: Sequence[str], seed: int = 0, kinds: Sequence[str] = HARD_KINDS) -> list[SceneJob]:
    """The hard scenes of each model (see the module notes), model by model, in :data:`HARD_KINDS` order."""
    from drake_grasp.experiments.trials import make_jobs, named_rng
    from drake_grasp.objects.models import get_model
    from drake_grasp.scenario import load_scenario

    unknown = set(kinds) - set(HARD_KINDS)
    if unknown:
        raise ValueError(f"unknown hard-set kinds {sorted(unknown)}; known: {', '.join(HARD_KINDS)}")
    scenario = load_scenario()
    jobs = []
    for name in names:
        model = get_model(name)
        for kind in (k for k in HARD_KINDS if k in kinds and k in hard_kinds_of(model)):
            # Each kind its own stream ("border" keeps the original one), so a scene does not depend on
            # which other kinds are asked for.
            rng = named_rng(seed, f"hard:{name}:{seed}" + ("" if kind == "border" else f":{kind}"))
            if kind == "border":
                half_width = float(max(model.dimensions[:2])) / 2
                z = scenario.table.height + float(model.dimensions[2]) / 2
                y = -(view_edge_y(scenario, HARD_X, z) + OUTSIDE_FRACTION * half_width)
                jobs.append(SceneJob(name, 0, HARD_X, float(y), float(rng.uniform(-np.pi, np.pi)),
                                     int(rng.integers(0, 2**31 - 1)), tag=f"hard{y:+.4f}"))
                continue
            (place,) = make_jobs([name], 1, seed, salt=f"hard-{kind}")
            # The long horizontal axis of every non-round model is its x axis, the handle's side: hidden, the
            # handle points away from the camera; edge-on, a handle points at it (a box is the same both ways).
            yaw = away_from_camera_yaw(scenario, place.x, place.y) + float(rng.uniform(-YAW_JITTER, YAW_JITTER))
            if kind == "edge_on" and model.object_class in HANDLED_CLASSES:
                yaw += np.pi
            yaw = float(np.arctan2(np.sin(yaw), np.cos(yaw)))
            jobs.append(SceneJob(name, 0, place.x, place.y, yaw, place.seed,
                                 tag=f"{kind}{place.x:.4f}{place.y:+.4f}{yaw:+.4f}"))
    return jobs
