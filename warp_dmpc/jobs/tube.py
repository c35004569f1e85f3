"""The cascade's tube from a closed loop that fits it: the adaptive inner loop (from a trained
f_hat, as `dmpc evaluate --checkpoint` starts it) follows each of a dataset's scenarios, and its
deviation from what it follows, x - x_ref, is sampled at every MPC stage. In the cascade the inner
loop follows the plan the same way, so these deviations are the tube the tightening must cover
(`planning.constants.tube_w_bar`). A dataset's own episodes do not serve: they were recorded under
its behaviour controller (computed torque with exploration by default, up to 4 rad/s off its
reference in P), not under the inner loop."""

from __future__ import annotations

from dataclasses import replace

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


def closed_loop_deviations(dyn: ArmDynamics, scenarios, hold: int, fhat=None, inner=DynamicInversionConfig(),
                           duration: float = TUBE_DURATION, seed: int = 0) -> np.ndarray:
    """[B, 2n] x - x_ref of the adaptive inner loop (started from `fhat`, a trained network, or
    from zero) on each scenario's nominal episode, cut to `duration`, every `hold` control steps."""
    robot = dyn.robot
    deviations = []
    for s in scenarios:
        s = replace(s, duration=min(s.duration, duration))
        ref = joint_reference(robot, s.path, s.duration, robot.timestep)
        ctrl = AdaptiveDynamicInversion(controlled_dynamics(dyn, s), inner, seed=seed, fhat=fhat)
        record = run_episode(robot, dyn, ref, EpisodeSpec(s, seed, robot.timestep, inner), controller=ctrl)
        x = np.concatenate([record["q"], record["qd"]], axis=1)
        deviations.append((x - np.concatenate([record["q_ref"], record["qd_ref"]], axis=1))[::hold])
    return np.concatenate(deviations)


def dataset_tube(dataset, dyn: ArmDynamics, dt_mpc: float, fhat=None, inner=DynamicInversionConfig()) -> np.ndarray:
    """`closed_loop_deviations` on a dataset's scenarios, every MPC stage of dt_mpc (a multiple of
    the dataset's control step, else a ConfigError)."""
    hold = multiple_of("dt_mpc", dt_mpc, float(dataset.attrs["dt_ctrl"]), "control step")
    scenarios = dataset_scenarios(dataset)
    # Where a scenario states limits of its own (g-i), its reference crosses them: the inner loop
    # following it there measures how infeasible the reference is (a dataset of a-i: h's saturation
    # left no terminal set), not the tube it keeps around a plan that keeps the limits.
    free = [s for s in scenarios if not s.constrained] or scenarios
    return closed_loop_deviations(dyn, free, hold, fhat=fhat, inner=inner)
