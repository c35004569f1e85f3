"""The planner's side of the cascade: what it is asked (`PlanRequest`), what it hands back
(`PlanReply`), and `PlannerWorker`, which answers requests with a planner along the episode's
reference. The cascade calls the worker within its own step (simulated time, the default); the
real-time runtime (control/realtime.py) runs it in a process of its own, `serve`, so the inner
loop never waits for a solve. Measured (`dmpc bench control`, docs/results/realtime): a planner
thread in the inner loop's process raised the inner step's p99 2.6-3.2x through Python's GIL, a
process of its own 0.99x.

Between the processes requests and replies travel as flat float64 buffers (a tag byte, then the
numbers): pickling them cost the inner loop about 100 us a replan, the buffers about 10.
"""

from __future__ import annotations

import math
import pickle
import time
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from warp_dmpc.control.plan_following import knot_velocities, reference_at, stage_reference
from warp_dmpc.control.time_scaling import PathRetimer, counted_torque
from warp_dmpc.core.config import ConfigError, multiple_of
from warp_dmpc.core.errors import DmpcError, NonFiniteError
from warp_dmpc.core.processes import die_with_parent
from warp_dmpc.core.reference import JointReference
from warp_dmpc.core.warp_init import init_warp_quietly
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.planning.registry import build_planner

PLAN, RESET, PAUSE, STOP = b"P", b"R", b"H", b"S"  # the messages' tags


@dataclass
class PlanRequest:
    """A plan asked for control step `step`, from `start` [2n] (the planner's state: its speeds in
    the planner's own sense), `speed` [n] the start's instantaneous speed (x_d's knot 0)."""

    step: int
    start: np.ndarray
    speed: np.ndarray
    torque_offset: np.ndarray | None = None  # [n] the inner loop's f_hat compensation (the learned torque budget)
    stall: float = 0.0  # s the planner waits before it solves: an injected stall (tests, `dmpc evaluate --realtime`)
    retime: tuple[float, float, int] | None = None  # the reference retimed from `step` (JointReference.retimed:
    # its rate there, a stage later, the samples computed) as the controller decided (a budget with f_hat on the
    # path); None: as the worker's own time scaling decides, if it has one
    seen: np.ndarray | None = None  # [4n] the means of the inner loop's (q, qd, qdd_d, f_hat) since the last
    # request, over `seen_time` s: the payload budget's sample of what f_hat compensates
    seen_time: float = 0.0
    command: np.ndarray | None = None  # [n] the inner loop's mean torque since the last request (`measured`)

    def pack(self, episode: int) -> bytes:
        n = len(self.speed)

        def filled(a, size):  # (an absent array travels as NaNs)
            return np.full(size, np.nan) if a is None else a

        retime = (np.nan, np.nan, np.nan) if self.retime is None else self.retime
        return PLAN + np.concatenate([[episode, self.step, self.stall, *retime, self.seen_time], self.start,
                                      self.speed, filled(self.torque_offset, n), filled(self.seen, 4 * n),
                                      filled(self.command, n)]).tobytes()

    @classmethod
    def unpack(cls, message: bytes, n: int) -> tuple[int, "PlanRequest"]:
        """(episode, request) of a packed request."""
        v = np.frombuffer(message, dtype=np.float64, offset=1)
        retime = None if np.isnan(v[3]) else (float(v[3]), float(v[4]), int(v[5]))
        at = 7
        arrays = []
        for size in (2 * n, n, n, 4 * n, n):
            arrays.append(v[at: at + size])
            at += size
        start, speed, offset, seen, command = (a if i < 2 or not np.isnan(a).all() else None
                                               for i, a in enumerate(arrays))
        return int(v[0]), cls(int(v[1]), start, speed, offset, float(v[2]), retime, seen, float(v[6]), command)


_FIGURES = ("violation", "terminal_violation", "cost", "iterations", "stationarity", "seconds")


@dataclass
class PlanReply:
    """The answer to the request for `step`: the planned states [N+1, 2n] with x_d's knot speeds
    [N+1, n], and the stage reference [N+1, 2n] it was planned along with its knot speeds; or
    plan None (a fault: the planner restarted, the inner loop keeps its last good plan)."""

    step: int
    plan: np.ndarray | None
    knot_velocity: np.ndarray | None = None
    stages: np.ndarray | None = None
    reference_velocity: np.ndarray | None = None
    violation: float = float("nan")
    terminal_violation: float = float("nan")
    cost: float = float("nan")
    iterations: int = 0
    stationarity: float = float("nan")
    seconds: float = 0.0  # the planner's own time for the request: its time scaling and its solve
    retime: tuple[float, float, int] | None = None  # how the planner retimed its reference before it planned (as
    # the request said, or its own time scaling decided): the controller retimes its own copy the same
    payload_mass: float = float("nan")  # kg, the payload the planner's time scaling identified (nan: none)

    def pack(self, episode: int) -> bytes:
        retime = (np.nan, np.nan, np.nan) if self.retime is None else self.retime
        head = [episode, self.step, self.plan is not None, *(getattr(self, f) for f in _FIGURES), *retime,
                self.payload_mass]
        if self.plan is None:
            return PLAN + np.asarray(head, dtype=np.float64).tobytes()
        return PLAN + np.concatenate([head, self.plan.ravel(), self.knot_velocity.ravel(), self.stages.ravel(),
                                      self.reference_velocity.ravel()]).tobytes()

    @classmethod
    def unpack(cls, message: bytes, n: int, horizon: int) -> tuple[int, "PlanReply"]:
        """(episode, reply) of a packed reply."""
        v = np.frombuffer(message, dtype=np.float64, offset=1)
        head = 3 + len(_FIGURES)
        figures = dict(zip(_FIGURES, v[3:head].tolist()))
        figures["iterations"] = int(figures["iterations"])
        r = v[head: head + 3]
        figures["retime"] = None if np.isnan(r[0]) else (float(r[0]), float(r[1]), int(r[2]))
        figures["payload_mass"] = float(v[head + 3])
        head += 4
        if not v[2]:
            return int(v[0]), cls(int(v[1]), None, **figures)
        sizes = [(horizon + 1, 2 * n), (horizon + 1, n), (horizon + 1, 2 * n), (horizon + 1, n)]
        arrays, at = [], head
        for rows, cols in sizes:
            arrays.append(v[at: at + rows * cols].reshape(rows, cols))
            at += rows * cols
        return int(v[0]), cls(int(v[1]), *arrays, **figures)


class PlannerWorker:
    """Answers plan requests with `planner` (any `planning.base.Planner`) along the reference of
    the episode `reset` began: it retimes that reference where the path needs more torque than the
    limits give (its own time scaling, or as the request says), builds each request's stage
    reference, expands the model about its last good plan shifted to the request's step, and
    restarts the planner on a fault."""

    def __init__(self, planner, config, dt: float, dyn: ArmDynamics):
        """config: the cascade's (its stage, horizon, reading of the plan's speeds and time scaling); dt: the
        control step; dyn: the model the time scaling counts the path's torque with."""
        self.planner, self.config, self.dt = planner, config, dt
        self.hold = multiple_of("controller.dt_mpc", config.dt_mpc, dt, "control step")
        self.reference: JointReference | None = None
        self._last: tuple[int, np.ndarray] | None = None  # (start step, states) of the last good plan
        # the time scaling, unless it needs the inner loop's f_hat (the controller's then: its request says)
        self.retimer = (PathRetimer(dyn, config, dt) if config.time_scaling.enabled and not counted_torque(config)[0]
                        else None)

    def reset(self, reference: JointReference) -> None:
        """A new episode along `reference`, from holding its start: no warm start, no torque offset."""
        self.reference, self._last = reference, None
        if self.retimer is not None:
            self.retimer.reset(reference)
        self.planner.reset(reference.q[0])
        if hasattr(self.planner, "set_torque_offset"):
            self.planner.set_torque_offset(np.zeros(reference.q.shape[1]))

    def solve(self, request: PlanRequest) -> PlanReply:
        if request.stall > 0:
            time.sleep(request.stall)
        clock = time.perf_counter()
        retime = request.retime
        if retime is None and self.retimer is not None:
            retime = self.retimer.decide(self.reference, request.step, request.seen, request.seen_time,
                                         request.command)
        if retime is not None:  # (the reply says how: the controller retimes its own copy the same)
            self.reference = self.reference.retimed(request.step, *retime[:2], self.hold, retime[2])
        reply = self._plan(request)
        reply.seconds, reply.retime = time.perf_counter() - clock, retime
        reply.payload_mass = math.nan if self.retimer is None else self.retimer.payload_mass
        return reply

    def _plan(self, request: PlanRequest) -> PlanReply:
        c, r, k = self.config, self.reference, request.step
        stages = stage_reference(r, k, self.hold, c.horizon, c.dt_mpc, c.euler_velocities)
        planner = self.planner
        if self._last is not None and k - self._last[0] > 2 * self.hold:
            # more than a stage skipped (a stall, faults): the planner's warm start, shifted a stage per
            # solve, no longer lines up with time; a real-time iteration from it was measured to throw
            # the arm about after a 0.6 s stall (tests/control/test_realtime.py). Start over from the request
            self._last = None
            try:
                planner.reset(request.start[: len(request.speed)])
            except ConfigError:  # a start beyond a constraint: from the reference there
                planner.reset(r.q[min(k, len(r.t) - 1)])
        if self._last is None:  # the states the model may be expanded about: the last plan, shifted to the start
            planner.expand_about(np.tile(request.start, (c.horizon + 1, 1)))
        else:
            planner.expand_about(np.vstack([self._last[1][1:], self._last[1][-1:]]))
        if request.torque_offset is not None:
            planner.set_torque_offset(request.torque_offset)
        try:
            result = planner.solve(np.array(request.start), stages)
        except NonFiniteError:  # a plan that overflowed before the solver could flag it: a fault as any
            result = None
        if result is None or result.fault or not np.all(np.isfinite(result.plan)):
            try:  # restart the planner; the inner loop follows the last good plan meanwhile
                planner.reset(r.q[min(k, len(r.t) - 1)])
            except ConfigError:  # a reference beyond a constraint: the planner restarted itself on the fault
                pass
            return PlanReply(k, None)
        plan, euler = result.plan.copy(), c.euler_velocities
        self._last = (k, plan)
        return PlanReply(k, plan, knot_velocities(plan, request.speed, euler), stages,
                         knot_velocities(stages, reference_at(r, k)[1], euler), result.violation,
                         result.terminal_violation, result.cost, result.iterations, result.stationarity)


def serve(conn, robot, config, dt: float, value_term, parent: int, log_level: int) -> None:
    """The planner process's loop (control/realtime.py starts it): builds the cascade's planner on
    its own ArmDynamics of `robot`, says ("ready", None) or ("error", message), then answers RESET
    (an episode's number and reference), PAUSE (the reference paused: episode, at, steps) and PLAN
    (a packed request) messages, the last with a packed reply, until STOP or its pipe closes. On one core: every BLAS and
    torch on one thread, so it never takes the inner loop's."""
    die_with_parent(parent)
    torch.set_num_threads(1)
    threadpool_limits(limits=1)
    init_warp_quietly(log_level)
    try:
        dyn = ArmDynamics(robot)
        worker = PlannerWorker(build_planner(config.planner, dyn, config.cost, config.planner_settings, dt_ctrl=dt,
                                             value_term=value_term), config, dt, dyn)
    except DmpcError as e:
        conn.send(("error", str(e)))
        return
    conn.send(("ready", None))
    n = robot.n
    episode = 0
    while True:
        try:
            message = conn.recv_bytes()
        except (EOFError, OSError):  # the controller is gone
            return
        tag = message[:1]
        if tag == STOP:
            return
        if tag == RESET:
            episode, reference = pickle.loads(message[1:])
            worker.reset(reference)
            continue
        if tag == PAUSE:  # the controller paused its reference (after a hold): the same here
            paused_in, at, steps = np.frombuffer(message, dtype=np.float64, offset=1).astype(int)
            if paused_in == episode:
                worker.reference = worker.reference.paused(at, steps)
            continue
        asked_in, request = PlanRequest.unpack(message, n)
        if asked_in == episode:  # (a request of an episode since reset is dropped)
            conn.send_bytes(worker.solve(request).pack(episode))
