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
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from warp_dmpc.nets.fhat import ACTIVATIONS, joint_features, seeded_linear
from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.planning.cost import CostConfig
from warp_dmpc.planning.gradient import GradientMPC, SolverConfig

MODES = ("terminal", "running")
COSTS = ("dense", "sparse")
FORMS = ("quadratic", "mlp")


@dataclass(frozen=True)
class ValueConfig:
    hidden_layers: int = 3
    width: int = 64
    activation: str = "tanh"
    form: str = "quadratic"  # quadratic: V = s ||L(r)^T e||^2 in the tracking error e, zero with a
    # zero gradient on the reference; mlp: V = s softplus(MLP), whose gradient on the reference is
    # whatever the fit left there, a bias that pulls every plan off the reference
    mode: str = "terminal"  # terminal: V_hat at stage N; running: at every stage too
    running_weight: float = 0.1  # running mode: V_hat's weight at stages 1 .. N-1
    cost: str = "dense"  # dense: the MPC's tracking cost; sparse: 1 outside the epsilon-ball
    epsilon: float = 0.01  # rad: the sparse cost's ball, on the joint-position error's norm
    n_step: int = 10  # stages of measured cost before the target network's bootstrap
    sobolev_target: str = "objective"  # objective: the plan's adjoint of the MPC's whole objective
    # (its setpoint and terminal-set terms too); cost-to-go: the gradient of the same sum of stage
    # costs plus V_hat(x_N) that the value targets add up (one more adjoint pass). Neither made
    # V_hat help yet in exploratory runs on planar2
    sobolev_weight: float = 1.0  # of the gradient term; both terms are relative errors (below).
    # The MPC uses only dV_hat/dx: fitted to values alone, the gradient is unconstrained (see the
    # "no Sobolev term" row of docs/results/value)
    value_scale: float = 0.0  # V_hat = value_scale * softplus(network); 0: set at the first fit
    # to the mean horizon cost of the plans collected so far (costs span decades across robots)
    lr: float = 1e-3
    batch_size: int = 256
    target_tau: float = 0.05  # Polyak step of the target network per fit step
    buffer_size: int = 20000  # plans kept
    seed: int = 0

    def validate(self, where: str = "value") -> None:
        if self.hidden_layers < 1 or self.width < 1 or self.n_step < 1 or self.batch_size < 1 or self.buffer_size < 1:
            raise ConfigError(f"{where}: hidden_layers, width, n_step, batch_size and buffer_size must be >= 1")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"{where}.activation: unknown {self.activation!r}; expected one of {', '.join(ACTIVATIONS)}")
        if self.form not in FORMS:
            raise ConfigError(f"{where}.form: unknown {self.form!r}; expected one of {', '.join(FORMS)}")
        if self.mode not in MODES:
            raise ConfigError(f"{where}.mode: unknown {self.mode!r}; expected one of {', '.join(MODES)}")
        if self.sobolev_target not in ("cost-to-go", "objective"):
            raise ConfigError(f"{where}.sobolev_target: expected 'cost-to-go' or 'objective', got {self.sobolev_target!r}")
        if self.cost not in COSTS:
            raise ConfigError(f"{where}.cost: unknown {self.cost!r}; expected one of {', '.join(COSTS)}")
        check_positive(where, epsilon=self.epsilon, lr=self.lr)
        check_non_negative(where, running_weight=self.running_weight, sobolev_weight=self.sobolev_weight,
                           value_scale=self.value_scale)
        if not 0.0 < self.target_tau <= 1.0:
            raise ConfigError(f"{where}.target_tau: must be in (0, 1], got {self.target_tau}")


class ValueNet(nn.Module):
    """V_hat(x, r) >= 0, float64, in one of two forms.

    quadratic: V = s (||L(r)^T z||^2 + EPS ||z||^2), z = (x - r) / error_scale: a quadratic in
    the tracking error whose metric L L^T the MLP gives from the reference state
    (sin q_r, cos q_r, qd_r). L is lower triangular with a softplus diagonal, so V is zero only
    on the reference and convex in x for the MPC's solver; the MLP starts at L = I.
    mlp: V = s softplus(MLP(sin q, cos q, qd, q - q_r, qd - qd_r)).
    s (`scale`) and `error_scale` are set from the first plans collected (`ValueLearner.fit`)."""

    EPS = 1e-3  # a floor under the metric's eigenvalues

    def __init__(self, n: int, config: ValueConfig = ValueConfig()):
        super().__init__()
        config.validate()
        generator = torch.Generator().manual_seed(config.seed)
        m = 2 * n
        quadratic = config.form == "quadratic"
        sizes = [3 * n if quadratic else 5 * n] + [config.width] * config.hidden_layers
        sizes.append(m * (m + 1) // 2 if quadratic else 1)
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(seeded_linear(a, b, generator))
            if i < len(sizes) - 2:
                layers.append(ACTIVATIONS[config.activation]())
        rows, cols = torch.tril_indices(m, m)
        self._rows, self._cols, self._diagonal = rows, cols, rows == cols
        if quadratic:
            with torch.no_grad():  # start at L = I (softplus(log(e - 1)) = 1): the fit bends a quadratic
                layers[-1].weight.mul_(0.1)
                layers[-1].bias.copy_(torch.where(self._diagonal, float(np.log(np.e - 1.0)), 0.0))
        self.mlp = nn.Sequential(*layers)
        self.n, self.form = n, config.form
        self.register_buffer("scale", torch.tensor(config.value_scale or 1.0, dtype=torch.float64))
        self.register_buffer("error_scale", torch.ones(m, dtype=torch.float64))

    def forward(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """x, r [..., 2n] -> V_hat [...]."""
        n, e = self.n, x - r
        if self.form == "mlp":
            out = self.mlp(torch.cat([joint_features(x[..., :n], x[..., n:]), e], dim=-1))
            return self.scale * nn.functional.softplus(out).squeeze(-1)
        return torch.einsum("...i,...ij,...j->...", e, self.metric(r), e)

    def metric(self, r: torch.Tensor) -> torch.Tensor:
        """The quadratic form's M(r) [..., 2n, 2n]: V_hat(x, r) = (x - r)^T M(r) (x - r), with
        M = s D^-1 (L L^T + EPS I) D^-1 and D = diag(error_scale)."""
        n = self.n
        out = self.mlp(joint_features(r[..., :n], r[..., n:]))
        out = torch.where(self._diagonal, nn.functional.softplus(out), out)
        L = out.new_zeros(*out.shape[:-1], 2 * n, 2 * n)
        L[..., self._rows, self._cols] = out
        inv = 1.0 / self.error_scale
        gram = L @ L.transpose(-1, -2) + self.EPS * torch.eye(2 * n, dtype=out.dtype)
        return self.scale * inv[:, None] * gram * inv[None, :]


class ValueTerm:
    """The MPC's value term: (states [N+1, 2n], reference [N+1, 2n]) -> (V, dV/dstates).

    terminal: V_hat(x_N, r_N); running: that plus running_weight * V_hat(x_i, r_i), i = 1 .. N-1
    (stage 0 is the fixed start). The quadratic form's metric depends on the reference only, so it
    is one torch pass per new reference (or new weights) and each solver iteration's V and
    gradient are numpy products; the mlp form is a batched torch pass with autograd per call."""

    def __init__(self, net: ValueNet, config: ValueConfig):
        self.net, self.config = net, config
        self._key, self._metric = None, None
        self._tensors = [*net.parameters(), *net.buffers()]  # load_state_dict copies into these

    def weights(self, stages: int) -> np.ndarray:
        w = np.zeros(stages)
        if self.config.mode == "running":
            w[1:-1] = self.config.running_weight
        w[-1] = 1.0
        return w

    def __call__(self, states: np.ndarray, reference: np.ndarray) -> tuple[float, np.ndarray]:
        w = self.weights(len(states))
        rows = np.flatnonzero(w)
        if self.net.form == "quadratic":
            return self._quadratic(states, reference, w, rows)
        x = torch.tensor(states[rows], dtype=torch.float64, requires_grad=True)
        v = self.net(x, torch.as_tensor(reference[rows], dtype=torch.float64))
        total = (v * torch.as_tensor(w[rows])).sum()
        (grad,) = torch.autograd.grad(total, x)
        out = np.zeros_like(states)
        out[rows] = grad.numpy()
        return float(total.detach()), out

    def _quadratic(self, states, reference, w, rows) -> tuple[float, np.ndarray]:
        # Parameter versions count in-place updates (Adam steps, load_state_dict): new weights, new M.
        key = (reference[rows].tobytes(), *(t._version for t in self._tensors))
        if key != self._key:
            with torch.no_grad():
                self._metric = self.net.metric(torch.as_tensor(reference[rows], dtype=torch.float64)).numpy()
            self._key = key
        e = states[rows] - reference[rows]
        Me = np.einsum("rij,rj->ri", self._metric, e)
        out = np.zeros_like(states)
        out[rows] = 2.0 * w[rows, None] * Me
        return float((w[rows] * (e * Me).sum(-1)).sum()), out


def stage_costs(plan: np.ndarray, reference: np.ndarray, cost: CostConfig, config: ValueConfig) -> np.ndarray:
    """[N] the cost c_i of stages 0 .. N-1 of a plan [N+1, 2n] that V_hat's targets sum.

    dense: the MPC's tracking term ||x_i - r_i||_Q^2 (its R term, weight 1e-4, and the
    constraint terms, zero inside the limits, are left out); sparse: 1 outside the epsilon-ball."""
    n = plan.shape[1] // 2
    d = plan[:-1] - reference[:-1]
    if config.cost == "sparse":
        return (np.linalg.norm(d[:, :n], axis=1) > config.epsilon).astype(np.float64)
    return cost.q_weight * (d[:, :n] ** 2).sum(1) + cost.qd_weight * (d[:, n:] ** 2).sum(1)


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
    deploy, e.g. as the cascade's planner."""

    def __init__(self, dyn, config: ValueConfig = ValueConfig(), cost: CostConfig = CostConfig(),
                 solver: SolverConfig = SolverConfig(), net=None, warm_solves: int = 3):
        config.validate()
        if config.cost == "sparse":  # no dense tracking: the value alone steers towards the reference
            cost = replace(cost, q_weight=0.0, qd_weight=0.0)
        self.config, self.cost, self.solver, self.n = config, cost, solver, dyn.n
        self.value = ValueNet(dyn.n, config)
        self.target = copy.deepcopy(self.value)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.value.parameters(), lr=config.lr)
        self.term = ValueTerm(self.value, config)
        self.mpc = GradientMPC(dyn, cost, solver, net=net, value_term=self.term)
        self.buffer = ReplayBuffer(config.buffer_size, solver.horizon, dyn.n)
        self.rng = np.random.default_rng(config.seed)
        self.warm_solves = warm_solves  # solves per start (warm-started) before its plan is stored
        self.fit_steps = 0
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
                    record: bool = True, mpc: GradientMPC | None = None) -> dict:
        """Online episodes on the nominal model: from x0 = starts[j] at stage index offsets[j] of the
        stage reference `stages` [T, 2n], replan `replans` times, holding each first control over
        dt_mpc at the model's own step. Every solve is stored (record) for the next fit. Returns
        the mean joint-position error over every stage and at the last (rad): one measure for
        every variant, dense or sparse.
        `mpc`: another planner to run instead (a baseline without V_hat), never recorded."""
        planner = self.mpc if mpc is None else mpc
        dyn = planner.dyn
        hold = int(round(self.solver.dt_mpc / dyn.robot.timestep))
        plant = dyn.rollout_problem(1, hold)
        N, n, tracking, final = self.solver.horizon, self.n, [], []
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


def bench_value_fit(n: int = 6, horizon: int = 30, plans: int = 512, steps: int = 50, batch_size: int = 256,
                    sobolev_weight: float = 1.0, seed: int = 0) -> dict:
    """V_hat's fit throughput on this machine: (state, target) samples per second through
    Algorithm 1's fit step (targets from the target network, value and Sobolev loss, Adam, Polyak
    step) on a synthetic buffer of an n-joint arm; one torch thread, the first 5 steps untimed."""
    import time

    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = ValueConfig(batch_size=batch_size, sobolev_weight=sobolev_weight, value_scale=10.0, seed=seed)
        learner = ValueLearner.__new__(ValueLearner)  # the fit alone: no MPC needed
        learner.config, learner.n, learner.fit_steps = config, n, 0
        learner.value = ValueNet(n, config)
        learner.target = copy.deepcopy(learner.value)
        learner.optimizer = torch.optim.Adam(learner.value.parameters(), lr=config.lr)
        learner.rng = np.random.default_rng(seed)
        learner.buffer = ReplayBuffer(plans, horizon, n)
        rng = np.random.default_rng(seed)
        for _ in range(plans):
            states = rng.normal(size=(horizon + 1, 2 * n))
            learner.buffer.add(states, states + 0.01, rng.uniform(0, 1, horizon), rng.normal(size=states.shape))
        learner.fit(5)
        start = time.perf_counter()
        learner.fit(steps)
        seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(torch_threads)
    return {"stage": "vhat", "n": n, "batch_size": batch_size, "sobolev_weight": sobolev_weight,
            "samples": steps * batch_size, "seconds": seconds, "samples_per_s": steps * batch_size / seconds}
