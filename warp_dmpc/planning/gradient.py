"""The robust tracking MPC solved by gradient steps (METHOD section 6): Adam on the controls and
the setpoint through the Warp rollout and cost adjoints, with an augmented Lagrangian on the stage
constraints. Its cost is planning/cost.py's, its model planning/prediction.py's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError, check_positive
from warp_dmpc.dynamics.arm import as_float64
from warp_dmpc.nets.update_laws import UpdateLaw, UpdateLawConfig
from warp_dmpc.planning.base import SolveResult, check_stage_steps
from warp_dmpc.planning.cost import CostConfig, RolloutCost, check_constants, check_feasible, setpoint_bounds
from warp_dmpc.planning.prediction import RESIDUALS, ModelRollout, joint_inertia, reference_feedforward, steady_torque
from warp_dmpc.robots.model import RobotModel


@dataclass(frozen=True)
class SolverConfig:
    """The gradient MPC's horizon, step and budget."""

    horizon: int = 30  # N stages
    dt_mpc: float = 0.01  # s per stage: one Euler step of the model, a multiple of the control step
    iterations: int = 10  # fixed budget per solve
    rate_acceleration: float = 1.0  # Adam step on the controls, rad/s^2 (times each joint's
    # inertia diag M(q) at the solve's start: a wrist and a shoulder move alike, as they should)
    rate_setpoint: float = 0.02  # Adam step on the setpoint's joint angles, rad
    residual: str = "linear"  # how f_hat enters the rollout (see prediction.py): linear | frozen | exact
    relinearise: bool = False  # linear: expand f_hat about every iterate (True) or once per solve, about
    # the warm start (False: at 100 Hz the warm start is within a few iterations' steps of the solution)
    multipliers: bool = True  # augmented Lagrangian on the stage constraints: update their multipliers
    # after every solve (the terminal set is a soft penalty of its own, CostConfig.terminal_mu)

    def validate(self, where: str = "solver") -> None:
        if self.horizon < 1 or self.iterations < 1:
            raise ConfigError(f"{where}: horizon and iterations must be >= 1, got {self.horizon}, {self.iterations}")
        check_positive(where, dt_mpc=self.dt_mpc, rate_acceleration=self.rate_acceleration, rate_setpoint=self.rate_setpoint)
        if self.residual not in RESIDUALS:
            raise ConfigError(f"{where}.residual: unknown {self.residual!r}; expected one of {', '.join(RESIDUALS)}")

    def check_steps(self, robot: RobotModel, dt_ctrl: float | None = None, where: str = "solver") -> None:
        """dt_mpc a multiple of the robot's plant step (and of the control step, when given)."""
        check_stage_steps(where, self.dt_mpc, robot, dt_ctrl)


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
        robot = dyn.robot
        solver.validate()
        solver.check_steps(robot, dt_ctrl)
        if constants is not None:
            check_constants(constants, robot, solver.dt_mpc, solver.horizon)
            cost = cost.with_constants(constants)
        cost.validate()
        check_feasible(robot, cost, solver.horizon)
        if net is not None and net.n != robot.n:
            raise ConfigError(f"the learned model is for a {net.n}-joint arm, {robot.name} has {robot.n} joints")
        self.dyn, self.robot, self.n, self.net = dyn, robot, robot.n, net
        self.solver, self.cost_config, self.value_term = solver, cost, value_term
        self.N = self.horizon = solver.horizon
        self.dt_mpc = solver.dt_mpc
        self.model = ModelRollout(dyn, 1, self.N, solver.dt_mpc, net, residual=solver.residual)
        self.cost = RolloutCost(robot, cost, 1, self.N)
        self._setpoint_lo, self._setpoint_hi = setpoint_bounds(robot, cost)
        self._multiplier = self.cost.multiplier.numpy()  # views: the multipliers live in the kernel's arrays
        self._terminal_multiplier = self.cost.terminal_multiplier.numpy()
        self._cost_inputs = self.cost.views()
        self.limit = np.where(np.isfinite(robot.torque_limit), robot.torque_limit * cost.torque_share, 1e9)
        self._eps = 1e-6
        self.reset(robot.home_q)

    def reset(self, q) -> None:
        """Start over from holding q: the steady torque at every stage, the setpoint at q, no
        multipliers."""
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

    def expand_about(self, states) -> None:
        """Nothing to do: the solver expands f_hat itself, about its own warm start."""

    def solve(self, x0, reference, adjoint: bool = False) -> SolveResult:
        """Plan from the measured state x0 [2n] along reference [N+1, 2n] (stage times).
        adjoint: also return dJ/dx_i at the plan (one more backward pass)."""
        clock = time.perf_counter
        start = clock()
        x0 = as_float64("x0", x0, (2 * self.n,))
        reference = as_float64("reference", reference, (self.N + 1, 2 * self.n))
        timing: dict[str, float] = {}
        torque_law, setpoint_law = self._laws
        self.model.sync()  # the network keeps learning between solves (the exact residual's copy)
        linear = self.net is not None and self.solver.residual in ("linear", "frozen")
        if linear and self.plan is None:
            self.plan = reference.copy()
        t = clock()
        # The controls that would follow the reference in the model: the whole first guess, and
        # the new last stage of every warm start (instead of repeating the stage before it).
        feedforward = reference_feedforward(self.dyn, reference, self.solver.dt_mpc, self.net, -self.limit, self.limit)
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
