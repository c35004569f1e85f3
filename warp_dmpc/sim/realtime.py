"""The closed loop paced by the wall clock (`dmpc evaluate --realtime`): the plant advances one
control period per period of real time, and the controller must return its torque within the
period it was asked in, as on a robot.

Each period k starts at t0 + k T on the wall clock; the controller wakes `jitter` late at most
(uniform, seeded), gets the measurement `sensor_latency` old, and its torque reaches the motors
`actuator_latency` later, through a first-order servo of time constant `servo_delay`. A torque not
ready by the period's end is a missed deadline: the plant goes on with the last torque it had and
the late one acts in the next period, unless that period's own torque is on time. A period whose step began more than a quarter period
late (the plant's own computation, MuJoCo's, or the OS) is counted too (`late_starts`): most missed
deadlines on a shared machine are those, not the step's own time.

Latencies are whole plant steps; the plant is stepped at its own step, so a 2 ms control period
on the 1 ms plant applies each torque over two plant steps.
"""

from __future__ import annotations

import gc
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from warp_dmpc.control.base import Controller
from warp_dmpc.core.config import ConfigError, check_non_negative, multiple_of
from warp_dmpc.core.reference import JointReference
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.episode import EpisodeSpec, episode_fields, finish_record, scenario_controller
from warp_dmpc.sim.plant import Plant


@dataclass(frozen=True)
class RealtimeConfig:
    """The wall-clock loop's timing (all in seconds)."""

    sensor_latency: float = 0.0  # the measurement's age when the controller gets it
    actuator_latency: float = 0.0  # from the torque's return to the motors applying it
    jitter: float = 0.0  # each period's wake-up is late by up to this (uniform)
    servo_delay: float = 0.0  # the actuators' first-order time constant (0: none)
    stall_at: float = 0.0  # when an injected planner stall begins (with `stall` > 0)
    stall: float = 0.0  # how long the planner then stalls

    def validate(self, period: float, plant_step: float, plan_length: float | None = None,
                 where: str = "realtime") -> None:
        """Refused: a negative or non-finite value, a latency that is no whole number of plant
        steps or not shorter than the plan (`plan_length`: a planner's horizon, s), a period that
        is no multiple of the plant step, a jitter of a period or more."""
        values = {"sensor_latency": self.sensor_latency, "actuator_latency": self.actuator_latency,
                  "jitter": self.jitter, "servo_delay": self.servo_delay, "stall_at": self.stall_at,
                  "stall": self.stall}
        check_non_negative(where, **values)
        multiple_of("control period", period, plant_step, "plant step")
        for name in ("sensor_latency", "actuator_latency"):
            if values[name] > 0:
                multiple_of(f"{where}.{name}", values[name], plant_step, "plant step")
            if plan_length is not None and values[name] >= plan_length:
                raise ConfigError(f"{where}.{name}: {values[name]:g} s is not shorter than the plan "
                                  f"({plan_length:g} s): no plan would still hold when it acts")
        if self.jitter >= period:
            raise ConfigError(f"{where}.jitter: {self.jitter:g} s is not less than the control period {period:g} s")


def _spin_until(deadline: float) -> None:
    """Wait for `deadline` (perf_counter seconds) by spinning on the clock: the OS's sleep wakes up
    to a millisecond late on this machine, which a 1 ms period cannot absorb (the loop's core is
    its own; the planner has another). Sleeps only while more than 5 ms remain."""
    while True:
        left = deadline - time.perf_counter()
        if left <= 0:
            return
        if left > 5e-3:
            time.sleep(left - 5e-3)


def run_realtime_episode(robot: RobotModel, dyn: ArmDynamics, reference: JointReference, spec: EpisodeSpec,
                         timing: RealtimeConfig = RealtimeConfig(), controller: Controller | None = None
                         ) -> tuple[dict[str, np.ndarray], dict]:
    """One episode in wall-clock time: (its record, as `run_episode`'s, and its deadline figures).
    `controller`: one already built, else the spec's with its planner in its own process."""
    scenario, period, plant_step = spec.scenario, spec.dt_ctrl, robot.timestep
    seeds = np.random.SeedSequence(spec.seed).spawn(3)  # the first two as run_episode's: the same plant, controller
    own = controller is None
    if own:
        controller = scenario_controller(dyn, spec.controller, scenario, period, int(seeds[1].generate_state(1)[0]),
                                         asynchronous=True)
    try:
        plan_length = getattr(getattr(controller, "config", None), "horizon", None)
        plan_length = plan_length * controller.config.dt_mpc if plan_length else None
        timing.validate(period, plant_step, plan_length)
        return _run(robot, dyn, reference, spec, timing, controller, seeds)
    finally:
        if own and hasattr(controller, "close"):
            controller.close()


def _run(robot, dyn, reference, spec, timing: RealtimeConfig, controller, seeds) -> tuple[dict, dict]:
    scenario, period, plant_step = spec.scenario, spec.dt_ctrl, robot.timestep
    steps, n = reference.steps, robot.n
    sub = int(round(period / plant_step))
    plant = Plant(robot, scenario.uncertainty, scenario.disturbances, plant_step,
                  seed=int(seeds[0].generate_state(1)[0]))
    plant.reset(reference.q[0], reference.qd[0])
    wrench = plant.schedule(steps * sub).reshape(steps, sub, n, 6).mean(axis=1)
    jitter = np.random.default_rng(seeds[2]).uniform(0.0, timing.jitter, steps)
    sensor_delay = int(round(timing.sensor_latency / plant_step))
    actuator_delay = int(round(timing.actuator_latency / plant_step))
    servo = None if timing.servo_delay == 0 else plant_step / (timing.servo_delay + plant_step)
    stall_step = int(round(timing.stall_at / period)) if timing.stall > 0 else -1
    controller.reset(reference)

    rec = {name: np.zeros((steps, *shape)) for name, shape in episode_fields(n).items()}
    compute, housekeeping = np.zeros(steps), np.zeros(steps)
    after_step = getattr(controller, "after_step", None)
    missed = np.zeros(steps, dtype=bool)
    late_starts = 0
    measured = deque(maxlen=sensor_delay + 1)  # the last sensor_delay + 1 plant steps' measurements
    commands: deque = deque()  # torques on their way to the motors, one per plant step
    held = servo_tau = None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    blas = threadpool_limits(limits=1)  # one core for the loop; the planner's process has the other
    gc.collect()
    gc.disable()  # a collection is a pause of milliseconds; the loop's arrays hold no cycles
    try:
        t0 = time.perf_counter() + 0.01
        measured.append(plant.measure())
        for k in range(steps):
            tick = t0 + k * period
            woke = time.perf_counter()
            if woke > tick + 0.25 * period:
                late_starts += 1  # the plant's own steps, or the OS, made this period start late
                if woke > tick + period:  # a whole period behind: the schedule restarts from now
                    t0, tick = t0 + woke - tick, woke
            _spin_until(tick + jitter[k])
            if k == stall_step and hasattr(controller, "inject_stall"):
                controller.inject_stall(timing.stall)
            rec["q"][k], rec["qd"][k] = plant.q, plant.qd
            q_m, qd_m = measured[0]
            rec["q_meas"][k], rec["qd_meas"][k] = q_m, qd_m
            rec["payload_mass"][k] = plant.payload_mass
            start = time.perf_counter()
            tau, info = controller.step(k, q_m, qd_m)
            done = time.perf_counter()
            if after_step is not None:  # the controller's work that the torque did not wait for
                after_step()
                housekeeping[k] = time.perf_counter() - done
            compute[k] = done - start
            missed[k] = done - tick > period  # its period was over before the torque was
            rec["fault"][k] = bool(info.fault)
            rec["tau"][k] = tau
            if held is None or not missed[k]:
                apply, held = tau, tau
            else:  # this period keeps the last torque; the late one acts from the next
                apply, held = held, tau
            qdd = np.zeros(n)
            for _ in range(sub):
                commands.append(apply)
                command = commands.popleft() if len(commands) > actuator_delay else commands[0]
                if servo is None or servo_tau is None:
                    servo_tau = command.copy()
                else:  # the actuators' first-order lag
                    servo_tau = servo_tau + servo * (command - servo_tau)
                tau_applied, qdd_j = plant.step(servo_tau)
                qdd += qdd_j / sub
                measured.append(plant.measure())
            rec["tau_applied"][k], rec["qdd"][k] = tau_applied, qdd
    finally:
        gc.enable()
        blas.restore_original_limits()
        torch.set_num_threads(threads)
    us = compute * 1e6
    deadlines = {"period_ms": period * 1e3, "periods": steps, "missed_deadlines": int(missed.sum()),
                 "missed_steps": np.flatnonzero(missed).tolist(),
                 "step_p50_us": float(np.percentile(us, 50)), "step_p99_us": float(np.percentile(us, 99)),
                 "step_max_us": float(us.max()), "after_step_p99_us": float(np.percentile(housekeeping, 99) * 1e6),
                 "late_starts": late_starts,
                 "sensor_latency_ms": timing.sensor_latency * 1e3, "actuator_latency_ms": timing.actuator_latency * 1e3,
                 "jitter_ms": timing.jitter * 1e3, "servo_delay_ms": timing.servo_delay * 1e3,
                 "stall_ms": timing.stall * 1e3}
    return finish_record(rec, robot, dyn, reference, wrench), deadlines
