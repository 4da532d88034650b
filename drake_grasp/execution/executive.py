"""GraspExecutive: pick the first feasible grasp of a ranked set and execute it on the PR2.

At ``start_time`` the executive reads the ranked grasps and the arm's configuration, runs the IK
feasibility filter (:func:`drake_grasp.execution.ik_filter.first_feasible`: decreasing confidence, infeasible
grasps skipped) and turns the first feasible plan into one open-loop schedule:

==========  ===========================================================================
transit     current configuration -> pregrasp, gripper opening to the approach width
approach    straight line along +x_G to the grasp
close       fingers close with the motor's limited force (the arm holds)
settle      the grip settles
lift        straight up (``IkParams.lift_height``, at least 10 cm)
side        straight to the side (``IkParams.side_distance``, at least 20 cm)
hold        1 s
==========  ===========================================================================

It then streams the PR2's desired state (PD set points) from that schedule. The outcome (held,
dropped, missed) is judged from the physics by :mod:`drake_grasp.execution.run`, not here: the executive
knows only what the robot knows.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from drake_grasp.execution import robot as pr2_model
from drake_grasp.execution.control import TrajectoryBuilder, desired_state_gain, gripper_trajectory
from drake_grasp.execution.ik_filter import FilterResult, GraspPlan, PlanningScene, first_feasible, grasp_arrays

PHASES = ("transit", "approach", "close", "settle", "lift", "side", "hold")


@dc.dataclass(frozen=True)
class ExecutionTiming:
    """Durations of the execution phases (s)."""

    max_joint_speed: float = 1.5  # rad/s, peak, sets the transit duration
    min_transit: float = 1.0
    approach: float = 1.0
    close: float = 0.6
    settle: float = 0.3
    lift: float = 1.0
    side: float = 1.5
    hold: float = 1.0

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
    phase_start: dict  # phase -> start time (s); "end" -> end of the hold

    @property
    def end_time(self) -> float:
        return self.phase_start["end"]

    def __deepcopy__(self, memo):
        # Never mutated: the abstract state copies it on every update, so share it.
        return self


def make_schedule(plan: GraspPlan, q_start: np.ndarray, opening_start: float, t0: float,
                  timing: ExecutionTiming = ExecutionTiming()) -> Schedule:
    """Timed arm and gripper trajectories for a feasible plan, starting at time ``t0``.

    Parameters
    ----------
    plan : GraspPlan
        Feasible; its transit starts at ``q_start``.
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
    starts["end"] = arm.hold(timing.hold)
    # The gripper opens during the transit and closes to zero: on an object the motor's effort limit
    # caps the squeeze, so the commanded set point only sets the closing speed.
    finger = gripper_trajectory(
        [t0, starts["approach"], starts["close"], starts["settle"], starts["end"]],
        [opening_start, plan.opening, plan.opening, 0.0, 0.0],
    )
    return Schedule(plan, arm.build(), finger, starts)


@dc.dataclass(frozen=True)
class ExecutiveStatus:
    """What the executive did.

    Attributes
    ----------
    mode : str
        ``"waiting"`` (before ``start_time``), ``"executing"`` or ``"done"``.
    result : FilterResult or None
        The filter's answer (tried, failures, index of the executed grasp).
    schedule : Schedule or None
        None when no grasp is feasible.
    reason : str
        ``"no feasible grasp"`` when none is, else empty.
    """

    mode: str = "waiting"
    result: FilterResult | None = None
    schedule: Schedule | None = None
    reason: str = ""

    def __deepcopy__(self, memo):
        return self  # immutable (frozen; its result and schedule are never modified)

    @property
    def tried(self) -> int:
        return 0 if self.result is None else self.result.tried

    @property
    def executed_index(self) -> int:
        return -1 if self.result is None else self.result.index


class GraspExecutive(LeafSystem):
    """Plans at ``start_time`` and streams PD set points for the PR2.

    .. pydrake_system::

        name: GraspExecutive
        input_ports:
        - grasps
        - robot_state
        output_ports:
        - desired_state
        - status

    ``grasps`` (abstract): a ``GraspSet`` or (X (N,4,4), width (N,)[, confidence (N,)]) in W, read once
    at ``start_time``. ``robot_state`` (18,): the PR2 model instance's [q; v] (7 arm joints and two
    fingers). ``desired_state``: [qd; vd] in the PR2's actuator order, for
    ``plant.get_desired_state_input_port(pr2)``; before the plan starts, and when no grasp is
    feasible, it holds the configuration the robot had at initialization. ``status``: an
    :class:`ExecutiveStatus`.

    Parameters
    ----------
    scene : PlanningScene
        The world the IK filter plans in.
    pr2 : Pr2
        The simulated robot (for the actuator layout).
    start_time : float
        When to read the grasps and plan (s).
    timing : ExecutionTiming
    seed : int
        IK seeds (grasp i uses (seed, i)).
    period : float
        Update period of the mode logic (s).
    """

    def __init__(self, scene: PlanningScene, pr2: pr2_model.Pr2, *, start_time: float = 0.0,
                 timing: ExecutionTiming = ExecutionTiming(), seed: int = 0, period: float = 0.05):
        super().__init__()
        self._scene, self._timing, self._seed = scene, timing, seed
        self._start_time = start_time
        self._layout = desired_state_gain(pr2)
        arm_q = [pr2.joint(n).position_start() for n in pr2_model.ARM_JOINTS]
        offset = pr2.plant.GetJointByName(pr2_model.ARM_JOINTS[0], pr2.instance).position_start()
        # Indices in the instance's own state vector [q (9); v (9)].
        self._arm_q = np.array(arm_q) - offset
        self._finger_q = pr2.joint(pr2_model.LEFT_FINGER_JOINT).position_start() - offset
        self._nq = pr2.plant.num_positions(pr2.instance)

        self.grasps_input_port = self.DeclareAbstractInputPort("grasps", AbstractValue.Make(object()))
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

    def _latch_hold(self, context, state):
        x = self.robot_state_input_port.Eval(context)
        state.get_mutable_discrete_state(self._hold).set_value(
            np.concatenate([x[self._arm_q], [x[self._finger_q]]]))

    def _update(self, context, state):
        status: ExecutiveStatus = context.get_abstract_state(self._status).get_value()
        t = context.get_time()
        if status.mode == "waiting" and t >= self._start_time - 1e-9:
            X, width, confidence = grasp_arrays(self.grasps_input_port.Eval(context))
            x = self.robot_state_input_port.Eval(context)
            q_start = x[self._arm_q]
            result = first_feasible(self._scene, X, width, confidence=confidence, q_start=q_start,
                                    seed=self._seed)
            if result.plan is None:
                new = ExecutiveStatus("done", result, None, "no feasible grasp")
            else:
                schedule = make_schedule(result.plan, q_start, 2 * x[self._finger_q], t, self._timing)
                new = ExecutiveStatus("executing", result, schedule, "")
            state.get_mutable_abstract_state(self._status).set_value(new)
        elif status.mode == "executing" and t >= status.schedule.end_time - 1e-9:
            state.get_mutable_abstract_state(self._status).set_value(
                dc.replace(status, mode="done"))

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
