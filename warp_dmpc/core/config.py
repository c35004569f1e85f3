"""Configs are data: frozen dataclasses, one per concern, that round-trip through TOML.

`from_dict(cls, data)` builds a config from plain data (as read from TOML) and checks every key and
type, naming the path of a bad value (`disturbances[1].profile`); each config's `validate()` checks
the values. `to_dict(cfg)` gives plain data back, `load_toml` / `dump_toml` read and write files.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

import tomli_w

from warp_dmpc.core.errors import DmpcError


class ConfigError(DmpcError):
    """A config value, key or file that is wrong, with the path of the offending value."""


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


def check_finite(where: str, **values) -> None:
    for name, value in values.items():
        for v in value if isinstance(value, tuple) else (value,):
            if not math.isfinite(v):
                raise ConfigError(f"{where}.{name}: {value} is not finite")


def check_positive(where: str, **values) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{where}.{name}: must be positive, got {value}")


def check_non_negative(where: str, **values) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"{where}.{name}: must be >= 0, got {value}")


# ---- plain data <-> dataclasses ---------------------------------------------------------------


def multiple_of(where: str, value: float, step: float, step_name: str) -> int:
    """value / step when it is a whole number >= 1 (a stage of control steps, a control step of
    plant steps), else a ConfigError naming both."""
    ratio = value / step
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"{where}: {value} s is not a multiple of the {step_name} {step} s")
    return int(round(ratio))


def to_dict(cfg: Any) -> Any:
    """Plain data (dicts, lists, numbers, strings) of a config, infinities as the string "inf"."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (tuple, list)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, float) and math.isinf(cfg):
        return "inf" if cfg > 0 else "-inf"
    return cfg


def from_dict(cls: type, data: Any, where: str = "") -> Any:
    """Build `cls` from plain data, checking keys and types; errors name the value's path."""
    hints = typing.get_type_hints(cls)
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a table, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ConfigError(f"{_join(where, key)}: unknown key; expected one of {', '.join(sorted(names))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name], _join(where, f.name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{_join(where, f.name)}: missing")
    return cls(**kwargs)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _convert(hint: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(arg, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return {str(k): _convert(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if hint is float:
        if isinstance(value, str) and value in ("inf", "-inf"):
            return float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config type {hint}")


def load_toml(path: str | Path) -> dict:
    """Plain data of a TOML file. Raises ConfigError for a missing or malformed file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def dumps_toml(data: dict) -> str:
    return tomli_w.dumps(data)


def dump_toml(data: dict, path: str | Path) -> None:
    Path(path).write_text(dumps_toml(data))
