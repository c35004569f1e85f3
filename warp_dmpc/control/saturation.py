"""What the inner loop applies when its torque would pass the actuators' limits.

Clipping each joint on its own changes the arm's acceleration in every joint: through the
inertia's coupling, the torque one joint lacks moves the others, and the directions the clip
produces are arbitrary. `least_constraint_torque` applies instead the torque within the limits
whose acceleration is nearest the commanded one in the kinetic-energy metric (Gauss's principle
of least constraint: the nearest motion in the inertia's own metric, which no choice of joint
weights or units changes):

    tau* = argmin (tau - tau_c)^T M^-1 (tau - tau_c)  s.t. |tau_j| <= tau_max_j
         = argmin (a - a_c)^T M (a - a_c),  a = M^-1 (tau - b)  (b: the bias forces),

a box-constrained QP of n variables, solved exactly by DAQP (the SQP planner's QP solver).
Measured (README, saturation by least constraint; docs/results/constraints, evaluate_panda_f): the
deep MPC on the Panda's scenario i kept the work cell's range in every step of the nominal episode
(280 steps past it with the clip); the inversion alone tracked the UR5e's h 19.5 mm RMS (28.3 with
the clip) and came back on the Panda's f, 41 mm (277, past the arm's range, with the clip).
"""

from __future__ import annotations

import daqp
import numpy as np

from warp_dmpc.planning.sqp import DAQP_INF

SATURATION_MODES = ("least-constraint", "clip")


def least_constraint_torque(tau: np.ndarray, mass: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """The torque within |tau_j| <= limit_j nearest `tau` [n] in the metric M^-1 (`mass` [n, n],
    symmetric positive definite): the acceleration nearest the commanded one in the M metric.
    `tau` itself where it keeps the limits; the per-joint clip should the QP fail."""
    tau = np.asarray(tau, dtype=np.float64)
    clipped = np.clip(tau, -limit, limit)
    if np.array_equal(clipped, tau):
        return tau.copy()
    h = np.linalg.inv(mass)
    h = 0.5 * (h + h.T)
    bound = np.where(np.isfinite(limit), limit, DAQP_INF)
    x, _, flag, _ = daqp.solve(h, -h @ tau, np.zeros((0, len(tau))), bound.copy(), -bound)
    x = np.asarray(x, dtype=np.float64)
    if flag < 1 or not np.all(np.isfinite(x)):
        return clipped
    return np.clip(x, -limit, limit)  # (DAQP's round-off at an active bound)
