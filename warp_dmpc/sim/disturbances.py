"""What the plant is subjected to and what the model gets wrong: external wrenches on the links
(with their time profiles), payload changes, and the uncertainty of the model's parameters. Plain
configs; sim/plant.py applies them."""

from __future__ import annotations

import dataclasses
import math

from warp_dmpc.core.config import ConfigError, check_finite, check_non_negative, check_positive

PROFILES = ("step", "ramp", "sinusoid", "impulse_train", "noise")


@dataclasses.dataclass(frozen=True)
class WrenchDisturbance:
    """An external wrench on one link (or `"*"`: every link) with a time profile.

    The wrench is s(t) * (force, torque) in the world frame at the link's centre of mass (MuJoCo's
    xfrc_applied). s(t) by profile, zero before `start` and from `end` on:
      step: 1;  ramp: min(1, (t - start) / ramp_time);  sinusoid: sin(2 pi frequency (t - start) + phase);
      impulse_train: 1 during `width` seconds every `period` seconds;
      noise: band-limited noise of unit standard deviation per component (content up to
      `bandwidth` Hz), so `force` and `torque` are per-axis standard deviations.
    """

    link: str
    profile: str = "step"
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N m
    start: float = 0.0  # s
    end: float = math.inf  # s
    ramp_time: float = 1.0  # s, ramp
    frequency: float = 1.0  # Hz, sinusoid
    phase: float = 0.0  # rad, sinusoid
    period: float = 1.0  # s, impulse_train
    width: float = 0.05  # s, impulse_train
    bandwidth: float = 2.0  # Hz, noise

    def validate(self, where: str = "disturbance") -> None:
        if self.profile not in PROFILES:
            raise ConfigError(f"{where}.profile: unknown profile {self.profile!r}; expected one of {', '.join(PROFILES)}")
        check_finite(where, force=self.force, torque=self.torque, start=self.start, phase=self.phase)
        if self.end <= self.start:
            raise ConfigError(f"{where}.end: {self.end} must be after start {self.start}")
        check_positive(where, ramp_time=self.ramp_time, frequency=self.frequency, period=self.period,
                  width=self.width, bandwidth=self.bandwidth)
        if self.profile == "impulse_train" and self.width > self.period:
            raise ConfigError(f"{where}.width: {self.width} s is longer than the period {self.period} s")


@dataclasses.dataclass(frozen=True)
class PayloadChange:
    """From `time` on, the payload on the flange weighs `mass` kg (0: dropped)."""

    time: float
    mass: float


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """What the plant has and the nominal model does not (METHOD section 1)."""

    payload_mass: float = 0.0  # kg on the flange at t = 0
    payload_com: tuple[float, float, float] = (0.0, 0.0, 0.05)  # m, in the flange site's frame
    payload_radius: float = 0.04  # m, the payload is a solid sphere
    payload_changes: tuple[PayloadChange, ...] = ()
    link_mass_scale: float = 1.0  # every link's mass and inertia times this
    link_scales: dict[str, float] = dataclasses.field(default_factory=dict)  # per-link factor on top
    damping_scale: float = 1.0  # joint damping times this
    friction_loss: float = 0.0  # N m of dry friction added to every joint
    friction_scale: float = 1.0  # the model's own friction loss times this
    actuator_gain_error: float = 0.0  # applied torque = (1 + error) * command + offset
    torque_offset: float = 0.0  # N m, a constant actuator bias on every joint
    q_noise_std: float = 0.0  # rad, measurement noise
    qd_noise_std: float = 0.0  # rad/s

    def validate(self, where: str = "uncertainty") -> None:
        check_finite(where, payload_com=self.payload_com, actuator_gain_error=self.actuator_gain_error,
                     torque_offset=self.torque_offset)
        check_non_negative(where, payload_mass=self.payload_mass, friction_loss=self.friction_loss,
                      q_noise_std=self.q_noise_std, qd_noise_std=self.qd_noise_std,
                      damping_scale=self.damping_scale, friction_scale=self.friction_scale)
        check_positive(where, payload_radius=self.payload_radius, link_mass_scale=self.link_mass_scale)
        for link, scale in self.link_scales.items():
            check_positive(f"{where}.link_scales", **{link: scale})
        for i, change in enumerate(self.payload_changes):
            check_non_negative(f"{where}.payload_changes[{i}]", time=change.time, mass=change.mass)
        times = [c.time for c in self.payload_changes]
        if times != sorted(times):
            raise ConfigError(f"{where}.payload_changes: times must increase, got {times}")
        if self.actuator_gain_error <= -1.0:
            raise ConfigError(f"{where}.actuator_gain_error: {self.actuator_gain_error} leaves no torque")
