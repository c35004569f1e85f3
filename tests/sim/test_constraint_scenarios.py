"""The constraint scenarios g, h, i (sim/scenarios.py): built for every shipped arm with their
constraints where the issue puts them, the work cell's joint limits as users state them (TOML),
refused in one line when wrong, and seen by the controllers (not the plant) and the metrics."""

from dataclasses import replace

import numpy as np
import pytest
import tomli_w

from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.constraints import JointLimit
from warp_dmpc.core.errors import ModelFormatError, UnknownLinkError
from warp_dmpc.sim.episode import controlled_dynamics
from warp_dmpc.sim.metrics import episode_metrics
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.scenarios import load_scenarios, scenarios_to_toml_data


@pytest.fixture(scope="module")
def ur5e_ghi(robots):
    r = robots["ur5e"]
    scenarios = {s.name: s for s in load_scenarios("g,h,i", r)}
    refs = {k: joint_reference(r, s.path, s.duration, r.timestep) for k, s in scenarios.items()}
    return scenarios, refs


def test_the_table_lies_10_cm_below_home_and_the_circle_dips_5_cm_through_it(robots, cpu_dynamics, ur5e_ghi):
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    scenarios, refs = ur5e_ghi
    (table,) = scenarios["g"].constraints
    home_z = dyn.kinematics(r.home_q[None]).flange_pos[0, 2]
    assert table.link == r.flange_site and table.normal == (0.0, 0.0, 1.0)
    assert table.offset == pytest.approx(home_z - 0.1, abs=1e-6)
    assert refs["g"].flange_pos[:, 2].min() == pytest.approx(table.offset - 0.05, abs=1e-4)


def test_the_torque_budget_binds_only_with_the_payload(robots, cpu_dynamics, ur5e_ghi):
    """The budget on the shoulder lift is 85 % of the peak the reference needs with its 5 kg payload
    (point mass, nominal model): above that peak before the pick, below it after; holding the
    path still with the payload stays within it (so the task is feasible, only not at full speed)."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    scenarios, refs = ur5e_ghi
    s, ref = scenarios["h"], refs["h"]
    (budget,) = s.joint_limits
    j = r.joint_names.index(budget.joint)
    assert budget.joint == "shoulder_lift_joint" and s.uncertainty.payload_changes[0].mass == 5.0
    _, jac = dyn.link_points(ref.q, [r.flange_link], [r.flange_pos], jacobians=True)
    payload = 5.0 * np.einsum("tkj,tk->tj", jac[:, 0], ref.flange_acc - r.gravity)
    need = dyn.inverse_dynamics(ref.q, ref.qd, ref.qdd) + payload
    zeros = np.zeros_like(ref.q)
    static = dyn.inverse_dynamics(ref.q, zeros, zeros) + 5.0 * np.einsum("tkj,k->tj", jac[:, 0], -r.gravity)
    before, after = ref.t < 2.0, ref.t >= 2.0
    assert np.abs(need[after, j]).max() == pytest.approx(budget.torque / 0.85, rel=1e-9)
    assert np.abs(dyn.inverse_dynamics(ref.q, ref.qd, ref.qdd)[before, j]).max() < budget.torque
    assert 0.05 < np.mean(np.abs(need[after, j]) > budget.torque) < 0.5  # in parts of each loop
    assert np.abs(static[after, j]).max() < 0.9 * budget.torque
    assert s.controlled_robot(r).torque_limit[j] == budget.torque
    assert r.torque_limit[j] == 150.0  # the arm itself keeps its own


@pytest.mark.parametrize("robot", ["ur5e", "panda", "planar2"])
def test_every_arm_can_hold_the_torque_budgets_path_with_its_payload(robots, cpu_dynamics, robot):
    """h stays a task the arm can do slower: holding the path still with the payload takes at most
    80 % of the budget on its joint (the UR5e's shoulder lift 78 %), while the reference at speed
    needs more than it in parts of each loop. The Panda's joint 2, which the payload loads most,
    would need 97 %: its budget goes on the most loaded joint that holds (joint 5)."""
    r, dyn = robots[robot], cpu_dynamics[robot]
    (h,) = load_scenarios("h", r)
    (budget,) = h.joint_limits
    ref = joint_reference(r, h.path, h.duration, r.timestep)
    after = ref.t >= 2.0
    mass = h.uncertainty.payload_changes[0].mass
    _, jac = dyn.link_points(ref.q[after], [r.flange_link], [r.flange_pos], jacobians=True)
    zeros = np.zeros_like(ref.q[after])
    hold = np.abs(dyn.inverse_dynamics(ref.q[after], zeros, zeros) - mass * np.einsum("tkj,k->tj", jac[:, 0], r.gravity))
    need = np.abs(dyn.inverse_dynamics(ref.q[after], ref.qd[after], ref.qdd[after])
                  + mass * np.einsum("tkj,tk->tj", jac[:, 0], ref.flange_acc[after] - r.gravity))
    j = r.joint_names.index(budget.joint)
    assert hold[:, j].max() <= 0.8 * budget.torque and np.mean(need[:, j] > budget.torque) > 0.05
    assert budget.torque == pytest.approx(0.85 * need[:, j].max(), rel=1e-9)
    expected = {"ur5e": "shoulder_lift_joint", "panda": "joint5", "planar2": "joint1"}[robot]
    assert budget.joint == expected
    if robot == "panda":  # the joint the payload loads most could not hold it
        assert hold[:, 1].max() > 0.95 * 0.85 * need[:, 1].max()


def test_the_limits_scenario_runs_past_a_range_and_a_speed_limit(robots, ur5e_ghi):
    r = robots["ur5e"]
    scenarios, refs = ur5e_ghi
    s, ref = scenarios["i"], refs["i"]
    limited = s.controlled_robot(r)
    past = np.maximum(ref.q - limited.joint_range[:, 1], limited.joint_range[:, 0] - ref.q).max(0)
    assert past.max() == pytest.approx(0.15, abs=1e-9)
    fast = np.abs(ref.qd).max(0) / limited.velocity_limit
    assert fast.max() == pytest.approx(1.2, abs=1e-9)
    assert np.all(ref.q[0] < limited.joint_range[:, 1]) and np.all(ref.q[0] > limited.joint_range[:, 0])
    assert np.all(r.joint_range[:, 1] > ref.q.max(0))  # the arm's own range holds the reference


def test_the_limits_noise_leaves_every_joint_torque_to_spare(robots, cpu_dynamics):
    """i's noise on every link, each pushing its worst way, takes at most 73 % of a joint's torque
    limit (about what 25 N takes of the UR5e's): the Panda's mass-scaled 24.7 N would take 106 %
    of its joint 2, so its noise is fitted down; the UR5e keeps 25 N. The share is checked against
    MuJoCo's own centre-of-mass Jacobians (the plant applies the noise there)."""
    import mujoco

    from warp_dmpc.sim.plant import Plant
    from warp_dmpc.sim.scenarios import I_NOISE_TORQUE_SHARE, noise_torque_share

    for name, force in (("ur5e", 25.0), ("panda", 17.03)):
        r, dyn = robots[name], cpu_dynamics[name]
        (i,) = load_scenarios("i", r)
        (noise,) = i.disturbances
        assert noise.force == pytest.approx((force,) * 3, abs=0.01)
        q = joint_reference(r, i.path, i.duration, r.timestep).q[::20]
        plant = Plant(r)
        model, data = plant.model, plant.data
        jac = np.zeros((3, model.nv))
        shares = []
        for pose in q:
            data.qpos[: r.n] = pose
            mujoco.mj_forward(model, data)
            reach = np.zeros(r.n)
            for body in r.link_body_ids:
                mujoco.mj_jacBodyCom(model, data, jac, None, int(body))
                reach += np.abs(jac[:, : r.n]).T @ np.asarray(noise.force)
            shares.append(reach / r.torque_limit)
        share = float(np.max(shares))
        assert noise_torque_share(dyn, q, noise.force) == pytest.approx(share, rel=1e-6)
        assert share <= I_NOISE_TORQUE_SHARE + 1e-9 and share > 0.7
    assert noise_torque_share(cpu_dynamics["panda"], q, (24.70,) * 3) > 1.05


@pytest.mark.parametrize("robot", ["panda", "planar2"])
def test_every_shipped_arm_gets_the_constraint_scenarios(robots, robot):
    r = robots[robot]
    g, h, i = load_scenarios("g,h,i", r)
    assert len(g.constraints) == 1 and len(h.joint_limits) == 1 and i.joint_limits
    for s in (g, h, i):
        ref = joint_reference(r, s.path, s.duration, r.timestep)  # each reachable within the arm's own limits
        assert ref.steps == s.duration / r.timestep


def test_joint_limits_in_a_scenario_file(robots, tmp_path):
    r = robots["ur5e"]
    base = load_scenarios("a", r)[0]
    limits = (JointLimit("shoulder_pan_joint", lower=-0.5, upper=0.5, speed=1.0), JointLimit("elbow_joint", torque=80.0))
    path = tmp_path / "cell.toml"

    def write(scenario):
        path.write_bytes(tomli_w.dumps(scenarios_to_toml_data([scenario])).encode())
        return str(path)

    (loaded,) = load_scenarios(write(replace(base, joint_limits=limits)), r)
    assert loaded.joint_limits == limits
    limited = loaded.controlled_robot(r)
    assert limited.joint_range[0].tolist() == [-0.5, 0.5] and limited.velocity_limit[0] == 1.0
    assert limited.torque_limit[2] == 80.0 and limited.joint_range[1].tolist() == r.joint_range[1].tolist()
    with pytest.raises(UnknownLinkError, match="unknown joint 'wrist_4_joint' of ur5e: expected one of shoulder_pan"):
        load_scenarios(write(replace(base, joint_limits=(JointLimit("wrist_4_joint", upper=1.0),))), r)
    with pytest.raises(ConfigError, match=r"joint_limits\[0\]: lower 1.0 must be below upper 0.5"):
        load_scenarios(write(replace(base, joint_limits=(JointLimit("elbow_joint", lower=1.0, upper=0.5),))), r)
    with pytest.raises(ConfigError, match=r"joint_limits\[0\].speed: must be positive"):
        load_scenarios(write(replace(base, joint_limits=(JointLimit("elbow_joint", speed=0.0),))), r)
    with pytest.raises(ModelFormatError, match="leaves no range"):  # outside the arm's own range
        load_scenarios(write(replace(base, joint_limits=(JointLimit("elbow_joint", lower=4.0),))), r)


def test_the_controllers_see_the_work_cell_and_the_metrics_count_against_it(robots, cpu_dynamics):
    """controlled_dynamics gives the controllers the arm with the scenario's limits (once per
    limits); a record 0.1 rad past the cell's range and 0.5 rad/s past its speed limit is counted
    by episode_metrics, which the arm's own limits would not."""
    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    s = replace(load_scenarios("a", r)[0], joint_limits=(JointLimit("shoulder_pan_joint", upper=0.2, speed=0.5),))
    limited = controlled_dynamics(dyn, s)
    assert limited is controlled_dynamics(dyn, s) and controlled_dynamics(dyn, replace(s, joint_limits=())) is dyn
    assert limited.robot.joint_range[0, 1] == 0.2 and dyn.robot.joint_range[0, 1] == r.joint_range[0, 1]
    T = 5
    q = np.tile(r.home_q, (T, 1))
    q[2:, 0] = 0.3
    qd = np.zeros((T, r.n))
    qd[3, 0] = 1.0
    record = {"q": q, "qd": qd, "tau": np.zeros((T, r.n)), "fault": np.zeros(T), "t": np.arange(T) * r.timestep,
              "flange_pos": np.zeros((T, 3)), "flange_ref": np.zeros((T, 3))}
    m = episode_metrics(r, dyn, s, record)
    assert m["position_violation_steps"] == 3 and m["worst_position_excess_rad"] == pytest.approx(0.1)
    assert m["speed_violation_steps"] == 1 and m["worst_speed_excess_rad_s"] == pytest.approx(0.5)


def test_the_episode_ends_before_its_preview(robots):
    """A reference with a preview samples the path past the episode's end; the episode's steps
    are the duration's, and the first samples equal those of the reference without it."""
    r = robots["ur5e"]
    s = load_scenarios("a", r)[0]
    short = joint_reference(r, s.path, 1.0, r.timestep)
    longer = joint_reference(r, s.path, 1.0, r.timestep, preview=PREVIEW)
    assert longer.steps == short.steps == len(short.t) == 1000
    assert len(longer.t) == 1500
    np.testing.assert_allclose(longer.q[:1000], short.q, atol=1e-9)
