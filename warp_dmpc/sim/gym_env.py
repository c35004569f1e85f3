"""The disturbed plant as a Gymnasium environment (the optional `gym` extra), for people who compare
learned controllers on the same scenarios.

    env = DisturbedArmEnv("ur5e", scenario="a")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(tau)

One step is one control step of the scenario's plant (the robot's timestep). The action is the
joint torque command, within the torque limits (the plant saturates it there as an actuator would).
The observation is the measured state and the reference at this step: (q, qd, q_ref, qd_ref),
float64 [4n]. The reward is minus the flange's distance from its reference, in metres. An episode
is `terminated` when the arm passes a joint range or speed limit (by more than the noise of the
measurement: 1e-3 rad, 1e-2 rad/s) or MuJoCo diverges; `truncated` at the scenario's end. `info`
holds the time, the link wrenches applied this step [n, 6], the flange error and which limit was
passed. `reset(seed=...)` draws the scenario's randomisation (payload, link masses, friction,
disturbance magnitudes and onsets) from the seed unless `randomize=False`.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import mujoco
import numpy as np

from warp_dmpc.robots.model import RobotModel, as_robot
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.plant import Plant, PlantDivergedError
from warp_dmpc.sim.scenarios import Randomization, load_scenarios

RANGE_SLACK = 1e-3  # rad: a breach beyond the measurement's noise
SPEED_SLACK = 1e-2  # rad/s


class DisturbedArmEnv(gym.Env):
    """One scenario of `robot` (a shipped name, an MJCF or URDF path, or a RobotModel) as an episode."""

    metadata = {"render_modes": []}

    def __init__(self, robot: str | RobotModel = "ur5e", scenario: str = "a", max_duration: float | None = None,
                 randomize: bool = True):
        self.robot = as_robot(robot)
        (self.scenario,) = load_scenarios(scenario, self.robot)
        if max_duration is not None:
            self.scenario = replace(self.scenario, duration=min(self.scenario.duration, float(max_duration)))
        self.randomize = randomize
        r, n = self.robot, self.robot.n
        self.reference = joint_reference(r, self.scenario.path, self.scenario.duration, r.timestep)
        self.steps = self.reference.steps
        limit = np.where(np.isfinite(r.torque_limit), r.torque_limit, np.finfo(np.float64).max)
        self.action_space = gym.spaces.Box(-limit, limit, (n,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4 * n,), np.float64)
        self.plant: Plant | None = None
        self.k = 0
        self._wrench = np.zeros((0, n, 6))

    def _observation(self, q, qd) -> np.ndarray:
        k = min(self.k, self.steps - 1)
        return np.concatenate([q, qd, self.reference.q[k], self.reference.qd[k]])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        scenario = Randomization().apply(self.scenario, self.np_random) if self.randomize else self.scenario
        self.plant = Plant(self.robot, scenario.uncertainty, scenario.disturbances, self.robot.timestep,
                           seed=int(self.np_random.integers(2**63)))
        self.plant.reset(self.reference.q[0], self.reference.qd[0])
        self._wrench = self.plant.schedule(self.steps)
        self._site = mujoco.mj_name2id(self.plant.model, mujoco.mjtObj.mjOBJ_SITE, self.robot.flange_site)
        self.k = 0
        q, qd = self.plant.measure()
        return self._observation(q, qd), {"t": 0.0}

    def step(self, action):
        if self.plant is None:
            raise RuntimeError("DisturbedArmEnv.step: call reset() first")
        tau = np.asarray(action, dtype=np.float64).reshape(self.robot.n)
        k = self.k
        info = {"t": float(self.reference.t[k]), "wrench": self._wrench[k].copy(), "limit": None}
        try:
            self.plant.step(tau)
        except PlantDivergedError:
            info["limit"] = "diverged"
        self.k = k + 1
        q, qd = self.plant.measure()
        mujoco.mj_kinematics(self.plant.model, self.plant.data)
        target = self.reference.flange_pos[min(k + 1, self.steps - 1)]
        error = float(np.linalg.norm(self.plant.data.site_xpos[self._site] - target))
        info["flange_error_m"] = error
        r = self.robot
        true_q, true_qd = self.plant.q, self.plant.qd
        if info["limit"] is None and np.any((true_q < r.joint_range[:, 0] - RANGE_SLACK) |
                                            (true_q > r.joint_range[:, 1] + RANGE_SLACK)):
            info["limit"] = "joint range"
        if info["limit"] is None and np.any(np.abs(true_qd) > r.velocity_limit + SPEED_SLACK):
            info["limit"] = "speed"
        terminated = info["limit"] is not None
        truncated = not terminated and self.k >= self.steps
        reward = -error if np.isfinite(error) else -1.0
        return self._observation(q, qd), reward, terminated, truncated, info
