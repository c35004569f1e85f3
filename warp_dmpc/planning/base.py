"""The planner interface: what every MPC solver takes and returns, so the cascade, the benchmarks
and the value learner use any of them alike (after MJPC's planner split: a planner sees a state and
a reference, and hands back a plan)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from warp_dmpc.core.config import multiple_of


class Planner(Protocol):
    """A receding-horizon planner over `horizon` stages of `dt_mpc` seconds.

    reset(q): start over from holding the joint angles q [n] (no warm start, no multipliers).
    expand_about(states): the states [N+1, 2n] its model may be linearised about for the next
        solve (the shifted previous plan); planners that expand their model themselves ignore it.
    solve(x0, reference): plan from x0 [2n] along reference [N+1, 2n] (the stage times)."""

    horizon: int
    dt_mpc: float

    def reset(self, q: np.ndarray) -> None: ...

    def expand_about(self, states: np.ndarray) -> None: ...

    def solve(self, x0: np.ndarray, reference: np.ndarray) -> SolveResult: ...


@dataclass
class SolveResult:
    control: np.ndarray  # [n] the first planned control: u_L
    state: np.ndarray  # [2n] the first planned state after it: x_d
    plan: np.ndarray  # [N+1, 2n] planned states at the stages
    controls: np.ndarray  # [N, n]
    setpoint: np.ndarray  # [2n] x_zeta
    cost: float
    violation: float  # largest tightened-constraint value over the plan (> 0: violated)
    terminal_violation: float
    seconds: float
    timing: dict = field(default_factory=dict)  # seconds per phase of the solve
    fault: str = ""  # why the iterations stopped early (the plan is then the best finite one)
    adjoint: np.ndarray | None = None  # [N+1, 2n] dJ/dx_i along the plan (solve(adjoint=True)): the
    # gradient of the cost-to-go from each stage, the value function's Sobolev target
    iterations: int = 0  # the solver's steps in this solve
    stationarity: float = float("nan")  # relative KKT stationarity at the solve's last linearisation
    # point (the returned plan once converged; its warm start after one real-time iteration); nan: not measured


def check_stage_steps(where: str, dt_mpc: float, robot, dt_ctrl: float | None = None) -> None:
    """A planner's dt_mpc a whole multiple of the robot's plant step (and of the control step,
    when given): a ConfigError naming both otherwise."""
    for step, name in ((robot.timestep, "plant step"), (dt_ctrl, "control step")):
        if step is not None:
            multiple_of(f"{where}.dt_mpc", dt_mpc, step, name)
