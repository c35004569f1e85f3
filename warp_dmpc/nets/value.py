"""V_hat(x, r): the learned cost-to-go beyond the MPC's horizon (METHOD section 7), defined once
(`ValueNet`, torch) with the evaluator the gradient MPC calls every iteration beside it
(`ValueTerm`: the quadratic form's metric once per reference, then numpy; tested against autograd
in tests/learn/test_value.py). Algorithm 1, which trains it, is learn/value.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.nets.fhat import ACTIVATIONS, joint_features, seeded_linear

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

    def terminal_metric(self, reference_end: np.ndarray) -> np.ndarray:
        """M(r_N) [2n, 2n] of the terminal value V_hat(x_N) = (x_N - r_N)' M (x_N - r_N): its
        gradient 2 M e and Hessian 2 M are exact, so a Gauss-Newton planner takes the quadratic
        form as a terminal cost with no approximation (`check_gauss_newton` first)."""
        return self._metrics(np.asarray(reference_end, dtype=np.float64)[None])[0]

    def check_gauss_newton(self, planner: str) -> None:
        """The sqp and ilqr planners take the quadratic form at stage N only (ConfigError otherwise)."""
        if self.net.form != "quadratic" or self.config.mode != "terminal":
            raise ConfigError(f"the {planner} planner takes V_hat as a terminal quadratic form only (value.form = "
                              f"'quadratic', value.mode = 'terminal'), got form {self.net.form!r}, mode {self.config.mode!r}")

    def _metrics(self, reference_rows: np.ndarray) -> np.ndarray:
        # Parameter versions count in-place updates (Adam steps, load_state_dict): new weights, new M.
        key = (reference_rows.tobytes(), *(t._version for t in self._tensors))
        if key != self._key:
            with torch.no_grad():
                self._metric = self.net.metric(torch.as_tensor(reference_rows, dtype=torch.float64)).numpy()
            self._key = key
        return self._metric

    def _quadratic(self, states, reference, w, rows) -> tuple[float, np.ndarray]:
        metric = self._metrics(reference[rows])
        e = states[rows] - reference[rows]
        Me = np.einsum("rij,rj->ri", metric, e)
        out = np.zeros_like(states)
        out[rows] = 2.0 * w[rows, None] * Me
        return float((w[rows] * (e * Me).sum(-1)).sum()), out
