"""A sampling MPC (MPPI) on the gradient MPC's rollout and cost kernels: the baseline a user
would pick instead of the gradient solver (issue 5, item 6).

Per iteration: K torque plans = the mean plan + Gaussian noise (sample 0 noise-free), projected
onto the torque limits, rolled out by `rollout.forward`, scored by `RolloutCost`; the mean
becomes their importance-weighted average. Weights (the temperature is relative, so one value
serves every robot and cost scale):

    w_k ~ exp(-(S_k - S_min) / (lambda (median(S) - S_min)))

The median, not the mean or std: a sample that hits a constraint penalty (mu ~ 1e7) would
inflate those and flatten the weights. MPPI has no setpoint variable: x_zeta = (q_ref_N, 0)
(kept inside the setpoint set) and v_zeta = the model's steady torque there. The control cost is
RolloutCost's R term only (no lambda u' Sigma^-1 eps term).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.core.errors import NonFiniteError
from warp_dmpc.planning.base import SolveResult, check_stage_steps
from warp_dmpc.planning.cost import CostConfig, RolloutCost, setpoint_bounds
from warp_dmpc.planning.prediction import ModelRollout, joint_inertia, reference_feedforward, steady_torque
from warp_dmpc.robots.model import RobotModel


@dataclass(frozen=True)
class MPPIConfig:
    samples: int = 64  # K rollouts per iteration, sample 0 the noise-free mean
    horizon: int = 30  # N stages
    dt_mpc: float = 0.01  # s per stage, a multiple of the plant step (one model step per stage)
    noise: float = 4.0  # std of the torque noise in rad/s^2, times each joint's inertia diag M(q)
    temperature: float = 0.1  # lambda, relative to median(S) - min(S) (see the module doc)
    iterations: int = 1  # sample-and-update rounds per replan
    seed: int = 0

    def validate(self, where: str = "mppi") -> None:
        if self.samples < 2:
            raise ConfigError(f"{where}.samples: must be >= 2 (sample 0 is the noise-free mean), got {self.samples}")
        if self.horizon < 1 or self.iterations < 1:
            raise ConfigError(f"{where}: horizon and iterations must be >= 1, got {self.horizon}, {self.iterations}")
        check_positive(where, dt_mpc=self.dt_mpc, temperature=self.temperature)
        check_non_negative(where, noise=self.noise)

    def check_steps(self, robot: RobotModel, where: str = "mppi") -> None:
        """dt_mpc a multiple of the robot's plant step (one model step per stage)."""
        check_stage_steps(where, self.dt_mpc, robot)


class MPPI:
    """Model predictive path integral control over `rollout` (anything with `.K` and
    `forward(x0 [K, 2n], tau [K, N, n]) -> x [K, N+1, 2n]`; default the nominal model stepped
    once per stage). `solve` returns the gradient MPC's SolveResult for the updated mean plan,
    rolled out once more on `plan_rollout` (K = 1): the control applied must be the updated
    mean, not the pre-update sample 0, or the replan would act one replan late."""

    def __init__(self, dyn, cost: CostConfig = CostConfig(), config: MPPIConfig = MPPIConfig(),
                 rollout=None, plan_rollout=None, net=None):
        robot = dyn.robot
        config.validate()
        config.check_steps(robot)
        self.dyn, self.robot, self.n, self.config = dyn, robot, robot.n, config
        K, N, n = config.samples, config.horizon, robot.n
        self.K, self.N = K, N
        self.horizon, self.dt_mpc = N, config.dt_mpc
        self._expansions = []  # rollouts whose f_hat is linearised about a plan (`on_model`)
        self.rollout = rollout if rollout is not None else dyn.rollout_problem(K, N, dt=config.dt_mpc)
        if self.rollout.K != K:
            raise ConfigError(f"mppi.samples: {K} but the rollout has K = {self.rollout.K}")
        if plan_rollout is None:
            # A custom (e.g. learned) rollout without a 1-sample twin: the K one, all rows the mean.
            plan_rollout = dyn.rollout_problem(1, N, dt=config.dt_mpc) if rollout is None else self.rollout
        self.plan_rollout = plan_rollout
        self.cost = RolloutCost(robot, cost, K, N)
        self._setpoint_lo, self._setpoint_hi = setpoint_bounds(robot, cost)
        self.plan_cost = RolloutCost(robot, cost, 1, N)
        self.limit = np.where(np.isfinite(robot.torque_limit), robot.torque_limit * cost.torque_share, 1e9)
        self.net = net  # the learned f_hat the rollouts use (for the feedforward guess), or None
        self.sigma = np.zeros(n)  # per joint, set at every solve from the inertia
        # Preallocated per-replan buffers.
        self._eps = np.zeros((K, N, n))
        self._tau = np.zeros((K, N, n))
        self._x0 = np.zeros((K, 2 * n))
        self._ref = np.zeros((K, N + 1, 2 * n))
        self._zeta = np.zeros((K, 2 * n))
        self._v_zeta = np.zeros((K, n))
        self._plan_tau = np.zeros((plan_rollout.K, N, n))
        self._end_q = None  # reference end whose gravity torque _v_zeta holds
        self.last_timing = {"rollout": 0.0, "cost": 0.0, "update": 0.0}
        self.reset(robot.home_q)

    @classmethod
    def on_model(cls, dyn, cost: CostConfig = CostConfig(), config: MPPIConfig = MPPIConfig(), net=None) -> MPPI:
        """MPPI on the prediction model: the nominal dynamics, plus f_hat (`net`, shared) to first
        order about the plan given to `expand_about` before each solve."""
        config.validate()  # before the rollouts are allocated for it (the constructor checks the rest)
        rollouts = [ModelRollout(dyn, K, config.horizon, config.dt_mpc, net, residual="linear")
                    for K in (config.samples, 1)]
        planner = cls(dyn, cost, config, rollout=rollouts[0], plan_rollout=rollouts[1], net=net)
        planner._expansions = rollouts if net is not None else []
        return planner

    def expand_about(self, states) -> None:
        """Linearise f_hat about states [N+1, 2n] (the shifted previous plan) for the next solve."""
        for rollout in self._expansions:
            rollout.linearise(states)

    def reset(self, q) -> None:
        """Start over from holding q (the gravity torque at every stage) and re-seed the noise;
        the first solve starts from the reference's feedforward."""
        g = self.dyn.bias_forces(np.asarray(q, dtype=np.float64)[None], np.zeros((1, self.n)))[0]
        self.v = np.tile(g, (self.N, 1))
        self.rng = np.random.default_rng(self.config.seed)
        self._fresh = True

    def _setpoint(self, reference) -> None:
        q_end = np.clip(reference[-1, : self.n], self._setpoint_lo, self._setpoint_hi)
        # (with a network the steady torque changes as it learns: recomputed every solve)
        if self.net is not None or self._end_q is None or not np.array_equal(q_end, self._end_q):
            self._end_q = q_end.copy()
            self._zeta[:, : self.n], self._zeta[:, self.n :] = q_end, 0.0
            self._v_zeta[:] = steady_torque(self.dyn, self.net, q_end[None])[0]  # as the gradient MPC's

    def _weights(self, S: np.ndarray) -> np.ndarray:
        finite = np.isfinite(S)  # a diverged sample gets no weight
        if not finite.any():
            raise NonFiniteError("mppi: every sample's rollout or cost is non-finite")
        lo = S[finite].min()
        w = np.zeros_like(S)
        w[finite] = np.exp(-(S[finite] - lo) / (self.config.temperature * (np.median(S[finite]) - lo) + 1e-300))
        return w / w.sum()

    def solve(self, x0, reference) -> SolveResult:
        """Plan from the measured state x0 [2n] along reference [N+1, 2n]."""
        start = time.perf_counter()
        K, N, n = self.K, self.N, self.n
        reference = np.asarray(reference, dtype=np.float64)
        if reference.shape != (N + 1, 2 * n):
            raise ValueError(f"reference: expected shape [{N + 1}, {2 * n}], got {list(reference.shape)}")
        self._x0[:] = x0
        self._ref[:] = reference
        self._setpoint(reference)
        # the gradient MPC's guess: the whole first plan, then each new last stage
        feedforward = reference_feedforward(self.dyn, reference, self.config.dt_mpc, self.net, -self.limit, self.limit)
        if self._fresh:
            self.v[...] = feedforward
            self._fresh = False
        else:
            self.v[-1] = feedforward[-1]
        self.sigma[:] = self.config.noise * joint_inertia(self.dyn, self._x0[0, :n])
        c = self.cost
        c.reference.assign(self._ref)
        c.x_zeta.assign(self._zeta)
        c.v_zeta.assign(self._v_zeta)
        t_roll, t_cost, t_update = 0.0, time.perf_counter() - start, 0.0  # the cost's inputs count as cost
        for _ in range(self.config.iterations):
            t0 = time.perf_counter()
            eps, tau = self._eps, self._tau
            self.rng.standard_normal(out=eps)
            eps *= self.sigma
            eps[0] = 0.0
            np.add(self.v, eps, out=tau)
            np.clip(tau, -self.limit, self.limit, out=tau)  # projection onto the torque bounds
            x = self.rollout.forward(self._x0, tau)
            t1 = time.perf_counter()
            c.x.assign(x)
            c.v.assign(tau)
            c.launch()
            S = c.cost.numpy()
            t2 = time.perf_counter()
            # The mean of the projected samples: a convex combination stays inside the bounds.
            np.dot(self._weights(S), tau.reshape(K, -1), out=self.v.reshape(-1))
            t3 = time.perf_counter()
            t_roll, t_cost, t_update = t_roll + t1 - t0, t_cost + t2 - t1, t_update + t3 - t2
        t0 = time.perf_counter()
        pt = self._plan_tau
        pt[:] = self.v
        x = self.plan_rollout.forward(self._x0[: len(pt)], pt)[:1]
        t1 = time.perf_counter()
        pc = self.plan_cost
        cost = float(pc.evaluate(x, self.v[None], reference[None], self._zeta[:1], self._v_zeta[:1])[0])
        t2 = time.perf_counter()
        plan = x[0].copy()  # the rollout's arrays are overwritten by the next solve
        result = SolveResult(
            control=self.v[0].copy(), state=plan[1].copy(), plan=plan, controls=self.v.copy(),
            setpoint=self._zeta[0].copy(), cost=cost, violation=float(pc.violation.numpy().max()),
            terminal_violation=float(pc.terminal_violation.numpy()[0]), seconds=0.0,
        )
        self.v[:-1] = self.v[1:].copy()  # warm start: shifted a stage, the last one repeated
        end = time.perf_counter()
        self.last_timing = {"rollout": t_roll + t1 - t0, "cost": t_cost + t2 - t1, "update": t_update + end - t2}
        result.seconds = end - start
        result.timing = dict(self.last_timing)
        return result
