"""The plant's uncertainty and disturbances against analytic values and MuJoCo's own quantities."""

import math

import mujoco
import numpy as np
import pytest

from warp_dmpc.core.config import ConfigError, dumps_toml, from_dict, to_dict
from warp_dmpc.core.errors import UnknownLinkError
from warp_dmpc.sim.disturbances import PayloadChange, Uncertainty, WrenchDisturbance
from warp_dmpc.sim.plant import Plant, WrenchProfile


def _profile(**kw):
    return WrenchProfile(WrenchDisturbance("forearm_link", force=(10.0, 0, 0), **kw), np.random.default_rng(0))


def test_wrench_profiles_are_the_documented_functions():
    t = np.array([0.5, 1.0, 1.25, 1.5, 2.0, 3.2])
    np.testing.assert_allclose(_profile(profile="step", start=1.0)(t)[:, 0], [0, 10, 10, 10, 10, 10])
    np.testing.assert_allclose(_profile(profile="step", start=1.0, end=2.0)(t)[:, 0], [0, 10, 10, 10, 0, 0])
    np.testing.assert_allclose(_profile(profile="ramp", start=1.0, ramp_time=1.0)(t)[:, 0], [0, 0, 2.5, 5, 10, 10])
    sin = _profile(profile="sinusoid", start=1.0, frequency=2.0)(t)[:, 0]
    np.testing.assert_allclose(sin, np.where(t >= 1, 10 * np.sin(2 * np.pi * 2 * (t - 1)), 0), atol=1e-12)
    imp = _profile(profile="impulse_train", start=1.0, period=1.0, width=0.3)(t)[:, 0]
    np.testing.assert_allclose(imp, [0, 10, 10, 0, 10, 10])
    assert np.all(_profile(profile="step")(t)[:, 1:] == 0)


def test_noise_profile_has_the_set_std_and_bandwidth():
    p = WrenchProfile(WrenchDisturbance("*", "noise", force=(25.0, 5.0, 0.0), bandwidth=2.0), np.random.default_rng(1))
    t = np.arange(0, 200, 0.01)
    w = p(t)
    assert w[:, 0].std() == pytest.approx(25.0, rel=0.15) and w[:, 1].std() == pytest.approx(5.0, rel=0.15)
    assert np.all(w[:, 2:] == 0)
    spectrum = np.abs(np.fft.rfft(w[:, 0]))
    freqs = np.fft.rfftfreq(len(t), 0.01)
    assert spectrum[freqs > 2.05].max() < 0.02 * spectrum.max()


def test_payload_adds_its_weight_at_the_flange(robots):
    """qfrc_bias at rest changes by -J_payload^T m g, and a payload change happens at its time."""
    r = robots["ur5e"]
    u = Uncertainty(payload_mass=2.0, payload_changes=(PayloadChange(0.005, 5.0),))
    plant = Plant(r, u)
    base = Plant(r)
    for p in (plant, base):
        mujoco.mj_forward(p.model, p.data)
    body = plant.payload_id
    jacp = np.zeros((3, plant.model.nv))
    mujoco.mj_jac(plant.model, plant.data, jacp, None, plant.data.xipos[body], body)
    expected = -jacp.T @ (2.0 * r.gravity)
    np.testing.assert_allclose(plant.data.qfrc_bias - base.data.qfrc_bias, expected, atol=1e-9)
    assert plant.payload_mass == 2.0
    for k in range(1, 8):  # the change at 5 ms holds from the start of control step 5 on
        plant.step(np.zeros(r.n))
        assert plant.payload_mass == (5.0 if k >= 5 else 2.0), k


def test_model_errors_are_applied(robots):
    r = robots["ur5e"]
    nominal = Plant(r)
    u = Uncertainty(link_mass_scale=1.2, link_scales={"forearm_link": 2.0}, damping_scale=2.0, friction_loss=0.3,
                    actuator_gain_error=0.1)
    plant = Plant(r, u)
    forearm = r.link_body_ids[2]
    assert plant.model.body_mass[forearm] == pytest.approx(2.4 * nominal.model.body_mass[forearm])
    assert plant.model.body_mass[r.link_body_ids[0]] == pytest.approx(1.2 * nominal.model.body_mass[r.link_body_ids[0]])
    np.testing.assert_allclose(plant.model.dof_damping, 2 * nominal.model.dof_damping)
    np.testing.assert_allclose(plant.model.dof_frictionloss, 0.3)
    tau_applied, _ = plant.step(np.full(r.n, 10.0))
    np.testing.assert_allclose(tau_applied, 11.0)
    biased = Plant(r, Uncertainty(torque_offset=-2.0))
    np.testing.assert_allclose(biased.step(np.full(r.n, 10.0))[0], 8.0)
    tau_applied, _ = plant.step(np.full(r.n, 1000.0))
    np.testing.assert_allclose(tau_applied, r.torque_limit)  # saturated at the actuator limit


def test_measurement_noise_statistics(robots):
    r = robots["planar2"]
    plant = Plant(r, Uncertainty(q_noise_std=0.01, qd_noise_std=0.1), seed=4)
    samples = np.array([np.concatenate(plant.measure()) - np.concatenate([plant.q, plant.qd]) for _ in range(4000)])
    np.testing.assert_allclose(samples[:, :2].std(axis=0), 0.01, rtol=0.06)
    np.testing.assert_allclose(samples[:, 2:].std(axis=0), 0.1, rtol=0.06)


def test_wrench_enters_as_jacobian_transpose(robots):
    """M (qacc_with - qacc_without) = J_com^T F for a step force on the forearm's centre of mass."""
    r = robots["ur5e"]
    force = np.array([5.0, -20.0, 40.0])
    d = (WrenchDisturbance("forearm_link", "step", force=tuple(force), start=0.0),)
    pushed, free = Plant(r, disturbances=d), Plant(r)
    wrench = pushed.schedule(1)
    np.testing.assert_allclose(wrench[0, 2, :3], force)
    _, qdd_pushed = pushed.step(np.zeros(r.n))
    _, qdd_free = free.step(np.zeros(r.n))
    m, data = free.model, free.data
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_resetData(m, data)
    data.qpos[:] = r.home_q
    mujoco.mj_forward(m, data)
    mujoco.mj_fullM(m, data, full)
    jacp = np.zeros((3, m.nv))
    body = r.link_body_ids[2]
    mujoco.mj_jac(m, data, jacp, None, data.xipos[body], body)
    np.testing.assert_allclose(full @ (qdd_pushed - qdd_free), jacp.T @ force, atol=1e-8)


def test_bad_plant_input(robots):
    r = robots["ur5e"]
    with pytest.raises(UnknownLinkError, match="unknown link 'elbow'"):
        Plant(r, disturbances=(WrenchDisturbance("elbow"),))
    with pytest.raises(UnknownLinkError, match="link_scales: unknown link 'tool'"):
        Plant(r, Uncertainty(link_scales={"tool": 2.0}))
    with pytest.raises(ConfigError, match="not a positive multiple of the plant step"):
        Plant(r, dt_ctrl=0.0015)
    with pytest.raises(ConfigError, match="disturbances\\[0\\].profile: unknown profile 'pulse'"):
        Plant(r, disturbances=(WrenchDisturbance("forearm_link", "pulse"),))
    with pytest.raises(ConfigError, match="width"):
        Plant(r, disturbances=(WrenchDisturbance("forearm_link", "impulse_train", period=0.1, width=0.2),))
    with pytest.raises(ConfigError, match="payload_mass: must be >= 0"):
        Plant(r, Uncertainty(payload_mass=-1.0))


def test_configs_round_trip_through_toml():
    import tomllib

    u = Uncertainty(payload_mass=1.5, payload_changes=(PayloadChange(3.0, 2.0),), link_scales={"forearm_link": 1.1})
    d = WrenchDisturbance("*", "noise", force=(25.0, 25.0, 25.0), end=math.inf)
    for cfg in (u, d):
        data = tomllib.loads(dumps_toml(to_dict(cfg)))
        assert from_dict(type(cfg), data) == cfg


def test_from_dict_names_the_bad_key_path():
    with pytest.raises(ConfigError, match="payload_changes\\[0\\].mass: expected a number"):
        from_dict(Uncertainty, {"payload_changes": [{"time": 1.0, "mass": "heavy"}]})
    with pytest.raises(ConfigError, match="payload_kg: unknown key"):
        from_dict(Uncertainty, {"payload_kg": 1.0})
    with pytest.raises(ConfigError, match="force: expected 3 values"):
        from_dict(WrenchDisturbance, {"link": "x", "force": [1.0, 2.0]})
    with pytest.raises(ConfigError, match="link: missing"):
        from_dict(WrenchDisturbance, {})


def test_plant_time_does_not_drift(robots):
    u = Uncertainty(payload_changes=(PayloadChange(7.3, 1.0),))
    plant = Plant(robots["planar2"], u)
    for _ in range(7300):
        plant.step(np.zeros(2))
    assert plant.time == pytest.approx(7.3, abs=1e-12) and plant.payload_mass == 1.0


def test_substeps_record_the_mean_wrench_of_the_control_step(robots):
    """dt_ctrl = 5 plant steps: a 3 ms impulse inside one control step is recorded as its mean."""
    d = (WrenchDisturbance("link2", "impulse_train", force=(10.0, 0, 0), start=0.011, period=1.0, width=0.003),)
    plant = Plant(robots["planar2"], disturbances=d, dt_ctrl=0.005)
    wrench = plant.schedule(4)
    np.testing.assert_allclose(wrench[:, 1, 0], [0.0, 0.0, 10.0 * 3 / 5, 0.0])
    for _ in range(4):
        plant.step(np.zeros(2))
    assert plant.time == pytest.approx(0.02)


def test_a_diverging_simulation_is_an_error(robots):
    from warp_dmpc.sim.plant import PlantDivergedError

    d = (WrenchDisturbance("wrist_3_link", "step", force=(1e12, 0, 0)),)
    plant = Plant(robots["ur5e"], disturbances=d)
    plant.schedule(100)
    with pytest.raises(PlantDivergedError, match="diverged at t = "):
        for _ in range(100):
            plant.step(np.zeros(6))
