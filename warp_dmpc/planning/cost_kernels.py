"""Warp kernels of the robust tracking MPC's rollout cost (METHOD section 6). Only kernels here.

Over a rollout x [K, N+1, 2n], v [K, N, n] with an artificial setpoint (x_zeta, v_zeta) per sample:

  J = sum_i ||x_i - r_i||_Q^2 + ||v_i - v_zeta||_R^2              tracking, i = 0 .. N-1
    + ||x_zeta - r_N||_T^2                                          setpoint offset
    + sum_i sum_j psi(g_j(x_i, v_i) + margin_i c_j, lambda_ij)      tightened constraints
    + psi(sqrt(||x_N - x_zeta||_P^2) + margin_N - alpha, lambda_N)  terminal set (P: per-joint 2x2 blocks)

with margin_i = (1 - rho^i) / (1 - rho) w_bar, g_j the joint position (upper, lower), speed and
torque limits written as g <= 0, and psi(g, l) = (max(0, l + mu g)^2 - l^2) / (2 mu) the augmented
Lagrangian term of an inequality (Nocedal and Wright 17.4; l = 0: the quadratic penalty). The
solver owns the multipliers lambda >= 0 and updates them from the `constraint` values written here.
One thread per (sample, stage): each adds its terms to cost[k] with atomic adds, which keeps the
Tape adjoint exact with no loop-carried locals.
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
    p_cross: wp.array(dtype=wp.float64)  # [n] P's cross terms: P[j, n+j] = P[n+j, j]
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
    mu: wp.float64  # penalty weight of the stage constraints
    terminal_mu: wp.float64  # of the terminal set


@wp.func
def tightening(params: CostParams, i: int):
    """(1 - rho^i) / (1 - rho) w_bar: how much the constraints shrink at stage i."""
    return (F64(1.0) - wp.pow(params.rho, F64(i))) / (F64(1.0) - params.rho) * params.w_bar


@wp.func
def lagrangian_term(g: wp.float64, lam: wp.float64, mu: wp.float64):
    over = wp.max(lam + mu * g, F64(0.0))
    return F64(0.5) * (over * over - lam * lam) / mu


@wp.kernel
def stage_cost_kernel(
    params: CostParams,
    x: wp.array3d(dtype=wp.float64),  # [K, N+1, 2n]
    v: wp.array3d(dtype=wp.float64),  # [K, N, n]
    reference: wp.array3d(dtype=wp.float64),  # [K, N+1, 2n]
    v_zeta: wp.array2d(dtype=wp.float64),  # [K, n]
    multiplier: wp.array3d(dtype=wp.float64),  # [K, N, 4n] lambda of (upper, lower, speed, torque) x joint
    cost: wp.array(dtype=wp.float64),  # [K] accumulated
    violation: wp.array2d(dtype=wp.float64),  # [K, N] largest tightened-constraint violation of each stage
    constraint: wp.array3d(dtype=wp.float64),  # [K, N, 4n] the tightened constraint values g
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
        mu = params.mu
        wp.atomic_add(
            cost, k,
            lagrangian_term(g_hi, multiplier[k, i, j], mu) + lagrangian_term(g_lo, multiplier[k, i, n + j], mu)
            + lagrangian_term(g_qd, multiplier[k, i, 2 * n + j], mu)
            + lagrangian_term(g_tau, multiplier[k, i, 3 * n + j], mu),
        )
        constraint[k, i, j] = g_hi
        constraint[k, i, n + j] = g_lo
        constraint[k, i, 2 * n + j] = g_qd
        constraint[k, i, 3 * n + j] = g_tau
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
    n = x_zeta.shape[1] / 2
    if j < n:  # the joint's cross term, once
        e_qd = x[k, horizon, n + j] - x_zeta[k, n + j]
        wp.atomic_add(energy, k, F64(2.0) * params.p_cross[j] * e * e_qd)


@wp.kernel
def terminal_set_kernel(
    params: CostParams,
    energy: wp.array(dtype=wp.float64),  # [K] V_delta
    horizon: int,
    multiplier: wp.array(dtype=wp.float64),  # [K] lambda of the terminal set
    cost: wp.array(dtype=wp.float64),  # [K] accumulated
    terminal_violation: wp.array(dtype=wp.float64),  # [K] sqrt(V_delta) + margin_N - alpha
):
    """The terminal-set constraint sqrt(V_delta) + margin_N <= alpha as a penalty; over K."""
    k = wp.tid()
    g = wp.sqrt(energy[k] + F64(1e-12)) + tightening(params, horizon) - params.alpha
    terminal_violation[k] = g
    wp.atomic_add(cost, k, lagrangian_term(g, multiplier[k], params.terminal_mu))
