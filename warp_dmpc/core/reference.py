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

    def paused(self, at: int, steps: int) -> "JointReference":
        """This reference with the task paused at sample `at` for `steps` samples (the point held at
        rest), the rest of it coming that much later; the episode's length unchanged. What a
        controller follows after a hold (control/realtime.py)."""
        at = min(max(at, 0), len(self.t) - 1)

        def held(a, zero=False):
            still = np.zeros_like(a[at: at + 1]) if zero else a[at: at + 1]
            return np.concatenate([a[:at], np.repeat(still, steps, axis=0), a[at:]])

        dt = self.t[1] - self.t[0] if len(self.t) > 1 else 0.0
        rot = self.flange_rot if self.flange_rot.ndim == 2 else held(self.flange_rot)
        return JointReference(self.t[0] + dt * np.arange(len(self.t) + steps), held(self.q), held(self.qd, True),
                              held(self.qdd, True), held(self.flange_pos), rot, held(self.flange_vel, True),
                              held(self.flange_acc, True), self.task, self.stats, self.steps)
