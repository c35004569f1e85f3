"""Benchmarks. Each returns rows of figures; the CLI prints them as a table and writes JSON."""

from __future__ import annotations

import os
import time

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from .dynamics import ArmDynamics
from .robots.model import RobotModel


def _best_time(fn, repeats: int) -> float:
    """Median wall time of `fn` over `repeats` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench_dynamics(
    robot_name: str = "ur5e", batch_sizes=(1, 16, 256), horizon: int = 30, repeats: int = 20, device: str = "cpu"
) -> list[dict]:
    """Warp rollout (forward, forward + backward) against `mujoco.rollout` on the same K x T steps.

    All rollouts start at the home pose with random torques around gravity compensation; MuJoCo
    applies them through the model's torque motors. Figures are sample-steps per second.
    """
    robot = RobotModel.from_mjcf(robot_name)
    dyn = ArmDynamics(robot, device)
    model = robot.mjmodel()
    data = mujoco.MjData(model)
    n = robot.n
    cores = os.cpu_count() or 1
    rng = np.random.default_rng(0)
    runners = {1: mj_rollout.Rollout(nthread=1), cores: mj_rollout.Rollout(nthread=cores)}
    rows = []
    for K in batch_sizes:
        x0 = np.tile(np.concatenate([robot.home_q, np.zeros(n)]), (K, 1))
        gravity = dyn.bias_forces(x0[:, :n], x0[:, n:])
        tau = gravity[:, None, :] + rng.normal(0.0, 1.0, (K, horizon, n))
        problem = dyn.rollout_problem(K, horizon)
        problem.forward(x0, tau)
        seed = np.ones((K, horizon + 1, 2 * n))
        t_fwd = _best_time(problem.launch, repeats)
        t_fwd_bwd = _best_time(lambda: (problem.launch(), problem.backward(seed)), repeats)

        mujoco.mj_resetDataKeyframe(model, data, 0)  # keyframe 0 is the home pose, as x0
        state0 = np.zeros(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(model, data, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        states = np.tile(state0, (K, 1))
        ctrl = np.ascontiguousarray(tau)
        t_mj = {
            threads: _best_time(lambda r=runner, d=datas: r.rollout(model, d, states, ctrl), repeats)
            for threads, runner in runners.items()
            for datas in [[mujoco.MjData(model) for _ in range(threads)]]
        }
        steps = K * horizon
        rows.append(
            {
                "K": K,
                "horizon": horizon,
                "warp_forward_steps_per_s": steps / t_fwd,
                "warp_forward_backward_steps_per_s": steps / t_fwd_bwd,
                "warp_forward_ms": t_fwd * 1e3,
                "warp_forward_backward_ms": t_fwd_bwd * 1e3,
                "mujoco_1_thread_steps_per_s": steps / t_mj[1],
                f"mujoco_{cores}_threads_steps_per_s": steps / t_mj[cores],
                "warp_forward_vs_mujoco_1_thread": t_mj[1] / t_fwd,
                "backward_cost_vs_forward": (t_fwd_bwd - t_fwd) / t_fwd,
            }
        )
    return rows
