"""The disturbed plant as a Gymnasium environment: Gymnasium's own checker, seeded resets, a limit
breach as `terminated`, the scenario's end as `truncated`."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="the gym extra: pip install -e '.[gym]'")

from warp_dmpc.dynamics.arm import ArmDynamics  # noqa: E402
from warp_dmpc.sim.gym_env import DisturbedArmEnv  # noqa: E402


@pytest.fixture(scope="module")
def env():
    return DisturbedArmEnv("planar2", scenario="a", max_duration=0.05)


def test_gymnasiums_env_checker_passes(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)


def test_a_seed_draws_the_same_episode_and_holding_the_reference_runs_to_the_end(env):
    dyn = ArmDynamics(env.robot)
    def fall(seed):  # 20 steps without torque: the randomised masses and friction show
        env.reset(seed=seed)
        return [env.step(np.zeros(env.robot.n))[0] for _ in range(20)][-1]

    np.testing.assert_array_equal(fall(7), fall(7))
    assert not np.array_equal(fall(7), fall(8))
    obs, _ = env.reset(seed=7)
    n, steps, rewards = env.robot.n, 0, []
    while True:
        q, qd = obs[:n], obs[n:2 * n]
        tau = dyn.bias_forces(q[None], qd[None])[0]  # gravity compensation: the arm stays near home
        obs, reward, terminated, truncated, info = env.step(tau)
        steps, rewards = steps + 1, rewards + [reward]
        assert info["wrench"].shape == (n, 6) and info["flange_error_m"] == -reward
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == env.steps
    assert max(-r for r in rewards) < 0.01  # metres: the path barely moves in 50 ms


def test_passing_a_speed_limit_terminates_the_episode():
    env = DisturbedArmEnv("planar2", scenario="a", max_duration=1.0)
    env.reset(seed=0)
    for _ in range(env.steps):
        _, _, terminated, truncated, info = env.step(env.action_space.high)  # full torque: the arm spins up
        if terminated or truncated:
            break
    assert terminated and info["limit"] == "speed"
