"""The controller interface: every controller, from computed torque to the full cascade, is driven
the same way by the episode loop, the benchmarks and a user's own robot loop:

    controller.reset(reference)            # once per episode, a JointReference on the control grid
    tau, info = controller.step(k, q, qd)  # every control step k, from the measurement
    controller.summary()                   # what it did over the episode (planner statistics)

A controller never imports the plant; only the episode loop (sim/episode.py) meets both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.reference import JointReference


@dataclass
class StepInfo:
    """What one control step did. The adaptive controllers fill in their observer's state."""

    saturated: bool = False  # some joint torque was at its limit
    fault: str = ""  # why this step held a safe torque or skipped learning, if it did
    observer_error: np.ndarray | None = None  # [2n] x - x_hat at this step
    loss: float = 0.0  # 1/2 e^T P e of the observer error
    f_hat: np.ndarray | None = None  # [n] the learned acceleration used for this step's torque


class Controller(Protocol):
    """reset(reference): a new episode along `reference` (what was learned is kept);
    step(k, q, qd) -> (tau [n], StepInfo): the torque of control step k, saturated at the limits;
    summary() -> dict: figures of the episode so far ({} when there is nothing to report)."""

    def reset(self, reference: JointReference) -> None: ...

    def step(self, k: int, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, StepInfo]: ...

    def summary(self) -> dict: ...


def check_reference_step(reference: JointReference, dt: float) -> JointReference:
    """The reference, refused unless it is sampled at the controller's control step dt."""
    if len(reference.t) > 1 and abs((reference.t[1] - reference.t[0]) - dt) > 1e-9:
        raise ConfigError(f"the reference's step {reference.t[1] - reference.t[0]} s is not the control step {dt} s")
    return reference
