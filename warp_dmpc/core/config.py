"""Configs are data: frozen dataclasses, one per concern, that round-trip through TOML.

`from_dict(cls, data)` builds a config from plain data (as read from TOML) and checks every key and
type, naming the path of a bad value (`disturbances[1].profile`); each config's `validate(where)`
checks the values, `where` naming the config in its errors. `to_dict(cfg)` gives plain data back,
`load_toml` / `dump_toml` read and write files.

Tagged unions: a config class with a class attribute `kind` (e.g. `kind = "cascade"`) writes it as
its first key, and a field typed as a union of such classes reads the member its table's `kind`
names, so an error names that member's keys. A table without `kind` (data written before the tags)
is read as the one member whose keys it fits.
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


def available_memory() -> int | None:
    """Bytes of memory the kernel could give now (MemAvailable), or None where it does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_fits(where: str, nbytes: float, what: str) -> None:
    """Refuse a size whose arrays (about `nbytes`, estimated by the caller) would take more than half of
    the memory free now, before any work: one line with the estimate, not a MemoryError later."""
    free = available_memory()
    if free is not None and nbytes > 0.5 * free:
        raise ConfigError(f"{where}: {what} need about {nbytes / 2**30:.3g} GiB of memory, more than half of the "
                          f"{free / 2**30:.3g} GiB free")


def multiple_of(where: str, value: float, step: float, step_name: str) -> int:
    """value / step when it is a whole number >= 1 (a stage of control steps, a control step of
    plant steps), else a ConfigError naming both."""
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{where}: expected a positive number of seconds, got {value}")
    ratio = value / step
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"{where}: {value} s is not a multiple of the {step_name} {step} s")
    return int(round(ratio))


def kind_of(cls: type) -> str | None:
    """The tag of a config class in a union, or None."""
    kind = getattr(cls, "kind", None)
    return kind if isinstance(kind, str) and "kind" not in {f.name for f in dataclasses.fields(cls)} else None


def to_dict(cfg: Any) -> Any:
    """Plain data (dicts, lists, numbers, strings) of a config, infinities as the string "inf"."""
    if dataclasses.is_dataclass(cfg):
        tag = kind_of(type(cfg))
        data = {"kind": tag} if tag else {}
        # a field left at its default None is left out (TOML has no null; from_dict restores the default)
        data.update({f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)
                     if not (getattr(cfg, f.name) is None and f.default is None)})
        return data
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
    tag = kind_of(cls)
    if tag is not None and "kind" in data:
        if data["kind"] != tag:
            raise ConfigError(f"{join_key(where, 'kind')}: expected {tag!r}, got {data['kind']!r}")
        data = {k: v for k, v in data.items() if k != "kind"}
    for key in data:
        if key not in names:
            raise ConfigError(f"{join_key(where, key)}: unknown key; expected one of {', '.join(sorted(names))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name], join_key(where, f.name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{join_key(where, f.name)}: missing")
    return cls(**kwargs)


def join_key(where: str, key: str) -> str:
    """The dotted path of `key` inside `where` (just `key` at the top)."""
    return f"{where}.{key}" if where else key


def _convert(hint: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:  # plain data checked by its owner (e.g. controller tables, by the registry)
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        members = [a for a in args if a is not type(None)]
        tagged = {kind_of(a): a for a in members if dataclasses.is_dataclass(a) and kind_of(a)}
        if tagged and len(tagged) == len(members):
            return _convert_tagged(tagged, value, where)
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


def _convert_tagged(members: dict[str, type], value: Any, where: str) -> Any:
    """A table of the union member its `kind` names (or, untagged, the one its keys fit)."""
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a table, got {value!r}")
    kinds = ", ".join(repr(k) for k in members)
    if "kind" in value:
        if value["kind"] not in members:
            raise ConfigError(f"{join_key(where, 'kind')}: unknown {value['kind']!r}; expected one of {kinds}")
        return from_dict(members[value["kind"]], value, where)
    fits = [cls for cls in members.values() if set(value) <= {f.name for f in dataclasses.fields(cls)}]
    if len(fits) != 1:
        raise ConfigError(f"{where}: give kind = one of {kinds}" +
                          ("" if fits else f" (no kind has every key of {', '.join(sorted(value))})"))
    return from_dict(fits[0], value, where)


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
