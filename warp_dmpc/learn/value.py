"""Deep value learning (METHOD section 7: the paper's Algorithm 1, after Hoeller, Farshidian and
Hutter, "Deep Value Model Predictive Control", CoRL 2019).

V_hat(x, r) estimates the MPC's cost-to-go beyond its horizon from state x with the reference r at
that stage. The gradient MPC takes it as its value term (`ValueTerm`): at stage N only
(terminal) or at every stage as well (running plus terminal). Its gradient dV_hat/dx enters the
Warp adjoint's seed; that is the bridge from torch into the MPC's tape.

Training (`ValueLearner`), Algorithm 1:
1. solve the MPC with the current V_hat from start states (the dataset's, then online episodes);
2. store each plan: its states, reference, stage costs, and the Warp adjoint dJ/dx_i along it
   (at the optimum the adjoint is the gradient of the cost-to-go: the Sobolev target), the
   bridge from the rollout back into torch;
3. fit V_hat to n-step targets y_i = sum_{l=i}^{m-1} c_l + V_target(x_m), m = min(i + n, N),
   bootstrapped with a Polyak-averaged target network, plus the Sobolev term ||dV_hat/dx - dJ/dx||^2.
Costs are `dense` (the MPC's tracking cost) or `sparse` (1 outside an epsilon-ball of the
reference, 0 inside; the MPC then has no dense tracking term and V_hat alone shapes the plan).
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import torch

from warp_dmpc.core.config import ConfigError
from warp_dmpc.nets.value import ValueConfig, ValueNet, ValueTerm
from warp_dmpc.planning.cost import CostConfig, tracking_stage_costs
from warp_dmpc.planning.gradient import SolverConfig
from warp_dmpc.planning.ilqr import GaussNewtonConfig
from warp_dmpc.planning.registry import build_planner


def stage_costs(plan: np.ndarray, reference: np.ndarray, cost: CostConfig, config: ValueConfig) -> np.ndarray:
    """[N] the cost c_i of stages 0 .. N-1 of a plan [N+1, 2n] that V_hat's targets sum.

    dense: the MPC's tracking term ||x_i - r_i||_Q^2 (its R term, weight 1e-4, and the
    constraint terms, zero inside the limits, are left out); sparse: 1 outside the epsilon-ball."""
    if config.cost == "sparse":
        n = plan.shape[1] // 2
        return (np.linalg.norm(plan[:-1, :n] - reference[:-1, :n], axis=1) > config.epsilon).astype(np.float64)
    return tracking_stage_costs(plan, reference, cost)


class ReplayBuffer:
    """Whole plans in a ring: states and reference [P, N+1, 2n], stage costs [P, N], adjoints
    [P, N+1, 2n]."""

    def __init__(self, capacity: int, horizon: int, n: int):
        self.states = np.zeros((capacity, horizon + 1, 2 * n))
        self.reference = np.zeros_like(self.states)
        self.adjoint = np.zeros_like(self.states)
        self.costs = np.zeros((capacity, horizon))
        self.capacity, self.size, self.next = capacity, 0, 0

    def add(self, states, reference, costs, adjoint) -> None:
        i = self.next
        self.states[i], self.reference[i], self.costs[i], self.adjoint[i] = states, reference, costs, adjoint
        self.next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)


class ValueLearner:
    """Algorithm 1 around one gradient MPC whose value term is the learner's V_hat.

    `collect(starts, references)` solves from each start and stores the plans; `fit(steps)`
    takes Adam steps on the n-step and Sobolev losses; `mpc` is the planner (with V_hat) to
    deploy, e.g. as the cascade's planner: `planner` names it (planning.registry), `solver` holds
    its settings (a SolverConfig for "gradient", a GaussNewtonConfig for "sqp" and "ilqr", which take
    V_hat's quadratic form as their exact terminal cost)."""

    def __init__(self, dyn, config: ValueConfig = ValueConfig(), cost: CostConfig = CostConfig(),
                 solver: SolverConfig | GaussNewtonConfig = SolverConfig(), net=None, warm_solves: int = 3,
                 planner: str = "gradient"):
        config.validate()
        if config.cost == "sparse":  # no dense tracking: the value alone steers towards the reference
            cost = replace(cost, q_weight=0.0, qd_weight=0.0)
        if planner != "gradient" and config.sobolev_target == "cost-to-go":
            raise ConfigError("value.sobolev_target = 'cost-to-go' needs the gradient planner's adjoint pass; "
                              f"the {planner} planner gives the objective's costates ('objective')")
        self.cost, self.solver, self.planner = cost, solver, planner
        self._start_fit(dyn.n, config, solver.horizon, config.buffer_size)
        self.term = ValueTerm(self.value, config)
        self.mpc = build_planner(planner, dyn, cost, solver, net=net, value_term=self.term)
        self.warm_solves = warm_solves  # solves per start (warm-started) before its plan is stored

    @classmethod
    def fit_only(cls, n: int, config: ValueConfig, horizon: int, capacity: int) -> ValueLearner:
        """A learner with V_hat, its target network, optimizer and an empty buffer of `capacity`
        plans, but no MPC: for fitting plans collected elsewhere (the training benchmark)."""
        config.validate()
        learner = cls.__new__(cls)
        learner._start_fit(n, config, horizon, capacity)
        return learner

    def _start_fit(self, n: int, config: ValueConfig, horizon: int, capacity: int) -> None:
        """What the fit needs: V_hat, its frozen Polyak target, Adam, an empty buffer, the seeded RNG."""
        self.config, self.n, self.fit_steps = config, n, 0
        self.value = ValueNet(n, config)
        self.target = copy.deepcopy(self.value)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.value.parameters(), lr=config.lr)
        self.buffer = ReplayBuffer(capacity, horizon, n)
        self.rng = np.random.default_rng(config.seed)
        self._objective_adjoint = config.sobolev_target == "objective"

    def record(self, result, reference: np.ndarray) -> None:
        """Store one solve's plan, right after the solve (the model still holds its forward pass).
        Its Sobolev target: the plan's objective adjoint (solve(..., adjoint=True)), or the
        gradient of the stage costs plus the value term along the plan (cost-to-go)."""
        if result.fault:
            return
        costs = stage_costs(result.plan, reference, self.cost, self.config)
        if self.config.sobolev_target == "cost-to-go":
            n = self.n
            seed = np.zeros_like(result.plan)
            if self.config.cost == "dense":
                d = result.plan[:-1] - reference[:-1]
                seed[:-1, :n], seed[:-1, n:] = 2 * self.cost.q_weight * d[:, :n], 2 * self.cost.qd_weight * d[:, n:]
            seed += self.term(result.plan, reference)[1]
            self.mpc.model.backward(seed[None])
            adjoint = self.mpc.model.adj_x_view[0].copy()
        elif result.adjoint is None:
            return
        else:
            adjoint = result.adjoint
        self.buffer.add(result.plan, reference, costs, adjoint)

    def collect(self, starts: np.ndarray, references: np.ndarray) -> list[float]:
        """Plan from each start [S, 2n] along its stage reference [S, N+1, 2n]; returns the costs."""
        costs = []
        for x0, ref in zip(starts, references):
            self.mpc.reset(x0[: self.n])
            for k in range(self.warm_solves):
                result = self.mpc.solve(x0, ref, adjoint=k == self.warm_solves - 1 and self._objective_adjoint)
            self.record(result, ref)
            costs.append(result.cost)
        return costs

    def _targets(self, idx: np.ndarray, stage: np.ndarray) -> tuple[torch.Tensor, ...]:
        """(x_i, r_i, y_i, dJ/dx_i) of the sampled (plan, stage) pairs; y from the target network."""
        c, b = self.config, self.buffer
        N = b.costs.shape[1]
        end = np.minimum(stage + c.n_step, N)
        csum = np.concatenate([np.zeros((len(idx), 1)), np.cumsum(b.costs[idx], axis=1)], axis=1)
        rows = np.arange(len(idx))
        measured = csum[rows, end] - csum[rows, stage]
        with torch.no_grad():
            boot = self.target(torch.from_numpy(b.states[idx, end]), torch.from_numpy(b.reference[idx, end]))
        y = torch.from_numpy(measured) + boot
        return (torch.from_numpy(b.states[idx, stage]), torch.from_numpy(b.reference[idx, stage]), y,
                torch.from_numpy(b.adjoint[idx, stage]))

    def fit(self, steps: int) -> list[dict]:
        """Adam steps on relative errors, mean (V - y)^2 / mean y^2 + w_s mean ||dV/dx - dJ/dx||^2 /
        mean ||dJ/dx||^2 (dimensionless, so the weight means the same on every robot and cost);
        per step the losses, then a Polyak step of the target network."""
        c, b = self.config, self.buffer
        if b.size == 0:
            raise ConfigError("value: the replay buffer is empty: collect plans before fitting")
        if self.fit_steps == 0:
            self._set_scales()
        N, history = b.costs.shape[1], []
        # Gradients compared per typical state deviation (times error_scale): in rad and rad/s
        # alike, position adjoints are 100x the speed ones and would leave dV/dqd unfitted.
        sigma = self.value.error_scale
        lam_norm = max(float(((b.adjoint[: b.size, :-1] * sigma.numpy()) ** 2).sum(-1).mean()), 1e-30)
        for _ in range(steps):
            idx = self.rng.integers(0, b.size, c.batch_size)
            stage = self.rng.integers(0, N, c.batch_size)
            x, r, y, lam = self._targets(idx, stage)
            x.requires_grad_(True)
            v = self.value(x, r)
            (grad,) = torch.autograd.grad(v.sum(), x, create_graph=c.sobolev_weight > 0, retain_graph=True)
            value_loss = ((v - y) ** 2).mean() / (y**2).mean().clamp_min(1e-30)
            sobolev = (((grad - lam) * sigma) ** 2).sum(-1).mean() / lam_norm
            loss = value_loss + c.sobolev_weight * sobolev
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            with torch.no_grad():
                for pt, p in zip(self.target.parameters(), self.value.parameters()):
                    pt.mul_(1.0 - c.target_tau).add_(c.target_tau * p)
            self.fit_steps += 1
            history.append({"step": self.fit_steps, "loss": loss.item(), "value_loss": value_loss.item(),
                            "sobolev_loss": sobolev.item(), "mae": (v - y).abs().mean().item()})
        return history

    def _set_scales(self) -> None:
        """V_hat's units from the first plans: s so that V_hat starts at the mean horizon cost
        (costs span decades across robots and cost kinds), the quadratic form's error_scale the
        RMS tracking error per state component."""
        b, c = self.buffer, self.config
        horizon_cost = max(float(b.costs[: b.size].sum(1).mean()), 1e-9)
        rms = np.sqrt(((b.states[: b.size] - b.reference[: b.size]) ** 2).mean((0, 1)))
        error_scale = torch.from_numpy(np.maximum(rms, 1e-6))
        scale = c.value_scale or (horizon_cost if c.form == "mlp" else horizon_cost / (2 * self.n))
        for net in (self.value, self.target):
            net.scale.fill_(scale)
            net.error_scale.copy_(error_scale)

    def closed_loop(self, stages: np.ndarray, starts: np.ndarray, offsets: np.ndarray, replans: int,
                    record: bool = True, mpc=None) -> dict:
        """Online episodes on the nominal model: from x0 = starts[j] at stage index offsets[j] of the
        stage reference `stages` [T, 2n], replan `replans` times, holding each first control over
        dt_mpc at the model's own step. Every solve is stored (record) for the next fit. Returns
        the mean joint-position error over every stage and at the last (rad): one measure for
        every variant, dense or sparse.
        `mpc`: another planner to run instead (a baseline without V_hat), never recorded."""
        planner = self.mpc if mpc is None else mpc
        dyn = planner.dyn
        hold = int(round(planner.dt_mpc / dyn.robot.timestep))
        plant = dyn.rollout_problem(1, hold)
        N, n, tracking, final = planner.horizon, self.n, [], []
        for x0, k0 in zip(starts, offsets):
            planner.reset(x0[:n])
            x = x0.copy()
            for j in range(replans):
                ref = stages[np.minimum(np.arange(k0 + j, k0 + j + N + 1), len(stages) - 1)]
                result = planner.solve(x, ref, adjoint=record and mpc is None and self._objective_adjoint)
                if record and mpc is None:
                    self.record(result, ref)
                x = plant.forward(x[None], np.repeat(result.control[None, None], hold, axis=1))[0, -1]
                error = float(np.linalg.norm(x[:n] - stages[min(k0 + j + 1, len(stages) - 1), :n]))
                tracking.append(error)
            final.append(error)
        return {"mean_error_rad": float(np.mean(tracking)), "final_error_rad": float(np.mean(final))}

