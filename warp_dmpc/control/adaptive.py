"""Self-adaptive dynamic inversion (METHOD sections 3 to 5, after Lutes et al.).

A deep network f_hat(x) learns, while the arm moves, the acceleration the nominal model gets
wrong. Its training signal is the error of a modified state observer (a Warp kernel) that runs the
nominal model plus f_hat: e = x - x_hat obeys e' = f_check - f_hat - K_o e, so e -> 0 as
f_hat -> f_check, with no acceleration measurement. Every control step the observer loss
L = 1/2 e^T P e is differentiated through the one-step sensitivity of x_hat to f_hat and the
weights move by an update law: the sign of the gradient (the paper's), the plain gradient, or Adam.

Controller (residual mode):  u = M(q) (qdd_d - Lambda (qd - qd_d) - Gamma s - f_hat) + h(q, qd)
with s = (qd - qd_d) + Lambda (q - q_d): with f_hat = f_check the error obeys s' = -Gamma s.
In `full` mode the network estimates the whole drift: u = M(q) (qdd_d - ... - f_hat).
Where u would pass a torque limit, the compensated f_hat moves towards its low-passed value as far as
the limit asks (`compensation_filter`), so the limit clips the estimate's chatter, not its mean; what
still passes a limit is saturated by Gauss's principle of least constraint (`saturation`,
control/saturation.py): the torque within the limits whose acceleration is nearest the commanded one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch
import warp as wp

from warp_dmpc.control.base import StepInfo, check_reference_step
from warp_dmpc.control.observer_kernels import observer_step_kernel
from warp_dmpc.control.saturation import SATURATION_MODES, least_constraint_torque
from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive, multiple_of
from warp_dmpc.core.reference import JointReference
from warp_dmpc.dynamics.arm import ArmDynamics, PointEvaluation
from warp_dmpc.nets.fhat import FastMLP, NetworkConfig, UncertaintyNet
from warp_dmpc.nets.update_laws import RATE_PERIOD, UpdateLaw, UpdateLawConfig


@dataclass(frozen=True)
class ObserverConfig:
    gain_q: float = 40.0  # 1/s, K_o on the position rows
    gain_qd: float = 40.0  # 1/s, K_o on the velocity rows
    weight_q: float = 0.0  # P on the position rows of the loss
    weight_qd: float = 1.0  # P on the velocity rows (where f_hat acts)

    def validate(self, where: str = "observer") -> None:
        check_positive(where, gain_q=self.gain_q, gain_qd=self.gain_qd)
        check_non_negative(where, weight_q=self.weight_q, weight_qd=self.weight_qd)


@dataclass(frozen=True)
class DynamicInversionConfig:
    kind: ClassVar[str] = "adaptive"

    lam: float = 20.0  # 1/s, Lambda in s = e_dot + Lambda e
    gamma: float = 20.0  # 1/s, Gamma in s' = -Gamma s
    adapt: bool = True  # False: the same controller with f_hat frozen at zero (nominal computed torque)
    compensation_filter: float = 0.02  # s, a first-order low-pass of f_hat (L1 adaptive control's filter,
    # Hovakimyan and Cao 2010), used only where the torque would pass a limit: the compensation moves from
    # f_hat towards it as far as the limit asks. The sign law's estimate chatters step to step (+-10 rad/s^2
    # after scenario h's 5 kg pick, +-40 N m on the shoulder), and clipped, that chatter becomes a torque
    # deficit the arm falls behind by. Measured on h: the deep MPC 220 -> 11 mm RMS, the inversion alone
    # 21 -> 22 mm; the Panda's f 0.20 -> 0.16 mm; unsaturated steps unchanged. Filtering every step lagged
    # the compensation behind f's noise (0.035 -> 1.7 mm). 0: clip f_hat's torque as it is
    compensation_headroom: float = 0.05  # share of each limit f_hat's compensation is given none of: the filtered
    # compensation stops that share short of the limit, unless the plan's and the feedback's torque alone ask
    # more (then the bound is what they ask, up to the limit: a plan braking at a limit keeps all of it).
    # Moved only as far as the limit asks, the torque lands on the limit, saturated. Measured on h with dmpc
    # train's checkpoint (scripts/episode_diagnostics.py ROBOT h TRIAL deep-mpc --headroom H), saturated steps
    # at 0 / 0.05 / 0.1: UR5e 243 / 89 / 109 (nominal) and 550 / 413 / 384 (trial 1); Panda 821 / 504 / 439
    # and 718 / 333 / 71. With a retrained checkpoint the Panda's trial 2 went 14.1 / 8.2 / 25.1 %: at 0.1 the
    # arm passed a speed limit and every joint saturated, joint 5 (2.74 N m) held the compensation's sag
    # against the time scaling's slowest rate. The Panda's i trial 3 is the same at 0 and 0.05. (The previous
    # design, the plans' torque bounds also cut by the share, had the Panda braking at i's range with 5 % less
    # torque: 47-87 steps past it)
    saturation: str = "least-constraint"  # the torque applied where the command passes a limit: the one
    # within the limits whose acceleration is nearest the commanded one in the inertia's metric (Gauss's
    # principle, control/saturation.py), or "clip" (per joint). The clip's torque deficit on one joint
    # moves the others through the coupling: measured, the deep MPC crossed the Panda's i range in 280
    # steps (0 with least constraint), the inversion alone tracked h 28 mm RMS (19) and lost the Panda's
    # f over 8 s (277 mm, 41); it costs on the Panda's f in 6 s (final window 1.59 -> 2.05 mm). README,
    # saturation by least constraint
    actuator_delay: float = 0.0  # s, the known time from a torque's return to the motors applying it (a
    # whole number of control steps): the observer integrates the torque acting now, the one returned this
    # long ago. Measured on the wall clock (docs/results/realtime): with 2 ms of actuator latency and the
    # observer unaware of it, the sign law learned the mismatch and the inversion alone diverged on a, d, f
    network: NetworkConfig = field(default_factory=NetworkConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    update: UpdateLawConfig = field(default_factory=UpdateLawConfig)

    def validate(self, where: str = "controller") -> None:
        check_positive(where, lam=self.lam, gamma=self.gamma)
        check_non_negative(where, compensation_filter=self.compensation_filter, actuator_delay=self.actuator_delay)
        if not 0.0 <= self.compensation_headroom < 1.0:
            raise ConfigError(f"{where}.compensation_headroom: expected a share in [0, 1), got {self.compensation_headroom}")
        if self.saturation not in SATURATION_MODES:
            raise ConfigError(f"{where}.saturation: expected one of {', '.join(SATURATION_MODES)}, got {self.saturation!r}")
        self.network.validate(f"{where}.network")
        self.observer.validate(f"{where}.observer")
        self.update.validate(f"{where}.update")


class AdaptiveDynamicInversion:
    """The online loop's controller: observer update, f_hat update, torque, in one call per step.

    `step(k, q, qd)` follows the reference given to `reset`; `track(q, qd, q_ref, qd_ref, qdd_ref)`
    follows an explicit reference point (the cascade's plan). The torque is saturated at the actuator
    limits (`DynamicInversionConfig.saturation`) and the observer integrates the saturated torque (the
    applied one), so saturation never feeds a wrong training signal (anti-windup)."""

    def __init__(self, dyn: ArmDynamics, config: DynamicInversionConfig = DynamicInversionConfig(),
                 dt: float | None = None, seed: int = 0, learning: str = "numpy", fhat: UncertaintyNet | None = None):
        """learning: "numpy" (the fast pass) or "torch" (autograd: the benchmark's baseline).
        fhat: a trained network of the same architecture to start from (and fall back to) instead
        of f_hat = 0."""
        config.validate()
        if learning not in ("numpy", "torch"):
            raise ConfigError(f"learning: expected 'numpy' or 'torch', got {learning!r}")
        self.learning = learning
        if dyn.device != "cpu":
            raise ConfigError(f"the controllers run on the CPU device, got dynamics on {dyn.device!r}")
        self.dyn, self.config, self.n = dyn, config, dyn.n
        self.dt = dyn.robot.timestep if dt is None else dt
        self.delay = 0 if config.actuator_delay == 0 else multiple_of("controller.actuator_delay", config.actuator_delay,
                                                                      self.dt, "control step")
        n = self.n
        self.net = UncertaintyNet(n, config.network, seed)
        if fhat is not None:
            self.net.load_state_dict(fhat.state_dict())
        self.mlp = FastMLP(self.net)
        self.law = UpdateLaw(self.mlp.params, config.update, time_scale=self.dt / RATE_PERIOD,
                             flat=self.mlp.flat if learning == "numpy" else None)
        self._initial_params = [p.copy() for p in self.mlp.params]  # the fallback: f_hat = 0 or the trained one
        self.record_gradients = False  # when True, `gradient_norms` gets each update's per-layer norms
        self.gradient_norms: list[np.ndarray] = []
        self.limit = np.where(np.isfinite(dyn.robot.torque_limit), dyn.robot.torque_limit, np.inf)
        o = config.observer
        self.weight = np.concatenate([np.full(n, o.weight_q), np.full(n, o.weight_qd)])
        # Warp arrays of the per-step kernels, with numpy views (CPU) as the transfer.
        # Its own single-sample arrays (not the ArmDynamics cache, which other calls overwrite).
        self._point = PointEvaluation(dyn.model, 1, dyn.n, dyn.device)
        self._px, self._pqdd, self._ptau = (a.numpy()[0, 0] for a in (self._point.x, self._point.qdd, self._point.tau))
        self._mass = self._point.mass_matrix.numpy()[0]
        self._point.warm_up()  # (a robot loop's first period would load the kernels otherwise)
        arrays = {name: wp.zeros((1, size), dtype=wp.float64) for name, size in
                  (("x", 2 * n), ("x_hat", 2 * n), ("qdd", n), ("f_hat", n), ("x_hat_next", 2 * n))}
        gain = wp.array(np.concatenate([np.full(n, o.gain_q), np.full(n, o.gain_qd)]), dtype=wp.float64)
        self._obs = {k: v.numpy()[0] for k, v in arrays.items()}
        self._observer = wp.launch(
            observer_step_kernel, (1, 2 * n),
            [arrays["x"], arrays["x_hat"], arrays["qdd"], arrays["f_hat"], gain, wp.float64(self.dt)],
            [arrays["x_hat_next"]], record_cmd=True,
        )
        self.reset()

    def reset(self, reference: JointReference | None = None) -> None:
        """Restart the observer and the counters for a new run along `reference` (None: only
        explicit references, `track`); the weights (what the network has learned) are kept."""
        self.reference = None if reference is None else check_reference_step(reference, self.dt)
        self.x_hat: np.ndarray | None = None  # observer prediction for the coming step
        self._have_forward = False  # the MLP holds the forward pass of x_prev, for the update
        self.last_safe_tau: np.ndarray | None = None  # None: hold gravity compensation
        self.f_hat = np.zeros(self.n)  # the last step's estimate of what the model misses (rad/s^2)
        self.compensation: np.ndarray | None = None  # the (filtered) f_hat the last torque compensated
        self.command: np.ndarray | None = None  # the last torque asked for, before the limits
        self.saturated_steps = 0
        self._in_flight: deque = deque(maxlen=self.delay + 1)  # the torques returned, the oldest acting now
        self.steps = 0
        self.updates = 0
        self.faults = 0

    def _model_acceleration(self, q, qd, tau, mass=None) -> np.ndarray:
        """The model's acceleration at (q, qd, tau): nominal forward dynamics (residual mode) or
        M^-1 tau (full mode, which learns the rest; `mass` is M(q) when already known)."""
        if self.config.network.mode == "residual":
            n = self.n
            self._px[:n], self._px[n:] = q, qd
            self._ptau[:] = tau
            self._point.launch_forward_dynamics()
            return self._pqdd.copy()
        return np.linalg.solve(self._mass_matrix(q) if mass is None else mass, tau)

    def _mass_matrix(self, q) -> np.ndarray:
        self._px[: self.n] = q
        self._point.launch_mass_matrix()
        return self._mass.copy()

    def _torque(self, q, qd, qdd_cmd, mass=None) -> np.ndarray:
        """u = M qdd_cmd + h (residual) or M qdd_cmd (full), from the nominal Warp model."""
        n = self.n
        if self.config.network.mode == "full":
            return mass @ qdd_cmd
        self._px[:n], self._px[n:] = q, qd
        self._pqdd[:] = qdd_cmd
        self._point.launch_inverse_dynamics()
        return self._ptau.copy()

    def step(self, k: int, q, qd) -> tuple[np.ndarray, StepInfo]:
        """The torque of control step k along the reference given to `reset`."""
        if self.reference is None:
            raise ConfigError("AdaptiveDynamicInversion.step: call reset(reference) first (or use track)")
        r = self.reference
        return self.track(q, qd, r.q[k], r.qd[k], r.qdd[k])

    def summary(self) -> dict:
        return {"updates": self.updates}  # (its faults are the episode record's `fault` steps)

    def track(self, q, qd, q_ref, qd_ref, qdd_ref) -> tuple[np.ndarray, StepInfo]:
        """The torque [n] and what the step did, towards the reference point (q_ref, qd_ref, qdd_ref)."""
        n, c = self.n, self.config
        x = np.concatenate([q, qd])
        self.steps += 1
        if not np.isfinite(x).all():
            return self._hold("non-finite measurement", q_ref)
        e = np.zeros(2 * n) if self.x_hat is None else x - self.x_hat
        loss = 0.5 * float(e @ (self.weight * e))
        fault = ""
        if c.adapt and self._have_forward and np.abs(e[n:]).max() >= c.update.dead_zone:
            # dL/df_hat(x_prev) through the one-step sensitivity dx_hat/df_hat = dt [0; I].
            grads = self._gradients(-self.dt * (self.weight[n:] * e[n:]))
            flat = self.mlp.grad_flat if self.learning == "numpy" else None  # (the list's buffer)
            if np.isfinite(flat).all() if flat is not None else all(np.all(np.isfinite(g)) for g in grads):
                if self.record_gradients:
                    self.gradient_norms.append(np.array([np.linalg.norm(g) for g in grads[0::2]]))
                self.law.step(grads if flat is None else flat)
                self.updates += 1
            else:  # skip the update: the weights stay as they were
                fault = "non-finite gradient: update skipped"
                self.faults += 1
        f_hat = self._forward(x) if c.adapt else np.zeros(n)
        self._have_forward = c.adapt
        if not np.isfinite(f_hat).all():
            # Fall back to the nominal model (f_hat = 0: the initial weights) and go on learning.
            for p, p0 in zip(self.mlp.params, self._initial_params):
                p[...] = p0  # (in place: the torch module's tensors are views of them)
            f_hat = self._forward(x)
            fault = "non-finite network output: weights reset"
            self.faults += 1
        self.f_hat = f_hat
        if self.compensation is None or c.compensation_filter == 0.0:
            self.compensation = f_hat.copy()
        else:
            self.compensation += self.dt / (c.compensation_filter + self.dt) * (f_hat - self.compensation)
        err, derr = q - q_ref, qd - qd_ref
        s = derr + c.lam * err
        feedback = qdd_ref - c.lam * derr - c.gamma * s
        mass = self._mass_matrix(q) if c.network.mode == "full" else None
        tau = self._torque(q, qd, feedback - f_hat, mass)
        self.command = tau  # what the inversion asks for, before the filter and the limits
        if c.compensation_filter > 0.0 and np.any(np.abs(tau) > self.limit):
            tau = self._towards_filtered(q, tau, f_hat, mass)
        if not np.isfinite(tau).all():
            return self._hold("non-finite torque", q_ref)
        tau_sat = np.clip(tau, -self.limit, self.limit)
        if c.saturation == "least-constraint" and not np.array_equal(tau_sat, tau):
            tau_sat = least_constraint_torque(tau, self._mass_matrix(q) if mass is None else mass, self.limit)
        saturated = bool(np.any(tau_sat != tau))
        self.saturated_steps += saturated
        # Observer prediction for the next step, with the torque actually applied.
        obs = self._obs
        obs["x"][:] = x
        obs["x_hat"][:] = x if self.x_hat is None else self.x_hat
        self._in_flight.append(tau_sat)
        obs["qdd"][:] = self._model_acceleration(q, qd, self._in_flight[0], mass)
        obs["f_hat"][:] = f_hat
        self._observer.launch()
        self.x_hat = obs["x_hat_next"].copy()
        self.last_safe_tau = tau_sat
        return tau_sat, StepInfo(saturated=saturated, fault=fault, observer_error=e, loss=loss, f_hat=f_hat)

    def _towards_filtered(self, q, tau, f_hat, mass) -> np.ndarray:
        """The torque with its compensation moved from f_hat towards the filtered estimate only as far as
        it takes to keep every joint within its bound (all the way where even that does not): the
        compensation's chatter is what the limit takes, not its mean. A joint's bound is its limit less
        `compensation_headroom`, except where the torque without any compensation (the plan's and the
        feedback's) already asks more: then what it asks, up to the limit itself. So f_hat's compensation
        is given none of the last share of a limit, and a plan braking at a limit still has all of it."""
        mass = self._mass_matrix(q) if mass is None else mass
        slope = -mass @ (self.compensation - f_hat)  # d tau / d lambda along f = f_hat + lambda (f_bar - f_hat)
        uncompensated = np.abs(tau + mass @ f_hat)  # (the compensation is -M f_hat; at no headroom the bound is the limit)
        bound = np.clip(uncompensated, self.limit * (1.0 - self.config.compensation_headroom), self.limit)
        lo, hi = 0.0, 1.0
        for t, d, limit in zip(tau, slope, bound):
            if d > 0:  # t + lambda d within [-limit, limit]
                lo, hi = max(lo, (-limit - t) / d), min(hi, (limit - t) / d)
            elif d < 0:
                lo, hi = max(lo, (limit - t) / d), min(hi, (-limit - t) / d)
            elif abs(t) > limit:
                lo = 1.0
        return tau + (lo if lo <= hi else 1.0) * slope

    def _forward(self, x: np.ndarray) -> np.ndarray:
        if self.learning == "numpy":
            return self.mlp.forward(x)
        self._f_torch = self.net(torch.from_numpy(x))
        return self._f_torch.detach().numpy().copy()

    def _gradients(self, grad_f: np.ndarray) -> list[np.ndarray]:
        """dL/dW of every parameter (W0, b0, W1, ...) for dL/df_hat = grad_f at the last forward."""
        if self.learning == "numpy":
            return self.mlp.backward(grad_f)
        self.net.zero_grad(set_to_none=False)
        self._f_torch.backward(torch.from_numpy(grad_f))
        return [p.grad.numpy() for p in self.net.parameters()]

    def _hold(self, reason: str, q_ref) -> tuple[np.ndarray, StepInfo]:
        """Hold the last safe torque (gravity compensation at the reference if there is none yet);
        skip learning this step and restart the observer."""
        self.faults += 1
        self.x_hat, self._have_forward = None, False
        n = self.n
        if self.last_safe_tau is None:
            self._px[:n], self._px[n:] = q_ref, 0.0
            self._pqdd[:] = 0.0
            self._point.launch_inverse_dynamics()
            self.last_safe_tau = np.clip(self._ptau, -self.limit, self.limit)
        self._in_flight.append(self.last_safe_tau.copy())  # (it acts too: the observer's history keeps time)
        return self.last_safe_tau.copy(), StepInfo(saturated=False, fault=reason, observer_error=np.zeros(2 * n), loss=0.0, f_hat=np.zeros(n))
