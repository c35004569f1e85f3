"""The robust tracking MPC (METHOD section 6). So far: the rollout cost and its launcher; the
solver, the constants' estimation and the cascade build on it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive, multiple_of
from warp_dmpc.dynamics.arm import _as_float64
from warp_dmpc.planning import cost_kernels as kern
from warp_dmpc.robots.model import RobotModel


@dataclass(frozen=True)
class CostConfig:
    """Weights of the rollout cost and the robustness constants (see kernels/costs.py)."""

    q_weight: float = 1e6  # on joint position errors, 1/rad^2
    qd_weight: float = 1.0  # on joint velocity errors, s^2/rad^2
    r_weight: float = 1e-4  # on the control's distance to the setpoint's, 1/(N m)^2
    offset_weight: float = 1e5  # T: on the setpoint's distance to the reference's end
    # The terminal metric P and the c_j default to those of the inner loop's metric for
    # lam = 20 (constants.metric_weights: V = sum (lam e)^2 + (e_dot + lam e)^2); estimated
    # constants (`with_constants`) replace them and rho, w_bar, alpha.
    terminal_weight: float = 800.0  # P of the terminal set on the joint positions (p_q = 2 lam^2)
    terminal_weight_qd: float = 1.0  # on the joint velocities (p_qd)
    terminal_weight_cross: float = 20.0  # P's cross term per joint (p_x = lam): 2 p_x e_j e_dot_j
    rho: float = 0.9  # contraction rate of the inner closed loop per MPC step
    w_bar: float = 0.0  # bound on the one-step prediction error (0: no tightening)
    alpha: float = 10.0  # terminal set size (P-norm, rad/s): room for a moving reference's speed at
    # stage N around the steady setpoint; the setpoint keeps c_q alpha from the position limits.
    # Measured with the cascade: alpha = 2 held the Panda's plans back (scenario d, 6 s: 63.6 mm
    # final-window RMS, against 1.47 mm at 10); on the UR5e the two are alike
    # tightening constants c_j of the position, speed and torque limits: one value or one per joint
    c_q: float | tuple[float, ...] = 0.05  # 1/lam: the metric's position Lipschitz constant
    c_qd: float | tuple[float, ...] = 1.4142135623730951  # sqrt(2)
    c_tau: float | tuple[float, ...] = 0.0  # none by default: the actuators saturate
    mu: float = 1e7  # penalty weight of the stage constraints (above the position weight, or they lose)
    terminal_mu: float = 1e4  # of the terminal set: soft, since a moving reference's stage N is
    # never at rest; stiff, it fights the tracking terms and stalls the gradient steps

    def validate(self, where: str = "cost") -> None:
        for f in ("q_weight", "qd_weight", "r_weight", "offset_weight", "terminal_weight", "terminal_weight_qd",
                  "terminal_weight_cross", "rho", "w_bar", "alpha", "mu", "terminal_mu"):
            if not np.isfinite(getattr(self, f)):
                raise ConfigError(f"{where}.{f}: must be finite, got {getattr(self, f)}")
        check_non_negative(where, q_weight=self.q_weight, qd_weight=self.qd_weight, r_weight=self.r_weight,
                           offset_weight=self.offset_weight, terminal_weight=self.terminal_weight,
                           terminal_weight_qd=self.terminal_weight_qd, w_bar=self.w_bar)
        for name in ("c_q", "c_qd", "c_tau"):
            values = np.atleast_1d(np.asarray(getattr(self, name), dtype=np.float64))
            if not np.all(np.isfinite(values) & (values >= 0)):
                raise ConfigError(f"{where}.{name}: must be finite and >= 0, got {getattr(self, name)}")
        check_positive(where, alpha=self.alpha, mu=self.mu, terminal_mu=self.terminal_mu)
        if self.terminal_weight_cross ** 2 > self.terminal_weight * self.terminal_weight_qd:
            raise ConfigError(f"{where}: the terminal metric P is not positive semidefinite (p_x^2 > p_q p_qd)")
        if not 0.0 < self.rho < 1.0:
            raise ConfigError(f"{where}.rho: must be in (0, 1), got {self.rho}")

    def per_joint(self, name: str, n: int) -> np.ndarray:
        """c_q, c_qd or c_tau as [n] (a single value serves every joint)."""
        values = np.asarray(getattr(self, name), dtype=np.float64)
        if values.ndim == 0:
            return np.full(n, float(values))
        if values.shape != (n,):
            raise ConfigError(f"cost.{name}: {len(values)} values for a {n}-joint arm")
        return values

    def with_constants(self, constants) -> "CostConfig":
        """These weights with the estimated robustness constants (a `constants.RobustConstants`):
        rho, w_bar, alpha, the c_j and the terminal metric P."""
        from dataclasses import replace

        return replace(self, rho=constants.rho, w_bar=constants.w_bar, alpha=constants.alpha,
                       c_q=tuple(constants.c_q), c_qd=tuple(constants.c_qd), c_tau=tuple(constants.c_tau),
                       terminal_weight=constants.p_q, terminal_weight_qd=constants.p_qd,
                       terminal_weight_cross=constants.p_x)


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
    p.p_weight = arr(np.concatenate([np.full(n, config.terminal_weight), np.full(n, config.terminal_weight_qd)]))
    p.p_cross = arr(np.full(n, config.terminal_weight_cross))
    p.q_min, p.q_max = arr(finite(robot.joint_range[:, 0], -big)), arr(finite(robot.joint_range[:, 1]))
    p.qd_max, p.tau_max = arr(finite(robot.velocity_limit)), arr(finite(robot.torque_limit))
    p.c_q, p.c_qd, p.c_tau = (arr(config.per_joint(name, n)) for name in ("c_q", "c_qd", "c_tau"))
    p.rho, p.w_bar, p.alpha, p.mu, p.terminal_mu = (
        wp.float64(v) for v in (config.rho, config.w_bar, config.alpha, config.mu, config.terminal_mu))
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
        self.constraint = zeros((K, horizon, 4 * n))
        self.multiplier = wp.zeros((K, horizon, 4 * n), dtype=wp.float64, device=device)
        self.terminal_multiplier = wp.zeros(K, dtype=wp.float64, device=device)

    def views(self) -> tuple[np.ndarray, ...]:
        """numpy views of the inputs x, v, reference, x_zeta, v_zeta (CPU only): writing them is
        the whole transfer, with no checks (the solvers' fast path; `set_inputs` checks)."""
        if self.device != "cpu":
            raise ConfigError("RolloutCost.views: only on the CPU device")
        return tuple(a.numpy() for a in (self.x, self.v, self.reference, self.x_zeta, self.v_zeta))

    def set_inputs(self, x, v, reference, x_zeta, v_zeta) -> None:
        K, N, n = self.K, self.N, self.n
        self.x.assign(_as_float64("x", x, (K, N + 1, 2 * n)))
        self.v.assign(_as_float64("v", v, (K, N, n)))
        self.reference.assign(_as_float64("reference", reference, (K, N + 1, 2 * n)))
        self.x_zeta.assign(_as_float64("x_zeta", x_zeta, (K, 2 * n)))
        self.v_zeta.assign(_as_float64("v_zeta", v_zeta, (K, n)))

    def _launch_args(self):
        """(kernel, dim, inputs, outputs) of the three kernels, in order."""
        p = self.params
        return (
            (kern.stage_cost_kernel, (self.K, self.N), [p, self.x, self.v, self.reference, self.v_zeta, self.multiplier],
             [self.cost, self.violation, self.constraint]),
            (kern.terminal_energy_kernel, (self.K, 2 * self.n), [p, self.x, self.reference, self.x_zeta, self.N],
             [self.cost, self.energy]),
            (kern.terminal_set_kernel, self.K, [p, self.energy, self.N, self.terminal_multiplier],
             [self.cost, self.terminal_violation]),
        )

    def _reset_outputs(self) -> None:
        if self.device == "cpu":
            if not hasattr(self, "_output_views"):
                self._output_views = (self.cost.numpy(), self.energy.numpy(), self.violation.numpy())
            cost, energy, violation = self._output_views
            cost[...], energy[...], violation[...] = 0.0, 0.0, -np.inf
            return
        for arr in (self.cost, self.energy):
            arr.zero_()
        self.violation.fill_(-np.inf)

    def launch(self) -> None:
        """Evaluate on the arrays as they are (plain launches: record them on a wp.Tape for the
        adjoints, or use `launch_recorded` and `backward`)."""
        self._reset_outputs()
        for kernel, dim, inputs, outputs in self._launch_args():
            wp.launch(kernel, dim, inputs, outputs, device=self.device)

    def _record(self) -> None:
        tape = wp.Tape()  # only for its mapping of arguments to their adjoints
        adj = lambda args: [tape.get_adjoint(a) for a in args]  # noqa: E731
        self._forward = [wp.launch(k, dim, i, o, device=self.device, record_cmd=True)
                         for k, dim, i, o in self._launch_args()]
        self._adjoint = [wp.launch(k, dim, i, o, adj(i), adj(o), device=self.device, adjoint=True, record_cmd=True)
                         for k, dim, i, o in reversed(self._launch_args())]
        self._grads = [a.grad for a in (self.x, self.v, self.reference, self.x_zeta, self.v_zeta, self.energy,
                                        self.cost, self.violation, self.constraint, self.terminal_violation)]
        self._grad_views = [g.numpy() for g in self._grads] if self.device == "cpu" else []

    def launch_recorded(self) -> None:
        """`launch` through launches recorded once (no per-call argument packing)."""
        if not hasattr(self, "_forward"):
            self._record()
        self._reset_outputs()
        for launch in self._forward:
            launch.launch()

    def backward(self) -> None:
        """d(sum of cost)/d(inputs) into x.grad, v.grad, x_zeta.grad, v_zeta.grad (and
        reference.grad) at the last `launch_recorded`."""
        if not hasattr(self, "_adjoint"):
            self._record()
        if self.device == "cpu":  # numpy views: no launch per array
            for view in self._grad_views:
                view[...] = 0.0
            self._grad_views[6][...] = 1.0  # cost.grad: d(sum of cost)/d cost
        else:
            for grad in self._grads:
                grad.zero_()
            self.cost.grad.fill_(1.0)
        for launch in self._adjoint:
            launch.launch()

    def evaluate(self, x, v, reference, x_zeta, v_zeta) -> np.ndarray:
        """cost [K] of the plans."""
        self.set_inputs(x, v, reference, x_zeta, v_zeta)
        self.launch()
        return self.cost.numpy().copy()


RESIDUALS = ("linear", "frozen", "exact")


@dataclass(frozen=True)
class SolverConfig:
    """The gradient MPC's horizon, step and budget."""

    horizon: int = 30  # N stages
    dt_mpc: float = 0.01  # s per stage: one Euler step of the model, a multiple of the control step
    iterations: int = 10  # fixed budget per solve
    rate_acceleration: float = 1.0  # Adam step on the controls, rad/s^2 (times each joint's
    # inertia diag M(q) at the solve's start: a wrist and a shoulder move alike, as they should)
    rate_setpoint: float = 0.02  # Adam step on the setpoint's joint angles, rad
    residual: str = "linear"  # how f_hat enters the rollout (see model_rollout.py): linear | frozen | exact
    relinearise: bool = False  # linear: expand f_hat about every iterate (True) or once per solve, about
    # the warm start (False: at 100 Hz the warm start is within a few iterations' steps of the solution)
    multipliers: bool = True  # augmented Lagrangian on the stage constraints: update their multipliers
    # after every solve (the terminal set is a soft penalty of its own, CostConfig.terminal_mu)

    def validate(self, robot: RobotModel, dt_ctrl: float | None = None, where: str = "solver") -> None:
        if self.horizon < 1 or self.iterations < 1:
            raise ConfigError(f"{where}: horizon and iterations must be >= 1, got {self.horizon}, {self.iterations}")
        check_positive(where, dt_mpc=self.dt_mpc, rate_acceleration=self.rate_acceleration, rate_setpoint=self.rate_setpoint)
        if self.residual not in RESIDUALS:
            raise ConfigError(f"{where}.residual: unknown {self.residual!r}; expected one of {', '.join(RESIDUALS)}")
        for step, name in ((robot.timestep, "plant step"), (dt_ctrl, "control step")):
            if step is not None:
                multiple_of(f"{where}.dt_mpc", self.dt_mpc, step, name)


def check_constants(constants, robot: RobotModel, dt_mpc: float, horizon: int | None = None) -> None:
    """Refuse constants estimated for another robot, MPC step or horizon (alpha holds for its N)."""
    if constants.robot != robot.name or constants.n != robot.n:
        raise ConfigError(f"the robust constants are for {constants.robot!r} ({constants.n} joints), "
                          f"not {robot.name!r} ({robot.n} joints)")
    if abs(constants.dt_mpc - dt_mpc) > 1e-12:
        raise ConfigError(f"the robust constants were estimated for dt_mpc = {constants.dt_mpc} s, the MPC steps {dt_mpc} s")
    if horizon is not None and constants.horizon != horizon:
        raise ConfigError(f"the robust constants were estimated for a horizon of {constants.horizon} stages, "
                          f"the MPC plans {horizon}")


def setpoint_bounds(robot: RobotModel, config: CostConfig) -> tuple[np.ndarray, np.ndarray]:
    """The artificial setpoint's admissible joint angles: every state of the terminal set around
    it, ||x - x_zeta||_P <= alpha, keeps the position limits, so q_zeta stays c_q alpha inside
    them (Koehler et al.'s setpoint set; infinite limits stay infinite)."""
    margin = config.per_joint("c_q", robot.n) * config.alpha
    lo, hi = robot.joint_range[:, 0] + margin, robot.joint_range[:, 1] - margin
    if np.any(lo > hi):
        j = int(np.argmax(lo > hi))
        raise ConfigError(f"infeasible limits: joint {j}'s range leaves no setpoint c_q alpha = {margin[j]:.3g} rad "
                          "inside it; lower alpha")
    return lo, hi


def check_feasible(robot: RobotModel, config: CostConfig, horizon: int) -> None:
    """Refuse constants whose tightening leaves no admissible state or control at the last stage,
    or no terminal set: the MPC could only ever report violations."""
    margin = float(tightening(config, horizon))
    n = robot.n
    c_q, c_qd, c_tau = (config.per_joint(name, n) for name in ("c_q", "c_qd", "c_tau"))
    for j in range(n):
        lo, hi = robot.joint_range[j]
        if np.isfinite(hi - lo) and 2 * c_q[j] * margin >= hi - lo:
            raise ConfigError(f"infeasible limits: joint {j}'s position range {hi - lo:.3g} rad is used up by the "
                              f"tightening 2 c_q w_bar (1 - rho^N)/(1 - rho) = {2 * c_q[j] * margin:.3g} rad")
        for name, limit, c in (("speed", robot.velocity_limit[j], c_qd[j]), ("torque", robot.torque_limit[j], c_tau[j])):
            if np.isfinite(limit) and c * margin >= limit:
                raise ConfigError(f"infeasible limits: joint {j}'s {name} limit {limit:.3g} is used up by the "
                                  f"tightening c w_bar (1 - rho^N)/(1 - rho) = {c * margin:.3g}")
    if margin >= config.alpha:
        raise ConfigError(f"infeasible limits: the terminal set is empty (alpha {config.alpha:.3g} <= the "
                          f"tightening at stage N {margin:.3g}); lower w_bar or raise alpha")


def reference_feedforward(dyn, reference: np.ndarray, dt: float, net, limit: np.ndarray) -> np.ndarray:
    """[N, n]: the stage controls under which the model would follow the reference's stages
    reference [N+1, 2n] (its inverse dynamics, f_hat taken off the acceleration), clipped."""
    n = dyn.n
    q, qd = reference[:-1, :n], reference[:-1, n:]
    qdd = (reference[1:, n:] - qd) / dt
    if net is not None:
        from warp_dmpc.planning.prediction import network_forward

        qdd = qdd - network_forward(net, reference[:-1])
    return np.clip(dyn.inverse_dynamics(q, qd, qdd), -limit, limit)


def steady_torque(dyn, net, q: np.ndarray) -> np.ndarray:
    """[P, n]: the torque that holds the joint angles q [P, n] still in the model, nominal plus
    f_hat when `net` is given: g(q) - M(q) f_hat(q, 0)."""
    zeros = np.zeros_like(q)
    torque = dyn.bias_forces(q, zeros)
    if net is not None:
        from warp_dmpc.planning.prediction import network_forward

        f_hat = network_forward(net, np.concatenate([q, zeros], axis=1))
        torque = torque - np.einsum("pij,pj->pi", dyn.mass_matrix(q), f_hat)
    return torque


def joint_inertia(dyn, q: np.ndarray) -> np.ndarray:
    """diag M(q) [n] (armature included): the torque per rad/s^2 of each joint alone, the scale
    of the solvers' torque steps and noise."""
    return np.diagonal(dyn.mass_matrix(np.asarray(q, dtype=np.float64)[None])[0]).copy()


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
    timing: dict = field(default_factory=dict)  # seconds per phase of the solve
    fault: str = ""  # why the iterations stopped early (the plan is then the best finite one)
    adjoint: np.ndarray | None = None  # [N+1, 2n] dJ/dx_i along the plan (solve(adjoint=True)): the
    # gradient of the cost-to-go from each stage, the value function's Sobolev target


class GradientMPC:
    """Robust tracking MPC solved by gradient steps through the Warp rollout and cost adjoints.

    Decision variables: the controls of the N stages and the setpoint's joint angles q_zeta. Its
    velocity is zero and its control the model's steady torque v_zeta(q) = g(q) - M(q) f_hat(q, 0),
    so x_zeta = F(x_zeta, v_zeta) holds by construction. Per solve: a fixed number of Adam steps,
    the torques projected onto their bounds and the setpoint into its set after each; then one
    augmented-Lagrangian update of the stage constraints' multipliers (the terminal set is a soft
    penalty); the plan, the multipliers and Adam's moments shifted by a stage warm-start the next
    solve. A solve that meets a non-finite value keeps its last finite iterate and reports it in
    `fault`; its multipliers are dropped.

    `net`: the learned f_hat (the inner loop's network, shared: it keeps learning between solves),
    or None for the nominal model. `value_term`: None, or a callable (states [N+1, 2n], reference
    [N+1, 2n]) -> (V, dV/dstates [N+1, 2n]) added to the objective: the learned value of METHOD
    section 7, at stage N only (terminal) or at every stage (running plus terminal)."""

    def __init__(self, dyn, cost: CostConfig = CostConfig(), solver: SolverConfig = SolverConfig(),
                 net=None, dt_ctrl: float | None = None, value_term=None, constants=None):
        """constants: a `constants.RobustConstants` estimated for this robot and dt_mpc; it
        replaces the cost's rho, w_bar, alpha, c_j and P."""
        from warp_dmpc.planning.prediction import ModelRollout

        robot = dyn.robot
        solver.validate(robot, dt_ctrl)
        if constants is not None:
            check_constants(constants, robot, solver.dt_mpc, solver.horizon)
            cost = cost.with_constants(constants)
        cost.validate()
        check_feasible(robot, cost, solver.horizon)
        if net is not None and net.n != robot.n:
            raise ConfigError(f"the learned model is for a {net.n}-joint arm, {robot.name} has {robot.n} joints")
        self.dyn, self.robot, self.n, self.net = dyn, robot, robot.n, net
        self.solver, self.cost_config, self.value_term = solver, cost, value_term
        self.N = solver.horizon
        self.model = ModelRollout(dyn, 1, self.N, solver.dt_mpc, net, residual=solver.residual)
        self.cost = RolloutCost(robot, cost, 1, self.N)
        self._setpoint_lo, self._setpoint_hi = setpoint_bounds(robot, cost)
        self._multiplier = self.cost.multiplier.numpy()  # views: the multipliers live in the kernel's arrays
        self._terminal_multiplier = self.cost.terminal_multiplier.numpy()
        self._cost_inputs = self.cost.views()
        self.limit = np.where(np.isfinite(robot.torque_limit), robot.torque_limit, 1e9)
        self._eps = 1e-6
        self.reset(robot.home_q)

    def reset(self, q) -> None:
        """Start over from holding q: the steady torque at every stage, the setpoint at q, no
        multipliers."""
        from warp_dmpc.control.adaptive import UpdateLaw, UpdateLawConfig

        self.q_zeta = np.clip(np.array(q, dtype=np.float64), self._setpoint_lo, self._setpoint_hi)
        self.v = np.tile(steady_torque(self.dyn, self.net, self.q_zeta[None])[0], (self.N, 1))
        self.plan = None  # the last solve's states: the next linearisation point
        self._fresh = True  # no plan yet: the first solve starts from the reference's feedforward
        self._multiplier[...] = 0.0
        self._terminal_multiplier[...] = 0.0
        # Adam, in place on the decision variables; the projection onto the torque bounds is ours.
        unbounded = dict(law="adam", bound=1e300)
        self._inertia = np.ones(self.n)  # the torque step's scale per joint, refreshed every solve
        self._laws = (UpdateLaw([self.v], UpdateLawConfig(rate=self.solver.rate_acceleration, **unbounded),
                                scales=[self._inertia]),
                      UpdateLaw([self.q_zeta], UpdateLawConfig(rate=self.solver.rate_setpoint, **unbounded)))

    def _steady_torque_and_jacobian(self, q):
        """(q, v_zeta(q) [n], dv_zeta/dq [n, n]) by central differences, in one batch."""
        n, eps = self.n, self._eps
        q = np.array(q, dtype=np.float64)
        g = steady_torque(self.dyn, self.net, np.vstack([q, q + eps * np.eye(n), q - eps * np.eye(n)]))
        return q, g[0], ((g[1 : n + 1] - g[n + 1 :]) / (2 * eps)).T

    def objective(self, x0, reference, v, q_zeta, gradients: bool = True, timing: dict | None = None,
                  steady=None):
        """(cost, d/dv [N, n], d/dq_zeta [n]) of a plan; reference [N+1, 2n]. With the linear
        residual, f_hat is expanded about the model's current linearisation point. `steady`:
        (q0, v_zeta(q0), dv_zeta/dq(q0)) to expand the steady torque about (default: at q_zeta)."""
        clock = time.perf_counter
        timing = {} if timing is None else timing

        def tick(name, start):
            now = clock()
            timing[name] = timing.get(name, 0.0) + now - start
            return now

        n = self.n
        t = clock()
        x = self.model.forward(np.asarray(x0)[None], np.asarray(v)[None])
        t = tick("rollout", t)
        q0, vz0, dvz = self._steady_torque_and_jacobian(q_zeta) if steady is None else steady
        cx, cv, cref, cxz, cvz = self._cost_inputs
        cx[0], cv[0], cref[0] = x[0], v, reference
        cxz[0, :n], cxz[0, n:] = q_zeta, 0.0
        cvz[0] = vz0 + dvz @ (q_zeta - q0)
        c = self.cost
        extra, seed_value = 0.0, None
        if self.value_term is not None:
            extra, seed_value = self.value_term(x[0].copy(), np.asarray(reference))
        c.launch_recorded()
        if not gradients:
            tick("cost", t)
            return float(c.cost.numpy()[0]) + float(extra), None, None
        c.backward()
        seed = c.x.grad.numpy()
        if seed_value is not None:
            seed[0] += seed_value
        grad_v = c.v.grad.numpy()[0].copy()
        grad_q = c.x_zeta.grad.numpy()[0, :n] + dvz.T @ c.v_zeta.grad.numpy()[0]
        value = float(c.cost.numpy()[0]) + float(extra)
        t = tick("cost", t)
        _, g_tau = self.model.backward(seed)
        grad_v += g_tau[0]
        tick("adjoint", t)
        return value, grad_v, grad_q

    def solve(self, x0, reference, adjoint: bool = False) -> SolveResult:
        """Plan from the measured state x0 [2n] along reference [N+1, 2n] (stage times).
        adjoint: also return dJ/dx_i at the plan (one more backward pass)."""
        clock = time.perf_counter
        start = clock()
        x0 = _as_float64("x0", x0, (2 * self.n,))
        reference = _as_float64("reference", reference, (self.N + 1, 2 * self.n))
        timing: dict[str, float] = {}
        torque_law, setpoint_law = self._laws
        self.model.sync()  # the network keeps learning between solves (the exact residual's copy)
        linear = self.net is not None and self.solver.residual in ("linear", "frozen")
        if linear and self.plan is None:
            self.plan = reference.copy()
        t = clock()
        # The controls that would follow the reference in the model: the whole first guess, and
        # the new last stage of every warm start (instead of repeating the stage before it).
        feedforward = reference_feedforward(self.dyn, reference, self.solver.dt_mpc, self.net, self.limit)
        self._inertia[...] = joint_inertia(self.dyn, x0[: self.n])
        if self._fresh:
            self.v[...] = feedforward
            self._fresh = False
        else:
            self.v[-1] = feedforward[-1]
        # v_zeta to first order about the solve's first setpoint (it moves by a few rate_setpoint)
        steady = self._steady_torque_and_jacobian(self.q_zeta)
        if linear:
            self.model.linearise(self.plan)
        timing["expand"] = clock() - t
        fault = ""
        for it in range(self.solver.iterations):
            if linear and self.solver.relinearise and it > 0:
                t = clock()
                self.model.linearise(self.model.x_view[0])
                timing["expand"] += clock() - t
            value, gv, gq = self.objective(x0, reference, self.v, self.q_zeta, timing=timing, steady=steady)
            if not (np.isfinite(value) and np.all(np.isfinite(gv)) and np.all(np.isfinite(gq))):
                fault = f"non-finite cost or gradient at iteration {it}: stopped there"
                break
            kept = (self.v.copy(), self.q_zeta.copy())  # the last finite iterate
            t = clock()
            torque_law.step([gv])
            setpoint_law.step([gq])
            np.clip(self.v, -self.limit, self.limit, out=self.v)  # projection onto the torque bounds
            np.clip(self.q_zeta, self._setpoint_lo, self._setpoint_hi, out=self.q_zeta)  # and the setpoint's
            timing["update"] = timing.get("update", 0.0) + clock() - t
            if not (np.all(np.isfinite(self.v)) and np.all(np.isfinite(self.q_zeta))):
                self.v[...], self.q_zeta[...] = kept
                fault = f"non-finite step at iteration {it}: stopped there"
                break
        cost, _, _ = self.objective(x0, reference, self.v, self.q_zeta, gradients=adjoint, timing=timing, steady=steady)
        plan = self.model.x_view[0].copy()
        lam = self.model.adj_x_view[0].copy() if adjoint else None
        constraint = self.cost.constraint.numpy()[0]
        terminal = float(self.cost.terminal_violation.numpy()[0])
        if not (np.isfinite(cost) and np.all(np.isfinite(plan)) and np.all(np.isfinite(constraint))):
            fault = fault or "non-finite plan"
        result = SolveResult(
            control=self.v[0].copy(), state=plan[1].copy(), plan=plan, controls=self.v.copy(),
            setpoint=np.concatenate([self.q_zeta, np.zeros(self.n)]), cost=cost,
            violation=float(constraint.max()), terminal_violation=terminal, seconds=0.0, timing=timing,
            fault=fault, adjoint=lam,
        )
        if fault:  # nothing of this solve may poison the next: no multipliers, the reference to expand about
            self._multiplier[...] = 0.0
            self.plan = None
        else:
            if self.solver.multipliers:  # lambda <- max(0, lambda + mu g), then shifted with the plan
                mu = self.cost_config.mu
                np.maximum(self._multiplier[0] + mu * constraint, 0.0, out=self._multiplier[0])
                self._multiplier[0, :-1] = self._multiplier[0, 1:].copy()
            self.plan = np.vstack([plan[1:], plan[-1:]])
        # warm start: the plan shifted by a stage (in place: Adam holds the arrays)
        self.v[:-1] = self.v[1:].copy()  # the last stage is refilled from the next reference
        torque_law.shift(0)
        result.seconds = clock() - start
        return result
