"""Where one evaluation episode saturates and passes its limits, joint by joint and over time: the
README's diagnostic figures of the deep value runs (h's saturated steps, the Panda's i crossing).

    python scripts/episode_diagnostics.py ROBOT SCENARIO TRIAL CONTROLLER [--no-value] [--budget B] [--headroom H] [--reserve R]
    python scripts/episode_diagnostics.py ur5e h 0 deep-mpc
    python scripts/episode_diagnostics.py panda i 3 deep-mpc

The episode is `dmpc evaluate --checkpoint runs/deep_value/ROBOT/train/fhat.ckpt`'s (same seed,
randomisation and controller), in this process with the planner inline, so it needs the checkpoint
`bash scripts/deep_value_runs.sh ROBOT` leaves there.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from functools import partial

import numpy as np

from warp_dmpc.control.cascade import TORQUE_BUDGETS, CascadeController
from warp_dmpc.control.time_scaling import holding_torque
from warp_dmpc.jobs.evaluate import NO_PRIOR, EvaluateConfig, episode_seed, evaluation_context
from warp_dmpc.nets.fhat import network_forward
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics
from warp_dmpc.sim.scenarios import Randomization


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robot")
    ap.add_argument("scenario")
    ap.add_argument("trial", type=int)
    ap.add_argument("controller")
    ap.add_argument("--no-value", action="store_true", help="the 30-stage plan, as `dmpc evaluate --no-value`")
    ap.add_argument("--budget", choices=TORQUE_BUDGETS, help="a cascade's torque_budget instead of its own")
    ap.add_argument("--headroom", type=float, help="the inner loop's compensation_headroom instead of its own")
    ap.add_argument("--reserve", type=float, help="a cascade's payload reserve (share of the rated payload) instead of its own")
    ap.add_argument("--reserve-offset", type=float, help="its centre of mass's reach from the flange (m) instead of its own")
    a = ap.parse_args()
    config = EvaluateConfig(robot=a.robot, scenarios=a.scenario, value=not a.no_value,
                            controllers="computed-torque,adaptive,deep-mpc")
    c = evaluation_context(config, f"runs/deep_value/{a.robot}/train/fhat.ckpt")
    nominal = c.scenarios[0]
    seed = episode_seed(config.seed, a.trial, nominal.name)
    scenario = nominal if a.trial == 0 else Randomization().apply(nominal, np.random.default_rng(seed))
    name = a.controller
    chosen = c.configs[name] if a.budget is None else replace(c.configs[name], torque_budget=a.budget)
    if a.reserve is not None:
        chosen = replace(chosen, payload=replace(chosen.payload, reserve=a.reserve))
    if a.reserve_offset is not None:
        chosen = replace(chosen, payload=replace(chosen.payload, reserve_offset=a.reserve_offset))
    if a.headroom is not None:  # (a cascade's inner loop, or the inversion itself)
        inner_config = replace(getattr(chosen, "inner", chosen), compensation_headroom=a.headroom)
        chosen = replace(chosen, inner=inner_config) if hasattr(chosen, "inner") else inner_config
    ctrl = scenario_controller(c.dyn, chosen, scenario, c.period, seed, fhat=None if name == NO_PRIOR else c.net,
                               value_term=c.values.get(name), asynchronous=False)
    inner = getattr(ctrl, "inner", ctrl)
    commands = []  # the torque the inversion asked for at each step, before the limits
    track = inner.track

    def recording_track(*args):
        out = track(*args)
        commands.append(inner.command.copy())
        return out

    inner.track = recording_track
    holding = []  # a cascade's: the time scaling's torque of the path held still there, g + o (f_hat's compensation)
    step = ctrl.step

    def recording_step(k, q, qd):
        out = step(k, q, qd)
        if isinstance(ctrl, CascadeController):
            learned, payload = ctrl.retimer.budget() if ctrl.retimer is not None else (None, None)
            if learned is None and payload is None:  # (the nominal budget: what f_hat's compensation would add)
                learned = partial(network_forward, inner.net)
            holding.append(holding_torque(ctrl.dyn, ctrl.reference, k, learned, payload))
        return out

    ctrl.step = recording_step
    rec = run_episode(c.robot, c.dyn, c.reference(nominal), EpisodeSpec(scenario, seed, c.period, c.configs[name]),
                      controller=ctrl)
    robot = scenario.controlled_robot(c.robot)
    m = episode_metrics(c.robot, c.dyn, scenario, rec)
    print(f"final-window RMS {m['final_rms_mm']:.4g} mm, RMS from the path {m['path_rms_mm']:.4g} mm, saturated "
          f"{100 * m['saturation']:.3g} % of the steps, worst recovery {m['worst_recovery_s']:.3g} s")
    t, tau, command = rec["t"], rec["tau"], np.array(commands)[: len(rec["t"])]
    saturated = np.abs(tau) >= robot.torque_limit - 1e-9
    print(f"{a.robot} {a.scenario} trial {a.trial} {name}: {saturated.any(1).sum()} of {len(t)} steps saturated, "
          f"by joint {saturated.sum(0).tolist()}")
    picks = np.flatnonzero(np.diff(rec["payload_mass"]) > 0)
    if len(picks):
        pick = t[picks[0] + 1]
        edges = [0.0, pick, pick + 0.25, pick + 0.5, t[-1] + 1.0]
        print("saturated steps in " + ", ".join(f"[{lo:.2f}, {hi:.2f}) s: {saturated.any(1)[(t >= lo) & (t < hi)].sum()}"
                                               for lo, hi in zip(edges[:-1], edges[1:])))
        late = saturated.any(1) & (t >= pick + 0.5)
        if late.any():
            beyond = (np.abs(command) - robot.torque_limit)[late].max(axis=1)
            print(f"from 0.5 s after the pick, the command beyond its limit: median {np.median(beyond):.2f}, "
                  f"max {beyond.max():.2f} N m; the torque's step-to-step standard deviation there "
                  f"{np.std(np.diff(tau[t >= pick + 0.5], axis=0), axis=0).round(2).tolist()} N m")
        if holding:
            j = int(np.argmax(saturated.sum(0)))
            held = np.abs(np.array(holding)[: len(t), j])[t >= pick + 0.5]
            margin = ctrl.config.time_scaling.margin
            print(f"joint {j}'s torque held still on the path (the time scaling's g + o), from 0.5 s after the pick: "
                  f"over {1 - margin:.0%} of its limit in {np.mean(held > (1 - margin) * robot.torque_limit[j]):.1%} "
                  f"of the steps, over the limit in {np.mean(held > robot.torque_limit[j]):.1%}")
    over = np.abs(rec["qd"]) > robot.velocity_limit + 1e-9
    if over.any():
        first = int(np.flatnonzero(over.any(1))[0])
        window = (t > t[first] - 0.1) & (t <= t[first])
        print(f"{over.any(1).sum()} steps past a speed limit, the first at t = {t[first]:.3f} s on joints "
              f"{np.flatnonzero(over[first]).tolist()}; saturated steps by joint in the 0.1 s before it: "
              f"{saturated[window].sum(0).tolist()}; worst excess "
              f"{(np.abs(rec['qd']) - robot.velocity_limit).max():.3f} rad/s")
    _, rate = ctrl.reference.phases()
    print(f"the path's rate: min {rate[: len(t)].min():.3f}, mean {rate[: len(t)].mean():.3f}")
    if isinstance(ctrl, CascadeController) and np.isfinite(ctrl.stats.payload_mass):
        print(f"the payload the torque budget identified at the end: {ctrl.stats.payload_mass:.3f} kg "
              f"(the plant's: {rec['payload_mass'][-1]:.3f} kg)")


if __name__ == "__main__":
    main()
