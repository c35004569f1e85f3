"""The controllers by name: the one list that the CLI, `generate`, `evaluate` and the experiments
read. A controller config names its class by its `kind` ("computed-torque", "adaptive",
"cascade"); a named controller is a preset of one kind (the evaluated "deep-mpc" is a cascade).

Adding a controller: its module in control/ with a config class that has a `kind`, one entry in
KINDS (and its config in ControllerConfig); a preset in `presets` if it should be evaluated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Union

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion, DynamicInversionConfig
from warp_dmpc.control.base import Controller
from warp_dmpc.control.cascade import CascadeConfig, CascadeController
from warp_dmpc.control.computed_torque import ComputedTorque, ComputedTorqueConfig
from warp_dmpc.control.realtime import AsyncCascadeController
from warp_dmpc.core.config import ConfigError, from_dict, join_key, to_dict
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.nets.fhat import NetworkConfig
from warp_dmpc.nets.update_laws import UpdateLawConfig
from warp_dmpc.planning.gradient import SolverConfig
from warp_dmpc.planning.mppi import MPPIConfig
from warp_dmpc.planning.registry import TASK_CONSTRAINT_PLANNERS

# Every controller config, as a TOML table's union: its `kind` key picks the member.
ControllerConfig = Union[ComputedTorqueConfig, DynamicInversionConfig, CascadeConfig]


@dataclass(frozen=True)
class Kind:
    """How a config of one kind becomes a controller."""

    config: type
    build: Callable[..., Controller]  # (dyn, config, dt, seed, fhat, value_term, asynchronous) -> Controller


def _computed_torque(dyn, config, dt, seed, fhat, value_term, asynchronous) -> Controller:
    return ComputedTorque(dyn, config, dt=dt, seed=seed)  # no learned model to start from


def _adaptive(dyn, config, dt, seed, fhat, value_term, asynchronous) -> Controller:
    return AdaptiveDynamicInversion(dyn, config, dt=dt, seed=seed, fhat=fhat)


def _cascade(dyn, config, dt, seed, fhat, value_term, asynchronous) -> Controller:
    if asynchronous:
        return AsyncCascadeController(dyn, config, dt=dt, seed=seed, value_term=value_term, fhat=fhat)
    return CascadeController(dyn, config, dt=dt, seed=seed, value_term=value_term, fhat=fhat)


KINDS: dict[str, Kind] = {
    ComputedTorqueConfig.kind: Kind(ComputedTorqueConfig, _computed_torque),
    DynamicInversionConfig.kind: Kind(DynamicInversionConfig, _adaptive),
    CascadeConfig.kind: Kind(CascadeConfig, _cascade),
}


def build_controller(dyn: ArmDynamics, config: ControllerConfig, dt: float, seed: int = 0, fhat=None,
                     value_term=None, asynchronous: bool = False) -> Controller:
    """The controller a config describes, seeded. fhat: a trained f_hat every adaptive network
    starts from (and falls back to) instead of zero; value_term: a trained V_hat for a cascade's
    gradient planner; asynchronous: a cascade's planner in a process of its own (the real-time
    runtime, control/realtime.py; call the controller's close() when done)."""
    kind = getattr(config, "kind", None)
    if kind not in KINDS:
        raise ConfigError(f"controller: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    return KINDS[kind].build(dyn, config, dt, seed, fhat, value_term, asynchronous)


def with_constraints(config: ControllerConfig, constraints) -> ControllerConfig:
    """The controller with a scenario's task-space constraints added to its planner's cost, when its
    planner enforces them (sqp, ilqr). Controllers without a planner, and the gradient and MPPI
    baselines, run as they are: the metrics then show what ignoring the constraints does."""
    constraints = tuple(constraints)
    if not constraints or not isinstance(config, CascadeConfig) or config.planner not in TASK_CONSTRAINT_PLANNERS:
        return config
    return replace(config, cost=replace(config.cost, constraints=config.cost.constraints + constraints))


def presets(network: NetworkConfig | None = None) -> dict[str, ControllerConfig]:
    """The named controllers, each at its best measured setting; `network`: the f_hat
    architecture of a checkpoint (so its weights fit every adaptive network)."""
    inner = DynamicInversionConfig() if network is None else DynamicInversionConfig(network=network)
    return {
        "computed-torque": ComputedTorqueConfig(),
        # Each baseline at its best measured setting (README, the cascade's precision): without
        # adaptation the MPC must steer back from every tube reset itself, which the cascade's finer
        # steps slow (UR5e f: 42 mm at the MPC's own step, 90 at the cascade's), and the Euler
        # reading of the speeds did not help it (Panda a: 4.3 mm without, 24 with); MPPI's sampled
        # plan tracked 2.5 mm with speeds read as instantaneous and 4.9 in the Euler sense.
        "mpc": CascadeConfig(inner=replace(inner, adapt=False), solver=SolverConfig(), euler_velocities=False),
        "adaptive": inner,  # the paper's sign-law dynamic inversion alone, on the reference
        "gradient-law": replace(inner, update=UpdateLawConfig(law="gradient", rate=100.0)),
        # MPPI's noise from a grid over noise, temperature and samples (scripts/tune_mppi.py,
        # docs/results/mppi_tuning.json: UR5e a and d, final window 0.28 mm at noise 0.2 against 2.5 at 4)
        "mppi": CascadeConfig(planner="mppi", inner=inner, euler_velocities=False, mppi=MPPIConfig(noise=0.2)),
        "deep-mpc": CascadeConfig(inner=inner),
    }


# The names `dmpc evaluate` runs unless told otherwise.
EVALUATED = ("computed-torque", "adaptive", "mpc", "gradient-law", "mppi", "deep-mpc")


def names() -> list[str]:
    """Every name a controller may be given by: the presets, then the kinds not among them."""
    every = list(presets())
    return every + [kind for kind in KINDS if kind not in every]


def preset(name: str, network: NetworkConfig | None = None) -> ControllerConfig:
    """The named preset, or a kind's default config (e.g. "cascade", with the default f_hat)."""
    every = presets(network)
    if name in every:
        return every[name]
    if name in KINDS:
        return KINDS[name].config()
    raise ConfigError(f"unknown controller {name!r}: expected one of {', '.join(names())}")


def _merged(base: dict, changes: dict) -> dict:
    """`base` with the keys of `changes` replaced, tables merged key by key."""
    out = dict(base)
    for key, value in changes.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def configure(settings: dict | None, network: NetworkConfig | None = None, where: str = "controller"
              ) -> dict[str, ControllerConfig]:
    """The presets with a TOML table's settings applied: `settings[name]` changes only the keys it
    gives of the preset `name` (`[controller.deep-mpc.solver] iterations = 20`), or, for a new
    name, of its `kind`'s default (`[controller.my-mpc] kind = "cascade"`). Every result is
    validated; errors name the table and key."""
    every = presets(network)
    if settings is None:
        return every
    if not isinstance(settings, dict):
        raise ConfigError(f"{where}: expected a table of controllers by name, got {settings!r}")
    for name, table in settings.items():
        at = join_key(where, name)
        if not isinstance(table, dict):
            raise ConfigError(f"{at}: expected a table, got {table!r}")
        kind = table.get("kind")
        if name in every and (kind is None or kind == every[name].kind):
            base = every[name]
        elif kind in KINDS:
            base = KINDS[kind].config()
        elif kind is None:
            raise ConfigError(f"{at}: not a preset ({', '.join(every)}): give its kind = one of {', '.join(KINDS)}")
        else:
            raise ConfigError(f"{join_key(at, 'kind')}: unknown {kind!r}; expected one of {', '.join(KINDS)}")
        config = from_dict(type(base), _merged(to_dict(base), table), at)
        config.validate(at)
        every[name] = config
    return every
