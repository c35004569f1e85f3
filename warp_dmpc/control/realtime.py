"""The real-time runtime: the cascade with its planner in a process of its own, so the inner loop
returns a torque every control period and never waits for a solve.

The inner loop (this process) asks for a plan one stage ahead: at step k, for step k + hold, from
the state the plan it follows reaches there (the tube MPC plans from the desired state, which the
inner loop knows in advance), so a plan that comes within a stage starts exactly where the last
one was at that step. One request is outstanding at a time; a plan is followed from the first
step it is there for, re-timed to it (the plan's own time, not its arrival, indexes it).

Deadlines, and what answers them, in this order:
1. a plan that comes after the step it starts at is late (counted); meanwhile the inner loop
   follows the previous plan, which covers a horizon (30 stages: 0.3 s on the UR5e);
2. a plan that has run out (no newer one came within its horizon): hold. x_d brakes from the
   plan's last state to rest at `RuntimeConfig.stop_deceleration`, inside the joint ranges, and
   holds there; the inversion's torque is gravity compensation plus f_hat. A plan that comes
   later (requested from the held state) takes over again;
3. a planner that has crashed, or kept a request unanswered for `planner_timeout`: a safe stop,
   latched for the episode: x_d brakes from the measured state, within the joint ranges, and
   holds; the torque is clipped to the limits as always.
The inner loop's own overruns are measured by whoever drives it (sim/realtime.py, a user's loop).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import pickle
import select
import time
import weakref
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from warp_dmpc.control.base import StepInfo
from warp_dmpc.control.cascade import CascadeConfig, CascadeController
from warp_dmpc.control.plan_following import Braking, FollowedPlan, reference_at
from warp_dmpc.control.planner_worker import PAUSE, RESET, STOP, PlanReply, PlanRequest, serve
from warp_dmpc.core.config import ConfigError, check_positive
from warp_dmpc.core.errors import DmpcError
from warp_dmpc.core.reference import JointReference
from warp_dmpc.dynamics.arm import ArmDynamics


@dataclass(frozen=True)
class RuntimeConfig:
    planner_timeout: float = 1.0  # s a request may stay unanswered before the planner is taken as stalled for good
    stop_deceleration: float = 2.0  # rad/s^2 per joint, the hold's and the safe stop's braking (harder only
    # where a joint range would come first)
    start_timeout: float = 300.0  # s the planner process may take to start (a cold Warp cache compiles its kernels)

    def validate(self, where: str = "runtime") -> None:
        check_positive(where, planner_timeout=self.planner_timeout, stop_deceleration=self.stop_deceleration,
                       start_timeout=self.start_timeout)


def _stop_process(process, conn) -> None:
    try:
        conn.send_bytes(STOP)
    except (OSError, ValueError):
        pass
    process.join(timeout=5)
    if process.is_alive():
        process.kill()
        process.join(timeout=5)
    conn.close()


class PlannerProcess:
    """The cascade's planner in a spawned process (`planner_worker.serve`), which dies with this
    one; `send` a request, `poll` for its reply, never blocking."""

    def __init__(self, robot, config: CascadeConfig, dt: float, value_term=None, start_timeout: float = 300.0):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=serve, name="dmpc-planner", daemon=True,
                                   args=(child, robot, config, dt, value_term, os.getpid(), wp.config.log_level))
        self.process.start()
        child.close()
        self._finalizer = weakref.finalize(self, _stop_process, self.process, self._conn)
        if not self._conn.poll(start_timeout):
            self.close()
            raise DmpcError(f"the planner process did not start within {start_timeout:g} s")
        try:
            kind, message = self._conn.recv()
        except EOFError:
            self.close()
            raise DmpcError(f"the planner process ended while starting (exit code {self.process.exitcode})") from None
        if kind == "error":
            self.close()
            raise ConfigError(f"the planner: {message}")
        self.n, self.horizon = robot.n, config.horizon
        self.episode = 0
        self.ended = False  # its pipe closed: the process is gone (a process that ends closes its end)
        # One poll object on the pipe for the episode: Connection.poll builds a selector per call
        # (measured: a third of the hand-over's time, every period)
        self._poller = select.poll()
        self._poller.register(self._conn.fileno(), select.POLLIN)

    def reset(self, reference: JointReference) -> None:
        """A new episode along `reference` (replies to an earlier episode's requests are dropped)."""
        self.episode += 1
        self._send(RESET + pickle.dumps((self.episode, reference)))

    def send(self, request: PlanRequest) -> None:
        self._send(request.pack(self.episode))

    def pause(self, at: int, steps: int) -> None:
        """The planner's reference paused as the controller's (`JointReference.paused`)."""
        self._send(PAUSE + np.array([self.episode, at, steps], dtype=np.float64).tobytes())

    def _send(self, message: bytes) -> None:
        try:
            self._conn.send_bytes(message)
        except (OSError, ValueError):
            self.ended = True

    def poll(self) -> PlanReply | None:
        """This episode's reply, if one has come; a pipe the process closed (it ended) sets `ended`."""
        try:
            while self._poller.poll(0):  # (readable, or hung up: recv then raises EOFError)
                episode, reply = PlanReply.unpack(self._conn.recv_bytes(), self.n, self.horizon)
                if episode == self.episode:
                    return reply
        except (EOFError, OSError):
            self.ended = True
        return None

    @property
    def alive(self) -> bool:
        return not self.ended and self.process.is_alive()

    def kill(self) -> None:
        """End the process at once (a crash, for tests of what the inner loop does then)."""
        self.process.kill()
        self.process.join(timeout=5)

    def close(self) -> None:
        self._finalizer()


@dataclass
class RuntimeStats:
    """What the runtime answered over an episode."""

    latency: list[float] = field(default_factory=list)  # s from each request to its reply
    late_plans: int = 0  # plans that came after the step they start at
    expired_plans: int = 0  # plans that came after their own last stage (dropped)
    previous_plan_steps: int = 0  # steps on the previous plan while a due plan had not come
    hold_steps: int = 0  # steps holding after a plan ran out
    holds: int = 0
    paused_steps: int = 0  # steps the reference was paused by, for the holds (the task's delay)
    stop_steps: int = 0  # steps of a safe stop
    safe_stop: str = ""  # why the safe stop, if there was one

    def summary(self) -> dict:
        lat = np.asarray(self.latency) * 1e3
        return {"plan_latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else math.nan,
                "plan_latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else math.nan,
                "plan_latency_max_ms": float(lat.max()) if len(lat) else math.nan,
                "late_plans": self.late_plans, "expired_plans": self.expired_plans,
                "previous_plan_steps": self.previous_plan_steps, "holds": self.holds, "hold_steps": self.hold_steps,
                "paused_steps": self.paused_steps,
                "stop_steps": self.stop_steps, "safe_stop": self.safe_stop}


class AsyncCascadeController(CascadeController):
    """The cascade (same config, same `reset(reference)` / `step(k, q, qd)` / `summary()`) with its
    planner in a process of its own. `close()` ends that process (also at garbage collection)."""

    def __init__(self, dyn: ArmDynamics, config: CascadeConfig = CascadeConfig(), dt: float | None = None,
                 seed: int = 0, value_term=None, fhat=None, runtime: RuntimeConfig = RuntimeConfig(),
                 clock=time.monotonic):
        """clock: the wall clock the planner's timeout is measured on (seconds)."""
        runtime.validate()
        if config.learned_plan:
            raise ConfigError("controller.learned_plan: a planner in its own process cannot plan with the inner "
                              "loop's f_hat (it learns in this process); plan on the nominal model")
        if config.replan_from != "desired":
            raise ConfigError("controller.replan_from: a planner in its own process plans a stage ahead, from the "
                              "desired state there; 'measured' would make every plan a stage late")
        self.runtime, self.clock = runtime, clock
        self._value_term = value_term
        super().__init__(dyn, config, dt, seed, value_term, fhat)
        self.runtime_stats = RuntimeStats()
        self._stall = 0.0
        self._split = False  # the caller calls after_step once each torque is out

    def _start_planner(self, dyn: ArmDynamics, net, value_term) -> PlannerProcess:
        self.planner = None  # it lives in the other process
        return PlannerProcess(dyn.robot, self.config, self.dt, value_term, self.runtime.start_timeout)

    def reset(self, reference: JointReference) -> None:
        """A new episode; a planner process that ended in the last one is started again."""
        if not self.worker.alive:
            self.worker.close()
            self.worker = self._start_planner(self.dyn, None, self._value_term)
        self._stall = 0.0
        super().reset(reference)
        self.runtime_stats = RuntimeStats()
        self._outstanding: tuple[PlanRequest, float] | None = None
        self._braking: Braking | None = None  # the hold's or the safe stop's x_d, while it lasts
        self._stopped = False
        self._pending: tuple[int, np.ndarray] | None = None  # (k, x) of the step whose after_step is due
        self._pause: tuple[int, int] | None = None  # (at, until): the reference paused at `at` until step `until`
        self._arrived: tuple[PlanReply, FollowedPlan | None] | None = None  # a plan that came before its
        # start step (with its x_d), until then
        self._hold_since: int | None = None  # the step the current hold began at

    def inject_stall(self, seconds: float) -> None:
        """The planner sleeps `seconds` before it answers the next request (tests, `--realtime`)."""
        self._stall = float(seconds)

    def kill_planner(self) -> None:
        """Crash the planner process (tests of the safe stop)."""
        self.worker.kill()

    def close(self) -> None:
        self.worker.close()

    def __enter__(self) -> "AsyncCascadeController":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _desired(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._braking is not None:
            return self._braking.desired(k)
        return self._plan.desired(k)

    def _receive(self, k: int) -> None:
        """Take the reply that came, if one did; follow it from its start step (the first step that
        uses it is k + 1 when the caller calls after_step, else k)."""
        first = k + 1 if self._split else k
        reply = self.worker.poll()
        if reply is not None and self._outstanding is not None:
            sent = self._outstanding[1]
            self._outstanding = None
            rs = self.runtime_stats
            rs.latency.append(self.clock() - sent)
            self.stats.solve_seconds.append(reply.seconds)
            self.stats.payload_mass = reply.payload_mass
            if reply.retime is not None:  # this reference retimed as the planner retimed its own (whatever the plan)
                now, rate, span = reply.retime
                self.reference = self.reference.retimed(reply.step, now, rate, self.hold, span)
            rs.late_plans += first > reply.step
            if reply.plan is not None and first > reply.step + (len(reply.plan) - 1) * self.hold:
                rs.expired_plans += 1
            elif self._braking is not None and reply.step < (self._hold_since or 0):
                rs.expired_plans += 1  # asked for before the hold, along the reference the hold paused
            elif not self._stopped:  # its x_d built now, in the period it came: its start step's has the next request
                self._arrived = (reply, self._followed(reply))
        if self._arrived is not None and first >= self._arrived[0].step:  # its start step has come
            (reply, followed), self._arrived = self._arrived, None
            if self._accept(reply, followed):
                self._braking = self._pause = self._hold_since = None  # a plan again: the hold ends, the task goes on

    def _safe_stop(self, k: int, x: np.ndarray, reason: str) -> None:
        self._stopped = True
        self.runtime_stats.safe_stop = reason
        n = self.n
        if not np.all(np.isfinite(x)):  # brake from what the inner loop was following
            x = np.concatenate(self._desired(k)[:2]) if self._plan is not None else np.concatenate(
                reference_at(self.reference, k)[:2])
        self._braking = Braking.within(k, x[:n], x[n:], self.runtime.stop_deceleration, self.dyn.robot.joint_range,
                                       self.dt)

    def step(self, k: int, q, qd) -> tuple[np.ndarray, StepInfo]:
        """The torque of control step k from the measurement (q, qd): never waits for the planner.
        What this torque does not need (taking a plan that came, asking for the next, watching the
        planner) is done in `after_step()` when the caller calls it once the torque is out, in its
        period's slack; for a caller that does not, here before the torque."""
        if self.reference is None:
            raise ConfigError("AsyncCascadeController.step: call reset(reference) first")
        x = np.concatenate([q, qd])
        if not self._split:
            self._housekeeping(k, x)
        self._pending = (k, x)
        rs = self.runtime_stats
        if not self._stopped and self._plan is not None and self._braking is None and k > self._plan.end_step:
            rs.holds += 1  # the plan ran out: brake from where it ended, then hold
            q_d, qd_d, _ = self._plan.desired(self._plan.end_step)
            self._braking = Braking.within(self._plan.end_step, q_d, qd_d, self.runtime.stop_deceleration,
                                           self.dyn.robot.joint_range, self.dt)
            self._hold_since = k
        if self._stopped:
            rs.stop_steps += 1
        elif self._braking is not None:
            rs.hold_steps += 1
        return self._track(k, q, qd, on_plan=self._plan is not None or self._braking is not None)

    def after_step(self) -> None:
        """The work of the last step that its torque did not wait for; call it once the torque is
        out (from then on, `step` leaves that work to it)."""
        if self._pending is None:
            return
        self._split = True
        k, x = self._pending
        self._pending = None
        self._housekeeping(k, x)

    def _pause_reference(self, until: int) -> None:
        """Pause the reference at the step the hold began (its plan's end) until step `until`: a plan
        asked from the held arm then starts from where the task paused, instead of sprinting after a
        reference that went on without it (measured: after a 0.6 s stall that sprint saturated the
        torques and crossed the speed limits, tests/control/test_realtime.py)."""
        at, paused_until = self._pause if self._pause is not None else (self._plan.end_step, self._plan.end_step)
        if until > paused_until:
            self.reference = self.reference.paused(at, until - paused_until)
            self.worker.pause(at, until - paused_until)
            self.runtime_stats.paused_steps += until - paused_until
        self._pause = (at, max(until, paused_until))

    def _housekeeping(self, k: int, x: np.ndarray) -> None:
        rs = self.runtime_stats
        self._receive(k)
        if self._stopped:
            return
        if self.worker.ended:  # (seen on the pipe by the poll above: no system call per period)
            return self._safe_stop(k, x, "the planner process ended")
        if self._outstanding is not None and self.clock() - self._outstanding[1] > self.runtime.planner_timeout:
            return self._safe_stop(k, x, f"no plan within {self.runtime.planner_timeout:g} s")
        if self._outstanding is None and k >= self._next_replan and np.all(np.isfinite(x)):
            self._next_replan = k + self.hold
            if self._braking is not None:  # holding: the task waits, the next plan takes it up where it paused
                self._pause_reference(k + self.hold)
            request = self._request(k, x, ahead=self.hold if self._plan is not None else 0)
            request.stall, self._stall = self._stall, 0.0
            self.worker.send(request)
            self._outstanding = (request, self.clock())
        elif self._outstanding is not None and k >= self._outstanding[0].step and self._braking is None:
            rs.previous_plan_steps += 1  # the plan for a step that has come has not: the previous one goes on

    def summary(self) -> dict:
        return {**self.stats.summary(), **self.runtime_stats.summary()}
