"""The joint-space reference that flows from the scenarios' paths (sim/paths.py, inverse
kinematics) to every controller and planner."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class JointReference:
    """A joint reference on the grid t_k = k dt, k = 0 .. N-1 (N = round(duration / dt)).

    t [T]; q, qd, qdd [T, n]; flange_pos, flange_vel, flange_acc [T, 3]: the Cartesian target and its
    derivatives; flange_rot: the orientation target [3, 3] when the task holds the orientation
    (task == "pose"), else [T, 3, 3] the orientation the reference happens to have. All float64.
    task: "pose" (n >= 6), "plane" (planar arm, in-plane position) or "position".
    stats: accuracy and timing figures (max_position_error, max_orientation_error, nodes, seconds).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    flange_pos: np.ndarray
    flange_rot: np.ndarray
    flange_vel: np.ndarray
    flange_acc: np.ndarray
    task: str = "pose"
    stats: dict = field(default_factory=dict)
    episode_steps: int | None = None  # the episode's control steps; the samples after them are a
    # preview of the path that a planner looks ahead into at the episode's end (None: all samples)

    @property
    def steps(self) -> int:
        """The episode's length in control steps (the preview excluded)."""
        return len(self.t) if self.episode_steps is None else self.episode_steps
