"""Task-space constraints: half-spaces on points of the arm's links, as the user states them (in a
controller's cost, or a scenario's TOML). Shared by the planners, which enforce them, and the
metrics, which count what the plant did beyond them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError


@dataclass(frozen=True)
class TaskConstraint:
    """A half-space on a point of a link, in the world frame: normal . p(q) >= offset (metres), with
    p(q) = the link frame's origin + its rotation @ point. `link` is a link of the robot or its
    flange site (then `point` is in the site's frame). Tightened like the joint limits, by
    c (1 - rho^i) / (1 - rho) w_bar, c = `tightening` in m per unit of the tube, or (None) the
    c_q-weighted distance of the point from every joint axis before it at the home pose: how far
    the point moves when each joint moves by c_q times the tube's radius (exact at home, a first-
    order estimate elsewhere). The sqp and ilqr planners enforce them (planning/constraints.py); the metrics count the
    steps the plant spent beyond them (sim/metrics.py)."""

    link: str
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0
    tightening: float | None = None

    def validate(self, where: str = "constraint") -> None:
        values = np.array([*self.point, *self.normal, self.offset], dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise ConfigError(f"{where}: point, normal and offset must be finite, got {self}")
        if np.linalg.norm(self.normal) < 1e-9:
            raise ConfigError(f"{where}.normal: must not be of zero length, got {list(self.normal)}")
        if self.tightening is not None and not (np.isfinite(self.tightening) and self.tightening >= 0):
            raise ConfigError(f"{where}.tightening: must be finite and >= 0, got {self.tightening}")

    @property
    def unit_normal(self) -> np.ndarray:
        normal = np.asarray(self.normal, dtype=np.float64)
        return normal / np.linalg.norm(normal)


@dataclass(frozen=True)
class JointLimit:
    """A joint's limits narrower than the arm's own: a work cell's safety limits (as a UR's safety
    configuration or a Franka's Desk sets them). The controllers and planners see the arm with
    them (`RobotModel.with_limits`), the plant the arm as it is, and the metrics count the steps
    beyond them. Unset fields keep the arm's own limit."""

    joint: str
    lower: float = -np.inf  # rad
    upper: float = np.inf  # rad
    speed: float = np.inf  # rad/s
    torque: float = np.inf  # N m, a torque budget: the controllers' torque limit

    def validate(self, where: str = "joint limit") -> None:
        if np.isnan([self.lower, self.upper, self.speed, self.torque]).any():
            raise ConfigError(f"{where}: lower, upper, speed and torque must not be NaN, got {self}")
        if not self.lower < self.upper:
            raise ConfigError(f"{where}: lower {self.lower} must be below upper {self.upper}")
        for name in ("speed", "torque"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{where}.{name}: must be positive, got {getattr(self, name)}")
