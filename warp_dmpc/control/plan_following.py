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
    return MidpointPath(knots, knot_velocity, h).at(s)


class MidpointPath:
    """`midpoint_segments` through fixed knots, its step means and leads computed once: each
    `at(s)` costs a few vector operations (the inner loop evaluates its x_d every control step)."""

    def __init__(self, knots: np.ndarray, knot_velocity: np.ndarray, h: float):
        self.knots, self.knot_velocity, self.h = knots, knot_velocity, h
        self.means = (knots[1:] - knots[:-1]) / h  # [N, n]
        # the path's lead over knot i: what the two ramps of each step before it cover beyond h m_j
        per_step = 0.25 * h * (knot_velocity[:-1] + knot_velocity[1:]) - 0.5 * h * self.means
        self.leads = np.concatenate([np.zeros((1, knots.shape[1])), np.cumsum(per_step, axis=0)])

    def at(self, s: float):
        h = self.h
        steps = len(self.knots) - 1
        s = min(max(s, 0.0), steps * h)
        i = min(int(np.floor(s / h + 1e-9)), steps - 1)
        u = s - i * h
        v0, m, v1 = self.knot_velocity[i], self.means[i], self.knot_velocity[i + 1]
        base = self.knots[i] + self.leads[i]
        half = 0.5 * h
        if u <= half:
            return base + v0 * u + (m - v0) * u * u / h, v0 + (m - v0) * (u / half), (m - v0) / half
        w = u - half
        return (base + 0.25 * h * (v0 + m) + m * w + (v1 - m) * w * w / h, m + (v1 - m) * (w / half),
                (v1 - m) / half)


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

    def __post_init__(self):
        n = self.states.shape[1] // 2
        knots, speeds = self.states[:, :n], self.knot_velocity
        if self.reference is not None:  # the plan's deviation from the reference
            knots, speeds = knots - self.reference_states[:, :n], speeds - self.reference_velocity
        object.__setattr__(self, "_segments", (knots, speeds))
        object.__setattr__(self, "_path", MidpointPath(knots, speeds, self.dt_mpc) if self.euler else None)

    def desired(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, qdd_d) at control step k along the plan's segments (or those of its deviation
        from the reference): Hermite cubics that meet the plan's positions and knot speeds, or
        (`euler`) `midpoint_segments`. Either way x_d is continuous across stages and replans, and
        an on-time replan's start is the plan's own next state. Past the plan's end it holds the
        last state (deviation)."""
        s = (k - self.start_step) * self.dt
        d = self._path.at(s) if self.euler else hermite(*self._segments, self.dt_mpc, s)
        if self.reference is None:
            return d
        q, qd, qdd = reference_at(self.reference, k)
        return q + d[0], qd + d[1], qdd + d[2]

    @property
    def end_step(self) -> int:
        """The last control step the plan reaches (its last stage)."""
        return self.start_step + int(round((len(self.states) - 1) * self.dt_mpc / self.dt))


@dataclass(frozen=True)
class Braking:
    """x_d of a controlled stop begun at control step `start_step` from (q0, qd0): each joint
    decelerates uniformly to rest (at `deceleration` [n] rad/s^2, each joint's own), then holds
    there. The real-time runtime's fallback once no plan is left to follow (control/realtime.py)."""

    start_step: int
    q0: np.ndarray
    qd0: np.ndarray
    deceleration: np.ndarray
    dt: float

    @classmethod
    def within(cls, start_step: int, q0, qd0, deceleration: float, joint_range: np.ndarray, dt: float) -> "Braking":
        """A stop at `deceleration`, or harder on a joint whose range ends sooner than its stopping
        distance, so that every joint comes to rest inside its range."""
        q0, qd0 = np.asarray(q0, dtype=np.float64), np.asarray(qd0, dtype=np.float64)
        room = np.where(qd0 > 0, joint_range[:, 1] - q0, q0 - joint_range[:, 0])
        room = np.maximum(room, 1e-3)  # already at (or past) the edge: stop within a milliradian
        decel = np.maximum(deceleration, qd0**2 / (2 * room))
        return cls(start_step, q0.copy(), qd0.copy(), decel, dt)

    @property
    def rest(self) -> np.ndarray:
        """[n] where each joint comes to rest."""
        return self.q0 + np.sign(self.qd0) * self.qd0**2 / (2 * self.deceleration)

    def desired(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, qdd_d) at control step k (before the start: the start)."""
        t = max(k - self.start_step, 0) * self.dt
        stop_time = np.abs(self.qd0) / self.deceleration
        tc = np.minimum(t, stop_time)
        a = -np.sign(self.qd0) * self.deceleration
        braking = t < stop_time
        return self.q0 + self.qd0 * tc + 0.5 * a * tc**2, np.where(braking, self.qd0 + a * tc, 0.0), np.where(braking, a, 0.0)
