"""Computed-torque control on the nominal model: the behaviour controller of the datasets and the
non-adaptive baseline. It never imports the plant; only the episode loop meets both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from warp_dmpc.control.base import StepInfo, check_reference_step
from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.core.reference import JointReference
from warp_dmpc.dynamics.arm import ArmDynamics, PointEvaluation


@dataclass(frozen=True)
class ComputedTorqueConfig:
    """tau = M(q) (qdd_ref + kp e + kd e_dot) + h(q, qd) on the nominal model, plus exploration
    noise of `exploration` times the torque limit (standard deviation, white per control step)."""

    kind: ClassVar[str] = "computed-torque"
    kp: float = 400.0  # 1/s^2: natural frequency 20 rad/s
    kd: float = 40.0  # 1/s: critically damped with kp
    exploration: float = 0.0

    def validate(self, where: str = "controller") -> None:
        check_positive(where, kp=self.kp, kd=self.kd)
        check_non_negative(where, exploration=self.exploration)
        if self.exploration > 1.0:
            raise ConfigError(f"{where}.exploration: {self.exploration} is more than the torque limit")


class ComputedTorque:
    """Computed-torque control on the nominal Warp model (one recorded RNEA launch per step)."""

    def __init__(self, dyn: ArmDynamics, config: ComputedTorqueConfig = ComputedTorqueConfig(), dt: float | None = None,
                 seed: int = 0):
        config.validate()
        if dyn.device != "cpu":
            raise ConfigError(f"the controllers run on the CPU device, got dynamics on {dyn.device!r}")
        self.dyn, self.config = dyn, config
        self.n = dyn.n
        self.dt = dyn.robot.timestep if dt is None else float(dt)
        self.reference: JointReference | None = None
        self.limit = np.where(np.isfinite(dyn.robot.torque_limit), dyn.robot.torque_limit, np.inf)
        self.noise_scale = config.exploration * np.where(np.isfinite(self.limit), self.limit, 0.0)
        self.rng = np.random.default_rng(seed)
        # Its own single-sample arrays (not the ArmDynamics cache, which other calls overwrite).
        self._point = PointEvaluation(dyn.model, 1, dyn.n, dyn.device)
        # Views into the Warp arrays (CPU): writing them is the whole input transfer.
        self._x = self._point.x.numpy()[0, 0]
        self._qdd = self._point.qdd.numpy()[0, 0]
        self._tau = self._point.tau.numpy()[0, 0]

    def reset(self, reference: JointReference) -> None:
        self.reference = check_reference_step(reference, self.dt)

    def step(self, k: int, q, qd) -> tuple[np.ndarray, StepInfo]:
        """The torque of control step k along the reference."""
        if self.reference is None:
            raise ConfigError("ComputedTorque.step: call reset(reference) first")
        r = self.reference
        tau = self.torque(q, qd, r.q[k], r.qd[k], r.qdd[k])
        return tau, StepInfo(saturated=bool(np.any(np.abs(tau) >= self.limit)))

    def summary(self) -> dict:
        return {}

    def torque(self, q, qd, q_ref, qd_ref, qdd_ref) -> np.ndarray:
        """Joint torque [n] on an explicit reference point, saturated at the torque limits."""
        n, c = self.n, self.config
        self._x[:n] = q
        self._x[n:] = qd
        self._qdd[:] = qdd_ref + c.kp * (q_ref - q) + c.kd * (qd_ref - qd)
        self._point.launch_inverse_dynamics()
        tau = self._tau.copy()
        if c.exploration > 0:
            tau += self.rng.normal(0.0, 1.0, n) * self.noise_scale
        return np.clip(tau, -self.limit, self.limit)
