"""The planners by name: one place that builds them, so the cascade (and a user) only names one.
Adding a planner: its module in planning/, one entry in PLANNERS."""

from __future__ import annotations

from collections.abc import Callable

from warp_dmpc.core.config import ConfigError
from warp_dmpc.planning.base import Planner
from warp_dmpc.planning.cost import CostConfig
from warp_dmpc.planning.gradient import GradientMPC, SolverConfig
from warp_dmpc.planning.ilqr import ConstrainedILQR, GaussNewtonConfig
from warp_dmpc.planning.mppi import MPPI, MPPIConfig
from warp_dmpc.planning.sqp import SQPRTI


def _gradient(dyn, cost: CostConfig, settings: SolverConfig, net, dt_ctrl, value_term) -> Planner:
    return GradientMPC(dyn, cost, settings, net=net, dt_ctrl=dt_ctrl, value_term=value_term)


def _ilqr(dyn, cost: CostConfig, settings: GaussNewtonConfig, net, dt_ctrl, value_term) -> Planner:
    return ConstrainedILQR(dyn, cost, settings, net=net, dt_ctrl=dt_ctrl, value_term=value_term)


def _sqp(dyn, cost: CostConfig, settings: GaussNewtonConfig, net, dt_ctrl, value_term) -> Planner:
    return SQPRTI(dyn, cost, settings, net=net, dt_ctrl=dt_ctrl, value_term=value_term)


def _mppi(dyn, cost: CostConfig, settings: MPPIConfig, net, dt_ctrl, value_term) -> Planner:
    if value_term is not None:
        raise ConfigError("the mppi planner takes no value term (V_hat serves the sqp, ilqr and gradient planners)")
    return MPPI.on_model(dyn, cost, settings, net=net)


TASK_CONSTRAINT_PLANNERS = ("sqp", "ilqr")  # the planners that keep task-space constraints
TORQUE_BOUND_PLANNERS = ("sqp", "ilqr")  # hard torque bounds, which an offset (set_torque_offset) shifts

# name -> (the type of its settings, builder(dyn, cost, settings, net, dt_ctrl, value_term))
PLANNERS: dict[str, tuple[type, Callable[..., Planner]]] = {
    "sqp": (GaussNewtonConfig, _sqp),
    "ilqr": (GaussNewtonConfig, _ilqr),
    "gradient": (SolverConfig, _gradient),
    "mppi": (MPPIConfig, _mppi),
}


def build_planner(name: str, dyn, cost: CostConfig, settings, net=None, dt_ctrl: float | None = None,
                  value_term=None) -> Planner:
    """The planner `name` with its settings (a GaussNewtonConfig for "sqp" and "ilqr", a SolverConfig for
    "gradient", an MPPIConfig for "mppi"), planning on the nominal model plus `net` (f_hat, shared) when given."""
    if name not in PLANNERS:
        raise ConfigError(f"planner: unknown {name!r}; expected one of {', '.join(PLANNERS)}")
    settings_type, build = PLANNERS[name]
    if cost.constraints and name not in TASK_CONSTRAINT_PLANNERS:
        raise ConfigError(f"planner {name!r}: task-space constraints (cost.constraints) are enforced by the sqp and "
                          "ilqr planners only")
    if not isinstance(settings, settings_type):
        raise ConfigError(f"planner {name!r}: expected {settings_type.__name__} settings, got {type(settings).__name__}")
    return build(dyn, cost, settings, net, dt_ctrl, value_term)
