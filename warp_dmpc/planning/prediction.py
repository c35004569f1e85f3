"""The MPC's prediction model F: the nominal Warp dynamics plus the learned f_hat (METHOD section 6).

x(i+1) = F(x(i), v(i)): one semi-implicit Euler step of dt (the MPC's stage, dt_mpc) with the
acceleration a_nominal(x, v) + f_hat(x) (residual mode; the network is the controller's, shared).

Implementations:
- `ModelRollout(..., residual="exact")`: f_hat is an MLP inside the Warp rollout kernel, weights
  copied from torch by `sync()`; forward and backward are one launch each (prediction_kernels.py).
- `ModelRollout(..., residual="linear")`: f_hat to first order about a plan,
  f_hat(x_i) ~ f_hat(xr_i) + J(xr_i) (x_i - xr_i), with f_hat and J of every stage from one batched
  numpy pass (`linearise`). The solver expands about its warm start once per solve (or about every
  iterate, `SolverConfig.relinearise`: then the model is exact to second order in the last step);
  per stage the kernel does an n x 2n product instead of the network (whose pass costs about
  30 us a stage on one core).
- `ModelRollout(..., residual="frozen")`: f_hat of the expansion point only, no Jacobian.
- `torch_bridge_rollout`: the nominal step through the `rollout_torch` bridge, f_hat in torch,
  one bridge call per stage, autograd for the gradients. The reference and the speed baseline.
- `StageLinearisation`: A_i = dF/dx and B_i = dF/dv at every stage of a plan, for Gauss-Newton
  solvers: all stages and output directions in one batched forward and one adjoint launch.
- `FeedbackRollout`: the Gauss-Newton solvers' closed-loop forward pass, a batch of line-search
  step sizes in one launch.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from warp_dmpc.core.errors import ShapeError
from warp_dmpc.dynamics.arm import ArmDynamics, as_float64, rollout_torch, workspace
from warp_dmpc.nets.fhat import UncertaintyNet, net_params, network_forward, network_jacobian
from warp_dmpc.planning import prediction_kernels as kern

RESIDUALS = ("linear", "frozen", "exact")  # how f_hat enters the rollout (module docstring)


def linear_residual(N: int, n: int, device: str, active: bool) -> tuple[kern.LinearResidual, tuple[np.ndarray, ...]]:
    """The kernels' first-order f_hat over N stages, and numpy views (x_ref, f, jac) that fill it."""
    lin = kern.LinearResidual()
    lin.active = int(active)
    lin.x_ref, lin.f, lin.jac = (wp.zeros(shape, dtype=wp.float64, device=device)
                                 for shape in ((N, 2 * n), (N, n), (N, n, 2 * n)))
    return lin, (lin.x_ref.numpy(), lin.f.numpy(), lin.jac.numpy())


def expand_residual(views: tuple[np.ndarray, ...], net: UncertaintyNet, x_ref, first_order: bool = True,
                    values=None) -> None:
    """Expand f_hat about the stage states x_ref [N(+1), 2n] into a `linear_residual`'s views: to
    first order, or to zeroth (f_hat(xr_i) as a known acceleration per stage). values: (f_hat,
    its Jacobian) at those states when the caller has them already (network_jacobian)."""
    xr, f, jac = views
    x_ref = np.asarray(x_ref)[: len(xr)]
    xr[...] = x_ref
    f[...], j = network_jacobian(net, x_ref) if values is None else values
    jac[...] = j if first_order else 0.0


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
        self.linear, self._lin_views = linear_residual(N, n, device, self.residual in ("linear", "frozen"))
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
        self.ws = workspace(K, N, n, device, requires_grad=False, used_by="rollout")
        damping_dt = wp.float64(dt if implicit_damping else 0.0)
        p, d, lin = self.params, wp.float64(dt), self.linear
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
        expand_residual(self._lin_views, self.net, x_ref, first_order=self.residual == "linear")

    def forward(self, x0, tau) -> np.ndarray:
        """States [K, N+1, 2n] from x0 [K, 2n] under the stage controls tau [K, N, n] (a view:
        copy it to keep it past the next call)."""
        K, N, n = self.K, self.N, self.n
        self.x0_view[...] = as_float64("x0", x0, (K, 2 * n))
        self.tau_view[...] = as_float64("tau", tau, (K, N, n))
        self._forward.launch()
        return self.x_view

    def backward(self, grad_x) -> tuple[np.ndarray, np.ndarray]:
        """(d/dx0 [K, 2n], d/dtau [K, N, n]) of sum(grad_x * x) at the last forward's inputs
        (views, overwritten by the next call)."""
        self.adj_x_view[...] = grad_x
        self._backward.launch()
        return self.adj_x0.numpy(), self.adj_tau.numpy()


class StageLinearisation:
    """The one-stage map F of the prediction model and its Jacobians at N stage points:
    (x_next [N, 2n], A [N, 2n, 2n] = dF/dx, B [N, 2n, n] = dF/dv).

    The semi-implicit Euler step q' = q + dt qd' makes the position rows follow from the velocity
    rows: [A B]_q = [I 0 0] + dt [A B]_qd. So the nominal part is the rollout adjoint run backwards
    from each of the n velocity outputs of each stage: K = N n one-stage samples in one forward and
    one adjoint launch (a velocity row of [A_i B_i] per sample). f_hat adds its acceleration after
    the nominal one, qd' = qd + dt (a + f_hat(x)), so its Jacobian J(x_i) [n, 2n] (one batched numpy
    pass) enters as dt J on the velocity rows (and dt^2 J on the position rows through them); `net`
    is read at every call (it keeps learning).
    """

    def __init__(self, dyn: ArmDynamics, horizon: int, dt: float, net: UncertaintyNet | None = None,
                 implicit_damping: bool | None = None):
        if net is not None and net.n != dyn.n:
            raise ShapeError(f"the learned model is for a {net.n}-joint arm, the dynamics have {dyn.n} joints")
        n = dyn.n
        self.N, self.n, self.dt, self.net = horizon, n, float(dt), net
        self.model = ModelRollout(dyn, horizon * n, 1, dt, None, implicit_damping=implicit_damping)
        self._seed = np.zeros((horizon * n, 2, 2 * n))
        self._seed[np.arange(horizon * n), 1, n + np.tile(np.arange(n), horizon)] = 1.0  # sample (i, j): qd'_j
        self._position_rows = np.hstack([np.eye(n), np.zeros((n, 2 * n))])  # d q'/d(q, qd, v) without qd'

    def __call__(self, states, controls, values=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """values: (f_hat, its Jacobian) at the states when the caller has them (network_jacobian)."""
        N, n, dt = self.N, self.n, self.dt
        states = as_float64("states", states, (N, 2 * n))
        controls = as_float64("controls", controls, (N, n))
        x = self.model.forward(np.repeat(states, n, axis=0), np.repeat(controls, n, axis=0)[:, None])
        x_next = x[::n, 1].copy()
        adj_x0, adj_tau = self.model.backward(self._seed)
        velocity = np.concatenate([adj_x0.reshape(N, n, 2 * n), adj_tau.reshape(N, n, n)], axis=2)
        if self.net is not None:
            f, jac = network_jacobian(self.net, states) if values is None else values
            x_next[:, n:] += dt * f
            x_next[:, :n] += dt * dt * f
            velocity[:, :, : 2 * n] += dt * jac
        jacobian = np.concatenate([self._position_rows + dt * velocity, velocity], axis=1)  # [N, 2n, 3n]
        return x_next, jacobian[:, :, : 2 * n], jacobian[:, :, 2 * n :]


class FeedbackRollout:
    """The closed-loop forward pass of a Gauss-Newton solver over `horizon` stages: from x0, with
    u_i = clip(u_bar_i + a k_i + K_i (x_i - x_bar_i), lo_i, hi_i), for S step sizes a in one launch
    (prediction_kernels.feedback_rollout_kernel). f_hat enters to first order about the nominal plan
    (`expand`), as in `ModelRollout(residual="linear")`."""

    def __init__(self, dyn: ArmDynamics, S: int, horizon: int, dt: float, net: UncertaintyNet | None = None,
                 implicit_damping: bool | None = None):
        if S < 1 or horizon < 1:
            raise ShapeError(f"feedback rollout needs S >= 1 and horizon >= 1, got S={S}, horizon={horizon}")
        if dyn.device != "cpu":
            raise ShapeError(f"FeedbackRollout runs on the CPU device, got dynamics on {dyn.device!r}")
        if implicit_damping is None:
            implicit_damping = dyn.robot.implicit_damping
        n, N, device = dyn.n, horizon, dyn.device
        self.dyn, self.net, self.S, self.N, self.n, self.dt = dyn, net, S, N, n, float(dt)
        self.linear, self._lin_views = linear_residual(N, n, device, net is not None)

        def zeros(shape, dtype=wp.float64):
            return wp.zeros(shape, dtype=dtype, device=device)

        ins = [zeros(2 * n), zeros((N + 1, 2 * n)), zeros((N, n)), zeros((N, n)), zeros((N, n, 2 * n)), zeros(S),
               zeros((N, n)), zeros((N, n))]
        outs = [zeros((S, N, n)), zeros((S, N, n)), zeros((S, N, n)), zeros((S, N + 1, 2 * n))]
        self.ws = workspace(S, N, n, device, requires_grad=False, used_by="rollout")
        self._launch = wp.launch(
            kern.feedback_rollout_kernel, S,
            [dyn.model, self.linear, *ins, zeros((S, N, n), wp.spatial_vectord), wp.float64(dt),
             wp.float64(dt if implicit_damping else 0.0), N, self.ws], outs, device=device, record_cmd=True)
        (self._x0, self._x_bar, self._u_bar, self._k, self._gain, self._steps, self._lo, self._hi) = (
            a.numpy() for a in ins)
        self._tau, self._x = outs[0].numpy(), outs[3].numpy()

    def set_bounds(self, lo, hi) -> None:
        """The torque bounds [N, n] (or [n]) the controls are clipped to."""
        self._lo[...], self._hi[...] = lo, hi

    def expand(self, x_ref, values=None) -> None:
        """f_hat to first order about the stage states x_ref [N(+1), 2n] (nothing without a net);
        values: (f_hat, its Jacobian) there, when the caller has them."""
        if self.net is not None:
            expand_residual(self._lin_views, self.net, x_ref, values=values)

    def __call__(self, x0, x_bar, u_bar, k, K, steps) -> tuple[np.ndarray, np.ndarray]:
        """(states [S, N+1, 2n], controls [S, N, n]) for the S step sizes `steps` (views, overwritten
        by the next call)."""
        self._x0[...], self._x_bar[...], self._u_bar[...], self._k[...], self._gain[...] = x0, x_bar, u_bar, k, K
        self._steps[...] = steps
        self._launch.launch()
        return self._x, self._tau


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


def reference_feedforward(dyn, reference: np.ndarray, dt: float, net, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """[N, n]: the stage controls under which the model would follow the reference's stages
    reference [N+1, 2n] (its inverse dynamics, f_hat taken off the acceleration), clipped to
    [lower, upper]."""
    n = dyn.n
    q, qd = reference[:-1, :n], reference[:-1, n:]
    qdd = (reference[1:, n:] - qd) / dt
    if net is not None:
        qdd = qdd - network_forward(net, reference[:-1])
    return np.clip(dyn.inverse_dynamics(q, qd, qdd), lower, upper)


def steady_torque(dyn, net, q: np.ndarray) -> np.ndarray:
    """[P, n]: the torque that holds the joint angles q [P, n] still in the model, nominal plus
    f_hat when `net` is given: g(q) - M(q) f_hat(q, 0)."""
    zeros = np.zeros_like(q)
    torque = dyn.bias_forces(q, zeros)
    if net is not None:
        f_hat = network_forward(net, np.concatenate([q, zeros], axis=1))
        torque = torque - np.einsum("pij,pj->pi", dyn.mass_matrix(q), f_hat)
    return torque


def joint_inertia(dyn, q: np.ndarray) -> np.ndarray:
    """diag M(q) [n] (armature included): the torque per rad/s^2 of each joint alone, the scale
    of the solvers' torque steps and noise."""
    return np.diagonal(dyn.mass_matrix(np.asarray(q, dtype=np.float64)[None])[0]).copy()
