"""`dmpc train`, the offline fit of f_hat (METHOD section 3) to a dataset's transitions.

Target. A dataset's tau_mismatch is ID_nominal(q, qd, qdd) - tau, tau the *commanded* torque, so
the plant obeys M qdd + h = tau + tau_mismatch (M, h of the nominal model) and
    qdd = a_nominal(x, tau) + M(q)^-1 tau_mismatch.
A residual-mode network learns f = M^-1 tau_mismatch; a full-mode one the whole drift
M^-1 (tau_mismatch - h), as qdd = M^-1 u + f_hat. Relative to the commanded torque, not
tau_applied: the MPC and the controller know and plan with what they command, so the actuator's
gain error (and a clip at the plant, which the controllers' own saturation makes rare) is part of
what f_hat must learn.

Training: MSE on (x -> f) in minibatches, the weights moved by `adaptive.UpdateLaw` (Adam, the
paper's sign law or the plain gradient) with the online law's norm projection, so the weights the
controller starts from are inside the bound it keeps them in. Validation is on the last episodes
(the same split as `constants.constants_from_dataset`'s hold-out), as MAE in rad/s^2, next to the
MAE of the zero predictor, which is the nominal model's own error.

Resume. Epoch e's batch order is np.random.default_rng([seed, e]).permutation, a function of
(seed, e) alone, and the checkpoint written after every epoch holds the weights, the update law's
state and the metrics exactly (float64 tensors). A run interrupted anywhere and resumed therefore
ends with the same bits as an uninterrupted one (in one torch build and torch thread count,
which `train_fhat` fixes at 1 unless told otherwise).
"""

from __future__ import annotations

import copy
import csv
import io
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure  # figures without pyplot: no backend, no global state

from warp_dmpc.core.atomic import atomic_write_text, one_line
from warp_dmpc.core.config import ConfigError, check_positive, from_dict, to_dict
from warp_dmpc.datasets import check_dataset_robot, open_dataset
from warp_dmpc.datasets.splits import split_episodes
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.learn import checkpoint as ck
from warp_dmpc.learn.value import ValueLearner
from warp_dmpc.nets.fhat import NetworkConfig, UncertaintyNet
from warp_dmpc.nets.update_laws import LAWS, UpdateLaw, UpdateLawConfig
from warp_dmpc.nets.value import ValueConfig, ValueNet, ValueTerm
from warp_dmpc.planning.cost import cascade_cost
from warp_dmpc.planning.gradient import SolverConfig
from warp_dmpc.planning.ilqr import GaussNewtonConfig
from warp_dmpc.planning.registry import build_planner

FHAT_CHECKPOINT = "fhat.ckpt"
METRICS_CSV = "metrics_fhat.csv"
FIG3, FIG4 = "fig3_validation_mae.png", "fig4_training_loss.png"


@dataclass(frozen=True)
class FHatTrainConfig:
    epochs: int = 30
    batch_size: int = 256
    law: str = "adam"  # adam, sign (the paper's) or gradient (its ablation): adaptive.UpdateLaw
    rate: float = 1e-3  # Adam's step size, the sign step, or the gradient's factor
    bound: float = 20.0  # Frobenius bound of every parameter tensor (the online law's projection)
    validation_fraction: float = 0.25  # of the done episodes, the last ones
    stride: int = 1  # every stride-th transition (neighbours at the control rate nearly repeat)
    seed: int = 0  # network initialisation and batch order
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def validate(self, where: str = "fhat") -> None:
        for name in ("epochs", "batch_size", "stride", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "seed" else 1):
                raise ConfigError(f"{where}.{name}: expected an integer >= {0 if name == 'seed' else 1}, got {v!r}")
        if self.law not in LAWS:
            raise ConfigError(f"{where}.law: unknown {self.law!r}; expected one of {', '.join(LAWS)}")
        check_positive(where, rate=self.rate, bound=self.bound)
        if not 0.0 < self.validation_fraction < 1.0:
            raise ConfigError(f"{where}.validation_fraction: must be in (0, 1), got {self.validation_fraction}")
        self.network.validate(f"{where}.network")


@dataclass(frozen=True)
class TrainProgress:
    """One callback of a training run: after every batch, and at every epoch's end (val_mae set)."""

    stage: str  # "fhat"
    epoch: int  # the epoch running, from 1
    epochs: int
    batch: int  # batches done in this epoch
    batches: int
    loss: float  # this batch's, or at an epoch's end the epoch's mean
    val_mae: float | None = None


@dataclass
class FHatResult:
    net: UncertaintyNet  # the best epoch's network (`best_epoch`), the one the checkpoint deploys
    checkpoint: Path
    metrics_csv: Path
    figures: list[Path]
    batch_loss: list[float]  # every batch of every epoch
    val_mae: list[float]  # before training, then after each epoch (rad/s^2)
    zero_mae: float  # the zero predictor's (the nominal model's) validation MAE
    batches_per_epoch: int
    train_transitions: int
    epochs_run: int  # by this call (0 when the checkpoint was already complete)
    train_seconds: float  # in batches only
    transitions_per_s: float
    constants: dict | None
    best_epoch: int = 0  # the epoch of the lowest validation MAE (0: before training, f_hat = 0)


# ---- data ---------------------------------------------------------------------------------------


def fhat_targets(dyn: ArmDynamics, x, tau_mismatch, mode: str = "residual") -> np.ndarray:
    """The acceleration f_hat must learn, float64 [N, n]: M(q)^-1 tau_mismatch (residual), or
    M(q)^-1 (tau_mismatch - h(q, qd)) (full), M and h from the nominal model."""
    n = dyn.n
    x = np.asarray(x, dtype=np.float64)
    rhs = np.asarray(tau_mismatch, dtype=np.float64)
    if mode == "full":
        rhs = rhs - dyn.bias_forces(x[:, :n], x[:, n:])
    if len(x) == 0:
        return np.zeros((0, n))
    return np.linalg.solve(dyn.mass_matrix(x[:, :n]), rhs[..., None])[..., 0]


def _xy(dataset, dyn, episodes, config: FHatTrainConfig) -> tuple[np.ndarray, np.ndarray]:
    t = dataset.transitions(episodes)
    x = t.x.numpy().astype(np.float64)[:: config.stride]
    return x, fhat_targets(dyn, x, t.disturbance.numpy()[:: config.stride], config.network.mode)


# ---- the training loop --------------------------------------------------------------------------


class FHatTrainer:
    """A network, its update law and the data; one epoch at a time, state to and from tensors."""

    def __init__(self, n: int, config: FHatTrainConfig, x, f, x_val=None, f_val=None):
        self.config = config
        self.net = UncertaintyNet(n, config.network, config.seed)
        named = list(self.net.named_parameters())
        self.names = [k for k, _ in named]
        self.params = [p for _, p in named]
        law = UpdateLawConfig(law=config.law, rate=config.rate, bound=config.bound, bound_mode="projection",
                              dead_zone=0.0)
        self.law = UpdateLaw([p.detach().numpy() for p in self.params], law)  # views: updates are the net's
        self.x, self.f = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(f))
        self.x_val = None if x_val is None else torch.from_numpy(np.ascontiguousarray(x_val))
        self.f_val = None if f_val is None else torch.from_numpy(np.ascontiguousarray(f_val))
        self.batches = max(1, math.ceil(len(self.x) / config.batch_size))
        self.seconds = 0.0

    def epoch(self, e: int, on_batch: Callable[[int, float], None] | None = None) -> list[float]:
        """Train epoch e (from 0) in the batch order fixed by (seed, e); the batch losses."""
        bs = self.config.batch_size
        order = torch.from_numpy(np.random.default_rng([self.config.seed, e]).permutation(len(self.x)))
        losses = []
        for b in range(self.batches):
            start = time.perf_counter()
            idx = order[b * bs:(b + 1) * bs]
            for p in self.params:
                p.grad = None
            loss = torch.mean((self.net(self.x[idx]) - self.f[idx]) ** 2)
            loss.backward()
            self.law.step([p.grad.numpy() for p in self.params])
            value = loss.detach().item()
            self.seconds += time.perf_counter() - start
            losses.append(value)
            if on_batch:
                on_batch(b + 1, value)
        return losses

    def val_mae(self) -> float:
        with torch.no_grad():
            return float(torch.mean(torch.abs(self.net(self.x_val) - self.f_val)))

    def state(self) -> dict[str, torch.Tensor]:
        out = {f"param/{k}": p.detach() for k, p in zip(self.names, self.params)}
        law = self.law
        for i, (m, v) in enumerate(zip(law.first_moments, law.second_moments)):  # Adam's moments (empty for the other laws)
            out[f"optim/m/{i}"], out[f"optim/v/{i}"] = torch.from_numpy(m), torch.from_numpy(v)
        out["optim/t"] = torch.tensor(law.steps, dtype=torch.int64)
        return out

    def parameters_copy(self) -> dict[str, torch.Tensor]:
        return {k: p.detach().clone() for k, p in zip(self.names, self.params)}

    def network_with(self, parameters: dict[str, torch.Tensor]) -> UncertaintyNet:
        """A copy of the network holding `parameters` (the training's own stays as it is)."""
        net = copy.deepcopy(self.net)
        with torch.no_grad():
            for k, p in net.named_parameters():
                p.copy_(parameters[k])
        return net

    def restore(self, tensors: dict[str, torch.Tensor], where: str) -> None:
        for k, p in zip(self.names, self.params):
            t = tensors.get(f"param/{k}")
            if t is None or t.shape != p.shape or t.dtype != p.dtype:
                raise ck.CheckpointError(f"{where}: parameter {k} is missing or of another shape or type")
            with torch.no_grad():
                p.copy_(t)
        law = self.law
        for i in range(len(law.first_moments)):
            for moments, name in ((law.first_moments, "m"), (law.second_moments, "v")):
                t = tensors.get(f"optim/{name}/{i}")
                if t is None or tuple(t.shape) != moments[i].shape:
                    raise ck.CheckpointError(f"{where}: optimizer state optim/{name}/{i} is missing or of another shape")
                moments[i] = t.numpy().astype(np.float64, copy=True)
        law.steps = int(tensors["optim/t"]) if "optim/t" in tensors else 0


def _diff(a, b, prefix: str = "") -> str | None:
    """The dotted path of the first difference between two plain-data configs."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _diff(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else prefix.rstrip(".")


def _get(d, dotted: str):
    for k in dotted.split("."):
        d = d.get(k) if isinstance(d, dict) else None
    return d


def write_metrics_csv(path: Path, batch_loss: list[float], val_mae: list[float], zero_mae: float,
                      batches: int) -> Path:
    """Rows epoch,batch,train_loss,val_mae,val_mae_zero: epoch 0 (before training), then per epoch
    one row per batch and a summary row (empty batch, the epoch's mean loss, its val MAE)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["epoch", "batch", "train_loss", "val_mae", "val_mae_zero"])
    w.writerow([0, "", "", repr(val_mae[0]), repr(zero_mae)])
    for e in range(1, len(val_mae)):
        losses = batch_loss[(e - 1) * batches:e * batches]
        w.writerows([e, b + 1, repr(v), "", ""] for b, v in enumerate(losses))
        w.writerow([e, "", repr(float(np.mean(losses))), repr(val_mae[e]), repr(zero_mae)])
    atomic_write_text(path, buf.getvalue())
    return path


def plot_fhat_figures(out_dir: Path, batch_loss: list[float], val_mae: list[float], zero_mae: float,
                      batches: int, title: str = "") -> list[Path]:
    """The paper's Fig. 3 (validation MAE per epoch) and Fig. 4 (training loss per batch, coloured
    by epoch, log scale). Without pyplot: no global backend state."""

    paths = []
    fig = Figure(figsize=(6, 4), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(range(len(val_mae)), val_mae, "o-", ms=3, label="f_hat")
    ax.axhline(zero_mae, color="gray", ls="--", label="nominal model (f_hat = 0)")
    ax.set(xlabel="epoch", ylabel="validation MAE (rad/s$^2$)", title=f"Fig. 3: validation MAE {title}".strip())
    ax.set_ylim(bottom=0)
    ax.legend()
    paths.append(out_dir / FIG3)
    fig.savefig(paths[-1], dpi=120)

    fig = Figure(figsize=(6, 4), layout="constrained")
    ax = fig.add_subplot()
    epochs = max(1, len(val_mae) - 1)
    cmap, norm = colormaps["viridis"], Normalize(1, max(2, epochs))
    for e in range(epochs):
        seg = batch_loss[e * batches:(e + 1) * batches]
        ax.plot(e + (np.arange(len(seg)) + 1) / batches, seg, color=cmap(norm(e + 1)), lw=1)
    ax.set_yscale("log")
    ax.set(xlabel="epoch (batches within it)", ylabel="training loss (MSE, (rad/s$^2$)$^2$)",
           title=f"Fig. 4: training loss per batch {title}".strip())
    fig.colorbar(ScalarMappable(norm, cmap), ax=ax, label="epoch")
    paths.append(out_dir / FIG4)
    fig.savefig(paths[-1], dpi=120)
    return paths


def _plain_constants(c) -> dict | None:
    if c is None:
        return None
    return c.to_dict() if hasattr(c, "to_dict") else dict(c)


def train_fhat(dataset, dyn: ArmDynamics, config: FHatTrainConfig = FHatTrainConfig(), out_dir: str | os.PathLike = ".",
               *, resume: bool = False, overwrite: bool = False,
               on_progress: Callable[[TrainProgress], None] | None = None,
               constants_fn: Callable[[UncertaintyNet], object] | None = None,
               threads: int | None = 1) -> FHatResult:
    """Fit f_hat to the dataset's transitions; writes out_dir/fhat.ckpt after every epoch
    (atomically), out_dir/metrics_fhat.csv, and the figures at the end. The checkpoint deploys the
    epoch of the lowest validation MAE (early stopping's choice; epoch 0, the untrained f_hat = 0,
    when no epoch beats the nominal model), beside the last epoch's state that a resume continues.

    dataset: a TrajectoryDataset or anything `open_dataset` takes. resume: continue the checkpoint
    in out_dir (same config but for `epochs`, same dataset), or start when there is none; without
    resume (or overwrite) an existing checkpoint is refused. constants_fn(net): called once the
    last epoch is done (e.g. constants.constants_from_dataset with net=net); its RobustConstants
    (or dict) goes into the final checkpoint. threads: torch's intra-op threads while training
    (restored after). 1 by default: the result's bits depend on the thread count (a resume matches
    only at the same count), and on a 2-core machine with the other core busy a second thread made
    these small batches 20-100x slower (measured: about 1e5 to 3e5 transitions/s at one thread)."""

    config.validate()
    opened = not hasattr(dataset, "transitions")
    ds = open_dataset(dataset) if opened else dataset
    before = torch.get_num_threads()
    try:
        if threads:
            torch.set_num_threads(threads)
        return _train_fhat(ds, dyn, config, Path(out_dir), resume, overwrite, on_progress, constants_fn)
    finally:
        torch.set_num_threads(before)
        if opened:
            ds.close()


def _train_fhat(ds, dyn, config, out_dir, resume, overwrite, on_progress, constants_fn) -> FHatResult:
    check_dataset_robot(ds, dyn.robot)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot create {out_dir}: {e.strerror or e}") from None
    path = out_dir / FHAT_CHECKPOINT
    where = str(path)
    ck.recover(path)
    if path.exists() and not resume and not overwrite:
        raise ck.CheckpointError(f"{where} already exists: resume it or overwrite it")
    train_eps, val_eps = split_episodes(ds, config.validation_fraction)
    trainer = FHatTrainer(dyn.n, config, *_xy(ds, dyn, train_eps, config), *_xy(ds, dyn, val_eps, config))
    zero_mae = float(torch.mean(torch.abs(trainer.f_val)))
    batch_loss, val_mae, constants, start = [], [trainer.val_mae()], None, 0
    best = (0, trainer.parameters_copy())  # (epoch, parameters) of the lowest validation MAE so far
    data_sha = ck.dataset_sha256(ds)
    if resume and path.exists():
        c = ck.load_checkpoint(path, expect_robot=dyn.robot.name, expect_kind="fhat")
        ck.check_dataset(c.meta, ds, where)
        stored, mine = (c.meta.get("config") or {}).get("fhat"), to_dict(config)
        d = _diff({k: v for k, v in (stored or {}).items() if k != "epochs"},
                  {k: v for k, v in mine.items() if k != "epochs"})
        if stored is None or d:
            raise ConfigError(f"cannot resume {where}: it was trained with {d} = {_get(stored, d)!r}, this config "
                              f"has {_get(mine, d)!r}" if stored else f"cannot resume {where}: it holds no f_hat config")
        start = int(c.meta["progress"]["epoch"])
        if start > config.epochs:
            raise ConfigError(f"cannot resume {where}: it has {start} epochs done, the config asks for {config.epochs}")
        trainer.restore(c.tensors, where)
        batch_loss = c.tensors["metrics/batch_loss"].tolist()
        val_mae = c.tensors["metrics/val_mae"].tolist()
        if len(val_mae) != start + 1 or len(batch_loss) != start * trainer.batches:
            raise ck.CheckpointError(f"{where}: its metrics do not cover its {start} epochs")
        constants = c.meta.get("constants") if start == config.epochs else None
        best = (int(c.meta["progress"].get("best_epoch", start)),
                {k: c.tensors.get(f"best/{k}", c.tensors[f"param/{k}"]).clone() for k in trainer.names})

    def save(epoch: int) -> None:
        tensors = trainer.state()
        tensors.update({f"best/{k}": t for k, t in best[1].items()})
        tensors["metrics/batch_loss"] = torch.tensor(batch_loss, dtype=torch.float64)
        tensors["metrics/val_mae"] = torch.tensor(val_mae, dtype=torch.float64)
        meta = {
            "kind": "fhat", "robot": dyn.robot.name, "n": dyn.n, "mjcf_sha256": dyn.robot.mjcf_sha256,
            "flange": dyn.robot.flange_frame,
            "dataset": {"url": str(ds.url), "sha256": data_sha, "train_episodes": train_eps, "val_episodes": val_eps},
            "config": {"fhat": to_dict(config)},
            "target": f"M(q)^-1 {'tau_mismatch' if config.network.mode == 'residual' else '(tau_mismatch - h)'}"
                      ", tau_mismatch relative to the commanded torque",
            "param_order": trainer.names,
            "constants": constants,
            "progress": {"epoch": epoch, "epochs": config.epochs, "batch": 0, "batches_per_epoch": trainer.batches,
                         "complete": epoch == config.epochs, "torch_threads": torch.get_num_threads(),
                         "best_epoch": best[0],
                         "batch_order": "np.random.default_rng([seed, epoch]).permutation (no RNG state to keep)"},
            "metrics": {"val_mae": val_mae[-1], "best_val_mae": val_mae[best[0]], "zero_mae": zero_mae,
                        "train_transitions": len(trainer.x)},
        }
        ck.save_checkpoint(path, tensors, meta)

    csv_path = out_dir / METRICS_CSV
    if start == 0:
        save(0)
        write_metrics_csv(csv_path, batch_loss, val_mae, zero_mae, trainer.batches)
    for e in range(start, config.epochs):
        cb = None
        if on_progress:
            def cb(b, loss, e=e):
                on_progress(TrainProgress("fhat", e + 1, config.epochs, b, trainer.batches, loss))
        losses = trainer.epoch(e, cb)
        batch_loss += losses
        val_mae.append(trainer.val_mae())
        if val_mae[-1] < val_mae[best[0]]:
            best = (e + 1, trainer.parameters_copy())
        save(e + 1)
        write_metrics_csv(csv_path, batch_loss, val_mae, zero_mae, trainer.batches)
        if on_progress:
            on_progress(TrainProgress("fhat", e + 1, config.epochs, trainer.batches, trainer.batches,
                                      float(np.mean(losses)), val_mae[-1]))
    deployed = trainer.network_with(best[1])
    if constants_fn is not None and constants is None:
        constants = _plain_constants(constants_fn(deployed))
        save(config.epochs)
    write_metrics_csv(csv_path, batch_loss, val_mae, zero_mae, trainer.batches)
    figures = plot_fhat_figures(out_dir, batch_loss, val_mae, zero_mae, trainer.batches, f"({dyn.robot.name})")
    epochs_run = config.epochs - start
    seen = epochs_run * len(trainer.x)
    return FHatResult(deployed, path, csv_path, figures, batch_loss, val_mae, zero_mae, trainer.batches,
                      len(trainer.x), epochs_run, trainer.seconds,
                      seen / trainer.seconds if trainer.seconds > 0 else float("nan"), constants, best[0])


def load_fhat(path: str | os.PathLike, expect_robot: str | None = None,
              expect_flange: str | None = None) -> tuple[UncertaintyNet, ck.Checkpoint]:
    """The trained network of an f_hat checkpoint, its best validation epoch's parameters (a checkpoint
    written before they were kept: its last epoch's), and the checkpoint, checked as `load_checkpoint`."""
    c = ck.load_checkpoint(path, expect_robot=expect_robot, expect_kind="fhat", expect_flange=expect_flange)
    try:
        config = from_dict(FHatTrainConfig, (c.meta.get("config") or {}).get("fhat"), "fhat")
        net = UncertaintyNet(int(c.meta["n"]), config.network, config.seed)
    except (ConfigError, KeyError, TypeError, ValueError) as e:
        raise ck.CheckpointError(f"{path}: its f_hat config is unusable: {one_line(e)}") from None
    trainer = FHatTrainer.__new__(FHatTrainer)  # only the parameter plumbing
    trainer.names = [k for k, _ in net.named_parameters()]
    trainer.params = list(net.parameters())
    if c.meta.get("param_order") != trainer.names:
        raise ck.CheckpointError(f"{path}: its parameters {c.meta.get('param_order')} are not this network's")
    for k, p in zip(trainer.names, trainer.params):
        t = c.tensors.get(f"best/{k}", c.tensors.get(f"param/{k}"))
        if t is None or t.shape != p.shape or t.dtype != p.dtype:
            raise ck.CheckpointError(f"{path}: parameter {k} is missing or of another shape or type")
        with torch.no_grad():
            p.copy_(t)
    return net, c


# ---- benchmark ----------------------------------------------------------------------------------


VALUE_CHECKPOINT = "vhat.ckpt"


@dataclass(frozen=True)
class ValueTrainConfig:
    """Algorithm 1 in `dmpc train`: `rounds` of (fit, evaluate on held-out episodes, online
    episodes), after a first collection from the dataset's own states. V_hat learns the cost-to-go
    of the planner it will serve, with the deep MPC's cost (planning.cost.cascade_cost) and the tube f_hat's
    checkpoint stored (train_value's `tube`): `planner`
    "sqp" (the deep MPC's, which takes V_hat's quadratic form exactly) or "gradient"."""

    rounds: int = 3
    fit_steps: int = 200
    starts: int = 16  # dataset states to plan from (training episodes), and online episodes per round
    eval_starts: int = 6  # from the held-out episodes
    replans: int = 40  # per online or evaluation episode
    horizon: int = 10
    seed: int = 0
    planner: str = "sqp"

    def validate(self, where: str = "vhat") -> None:
        for name in ("rounds", "fit_steps", "starts", "eval_starts", "replans", "horizon"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{where}.{name}: must be >= 1, got {getattr(self, name)}")
        if self.planner not in VALUE_PLANNERS:
            raise ConfigError(f"{where}.planner: V_hat serves {' or '.join(VALUE_PLANNERS)}, got {self.planner!r}")

    def planner_settings(self):
        """The planner's settings at V_hat's horizon (a GaussNewtonConfig or a SolverConfig)."""
        return GaussNewtonConfig(horizon=self.horizon) if self.planner == "sqp" else SolverConfig(horizon=self.horizon)


VALUE_PLANNERS = ("sqp", "gradient")


def _admissible(planner, x: np.ndarray) -> bool:
    """Whether the planner can start from x (a state past a constraint has no feasible plan; the
    gradient planner keeps its constraints as penalties and starts anywhere)."""
    if not hasattr(planner, "constraints"):
        return True
    try:
        planner.constraints.check_start(x)
    except ConfigError:
        return False
    return True


def _stage_starts(ds, episodes: list[int], hold: int, count: int, need: int, rng, planner) -> tuple[list, np.ndarray, np.ndarray]:
    """(stage references per start [T, 2n], start states [S, 2n], offsets [S]) drawn from the
    episodes' own states (q, qd) at stage times, their reference q_ref, qd_ref every `hold` steps;
    a state the planner cannot start from (past a limit: the datasets' controllers keep none) is
    drawn again, at most 20 times per start."""
    refs, states, offsets, read = [], [], [], {}

    def stage_states(i: int) -> tuple[np.ndarray, np.ndarray]:  # (reference, states) at the stages, read once
        if i not in read:
            e = ds.episode(i, ["q", "qd", "q_ref", "qd_ref"])
            read[i] = (np.concatenate([e["q_ref"][::hold], e["qd_ref"][::hold]], axis=1).astype(np.float64),
                       np.concatenate([e["q"][::hold], e["qd"][::hold]], axis=1).astype(np.float64))
        return read[i]

    for _ in range(count):
        for _ in range(20):
            stages, x = stage_states(int(rng.choice(episodes)))
            k = int(rng.integers(0, max(1, len(stages) - need)))
            if _admissible(planner, x[k]):
                break
        else:
            raise ConfigError(f"vhat: 20 draws from the dataset's episodes {episodes} found no state within the limits")
        refs.append(stages)
        states.append(x[k])
        offsets.append(k)
    return refs, np.array(states), np.array(offsets)


def train_value(dataset, dyn: ArmDynamics, config: ValueTrainConfig = ValueTrainConfig(), value=None,
                out_dir: str | os.PathLike = ".", *, resume: bool = False, overwrite: bool = False,
                on_round: Callable[[int, dict], None] | None = None, tube: tuple[float, float] | None = None) -> dict:
    """V_hat by Algorithm 1 (learn.value.ValueLearner) from the dataset's states, then online episodes
    on the nominal model; `out_dir/vhat.ckpt` after every round (atomic: the value and target
    networks, Adam's state, the replay buffer, the fit's RNG), `metrics_vhat.csv` and
    `fig_value.png`. Resumed, a run ends with the same bits as an uninterrupted one: every random
    choice is a function of the seed and the round, or lives in the checkpoint. tube: (rho, w_bar)
    of the tube the deep MPC will plan in (the one `dmpc train` stored with f_hat, which `dmpc evaluate
    --checkpoint` plans in): V_hat learns the cost-to-go of that planner, tightened as it will be
    (None: the deep MPC's default tube, planning.cost.cascade_cost)."""

    config.validate()
    value = ValueConfig(seed=config.seed) if value is None else value
    value.validate()
    opened = not hasattr(dataset, "transitions")
    ds = open_dataset(dataset) if opened else dataset
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        check_dataset_robot(ds, dyn.robot)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        path, where = out_dir / VALUE_CHECKPOINT, str(out_dir / VALUE_CHECKPOINT)
        ck.recover(path)
        if path.exists() and not resume and not overwrite:
            raise ck.CheckpointError(f"{where} already exists: resume it or overwrite it")
        solver = config.planner_settings()
        hold = int(round(solver.dt_mpc / float(ds.attrs["dt_ctrl"])))
        cost = cascade_cost()  # the deep MPC's cost and tube
        if tube is not None:
            cost = replace(cost, rho=float(tube[0]), w_bar=float(tube[1]))
        learner = ValueLearner(dyn, value, cost, solver, planner=config.planner)
        train_eps, val_eps = split_episodes(ds, 0.25)
        need = config.horizon + config.replans + 2
        tr_refs, tr_x, tr_k = _stage_starts(ds, train_eps, hold, config.starts, need,
                                            np.random.default_rng([config.seed, 0]), learner.mpc)
        ev_refs, ev_x, ev_k = _stage_starts(ds, val_eps, hold, config.eval_starts, need,
                                            np.random.default_rng([config.seed, 1]), learner.mpc)
        losses, errors, start, restored = [], [], 0, False
        data_sha = ck.dataset_sha256(ds)
        configs = {"vhat": to_dict(config), "value": to_dict(value),
                   "tube": {"rho": cost.rho, "w_bar": cost.w_bar}}
        if resume and path.exists():
            c = ck.load_checkpoint(path, expect_robot=dyn.robot.name, expect_kind="vhat")
            ck.check_dataset(c.meta, ds, where)
            if {k: v for k, v in c.meta["config"]["vhat"].items() if k != "rounds"} != \
                    {k: v for k, v in configs["vhat"].items() if k != "rounds"} or c.meta["config"]["value"] != configs["value"]:
                raise ConfigError(f"cannot resume {where}: it was trained with another value config")
            if c.meta["config"].get("tube", configs["tube"]) != configs["tube"]:
                raise ConfigError(f"cannot resume {where}: it was trained in another tube "
                                  f"({c.meta['config']['tube']}, now {configs['tube']})")
            start, restored = int(c.meta["progress"]["round"]), True
            _restore_learner(learner, c, where)
            losses, errors = c.tensors["metrics/loss"].tolist(), c.tensors["metrics/eval_error"].tolist()

        def episodes(refs, xs, ks, record, mpc=None):
            """Mean joint error of one closed-loop episode per start (its own stage reference)."""
            results = [learner.closed_loop(r, x[None], np.array([k]), config.replans, record=record, mpc=mpc)
                       for r, x, k in zip(refs, xs, ks)]
            return float(np.mean([r["mean_error_rad"] for r in results]))

        def save(done: int) -> None:
            tensors = _learner_tensors(learner)
            tensors["metrics/loss"] = torch.tensor(losses, dtype=torch.float64)
            tensors["metrics/eval_error"] = torch.tensor(errors, dtype=torch.float64)
            ck.save_checkpoint(path, tensors, {
                "kind": "vhat", "robot": dyn.robot.name, "n": dyn.n, "mjcf_sha256": dyn.robot.mjcf_sha256,
                "flange": dyn.robot.flange_frame,
                "dataset": {"url": str(ds.url), "sha256": data_sha, "train_episodes": train_eps, "val_episodes": val_eps},
                "config": configs, "constants": None,
                "progress": {"round": done, "rounds": config.rounds, "complete": done == config.rounds,
                             "fit_steps": learner.fit_steps, "buffer_size": learner.buffer.size,
                             "buffer_next": learner.buffer.next, "rng": ck.numpy_rng_state(learner.rng)},
                "metrics": {"eval_error_rad": errors[-1] if errors else None},
            })

        if not restored:  # round 0: the dataset's plans and the baseline without V_hat (in the checkpoint once saved)
            for r, x, k in zip(tr_refs, tr_x, tr_k):
                learner.collect(x[None], r[np.minimum(np.arange(k, k + config.horizon + 1), len(r) - 1)][None])
            errors.append(episodes(ev_refs, ev_x, ev_k, False, build_planner(config.planner, dyn, learner.cost, solver)))  # no V_hat
            save(0)
        for rnd in range(start, config.rounds):
            losses += [h["loss"] for h in learner.fit(config.fit_steps)]
            errors.append(episodes(ev_refs, ev_x, ev_k, False))
            episodes(tr_refs, tr_x, tr_k, True)  # online episodes: the next round's data
            save(rnd + 1)
            if on_round:
                on_round(rnd + 1, {"loss": float(np.mean(losses[-20:])), "eval_error_rad": errors[-1]})
        atomic_write_text(out_dir / "metrics_vhat.csv", "round,eval_error_rad\n" +
                    "".join(f"{i},{e!r}\n" for i, e in enumerate(errors)))
        figure = _plot_value(out_dir, losses, errors, config.fit_steps, dyn.robot.name)
        return {"checkpoint": path, "losses": losses, "eval_error_rad": errors, "figure": figure, "learner": learner}
    finally:
        torch.set_num_threads(threads)
        if opened:
            ds.close()


def _learner_tensors(learner) -> dict[str, torch.Tensor]:
    t = {f"value/{k}": v for k, v in learner.value.state_dict().items()}
    t.update({f"target/{k}": v for k, v in learner.target.state_dict().items()})
    for i, st in learner.optimizer.state_dict()["state"].items():
        t.update({f"optim/{i}/{k}": torch.as_tensor(v) for k, v in st.items()})
    b, size = learner.buffer, learner.buffer.size
    for name in ("states", "reference", "costs", "adjoint"):
        t[f"buffer/{name}"] = torch.from_numpy(getattr(b, name)[:size].copy())
    return t


def _prefixed(tensors: dict, prefix: str) -> dict:
    """The tensors saved under `prefix` (as `_learner_tensors` writes them), the prefix taken off."""
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def _restore_learner(learner, c, where: str) -> None:
    try:
        learner.value.load_state_dict(_prefixed(c.tensors, "value/"))
        learner.target.load_state_dict(_prefixed(c.tensors, "target/"))
        state = learner.optimizer.state_dict()
        groups: dict[int, dict] = {}
        for k, v in c.tensors.items():
            if k.startswith("optim/"):
                _, i, name = k.split("/")
                groups.setdefault(int(i), {})[name] = v
        state["state"] = groups
        learner.optimizer.load_state_dict(state)
        p, b = c.meta["progress"], learner.buffer
        size = int(p["buffer_size"])
        for name in ("states", "reference", "costs", "adjoint"):
            getattr(b, name)[:size] = c.tensors[f"buffer/{name}"].numpy()
        b.size, b.next = size, int(p["buffer_next"])
        learner.fit_steps = int(p["fit_steps"])
        learner.rng = ck.numpy_rng(p["rng"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise ck.CheckpointError(f"{where}: not a V_hat checkpoint of this shape ({one_line(exc)})") from None


def load_vhat(path: str | os.PathLike, expect_robot: str | None = None, expect_flange: str | None = None):
    """(the trained V_hat as the MPC's value term, the ValueTrainConfig it was trained with: its
    planner and horizon, the checkpoint) of a vhat checkpoint, checked as `load_checkpoint`."""

    c = ck.load_checkpoint(path, expect_robot=expect_robot, expect_kind="vhat", expect_flange=expect_flange)
    try:
        configs = c.meta.get("config") or {}
        value = from_dict(ValueConfig, configs.get("value"), "value")
        trained = from_dict(ValueTrainConfig, configs.get("vhat"), "vhat")
        if "planner" not in configs["vhat"]:  # written before V_hat served the sqp planner
            trained = replace(trained, planner="gradient")
        net = ValueNet(int(c.meta["n"]), value)
        net.load_state_dict(_prefixed(c.tensors, "value/"))
    except (ConfigError, KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ck.CheckpointError(f"{path}: its V_hat is unusable: {one_line(e)}") from None
    return ValueTerm(net, value), trained, c


def _plot_value(out_dir: Path, losses: list[float], errors: list[float], fit_steps: int, robot: str) -> Path:
    fig = Figure(figsize=(10, 3.8))
    a1, a2 = fig.subplots(1, 2)
    a1.plot(range(len(errors)), errors, "o-")
    a1.set_xlabel("Algorithm 1 round (0: the MPC without V_hat)")
    a1.set_ylabel("held-out mean joint error [rad]")
    a2.semilogy(losses, lw=0.7)
    for r in range(1, len(errors)):
        a2.axvline(r * fit_steps, color="k", lw=0.4, alpha=0.4)
    a2.set_xlabel("fit step")
    a2.set_ylabel("relative value + Sobolev loss")
    fig.suptitle(f"V_hat training ({robot})", fontsize=10)
    fig.tight_layout()
    path = out_dir / "fig_value.png"
    fig.savefig(path, dpi=110)
    return path


__all__ = ["FHatResult", "ValueTrainConfig", "train_value", "FHatTrainConfig", "TrainProgress", "fhat_targets", "load_fhat",
           "plot_fhat_figures", "train_fhat", "write_metrics_csv"]
