"""The online update laws of the network weights (METHOD section 4): the sign of the gradient (the
paper's), the plain gradient, or Adam, with a norm bound (projection) or sigma-modification. The
gradient MPC reuses Adam on its decision variables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive

LAWS = ("sign", "gradient", "adam")
RATE_PERIOD = 1e-3  # s: the control period `UpdateLawConfig.rate` is given for


BOUNDS = ("projection", "sigma")


@dataclass(frozen=True)
class UpdateLawConfig:
    law: str = "sign"
    rate: float = 1e-3  # eta per RATE_PERIOD (1 ms) of control (sign: the step itself; gradient: times the
    # gradient; adam: lr); a controller at period dt steps eta dt / RATE_PERIOD, the same adaptation per
    # second at every period (measured: the UR5e at 2 ms with eta per step learned scenario f's forces at
    # half the speed and ended 1.89 mm off, 0.079 mm with the rate per second kept; tests/control/test_adaptive.py)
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

    def __init__(self, params: list[np.ndarray], config: UpdateLawConfig, scales: list | None = None,
                 time_scale: float = 1.0, flat: np.ndarray | None = None):
        """scales: per parameter, an array (broadcast to it) multiplying its step: a diagonal
        preconditioner (the MPC steps each joint's torque in proportion to its inertia).
        time_scale: the rate's multiplier, dt / RATE_PERIOD for a law that runs every control period
        dt (an online controller); 1 where the steps are not in time (training epochs, a solver).
        flat: the one buffer `params` are consecutive views of (`FastMLP.flat`): `step` then takes the
        gradient as one buffer laid out the same and updates in a few whole-buffer operations."""
        config.validate()
        check_positive("update law", time_scale=time_scale)
        self.params, self.config = params, config
        self.rate = config.rate * time_scale
        self.scales = [1.0] * len(params) if scales is None else scales
        self.flat = flat
        if flat is not None:
            if scales is not None:
                raise ConfigError("update law: a flat buffer takes no per-parameter scales")
            sizes = [p.size for p in params]
            if sum(sizes) != flat.size or not all(np.shares_memory(p, flat) for p in params):
                raise ConfigError("update law: the parameters are not views of the flat buffer")
            self._offsets = np.cumsum([0] + sizes)[:-1]
            self._scratch = np.empty_like(flat)
        moments = [flat] if flat is not None else params
        self.first_moments = [np.zeros_like(p) for p in moments] if config.law == "adam" else []
        self.second_moments = [np.zeros_like(p) for p in moments] if config.law == "adam" else []
        self.steps = 0

    def step(self, grads: list[np.ndarray] | np.ndarray) -> None:
        """One update from the gradients of the parameters (with `flat`: one buffer, or the list)."""
        if self.flat is not None:
            return self._step_flat(grads if isinstance(grads, np.ndarray) else
                                   np.concatenate([g.ravel() for g in grads]))
        c = self.config
        self.steps += 1
        for i, (p, g) in enumerate(zip(self.params, grads)):
            rate = self.rate * self.scales[i]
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
                p *= 1.0 - self.rate * c.sigma
            else:
                norm = np.linalg.norm(p)
                if norm > c.bound:
                    p *= c.bound / norm

    def _step_flat(self, g: np.ndarray) -> None:
        """`step` on the whole buffer at once: the same update, tensor by tensor the same numbers."""
        c, p, tmp = self.config, self.flat, self._scratch
        self.steps += 1
        if c.law == "sign":
            np.sign(g, out=tmp)
            tmp *= self.rate
            p -= tmp
        elif c.law == "gradient":
            np.multiply(g, self.rate, out=tmp)
            p -= tmp
        else:
            b1, b2 = self.ADAM_BETAS
            m, v = self.first_moments[0], self.second_moments[0]
            m *= b1
            m += (1 - b1) * g
            v *= b2
            v += (1 - b2) * g * g
            p -= self.rate * (m / (1 - b1**self.steps)) / (np.sqrt(v / (1 - b2**self.steps)) + self.ADAM_EPS)
        if c.bound_mode == "sigma":
            p *= 1.0 - self.rate * c.sigma
        else:
            np.multiply(p, p, out=tmp)
            for i in np.flatnonzero(np.add.reduceat(tmp, self._offsets) > c.bound**2):
                view = self.params[i]
                view *= c.bound / np.linalg.norm(view)

    def shift(self, i: int) -> None:
        """Advance parameter i's Adam moments by one row along axis 0, the last row repeated
        (a receding horizon shifts its plan, and the moments must stay with their stages)."""
        for moments in (self.first_moments, self.second_moments):
            if moments:
                moments[i][:-1] = moments[i][1:].copy()
