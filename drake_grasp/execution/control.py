"""PR2 control: joint trajectories, the PD command layout, gravity compensation, gripper commands.

The arm and gripper motors are the model's PD-controlled actuators (``drake:controller_gains``): the
plant's discrete (SAP) solver applies ``u = clamp(-Kp (q - qd) - Kd (v - vd), +-effort)`` implicitly,
which is stable at high gains, and respects the motors' effort limits (30/10 N m, and twice the grip
force on the gripper motor, see :func:`drake_grasp.execution.robot.add_pr2`). The desired state comes through
``plant.get_desired_state_input_port(pr2)``.

Gravity: the real PR2 arm carries its own weight on a passive spring counterbalance, and its motors
alone could not (an outstretched arm needs ~45 N m at the shoulder, above the 30 N m limit).
:func:`add_gravity_compensation` models it as an exact gravity feed-forward of the robot's links
(Drake's ``InverseDynamics`` in gravity-compensation mode) applied as a generalized force outside the
motors' limits. The payload is left to the PD loop, as on the robot.

Trajectories: a move is a polyline of joint knots traversed with a smooth (zero end velocity)
time scaling, so the executed path is exactly the one the IK filter checked; :func:`polyline_trajectory`
samples it into a cubic-Hermite ``PiecewisePolynomial`` with exact derivatives.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import MatrixGain
from pydrake.trajectories import PiecewisePolynomial

from drake_grasp.execution.robot import ARM_JOINTS, LEFT_FINGER_JOINT, Pr2


def smoothstep(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic time scaling s(tau) on [0, 1] with zero velocity and acceleration at both ends.

    Returns
    -------
    s, ds_dtau : ndarray
        Same shape as ``tau`` (clipped to [0, 1]).
    """
    t = np.clip(tau, 0.0, 1.0)
    return t**3 * (10 - 15 * t + 6 * t**2), 30 * t**2 * (1 - t) ** 2


def polyline_samples(knots: np.ndarray, duration: float, dt: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample the traversal of a joint polyline with :func:`smoothstep` timing.

    The path parameter runs along the polyline in proportion to each edge's largest joint change,
    so the speed profile is smooth across knots.

    Parameters
    ----------
    knots : ndarray, shape (k, n)
        Joint configurations, k >= 1 (a single knot is a hold).
    duration : float
        Seconds, > 0.
    dt : float
        Sampling step (s).

    Returns
    -------
    t : ndarray, shape (m,)
        Sample times from 0 to ``duration``.
    q, v : ndarray, shape (m, n)
        Positions and velocities.
    """
    knots = np.atleast_2d(np.asarray(knots, float))
    m = max(2, int(np.ceil(duration / dt)) + 1)
    t = np.linspace(0.0, duration, m)
    s, ds = smoothstep(t / duration)
    if len(knots) == 1:
        return t, np.repeat(knots, m, axis=0), np.zeros((m, knots.shape[1]))
    edge = np.max(np.abs(np.diff(knots, axis=0)), axis=1)
    if edge.sum() <= 0:
        return t, np.repeat(knots[:1], m, axis=0), np.zeros((m, knots.shape[1]))
    # Arc-length-like coordinate at each knot, normalised to [0, 1].
    cum = np.concatenate([[0.0], np.cumsum(edge)]) / edge.sum()
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(knots) - 2)
    seg = np.maximum(cum[i + 1] - cum[i], 1e-12)
    frac = np.clip((s - cum[i]) / seg, 0.0, 1.0)
    dq = knots[i + 1] - knots[i]
    q = knots[i] + frac[:, None] * dq
    v = dq / seg[:, None] * (ds / duration)[:, None]
    return t, q, v


@dc.dataclass
class TrajectoryBuilder:
    """Concatenates timed moves into one trajectory (n joints).

    Each :meth:`move` traverses a polyline from the current end configuration; :meth:`hold` stays.
    :meth:`build` returns a cubic-Hermite ``PiecewisePolynomial`` through all samples.
    """

    q0: np.ndarray
    t0: float = 0.0
    dt: float = 0.02

    def __post_init__(self):
        self.q0 = np.asarray(self.q0, float)
        self._t = [self.t0]
        self._q = [self.q0]
        self._v = [np.zeros_like(self.q0)]

    @property
    def end_time(self) -> float:
        return self._t[-1]

    @property
    def end(self) -> np.ndarray:
        return self._q[-1]

    def move(self, knots: np.ndarray, duration: float) -> float:
        """Append a move through ``knots`` (k, n) (the first should equal :attr:`end`); returns its end time."""
        knots = np.atleast_2d(np.asarray(knots, float))
        if np.max(np.abs(knots[0] - self.end)) > 1e-6:
            knots = np.vstack([self.end, knots])
        t, q, v = polyline_samples(knots, duration, self.dt)
        start = self.end_time
        self._t += list(start + t[1:])
        self._q += list(q[1:])
        self._v += list(v[1:])
        return self.end_time

    def hold(self, duration: float) -> float:
        return self.move(self.end[None, :], duration)

    def build(self) -> PiecewisePolynomial:
        return PiecewisePolynomial.CubicHermite(
            np.array(self._t), np.array(self._q).T, np.array(self._v).T
        )


def desired_state_gain(pr2: Pr2) -> np.ndarray:
    """Matrix mapping [q_arm (7), v_arm (7), q_finger, v_finger] to the PR2's desired-state layout.

    The plant wants [qd; vd] per actuator, in actuator-index order (see
    ``MultibodyPlant.get_desired_state_input_port``).

    Returns
    -------
    ndarray, shape (2 * n_actuators, 16)
    """
    order = pr2.actuator_order()
    names = list(ARM_JOINTS) + [LEFT_FINGER_JOINT]
    n = len(order)
    if sorted(order) != sorted(names):
        raise ValueError(f"unexpected PR2 actuators {order}")
    M = np.zeros((2 * n, 16))
    for row, joint in enumerate(order):
        col = names.index(joint)
        pos_col = col if col < 7 else 14
        vel_col = col + 7 if col < 7 else 15
        M[row, pos_col] = 1.0
        M[n + row, vel_col] = 1.0
    return M


def add_desired_state_input(builder: DiagramBuilder, plant: MultibodyPlant, pr2: Pr2) -> MatrixGain:
    """Add the layout gain in front of the PR2's desired-state port and return it.

    Its input (16,) is [q_arm (7), v_arm (7), q_finger, v_finger], with ``q_finger`` half the
    desired opening.
    """
    gain = builder.AddNamedSystem("pr2_desired_state_layout", MatrixGain(desired_state_gain(pr2)))
    builder.Connect(gain.get_output_port(), plant.get_desired_state_input_port(pr2.instance))
    return gain


def add_gravity_compensation(builder: DiagramBuilder, plant: MultibodyPlant, pr2: Pr2) -> InverseDynamics:
    """Cancel gravity on the PR2's own links (the counterbalance) through the applied-force port.

    Other bodies (the object) keep their weight: only the PR2's velocity coordinates pass the mask.
    Connects ``plant.get_applied_generalized_force_input_port()``.
    """
    gravity = builder.AddNamedSystem(
        "pr2_counterbalance",
        InverseDynamics(plant, InverseDynamics.InverseDynamicsMode.kGravityCompensation),
    )
    mask = np.zeros((plant.num_velocities(), plant.num_velocities()))
    for j in plant.GetJointIndices(pr2.instance):
        joint = plant.get_joint(j)
        for k in range(joint.velocity_start(), joint.velocity_start() + joint.num_velocities()):
            mask[k, k] = 1.0
    select = builder.AddNamedSystem("pr2_counterbalance_mask", MatrixGain(mask))
    builder.Connect(plant.get_state_output_port(), gravity.get_input_port_estimated_state())
    builder.Connect(gravity.get_output_port_generalized_force(), select.get_input_port())
    builder.Connect(select.get_output_port(), plant.get_applied_generalized_force_input_port())
    return gravity


def gripper_trajectory(times: np.ndarray, openings: np.ndarray) -> PiecewisePolynomial:
    """Piecewise-linear finger command (half the opening) through (time, opening) breakpoints."""
    return PiecewisePolynomial.FirstOrderHold(np.asarray(times, float), (np.asarray(openings, float) / 2)[None, :])
