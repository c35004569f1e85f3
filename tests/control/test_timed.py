"""`step(t, q, qd)` for a user's own robot loop, against a fake torque-controlled driver standing
for a real one (its clock jitters, it may skip a period)."""

from dataclasses import replace

import numpy as np
import pytest

from warp_dmpc.control.registry import build_controller, preset
from warp_dmpc.control.timed import TimedController
from warp_dmpc.core.config import ConfigError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots import RobotModel
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.scenarios import load_scenarios


class FakeDriver:
    """What an adapter to a torque-controlled arm offers: read() -> (t, q, qd), write(tau). The
    simulated plant stands for the arm; its clock starts at 100 s and jitters by `jitter` periods."""

    def __init__(self, robot, scenario, reference, jitter=0.0, seed=0):
        self.plant = Plant(robot, scenario.uncertainty, scenario.disturbances, robot.timestep)
        self.plant.reset(reference.q[0], reference.qd[0])
        self.plant.schedule(reference.steps)
        self.dt, self.k, self.jitter = robot.timestep, 0, jitter
        self.rng = np.random.default_rng(seed)

    def read(self):
        noise = self.rng.uniform(-self.jitter, self.jitter) * self.dt
        return 100.0 + self.k * self.dt + noise, *self.plant.measure()

    def write(self, tau):
        self.plant.step(tau)
        self.k += 1


@pytest.fixture(scope="module")
def setup():
    robot = RobotModel.from_mjcf("planar2")
    scenario = replace(load_scenarios("a", robot)[0], duration=0.3)
    return robot, ArmDynamics(robot), scenario, joint_reference(robot, scenario.path, 0.3, robot.timestep)


def _run(setup, jitter):
    robot, dyn, scenario, ref = setup
    driver = FakeDriver(robot, scenario, ref, jitter)
    ctrl = TimedController(build_controller(dyn, preset("adaptive"), dt=robot.timestep, seed=0), robot.timestep)
    ctrl.reset(ref, t0=100.0)
    torques = []
    for _ in range(ref.steps + 5):  # 5 periods past the reference's end: its last point held
        t, q, qd = driver.read()
        torques.append(ctrl.step(t, q, qd))
        driver.write(torques[-1])
    return ctrl, np.array(torques), driver


def test_a_jittering_clock_gives_the_torques_of_the_step_grid(setup):
    """The same torques with and without +-0.2 periods of jitter: each stamp is its step."""
    exact, tau_exact, driver = _run(setup, 0.0)
    jittered, tau_jittered, _ = _run(setup, 0.2)
    np.testing.assert_array_equal(tau_exact, tau_jittered)
    assert exact.missed == 0 and exact.held == 5 and exact.steps == setup[3].steps + 5
    robot, dyn, _, ref = setup
    error = np.abs(driver.plant.q - ref.q[-1]).max()
    assert error < 1e-3  # the arm followed the reference to its end (rad)


def test_skipped_periods_are_counted_and_bad_stamps_refused(setup):
    robot, dyn, _, ref = setup
    ctrl = TimedController(build_controller(dyn, preset("adaptive"), dt=robot.timestep), robot.timestep)
    with pytest.raises(ConfigError, match="reset"):
        ctrl.step(0.0, ref.q[0], ref.qd[0])
    ctrl.reset(ref, t0=1.0)
    ctrl.step(1.0, ref.q[0], ref.qd[0])
    ctrl.step(1.0 + 3 * robot.timestep, ref.q[3], ref.qd[3])  # two periods without a step
    assert ctrl.missed == 2
    for t, message in ((1.0, "not after"), (1.0 + 4.5 * robot.timestep, "periods from"), (float("nan"), "finite")):
        with pytest.raises(ConfigError, match=message):
            ctrl.step(t, ref.q[3], ref.qd[3])
    with pytest.raises(ConfigError, match="dt"):
        TimedController(ctrl.controller, dt=0.0)


@pytest.mark.parametrize("period", [0.001, 0.002])
def test_the_deep_mpc_runs_at_a_1_and_a_2_ms_control_period_on_a_1_ms_plant(setup, period):
    """libfranka's 1 ms and a UR e-series' 2 ms: the plant steps at its 1 ms through each period,
    the MPC replans every dt_mpc = 10 ms (5 periods at 2 ms), and the arm follows the reference."""
    robot, dyn, scenario, _ = setup
    ref = joint_reference(robot, scenario.path, scenario.duration, period)
    plant = Plant(robot, scenario.uncertainty, scenario.disturbances, dt_ctrl=period)
    plant.reset(ref.q[0], ref.qd[0])
    plant.schedule(ref.steps)
    cascade = build_controller(dyn, preset("deep-mpc"), dt=period)
    ctrl = TimedController(cascade, dt=period)
    ctrl.reset(ref, t0=0.0)
    for k in range(ref.steps):
        plant.step(ctrl.step(k * period, *plant.measure()))
    assert cascade.hold == round(0.01 / period) and cascade.summary()["replans"] == ref.steps // cascade.hold
    assert np.abs(plant.q - ref.q[ref.steps - 1]).max() < 1e-3
    with pytest.raises(ConfigError, match="multiple"):  # a dt_mpc that is no whole number of periods
        build_controller(dyn, replace(preset("deep-mpc"), gauss_newton=replace(preset("deep-mpc").gauss_newton,
                                                                             dt_mpc=0.005)), dt=0.002)
    with pytest.raises(ConfigError, match="multiple of the plant step"):
        Plant(robot, dt_ctrl=0.0015)
