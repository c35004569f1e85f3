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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import warp as wp
from torch import nn

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.dynamics.arm import ArmDynamics, PointEvaluation
from warp_dmpc.control.observer_kernels import observer_step_kernel

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU, "softplus": nn.Softplus}
MODES = ("residual", "full")
LAWS = ("sign", "gradient", "adam")
BOUNDS = ("projection", "sigma")


@dataclass(frozen=True)
class NetworkConfig:
    hidden_layers: int = 4
    width: int = 64
    activation: str = "tanh"
    mode: str = "residual"  # residual: qdd = a_nominal(x, u) + f_hat(x); full: qdd = M^-1 u + f_hat(x)
    output_scale: float = 10.0  # rad/s^2 per unit of the network's output

    def validate(self, where: str = "network") -> None:
        if self.hidden_layers < 1 or self.width < 1:
            raise ConfigError(f"{where}: hidden_layers and width must be >= 1, got {self.hidden_layers}, {self.width}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"{where}.activation: unknown {self.activation!r}; expected one of {', '.join(ACTIVATIONS)}")
        if self.mode not in MODES:
            raise ConfigError(f"{where}.mode: unknown {self.mode!r}; expected one of {', '.join(MODES)}")
        check_positive(where, output_scale=self.output_scale)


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


@dataclass(frozen=True)
class DynamicInversionConfig:
    lam: float = 20.0  # 1/s, Lambda in s = e_dot + Lambda e
    gamma: float = 20.0  # 1/s, Gamma in s' = -Gamma s
    adapt: bool = True  # False: the same controller with f_hat frozen at zero (nominal computed torque)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    update: UpdateLawConfig = field(default_factory=UpdateLawConfig)

    def validate(self, where: str = "controller") -> None:
        check_positive(where, lam=self.lam, gamma=self.gamma)
        self.network.validate(f"{where}.network")
        self.observer.validate(f"{where}.observer")
        self.update.validate(f"{where}.update")


def seeded_linear(a: int, b: int, generator: torch.Generator) -> nn.Linear:
    """A float64 a -> b layer with PyTorch's default bounds, U(+-1/sqrt(a)), drawn from `generator`
    (weights, then bias) so a network's initial weights are a function of its seed."""
    linear = nn.Linear(a, b, dtype=torch.float64)
    with torch.no_grad():
        bound = 1.0 / math.sqrt(a)
        linear.weight.uniform_(-bound, bound, generator=generator)
        linear.bias.uniform_(-bound, bound, generator=generator)
    return linear


def joint_features(q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """(sin q, cos q, qd): joint angles without their 2 pi wrap."""
    return torch.cat([torch.sin(q), torch.cos(q), qd], dim=-1)


class UncertaintyNet(nn.Module):
    """f_hat(x): an MLP from (sin q, cos q, qd) to n joint accelerations.

    The last layer starts at zero, so adaptation starts from the nominal model."""

    def __init__(self, n: int, config: NetworkConfig = NetworkConfig(), seed: int = 0):
        super().__init__()
        config.validate()
        generator = torch.Generator().manual_seed(seed)
        sizes = [3 * n] + [config.width] * config.hidden_layers
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [seeded_linear(a, b, generator), ACTIVATIONS[config.activation]()]
        head = nn.Linear(sizes[-1], n, dtype=torch.float64)
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        self.body = nn.Sequential(*layers)
        self.head = head
        self.scale = config.output_scale
        self.activation = config.activation
        self.mode = config.mode
        self.n = n

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return joint_features(x[..., : self.n], x[..., self.n :])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., 2n] -> acceleration estimate [..., n] (rad/s^2)."""
        return self.scale * self.head(self.body(self.features(x)))

    def linear_layers(self) -> list[nn.Linear]:
        return [m for m in self.body if isinstance(m, nn.Linear)] + [self.head]


def activate(name: str, z: np.ndarray) -> np.ndarray:
    """The named activation, elementwise in numpy (torch's, as in ACTIVATIONS)."""
    if name == "tanh":
        return np.tanh(z)
    if name == "relu":
        return np.maximum(z, 0.0)
    if name == "elu":
        return np.where(z > 0, z, np.expm1(np.minimum(z, 0.0)))
    if name == "silu":
        return z / (1.0 + np.exp(-z))
    return np.logaddexp(0.0, z)  # softplus


def activation_slope(name: str, z: np.ndarray, y: np.ndarray) -> np.ndarray:
    """d activate(z)/dz from the pre-activation z and its output y."""
    if name == "tanh":
        return 1.0 - y * y
    if name == "relu":
        return (z > 0).astype(z.dtype)
    if name == "elu":
        return np.where(z > 0, 1.0, y + 1.0)
    sig = 1.0 / (1.0 + np.exp(-z))
    return sig * (1.0 + z * (1.0 - sig)) if name == "silu" else sig


class FastMLP:
    """The online forward and backward pass of an `UncertaintyNet`, in numpy on views of its
    torch parameters (so every update is the torch module's too).

    One sample per call: torch's per-operation overhead (about 0.7 ms for a forward, backward
    and update of a 4 x 64 network) would leave no room in a 1 ms control step; these few
    matrix-vector products take tens of microseconds. Checked against torch autograd in tests."""

    def __init__(self, net: UncertaintyNet):
        layers = net.linear_layers()
        activation = net.activation
        self.weights = [layer.weight.detach().numpy() for layer in layers]  # views, [out, in]
        self.biases = [layer.bias.detach().numpy() for layer in layers]
        self.params = [p for pair in zip(self.weights, self.biases) for p in pair]
        self.activation, self.scale, self.n = activation, net.scale, net.n
        self._inputs: list[np.ndarray] = []  # the input of every layer, from the last forward
        self._pre: list[np.ndarray] = []  # every hidden layer's pre-activation
        self._outputs: list[np.ndarray] = []  # every hidden layer's activation output

    def forward(self, x: np.ndarray) -> np.ndarray:
        """f_hat(x) [n] for x [2n]; keeps what `backward` needs."""
        n = self.n
        h = np.concatenate([np.sin(x[:n]), np.cos(x[:n]), x[n:]])
        self._inputs, self._pre, self._outputs = [], [], []
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            self._inputs.append(h)
            z = w @ h + b
            h = activate(self.activation, z)
            self._pre.append(z)
            self._outputs.append(h)
        self._inputs.append(h)
        return self.scale * (self.weights[-1] @ h + self.biases[-1])

    def backward(self, grad_out: np.ndarray) -> list[np.ndarray]:
        """Gradients [dW_0, db_0, dW_1, ...] of grad_out . f_hat at the last forward's input."""
        g = self.scale * grad_out
        grads: list[np.ndarray] = []
        for layer in range(len(self.weights) - 1, -1, -1):
            grads += [np.outer(g, self._inputs[layer]), g]
            if layer > 0:
                g = (self.weights[layer].T @ g) * activation_slope(self.activation, self._pre[layer - 1],
                                                                   self._outputs[layer - 1])
        # grads were collected from the last layer back: reorder to (W0, b0, W1, b1, ...)
        pairs = [grads[i : i + 2] for i in range(0, len(grads), 2)][::-1]
        return [t for pair in pairs for t in pair]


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
        self._m = [np.zeros_like(p) for p in params] if config.law == "adam" else []
        self._v = [np.zeros_like(p) for p in params] if config.law == "adam" else []
        self._t = 0

    def step(self, grads: list[np.ndarray]) -> None:
        c = self.config
        self._t += 1
        for i, (p, g) in enumerate(zip(self.params, grads)):
            rate = c.rate * self.scales[i]
            if c.law == "sign":
                p -= rate * np.sign(g)
            elif c.law == "gradient":
                p -= rate * g
            else:
                b1, b2 = self.ADAM_BETAS
                self._m[i] = b1 * self._m[i] + (1 - b1) * g
                self._v[i] = b2 * self._v[i] + (1 - b2) * g * g
                m_hat = self._m[i] / (1 - b1**self._t)
                v_hat = self._v[i] / (1 - b2**self._t)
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
        for moments in (self._m, self._v):
            if moments:
                moments[i][:-1] = moments[i][1:].copy()


@dataclass
class StepInfo:
    """What one control step of the adaptive controller did."""

    observer_error: np.ndarray  # [2n] x - x_hat at this step
    loss: float  # 1/2 e^T P e
    f_hat: np.ndarray  # [n] the estimate used for this step's torque
    saturated: bool  # some joint torque was at its limit
    fault: str = ""  # why this step held a safe torque, if it did


class AdaptiveDynamicInversion:
    """The online loop's controller: observer update, f_hat update, torque, in one call per step.

    Call with the measurement and the reference of step k; returns the torque for step k. The
    torque is saturated at the actuator limits and the observer integrates the saturated torque
    (the applied one), so saturation never feeds a wrong training signal (anti-windup)."""

    def __init__(self, dyn: ArmDynamics, config: DynamicInversionConfig = DynamicInversionConfig(),
                 dt: float | None = None, seed: int = 0, learning: str = "numpy"):
        """learning: "numpy" (the fast pass) or "torch" (autograd: the benchmark's baseline)."""
        config.validate()
        if learning not in ("numpy", "torch"):
            raise ConfigError(f"learning: expected 'numpy' or 'torch', got {learning!r}")
        self.learning = learning
        if dyn.device != "cpu":
            raise ConfigError(f"the controllers run on the CPU device, got dynamics on {dyn.device!r}")
        self.dyn, self.config, self.n = dyn, config, dyn.n
        self.dt = dyn.robot.timestep if dt is None else dt
        n = self.n
        self.net = UncertaintyNet(n, config.network, seed)
        self.mlp = FastMLP(self.net)
        self.law = UpdateLaw(self.mlp.params, config.update)
        self._initial_params = [p.copy() for p in self.mlp.params]  # the fallback: f_hat = 0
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

    def reset(self) -> None:
        """Restart the observer and the counters for a new run; the weights (what the network has
        learned) are kept."""
        self.x_hat: np.ndarray | None = None  # observer prediction for the coming step
        self._have_forward = False  # the MLP holds the forward pass of x_prev, for the update
        self.last_safe_tau: np.ndarray | None = None  # None: hold gravity compensation
        self.saturated_steps = 0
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

    def __call__(self, q, qd, q_ref, qd_ref, qdd_ref) -> np.ndarray:
        return self.step(q, qd, q_ref, qd_ref, qdd_ref)[0]

    def step(self, q, qd, q_ref, qd_ref, qdd_ref) -> tuple[np.ndarray, StepInfo]:
        n, c = self.n, self.config
        x = np.concatenate([q, qd])
        self.steps += 1
        if not np.all(np.isfinite(x)):
            return self._hold("non-finite measurement", q_ref)
        e = np.zeros(2 * n) if self.x_hat is None else x - self.x_hat
        loss = 0.5 * float(e @ (self.weight * e))
        fault = ""
        if c.adapt and self._have_forward and np.abs(e[n:]).max() >= c.update.dead_zone:
            # dL/df_hat(x_prev) through the one-step sensitivity dx_hat/df_hat = dt [0; I].
            grads = self._gradients(-self.dt * (self.weight[n:] * e[n:]))
            if all(np.all(np.isfinite(g)) for g in grads):
                if self.record_gradients:
                    self.gradient_norms.append(np.array([np.linalg.norm(g) for g in grads[0::2]]))
                self.law.step(grads)
                self.updates += 1
            else:  # skip the update: the weights stay as they were
                fault = "non-finite gradient: update skipped"
                self.faults += 1
        f_hat = self._forward(x) if c.adapt else np.zeros(n)
        self._have_forward = c.adapt
        if not np.all(np.isfinite(f_hat)):
            # Fall back to the nominal model (f_hat = 0: the initial weights) and go on learning.
            for p, p0 in zip(self.mlp.params, self._initial_params):
                p[...] = p0
            f_hat = self._forward(x)
            fault = "non-finite network output: weights reset"
            self.faults += 1
        err, derr = q - q_ref, qd - qd_ref
        s = derr + c.lam * err
        qdd_cmd = qdd_ref - c.lam * derr - c.gamma * s - f_hat
        mass = self._mass_matrix(q) if c.network.mode == "full" else None
        tau = self._torque(q, qd, qdd_cmd, mass)
        if not np.all(np.isfinite(tau)):
            return self._hold("non-finite torque", q_ref)
        tau_sat = np.clip(tau, -self.limit, self.limit)
        saturated = bool(np.any(tau_sat != tau))
        self.saturated_steps += saturated
        # Observer prediction for the next step, with the torque actually applied.
        obs = self._obs
        obs["x"][:] = x
        obs["x_hat"][:] = x if self.x_hat is None else self.x_hat
        obs["qdd"][:] = self._model_acceleration(q, qd, tau_sat, mass)
        obs["f_hat"][:] = f_hat
        self._observer.launch()
        self.x_hat = obs["x_hat_next"].copy()
        self.last_safe_tau = tau_sat
        return tau_sat, StepInfo(e, loss, f_hat, saturated, fault)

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
        return self.last_safe_tau.copy(), StepInfo(np.zeros(2 * n), 0.0, np.zeros(n), False, fault=reason)
