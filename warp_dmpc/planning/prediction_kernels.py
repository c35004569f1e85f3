"""Warp kernels of the MPC's prediction model: the nominal dynamics plus the learned f_hat.

x(i+1) = Euler(x(i), a_nominal(x(i), v(i)) + f_hat(x(i))), one semi-implicit Euler step of dt_mpc
per stage. f_hat is the `UncertaintyNet` MLP, its weights copied from torch into one flat array.
The forward rollout and its adjoint are one launch each, with the horizon inside (at K = 1 a launch
per stage would cost more than the stage). f_hat enters either exactly (the MLP, `NetParams`) or to
first order about a plan (`LinearResidual`, far cheaper per stage). Both are written by hand and not differentiated by Warp,
so locals may carry across loop iterations and the module is built without backward code.
Only `@wp.func`, `@wp.struct` and `@wp.kernel` live here; `warp_dmpc.planning.prediction` launches them;
f_hat's MLP functions come from warp_dmpc/nets/fhat_kernels.py.
"""

import warp as wp

from warp_dmpc.dynamics.kernels import (
    ChainModel,
    Workspace,
    articulated_body_accelerations,
    inverse_mass_solve,
    rnea_reverse,
    rnea_torques,
    ws_row,
)
from warp_dmpc.nets.fhat_kernels import NetParams, mlp_forward, mlp_vjp

wp.set_module_options({"enable_backward": False})

F64 = wp.float64


@wp.struct
class LinearResidual:
    """f_hat to first order about a plan, stage by stage, shared by every sample:
    f_hat(x, t) = f[t] + J[t] (x - x_ref[t]). `active` = 0: not used."""

    active: int
    x_ref: wp.array2d(dtype=wp.float64)  # [T, 2n]
    f: wp.array2d(dtype=wp.float64)  # [T, n]
    jac: wp.array3d(dtype=wp.float64)  # [T, n, 2n]


@wp.func
def linear_residual(lin: LinearResidual, x: wp.array3d(dtype=wp.float64), k: int, t: int, n: int,
                    f_hat: wp.array3d(dtype=wp.float64)):
    for o in range(n):
        f = lin.f[t, o]
        for j in range(2 * n):
            f += lin.jac[t, o, j] * (x[k, t, j] - lin.x_ref[t, j])
        f_hat[k, t, o] = f


@wp.func
def linear_residual_vjp(lin: LinearResidual, k: int, t: int, n: int, f_bar: wp.array3d(dtype=wp.float64),
                        adj_x: wp.array3d(dtype=wp.float64)):
    for j in range(2 * n):
        g = F64(0.0)
        for o in range(n):
            g += lin.jac[t, o, j] * f_bar[k, t, o]
        adj_x[k, t, j] = adj_x[k, t, j] + g


@wp.func
def euler_step(x: wp.array3d(dtype=wp.float64), qdd_nominal: wp.array3d(dtype=wp.float64),
               f_hat: wp.array3d(dtype=wp.float64), dt: wp.float64, k: int, t: int, n: int):
    """x[k, t+1] from x[k, t]: semi-implicit Euler with the acceleration a_nominal + f_hat."""
    for i in range(n):
        qd_next = x[k, t, n + i] + dt * (qdd_nominal[k, t, i] + f_hat[k, t, i])
        x[k, t + 1, n + i] = qd_next
        x[k, t + 1, i] = x[k, t, i] + dt * qd_next


@wp.kernel
def model_rollout_kernel(
    model: ChainModel,
    net: NetParams,
    lin: LinearResidual,
    x0: wp.array2d(dtype=wp.float64),  # [K, 2n]
    tau: wp.array3d(dtype=wp.float64),  # [K, T, n]
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, T, n] known wrenches (usually zero)
    dt: wp.float64,
    implicit_damping_dt: wp.float64,
    horizon: int,
    ws: Workspace,
    qdd_nominal: wp.array3d(dtype=wp.float64),  # [K, T, n] out
    f_hat: wp.array3d(dtype=wp.float64),  # [K, T, n] out (zero without a network)
    pre: wp.array3d(dtype=wp.float64),  # [K, T, H] out
    post: wp.array3d(dtype=wp.float64),  # [K, T, H] out
    x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n] out
):
    k = wp.tid()
    n = model.n
    for i in range(2 * n):
        x[k, 0, i] = x0[k, i]
    for t in range(horizon):
        articulated_body_accelerations(model, x, tau, wrench, implicit_damping_dt, ws, k, t, qdd_nominal)
        if net.layers > 0:
            mlp_forward(net, x, k, t, n, pre, post, f_hat)
        elif lin.active != 0:
            linear_residual(lin, x, k, t, n, f_hat)
        euler_step(x, qdd_nominal, f_hat, dt, k, t, n)


@wp.kernel
def model_rollout_adjoint_kernel(
    model: ChainModel,
    net: NetParams,
    lin: LinearResidual,
    x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n] the forward pass's
    qdd_nominal: wp.array3d(dtype=wp.float64),  # [K, T, n] the forward pass's
    wrench: wp.array3d(dtype=wp.spatial_vectord),
    ws: Workspace,  # the forward pass's scratch
    pre: wp.array3d(dtype=wp.float64),
    post: wp.array3d(dtype=wp.float64),
    dt: wp.float64,
    horizon: int,
    adj_x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n] in: seeds on every state; out: their adjoints
    adj_tau: wp.array3d(dtype=wp.float64),  # [K, T, n] out
    adj_wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, T, n] out
    adj_x0: wp.array2d(dtype=wp.float64),  # [K, 2n] out
    acc_bar: wp.array3d(dtype=wp.float64),  # [K, T, n] scratch: adjoint of the total acceleration
    neg_lambda: wp.array3d(dtype=wp.float64),  # [K, T, n] scratch
    rnea_tau: wp.array3d(dtype=wp.float64),  # [K, T, n] scratch
    buf: wp.array3d(dtype=wp.float64),  # [K, 2, widest layer] scratch
):
    """The whole rollout in reverse. Per stage: the Euler step; f_hat's vector-Jacobian product;
    the nominal acceleration's as in `rollout_step_adjoint_kernel` (tau_bar = (M + h D)^-1 a_bar,
    (q, qd, w)_bar = -tau_bar^T dID/d(q, qd, w) on the stored kinematics)."""
    k = wp.tid()
    n = model.n
    for j in range(horizon):
        t = horizon - 1 - j
        for i in range(n):
            adj_q_next = adj_x[k, t + 1, i]
            adj_qd_next = adj_x[k, t + 1, n + i] + dt * adj_q_next
            adj_x[k, t, i] = adj_x[k, t, i] + adj_q_next
            adj_x[k, t, n + i] = adj_x[k, t, n + i] + adj_qd_next
            acc_bar[k, t, i] = dt * adj_qd_next
            adj_tau[k, t, i] = dt * adj_qd_next
        if net.layers > 0:
            mlp_vjp(net, x, k, t, n, pre, post, acc_bar, buf, adj_x)
        elif lin.active != 0:
            linear_residual_vjp(lin, k, t, n, acc_bar, adj_x)
        inverse_mass_solve(ws, ws_row(ws, k, t), n, adj_tau, k, t)
        for i in range(n):
            neg_lambda[k, t, i] = -adj_tau[k, t, i]
        rnea_torques(model, x, qdd_nominal, wrench, ws, k, t, rnea_tau)
        rnea_reverse(model, x, qdd_nominal, wrench, ws, k, t, neg_lambda, adj_x, adj_wrench)
    for i in range(2 * n):
        adj_x0[k, i] = adj_x[k, 0, i]


@wp.kernel
def feedback_rollout_kernel(
    model: ChainModel,
    lin: LinearResidual,
    x0: wp.array(dtype=wp.float64),  # [2n] the measured start
    x_bar: wp.array2d(dtype=wp.float64),  # [T+1, 2n] the nominal plan
    u_bar: wp.array2d(dtype=wp.float64),  # [T, n] its controls
    feedforward: wp.array2d(dtype=wp.float64),  # [T, n] the step's open-loop part k_i
    gain: wp.array3d(dtype=wp.float64),  # [T, n, 2n] the feedback K_i
    steps: wp.array(dtype=wp.float64),  # [S] line-search step sizes, one sample each
    u_lo: wp.array2d(dtype=wp.float64),  # [T, n] torque bounds per stage
    u_hi: wp.array2d(dtype=wp.float64),
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [S, T, n] zero
    dt: wp.float64,
    implicit_damping_dt: wp.float64,
    horizon: int,
    ws: Workspace,
    tau: wp.array3d(dtype=wp.float64),  # [S, T, n] out: u_i = clip(u_bar_i + a k_i + K_i (x_i - x_bar_i))
    qdd_nominal: wp.array3d(dtype=wp.float64),  # [S, T, n] out
    f_hat: wp.array3d(dtype=wp.float64),  # [S, T, n] out
    x: wp.array3d(dtype=wp.float64),  # [S, T+1, 2n] out
):
    """The closed-loop forward pass of iLQR/DDP: the new controls are computed stage by stage from
    the states they produce (Li and Todorov 2004), one line-search step size per thread."""
    k = wp.tid()
    n = model.n
    a = steps[k]
    for i in range(2 * n):
        x[k, 0, i] = x0[i]
    for t in range(horizon):
        for o in range(n):
            u = u_bar[t, o] + a * feedforward[t, o]
            for j in range(2 * n):
                u += gain[t, o, j] * (x[k, t, j] - x_bar[t, j])
            tau[k, t, o] = wp.min(wp.max(u, u_lo[t, o]), u_hi[t, o])
        articulated_body_accelerations(model, x, tau, wrench, implicit_damping_dt, ws, k, t, qdd_nominal)
        if lin.active != 0:
            linear_residual(lin, x, k, t, n, f_hat)
        euler_step(x, qdd_nominal, f_hat, dt, k, t, n)
