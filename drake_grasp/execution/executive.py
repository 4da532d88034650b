"""GraspExecutive: look, pick the first feasible grasp, execute it, and (clearing a table) look again.

At ``start_time`` the executive *looks*: it evaluates its ``choice`` input, which pulls the whole station
pipeline at the current state (camera, stereo noise, segmentation, recognition, planners, combiner, and
the IK feasibility filter in decreasing confidence, :class:`~drake_grasp.execution.ik_filter.IkFeasibilityFilter`).
The first feasible plan becomes one open-loop schedule:

==========  ===========================================================================
transit     current configuration -> pregrasp, gripper opening to the approach width
approach    straight line along +x_G to the grasp
close       fingers close with the motor's limited force (the arm holds)
settle      the grip settles
lift        straight up (``IkParams.lift_height``, at least 10 cm)
side        straight to the side (``IkParams.side_distance``, at least 20 cm)
hold        1 s (the outcome is judged at its end)
carry       (table clearing) joint move to the home configuration, the hand over the drop zone
release     the gripper opens and the object falls into the drop zone
clear       the arm waits for it to land, out of the camera's view
==========  ===========================================================================

Clearing a table, the executive looks again when a schedule ends, until nothing perceived has a feasible
grasp or ``max_attempts`` attempts were made. It streams the PR2's desired state (PD set points). The
outcome (held, dropped, missed) is judged from the physics by :mod:`drake_grasp.execution.outcome`, not
here: the executive knows only what the robot knows.
"""

from __future__ import annotations

import dataclasses as dc
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from drake_grasp.execution import robot as pr2_model
from drake_grasp.execution.control import TrajectoryBuilder, desired_state_gain, gripper_trajectory
from drake_grasp.execution.ik_filter import FilterResult, GraspChoice, GraspPlan

PHASES = ("transit", "approach", "close", "settle", "lift", "side", "hold")
#: Phases added when the object is carried to the drop zone (table clearing).
DROP_PHASES = ("carry", "release", "clear")


@dc.dataclass(frozen=True)
class ExecutionTiming:
    """Durations of the execution phases (s)."""

    max_joint_speed: float = 1.5  # rad/s, peak, sets the transit and carry durations
    min_transit: float = 1.0
    approach: float = 1.0
    close: float = 0.6
    settle: float = 0.3
    lift: float = 1.0
    side: float = 1.5
    hold: float = 1.0
    release: float = 0.5
    clear: float = 0.7  # the released object falls about a metre in 0.45 s

    def transit(self, knots: np.ndarray) -> float:
        # Quintic timing peaks at 15/8 of the mean speed.
        travel = float(np.sum(np.max(np.abs(np.diff(knots, axis=0)), axis=1))) if len(knots) > 1 else 0.0
        return max(self.min_transit, 1.875 * travel / self.max_joint_speed)


@dc.dataclass(frozen=True)
class Schedule:
    """An executable plan: arm and finger trajectories and the start time of each phase (immutable)."""

    plan: GraspPlan
    arm: object  # PiecewisePolynomial, 7 rows
    finger: object  # PiecewisePolynomial, 1 row (half the opening)
    phase_start: dict  # phase -> start time (s); "judge" -> end of the hold; "end" -> end of the schedule

    @property
    def end_time(self) -> float:
        return self.phase_start["end"]

    @property
    def judge_time(self) -> float:
        """When the outcome is judged: the end of the hold, before any carry to the drop zone."""
        return self.phase_start["judge"]

    def __deepcopy__(self, memo):
        # Never mutated: the abstract state copies it on every update, so share it.
        return self


def make_schedule(plan: GraspPlan, q_start: np.ndarray, opening_start: float, t0: float,
                  timing: ExecutionTiming = ExecutionTiming()) -> Schedule:
    """Timed arm and gripper trajectories for a feasible plan, starting at time ``t0``.

    Parameters
    ----------
    plan : GraspPlan
        Feasible; its transit starts at ``q_start``. With a ``drop`` segment the schedule carries the object
        there, releases it and waits (:data:`DROP_PHASES`).
    q_start : ndarray, shape (7,)
    opening_start : float
        Gripper opening at ``t0`` (m).
    """
    if not plan.feasible:
        raise ValueError("cannot schedule an infeasible plan")
    seg = plan.segments
    arm = TrajectoryBuilder(np.asarray(q_start, float), t0)
    starts = {"transit": t0}
    starts["approach"] = arm.move(seg["transit"], timing.transit(seg["transit"]))
    starts["close"] = arm.move(seg["approach"], timing.approach)
    starts["settle"] = arm.hold(timing.close)
    starts["lift"] = arm.hold(timing.settle)
    starts["side"] = arm.move(seg["lift"], timing.lift)
    starts["hold"] = arm.move(seg["side"], timing.side)
    starts["judge"] = arm.hold(timing.hold)
    # The gripper opens during the transit and closes to zero: on an object the motor's effort limit
    # caps the squeeze, so the commanded set point only sets the closing speed.
    times = [t0, starts["approach"], starts["close"], starts["settle"], starts["judge"]]
    openings = [opening_start, plan.opening, plan.opening, 0.0, 0.0]
    if "drop" in seg:
        starts["carry"] = starts["judge"]
        starts["release"] = arm.move(seg["drop"], timing.transit(seg["drop"]))
        starts["clear"] = arm.hold(timing.release)
        starts["end"] = arm.hold(timing.clear)
        times += [starts["release"], starts["clear"], starts["end"]]
        openings += [0.0, pr2_model.DEFAULT_OPEN, pr2_model.DEFAULT_OPEN]
    else:
        starts["end"] = starts["judge"]
    return Schedule(plan, arm.build(), gripper_trajectory(times, openings), starts)


@dc.dataclass(frozen=True)
class Attempt:
    """One look that found a feasible grasp, and the schedule that executes it.

    Attributes
    ----------
    index : int
        0 for the first attempt.
    look_time : float
        Simulated time of the look (s).
    choice : GraspChoice
        What the IK filter chose (the ranked grasps, the world model, the filter's result).
    schedule : Schedule
    look_s : float
        Wall time of the look: perception, planning and the IK filter (s).
    """

    index: int
    look_time: float
    choice: GraspChoice
    schedule: Schedule
    look_s: float = 0.0

    def __deepcopy__(self, memo):
        return self  # immutable

    @property
    def object_id(self) -> int:
        return self.choice.result.target

    @property
    def grasp_index(self) -> int:
        return self.choice.result.index


@dc.dataclass(frozen=True)
class ExecutiveStatus:
    """What the executive did.

    Attributes
    ----------
    mode : str
        ``"waiting"`` (before ``start_time``), ``"viewing"`` (a second view was asked for: the next update
        looks again through it), ``"executing"`` or ``"done"``.
    attempts : tuple of Attempt
        Every attempt so far, the current one last.
    final_choice : GraspChoice or None
        The last look when it found nothing feasible (why the remaining objects stay).
    reason : str
        Why the executive stopped (empty while it works): ``"table clear"``, ``"no feasible grasp"``,
        ``"attempt limit"``, or ``"done"`` after a single attempt.
    looks : int
        Looks taken.
    final_look_s : float
        Wall time of the final look (s).
    """

    mode: str = "waiting"
    attempts: tuple = ()
    final_choice: GraspChoice | None = None
    reason: str = ""
    looks: int = 0
    final_look_s: float = 0.0
    #: The point the second view aims at while one is asked for (mode "viewing" and the look after it).
    view_target: tuple | None = None
    #: The diagnosis that asked for the pending second view.
    view_diagnosis: dict | None = None
    #: One dict per second view taken: the look, the target, the diagnosis before, the outcome after.
    second_views: tuple = ()

    def __deepcopy__(self, memo):
        return self  # immutable (frozen; its parts are never modified)

    @property
    def current(self) -> Attempt | None:
        return self.attempts[-1] if self.attempts else None

    @property
    def schedule(self) -> Schedule | None:
        return self.attempts[-1].schedule if self.attempts else None


def _choice_summary(choice: GraspChoice) -> dict:
    """What a look found: the feasible grasp (rank, confidence, object) or why there was none."""
    if choice.result.plan is None:
        return {"feasible": False, "n_grasps": int(len(choice.grasps)) if choice.grasps is not None else 0}
    k = choice.result.index
    return {"feasible": True, "n_grasps": int(len(choice.grasps)), "rank": int(k),
            "confidence": round(float(choice.grasps.confidence[k]), 4), "object": int(choice.grasps.object_id[k])}


class GraspExecutive(LeafSystem):
    """Looks, plans the first feasible grasp and streams PD set points for the PR2; clears a table.

    .. pydrake_system::

        name: GraspExecutive
        input_ports:
        - choice
        - robot_state
        - camera_pose
        output_ports:
        - desired_state
        - status
        - view_request

    ``choice`` (abstract): the :class:`~drake_grasp.execution.ik_filter.IkFeasibilityFilter`'s output, evaluated
    at each look (which runs perception and planning at the current state). ``robot_state`` (18,): the PR2
    model instance's [q; v] (7 arm joints and two fingers). ``desired_state``: [qd; vd] in the PR2's
    actuator order, for ``plant.get_desired_state_input_port(pr2)``; before the first plan, and when
    nothing is feasible, it holds the configuration the robot had at initialization. ``status``: an
    :class:`ExecutiveStatus`.

    Parameters
    ----------
    pr2 : Pr2
        The simulated robot (for the actuator layout).
    start_time : float
        When to look first (s).
    max_attempts : int
        Stop after this many attempts (1: a single grasp; more: clear the table, which needs plans with a
        ``drop`` segment, ``IkParams(drop=True)``).
    timing : ExecutionTiming
    period : float
        Update period of the mode logic (s).
    second_view : bool
        Take a second view when nothing is trusted and the object needs one (see the notes).
    intrinsics : dict
        The head camera's fx, fy, cx, cy, width, height (needed with ``second_view``).
    trust_threshold : float
        The confidence from which a grasp is trusted (default
        :data:`~drake_grasp.planning.diagnosis.TRUST_THRESHOLD`).

    Notes
    -----
    With ``second_view`` (beyond the paper): when a look's best feasible grasp is not trusted (below
    :data:`~drake_grasp.planning.diagnosis.TRUST_THRESHOLD`, or nothing feasible) and its object needs another
    view (:func:`~drake_grasp.planning.diagnosis.diagnose`), or when the image border cuts that object
    whatever the confidence (``camera_pose``, the believed X_WC, and ``intrinsics`` give the check), the
    executive sets ``view_request`` to the object's centre
    and looks again at the next update, through the
    :class:`~drake_grasp.perception.second_view.ViewFusion` the station puts before the segmenter; that
    look's outcome goes on, and ``status.second_views`` records both. One second view per look.
    """

    def __init__(self, pr2: pr2_model.Pr2, *, start_time: float = 0.0, max_attempts: int = 1,
                 timing: ExecutionTiming = ExecutionTiming(), period: float = 0.05, second_view: bool = False,
                 intrinsics: dict | None = None, trust_threshold: float | None = None):
        super().__init__()
        from drake_grasp.planning.diagnosis import TRUST_THRESHOLD

        if second_view and intrinsics is None:
            raise ValueError("a second view needs the camera intrinsics (for the image-border check)")
        self._second_view, self._intrinsics = bool(second_view), intrinsics
        self._trust = TRUST_THRESHOLD if trust_threshold is None else float(trust_threshold)
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be at least 1, got {max_attempts}")
        self._timing, self._start_time, self._max_attempts = timing, start_time, int(max_attempts)
        self._layout = desired_state_gain(pr2)
        arm_q = [pr2.joint(n).position_start() for n in pr2_model.ARM_JOINTS]
        offset = pr2.plant.GetJointByName(pr2_model.ARM_JOINTS[0], pr2.instance).position_start()
        # Indices in the instance's own state vector [q (9); v (9)].
        self._arm_q = np.array(arm_q) - offset
        self._finger_q = pr2.joint(pr2_model.LEFT_FINGER_JOINT).position_start() - offset
        self._nq = pr2.plant.num_positions(pr2.instance)

        self.choice_input_port = self.DeclareAbstractInputPort(
            "choice", AbstractValue.Make(GraspChoice(None, FilterResult(None, -1, 0, [], 0.0), None)))
        self.robot_state_input_port = self.DeclareVectorInputPort("robot_state", 2 * self._nq)
        self._status = self.DeclareAbstractState(AbstractValue.Make(ExecutiveStatus()))
        # Configuration held before the plan starts: [q_arm (7), half opening].
        self._hold = self.DeclareDiscreteState(8)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._latch_hold)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.desired_state_output_port = self.DeclareVectorOutputPort(
            "desired_state", self._layout.shape[0], self._calc_desired_state,
            prerequisites_of_calc={self.time_ticket(), self.all_state_ticket()},
        )
        self.status_output_port = self.DeclareStateOutputPort("status", self._status)
        # Beyond the paper (issue 14): when nothing is trusted and the object needs another view.
        from drake_grasp.perception.second_view import ViewRequest

        self.camera_pose_input_port = self.DeclareAbstractInputPort("camera_pose", AbstractValue.Make(RigidTransform()))
        self.view_request_output_port = self.DeclareAbstractOutputPort(
            "view_request", lambda: AbstractValue.Make(ViewRequest()),
            lambda context, output: output.set_value(ViewRequest(
                context.get_abstract_state(self._status).get_value().view_target)),
            prerequisites_of_calc={self.all_state_ticket()})

    @property
    def max_attempts(self) -> int:
        return self._max_attempts

    def _latch_hold(self, context, state):
        x = self.robot_state_input_port.Eval(context)
        state.get_mutable_discrete_state(self._hold).set_value(
            np.concatenate([x[self._arm_q], [x[self._finger_q]]]))

    def _look(self, context, status: ExecutiveStatus) -> ExecutiveStatus:
        start = time.perf_counter()
        choice: GraspChoice = self.choice_input_port.Eval(context)
        look_s = time.perf_counter() - start
        looks = status.looks + 1
        if self._second_view:
            if status.view_target is not None:  # this look saw through the second view
                record = {"look": looks, "target": [round(v, 4) for v in status.view_target],
                          "before": status.view_diagnosis, "after": _choice_summary(choice)}
                status = dc.replace(status, view_target=None, view_diagnosis=None,
                                    second_views=status.second_views + (record,))
            elif (request := self._needs_view(context, choice)) is not None:
                target, diagnosis = request
                return dc.replace(status, mode="viewing", view_target=target, view_diagnosis=diagnosis, looks=looks)
        if choice.result.plan is None:
            n_objects = len(choice.world.objects) if choice.world is not None else 0
            reason = "table clear" if n_objects == 0 else "no feasible grasp"
            return dc.replace(status, mode="done", final_choice=choice, reason=reason, looks=looks,
                              final_look_s=look_s)
        x = self.robot_state_input_port.Eval(context)
        t = context.get_time()
        schedule = make_schedule(choice.result.plan, x[self._arm_q], 2 * x[self._finger_q], t, self._timing)
        attempt = Attempt(len(status.attempts), t, choice, schedule, look_s)
        return dc.replace(status, mode="executing", attempts=status.attempts + (attempt,), looks=looks)

    def _needs_view(self, context, choice: GraspChoice):
        """(target (3,), diagnosis dict) when the object of the look's best feasible grasp (or, with nothing
        feasible, the first object) needs another view: its grasp is not trusted and the diagnosis asks for a
        view, or the image border cuts it whatever its confidence; else None."""
        from drake_grasp.planning.collaborative import CollaborativePlan
        from drake_grasp.planning.diagnosis import NEEDS_VIEW, diagnose_perceived

        world, per_object = choice.world, tuple(getattr(choice.plan, "per_object", ()) or ())
        if world is None or world.table is None or not world.objects:
            return None
        threshold = self._trust
        if choice.result.plan is not None:
            k = choice.result.index
            if choice.grasps.confidence[k] >= self._trust:
                threshold = 0.0  # trusted: only a cut object gets a second view (distrust_cut below)
            candidates = [int(choice.grasps.object_id[k])]
        else:
            candidates = range(len(world.objects))
        X_WC = self.camera_pose_input_port.Eval(context).GetAsMatrix4()
        for i in candidates:
            if not (0 <= i < len(per_object)) or not isinstance(per_object[i], CollaborativePlan):
                continue
            # A confident plan on an object the image cuts is not trusted either: its confidences were
            # computed on the part in view (the hard set showed such grasps missing).
            d, cluster = diagnose_perceived(per_object[i], world.objects[i].points, world.table, X_WC,
                                            self._intrinsics, threshold=threshold, distrust_cut=True)
            if d.kind == NEEDS_VIEW:
                target = cluster.X_WB[:3, 3] + [0.0, 0.0, cluster.extents[2] / 2]
                return tuple(float(v) for v in target), {"object": i, **d.to_dict()}
        return None

    def _update(self, context, state):
        status: ExecutiveStatus = context.get_abstract_state(self._status).get_value()
        t = context.get_time()
        new = status
        if (status.mode == "waiting" and t >= self._start_time - 1e-9) or status.mode == "viewing":
            new = self._look(context, status)
        elif status.mode == "executing" and t >= status.schedule.end_time - 1e-9:
            if len(status.attempts) >= self._max_attempts:
                new = dc.replace(status, mode="done", reason="done" if self._max_attempts == 1 else "attempt limit")
            else:
                new = self._look(context, status)
        if new is not status:
            state.get_mutable_abstract_state(self._status).set_value(new)

    def _calc_desired_state(self, context, output):
        status: ExecutiveStatus = context.get_abstract_state(self._status).get_value()
        schedule = status.schedule
        if schedule is None:
            hold = context.get_discrete_state(self._hold).get_value()
            q_arm, v_arm, qf, vf = hold[:7], np.zeros(7), hold[7], 0.0
        else:
            t = np.clip(context.get_time(), schedule.arm.start_time(), schedule.arm.end_time())
            q_arm = schedule.arm.value(t).ravel()
            v_arm = schedule.arm.EvalDerivative(t, 1).ravel()
            tf = np.clip(context.get_time(), schedule.finger.start_time(), schedule.finger.end_time())
            qf = float(schedule.finger.value(tf)[0, 0])
            vf = float(schedule.finger.EvalDerivative(tf, 1)[0, 0])
            if context.get_time() >= schedule.end_time:
                v_arm, vf = np.zeros(7), 0.0
        output.SetFromVector(self._layout @ np.concatenate([q_arm, v_arm, [qf, vf]]))
