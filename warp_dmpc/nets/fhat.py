"""f_hat(x): the deep network that learns the acceleration the nominal model gets wrong (METHOD
sections 3-5), defined once here (`UncertaintyNet`, torch), with every other evaluator of it beside
it and tested against it (tests/nets/test_fhat.py):
- `FastMLP`: one sample, forward and backward in numpy on views of the torch weights (the online
  loop's 1 ms budget has no room for torch's per-operation overhead);
- `network_forward`, `network_jacobian`: a batch of states in numpy (the planners' expansions);
- `net_params`: the weights packed for the Warp MLP functions of fhat_kernels.py (the prediction
  model's rollout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp
from torch import nn

from warp_dmpc.core.config import ConfigError, check_positive
from warp_dmpc.core.errors import ShapeError
from warp_dmpc.nets import fhat_kernels as kern

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU, "softplus": nn.Softplus}


MODES = ("residual", "full")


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
        tensors = [t for layer in layers for t in (layer.weight, layer.bias)]
        # All parameters in one buffer, the torch module's tensors views of it: an online step checks
        # and updates the buffer in one operation each, not one per tensor (a third of the step's time)
        self.flat = np.concatenate([t.detach().numpy().ravel() for t in tensors])
        self.params = self._views(self.flat, tensors)
        with torch.no_grad():
            for t, view in zip(tensors, self.params):
                t.data = torch.from_numpy(view)
        self.weights, self.biases = self.params[0::2], self.params[1::2]  # [out, in], [out]
        self.grad_flat = np.zeros_like(self.flat)  # the last backward's gradients, laid out as `flat`
        self.grads = self._views(self.grad_flat, tensors)
        self.activation, self.scale, self.n = activation, net.scale, net.n
        self._inputs: list[np.ndarray] = []  # the input of every layer, from the last forward
        self._pre: list[np.ndarray] = []  # every hidden layer's pre-activation
        self._outputs: list[np.ndarray] = []  # every hidden layer's activation output

    @staticmethod
    def _views(buffer: np.ndarray, tensors) -> list[np.ndarray]:
        views, at = [], 0
        for t in tensors:
            views.append(buffer[at : at + t.numel()].reshape(tuple(t.shape)))
            at += t.numel()
        return views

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
        """Gradients [dW_0, db_0, dW_1, ...] of grad_out . f_hat at the last forward's input: views of
        `grad_flat`, which the next call overwrites."""
        g = self.scale * grad_out
        for layer in range(len(self.weights) - 1, -1, -1):
            np.outer(g, self._inputs[layer], out=self.grads[2 * layer])
            self.grads[2 * layer + 1][:] = g
            if layer > 0:
                g = (self.weights[layer].T @ g) * activation_slope(self.activation, self._pre[layer - 1],
                                                                   self._outputs[layer - 1])
        return self.grads


def net_params(net: UncertaintyNet | None, device: str = "cpu") -> tuple[kern.NetParams, int, int]:
    """(params, scratch width H, widest layer) of a network; None gives the empty network."""
    p = kern.NetParams()
    if net is None:
        p.layers, p.activation, p.scale = 0, 0, wp.float64(0.0)
        sizes, offsets, act_offsets = [1], [0], [0]
        total = 1
    else:
        layers = net.linear_layers()
        if net.mode != "residual":
            raise ShapeError("the MPC's model needs a residual-mode network (f_hat on top of the nominal model)")
        sizes = [layers[0].in_features] + [layer.out_features for layer in layers]
        offsets, act_offsets, total, act = [], [], 0, 0
        for a, b in zip(sizes[:-1], sizes[1:]):
            offsets.append(total)
            act_offsets.append(act)
            total += a * b + b
            act += a
        p.layers, p.activation, p.scale = len(layers), list(ACTIVATIONS).index(net.activation), wp.float64(net.scale)
    p.weights = wp.zeros(total, dtype=wp.float64, device=device)
    p.offsets = wp.array(np.asarray(offsets, dtype=np.int32), dtype=int, device=device)
    p.sizes = wp.array(np.asarray(sizes, dtype=np.int32), dtype=int, device=device)
    p.act_offsets = wp.array(np.asarray(act_offsets, dtype=np.int32), dtype=int, device=device)
    scratch = max(1, sum(sizes[:-1]))
    return p, scratch, max(sizes)


def network_pass(net: UncertaintyNet, x: np.ndarray, slopes: list | None = None) -> np.ndarray:
    """f_hat [B, n] at the states x [B, 2n], batched in numpy; each hidden layer's activation
    slope is appended to `slopes` when given (for the Jacobian)."""
    layers = net.linear_layers()
    n = net.n
    h = np.concatenate([np.sin(x[:, :n]), np.cos(x[:, :n]), x[:, n:]], axis=1)
    for layer in layers[:-1]:
        z = h @ layer.weight.detach().numpy().T + layer.bias.detach().numpy()
        h = activate(net.activation, z)
        if slopes is not None:
            slopes.append(activation_slope(net.activation, z, h))
    return net.scale * (h @ layers[-1].weight.detach().numpy().T + layers[-1].bias.detach().numpy())


def network_forward(net: UncertaintyNet, x: np.ndarray) -> np.ndarray:
    """f_hat [B, n] at the states x [B, 2n], batched in numpy (no Jacobian)."""
    return network_pass(net, x)


def network_jacobian(net: UncertaintyNet, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(f_hat [B, n], df_hat/dx [B, n, 2n]) at the states x [B, 2n], batched in numpy (reverse
    mode: n vector-Jacobian products per state, one matrix product per layer)."""
    weights = [layer.weight.detach().numpy() for layer in net.linear_layers()]
    n, B = net.n, len(x)
    slopes: list[np.ndarray] = []
    f = network_pass(net, x, slopes)
    g = np.broadcast_to(net.scale * weights[-1], (B, n, weights[-1].shape[1]))  # d f / d(last hidden output)
    for w, slope in zip(weights[-2::-1], slopes[::-1]):  # back through every hidden layer to the features
        g = ((g * slope[:, None, :]).reshape(B * n, -1) @ w).reshape(B, n, -1)  # one matrix product
    q = x[:, :n]
    jac = np.empty((B, n, 2 * n))
    jac[:, :, :n] = g[:, :, :n] * np.cos(q)[:, None, :] - g[:, :, n : 2 * n] * np.sin(q)[:, None, :]
    jac[:, :, n:] = g[:, :, 2 * n :]
    return f, jac
