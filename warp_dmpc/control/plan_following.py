"""How the inner loop follows a plan between replans (the cascade's x_d), and the stage reference
a plan is asked for. Pure functions of arrays: the cascade calls them, tests check them on
analytic motions (tests/control/test_cascade.py).

The plan's speeds may be read in the semi-implicit Euler model's own sense (`euler`): the model
steps q_{i+1} = q_i + h qd_{i+1}, so qd_{i+1} is the mean speed over step i. The stage reference
then carries position differences, and x_d's knot speeds are the means of the steps on either side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.reference import JointReference


def stage_reference(reference: JointReference, k: int, hold: int, horizon: int, dt_mpc: float,
                    euler: bool) -> np.ndarray:
    """[N+1, 2n] the reference at the stage times from control step k, every `hold` steps (held
    at its end); speeds as position differences over a stage when `euler`."""
    idx = np.minimum(k + hold * np.arange(horizon + 1), len(reference.t) - 1)
    qd = reference.qd[idx]
    if euler:
        back = idx - hold
        ok = back >= 0
        qd = qd.copy()
        qd[ok] = (reference.q[idx[ok]] - reference.q[back[ok]]) / dt_mpc
    return np.concatenate([reference.q[idx], qd], axis=1)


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


@dataclass(frozen=True)
class FollowedPlan:
    """A plan made at control step `start_step`: its states [N+1, 2n] at the stage times and x_d's
    knot speeds [N+1, n]; `dt` the control step, `dt_mpc` the stage."""

    start_step: int
    states: np.ndarray
    knot_velocity: np.ndarray
    dt: float
    dt_mpc: float

    def desired(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, qdd_d) at control step k: the cubic Hermite segment of stage i, which meets
        the plan's positions and knot speeds at both of its ends, so x_d is continuous across
        stages and replans, and an on-time replan's start is the plan's own next state. Past the
        plan's end it holds the last state."""
        plan, h = self.states, self.dt_mpc
        n = plan.shape[1] // 2
        s = (k - self.start_step) * self.dt
        i = min(int(np.floor(s / h + 1e-9)), len(plan) - 2)
        u = min((s - i * h) / h, 1.0)
        q0, v0, q1, v1 = plan[i, :n], self.knot_velocity[i] * h, plan[i + 1, :n], self.knot_velocity[i + 1] * h
        q = (2 * u**3 - 3 * u**2 + 1) * q0 + (u**3 - 2 * u**2 + u) * v0 + (3 * u**2 - 2 * u**3) * q1 + (u**3 - u**2) * v1
        qd = ((6 * u**2 - 6 * u) * q0 + (3 * u**2 - 4 * u + 1) * v0 + (6 * u - 6 * u**2) * q1 + (3 * u**2 - 2 * u) * v1) / h
        qdd = ((12 * u - 6) * q0 + (6 * u - 4) * v0 + (6 - 12 * u) * q1 + (6 * u - 2) * v1) / (h * h)
        return q, qd, qdd

    def shifted(self) -> np.ndarray:
        """[N+1, 2n] the plan's states a stage on (the last one repeated): where the next solve's
        model may be expanded."""
        return np.vstack([self.states[1:], self.states[-1:]])
