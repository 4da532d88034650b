"""Judging what happened, from the physics: the only part of the station that reads the true world.

:class:`OutcomeMonitor` watches the plant while the :class:`~drake_grasp.execution.executive.GraspExecutive`
works and judges every attempt at the end of its hold:

* **success**: the object's lowest point is at least 5 cm above the table and both fingers touch it;
* otherwise the **reason**: ``"collision"`` (the robot touched the table, or the arm, not the hand,
  touched an object), ``"dropped"`` (it was lifted at some point, at least 2 cm, but is not held at the
  end) or ``"missed"``.

The judged object is the true object nearest the grasp when the fingers close. Clearing a table, the
monitor also records whether the object ended up off the table after its release (``cleared``).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults, MultibodyPlant
from pydrake.systems.framework import LeafSystem

from drake_grasp.execution import robot as pr2_model
from drake_grasp.execution.executive import ExecutiveStatus

#: Success thresholds (m).
MIN_LIFT = 0.05
DROPPED_LIFT = 0.02
#: How often the physics is inspected for contacts and heights (s).
MONITOR_PERIOD = 0.05


def judge_outcome(planned: bool, lift_end: float, max_lift: float, held_end: bool, collision: bool) -> tuple[bool, str]:
    """Success and reason from what the physics showed.

    Parameters
    ----------
    planned : bool
        Whether a feasible grasp was executed.
    lift_end, max_lift : float
        Height of the object's lowest point above the table at the end of the hold, and its maximum
        during the lift and the move (m).
    held_end : bool
        Both fingers touch the object at the end of the hold.
    collision : bool
        The robot touched the table, or the arm touched an object.
    """
    if not planned:
        return False, "no feasible grasp"
    if lift_end >= MIN_LIFT and held_end:
        return True, ""
    if collision:
        return False, "collision"
    if max_lift >= DROPPED_LIFT:
        return False, "dropped"
    return False, "missed"


@dc.dataclass(frozen=True)
class AttemptOutcome:
    """The judged outcome of one attempt.

    Attributes
    ----------
    attempt : index of the executive's attempt.
    object_index : the true object grasped at (index into the scenario's objects), -1 if none is near.
    object : its name.
    success, reason : see :func:`judge_outcome`.
    lift_height, max_lift_height : the object's lowest point above the table at the end of the hold, and
        its maximum after the lift started (m).
    held : both fingers touch it at the end of the hold.
    collision : the robot touched the table, or the arm an object, before the end of the hold.
    final_opening : the gripper's opening at the end of the hold (m).
    cleared : after the release, the object is off the table (None until judged, or without a drop).
    """

    attempt: int
    object_index: int
    object: str
    success: bool
    reason: str
    lift_height: float
    max_lift_height: float
    held: bool
    collision: bool
    final_opening: float
    cleared: bool | None = None


@dc.dataclass(frozen=True)
class _Watch:
    """The monitor's state: the attempt being watched and what was seen so far."""

    attempt: int = -1
    object_index: int = -1
    collision: bool = False
    max_lift: float = 0.0
    judged: bool = False
    outcomes: tuple = ()

    def __deepcopy__(self, memo):
        return self


class OutcomeMonitor(LeafSystem):
    """Judges each attempt of the executive from the true physics.

    .. pydrake_system::

        name: OutcomeMonitor
        input_ports:
        - body_poses
        - contact_results
        - robot_state
        - status
        output_ports:
        - outcomes

    ``body_poses`` and ``contact_results`` come from the plant, ``robot_state`` is the PR2 instance's
    state (for the gripper opening), ``status`` the executive's. ``outcomes`` is a tuple of
    :class:`AttemptOutcome`, one per judged attempt.

    Parameters
    ----------
    plant, scene_graph : the station's (finalized; the inspector maps contact geometries to bodies).
    pr2 : the robot.
    objects : per true object, (name, body index, (K, 3) points of its surface in its own frame).
    table_height : the true table top (m).
    table_bounds : (x_min, x_max, y_min, y_max) of the table top, to judge "cleared".
    """

    def __init__(self, plant: MultibodyPlant, scene_graph, pr2: pr2_model.Pr2, objects, table_height: float,
                 table_bounds: tuple[float, float, float, float], period: float = MONITOR_PERIOD):
        super().__init__()
        self._names = [name for name, _, _ in objects]
        self._bodies = [int(b) for _, b, _ in objects]
        self._points_O = [np.asarray(p, float) for _, _, p in objects]
        self._table_z, self._bounds = float(table_height), tuple(float(v) for v in table_bounds)
        inspector = scene_graph.model_inspector()
        self._body_of_geometry = {gid: int(plant.GetBodyFromFrameId(inspector.GetFrameId(gid)).index())
                                  for gid in inspector.GetAllGeometryIds() if plant.GetBodyFromFrameId(
                                      inspector.GetFrameId(gid)) is not None}
        self._robot = {int(b) for b in pr2.robot_bodies()}
        self._hand = {int(b) for b in pr2.gripper_bodies()}
        self._fingers = [int(plant.GetBodyByName(n, pr2.instance).index()) for n in pr2_model.FINGER_BODIES]
        self._world = int(plant.world_body().index())
        offset = plant.GetJointByName(pr2_model.ARM_JOINTS[0], pr2.instance).position_start()
        self._finger_q = pr2.joint(pr2_model.LEFT_FINGER_JOINT).position_start() - offset
        nq = plant.num_positions(pr2.instance)

        self.body_poses_input_port = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.contact_results_input_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self.robot_state_input_port = self.DeclareVectorInputPort("robot_state", 2 * nq)
        self.status_input_port = self.DeclareAbstractInputPort("status", AbstractValue.Make(ExecutiveStatus()))
        self._watch = self.DeclareAbstractState(AbstractValue.Make(_Watch()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.outcomes_output_port = self.DeclareAbstractOutputPort(
            "outcomes", lambda: AbstractValue.Make(()), self._calc_outcomes,
            prerequisites_of_calc={self.abstract_state_ticket(self._watch)})

    # -- what the physics shows --

    def lowest_point(self, poses, k: int) -> float:
        """Height of true object k's lowest point above the table (m)."""
        X = poses[self._bodies[k]]
        z = self._points_O[k] @ X.rotation().matrix()[2] + X.translation()[2]
        return float(np.min(z) - self._table_z)

    def on_table(self, poses, k: int) -> bool:
        """Whether true object k stands or lies on the table top (its centre above the table's footprint,
        its lowest point within 2 cm of the top)."""
        p = poses[self._bodies[k]].translation()
        x0, x1, y0, y1 = self._bounds
        return bool(x0 <= p[0] <= x1 and y0 <= p[1] <= y1 and abs(self.lowest_point(poses, k)) < 0.02)

    def _touching(self, results: ContactResults) -> set[tuple[int, int]]:
        pairs = set()
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pairs.add((int(info.bodyA_index()), int(info.bodyB_index())))
        for i in range(results.num_hydroelastic_contacts()):
            surface = results.hydroelastic_contact_info(i).contact_surface()
            pairs.add((self._body_of_geometry[surface.id_M()], self._body_of_geometry[surface.id_N()]))
        return pairs | {(b, a) for a, b in pairs}

    def _collision(self, pairs) -> bool:
        objects = set(self._bodies)
        for a, b in pairs:
            if a in self._robot and (b == self._world or (b in objects and a not in self._hand)):
                return True
        return False

    def _nearest_object(self, poses, p_W: np.ndarray) -> int:
        best, best_d = -1, 0.15  # farther than this from every object: nothing was grasped at
        for k in range(len(self._bodies)):
            X = poses[self._bodies[k]]
            points = self._points_O[k] @ X.rotation().matrix().T + X.translation()
            d = float(np.min(np.linalg.norm(points - p_W, axis=1)))
            if d < best_d:
                best, best_d = k, d
        return best

    # -- the periodic judge --

    def _update(self, context, state):
        watch: _Watch = context.get_abstract_state(self._watch).get_value()
        status = self.status_input_port.Eval(context)
        attempt = status.current if hasattr(status, "current") else None
        new = watch
        if attempt is not None:
            t, sched = context.get_time(), attempt.schedule
            if attempt.index != watch.attempt:
                new = _Watch(attempt.index, outcomes=watch.outcomes)
            poses = self.body_poses_input_port.Eval(context)
            if not new.judged and t <= sched.judge_time + 1e-9:
                pairs = self._touching(self.contact_results_input_port.Eval(context))
                k = new.object_index
                if k < 0 and t >= sched.phase_start["settle"]:
                    k = self._nearest_object(poses, np.asarray(attempt.choice.result.plan.X_WG)[:3, 3])
                lift = self.lowest_point(poses, k) if k >= 0 and t >= sched.phase_start["lift"] else 0.0
                new = dc.replace(new, object_index=k, collision=new.collision or self._collision(pairs),
                                 max_lift=max(new.max_lift, lift))
            if not new.judged and t >= sched.judge_time - 1e-9:
                new = dc.replace(new, judged=True, outcomes=new.outcomes + (self._judge(context, poses, new),))
            elif new.judged and "carry" in sched.phase_start and t >= sched.end_time - 1e-9 and \
                    new.outcomes and new.outcomes[-1].cleared is None and new.outcomes[-1].attempt == attempt.index:
                last = new.outcomes[-1]
                cleared = last.object_index >= 0 and not self.on_table(poses, last.object_index)
                new = dc.replace(new, outcomes=new.outcomes[:-1] + (dc.replace(last, cleared=cleared),))
        if new is not watch:
            state.get_mutable_abstract_state(self._watch).set_value(new)

    def _judge(self, context, poses, watch: _Watch) -> AttemptOutcome:
        k = watch.object_index
        pairs = self._touching(self.contact_results_input_port.Eval(context))
        held = k >= 0 and all((f, self._bodies[k]) in pairs for f in self._fingers)
        lift = self.lowest_point(poses, k) if k >= 0 else 0.0
        success, reason = judge_outcome(True, lift, max(watch.max_lift, lift), held, watch.collision)
        opening = 2.0 * float(self.robot_state_input_port.Eval(context)[self._finger_q])
        return AttemptOutcome(watch.attempt, k, self._names[k] if k >= 0 else "", success, reason, round(lift, 6),
                              round(max(watch.max_lift, lift), 6), bool(held), bool(watch.collision),
                              round(opening, 6))

    def _calc_outcomes(self, context, output):
        output.set_value(context.get_abstract_state(self._watch).get_value().outcomes)

