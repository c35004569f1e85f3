"""The cascade's tube from a closed loop that fits it: the adaptive inner loop (from a trained
f_hat, as `dmpc evaluate --checkpoint` starts it) follows each of a dataset's scenarios, and its
deviation from what it follows, x - x_ref, is sampled at every MPC stage. In the cascade the inner
loop follows the plan the same way, so these deviations are the tube the tightening must cover
(`planning.constants.tube_w_bar`). A dataset's own episodes do not serve: they were recorded under
its behaviour controller (computed torque with exploration by default, up to 4 rad/s off its
reference in P), not under the inner loop."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion, DynamicInversionConfig
from warp_dmpc.core.config import ConfigError, from_dict, multiple_of
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.sim.episode import EpisodeSpec, controlled_dynamics, run_episode
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.scenarios import Scenario

TUBE_DURATION = 4.0  # s of each scenario: its onsets (a-f: 1-3 s) and the inner loop's recovery


def dataset_scenarios(dataset) -> list[Scenario]:
    """The (nominal) scenarios a dataset was generated from, as its attributes record them."""
    tables = (dataset.attrs.get("config") or {}).get("scenarios")
    if not tables:
        raise ConfigError(f"{dataset.url}: records no scenarios to run the inner loop on")
    return [from_dict(Scenario, t, f"{dataset.url}: scenarios[{i}]") for i, t in enumerate(tables)]


TUBE_SATURATION = 0.01  # fraction of its steps past which a scenario's inner loop lacks the torque for a tube


@dataclass(frozen=True)
class Tube:
    """The deviations a tube is measured from, [B_s, 2n] for each scenario it was measured on
    (`scenarios`), and the scenarios left out because their inner loop saturated (name: the
    fraction of its steps)."""

    deviations: tuple[np.ndarray, ...]
    scenarios: tuple[str, ...]
    saturated: dict[str, float]

    def left_out(self) -> dict[str, str]:
        """Each scenario left out, and why."""
        return {name: f"the inner loop saturated in {f:.1%} of its steps" for name, f in self.saturated.items()}


def scenario_deviations(dyn: ArmDynamics, scenario: Scenario, hold: int, fhat=None, inner=DynamicInversionConfig(),
                        duration: float = TUBE_DURATION, seed: int = 0) -> tuple[np.ndarray, float]:
    """([B, 2n] x - x_ref every `hold` control steps, the fraction of steps saturated) of the
    adaptive inner loop (started from `fhat`, a trained network, or from zero) on the scenario's
    nominal episode, cut to `duration`. Saturated: at the torque limits the controller was given
    (a scenario's torque budget narrows the arm's)."""
    robot = dyn.robot
    s = replace(scenario, duration=min(scenario.duration, duration))
    ref = joint_reference(robot, s.path, s.duration, robot.timestep)
    ctrl = AdaptiveDynamicInversion(controlled_dynamics(dyn, s), inner, seed=seed, fhat=fhat)
    record = run_episode(robot, dyn, ref, EpisodeSpec(s, seed, robot.timestep, inner), controller=ctrl)
    x = np.concatenate([record["q"], record["qd"]], axis=1)
    deviation = (x - np.concatenate([record["q_ref"], record["qd_ref"]], axis=1))[::hold]
    limit = s.controlled_robot(robot).torque_limit
    return deviation, float(np.mean(np.any(np.abs(record["tau"]) >= limit - 1e-9, axis=1)))


def closed_loop_deviations(dyn: ArmDynamics, scenarios, hold: int, fhat=None, inner=DynamicInversionConfig(),
                           duration: float = TUBE_DURATION, seed: int = 0) -> tuple[np.ndarray, ...]:
    """`scenario_deviations` of every scenario, one [B_s, 2n] array each."""
    return tuple(scenario_deviations(dyn, s, hold, fhat, inner, duration, seed)[0] for s in scenarios)


def dataset_tube(dataset, dyn: ArmDynamics, dt_mpc: float, fhat=None, inner=DynamicInversionConfig()) -> Tube:
    """`scenario_deviations` on each of a dataset's scenarios, every MPC stage of dt_mpc (a
    multiple of the dataset's control step, else a ConfigError). The constraint scenarios count:
    their limits are the work cell's, given to the controllers, and the plant has the room to
    follow the reference past them, so the inner loop meets their disturbances as it will around
    a plan that keeps the limits (i's noise on every link: a 99 % deviation of 0.094 in P on the
    UR5e, against 0.017-0.059 on a-f). A scenario whose reference asks more
    torque than the controller has (its inner loop saturated in more than TUBE_SATURATION of the
    steps: h's torque budget; the Panda's f, whose noise pushes its 87 N m shoulder by up to
    60 N m) measures the actuators, not the tube: it is left out, unless nothing would be left."""
    hold = multiple_of("dt_mpc", dt_mpc, float(dataset.attrs["dt_ctrl"]), "control step")
    scenarios = dataset_scenarios(dataset)
    measured = [scenario_deviations(dyn, s, hold, fhat=fhat, inner=inner) for s in scenarios]
    kept = [i for i, (_, saturated) in enumerate(measured) if saturated <= TUBE_SATURATION] or range(len(scenarios))
    return Tube(tuple(measured[i][0] for i in kept), tuple(scenarios[i].name for i in kept),
                {s.name: m[1] for i, (s, m) in enumerate(zip(scenarios, measured)) if i not in kept})


def recorded(constants, tube: Tube):
    """`constants` (a planning.constants.RobustConstants from `tube`) with the scenarios its tube was
    measured on (each with its quantile), and those left out and why, in its procedure's w_bar."""
    w_bar = dict(constants.procedure.get("w_bar", {}))
    quantiles = w_bar.pop("group_quantiles", None)
    w_bar.update(scenarios=list(tube.scenarios), left_out=tube.left_out())
    if quantiles is not None:
        w_bar["scenario_quantiles"] = dict(zip(tube.scenarios, quantiles))
        w_bar["limiting"] = tube.scenarios[int(np.argmax(quantiles))]
    return replace(constants, procedure={**constants.procedure, "w_bar": w_bar})
