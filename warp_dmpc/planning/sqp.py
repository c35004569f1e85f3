"""The robust tracking MPC by sequential quadratic programming, real-time iteration style (Diehl,
Bock and Schloeder 2005; acados' SQP-RTI): the same problem as the constrained iLQR
(planning/ilqr.py: its cost, constraints and terminal set), but every Gauss-Newton step is one
QP in which the linearised constraints hold exactly, solved by DAQP (Arnstroem, Bemporad and
Axehill 2022: a dual active-set solver for dense QPs, made for MPC). So the plan after one
warm-started iteration already meets the constraints to the linearisation's error, where an
augmented Lagrangian still needs its multipliers to settle.

The QP is condensed onto the controls' steps (single shooting: x_{i+1} - xbar_{i+1} =
sum_j S_ij du_j from the stage Jacobians A_i, B_i): min 0.5 du' H du + grad' du subject to the
torque box and the constraint rows g + C du <= 0 near activity (g above -SCREEN, or holding a dual),
H = S' W S + 2 R. A line search on the l1 merit (J + nu sum max(g, 0), nu above the duals) over a
batch of step sizes in one closed-loop rollout launch keeps full convergence safe.
"""

from __future__ import annotations

import daqp
import numpy as np

from warp_dmpc.planning.base import SolveResult
from warp_dmpc.planning.cost import CostConfig
from warp_dmpc.planning.ilqr import ConstrainedILQR, GaussNewtonConfig

SCREEN = 0.5  # constraint rows with g > -SCREEN enter the QP (rad, rad/s or m from their limit)

DAQP_INF = 1e30  # DAQP's "no bound"


def condense(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """S [N, 2n, N n]: d x_{i+1} / d u_j of the linearised rollout (zero for j > i)."""
    N, nx, n = B.shape
    S = np.zeros((N, nx, N * n))
    S[0, :, :n] = B[0]
    for i in range(1, N):
        S[i, :, : i * n] = A[i] @ S[i - 1, :, : i * n]
        S[i, :, i * n : (i + 1) * n] = B[i]
    return S


class SQPRTI(ConstrainedILQR):
    """SQP on the iLQR's problem (module docstring): it shares the problem's definition and the
    Warp launches (stage Jacobians, constraint rows, the batched rollout) and replaces the
    Riccati pass and the multiplier updates by one DAQP solve per iteration."""

    PLANNER = "sqp"

    def __init__(self, dyn, cost: CostConfig = CostConfig(), solver: GaussNewtonConfig = GaussNewtonConfig(), net=None,
                 dt_ctrl: float | None = None, value_term=None):
        super().__init__(dyn, cost, solver, net=net, dt_ctrl=dt_ctrl, value_term=value_term)
        self.qp_faults = 0

    def _restart(self, q) -> None:
        super()._restart(q)
        self.duals = np.zeros((self.N + 1, self.constraints.m))
        self.dual_terminal = 0.0

    def _l1_merit(self, x, u, reference, ur, centre, nu):
        """(J + nu (sum of the violations), J, the constraint rows) of plans x [S, N+1, 2n], u [S, N, n]."""
        _, track, g, g_terminal = self._merit(x, u, reference, ur, centre)
        excess = np.maximum(self._terminal_excess(g_terminal), 0)
        return track + nu * (np.maximum(g[:, 1:], 0).sum((1, 2)) + excess), track, g

    def solve(self, x0, reference, adjoint: bool = False, iterations: int | None = None) -> SolveResult:
        """Plan from x0 [2n] along reference [N+1, 2n]; as ConstrainedILQR.solve."""
        n, N = self.n, self.N
        zeros_K = np.zeros((N, n, 2 * n))
        cfg, x0, reference, ur, centre, x, u, timer = self._begin(
            x0, reference, iterations, ("rollout", "linearise", "qp", "forward"), zeros_K)
        tick = timer.tick
        weights = np.tile(2 * self.Q, N)  # W: stages 1 .. N
        Nn = N * n
        fault, iters, stationarity, track = "", 0, np.inf, np.nan
        while True:
            A, B = self._linearise(x, u)
            S = condense(A, B)
            g, G = self.constraints.evaluate(x)
            hx = self._tracking_gradient(x, reference, centre)[1][1:]
            hu = 2 * self.R * (u - ur)
            Sf = S.reshape(N * 2 * n, Nn)
            push = Sf.T @ hx.ravel()
            grad = hu.ravel() + push
            # the constraint rows near activity or holding a dual, as rows in du (stages 1 .. N)
            rows = np.flatnonzero((g[1:].ravel() > -SCREEN) | (self.duals[1:].ravel() > 0))
            stage, row = np.divmod(rows, self.constraints.m)
            C = np.einsum("rk,rkj->rj", G[1:][stage, row], S[stage])
            g_terminal = float(self._terminal_g(x[-1], centre))
            c_terminal = 2 * (self.P @ (x[-1] - centre)) @ S[-1]
            # the KKT conditions with the last QP's duals
            lagrangian = grad + C.T @ self.duals[1:].ravel()[rows] + self.dual_terminal * c_terminal
            lo, hi = (self.lower - u).ravel(), (self.upper - u).ravel()
            held = ((hi <= 1e-9) & (lagrangian < 0)) | ((lo >= -1e-9) & (lagrangian > 0))
            residual = np.where(held, 0.0, lagrangian)
            scale = max(1.0, float(np.abs(hu).max()), float(np.abs(push).max()),
                        float(np.abs(lagrangian - grad).max()))
            stationarity = float(np.abs(residual).max()) / scale
            violation = max(float(g[1:].max(initial=0.0)), float(self._terminal_excess(g_terminal)), 0.0)
            tick("linearise")
            if not (np.isfinite(stationarity) and np.all(np.isfinite(S))):
                fault = f"non-finite linearisation at iteration {iters}"
                break
            if stationarity <= cfg.tolerance and violation <= cfg.tolerance:
                break
            H = (Sf.T * weights) @ Sf
            H[np.diag_indices(Nn)] += np.tile(2 * self.R, N)
            if self._value_metric is not None:  # V_hat's Hessian at x_N, exact for its quadratic form
                H += 2 * S[-1].T @ self._value_metric @ S[-1]
            if self.dual_terminal > 0:  # the terminal set's curvature at its multiplier
                SN = S[-1]
                H += self.dual_terminal * 2 * SN.T @ self.P @ SN
            A_qp = np.vstack([C, c_terminal[None]])
            upper = np.concatenate([hi, -g[1:].ravel()[rows], [-g_terminal]])
            lower = np.concatenate([lo, np.full(len(rows) + 1, -DAQP_INF)])
            step, _, flag, info = daqp.solve(H, grad, A_qp, upper, lower)
            tick("qp")
            iters += 1
            if flag < 1 or not np.all(np.isfinite(step)):
                self.qp_faults += 1
                fault = f"the QP failed (DAQP exit flag {flag}) at iteration {iters}"
                break
            duals = np.asarray(info["lam"])
            self.duals[...] = 0.0
            self.duals[1:].reshape(-1)[rows] = np.maximum(duals[Nn : Nn + len(rows)], 0.0)
            self.dual_terminal = max(float(duals[-1]), 0.0)
            nu = 2.0 * max(float(self.duals.max(initial=0.0)), self.dual_terminal) + 1.0
            du = step.reshape(N, n)
            current = self._l1_merit(x[None], u[None], reference, ur, centre, nu)[0]
            xs, us = self.rollout(x0, x, u, du, zeros_K, self.steps)  # u + a du, open loop
            merits, tracks, gs = self._l1_merit(xs, us, reference, ur, centre, nu)
            tick("forward")
            ok = np.isfinite(merits) & (merits < current[0])
            if not ok.any():
                break  # no step size helps: this is as far as Gauss-Newton goes from here
            s = int(np.argmax(ok))
            x, u, g = xs[s].copy(), us[s].copy(), gs[s]
            track = float(tracks[s])
            if iters == cfg.iterations:
                break  # (real-time iteration: the residuals stay those of the last linearisation point)
        if not np.isfinite(track):
            track = float(self._merit(x[None], u[None], reference, ur, centre)[1][0])
        costates = self._costates(x, u, reference, ur, centre) if adjoint and not fault else None
        return self._finish(x0, x, u, centre, track, g, timer, fault, iters, stationarity, adjoint=costates)

    def _costates(self, x, u, reference, ur, centre) -> np.ndarray:
        """[N+1, 2n] dJ/dx_i of the Lagrangian at the returned plan (its last QP's duals on the
        constraint rows and the terminal set), by one more linearisation there: at the optimum the
        gradient of the cost-to-go from each stage, V_hat's Sobolev target."""
        A, B = self._linearise(x, u)
        d, lx = self._tracking_gradient(x, reference, centre)
        lx[-1] += self.dual_terminal * 2 * self.P @ d[-1]
        if self.constraints.m:
            _, G = self.constraints.evaluate(x)
            lx[1:] += np.einsum("imk,im->ik", G[1:], self.duals[1:])
        self._load(A, B, lx, self.passes.view["lxx"], 2 * self.R * (u - ur))
        return self.passes.costates()[0].copy()

    def _shift(self) -> None:
        self.duals[:-1] = self.duals[1:].copy()
