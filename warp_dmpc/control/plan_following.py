"""How the inner loop follows a plan between replans (the cascade's x_d), and the stage reference
a plan is asked for. Pure functions of arrays: the cascade calls them, tests check them on
analytic motions (tests/control/test_cascade.py).

The plan's speeds may be read in the semi-implicit Euler model's own sense (`euler`): the model
steps q_{i+1} = q_i + h qd_{i+1}, so qd_{i+1} is the mean speed over step i. The stage reference
then carries position differences, x_d's knot speeds are the means of the steps on either side,
and x_d's speed runs linearly between the step means, at the middle of each step
(`midpoint_segments`). A smooth path that met every knot position would have to overshoot them: a
cubic through a plan that stops in one stage from the speed limit runs 1/6 past the limit (on the
UR5e's scenario i, 0.13 rad/s past the work cell's speed limit; docs/results/constraints).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.reference import JointReference


def stage_reference(reference: JointReference, k: int, hold: int, horizon: int, dt_mpc: float,
                    euler: bool) -> np.ndarray:
    """[N+1, 2n] the reference at the stage times from control step k, every `hold` steps; speeds
    as position differences over a stage when `euler` (the start's: qd - h/2 qdd). Past its end
    the reference goes on at its last speed (a plan asked to stop there would brake through the
    episode's last horizon)."""
    last = len(reference.t) - 1
    steps = k + hold * np.arange(horizon + 1)
    q = reference_positions(reference, steps)
    qd = reference.qd[np.minimum(steps, last)]
    if euler:
        qd[1:] = (q[1:] - q[:-1]) / dt_mpc
        # the start as the cascade reads its own: the mean speed over the step before (qd - h/2 qdd),
        # so the model, started at the reference, follows it exactly under its feedforward torques
        _, qd0, qdd0 = reference_at(reference, k)
        qd[0] = qd0 - 0.5 * dt_mpc * qdd0
    return np.concatenate([q, qd], axis=1)


def reference_positions(reference: JointReference, steps: np.ndarray) -> np.ndarray:
    """[len(steps), n] the reference's joint angles at control steps `steps`; past its end, on at
    its last speed."""
    last = len(reference.t) - 1
    dt = reference.t[1] - reference.t[0] if last > 0 else 0.0
    beyond = np.maximum(steps - last, 0) * dt
    return reference.q[np.clip(steps, 0, last)] + beyond[:, None] * reference.qd[last]


def knot_velocities(plan: np.ndarray, start_speed: np.ndarray, euler: bool) -> np.ndarray:
    """[N+1, n] x_d's speed at each stage time of a plan [N+1, 2n]: the plan's own speeds, or
    (`euler`) the start's instantaneous speed, then the means of the steps on either side."""
    n = plan.shape[1] // 2
    v = plan[:, n:].copy()
    if euler:
        v[0] = start_speed
        v[1:-1] = 0.5 * (plan[1:-1, n:] + plan[2:, n:])
        v[-1] = plan[-1, n:] + 0.5 * (plan[-1, n:] - plan[-2, n:])
    return v


def reference_at(reference: JointReference, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, qd, qdd) of the reference at control step k; past its end, on at its last speed."""
    last = len(reference.t) - 1
    if k <= last:
        return reference.q[k], reference.qd[k], reference.qdd[k]
    return reference_positions(reference, np.array([k]))[0], reference.qd[last], np.zeros_like(reference.qd[last])


def hermite(knots: np.ndarray, knot_velocity: np.ndarray, h: float, s: float):
    """(q, qd, qdd) at time s of the cubic Hermite segments through knots [N+1, n] (positions) with
    speeds knot_velocity [N+1, n], h apart; past the end, the last segment's end."""
    i = min(int(np.floor(s / h + 1e-9)), len(knots) - 2)
    u = min((s - i * h) / h, 1.0)
    q0, v0, q1, v1 = knots[i], knot_velocity[i] * h, knots[i + 1], knot_velocity[i + 1] * h
    q = (2 * u**3 - 3 * u**2 + 1) * q0 + (u**3 - 2 * u**2 + u) * v0 + (3 * u**2 - 2 * u**3) * q1 + (u**3 - u**2) * v1
    qd = ((6 * u**2 - 6 * u) * q0 + (3 * u**2 - 4 * u + 1) * v0 + (6 * u - 6 * u**2) * q1 + (3 * u**2 - 2 * u) * v1) / h
    qdd = ((12 * u - 6) * q0 + (6 * u - 4) * v0 + (6 - 12 * u) * q1 + (6 * u - 2) * v1) / (h * h)
    return q, qd, qdd


def midpoint_segments(knots: np.ndarray, knot_velocity: np.ndarray, h: float, s: float):
    """(q, qd, qdd) at time s of the path whose speed runs linearly from knot_velocity[0] to the
    mean of step 0 at its middle, then linearly between the means of the steps (m_i = (q_{i+1} -
    q_i) / h) at their middles, and on to knot_velocity[-1] at the end; past the end, the end.

    Its speed never leaves the range of the start speed and the step means, so it keeps the speed
    limits the plan keeps. It meets each knot position up to h/8 (m_{i-1} - 2 m_i + m_{i+1}) summed
    since the start (a lag behind a plan that brakes, none at a steady speed); a motion of constant
    acceleration it reproduces exactly."""
    steps = len(knots) - 1
    s = min(max(s, 0.0), steps * h)
    i = min(int(np.floor(s / h + 1e-9)), steps - 1)
    u = s - i * h
    means = (knots[1:] - knots[:-1]) / h  # [N, n]
    start = knot_velocity[: i + 1]  # each step's speed at its start; the end speed of step j is start[j + 1]
    ends = knot_velocity[1: i + 2]
    # the path's lead over each knot: what each step's two ramps cover beyond h m_j
    lead = (0.25 * h * (start[:i] + ends[:i]) - 0.5 * h * means[:i]).sum(axis=0)
    v0, m, v1 = knot_velocity[i], means[i], knot_velocity[i + 1]
    half = 0.5 * h
    if u <= half:
        q = knots[i] + lead + v0 * u + (m - v0) * u * u / h
        return q, v0 + (m - v0) * (u / half), (m - v0) / half
    w = u - half
    q = knots[i] + lead + 0.25 * h * (v0 + m) + m * w + (v1 - m) * w * w / h
    return q, m + (v1 - m) * (w / half), (v1 - m) / half


@dataclass(frozen=True)
class FollowedPlan:
    """A plan made at control step `start_step`: its states [N+1, 2n] at the stage times and x_d's
    knot speeds [N+1, n]; `dt` the control step, `dt_mpc` the stage.

    With `reference` (and the stage reference the plan was asked for, `reference_states`, with its
    knot speeds `reference_velocity`), x_d is the reference itself plus the plan's deviation from it,
    interpolated: a plan that is the reference hands the inner loop the exact reference (its
    accelerations included, which Hermite segments through 10 ms knots would only approximate), and
    a plan that departs from it (a limit, a tube reset) moves x_d by exactly that departure."""

    start_step: int
    states: np.ndarray
    knot_velocity: np.ndarray
    dt: float
    dt_mpc: float
    reference: JointReference | None = None
    reference_states: np.ndarray | None = None
    reference_velocity: np.ndarray | None = None
    euler: bool = False  # the plan's speeds in the Euler sense: x_d along `midpoint_segments`, else Hermite cubics

    def desired(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, qdd_d) at control step k along the plan's segments (or those of its deviation
        from the reference): Hermite cubics that meet the plan's positions and knot speeds, or
        (`euler`) `midpoint_segments`. Either way x_d is continuous across stages and replans, and
        an on-time replan's start is the plan's own next state. Past the plan's end it holds the
        last state (deviation)."""
        n = self.states.shape[1] // 2
        s = (k - self.start_step) * self.dt
        segments = midpoint_segments if self.euler else hermite
        if self.reference is None:
            return segments(self.states[:, :n], self.knot_velocity, self.dt_mpc, s)
        dq, dqd, dqdd = segments(self.states[:, :n] - self.reference_states[:, :n],
                                self.knot_velocity - self.reference_velocity, self.dt_mpc, s)
        q, qd, qdd = reference_at(self.reference, k)
        return q + dq, qd + dqd, qdd + dqdd

    def shifted(self) -> np.ndarray:
        """[N+1, 2n] the plan's states a stage on (the last one repeated): where the next solve's
        model may be expanded."""
        return np.vstack([self.states[1:], self.states[-1:]])
