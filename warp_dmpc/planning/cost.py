"""The MPC's cost and constraints (METHOD section 6), defined once: `CostConfig` holds every weight
and robustness constant; the Warp kernels (cost_kernels.py) evaluate the objective and its adjoint
over a horizon; the numpy twins here (`tightening`, `terminal_metric`, `p_norm`,
`tracking_stage_costs`) serve the planners, the constants, the cascade's tube and the value
targets, and are tested against the kernels (tests/planning/test_cost.py).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.core.constraints import TaskConstraint
from warp_dmpc.dynamics.arm import as_float64
from warp_dmpc.planning import cost_kernels as kern
from warp_dmpc.robots.model import RobotModel


@dataclass(frozen=True)
class CostConfig:
    """Weights of the rollout cost and the robustness constants (see cost_kernels.py)."""

    q_weight: float = 1e6  # on joint position errors, 1/rad^2
    qd_weight: float = 1.0  # on joint velocity errors, s^2/rad^2
    r_weight: float = 1e-4  # on the control's distance to the setpoint's (the gradient planner, MPPI), or to
    # the reference's own feedforward torque (the sqp and ilqr planners), 1/(N m)^2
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
    torque_share: float = 1.0  # share of each torque limit a plan may use (the cascade leaves its inner
    # loop's compensation headroom: control/cascade.py)
    mu: float = 1e7  # penalty weight of the stage constraints (above the position weight, or they lose)
    terminal_mu: float = 1e4  # of the terminal set: soft, since a moving reference's stage N is
    # never at rest; stiff, it fights the tracking terms and stalls the gradient steps
    constraints: tuple[TaskConstraint, ...] = ()  # task-space half-spaces (the ilqr planner's)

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
        if not 0.0 < self.torque_share <= 1.0:
            raise ConfigError(f"{where}.torque_share: expected a share in (0, 1], got {self.torque_share}")
        for i, constraint in enumerate(self.constraints):
            constraint.validate(f"{where}.constraints[{i}]")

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
        return replace(self, rho=constants.rho, w_bar=constants.w_bar, alpha=constants.alpha,
                       c_q=tuple(constants.c_q), c_qd=tuple(constants.c_qd), c_tau=tuple(constants.c_tau),
                       terminal_weight=constants.p_q, terminal_weight_qd=constants.p_qd,
                       terminal_weight_cross=constants.p_x)


def tube_radius(rho: float, w_bar: float, i) -> np.ndarray:
    """(1 - rho^i) / (1 - rho) w_bar: the tube's radius at stages i, the tightening of stage i's
    constraints (numpy twin of cost_kernels.tightening)."""
    return (1.0 - rho ** np.asarray(i, dtype=np.float64)) / (1.0 - rho) * w_bar


def tightening(config: CostConfig, i) -> np.ndarray:
    """The tube's radius at stages i for a cost's rho and w_bar."""
    return tube_radius(config.rho, config.w_bar, i)


def terminal_metric(config: CostConfig) -> tuple[float, float, float]:
    """(p_q, p_qd, p_x) of the terminal metric P, per joint block [[p_q, p_x], [p_x, p_qd]]."""
    return config.terminal_weight, config.terminal_weight_qd, config.terminal_weight_cross


def tracking_stage_costs(states: np.ndarray, reference: np.ndarray, config: CostConfig) -> np.ndarray:
    """[..., N] the tracking term ||x_i - r_i||_Q^2 of stages 0 .. N-1 of plans [..., N+1, 2n]
    (numpy twin of the stage kernel's tracking term; its R and constraint terms left out)."""
    n = states.shape[-1] // 2
    d = states[..., :-1, :] - reference[..., :-1, :]
    return config.q_weight * (d[..., :n] ** 2).sum(-1) + config.qd_weight * (d[..., n:] ** 2).sum(-1)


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
    p.qd_max, p.tau_max = arr(finite(robot.velocity_limit)), arr(finite(robot.torque_limit * config.torque_share))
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
        self.x.assign(as_float64("x", x, (K, N + 1, 2 * n)))
        self.v.assign(as_float64("v", v, (K, N, n)))
        self.reference.assign(as_float64("reference", reference, (K, N + 1, 2 * n)))
        self.x_zeta.assign(as_float64("x_zeta", x_zeta, (K, 2 * n)))
        self.v_zeta.assign(as_float64("v_zeta", v_zeta, (K, n)))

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


def cascade_cost() -> CostConfig:
    """The cost and tube of the deep MPC (the cascade's planner, control/cascade.py says why), in
    one place for the cascade and for V_hat, which learns that planner's cost-to-go."""
    return CostConfig(rho=0.1, w_bar=0.05)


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
        for name, limit, c in (("speed", robot.velocity_limit[j], c_qd[j]),
                               ("torque", robot.torque_limit[j] * config.torque_share, c_tau[j])):
            if np.isfinite(limit) and c * margin >= limit:
                raise ConfigError(f"infeasible limits: joint {j}'s {name} limit {limit:.3g} is used up by the "
                                  f"tightening c w_bar (1 - rho^N)/(1 - rho) = {c * margin:.3g}")
    if margin >= config.alpha:
        raise ConfigError(f"infeasible limits: the terminal set is empty (alpha {config.alpha:.3g} <= the "
                          f"tightening at stage N {margin:.3g}); lower w_bar or raise alpha")


def p_norm(d: np.ndarray, metric: tuple[float, float, float]) -> np.ndarray:
    """||d||_P over the last axis (positions then velocities), per-joint 2 x 2 blocks of P."""
    p_q, p_qd, p_x = metric
    n = d.shape[-1] // 2
    e, ed = d[..., :n], d[..., n:]
    return np.sqrt((p_q * e * e + 2.0 * p_x * e * ed + p_qd * ed * ed).sum(-1))
