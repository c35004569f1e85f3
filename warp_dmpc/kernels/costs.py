"""Warp kernels of the robust tracking MPC's rollout cost (METHOD section 6). Only kernels here.

Over a rollout x [K, N+1, 2n], v [K, N, n] with an artificial setpoint (x_zeta, v_zeta) per sample:

  J = sum_i ||x_i - r_i||_Q^2 + ||v_i - v_zeta||_R^2              tracking, i = 0 .. N-1
    + ||x_zeta - r_N||_T^2                                          setpoint offset
    + mu/2 sum_i sum_j max(0, g_j(x_i, v_i) + margin_i c_j)^2       tightened constraints
    + mu/2 max(0, sqrt(||x_N - x_zeta||_P^2) + margin_N - alpha)^2  terminal set

with margin_i = (1 - rho^i) / (1 - rho) w_bar, and g_j the joint position, speed and torque
limits written as g <= 0. The penalties are the quadratic (outer) part of an augmented
Lagrangian; multipliers are the solver's business. One thread per (sample, stage): each adds its
terms to cost[k] with atomic adds, which keeps the Tape adjoint exact with no loop-carried locals.
"""

import warp as wp

F64 = wp.float64


@wp.struct
class CostParams:
    """Weights and limits of the rollout cost; arrays have n (joints) or 2n (state) entries."""

    q_weight: wp.array(dtype=wp.float64)  # [2n] diagonal of Q
    r_weight: wp.array(dtype=wp.float64)  # [n] diagonal of R
    t_weight: wp.array(dtype=wp.float64)  # [2n] diagonal of T (setpoint offset)
    p_weight: wp.array(dtype=wp.float64)  # [2n] diagonal of P (terminal set)
    q_min: wp.array(dtype=wp.float64)  # [n]
    q_max: wp.array(dtype=wp.float64)  # [n]
    qd_max: wp.array(dtype=wp.float64)  # [n]
    tau_max: wp.array(dtype=wp.float64)  # [n]
    c_q: wp.array(dtype=wp.float64)  # [n] tightening constants c_j of the position limits
    c_qd: wp.array(dtype=wp.float64)  # [n] of the speed limits
    c_tau: wp.array(dtype=wp.float64)  # [n] of the torque limits
    rho: wp.float64  # contraction rate of the inner loop, 0 < rho < 1
    w_bar: wp.float64  # bound on the one-step prediction error
    alpha: wp.float64  # terminal set size
    mu: wp.float64  # penalty weight


@wp.func
def tightening(params: CostParams, i: int):
    """(1 - rho^i) / (1 - rho) w_bar: how much the constraints shrink at stage i."""
    return (F64(1.0) - wp.pow(params.rho, F64(i))) / (F64(1.0) - params.rho) * params.w_bar


@wp.func
def violation_penalty(g: wp.float64, mu: wp.float64):
    over = wp.max(g, F64(0.0))
    return F64(0.5) * mu * over * over


@wp.kernel
def stage_cost_kernel(
    params: CostParams,
    x: wp.array3d(dtype=wp.float64),  # [K, N+1, 2n]
    v: wp.array3d(dtype=wp.float64),  # [K, N, n]
    reference: wp.array3d(dtype=wp.float64),  # [K, N+1, 2n]
    v_zeta: wp.array2d(dtype=wp.float64),  # [K, n]
    cost: wp.array(dtype=wp.float64),  # [K] accumulated
    violation: wp.array2d(dtype=wp.float64),  # [K, N] largest tightened-constraint violation of each stage
):
    """Tracking and tightened-constraint terms of stage i; launched over (K, N)."""
    k, i = wp.tid()
    n = v.shape[2]
    margin = tightening(params, i)
    for j in range(2 * n):
        d = x[k, i, j] - reference[k, i, j]
        wp.atomic_add(cost, k, params.q_weight[j] * d * d)
    for j in range(n):
        du = v[k, i, j] - v_zeta[k, j]
        wp.atomic_add(cost, k, params.r_weight[j] * du * du)
        q = x[k, i, j]
        qd = x[k, i, n + j]
        u = v[k, i, j]
        g_hi = q - params.q_max[j] + params.c_q[j] * margin
        g_lo = params.q_min[j] - q + params.c_q[j] * margin
        g_qd = wp.abs(qd) - params.qd_max[j] + params.c_qd[j] * margin
        g_tau = wp.abs(u) - params.tau_max[j] + params.c_tau[j] * margin
        wp.atomic_add(
            cost, k,
            violation_penalty(g_hi, params.mu) + violation_penalty(g_lo, params.mu)
            + violation_penalty(g_qd, params.mu) + violation_penalty(g_tau, params.mu),
        )
        wp.atomic_max(violation, k, i, wp.max(wp.max(g_hi, g_lo), wp.max(g_qd, g_tau)))


@wp.kernel
def terminal_energy_kernel(
    params: CostParams,
    x: wp.array3d(dtype=wp.float64),  # [K, N+1, 2n]
    reference: wp.array3d(dtype=wp.float64),  # [K, N+1, 2n]
    x_zeta: wp.array2d(dtype=wp.float64),  # [K, 2n]
    horizon: int,
    cost: wp.array(dtype=wp.float64),  # [K] accumulated: the setpoint offset ||x_zeta - r_N||_T^2
    energy: wp.array(dtype=wp.float64),  # [K] accumulated: V_delta = ||x_N - x_zeta||_P^2
):
    """Launched over (K, 2n): one state component each (sums go through arrays, not locals)."""
    k, j = wp.tid()
    d = x_zeta[k, j] - reference[k, horizon, j]
    wp.atomic_add(cost, k, params.t_weight[j] * d * d)
    e = x[k, horizon, j] - x_zeta[k, j]
    wp.atomic_add(energy, k, params.p_weight[j] * e * e)


@wp.kernel
def terminal_set_kernel(
    params: CostParams,
    energy: wp.array(dtype=wp.float64),  # [K] V_delta
    horizon: int,
    cost: wp.array(dtype=wp.float64),  # [K] accumulated
    terminal_violation: wp.array(dtype=wp.float64),  # [K] sqrt(V_delta) + margin_N - alpha
):
    """The terminal-set constraint sqrt(V_delta) + margin_N <= alpha as a penalty; over K."""
    k = wp.tid()
    g = wp.sqrt(energy[k] + F64(1e-12)) + tightening(params, horizon) - params.alpha
    terminal_violation[k] = g
    wp.atomic_add(cost, k, violation_penalty(g, params.mu))
