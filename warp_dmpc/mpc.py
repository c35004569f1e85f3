"""The robust tracking MPC (METHOD section 6). So far: the rollout cost and its launcher; the
solver, the constants' estimation and the cascade build on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .config import ConfigError, check_non_negative, check_positive
from .dynamics import _as_float64
from .kernels import costs as kern
from .robots.model import RobotModel


@dataclass(frozen=True)
class CostConfig:
    """Weights of the rollout cost and the robustness constants (see kernels/costs.py)."""

    q_weight: float = 1e4  # on joint position errors, 1/rad^2
    qd_weight: float = 1.0  # on joint velocity errors, s^2/rad^2
    r_weight: float = 1e-4  # on the control's distance to the setpoint's, 1/(N m)^2
    offset_weight: float = 1e5  # T: on the setpoint's distance to the reference's end
    terminal_weight: float = 1.0  # P of the terminal set
    rho: float = 0.9  # contraction rate of the inner closed loop per MPC step
    w_bar: float = 0.0  # bound on the one-step prediction error (0: no tightening)
    alpha: float = 1.0  # terminal set size
    c_q: float = 1.0  # tightening constants c_j of the position, speed and torque limits
    c_qd: float = 1.0
    c_tau: float = 1.0
    mu: float = 1e4  # penalty weight of the constraints

    def validate(self, where: str = "cost") -> None:
        check_non_negative(where, q_weight=self.q_weight, qd_weight=self.qd_weight, r_weight=self.r_weight,
                           offset_weight=self.offset_weight, terminal_weight=self.terminal_weight,
                           w_bar=self.w_bar, c_q=self.c_q, c_qd=self.c_qd, c_tau=self.c_tau)
        check_positive(where, alpha=self.alpha, mu=self.mu)
        if not 0.0 < self.rho < 1.0:
            raise ConfigError(f"{where}.rho: must be in (0, 1), got {self.rho}")


def tightening(config: CostConfig, i: np.ndarray) -> np.ndarray:
    """(1 - rho^i) / (1 - rho) w_bar for stages i (numpy twin of the kernel's)."""
    return (1.0 - config.rho ** np.asarray(i, dtype=np.float64)) / (1.0 - config.rho) * config.w_bar


def cost_params(robot: RobotModel, config: CostConfig, device: str = "cpu") -> kern.CostParams:
    config.validate()
    n = robot.n

    def arr(values):
        return wp.array(np.asarray(values, dtype=np.float64), dtype=wp.float64, device=device)

    big = 1e9  # stands for "no limit" (inf would make the penalty's arithmetic NaN)

    def finite(a, fill=big):
        return np.where(np.isfinite(a), a, fill)

    p = kern.CostParams()
    p.q_weight = arr(np.concatenate([np.full(n, config.q_weight), np.full(n, config.qd_weight)]))
    p.r_weight = arr(np.full(n, config.r_weight))
    p.t_weight = arr(np.concatenate([np.full(n, config.offset_weight), np.full(n, config.offset_weight)]))
    p.p_weight = arr(np.full(2 * n, config.terminal_weight))
    p.q_min, p.q_max = arr(finite(robot.joint_range[:, 0], -big)), arr(finite(robot.joint_range[:, 1]))
    p.qd_max, p.tau_max = arr(finite(robot.velocity_limit)), arr(finite(robot.torque_limit))
    p.c_q, p.c_qd, p.c_tau = arr(np.full(n, config.c_q)), arr(np.full(n, config.c_qd)), arr(np.full(n, config.c_tau))
    p.rho, p.w_bar, p.alpha, p.mu = (wp.float64(v) for v in (config.rho, config.w_bar, config.alpha, config.mu))
    return p


class RolloutCost:
    """The MPC objective of K candidate plans over N stages; arrays public for a wp.Tape:
    x [K, N+1, 2n], v [K, N, n], reference [K, N+1, 2n], x_zeta [K, 2n], v_zeta [K, n] ->
    cost [K], violation [K, N] (largest tightened stage-constraint value, > 0: violated),
    terminal_violation [K]."""

    def __init__(self, robot: RobotModel, config: CostConfig, K: int, horizon: int, device: str = "cpu"):
        self.K, self.N, self.n, self.device = K, horizon, robot.n, device
        self.config = config
        self.params = cost_params(robot, config, device)
        n = robot.n

        def zeros(shape):
            return wp.zeros(shape, dtype=wp.float64, device=device, requires_grad=True)

        self.x, self.v = zeros((K, horizon + 1, 2 * n)), zeros((K, horizon, n))
        self.reference = zeros((K, horizon + 1, 2 * n))
        self.x_zeta, self.v_zeta = zeros((K, 2 * n)), zeros((K, n))
        self.cost, self.violation = zeros(K), zeros((K, horizon))
        self.energy, self.terminal_violation = zeros(K), zeros(K)

    def set_inputs(self, x, v, reference, x_zeta, v_zeta) -> None:
        K, N, n = self.K, self.N, self.n
        self.x.assign(_as_float64("x", x, (K, N + 1, 2 * n)))
        self.v.assign(_as_float64("v", v, (K, N, n)))
        self.reference.assign(_as_float64("reference", reference, (K, N + 1, 2 * n)))
        self.x_zeta.assign(_as_float64("x_zeta", x_zeta, (K, 2 * n)))
        self.v_zeta.assign(_as_float64("v_zeta", v_zeta, (K, n)))

    def launch(self) -> None:
        """Evaluate on the arrays as they are (record it on a wp.Tape for the adjoints)."""
        for arr in (self.cost, self.energy):
            arr.zero_()
        self.violation.fill_(-np.inf)
        p, d = self.params, self.device
        wp.launch(kern.stage_cost_kernel, (self.K, self.N), [p, self.x, self.v, self.reference, self.v_zeta],
                  [self.cost, self.violation], device=d)
        wp.launch(kern.terminal_energy_kernel, (self.K, 2 * self.n), [p, self.x, self.reference, self.x_zeta, self.N],
                  [self.cost, self.energy], device=d)
        wp.launch(kern.terminal_set_kernel, self.K, [p, self.energy, self.N], [self.cost, self.terminal_violation],
                  device=d)

    def evaluate(self, x, v, reference, x_zeta, v_zeta) -> np.ndarray:
        """cost [K] of the plans."""
        self.set_inputs(x, v, reference, x_zeta, v_zeta)
        self.launch()
        return self.cost.numpy().copy()


@dataclass(frozen=True)
class SolverConfig:
    """The gradient MPC's horizon, step and budget."""

    horizon: int = 30  # N stages
    dt_mpc: float = 0.01  # s per stage, a multiple of the plant step (controls are held over it)
    iterations: int = 20  # fixed budget per solve
    rate_torque: float = 2.0  # Adam step on the controls, N m
    rate_setpoint: float = 0.02  # Adam step on the setpoint's joint angles, rad

    def validate(self, robot: RobotModel, where: str = "solver") -> None:
        if self.horizon < 1 or self.iterations < 1:
            raise ConfigError(f"{where}: horizon and iterations must be >= 1, got {self.horizon}, {self.iterations}")
        check_positive(where, dt_mpc=self.dt_mpc, rate_torque=self.rate_torque, rate_setpoint=self.rate_setpoint)
        hold = self.dt_mpc / robot.timestep
        if abs(hold - round(hold)) > 1e-9 or round(hold) < 1:
            raise ConfigError(f"{where}.dt_mpc: {self.dt_mpc} s is not a multiple of the plant step {robot.timestep} s")


@dataclass
class SolveResult:
    control: np.ndarray  # [n] the first planned control: u_L
    state: np.ndarray  # [2n] the first planned state after it: x_d
    plan: np.ndarray  # [N+1, 2n] planned states at the stages
    controls: np.ndarray  # [N, n]
    setpoint: np.ndarray  # [2n] x_zeta
    cost: float
    violation: float  # largest tightened-constraint value over the plan (> 0: violated)
    terminal_violation: float
    seconds: float


class GradientMPC:
    """Robust tracking MPC solved by gradient steps through the Warp rollout and cost adjoints.

    Decision variables: the controls of the N stages and the setpoint's joint angles q_zeta (its
    velocity is zero and its control the gravity torque at q_zeta: the steady-state condition
    holds by construction). Adam steps with the torques projected onto their bounds; warm start
    from the previous plan shifted by one stage."""

    def __init__(self, dyn, cost: CostConfig = CostConfig(), solver: SolverConfig = SolverConfig()):
        import time

        self._time = time
        robot = dyn.robot
        solver.validate(robot)
        self.dyn, self.robot, self.n = dyn, robot, robot.n
        self.solver, self.cost_config = solver, cost
        self.N = solver.horizon
        self.hold = int(round(solver.dt_mpc / robot.timestep))
        self.rollout = dyn.rollout_problem(1, self.N * self.hold)
        self.cost = RolloutCost(robot, cost, 1, self.N)
        self.limit = np.where(np.isfinite(robot.torque_limit), robot.torque_limit, 1e9)
        self._eps = 1e-6
        self.reset(robot.home_q)

    def reset(self, q) -> None:
        """Start over from holding q: the gravity torque at every stage, the setpoint at q."""
        from .adaptive import UpdateLaw, UpdateLawConfig

        n = self.n
        g = self.dyn.bias_forces(np.asarray(q)[None], np.zeros((1, n)))[0]
        self.v = np.tile(g, (self.N, 1))
        self.q_zeta = np.array(q, dtype=np.float64)
        # Adam, in place on the decision variables; the projection onto the torque bounds is ours.
        unbounded = dict(law="adam", bound=1e300)
        self._laws = (UpdateLaw([self.v], UpdateLawConfig(rate=self.solver.rate_torque, **unbounded)),
                      UpdateLaw([self.q_zeta], UpdateLawConfig(rate=self.solver.rate_setpoint, **unbounded)))

    def _gravity_and_jacobian(self, q):
        """g(q) [n] and dg/dq [n, n] by central differences in one batched launch."""
        n, eps = self.n, self._eps
        points = np.vstack([q, q + eps * np.eye(n), q - eps * np.eye(n)])
        g = self.dyn.bias_forces(points, np.zeros_like(points))
        return g[0], ((g[1 : n + 1] - g[n + 1 :]) / (2 * eps)).T

    def objective(self, x0, reference, v, q_zeta, gradients: bool = True):
        """(cost, d/dv [N, n], d/dq_zeta [n]) of a plan; reference [N+1, 2n]."""
        n, N, hold = self.n, self.N, self.hold
        x = self.rollout.forward(np.asarray(x0)[None], np.repeat(v, hold, axis=0)[None])
        g, dg = self._gravity_and_jacobian(q_zeta)
        x_zeta = np.concatenate([q_zeta, np.zeros(n)])
        c = self.cost
        c.set_inputs(x[:, ::hold], v[None], np.asarray(reference)[None], x_zeta[None], g[None])
        if not gradients:
            c.launch()
            return float(c.cost.numpy()[0]), None, None
        tape = wp.Tape()
        with tape:
            c.launch()
        tape.backward(grads={c.cost: wp.array(np.ones(1), dtype=wp.float64, device=c.device)})
        seed = np.zeros_like(x)
        seed[:, ::hold] = c.x.grad.numpy()
        _, g_tau, _ = self.rollout.backward(seed)
        grad_v = c.v.grad.numpy()[0] + g_tau[0].reshape(N, hold, n).sum(axis=1)
        grad_q = c.x_zeta.grad.numpy()[0, :n] + dg.T @ c.v_zeta.grad.numpy()[0]
        value = float(c.cost.numpy()[0])
        tape.zero()
        return value, grad_v, grad_q

    def solve(self, x0, reference) -> SolveResult:
        """Plan from the measured state x0 [2n] along reference [N+1, 2n]."""
        start = self._time.perf_counter()
        torque_law, setpoint_law = self._laws
        for _ in range(self.solver.iterations):
            _, gv, gq = self.objective(x0, reference, self.v, self.q_zeta)
            torque_law.step([gv])
            setpoint_law.step([gq])
            np.clip(self.v, -self.limit, self.limit, out=self.v)  # projection onto the torque bounds
        cost, _, _ = self.objective(x0, reference, self.v, self.q_zeta, gradients=False)
        plan = self.rollout.x.numpy()[0, :: self.hold].copy()
        result = SolveResult(
            control=self.v[0].copy(), state=plan[1].copy(), plan=plan, controls=self.v.copy(),
            setpoint=np.concatenate([self.q_zeta, np.zeros(self.n)]), cost=cost,
            violation=float(self.cost.violation.numpy().max()),
            terminal_violation=float(self.cost.terminal_violation.numpy()[0]),
            seconds=self._time.perf_counter() - start,
        )
        self.v[:-1] = self.v[1:].copy()  # warm start: the plan shifted by a stage (in place: Adam holds it)
        return result
