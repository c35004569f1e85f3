"""The MPC's prediction model F: the nominal Warp dynamics plus the learned f_hat (METHOD section 6).

x(i+1) = F(x(i), v(i)): one semi-implicit Euler step of dt (the MPC's stage, dt_mpc) with the
acceleration a_nominal(x, v) + f_hat(x) (residual mode; the network is the controller's, shared).

Implementations:
- `ModelRollout(..., residual="exact")`: f_hat is an MLP inside the Warp rollout kernel, weights
  copied from torch by `sync()`; forward and backward are one launch each (kernels/learned.py).
- `ModelRollout(..., residual="linear")`: f_hat to first order about a plan,
  f_hat(x_i) ~ f_hat(xr_i) + J(xr_i) (x_i - xr_i), with f_hat and J of every stage from one batched
  numpy pass (`linearise`). The solver expands about its warm start once per solve (or about every
  iterate, `SolverConfig.relinearise`: then the model is exact to second order in the last step);
  per stage the kernel does an n x 2n product instead of the network (whose pass costs about
  30 us a stage on one core).
- `ModelRollout(..., residual="frozen")`: f_hat of the expansion point only, no Jacobian.
- `torch_bridge_rollout`: the nominal step through the `rollout_torch` bridge, f_hat in torch,
  one bridge call per stage, autograd for the gradients. The reference and the speed baseline.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from warp_dmpc.control.adaptive import ACTIVATIONS, UncertaintyNet, activate, activation_slope
from warp_dmpc.dynamics.arm import ArmDynamics, _as_float64, _workspace, rollout_torch
from warp_dmpc.core.errors import ShapeError
from warp_dmpc.planning import prediction_kernels as kern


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


RESIDUALS = ("exact", "linear", "frozen")


def _network_pass(net: UncertaintyNet, x: np.ndarray, slopes: list | None = None) -> np.ndarray:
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
    return _network_pass(net, x)


def network_jacobian(net: UncertaintyNet, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(f_hat [B, n], df_hat/dx [B, n, 2n]) at the states x [B, 2n], batched in numpy (reverse
    mode: n vector-Jacobian products per state, one matrix product per layer)."""
    weights = [layer.weight.detach().numpy() for layer in net.linear_layers()]
    n, B = net.n, len(x)
    slopes: list[np.ndarray] = []
    f = _network_pass(net, x, slopes)
    g = np.broadcast_to(net.scale * weights[-1], (B, n, weights[-1].shape[1]))  # d f / d(last hidden output)
    for w, slope in zip(weights[-2::-1], slopes[::-1]):  # back through every hidden layer to the features
        g = ((g * slope[:, None, :]).reshape(B * n, -1) @ w).reshape(B, n, -1)  # one matrix product
    q = x[:, :n]
    jac = np.empty((B, n, 2 * n))
    jac[:, :, :n] = g[:, :, :n] * np.cos(q)[:, None, :] - g[:, :, n : 2 * n] * np.sin(q)[:, None, :]
    jac[:, :, n:] = g[:, :, 2 * n :]
    return f, jac


class ModelRollout:
    """K rollouts of the prediction model over `horizon` stages of dt.

    Arrays: x0 [K, 2n], tau [K, N, n] (the stage controls v), x [K, N+1, 2n], f_hat [K, N, n]; the
    adjoints of `backward` land in adj_x0, adj_tau, adj_x (every state's)."""

    def __init__(self, dyn: ArmDynamics, K: int, horizon: int, dt: float, net: UncertaintyNet | None = None,
                 residual: str = "linear", implicit_damping: bool | None = None):
        if K < 1 or horizon < 1:
            raise ShapeError(f"rollout needs K >= 1 and horizon >= 1, got K={K}, horizon={horizon}")
        if residual not in RESIDUALS:
            raise ShapeError(f"residual: expected one of {', '.join(RESIDUALS)}, got {residual!r}")
        if net is not None and net.mode != "residual":
            raise ShapeError("the MPC's model needs a residual-mode network (f_hat on top of the nominal model)")
        if dyn.device != "cpu":  # the inputs and outputs travel through numpy views of the arrays
            raise ShapeError(f"ModelRollout runs on the CPU device, got dynamics on {dyn.device!r}")
        if implicit_damping is None:
            implicit_damping = dyn.robot.implicit_damping
        self.dyn, self.net, self.K, self.N, self.n, self.dt = dyn, net, K, horizon, dyn.n, float(dt)
        self.residual = residual if net is not None else "none"
        K, N, n, device = self.K, self.N, self.n, dyn.device
        self.params, width, widest = net_params(net if self.residual == "exact" else None, device)
        lin = kern.LinearResidual()
        lin.active = int(self.residual in ("linear", "frozen"))
        lin.x_ref, lin.f, lin.jac = (wp.zeros(shape, dtype=wp.float64, device=device)
                                     for shape in ((N, 2 * n), (N, n), (N, n, 2 * n)))
        self.linear = lin
        self._lin_views = (lin.x_ref.numpy(), lin.f.numpy(), lin.jac.numpy())
        self._weights = self.params.weights.numpy()  # view: `sync` writes the torch weights here
        self._torch_params = [t for layer in net.linear_layers() for t in (layer.weight, layer.bias)] if net else []

        def zeros(shape, dtype=wp.float64):
            return wp.zeros(shape, dtype=dtype, device=device)

        self.x0, self.tau, self.x = zeros((K, 2 * n)), zeros((K, N, n)), zeros((K, N + 1, 2 * n))
        self.wrench = zeros((K, N, n), wp.spatial_vectord)
        self.qdd_nominal, self.f_hat = zeros((K, N, n)), zeros((K, N, n))
        self._pre, self._post = zeros((K, N, width)), zeros((K, N, width))
        self.adj_x0, self.adj_tau, self.adj_x = zeros((K, 2 * n)), zeros((K, N, n)), zeros((K, N + 1, 2 * n))
        self.adj_wrench = zeros((K, N, n), wp.spatial_vectord)
        scratch = [zeros((K, N, n)) for _ in range(3)] + [zeros((K, 2, widest))]
        self.ws = _workspace(K, N, n, device, requires_grad=False, used_by="rollout")
        damping_dt = wp.float64(dt if implicit_damping else 0.0)
        p, d = self.params, wp.float64(dt)
        self._forward = wp.launch(
            kern.model_rollout_kernel, K,
            [dyn.model, p, lin, self.x0, self.tau, self.wrench, d, damping_dt, N, self.ws],
            [self.qdd_nominal, self.f_hat, self._pre, self._post, self.x], device=device, record_cmd=True)
        self._backward = wp.launch(
            kern.model_rollout_adjoint_kernel, K,
            [dyn.model, p, lin, self.x, self.qdd_nominal, self.wrench, self.ws, self._pre, self._post, d, N],
            [self.adj_x, self.adj_tau, self.adj_wrench, self.adj_x0, *scratch], device=device, record_cmd=True)
        # numpy views (CPU): writing them is the whole transfer
        self.x0_view, self.tau_view, self.x_view, self.adj_x_view = (
            a.numpy() for a in (self.x0, self.tau, self.x, self.adj_x))
        self.sync()

    def sync(self) -> None:
        """Copy the network's current weights into the kernel's flat array (every replan: the
        controller keeps learning between replans). Only the exact residual holds a copy."""
        if self.residual == "exact":
            np.concatenate([t.detach().numpy().ravel() for t in self._torch_params], out=self._weights)

    def linearise(self, x_ref) -> None:
        """Expand f_hat about the stage states x_ref [N(+1), 2n]: to first order (linear) or to
        zeroth (frozen: f_hat(xr_i) as a known acceleration per stage, no Jacobian)."""
        if self.residual not in ("linear", "frozen"):
            return
        x_ref = np.asarray(x_ref)[: self.N]
        xr, f, jac = self._lin_views
        xr[...] = x_ref
        f[...], j = network_jacobian(self.net, x_ref)
        jac[...] = j if self.residual == "linear" else 0.0

    def forward(self, x0, tau) -> np.ndarray:
        """States [K, N+1, 2n] from x0 [K, 2n] under the stage controls tau [K, N, n] (a view:
        copy it to keep it past the next call)."""
        K, N, n = self.K, self.N, self.n
        self.x0_view[...] = _as_float64("x0", x0, (K, 2 * n))
        self.tau_view[...] = _as_float64("tau", tau, (K, N, n))
        self._forward.launch()
        return self.x_view

    def backward(self, grad_x) -> tuple[np.ndarray, np.ndarray]:
        """(d/dx0 [K, 2n], d/dtau [K, N, n]) of sum(grad_x * x) at the last forward's inputs
        (views, overwritten by the next call)."""
        self.adj_x_view[...] = grad_x
        self._backward.launch()
        return self.adj_x0.numpy(), self.adj_tau.numpy()


def torch_bridge_rollout(dyn: ArmDynamics, net: UncertaintyNet | None, x0: torch.Tensor, tau: torch.Tensor,
                         dt: float) -> torch.Tensor:
    """The same model stage by stage: the nominal Euler step through `rollout_torch`, plus
    f_hat(x) in torch entering as qd' += dt f_hat, q' += dt^2 f_hat (semi-implicit Euler)."""
    states = [x0]
    for i in range(tau.shape[1]):
        x = states[-1]
        nxt = rollout_torch(dyn, x, tau[:, i : i + 1], dt=dt)[:, 1]
        if net is not None:
            f = net(x)
            nxt = nxt + torch.cat([dt * dt * f, dt * f], dim=-1)
        states.append(nxt)
    return torch.stack(states, dim=1)
