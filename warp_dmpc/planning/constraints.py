"""The MPC's stage constraints as rows g(x) <= 0 with their Jacobians, for the Gauss-Newton solvers
(METHOD section 6): the joint position and speed limits and the task-space half-spaces of
`CostConfig.constraints`, each tightened by c (1 - rho^i) / (1 - rho) w_bar at stage i, and the
torque limits as the stages' control bounds. The joint rows are the cost kernels' own
(cost_kernels.stage_cost_kernel writes the same values; tests/planning/test_constraints.py checks
it), split into two smooth rows for the speed; the task-space rows take the link poses from the
Warp forward kinematics (one launch for every stage) and assemble the point Jacobians from them.
"""

from __future__ import annotations

import numpy as np

from warp_dmpc.core.config import ConfigError
from warp_dmpc.planning.cost import CostConfig, tightening


class StageConstraints:
    """Rows g_c(x_i) <= 0 at stages 0 .. N of a plan, and the stages' torque bounds.

    Rows, for the joints whose limit is finite: q_j <= q_max - c_q m, q_j >= q_min + c_q m,
    qd_j <= qd_max - c_qd m, -qd_j <= qd_max - c_qd m; then one per task-space half-space,
    offset - normal . p(q) + c m <= 0. `names` says which is which (for reports and errors)."""

    def __init__(self, dyn, cost: CostConfig, horizon: int):
        robot = dyn.robot
        n = robot.n
        self.dyn, self.robot, self.n, self.N = dyn, robot, n, horizon
        self.margin = tightening(cost, np.arange(horizon + 1))  # [N+1] the tube's radius per stage
        c_q, c_qd, c_tau = (cost.per_joint(name, n) for name in ("c_q", "c_qd", "c_tau"))
        lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
        speed = robot.velocity_limit
        rows = []  # (state index, sign, limit, c, name): sign x[index] - limit + c m <= 0
        for j in range(n):
            name = robot.joint_names[j]
            if np.isfinite(hi[j]):
                rows.append((j, 1.0, hi[j], c_q[j], f"{name} upper position limit"))
            if np.isfinite(lo[j]):
                rows.append((j, -1.0, -lo[j], c_q[j], f"{name} lower position limit"))
            if np.isfinite(speed[j]):
                rows.append((n + j, 1.0, speed[j], c_qd[j], f"{name} speed limit"))
                rows.append((n + j, -1.0, speed[j], c_qd[j], f"{name} speed limit (negative)"))
        self._index = np.array([r[0] for r in rows], dtype=np.int64)
        self._sign = np.array([r[1] for r in rows])
        self._limit = np.array([r[2] for r in rows])
        self._c = np.array([r[3] for r in rows])
        self.names = [r[4] for r in rows]
        # the task-space half-spaces: the links and points in their frames, unit normals, offsets, c
        self._links, self._points = [], []
        for i, constraint in enumerate(cost.constraints):
            constraint.validate(f"cost.constraints[{i}]")
            link, point = robot.point_on(constraint.link, constraint.point)
            self._links.append(link)
            self._points.append(point)
            self.names.append(f"half-space {i} on {constraint.link}")
        self._normals = np.array([c.unit_normal for c in cost.constraints]).reshape(-1, 3)
        self._offsets = np.array([float(c.offset) for c in cost.constraints])
        self._task_c = np.array([self._default_tightening(link, point, c_q) if c.tightening is None else c.tightening
                                 for link, point, c in zip(self._links, self._points, cost.constraints)])
        self.m = len(self.names)
        big = 1e9  # stands for "no limit"
        tau = np.where(np.isfinite(robot.torque_limit), robot.torque_limit * cost.torque_share, big)
        self.torque_bound = tau[None] - c_tau[None] * self.margin[:horizon, None]  # [N, n]
        if np.any(self.torque_bound <= 0):
            raise ConfigError("infeasible limits: the tightening c_tau w_bar (1 - rho^i)/(1 - rho) uses up a torque limit")

    def _default_tightening(self, link: int, point: np.ndarray, c_q: np.ndarray) -> float:
        """sum over the joints before the point of c_q times the point's distance from their axis,
        at the home pose: its displacement when each joint moves by c_q per unit of the tube."""
        _, jac = self.dyn.link_points(self.robot.home_q[None], [link], [point], jacobians=True)
        return float(np.sum(c_q * np.linalg.norm(jac[0, 0], axis=0)))

    def evaluate(self, states: np.ndarray, jacobian: bool = True):
        """g [..., N+1, m] (and dg/dx [..., N+1, m, 2n]) of plans states [..., N+1, 2n]."""
        shape = states.shape[:-1]
        x = states.reshape(-1, states.shape[-1])
        stage = np.broadcast_to(np.arange(self.N + 1), shape).reshape(-1)
        margin = self.margin[stage]
        g_joint = self._sign * x[:, self._index] - self._limit + self._c * margin[:, None]
        G = None
        if jacobian:
            G = np.zeros((len(x), self.m, 2 * self.n))
            G[:, np.arange(len(self._index)), self._index] = self._sign
        if self._links:  # one forward-kinematics launch for every stage (and the Jacobians when asked)
            points = self.dyn.link_points(x[:, : self.n], self._links, self._points, jacobians=jacobian)
            positions, jac = points if jacobian else (points, None)
            g_task = self._offsets - np.einsum("ptk,tk->pt", positions, self._normals) + self._task_c * margin[:, None]
            g = np.concatenate([g_joint, g_task], axis=1)
            if jacobian:
                G[:, len(self._index):, : self.n] = -np.einsum("ptkj,tk->ptj", jac, self._normals)
        else:
            g = g_joint
        g = g.reshape(*shape, self.m)
        return (g, G.reshape(*shape, self.m, 2 * self.n)) if jacobian else g

    def check_start(self, x0: np.ndarray, tolerance: float = 1e-9) -> None:
        """Refuse a start state that already violates an untightened constraint: no plan from it
        can be feasible."""
        g = self.evaluate(np.tile(x0, (self.N + 1, 1)), jacobian=False)[0]
        if self.m and g.max() > tolerance:
            c = int(np.argmax(g))
            raise ConfigError(f"the start state violates the {self.names[c]} by {g[c]:.3g}: no feasible plan starts there")
