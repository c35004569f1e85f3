"""The robust tracking MPC solved by Gauss-Newton steps (METHOD section 6): constrained iLQR, the
design of Crocoddyl's BoxFDDP and ALTRO. The torque limits are hard bounds of a box QP at every
stage of the Riccati pass (Tassa, Mansard and Todorov 2014); the joint position and speed limits,
the task-space half-spaces and the terminal set are rows g <= 0 of an augmented Lagrangian whose
multipliers are updated when the inner problem is solved (Howell, Jackson and Manchester 2019),
so they hold exactly at convergence, not as a penalty's compromise.

The problem, over the controls v_0 .. v_{N-1} from the start x_0:

  min  sum_{i<N} ||x_i - r_i||_Q^2 + ||v_i - u_i^r||_R^2 + ||x_N - c||_Q^2 + V_hat(x_N, c)
  s.t. x_{i+1} = F(x_i, v_i)                                    (nominal + f_hat, prediction.py)
       |v_i| <= tau_max - c_tau m_i                               (box, hard)
       g_j(x_i) + c_j m_i <= 0, i = 1 .. N                        (joint and task rows, constraints.py)
       ||x_N - c||_P^2 <= (alpha - m_N)^2                         (terminal set)

with m_i = (1 - rho^i) / (1 - rho) w_bar the tube's radius, u^r the reference's own feedforward
torques (the controls under which the model follows it, so a feasible reference is the optimum),
and the terminal set centred on the reference's last state with its joint angles projected into
the tightened position limits (c: a trajectory-tracking terminal ingredient, in place of the
artificial steady setpoint, which a moving reference's end never is). V_hat, when given, is the
learned cost-to-go beyond the horizon (Deep Value MPC, learn/value.py): its quadratic form
(x_N - c)' M(c) (x_N - c), whose gradient and Hessian the Gauss-Newton model takes exactly.

One iteration: the warm start's closed-loop rollout, the stage Jacobians of the dynamics and
constraints (one batched launch each), the Riccati pass in numpy, and a batch of line-search step
sizes in one closed-loop rollout launch. Each solve reports its iterations, the KKT stationarity
residual, the largest violation and its time by phase.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from warp_dmpc.core.config import ConfigError, check_positive
from warp_dmpc.dynamics.arm import as_float64
from warp_dmpc.nets.fhat import network_jacobian
from warp_dmpc.planning import riccati_kernels as kern
from warp_dmpc.planning.base import SolveResult, check_stage_steps
from warp_dmpc.planning.constraints import StageConstraints
from warp_dmpc.planning.cost import CostConfig, check_feasible, terminal_metric
from warp_dmpc.planning.prediction import FeedbackRollout, StageLinearisation, reference_feedforward, steady_torque
from warp_dmpc.robots.model import RobotModel


@dataclass(frozen=True)
class GaussNewtonConfig:
    """The Gauss-Newton MPCs' horizon, budget and tolerances (the ilqr and sqp planners)."""

    horizon: int = 30  # N stages
    dt_mpc: float = 0.01  # s per stage, a multiple of the control step
    iterations: int = 1  # Gauss-Newton iterations per replan at most (1: real-time iteration, warm-started)
    first_iterations: int = 30  # of the first solve after a reset: a cold start converges before it is followed
    tolerance: float = 1e-6  # a solve stops when the relative KKT stationarity and the largest violation are below
    line_search: int = 4  # step sizes 1, 1/2, ... tried in one launch
    penalty_growth: float = 10.0  # mu grows by this when a multiplier update shrank the violation less than 4x
    penalty_max: float = 1e9  # a violation the dynamics cannot avoid (a start beyond a limit) must not drive
    # mu on: at 1e12 the Gauss-Newton steps lost the stationarity they had at 1e7
    regularisation: float = 1e-9  # on Quu, relative to its largest diagonal entry (grows on a failed step)

    def validate(self, where: str = "gauss_newton") -> None:
        for name in ("horizon", "iterations", "first_iterations", "line_search"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{where}.{name}: must be an integer >= 1, got {value!r}")
        if self.line_search > 16:
            raise ConfigError(f"{where}.line_search: at most 16 step sizes, got {self.line_search}")
        check_positive(where, dt_mpc=self.dt_mpc, tolerance=self.tolerance, penalty_max=self.penalty_max)
        if not self.tolerance < 1:
            raise ConfigError(f"{where}.tolerance: must be in (0, 1), got {self.tolerance}")
        if not (np.isfinite(self.penalty_growth) and self.penalty_growth > 1):
            raise ConfigError(f"{where}.penalty_growth: must be > 1, got {self.penalty_growth}")
        if not (np.isfinite(self.regularisation) and 0 <= self.regularisation < 1):
            raise ConfigError(f"{where}.regularisation: must be in [0, 1), got {self.regularisation}")

    def check_steps(self, robot: RobotModel, dt_ctrl: float | None = None, where: str = "gauss_newton") -> None:
        """dt_mpc a multiple of the robot's plant step (and of the control step, when given)."""
        check_stage_steps(where, self.dt_mpc, robot, dt_ctrl)


class PhaseTimer:
    """Seconds per phase of a solve: tick(name) books the time since the last tick to `name`."""

    def __init__(self, names):
        self.timing = dict.fromkeys(names, 0.0)
        self.start = self.last = time.perf_counter()

    def tick(self, name: str) -> None:
        now = time.perf_counter()
        self.timing[name] += now - self.last
        self.last = now

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


RTI_UPDATE = 1e-3  # the largest stationarity at which a real-time iteration updates its multipliers
MAX_MULTIPLIER_UPDATES = 30  # per solve: the method of multipliers converges linearly, fast at a large mu


def _psi(g, lam, mu):
    """The augmented Lagrangian term of g <= 0 (cost_kernels.lagrangian_term's twin)."""
    over = np.maximum(lam + mu * g, 0.0)
    return 0.5 * (over * over - lam * lam) / mu


class RiccatiPass:
    """The backward passes of the Gauss-Newton solver as Warp launches (riccati_kernels.py), with
    numpy views of their inputs and outputs (writing the views is the whole transfer)."""

    def __init__(self, N: int, n: int, device: str = "cpu"):
        nx = 2 * n

        def zeros(shape, dtype=wp.float64):
            return wp.zeros(shape, dtype=dtype, device=device)

        self.inputs = dict(A=zeros((N, nx, nx)), B=zeros((N, nx, n)), lx=zeros((N + 1, nx)),
                           lxx=zeros((N + 1, nx, nx)), lu=zeros((N, n)), luu=zeros(n), du_lo=zeros((N, n)),
                           du_hi=zeros((N, n)))
        scratch = [zeros((1, nx)), zeros((nx, nx)), zeros((nx, nx)), zeros((nx, n)), zeros((1, nx)), zeros((1, n)),
                   zeros((nx, nx)), zeros((n, n)), zeros((n, nx)), zeros((n, n)), zeros((4, n)),
                   zeros(n, wp.int32)]
        self.k, self.K, self.expected = zeros((N, n)), zeros((N, n, nx)), zeros(1)
        self.p, self.push, self.grad = zeros((N + 1, nx)), zeros((N, n)), zeros((N, n))
        i = self.inputs
        self._riccati_args = [i["A"], i["B"], i["lx"], i["lxx"], i["lu"], i["luu"], i["du_lo"], i["du_hi"]]
        self._riccati_rest = [N, *scratch]
        self._riccati_out = [self.k, self.K, self.expected]
        self._costate = wp.launch(kern.costate_kernel, 1, [i["A"], i["B"], i["lx"], i["lu"], N],
                                  [self.p, self.push, self.grad], device=device, record_cmd=True)
        self._launches: dict[float, object] = {}  # one recorded launch per regularisation value
        self.device = device
        self.view = {name: a.numpy() for name, a in i.items()}
        self.out = {name: a.numpy() for name, a in (("k", self.k), ("K", self.K), ("expected", self.expected),
                                                     ("p", self.p), ("push", self.push), ("grad", self.grad))}

    def riccati(self, reg: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(k [N, n], K [N, n, 2n], the predicted change of a full step) from the inputs' views."""
        launch = self._launches.get(reg)
        if launch is None:
            launch = wp.launch(kern.riccati_kernel, 1, [*self._riccati_args, wp.float64(reg), *self._riccati_rest],
                               self._riccati_out, device=self.device, record_cmd=True)
            if len(self._launches) < 32:
                self._launches[reg] = launch
        launch.launch()
        return self.out["k"], self.out["K"], float(self.out["expected"][0])

    def costates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p [N+1, 2n], B' p [N, n], dJ/du [N, n]) from the inputs' views."""
        self._costate.launch()
        return self.out["p"], self.out["push"], self.out["grad"]


class ConstrainedILQR:
    """Constrained iLQR on the Warp prediction model (module docstring). `net`: f_hat (shared,
    read at every solve), or None for the nominal model. `value_term`: a trained V_hat
    (nets.value.ValueTerm, its quadratic form) as the terminal cost beyond the horizon, or None."""

    PLANNER = "ilqr"

    def __init__(self, dyn, cost: CostConfig = CostConfig(), solver: GaussNewtonConfig = GaussNewtonConfig(), net=None,
                 dt_ctrl: float | None = None, value_term=None):
        robot = dyn.robot
        solver.validate()
        solver.check_steps(robot, dt_ctrl)
        cost.validate()
        check_feasible(robot, cost, solver.horizon)
        if net is not None and net.n != robot.n:
            raise ConfigError(f"the learned model is for a {net.n}-joint arm, {robot.name} has {robot.n} joints")
        if value_term is not None:
            value_term.check_gauss_newton(self.PLANNER)
            if value_term.net.n != robot.n:
                raise ConfigError(f"V_hat is for a {value_term.net.n}-joint arm, {robot.name} has {robot.n} joints")
        n, N = robot.n, solver.horizon
        self.dyn, self.robot, self.n, self.net = dyn, robot, n, net
        self.value_term = value_term
        self._value_metric = None  # M(c) of this solve's terminal value (None: no V_hat)
        self.solver, self.cost_config = solver, cost
        self.N = self.horizon = N
        self.dt_mpc = solver.dt_mpc
        self.constraints = StageConstraints(dyn, cost, N)
        self.linearisation = StageLinearisation(dyn, N, solver.dt_mpc, net)
        self.rollout = FeedbackRollout(dyn, solver.line_search, N, solver.dt_mpc, net)
        self.warm_rollout = FeedbackRollout(dyn, 1, N, solver.dt_mpc, net)
        self.bound = self.constraints.torque_bound  # [N, n] the (tightened) torque limits
        self.set_torque_offset(np.zeros(n))
        self.steps = 0.5 ** np.arange(solver.line_search)
        self.passes = RiccatiPass(N, n, dyn.device)
        self.Q = np.concatenate([np.full(n, cost.q_weight), np.full(n, cost.qd_weight)])
        self.R = np.full(n, cost.r_weight)
        self.passes.view["luu"][...] = 2 * self.R
        p_q, p_qd, p_x = terminal_metric(cost)
        eye = np.eye(n)
        self.P = np.block([[p_q * eye, p_x * eye], [p_x * eye, p_qd * eye]])
        margin_N = self.constraints.margin[N]
        self.terminal_radius = cost.alpha - margin_N
        c_q = cost.per_joint("c_q", n)
        self._centre_lo = robot.joint_range[:, 0] + c_q * margin_N
        self._centre_hi = robot.joint_range[:, 1] - c_q * margin_N
        self._restart(robot.home_q)  # (reset(q) checks an episode's start against the constraints)

    def set_torque_offset(self, offset) -> None:
        """The torque [n] (or [N, n]) the inner loop will add to each stage's control: its
        compensation of f_hat, -M f_hat, which the plan's nominal model does not contain. The
        bounds on the controls shift by it, so that the torque applied, not the plan's own, keeps
        within the (tightened) limits: the learned part of the torque budget."""
        offset = np.broadcast_to(as_float64("torque offset", offset, (self.n,) if np.ndim(offset) == 1 else
                                            (self.N, self.n)), (self.N, self.n))
        self.lower, self.upper = -self.bound - offset, self.bound - offset
        for r in (self.rollout, self.warm_rollout):
            r.set_bounds(self.lower, self.upper)

    def reset(self, q) -> None:
        """Start over from holding q: the steady torque at every stage, no gains, no multipliers.
        A q that already violates a constraint is refused (ConfigError naming it)."""
        q = as_float64("q", q, (self.n,))
        self.constraints.check_start(np.concatenate([q, np.zeros(self.n)]))
        self._restart(q)

    def _restart(self, q) -> None:
        n, N, m = self.n, self.N, self.constraints.m
        self.u = np.tile(np.clip(steady_torque(self.dyn, self.net, q[None])[0], self.lower[0], self.upper[0]), (N, 1))
        self.K = np.zeros((N, n, 2 * n))
        self.x_bar = np.tile(np.concatenate([q, np.zeros(n)]), (N + 1, 1))
        self.lam = np.zeros((N + 1, m))
        self.lam_terminal = 0.0
        self.mu, self.mu_terminal = self.cost_config.mu, self.cost_config.terminal_mu
        self._fresh = True

    def expand_about(self, states) -> None:
        """Nothing to do: the solver linearises about its own iterates."""

    # -- the problem's pieces -------------------------------------------------------------------

    def _centre(self, reference):
        c = reference[-1].copy()
        c[: self.n] = np.clip(c[: self.n], self._centre_lo, self._centre_hi)
        return c

    def _linearise(self, x, u):
        """(A, B) of every stage at the plan (x, u), f_hat expanded there for the line search too;
        the network's Jacobian is evaluated once for both."""
        values = None if self.net is None else network_jacobian(self.net, x[:-1])
        self.rollout.expand(x, values)
        _, A, B = self.linearisation(x[:-1], u, values)
        return A, B

    def _terminal_g(self, x_end, centre):
        """||x_N - c||_P^2 - (alpha - margin_N)^2 of plans' last states x_end [..., 2n]: <= 0 inside
        the (tightened) terminal set."""
        e = x_end - centre
        return np.einsum("...i,ij,...j->...", e, self.P, e) - self.terminal_radius ** 2

    def _terminal_excess(self, g_terminal):
        """How far the plans' ends lie outside the (tightened) terminal set, in P-norm (< 0 inside)."""
        return np.sqrt(np.maximum(g_terminal + self.terminal_radius ** 2, 0.0)) - self.terminal_radius

    def _merit(self, x, u, reference, ur, centre):
        """The augmented Lagrangian [S] of plans x [S, N+1, 2n], u [S, N, n]; and (the tracking cost
        [S], stage constraint values [S, N+1, m], terminal constraint [S])."""
        d = x - reference[None]
        d[:, -1] = x[:, -1] - centre
        track = np.einsum("sij,j,sij->s", d, self.Q, d)
        if self._value_metric is not None:
            track = track + np.einsum("si,ij,sj->s", d[:, -1], self._value_metric, d[:, -1])
        du = u - ur[None]
        track = track + np.einsum("sij,j,sij->s", du, self.R, du)
        g = self.constraints.evaluate(x, jacobian=False)
        g_terminal = self._terminal_g(x[:, -1], centre)
        merit = track + _psi(g[:, 1:], self.lam[None, 1:], self.mu).sum((1, 2))
        merit = merit + _psi(g_terminal, self.lam_terminal, self.mu_terminal)
        return merit, track, g, g_terminal

    def _tracking_gradient(self, x, reference, centre):
        """(d [N+1, 2n] the plan's deviations, its last from the terminal centre; the tracking cost's
        gradient in the states, V_hat's at x_N included) of a plan x [N+1, 2n]."""
        d = x - reference
        d[-1] = x[-1] - centre
        lx = 2 * self.Q * d
        if self._value_metric is not None:
            lx[-1] += 2 * self._value_metric @ d[-1]
        return d, lx

    def _derivatives(self, x, u, reference, ur, centre):
        """The Gauss-Newton model of the merit: (lx [N+1, 2n], lxx [N+1, 2n, 2n], lu [N, n]),
        luu = 2 R; and (g [N+1, m], terminal g)."""
        N = self.N
        _, lx = self._tracking_gradient(x, reference, centre)
        lxx = np.tile(np.diag(2 * self.Q), (N + 1, 1, 1))
        if self._value_metric is not None:
            lxx[-1] += 2 * self._value_metric
        lu = 2 * self.R * (u - ur)
        g, G = self.constraints.evaluate(x)
        nu = np.maximum(self.lam + self.mu * g, 0.0)
        nu[0] = 0.0  # the start is not the plan's to choose
        active = (nu > 0).astype(np.float64)
        lx += np.einsum("imk,im->ik", G, nu)
        lxx += np.matmul(G.transpose(0, 2, 1) * (self.mu * active)[:, None, :], G)
        g_terminal = float(self._terminal_g(x[-1], centre))
        nu_t = max(self.lam_terminal + self.mu_terminal * g_terminal, 0.0)
        if nu_t > 0:
            grad = 2 * self.P @ (x[-1] - centre)
            lx[-1] += nu_t * grad
            lxx[-1] += self.mu_terminal * np.outer(grad, grad) + nu_t * 2 * self.P
        return lx, lxx, lu, g, g_terminal

    def _load(self, A, B, lx, lxx, lu) -> None:
        v = self.passes.view
        v["A"][...], v["B"][...], v["lx"][...], v["lxx"][...], v["lu"][...] = A, B, lx, lxx, lu

    def _kkt(self, u):
        """(relative KKT stationarity, costates [N+1, 2n]) of the merit at the loaded plan: the
        gradient in each control, zero where a bound holds it back, relative to the larger of 1
        and the gradient's terms (lu and B' p)."""
        p, push, grad = self.passes.costates()
        lu = self.passes.view["lu"]
        scale = max(1.0, float(np.abs(lu).max()), float(np.abs(push).max()))
        at_upper = u >= self.upper - 1e-9
        at_lower = u <= self.lower + 1e-9
        residual = np.where((at_upper & (grad < 0)) | (at_lower & (grad > 0)), 0.0, grad)
        return float(np.abs(residual).max()) / scale, p

    def _backward(self, u, reg):
        """The box-constrained Riccati pass at the loaded plan: (k, K, the predicted change)."""
        v = self.passes.view
        np.subtract(self.lower, u, out=v["du_lo"])
        np.subtract(self.upper, u, out=v["du_hi"])
        k, K, expected = self.passes.riccati(reg)
        return k.copy(), K.copy(), expected

    # -- the solve ------------------------------------------------------------------------------

    def _begin(self, x0, reference, iterations, phases, gains):
        """The part of a solve both Gauss-Newton planners share: the inputs checked, the budget,
        the reference's feedforward torques and terminal centre, and the warm start (the shifted
        plan, its new last stage moved as the reference's feedforward moves, rolled out from x0
        under the feedback `gains`). Returns (settings, x0, reference, u^r, centre, x, u, timer)."""
        n, N, cfg = self.n, self.N, self.solver
        timer = PhaseTimer(phases)
        if iterations is not None:
            if not (isinstance(iterations, int) and iterations >= 1):
                raise ConfigError(f"solve: iterations must be an integer >= 1, got {iterations!r}")
            cfg = replace(cfg, iterations=iterations)
        x0 = as_float64("x0", x0, (2 * n,))
        reference = as_float64("reference", reference, (N + 1, 2 * n))
        ur = reference_feedforward(self.dyn, reference, cfg.dt_mpc, self.net, self.lower[0], self.upper[0])
        centre = self._centre(reference)
        if self.value_term is not None:
            self._value_metric = self.value_term.terminal_metric(centre)
        if self._fresh:
            self.u[...] = ur
            self._fresh = False
            if iterations is None:
                cfg = replace(cfg, iterations=max(cfg.iterations, cfg.first_iterations))
        else:  # the new last stage: the previous plan's last control, moved as the reference's moves
            self.u[-1] = np.clip(self.u[-1] + ur[-1] - ur[-2], self.lower[-1], self.upper[-1])
        self.warm_rollout.expand(self.x_bar)
        xs, us = self.warm_rollout(x0, self.x_bar, self.u, np.zeros((N, n)), gains, np.zeros(1))
        x, u = xs[0].copy(), us[0].copy()
        self.u[...] = u
        timer.tick("rollout")
        return cfg, x0, reference, ur, centre, x, u, timer

    def _finish(self, x0, x, u, centre, track, g, timer, fault, iterations, stationarity, adjoint=None) -> SolveResult:
        """The result of a solve (g: the constraint rows at the plan x); then the warm start for the
        next one (`_shift`), or a restart after a fault."""
        terminal_violation = float(self._terminal_excess(self._terminal_g(x[-1], centre)))
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            fault = fault or "non-finite plan"
        result = SolveResult(
            control=u[0].copy(), state=x[1].copy(), plan=x, controls=u.copy(), setpoint=centre, cost=float(track),
            violation=float(g[1:].max(initial=-np.inf)) if self.constraints.m else -np.inf,
            terminal_violation=terminal_violation, seconds=0.0, timing=timer.timing, fault=fault,
            adjoint=adjoint, iterations=iterations, stationarity=float(stationarity),
        )
        if fault:
            self._restart(x0[: self.n])
        else:  # warm start: everything shifted by a stage
            self.x_bar = np.vstack([x[1:], x[-1:]])
            self.u[:-1] = u[1:]
            self._shift()
        result.seconds = timer.elapsed()
        return result

    def _shift(self) -> None:
        self.K[:-1] = self.K[1:].copy()
        self.lam[:-1] = self.lam[1:].copy()

    def solve(self, x0, reference, adjoint: bool = False, iterations: int | None = None) -> SolveResult:
        """Plan from x0 [2n] along reference [N+1, 2n] (stage times). adjoint: also return the
        costates dJ/dx_i at the plan; iterations: this solve's budget instead of the configured one."""
        cfg, x0, reference, ur, centre, x, u, timer = self._begin(
            x0, reference, iterations, ("rollout", "linearise", "backward", "forward", "update"), self.K)
        tick = timer.tick
        merit, track, g, g_terminal = (a[0] for a in self._merit(x[None], u[None], reference, ur, centre))
        fault, iterations, updates, reg = "", 0, 0, cfg.regularisation
        stationarity, p, A, B = np.inf, None, None, None
        violation_before = np.inf
        while True:
            if A is None:  # the dynamics' Jacobians at a new point
                A, B = self._linearise(x, u)
            lx, lxx, lu, g, g_terminal = self._derivatives(x, u, reference, ur, centre)
            self._load(A, B, lx, lxx, lu)
            stationarity, p = self._kkt(u)
            violation = max(float(g[1:].max(initial=0.0)), float(self._terminal_excess(g_terminal)), 0.0)
            tick("linearise")
            if not (np.isfinite(stationarity) and np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
                fault = f"non-finite linearisation at iteration {iterations}"
                break
            if stationarity <= cfg.tolerance:
                if violation <= cfg.tolerance or updates >= MAX_MULTIPLIER_UPDATES:
                    break
                # the augmented Lagrangian's inner problem is solved: its multipliers next
                self._update_multipliers(g, g_terminal, violation, violation_before)
                violation_before, updates = violation, updates + 1
                merit = float(self._merit(x[None], u[None], reference, ur, centre)[0][0])
                tick("update")
                continue
            if iterations == cfg.iterations:
                break
            k, K, expected = self._backward(u, reg)
            tick("backward")
            xs, us = self.rollout(x0, x, u, k, K, self.steps)
            merits, tracks, gs, g_terminals = self._merit(xs, us, reference, ur, centre)
            tick("forward")
            iterations += 1
            ok = np.isfinite(merits) & (merits <= merit + 1e-4 * self.steps * min(expected, 0.0))
            if not ok.any():
                if not np.all(np.isfinite(merits)):
                    fault = f"non-finite rollout at iteration {iterations}"
                    break
                reg = max(10 * reg, 1e-8)  # a failed step: closer to gradient descent next time
                continue
            s = int(np.argmax(ok))
            x, u = xs[s].copy(), us[s].copy()
            merit, track, g, g_terminal = float(merits[s]), float(tracks[s]), gs[s], float(g_terminals[s])
            self.u[...], self.K[...] = u, K
            reg = max(reg / 10, cfg.regularisation)
            A = None
            if iterations == cfg.iterations:
                break  # (real-time iteration: the residuals stay those of the last linearisation point)
        if cfg.iterations == 1 and not fault and cfg.tolerance < stationarity <= RTI_UPDATE:
            # real-time iteration: the multipliers move once per replan, from the plan it hands over,
            # when its warm start was nearly stationary (far from it, an update overshoots)
            self._update_multipliers(g, g_terminal, np.inf, np.inf)
            tick("update")
        return self._finish(x0, x, u, centre, track, g, timer, fault, iterations, stationarity,
                            adjoint=p.copy() if (adjoint and p is not None) else None)

    def _update_multipliers(self, g, g_terminal, violation, violation_before) -> None:
        """lambda <- max(0, lambda + mu g); mu grows when the violation did not shrink 4x."""
        self.lam = np.maximum(self.lam + self.mu * g, 0.0)
        self.lam[0] = 0.0
        self.lam_terminal = max(self.lam_terminal + self.mu_terminal * g_terminal, 0.0)
        if np.isfinite(violation_before) and violation > 0.25 * violation_before:
            self.mu = min(self.mu * self.solver.penalty_growth, self.solver.penalty_max)
            self.mu_terminal = min(self.mu_terminal * self.solver.penalty_growth, self.solver.penalty_max)
