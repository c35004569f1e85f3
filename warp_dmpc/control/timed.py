"""A controller driven by time stamps, for a user's own robot loop: `step(t, q, qd) -> tau` each
control period, as a torque-controlled driver delivers its measurements (libfranka at 1 ms, a UR
e-series through RTDE at 2 ms).

    ctrl = TimedController(build_controller(dyn, config, dt=0.001, asynchronous=True), dt=0.001)
    ctrl.reset(reference, t0=driver.time())
    while running:
        t, q, qd = driver.read()
        driver.write(ctrl.step(t, q, qd))
        ctrl.after_step()  # the planner's hand-over, in the period's slack (optional)

A time stamp is mapped to the nearest control step k = round((t - t0) / dt) of the reference; a
stamp within `tolerance` periods of it is taken as that step (a driver's clock jitters). A step
that skips periods is counted in `missed` (the controller then goes on from the step it is given),
a stamp that is not later than the last one, or far from any step, is refused. Past the
reference's end the last point is held. With `asynchronous=True` a cascade's planner runs in a
process of its own and no step waits for it (control/realtime.py); without, every tenth step
replans within the step.
"""

from __future__ import annotations

import math

import numpy as np

from warp_dmpc.control.base import Controller
from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.reference import JointReference


class TimedController:
    """`step(t, q, qd)` over any controller's `step(k, q, qd)` on the grid t0 + k dt."""

    def __init__(self, controller: Controller, dt: float, tolerance: float = 0.25):
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(f"dt: must be a positive number of seconds, got {dt}")
        if not 0 < tolerance < 0.5:
            raise ConfigError(f"tolerance: must be between 0 and 0.5 control periods, got {tolerance}")
        self.controller, self.dt, self.tolerance = controller, float(dt), float(tolerance)
        self.t0: float | None = None
        self.k = -1
        self.steps = 0
        self.missed = 0  # control periods that passed without a step
        self.held = 0  # steps past the reference's end (its last point held)

    def reset(self, reference: JointReference, t0: float = 0.0) -> None:
        """A new run along `reference` (on the grid of `dt`), starting at time `t0` (s)."""
        self.controller.reset(reference)
        self.last = reference.steps - 1
        self.t0, self.k, self.steps, self.missed, self.held = float(t0), -1, 0, 0, 0

    def step(self, t: float, q, qd) -> np.ndarray:
        """The torque for the measurement (q, qd) taken at time t (s)."""
        if self.t0 is None:
            raise ConfigError("TimedController.step: call reset(reference, t0) first")
        if not math.isfinite(t):
            raise ConfigError(f"step: time {t} is not finite")
        periods = (t - self.t0) / self.dt
        k = int(round(periods))
        if abs(periods - k) > self.tolerance:
            raise ConfigError(f"step: t = {t} s is {abs(periods - k):.2f} periods from the control step at "
                              f"{self.t0 + k * self.dt} s (tolerance {self.tolerance})")
        if k <= self.k:
            raise ConfigError(f"step: t = {t} s is not after the last step's ({self.t0 + self.k * self.dt} s)")
        self.missed += k - self.k - 1 if self.k >= 0 else k
        self.k, self.steps = k, self.steps + 1
        if k > self.last:
            self.held += 1
        tau, _ = self.controller.step(min(k, self.last), q, qd)
        return tau

    def after_step(self) -> None:
        """The work of the last step its torque did not wait for (a real-time cascade's plan
        hand-over); call it once the torque is written. Nothing for other controllers."""
        after = getattr(self.controller, "after_step", None)
        if after is not None:
            after()
