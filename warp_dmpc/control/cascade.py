"""The paper's full cascade (METHOD sections 5 and 6): a robust tracking MPC replanned every
dt_mpc gives the desired motion x_d and its control u_L; the self-adaptive dynamic inversion runs
every control step, tracks x_d on the real plant, and keeps learning f_hat through its observer.
The MPC plans on the nominal model (default), or with `learned_plan` on the nominal model plus
that same f_hat (the network is shared, not copied).

The MPC plans from the desired state z (tube MPC, Mayne et al. 2005; Koehler et al.): the inner
loop keeps the real state x in a tube around z, which is what the tightening's rho and w_bar
describe, and its feedback (not the MPC's iterations) rejects the disturbances between replans.
When x leaves the tube (||x - z||_P > `reset_radius`, e.g. after an impulse the model cannot
know), z restarts at the measurement. `replan_from = "measured"` always plans from x instead.

Between replans the inner loop tracks the plan stage by stage along cubic Hermite segments
through the planned states (positions and velocities at both ends, plan_following.py), so x_d is
continuous and an on-time replan starts from the plan's own next state; a failed one leaves the
inner loop on the last good plan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from typing import ClassVar

import numpy as np

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion, DynamicInversionConfig
from warp_dmpc.control.base import StepInfo, check_reference_step
from warp_dmpc.control.plan_following import FollowedPlan, reference_at
from warp_dmpc.control.planner_worker import PlannerWorker, PlanReply, PlanRequest
from warp_dmpc.control.time_scaling import PathRetimer, TimeScalingConfig, counted_torque, counts_command
from warp_dmpc.core.config import ConfigError, multiple_of
from warp_dmpc.core.reference import JointReference
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.dynamics.payload import PayloadEstimateConfig
from warp_dmpc.nets.fhat import network_forward
from warp_dmpc.planning.cost import CostConfig, cascade_cost, p_norm, terminal_metric
from warp_dmpc.planning.gradient import SolverConfig
from warp_dmpc.planning.ilqr import GaussNewtonConfig
from warp_dmpc.planning.mppi import MPPIConfig
from warp_dmpc.planning.registry import PLANNERS, TORQUE_BOUND_PLANNERS, build_planner

TORQUE_BUDGETS = ("payload", "learned", "nominal", "learned-bounds")


@dataclass(frozen=True)
class CascadeConfig:
    """MPC planner + adaptive dynamic inversion. `inner.adapt = False` gives the robust MPC
    without adaptation (the inner loop is then nominal computed torque on the plan)."""

    kind: ClassVar[str] = "cascade"

    planner: str = "sqp"  # SQP-RTI (a QP per Gauss-Newton step, planning/sqp.py); "ilqr" (constrained
    # iLQR on the same problem); "gradient" (Adam, the previous design) or "mppi"
    # The tube (rho, w_bar) the planner tightens by: nearly constant from stage 1 on (rho = 0.1), so
    # a plan held at a constraint is a steady state of the receding horizon. A tightening that grows
    # along the horizon (rho = 0.82, the inner loop's own contraction per stage) has each plan rise
    # away from the constraint at every stage while its start stays put: the inner loop follows that
    # phantom speed and settled 4.8 mm through scenario g's table (docs/results/constraints). w_bar =
    # 0.05 keeps g's table and i's ranges (0.01 left 66 steps past i's range); a-f are unchanged
    cost: CostConfig = field(default_factory=cascade_cost)
    gauss_newton: GaussNewtonConfig = field(default_factory=GaussNewtonConfig)  # sqp's and ilqr's settings
    # The plan is the inner loop's x_d: Adam's steps dither its accelerations by about the step
    # size, a ripple the inner loop cannot follow; 10x finer steps than the MPC alone takes tracked
    # 2-6x more precisely on the UR5e's six scenarios (README, the cascade's precision)
    solver: SolverConfig = field(default_factory=lambda: SolverConfig(rate_acceleration=0.1))
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    inner: DynamicInversionConfig = field(default_factory=DynamicInversionConfig)
    learned_plan: bool = False  # plan on nominal + f_hat (the inner loop's, shared); False: on the
    # nominal model, which the inner loop makes the plant follow (measured: the online-learned
    # f_hat is right only near the states it just saw; planning with it over 0.3 s tracked 2-8x
    # worse on scenarios a and b and diverged on d-f; see docs/results/mpc)
    torque_budget: str = "payload"  # payload: the path is slowed (time_scaling) where the torque the inner loop
    # will apply passes a limit, with the payload its f_hat compensation -M f_hat is seen to carry: (m, m c)
    # identified by least squares over the last 0.3 s (dynamics/payload.py), whose torque on the path ahead
    # scales with the rate as the arm's own (its gravity stays, its inertia goes with sigma^2). learned: f_hat
    # itself evaluated on the path ahead at (q, sigma q'): on a periodic path f_hat has learned the payload's
    # inertial torque as a function of the state, which then does not fall with sigma, so holding the path
    # still looked dearer than it is (on the Panda's h over 80 % of the budget in 14 % of the steps, none with
    # the payload), and off the states f_hat was fit on the path was slowed where the arm had the torque.
    # The payload budget also keeps the arm's rated payload in reserve (`payload.reserve`), for a pick it is not
    # told of. Measured with dmpc train's checkpoint (docs/results/deep_value, payload against learned): h
    # saturated in 0 against 1.8-3.3 % of the steps (UR5e; without the reserve 1.1-5.2) and 0 against 13-21 %
    # (Panda; 1.9-8.2), 0.16-0.26 against 0.52-3.0 mm from the path (Panda); the Panda's e 0.019 against 0.064 mm (the
    # inversion alone 0.019); the Panda's i kept in 4 of 4 episodes at N = 10 with V_hat against 3 (16 steps past
    # the range), and at N = 30 in 3 of 4 as with the nominal budget. Its identification costs ~1 ms a replan,
    # beside the planner (PathRetimer: in the planner's process under the real-time runtime).
    # nominal: the nominal model's torque alone (the inner loop saturates where its compensation asks for more).
    # learned-bounds: as learned, and the plan's torque bounds shifted by the compensation (its mean over
    # the last stage, held over the horizon): that held mean chatters with the sign law, and in one
    # diagnostic episode on h (UR5e, from zero) the plans left their constraints and the arm the path
    # (46 % saturation, 259 steps past the speed limits)
    time_scaling: TimeScalingConfig = field(default_factory=TimeScalingConfig)  # the path slowed where its
    # torque would pass a limit (control/time_scaling.py; what it counts: torque_budget)
    payload: PayloadEstimateConfig = field(default_factory=PayloadEstimateConfig)  # the "payload" budget's
    # identification (its window, ridge and reach: raise the reach for a tool whose load sits farther out) and the
    # rated payload it keeps in reserve for a pick it is not told of (reserve, reserve_offset)
    replan_from: str = "desired"  # desired: from z, the inner loop's desired state; measured: from x
    reset_radius: float = 1.0  # ||x - z||_P beyond which z restarts at x (P the cost's terminal metric)
    euler_velocities: bool = True  # the plan's speeds in the semi-implicit Euler model's own sense:
    # qd_{i+1} is the mean speed over step i (q_{i+1} = q_i + h qd_{i+1}), so the stage reference
    # gets the same (position differences), the start is shifted half a step, and x_d's knots are
    # the means of the steps on either side. False: speeds taken as instantaneous

    @property
    def planner_settings(self):
        """The chosen planner's settings (gauss_newton, solver or mppi)."""
        return {"sqp": self.gauss_newton, "ilqr": self.gauss_newton, "gradient": self.solver,
                "mppi": self.mppi}[self.planner]

    @property
    def dt_mpc(self) -> float:
        return self.planner_settings.dt_mpc

    @property
    def horizon(self) -> int:
        return self.planner_settings.horizon

    def validate(self, where: str = "controller") -> None:
        if self.replan_from not in ("desired", "measured"):
            raise ConfigError(f"{where}.replan_from: expected 'desired' or 'measured', got {self.replan_from!r}")
        if not self.reset_radius > 0:
            raise ConfigError(f"{where}.reset_radius: must be positive, got {self.reset_radius}")
        if self.torque_budget not in TORQUE_BUDGETS:
            raise ConfigError(f"{where}.torque_budget: expected one of {', '.join(TORQUE_BUDGETS)}, got "
                              f"{self.torque_budget!r}")
        if self.planner not in PLANNERS:
            raise ConfigError(f"{where}.planner: unknown {self.planner!r}; expected one of {', '.join(PLANNERS)}")
        self.cost.validate(f"{where}.cost")
        self.solver.validate(f"{where}.solver")
        self.gauss_newton.validate(f"{where}.gauss_newton")
        self.mppi.validate(f"{where}.mppi")
        self.inner.validate(f"{where}.inner")
        self.time_scaling.validate(f"{where}.time_scaling")
        self.payload.validate(f"{where}.payload")
        if self.inner.network.mode != "residual":
            raise ConfigError(f"{where}.inner.network.mode: the MPC plans with a residual f_hat; got "
                              f"{self.inner.network.mode!r}")


@dataclass
class CascadeStats:
    """What the planner did over a run: one entry per replan."""

    solve_seconds: list[float] = field(default_factory=list)  # each replan's whole time, failed ones too
    violation: list[float] = field(default_factory=list)  # largest tightened stage-constraint value of each plan
    terminal_violation: list[float] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)  # the solver's steps per replan
    stationarity: list[float] = field(default_factory=list)  # relative KKT stationarity (nan: not measured)
    tube: list[float] = field(default_factory=list)  # ||x - z||_P at each on-time replan: how far the
    # inner loop let the arm stray from the plan it followed (what the tightening's rho and w_bar bound)
    resets: int = 0  # replans from the measurement because it left the tube
    faults: int = 0  # solves that stopped on a non-finite value (the previous plan went on)
    payload_mass: float = float("nan")  # kg, the payload the "payload" torque budget identified last

    def summary(self) -> dict[str, float]:
        s = np.asarray(self.solve_seconds)
        if len(s) == 0:
            return {"replans": 0}
        return {
            "replans": len(s),
            "solve_p50_ms": float(np.percentile(s, 50) * 1e3),
            "solve_p99_ms": float(np.percentile(s, 99) * 1e3),
            "plans_violating": int(np.sum(np.asarray(self.violation) > 1e-9)),
            "worst_plan_violation": float(np.max(self.violation)) if self.violation else float("nan"),
            # the terminal set is a soft penalty: how often a plan's end lay outside it
            "plans_outside_terminal_set": int(np.sum(np.asarray(self.terminal_violation) > 1e-9)),
            "worst_terminal_violation": float(np.max(self.terminal_violation)) if self.terminal_violation else float("nan"),
            "iterations_mean": float(np.mean(self.iterations)) if self.iterations else float("nan"),
            # the KKT residual at each replan's warm start (its linearisation point), before the step it hands over
            "warm_start_stationarity_p50": (float(np.nanpercentile(self.stationarity, 50))
                                 if np.isfinite(self.stationarity).any() else float("nan")),
            "tube_p50": float(np.percentile(self.tube, 50)) if self.tube else float("nan"),
            "tube_max": float(np.max(self.tube)) if self.tube else float("nan"),
            "tube_resets": self.resets,
            "solver_faults": self.faults,
            "payload_kg": self.payload_mass,
        }


class CascadeController:
    """Call `reset(reference)` once per episode, then `step(k, q, qd)` at every control step k."""

    def __init__(self, dyn: ArmDynamics, config: CascadeConfig = CascadeConfig(), dt: float | None = None,
                 seed: int = 0, value_term=None, fhat=None):
        """value_term: a trained V_hat term for the gradient planner; fhat: a trained f_hat for the
        inner loop to start from."""
        config.validate()
        robot = dyn.robot
        self.dt = robot.timestep if dt is None else float(dt)
        self.hold = multiple_of("controller.dt_mpc", config.dt_mpc, self.dt, "control step")
        self.dyn, self.config, self.n = dyn, config, robot.n
        self.inner = AdaptiveDynamicInversion(dyn, config.inner, dt=self.dt, seed=seed, fhat=fhat)
        net = self.inner.net if (config.learned_plan and config.inner.adapt) else None
        self.worker = self._start_planner(dyn, net, value_term)
        self.reference: JointReference | None = None
        self.stats = CascadeStats()
        # f_hat's compensation in the budget: with an inner loop that learns, on a plan without f_hat in its
        # model; in the plan's own torque bounds only on a planner with hard ones
        self._learned_scaling, self._payload_counted = counted_torque(config)
        self._learned_budget = (config.torque_budget == "learned-bounds" and self._learned_scaling
                                and config.planner in TORQUE_BOUND_PLANNERS)
        # the time scaling runs beside the planner (the worker's), unless it evaluates f_hat on the path: here then
        self._retimer = (PathRetimer(dyn, config, self.dt, learned=partial(network_forward, self.inner.net))
                         if self._learned_scaling and config.time_scaling.enabled else None)
        self._counts_command = counts_command(config)

    def _start_planner(self, dyn: ArmDynamics, net, value_term):
        """What answers the plan requests: here a worker called within `step` (simulated time)."""
        c = self.config
        self.planner = build_planner(c.planner, dyn, c.cost, c.planner_settings, net=net, dt_ctrl=self.dt,
                                     value_term=value_term)
        return PlannerWorker(self.planner, c, self.dt, dyn)

    def reset(self, reference: JointReference) -> None:
        """A new episode along `reference` (at the control step): planner and observer restart,
        the network keeps what it learned."""
        self.reference = check_reference_step(reference, self.dt)
        self.worker.reset(reference)
        self.inner.reset()
        self.stats = CascadeStats()
        self._plan: FollowedPlan | None = None  # the last good plan
        self._next_replan = 0
        self._f_hat_sum, self._f_hat_steps = np.zeros(self.n), 0  # the inner loop's f_hat since the last replan
        self._command_sum, self._command_steps = np.zeros(self.n), 0  # the inner loop's torque since then
        self._seen = np.zeros(4 * self.n)  # sums since the last request of q, qd, qdd_d and f_hat: the payload's data
        self._seen_steps = 0
        if self._retimer is not None:
            self._retimer.reset(self.reference)

    def _tube_distance(self, d: np.ndarray) -> float:
        return float(p_norm(d, terminal_metric(self.config.cost)))

    def _request(self, k: int, x: np.ndarray, ahead: int = 0) -> PlanRequest:
        """What the planner is asked at control step k from the measurement x: a plan that starts
        `ahead` steps later (a planner in its own process plans for the step its plan will be
        needed at, from the followed plan's state there) or, when x has left the tube or there is
        no plan to follow yet, one from x itself at step k."""
        st = self.stats
        start, step = x, k
        r = self.reference
        accel = r.qdd[min(k, len(r.t) - 1)]
        if self._plan is not None and self.config.replan_from == "desired":
            here = self._desired(k)
            distance = self._tube_distance(x - np.concatenate(here[:2]))
            st.tube.append(distance)
            q_d, qd_d, qdd_d = self._desired(k + ahead) if ahead else here
            if distance <= self.config.reset_radius:
                start, accel, step = np.concatenate([q_d, qd_d]), qdd_d, k + ahead  # the plan's own state there
            else:
                st.resets += 1
                if ahead:  # from where the inner loop will have brought the arm by the plan's step: a plan
                    # from x itself would come `ahead` steps stale, and each one pulled x_d away from the
                    # arm again (measured: a run of resets, 40-60 % saturation, on the wall clock)
                    e, e_dot, e_ddot = self._error_after(x[: self.n] - here[0], x[self.n:] - here[1], ahead * self.dt)
                    start, accel, step = np.concatenate([q_d + e, qd_d + e_dot]), qdd_d + e_ddot, k + ahead
        speed = start[self.n:].copy()  # x_d's knot 0: the start's own (instantaneous) speed
        if self.config.euler_velocities:  # the model's speed at the start: the mean over the step before
            start = np.concatenate([start[: self.n], speed - 0.5 * self.config.dt_mpc * accel])
        offset = None
        if self._learned_budget and self._f_hat_steps:  # the torque the inner loop adds for f_hat, held over
            # the horizon: its mean over the last stage (the sign law's estimate chatters step to step)
            mass = self.dyn.mass_matrix(start[None, : self.n])[0]
            offset = -mass @ (self._f_hat_sum / self._f_hat_steps)
            self._f_hat_sum[:], self._f_hat_steps = 0.0, 0
        request = PlanRequest(step, start, speed, offset, **self._stage_means())
        if self._retimer is not None:  # (a budget with f_hat on the path: decided here, where f_hat is)
            request.retime = self._retimer.decide(self.reference, step, request.seen, request.seen_time,
                                                  request.command)
            request.seen = request.command = None
        return request

    def _stage_means(self) -> dict:
        """What the time scaling reads of the inner loop since the last request (PlanRequest's seen, seen_time
        and command: the means, over which the sign law's chatter averages out), the sums restarted."""
        means = {}
        if self._seen_steps:
            means["seen"], means["seen_time"] = self._seen / self._seen_steps, self._seen_steps * self.dt
            self._seen[:], self._seen_steps = 0.0, 0
        if self._command_steps:
            means["command"] = self._command_sum / self._command_steps
            self._command_sum[:], self._command_steps = 0.0, 0
        return means

    @property
    def retimer(self) -> PathRetimer | None:
        """The time scaling, where it runs in this process: the worker's in simulated time, or this controller's
        for a budget with f_hat on the path (None: in a planner process of its own, or off)."""
        return self._retimer or getattr(self.worker, "retimer", None)

    def _desired(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, qdd_d) the inner loop is to follow at step k."""
        return self._plan.desired(k)

    def _error_after(self, e: np.ndarray, e_dot: np.ndarray, t: float):
        """The tracking error (e, e_dot, e_ddot) t seconds on under the inner loop's own error dynamics,
        e_ddot = -(lam + gamma) e_dot - lam gamma e (its f_hat compensating the model error)."""
        lam, gamma = self.config.inner.lam, self.config.inner.gamma
        a = np.array([[0.0, 1.0], [-lam * gamma, -(lam + gamma)]])
        m = 10  # exp(a t) by scaling and squaring a Taylor series (a 2 x 2 matrix)
        h = a * (t / 2**m)
        phi, term = np.eye(2), np.eye(2)
        for i in range(1, 12):
            term = term @ h / i
            phi = phi + term
        for _ in range(m):
            phi = phi @ phi
        e1, e1_dot = phi[0, 0] * e + phi[0, 1] * e_dot, phi[1, 0] * e + phi[1, 1] * e_dot
        return e1, e1_dot, -(lam + gamma) * e1_dot - lam * gamma * e1

    def _followed(self, reply: PlanReply) -> FollowedPlan | None:
        """The x_d of a reply's plan along the current reference (None: a fault, no plan)."""
        if reply.plan is None:
            return None
        return FollowedPlan(reply.step, reply.plan, reply.knot_velocity, self.dt, self.config.dt_mpc,
                            reference=self.reference, reference_states=reply.stages,
                            reference_velocity=reply.reference_velocity, euler=self.config.euler_velocities)

    def _accept(self, reply: PlanReply, followed: FollowedPlan | None = None) -> bool:
        """Follow the plan of `reply` from its start step on, or (a fault) keep the last good plan.
        followed: its x_d, built beforehand along the current reference (`_followed`)."""
        st = self.stats
        if reply.plan is None:
            st.faults += 1
            return False
        st.violation.append(reply.violation)
        st.terminal_violation.append(reply.terminal_violation)
        st.cost.append(reply.cost)
        st.iterations.append(reply.iterations)
        st.stationarity.append(reply.stationarity)
        self._plan = followed if followed is not None and followed.reference is self.reference else self._followed(reply)
        return True

    def _replan(self, k: int, x: np.ndarray) -> None:
        clock = time.perf_counter()
        self._next_replan = k + self.hold  # whatever happens, the next try is a stage later
        request = self._request(k, x)
        reply = self.worker.solve(request)
        self.reference = self.worker.reference  # (retimed as the reply says: the same object, made once)
        self.stats.solve_seconds.append(time.perf_counter() - clock)
        self.stats.payload_mass = reply.payload_mass
        self._accept(reply)

    def step(self, k: int, q, qd) -> tuple[np.ndarray, StepInfo]:
        """The torque of control step k from the measurement (q, qd)."""
        if self.reference is None:
            raise ConfigError("CascadeController.step: call reset(reference) first")
        x = np.concatenate([q, qd])
        if k >= self._next_replan and np.all(np.isfinite(x)):
            self._replan(k, x)
        # no plan yet (no finite measurement, or a failed first solve): the reference itself
        return self._track(k, q, qd, on_plan=self._plan is not None)

    def _track(self, k: int, q, qd, on_plan: bool) -> tuple[np.ndarray, StepInfo]:
        """The inversion's torque towards x_d at step k, or the reference's point; f_hat's
        compensation summed for the learned torque budget."""
        desired = self._desired(k) if on_plan else reference_at(self.reference, k)
        out = self.inner.track(q, qd, *desired)
        if self._learned_budget:
            self._f_hat_sum += self.inner.compensation
            self._f_hat_steps += 1
        if self._payload_counted:
            sample = np.concatenate([q, qd, desired[2], self.inner.f_hat])
            if np.isfinite(sample).all():  # (a lost measurement is no sample of the payload)
                self._seen += sample
                self._seen_steps += 1
        if self._counts_command and self.inner.command is not None:
            self._command_sum += self.inner.command  # (only `measured` reads it)
            self._command_steps += 1
        return out

    def summary(self) -> dict:
        return self.stats.summary()
