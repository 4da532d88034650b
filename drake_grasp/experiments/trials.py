"""Trials: one test object at a random pose with its own noise seed, and the keys result files carry.

Every sweep (the Table I comparison, the pipeline benchmark, the cluster calibration) is a list of
:class:`SceneJob` run by :func:`drake_grasp.jobs.run_jobs`; result files are named by the keys below, so
a change to the robot, the station or the planners never reuses results made before it.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json
from pathlib import Path
from typing import Sequence

import numpy as np


def random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) object poses (x, y, yaw) spread over the robot's usual workspace on the table."""
    return np.column_stack([
        rng.uniform(0.58, 0.75, n), rng.uniform(-0.15, 0.15, n), rng.uniform(-np.pi, np.pi, n)
    ])


@dc.dataclass(frozen=True)
class SceneJob:
    """One scene: a model at a pose with a seed (stereo noise, IK, the error draws) and, optionally, the
    world's error model; ``key`` names it in result files (``tag`` names the error model there)."""

    name: str
    index: int
    x: float
    y: float
    yaw: float
    seed: int
    errors: object = None  # an ErrorModel, or None: the default scenario's (exact)
    tag: str = ""

    @property
    def key(self) -> str:
        return f"{self.name}/{self.index}/{self.seed}" + (f"/{self.tag}" if self.tag else "")

    def scenario(self):
        from drake_grasp.scenario import ObjectPlacement, load_scenario, validate_scenario

        scenario = load_scenario()
        scenario.objects = [ObjectPlacement(model=self.name, x=self.x, y=self.y, yaw=self.yaw)]
        scenario.seed = self.seed
        if self.errors is not None:
            scenario.errors = dc.replace(self.errors, friction_range=list(self.errors.friction_range),
                                         mass_scale_range=list(self.errors.mass_scale_range))
            validate_scenario(scenario)
        return scenario


def named_rng(seed: int, text: str) -> np.random.Generator:
    """A random stream of its own for a named draw (a model's poses, one hard scene), from the run's seed."""
    return np.random.default_rng([seed, int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")])


def make_jobs(names: Sequence[str], scenes_per_object: int, seed: int = 0, salt: str = "cluster") -> list[SceneJob]:
    """Random poses (:func:`random_poses`) for each model, each with its own noise seed.

    A model's jobs depend only on (its name, ``seed``, ``scenes_per_object``, ``salt``), so adding models
    to a run keeps the others' jobs. Each sweep has its own salt ("" for the recognition calibration's
    clouds, the first sweep), so different sweeps see different poses.
    """
    jobs = []
    for name in names:
        rng = named_rng(seed, f"{salt}:{name}:{seed}" if salt else f"{name}:{seed}")
        poses = random_poses(scenes_per_object, rng)
        noise = rng.integers(0, 2**31 - 1, scenes_per_object)
        for i, ((x, y, yaw), s) in enumerate(zip(poses, noise)):
            jobs.append(SceneJob(name, i, float(x), float(y), float(yaw), int(s)))
    return jobs


#: Modules whose source decides how a trial is perceived, planned and executed.
_STATION_MODULES = ("station", "world", "scenario", "errors", "perception.camera", "perception.segmentation",
                    "perception.stereo_noise", "execution.executive", "execution.ik_filter", "execution.outcome",
                    "execution.world_model", "execution.control", "planning.systems")


def execution_key() -> str:
    """Identity of how grasps are executed: the PR2 model files, the executive's timing, the IK filter's
    parameters, the grip force, the default scenario and the station's source."""
    import importlib

    from drake_grasp.execution import robot
    from drake_grasp.execution.executive import ExecutionTiming
    from drake_grasp.execution.ik_filter import IkParams
    from drake_grasp.scenario import load_scenario

    h = hashlib.sha256(json.dumps([robot.model_digest(), dc.asdict(ExecutionTiming()), dc.asdict(IkParams()),
                                   robot.DEFAULT_GRIP_FORCE, dc.asdict(load_scenario())], sort_keys=True,
                                  default=str).encode())
    for name in _STATION_MODULES:
        h.update(Path(importlib.import_module(f"drake_grasp.{name}").__file__).read_bytes())
    return h.hexdigest()[:12]
