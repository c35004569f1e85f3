"""Saturation by Gauss's principle of least constraint (control/saturation.py): the QP's solution
against an independent bounded least-squares solver and its KKT conditions, the clip as the
special case of a diagonal inertia, and the inversion applying it where its torque passes a limit."""

from dataclasses import replace

import numpy as np
import pytest

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion, DynamicInversionConfig
from warp_dmpc.control.registry import preset
from warp_dmpc.control.saturation import least_constraint_torque
from warp_dmpc.core.config import ConfigError
from warp_dmpc.jobs.evaluate import episode_seed
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.scenarios import builtin_scenarios


def _commands(robot, dyn, rng, count=8):
    """(mass [n, n], command [n]) pairs at random joint angles, each passing some limits 1.2-3x."""
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    q = rng.uniform(np.maximum(lo, -3.0), np.minimum(hi, 3.0), size=(count, robot.n))
    limit = robot.torque_limit
    tau = limit * rng.uniform(-3.0, 3.0, size=(count, robot.n))
    return dyn.mass_matrix(q), tau, limit


def _m_error(tau, command, mass):
    """(tau - command)^T M^-1 (tau - command): the acceleration's distance from the commanded one, in M."""
    d = tau - command
    return float(d @ np.linalg.solve(mass, d))


@pytest.mark.parametrize("name", ["ur5e", "panda"])
def test_the_least_constraint_torque_solves_its_qp(robots, cpu_dynamics, rng, name):
    """Against scipy's bounded least squares (BVLS) on min ||L^-1 (tau - tau_c)||, M = L L^T, to
    1e-9 of the limit; and the KKT conditions of min (tau - tau_c)^T M^-1 (tau - tau_c) in the box:
    the gradient vanishes on the free joints and points out of the box on the bound ones."""
    lsq_linear = pytest.importorskip("scipy.optimize").lsq_linear
    robot = robots[name]
    masses, commands, limit = _commands(robot, cpu_dynamics[name], rng)
    for mass, command in zip(masses, commands):
        tau = least_constraint_torque(command, mass, limit)
        a = np.linalg.inv(np.linalg.cholesky(mass))
        reference = lsq_linear(a, a @ command, bounds=(-limit, limit), method="bvls", tol=1e-14).x
        np.testing.assert_allclose(tau, reference, atol=1e-9 * limit.max())
        assert np.all(np.abs(tau) <= limit)
        grad = np.linalg.solve(mass, tau - command)
        scale = np.abs(np.linalg.solve(mass, command)).max()
        upper, lower = tau >= limit - 1e-9, tau <= -limit + 1e-9
        free = ~(upper | lower)
        assert np.all(np.abs(grad[free]) <= 1e-9 * scale)
        assert np.all(grad[upper] <= 1e-9 * scale) and np.all(grad[lower] >= -1e-9 * scale)
        clipped = np.clip(command, -limit, limit)
        assert _m_error(tau, command, mass) <= _m_error(clipped, command, mass) * (1 + 1e-12)


def test_within_the_limits_the_torque_is_kept_and_a_diagonal_inertia_gives_the_clip(rng):
    """The QP decouples when M is diagonal, and each joint's nearest torque is then its clip."""
    limit = np.array([150.0, 150.0, 28.0])
    mass = np.array([[2.0, 0.6, 0.1], [0.6, 1.0, 0.2], [0.1, 0.2, 0.3]])
    inside = np.array([100.0, -149.0, 27.9])
    assert np.array_equal(least_constraint_torque(inside, mass, limit), inside)
    command = np.array([400.0, -20.0, 60.0])
    np.testing.assert_allclose(least_constraint_torque(command, np.diag([2.0, 1.0, 0.3]), limit),
                               np.clip(command, -limit, limit), atol=1e-9)
    coupled = least_constraint_torque(command, mass, limit)
    assert not np.allclose(coupled, np.clip(command, -limit, limit))  # the coupling moves the free joint
    assert _m_error(coupled, command, mass) < 0.9 * _m_error(np.clip(command, -limit, limit), command, mass)


def test_the_inversion_saturates_by_least_constraint_and_the_clip_stays_an_option(cpu_dynamics):
    """A command that passes the UR5e's limits (its first step, f_hat = 0): the inversion returns the
    least-constraint torque of its unsaturated command, whose acceleration (the Warp forward
    dynamics) is nearer the commanded one in the M metric than the clip's; saturation = "clip"
    returns the clip."""
    dyn = cpu_dynamics["ur5e"]
    q, qd = np.array([0.2, -1.4, 1.3, -1.2, -1.5, 0.1]), np.zeros(6)
    q_ref, qd_ref, qdd_ref = q + np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.2]), np.zeros(6), np.zeros(6)
    lam = gamma = 20.0
    e = q - q_ref
    command = dyn.inverse_dynamics(q[None], qd[None], (qdd_ref - gamma * lam * e)[None])[0]  # s = lam e, ed = 0
    limit = dyn.robot.torque_limit
    assert np.any(np.abs(command) > limit)
    mass = dyn.mass_matrix(q[None])[0]
    torques = {}
    for mode in ("least-constraint", "clip"):
        ctrl = AdaptiveDynamicInversion(dyn, DynamicInversionConfig(saturation=mode))
        torques[mode], info = ctrl.track(q, qd, q_ref, qd_ref, qdd_ref)
        assert info.saturated
    np.testing.assert_allclose(torques["clip"], np.clip(command, -limit, limit), rtol=1e-9)
    np.testing.assert_allclose(torques["least-constraint"], least_constraint_torque(command, mass, limit), rtol=1e-9)
    accel = {mode: dyn.forward_dynamics(q[None], qd[None], tau[None])[0] for mode, tau in torques.items()}
    wanted = dyn.forward_dynamics(q[None], qd[None], command[None])[0]
    gap = {mode: float((a - wanted) @ mass @ (a - wanted)) for mode, a in accel.items()}
    assert gap["least-constraint"] < 0.95 * gap["clip"]  # (0.91 here)


def test_an_unknown_saturation_mode_is_one_line():
    with pytest.raises(ConfigError, match="controller.saturation: expected one of least-constraint, clip, got 'soft'"):
        replace(DynamicInversionConfig(), saturation="soft").validate()


@pytest.mark.slow
def test_least_constraint_keeps_the_pandas_range_where_the_clip_crossed_it(robots, cpu_dynamics):
    """The deep MPC (its defaults, f_hat from zero) on `dmpc evaluate --robot panda`'s nominal episode
    of scenario i, its first 6 s, under f's mass-scaled 24.7 N (i's noise before its fit to the
    Panda's torque, which can take 106 % of joint 2's): its plans hold joint 4 at the work cell's
    range while the shoulder brakes at its 87 N m limit under the noise. Clipped, the shoulder's
    deficit moved joint 4 past the range (110 steps by 6 s, by up to 9.9 mrad); saturated by least
    constraint, no step passes it."""
    robot, dyn = robots["panda"], cpu_dynamics["panda"]
    built = builtin_scenarios(robot, ["f", "i"])
    scenario = replace(built["i"], duration=6.0, disturbances=built["f"].disturbances)
    ref = joint_reference(robot, scenario.path, scenario.duration, robot.timestep, preview=PREVIEW)
    seed = episode_seed(0, 0, "i")
    steps = {}
    for mode in ("least-constraint", "clip"):
        deep = preset("deep-mpc")
        config = replace(deep, inner=replace(deep.inner, saturation=mode))
        ctrl = scenario_controller(dyn, config, scenario, robot.timestep, seed)
        record = run_episode(robot, dyn, ref, EpisodeSpec(scenario, seed, robot.timestep, config), controller=ctrl)
        steps[mode] = episode_metrics(robot, dyn, scenario, record)["position_violation_steps"]
    assert steps["least-constraint"] == 0 and steps["clip"] >= 20, steps
