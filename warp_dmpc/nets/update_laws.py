"""The online update laws of the network weights (METHOD section 4): the sign of the gradient (the
paper's), the plain gradient, or Adam, with a norm bound (projection) or sigma-modification. The
gradient MPC reuses Adam on its decision variables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive

LAWS = ("sign", "gradient", "adam")


BOUNDS = ("projection", "sigma")


@dataclass(frozen=True)
class UpdateLawConfig:
    law: str = "sign"
    rate: float = 1e-3  # eta: per step (sign: the step itself; gradient: times the gradient; adam: lr)
    bound: float = 20.0  # Frobenius norm bound of every parameter tensor
    bound_mode: str = "projection"  # projection onto the bound, or sigma-modification (leakage)
    sigma: float = 0.01  # sigma-modification: W <- W - eta (update + sigma W), on every update
    dead_zone: float = 1e-4  # rad/s: no update while every observer velocity error is below this
    # (the sign of a vanishing gradient is still +-1: without a dead zone the weights random-walk;
    # 1e-4 rad/s sits above the residual of the plant's discrete step, about 2e-5 rad/s)

    def validate(self, where: str = "update") -> None:
        if self.law not in LAWS:
            raise ConfigError(f"{where}.law: unknown {self.law!r}; expected one of {', '.join(LAWS)}")
        if self.bound_mode not in BOUNDS:
            raise ConfigError(f"{where}.bound_mode: unknown {self.bound_mode!r}; expected one of {', '.join(BOUNDS)}")
        check_positive(where, rate=self.rate, bound=self.bound)
        check_non_negative(where, sigma=self.sigma, dead_zone=self.dead_zone)


class UpdateLaw:
    """W <- Proj(W - eta sign(dL/dW)) (sign), W - eta dL/dW (gradient), or Adam; per tensor,
    in place on numpy arrays (the torch parameters' views)."""

    ADAM_BETAS = (0.9, 0.999)
    ADAM_EPS = 1e-8

    def __init__(self, params: list[np.ndarray], config: UpdateLawConfig, scales: list | None = None):
        """scales: per parameter, an array (broadcast to it) multiplying its step: a diagonal
        preconditioner (the MPC steps each joint's torque in proportion to its inertia)."""
        config.validate()
        self.params, self.config = params, config
        self.scales = [1.0] * len(params) if scales is None else scales
        self.first_moments = [np.zeros_like(p) for p in params] if config.law == "adam" else []
        self.second_moments = [np.zeros_like(p) for p in params] if config.law == "adam" else []
        self.steps = 0

    def step(self, grads: list[np.ndarray]) -> None:
        c = self.config
        self.steps += 1
        for i, (p, g) in enumerate(zip(self.params, grads)):
            rate = c.rate * self.scales[i]
            if c.law == "sign":
                p -= rate * np.sign(g)
            elif c.law == "gradient":
                p -= rate * g
            else:
                b1, b2 = self.ADAM_BETAS
                self.first_moments[i] = b1 * self.first_moments[i] + (1 - b1) * g
                self.second_moments[i] = b2 * self.second_moments[i] + (1 - b2) * g * g
                m_hat = self.first_moments[i] / (1 - b1**self.steps)
                v_hat = self.second_moments[i] / (1 - b2**self.steps)
                p -= rate * m_hat / (np.sqrt(v_hat) + self.ADAM_EPS)
            if c.bound_mode == "sigma":  # (the leak is not preconditioned)
                p *= 1.0 - c.rate * c.sigma
            else:
                norm = np.linalg.norm(p)
                if norm > c.bound:
                    p *= c.bound / norm

    def shift(self, i: int) -> None:
        """Advance parameter i's Adam moments by one row along axis 0, the last row repeated
        (a receding horizon shifts its plan, and the moments must stay with their stages)."""
        for moments in (self.first_moments, self.second_moments):
            if moments:
                moments[i][:-1] = moments[i][1:].copy()
