"""The registry: every controller it names builds and runs an episode through the one interface,
and a TOML table changes a preset or adds a named controller, with errors that name the key."""

import dataclasses

import numpy as np
import pytest

from warp_dmpc.control.registry import (
    EVALUATED,
    KINDS,
    build_controller,
    configure,
    names,
    preset,
    presets,
    with_constraints,
)
from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.constraints import TaskConstraint
from warp_dmpc.sim.episode import EpisodeSpec, run_episode
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.scenarios import load_scenarios


@pytest.mark.parametrize("name", names())
@pytest.mark.slow
def test_every_registered_controller_runs_an_episode(name, robots, cpu_dynamics):
    robot, dyn = robots["planar2"], cpu_dynamics["planar2"]
    scenario = dataclasses.replace(load_scenarios("a", robot)[0], duration=0.05)
    reference = joint_reference(robot, scenario.path, scenario.duration, robot.timestep)
    config = preset(name)
    ctrl = build_controller(dyn, config, robot.timestep, seed=0)
    record = run_episode(robot, dyn, reference, EpisodeSpec(scenario, 0, robot.timestep, config), controller=ctrl)
    assert np.all(np.isfinite(record["tau"])) and not record["fault"].any()
    # the first 50 ms of scenario a, before its disturbance: measured at most 0.31 mm (mppi; the
    # inversions 1e-11 mm, the cascades 0.016 mm, the MPC without adaptation 0.23 mm)
    assert np.linalg.norm(record["flange_pos"] - record["flange_ref"], axis=1).max() < 1e-3
    summary = ctrl.summary()
    assert isinstance(summary, dict)
    if config.kind == "cascade":
        assert summary["replans"] == 5  # every dt_mpc = 10 ms over 50 ms


def test_names_and_presets():
    assert set(EVALUATED) <= set(presets()) and set(KINDS) <= set(names())
    assert preset("cascade") == KINDS["cascade"].config()  # a kind is its default config
    with pytest.raises(ConfigError, match="unknown controller 'ilqr': expected one of computed-torque"):
        preset("ilqr")

    class Other:
        kind = "other"

    with pytest.raises(ConfigError, match="controller: unknown kind 'other'"):
        build_controller(None, Other(), 1e-3)


def test_configure_changes_only_the_keys_it_gives():
    every = configure({"deep-mpc": {"solver": {"iterations": 20}}, "fast": {"kind": "cascade", "planner": "mppi"}})
    deep = presets()["deep-mpc"]
    assert every["deep-mpc"] == dataclasses.replace(deep, solver=dataclasses.replace(deep.solver, iterations=20))
    assert every["fast"].planner == "mppi" and every["fast"].inner == KINDS["cascade"].config().inner
    assert every["mpc"] == presets()["mpc"]


def test_a_toml_table_adds_solver_settings_and_task_space_constraints():
    """The table of docs/architecture.md: the Gauss-Newton budget and a half-space on the flange;
    a preset's constraints travel to its planner, a baseline that cannot keep them runs without."""
    table = {"kind": "cascade", "gauss_newton": {"iterations": 20},
             "cost": {"constraints": [{"link": "flange", "normal": [0, 0, 1], "offset": 0.3}]}}
    mine = configure({"deep-mpc-converged": table})["deep-mpc-converged"]
    assert mine.gauss_newton.iterations == 20 and mine.planner == "sqp"
    assert mine.cost.constraints == (TaskConstraint(link="flange", offset=0.3),)
    plane = TaskConstraint(link="flange", offset=0.2)
    assert with_constraints(presets()["deep-mpc"], (plane,)).cost.constraints == (plane,)
    assert with_constraints(presets()["mppi"], (plane,)) == presets()["mppi"]
    assert with_constraints(presets()["adaptive"], (plane,)) == presets()["adaptive"]
    with pytest.raises(ConfigError, match=r"cost.constraints\[0\].normal: must not be of zero length"):
        configure({"deep-mpc": {"cost": {"constraints": [{"link": "flange", "normal": [0, 0, 0]}]}}})


@pytest.mark.parametrize("settings, message", [
    ({"deep-mpc": {"reset_radus": 1.0}}, r"controller.deep-mpc.reset_radus: unknown key; expected one of cost"),
    ({"deep-mpc": {"solver": {"iterations": 0}}}, r"controller.deep-mpc.solver: horizon and iterations must be >= 1"),
    ({"mine": {"lam": 2.0}}, r"controller.mine: not a preset .*: give its kind = one of computed-torque"),
    ({"mine": {"kind": "acados"}}, r"controller.mine.kind: unknown 'acados'"),
    ({"deep-mpc": {"gauss_newton": {"tolerance": 2.0}}}, r"controller.deep-mpc.gauss_newton.tolerance: must be in"),
    ({"deep-mpc": 3}, r"controller.deep-mpc: expected a table"),
])
def test_configure_errors_name_the_key(settings, message):
    with pytest.raises(ConfigError, match=message):
        configure(settings)


@dataclasses.dataclass(frozen=True)
class GravityConfig:
    """A controller the package does not have: gravity compensation at the reference."""

    kind = "gravity"  # a class attribute (not a field), as the package's configs declare it

    def validate(self, where: str = "controller") -> None:
        pass


class GravityCompensation:
    def __init__(self, dyn):
        self.dyn = dyn

    def reset(self, reference):
        self.reference = reference

    def step(self, k, q, qd):
        from warp_dmpc.control.base import StepInfo

        tau = self.dyn.bias_forces(self.reference.q[k][None], np.zeros((1, self.dyn.n)))[0]
        return tau, StepInfo()

    def summary(self):
        return {}


@pytest.mark.slow
def test_a_new_controller_needs_only_a_registry_entry(tmp_path, monkeypatch):
    """Adding a controller touches control/ only: with one entry in KINDS, `evaluate` runs it by
    name from a [controller.NAME] table, beside the shipped ones."""
    import warp_dmpc.control.registry as registry
    from warp_dmpc.jobs.evaluate import EvaluateConfig, evaluate

    monkeypatch.setitem(registry.KINDS, "gravity", registry.Kind(GravityConfig, lambda dyn, *rest: GravityCompensation(dyn)))
    config = EvaluateConfig(robot="planar2", scenarios="a", controllers="computed-torque,hold", max_duration=2.0,
                            controller={"hold": {"kind": "gravity"}})
    rows = evaluate(config, tmp_path / "run")["rows"]
    assert [r["controller"] for r in rows] == ["computed-torque", "hold"]
    # gravity torques of the reference do not move the arm along it once the path starts (after
    # 0.5 s on planar2): measured 1.0e3 mm against computed torque's 0.022 mm over 2 s
    assert rows[1]["max_mm"] > 10 * rows[0]["max_mm"] and np.isfinite(rows[1]["max_mm"])
