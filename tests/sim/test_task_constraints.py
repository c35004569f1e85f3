"""Task-space constraints in scenarios: stated in a scenario's TOML, refused in one line when wrong,
counted by the metrics, and kept by the cascade's planner in the closed loop (scenario g) while the
adaptive inversion alone, which only follows the reference, goes through them."""

from dataclasses import replace

import numpy as np
import pytest
import tomli_w

from warp_dmpc.control.registry import presets
from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.constraints import TaskConstraint
from warp_dmpc.core.errors import UnknownLinkError
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import constraint_violations, episode_metrics
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.scenarios import load_scenarios, scenarios_to_toml_data


def _write(tmp_path, scenario):
    path = tmp_path / "table.toml"
    path.write_bytes(tomli_w.dumps(scenarios_to_toml_data([scenario])).encode())
    return path


def test_a_scenario_file_states_its_constraints(robots, tmp_path):
    r = robots["ur5e"]
    base = load_scenarios("a", r)[0]
    table = TaskConstraint(link="flange", normal=(0, 0, 1), offset=0.3)
    elbow = TaskConstraint(link="forearm_link", point=(0.0, 0.0, 0.1), normal=(1, 0, 0), offset=-0.5, tightening=0.2)
    loaded = load_scenarios(str(_write(tmp_path, replace(base, constraints=(table, elbow)))), r)[0]
    assert loaded.constraints == (table, elbow)
    with pytest.raises(UnknownLinkError, match="unknown link 'tabletop'"):
        load_scenarios(str(_write(tmp_path, replace(base, constraints=(TaskConstraint(link="tabletop"),)))), r)
    with pytest.raises(ConfigError, match=r"constraints\[0\].normal: must not be of zero length"):
        load_scenarios(str(_write(tmp_path, replace(base, constraints=(TaskConstraint("flange", normal=(0, 0, 0)),)))), r)


def test_the_metrics_count_steps_beyond_a_half_space(robots, cpu_dynamics):
    """The flange at home and 10 cm lower: a plane 5 cm below home is crossed by the second only,
    by 5 cm."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    home_z = dyn.kinematics(r.home_q[None]).flange_pos[0, 2]
    lower = r.home_q.copy()
    for dq in np.linspace(0, 1, 1001):  # shoulder lift until the flange is 10 cm lower
        lower[1] = r.home_q[1] + dq
        if dyn.kinematics(lower[None]).flange_pos[0, 2] <= home_z - 0.1:
            break
    record = {"q": np.stack([r.home_q, lower]), "qd": np.zeros((2, r.n))}
    plane = TaskConstraint(link="flange", offset=float(home_z - 0.05))
    out = constraint_violations(r, record, dyn, (plane,))
    assert out["task_violation_steps"] == 1
    assert out["worst_task_excess_m"] == pytest.approx(0.05, abs=2e-3)


@pytest.mark.slow
def test_the_cascade_keeps_the_table_of_scenario_g(robots, cpu_dynamics):
    """Scenario g (4 s: the circle's first pass through the table, under the 40 N push): the
    adaptive inversion alone follows the reference 5 cm into the table; the cascade keeps the flange
    above it at every step, and tracks as the inversion alone where the table does not bind. Its
    tube's margin is what does it: untightened (w_bar = 0) the inner loop's error takes the arm
    through the table's plane. Measured: 50.0 mm (535 steps); 0 steps; 0.098 mm where it does not bind (the inversion
    alone: 0.098); untightened 216 steps, 0.10 mm."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    s = replace(load_scenarios("g", r)[0], duration=4.0)
    ref = joint_reference(r, s.path, s.duration, r.timestep, preview=PREVIEW)
    deep = presets()["deep-mpc"]
    runs = {"adaptive": presets()["adaptive"], "deep-mpc": deep,
            "untightened": replace(deep, cost=replace(deep.cost, w_bar=0.0))}
    m = {}
    for name, cfg in runs.items():
        ctrl = scenario_controller(dyn, cfg, s, r.timestep, 0)
        record = run_episode(r, dyn, ref, EpisodeSpec(s, 0, r.timestep, cfg), controller=ctrl)
        m[name] = episode_metrics(r, dyn, s, record)
    assert m["adaptive"]["worst_task_excess_m"] >= 0.04
    assert m["deep-mpc"]["task_violation_steps"] == 0
    assert m["deep-mpc"]["free_rms_mm"] <= 1.5 * m["adaptive"]["free_rms_mm"]
    assert m["untightened"]["task_violation_steps"] > 0 and m["untightened"]["worst_task_excess_m"] < 1e-3
