"""Warp kernels of the Gauss-Newton MPC's backward passes (planning/ilqr.py). Only kernels here.

One thread walks the horizon backwards (the recursion is sequential; its per-stage algebra is
small dense matrices, which compiled loops do far faster than numpy's per-call overhead):
- `riccati_kernel`: the box-constrained Riccati pass of iLQR/DDP. Per stage the Q-function's
  derivatives, then min 0.5 du' Quu du + Qu' du within the torque bounds by projected Newton
  (Tassa, Mansard and Todorov 2014: Cholesky of Quu on the free controls, a projected line search),
  the gains k, K (K zero in the rows the bounds hold) and the value function's derivatives.
- `costate_kernel`: the costates p_i = lx_i + A_i' p_{i+1} and the controls' gradients
  lu_i + B_i' p_{i+1}: the first-order conditions the solver reports.
Written by hand, built without backward code.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

F64 = wp.float64


@wp.func
def cholesky(H: wp.array2d(dtype=wp.float64), free: wp.array(dtype=wp.int32), n: int,
             L: wp.array2d(dtype=wp.float64)):
    """L L' = H restricted to the free rows and columns (identity elsewhere)."""
    for i in range(n):
        for j in range(n):
            L[i, j] = F64(0.0)
    for j in range(n):
        if free[j] == 0:
            L[j, j] = F64(1.0)
            continue
        s = H[j, j]
        for m in range(j):
            s -= L[j, m] * L[j, m]
        d = wp.sqrt(wp.max(s, F64(1e-300)))
        L[j, j] = d
        for i in range(j + 1, n):
            if free[i] != 0:
                t = H[i, j]
                for m in range(j):
                    t -= L[i, m] * L[j, m]
                L[i, j] = t / d


@wp.func
def cholesky_solve(L: wp.array2d(dtype=wp.float64), free: wp.array(dtype=wp.int32), n: int,
                   b: wp.array2d(dtype=wp.float64), row: int, out: wp.array2d(dtype=wp.float64), out_row: int):
    """out[out_row] = -(L L')^-1 b[row] on the free entries, 0 on the others."""
    for i in range(n):
        s = F64(0.0)
        if free[i] != 0:
            s = b[row, i]
            for m in range(i):
                s -= L[i, m] * out[out_row, m]
            s = s / L[i, i]
        out[out_row, i] = s
    for j in range(n):
        i = n - 1 - j
        s = out[out_row, i]
        if free[i] != 0:
            for m in range(i + 1, n):
                s -= L[m, i] * out[out_row, m]
            s = s / L[i, i]
        out[out_row, i] = s
    for i in range(n):
        out[out_row, i] = -out[out_row, i]


@wp.func
def box_quadratic(Quu: wp.array2d(dtype=wp.float64), Qu: wp.array2d(dtype=wp.float64), du: wp.array2d(dtype=wp.float64),
                  row: int, n: int):
    """0.5 du' Quu du + Qu' du of du[row]."""
    value = F64(0.0)
    for i in range(n):
        hd = F64(0.0)
        for j in range(n):
            hd += Quu[i, j] * du[row, j]
        value += du[row, i] * (F64(0.5) * hd + Qu[0, i])
    return value


@wp.kernel
def riccati_kernel(
    A: wp.array3d(dtype=wp.float64),  # [N, 2n, 2n]
    B: wp.array3d(dtype=wp.float64),  # [N, 2n, n]
    lx: wp.array2d(dtype=wp.float64),  # [N+1, 2n]
    lxx: wp.array3d(dtype=wp.float64),  # [N+1, 2n, 2n]
    lu: wp.array2d(dtype=wp.float64),  # [N, n]
    luu: wp.array(dtype=wp.float64),  # [n] diagonal of the control Hessian (2 R)
    du_lo: wp.array2d(dtype=wp.float64),  # [N, n] bounds of the step: -bound - u
    du_hi: wp.array2d(dtype=wp.float64),  # [N, n] bound - u
    reg: wp.float64,  # Levenberg-Marquardt, relative to Quu's largest diagonal entry
    horizon: int,
    # scratch
    Vx: wp.array2d(dtype=wp.float64),  # [1, 2n]
    Vxx: wp.array2d(dtype=wp.float64),  # [2n, 2n]
    VA: wp.array2d(dtype=wp.float64),  # [2n, 2n]
    VB: wp.array2d(dtype=wp.float64),  # [2n, n]
    Qx: wp.array2d(dtype=wp.float64),  # [1, 2n]
    Qu: wp.array2d(dtype=wp.float64),  # [1, n]
    Qxx: wp.array2d(dtype=wp.float64),  # [2n, 2n]
    Quu: wp.array2d(dtype=wp.float64),  # [n, n]
    Qux: wp.array2d(dtype=wp.float64),  # [n, 2n]
    L: wp.array2d(dtype=wp.float64),  # [n, n]
    vec: wp.array2d(dtype=wp.float64),  # [4, n] du, step, trial, gradient
    free: wp.array(dtype=wp.int32),  # [n]
    # out
    k: wp.array2d(dtype=wp.float64),  # [N, n]
    K: wp.array3d(dtype=wp.float64),  # [N, n, 2n]
    expected: wp.array(dtype=wp.float64),  # [1] predicted change of the merit for a full step
):
    nx = lx.shape[1]
    n = lu.shape[1]
    for a in range(nx):
        Vx[0, a] = lx[horizon, a]
        for b in range(nx):
            Vxx[a, b] = lxx[horizon, a, b]
    change = F64(0.0)
    for step in range(horizon):
        i = horizon - 1 - step
        for a in range(nx):
            for b in range(nx):
                s = F64(0.0)
                for c in range(nx):
                    s += Vxx[a, c] * A[i, c, b]
                VA[a, b] = s
            for b in range(n):
                s = F64(0.0)
                for c in range(nx):
                    s += Vxx[a, c] * B[i, c, b]
                VB[a, b] = s
        for a in range(nx):
            s = lx[i, a]
            for c in range(nx):
                s += A[i, c, a] * Vx[0, c]
            Qx[0, a] = s
            for b in range(nx):
                t = lxx[i, a, b]
                for c in range(nx):
                    t += A[i, c, a] * VA[c, b]
                Qxx[a, b] = t
        biggest = F64(0.0)
        for a in range(n):
            s = lu[i, a]
            for c in range(nx):
                s += B[i, c, a] * Vx[0, c]
            Qu[0, a] = s
            for b in range(n):
                t = F64(0.0)
                if a == b:
                    t = luu[a]
                for c in range(nx):
                    t += B[i, c, a] * VB[c, b]
                Quu[a, b] = t
            biggest = wp.max(biggest, Quu[a, a])
            for b in range(nx):
                t = F64(0.0)
                for c in range(nx):
                    t += B[i, c, a] * VA[c, b]
                Qux[a, b] = t
        for a in range(n):
            Quu[a, a] = Quu[a, a] + reg * biggest
            free[a] = 1
        # the unconstrained step first; projected Newton only when it leaves the box
        cholesky(Quu, free, n, L)
        cholesky_solve(L, free, n, Qu, 0, vec, 0)
        inside = int(1)
        for a in range(n):
            if vec[0, a] < du_lo[i, a] - F64(1e-12) or vec[0, a] > du_hi[i, a] + F64(1e-12):
                inside = 0
        if inside == 0:
            for a in range(n):
                vec[0, a] = wp.min(wp.max(vec[0, a], du_lo[i, a]), du_hi[i, a])
            for it in range(20):
                any_free = int(0)
                for a in range(n):
                    g = Qu[0, a]
                    for b in range(n):
                        g += Quu[a, b] * vec[0, b]
                    vec[3, a] = g
                    clamped = (vec[0, a] <= du_lo[i, a] + F64(1e-12) and g > F64(0.0)) or (
                        vec[0, a] >= du_hi[i, a] - F64(1e-12) and g < F64(0.0))
                    free[a] = 1
                    if clamped:
                        free[a] = 0
                    else:
                        any_free = 1
                if any_free == 0:
                    break
                cholesky(Quu, free, n, L)
                cholesky_solve(L, free, n, vec, 3, vec, 1)  # the Newton step on the free controls
                before = box_quadratic(Quu, Qu, vec, 0, n)
                moved = F64(0.0)
                a_step = F64(1.0)
                for ls in range(8):
                    for a in range(n):
                        vec[2, a] = wp.min(wp.max(vec[0, a] + a_step * vec[1, a], du_lo[i, a]), du_hi[i, a])
                    if box_quadratic(Quu, Qu, vec, 2, n) <= before:
                        break
                    a_step = a_step * F64(0.5)
                for a in range(n):
                    moved = wp.max(moved, wp.abs(vec[2, a] - vec[0, a]))
                    vec[0, a] = vec[2, a]
                if moved < F64(1e-12):
                    break
            cholesky(Quu, free, n, L)
        # gains: k = du; K = -Quu_ff^-1 Qux_f on the free rows (columns one by one)
        for a in range(n):
            k[i, a] = vec[0, a]
        for b in range(nx):
            for a in range(n):
                vec[3, a] = Qux[a, b]
            cholesky_solve(L, free, n, vec, 3, vec, 1)
            for a in range(n):
                K[i, a, b] = vec[1, a]
        # the value function: Vx = Qx + K'Quu k + K'Qu + Qux'k, Vxx = Qxx + K'Quu K + K'Qux + Qux'K
        for a in range(n):
            s = Qu[0, a]
            for b in range(n):
                s += Quu[a, b] * k[i, b]
            vec[3, a] = s  # Quu k + Qu
            change += k[i, a] * (Qu[0, a] + F64(0.5) * (s - Qu[0, a]))
        for a in range(nx):
            s = Qx[0, a]
            for c in range(n):
                s += K[i, c, a] * vec[3, c] + Qux[c, a] * k[i, c]
            Vx[0, a] = s
        for a in range(n):  # Quu K + Qux into Qux's place (Qux is used up)
            for b in range(nx):
                s = Qux[a, b]
                for c in range(n):
                    s += Quu[a, c] * K[i, c, b]
                VB[b, a] = s  # VB reused as (Quu K + Qux)' [2n, n]
        for a in range(nx):
            for b in range(nx):
                s = Qxx[a, b]
                for c in range(n):
                    s += K[i, c, a] * VB[b, c] + Qux[c, a] * K[i, c, b]
                VA[a, b] = s
        for a in range(nx):
            for b in range(nx):
                Vxx[a, b] = F64(0.5) * (VA[a, b] + VA[b, a])
    expected[0] = change


@wp.kernel
def costate_kernel(
    A: wp.array3d(dtype=wp.float64),  # [N, 2n, 2n]
    B: wp.array3d(dtype=wp.float64),  # [N, 2n, n]
    lx: wp.array2d(dtype=wp.float64),  # [N+1, 2n]
    lu: wp.array2d(dtype=wp.float64),  # [N, n]
    horizon: int,
    p: wp.array2d(dtype=wp.float64),  # [N+1, 2n] out: the costates dJ/dx_i
    push: wp.array2d(dtype=wp.float64),  # [N, n] out: B_i' p_{i+1}
    grad: wp.array2d(dtype=wp.float64),  # [N, n] out: dJ/du_i = lu_i + B_i' p_{i+1}
):
    nx = lx.shape[1]
    n = lu.shape[1]
    for a in range(nx):
        p[horizon, a] = lx[horizon, a]
    for step in range(horizon):
        i = horizon - 1 - step
        for a in range(n):
            s = F64(0.0)
            for c in range(nx):
                s += B[i, c, a] * p[i + 1, c]
            push[i, a] = s
            grad[i, a] = lu[i, a] + s
        for a in range(nx):
            s = lx[i, a]
            for c in range(nx):
                s += A[i, c, a] * p[i + 1, c]
            p[i, a] = s
