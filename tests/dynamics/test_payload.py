"""The payload regressor (dynamics/payload.py) against MuJoCo's inverse dynamics of the plant's own
payload body, and its recursive least squares against a payload it is shown."""

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from warp_dmpc.control.cascade import CascadeConfig
from warp_dmpc.control.registry import preset
from warp_dmpc.core.config import ConfigError, from_dict, to_dict
from warp_dmpc.dynamics.payload import (
    PathRegressors,
    PayloadEstimateConfig,
    PayloadEstimator,
    payload_regressor,
    payload_torque,
)
from warp_dmpc.jobs.check import random_states
from warp_dmpc.robots import SHIPPED_ROBOTS
from warp_dmpc.sim.disturbances import Uncertainty
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.scenarios import load_scenarios


def _mujoco_payload_torque(robot, com, radius, mass, q, qd, qdd):
    """[K, n] what the plant's payload body (a sphere of `radius` at `com` in the flange frame) adds
    to mj_inverse's torque at each (q, qd, qdd)."""
    plant = Plant(robot, Uncertainty(payload_com=com, payload_radius=radius), (), robot.timestep, seed=0)
    m, d = plant.model, mujoco.MjData(plant.model)
    out = np.zeros_like(q)
    for k in range(len(q)):
        taus = []
        for payload in (0.0, mass):
            plant.set_payload(payload)
            d.qpos[plant.qadr], d.qvel[plant.dofs], d.qacc[plant.dofs] = q[k], qd[k], qdd[k]
            mujoco.mj_inverse(m, d)
            taus.append(d.qfrc_inverse[plant.dofs].copy())
        out[k] = taus[1] - taus[0]
    return out


@pytest.mark.parametrize("name", SHIPPED_ROBOTS)
def test_the_regressor_is_mujocos_payload_torque(robots, cpu_dynamics, name):
    """Exact for a point mass on the flange; within 1.5 % of the largest torque for one 5 cm out with
    a 3 cm sphere's inertia (the terms of order m |c|^2 the linear regressor leaves out)."""
    robot, dyn = robots[name], cpu_dynamics[name]
    s = random_states(robot, 30, seed=1)
    qdd = np.random.default_rng(2).normal(size=s["q"].shape) * 3.0
    mass = 3.0
    for com, radius, rel in (((0.0, 0.0, 0.0), 1e-9, 1e-7), ((0.02, -0.01, 0.05), 0.03, 0.015)):
        want = _mujoco_payload_torque(robot, com, radius, mass, s["q"], s["qd"], qdd)
        got = payload_torque(dyn, [mass, *(mass * np.array(com))], s["q"], s["qd"], qdd)
        assert np.abs(got - want).max() <= rel * np.abs(want).max()
    # linear in theta, so a payload of nothing needs nothing
    assert not np.any(payload_regressor(dyn, s["q"], s["qd"], qdd) @ np.zeros(4))


def test_the_estimate_recovers_a_payload_from_the_torque_it_needs(robots, cpu_dynamics):
    """Shown the torque a 5 kg payload 5 cm out needs along scenario h's eight (one sample per 10 ms,
    with torque noise of 1 N m), the least squares over its 0.3 s window finds its mass within 3 % and
    its offset within 1 cm; then the payload is dropped and within a second the estimate has let it go."""
    robot, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    s = load_scenarios("h", robot)[0]
    ref = joint_reference(robot, s.path, s.duration, robot.timestep)
    theta = np.array([5.0, 0.0, 0.0, 0.25])
    rng = np.random.default_rng(0)
    est = PayloadEstimator(dyn)
    idx = np.arange(2000, 3000, 10)
    need = payload_torque(dyn, theta, ref.q[idx], ref.qd[idx], ref.qdd[idx])
    for k, tau in zip(idx, need):
        est.update(ref.q[k], ref.qd[k], ref.qdd[k], tau + rng.normal(0.0, 1.0, robot.n), 0.01)
    assert est.mass == pytest.approx(5.0, rel=0.03)
    assert abs(est.theta[3] / est.mass - 0.05) < 0.01
    held = est.theta.copy()  # a sample with a NaN (a lost measurement) is passed over
    est.update(np.full(robot.n, np.nan), ref.qd[k], ref.qdd[k], need[-1], 0.01)
    est.update(ref.q[k], ref.qd[k], ref.qdd[k], np.full(robot.n, np.inf), 0.01)
    assert np.array_equal(est.theta, held)
    np.testing.assert_allclose(est.torque(ref.q[idx], ref.qd[idx], ref.qdd[idx]), need, atol=0.03 * np.abs(need).max())
    for k in range(3000, 4000, 10):  # dropped: what it sees needs nothing
        est.update(ref.q[k], ref.qd[k], ref.qdd[k], rng.normal(0.0, 1.0, robot.n), 0.01)
    assert est.mass < 0.3  # (e^-3.3 of the 5 kg left after 1 s of a 0.3 s window, and the noise)
    est.reset()
    assert not est.theta.any()
    # torques no payload makes (2 N m on the base or the wrist 1 alone) are fitted with the centre of
    # mass on the reach (0.2 m), where unbounded it went metres out
    for joint in (0, 3):
        est.reset()
        for k in range(2000, 2300, 10):
            est.update(ref.q[k], ref.qd[k], ref.qdd[k], -2.0 * np.eye(robot.n)[joint], 0.01)
        reach = np.linalg.norm(est.theta[1:]) / est.mass
        assert est.mass > 0.01 and reach <= 0.2 and reach == pytest.approx(0.2, rel=1e-5)
    # a torque no payload the arm is rated for makes (a 40 kg payload's, 8x the UR5e's 5): bounded at 3x
    # the rated mass, the centre of mass as fitted
    est.reset()
    for k, tau in zip(idx, need):
        est.update(ref.q[k], ref.qd[k], ref.qdd[k], 8.0 * tau, 0.01)
    assert est.mass == pytest.approx(15.0, rel=1e-12) and abs(est.theta[3] / est.mass - 0.05) < 0.002
    with pytest.raises(ConfigError, match="payload.max_mass"):
        PayloadEstimateConfig(max_mass=0.0).validate()
    with pytest.raises(ConfigError, match="payload.window"):
        PayloadEstimateConfig(window=0.0).validate()
    with pytest.raises(ConfigError, match="payload.reach"):
        PayloadEstimateConfig(reach=-1.0).validate()
    # the cascade's own, as a TOML config would set it
    deep = preset("deep-mpc")
    assert deep.payload == PayloadEstimateConfig()
    assert from_dict(CascadeConfig, {**to_dict(deep), "payload": {"reach": 0.5}}).payload.reach == 0.5
    with pytest.raises(ConfigError, match="deep-mpc.payload.window"):
        replace(deep, payload=PayloadEstimateConfig(window=-1.0)).validate("deep-mpc")


def test_the_path_regressors_are_the_regressor_at_each_rate(robots, cpu_dynamics):
    """The cached regressors of a path, asked for in any order and again, are the regressor of its
    samples passed at rates 1, 1/2 and 0 (at rate s: s qd and s^2 qdd)."""
    robot, dyn = robots["panda"], cpu_dynamics["panda"]
    s = load_scenarios("h", robot)[0]
    ref = joint_reference(robot, s.path, 1.0, robot.timestep)
    cache = PathRegressors(dyn, ref)
    for idx in (np.array([40, 3, 3, 200]), np.array([200, 41, 3])):
        got = cache.at(idx, (1.0, 0.5, 0.0))
        for row, rate in zip(got, (1.0, 0.5, 0.0)):
            want = payload_regressor(dyn, ref.q[idx], rate * ref.qd[idx], rate ** 2 * ref.qdd[idx])
            np.testing.assert_allclose(row, want, rtol=1e-6, atol=1e-8)
