"""`dmpc train` and `dmpc constants`: f_hat, the robustness constants and V_hat from a dataset."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from warp_dmpc.cli.app import PackagePath, app, console, handle_errors, quiet_warp
from warp_dmpc.core.errors import DmpcError


@app.command()
@handle_errors
def train(
    dataset: str = typer.Argument(..., help="A dataset (directory, .zarr.zip or URL)."),
    out: Path = typer.Option(Path("runs/train"), "--out", "-o", help="Folder for the checkpoint, metrics CSV and figures."),
    epochs: int = typer.Option(30, min=1, help="Epochs of the f_hat fit."),
    batch_size: int = typer.Option(256, min=1, help="Transitions per batch."),
    law: str = typer.Option("adam", help="Update law: adam, sign (the paper's) or gradient."),
    rate: float = typer.Option(None, help="Learning rate / sign step [default: 1e-3]."),
    seed: int = typer.Option(0, help="Seed of the batch order and the network's initial weights."),
    dt_mpc: float = typer.Option(0.01, help="The MPC's stage for the constants, s."),
    horizon: int = typer.Option(30, min=1, help="The MPC's stages N for the constants."),
    constants: bool = typer.Option(True, help="Estimate the robust MPC's constants with the trained f_hat."),
    tighten_torque: bool = typer.Option(False, help="Tighten the torque limits too (the inner loop's stiff feedback "
                                        "makes c_tau large; by default the actuators saturate instead)."),
    value_rounds: int = typer.Option(3, min=0, help="Algorithm 1 rounds for V_hat after f_hat (0: none)."),
    value_horizon: int = typer.Option(10, min=1, help="The MPC's stages N while V_hat learns."),
    resume: bool = typer.Option(False, help="Continue an interrupted run of the same config and dataset."),
    overwrite: bool = typer.Option(False, help="Start over, replacing the checkpoints in --out."),
    robot: str = typer.Option(None, help="The dataset's robot as a shipped name, MJCF or URDF path, for a model whose "
                                         "meshes or includes the dataset does not carry [default: the MJCF it carries]."),
    package_path: PackagePath = None,
) -> None:
    """f_hat offline on a dataset's transitions (Fig. 3 and 4), the MPC's constants with it, then V_hat (Algorithm 1)."""
    quiet_warp()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.core.config import ConfigError
    from warp_dmpc.datasets import open_dataset
    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.jobs.tube import dataset_tube, recorded
    from warp_dmpc.learn.train import FHatTrainConfig, ValueTrainConfig, train_fhat, train_value
    from warp_dmpc.planning.constants import TUBE_QUANTILE, constants_from_dataset, stored_tube
    from warp_dmpc.robots import dataset_robot

    if resume and overwrite:
        raise DmpcError("--resume and --overwrite exclude each other")
    cfg = FHatTrainConfig(epochs=epochs, batch_size=batch_size, law=law, seed=seed,
                          **({} if rate is None else {"rate": rate}))
    cfg.validate()
    with open_dataset(dataset) as ds:
        dyn = ArmDynamics(dataset_robot(ds, robot, package_path or ""))
        inner = DynamicInversionConfig()
        notes: list[str] = []

        def estimate(net):
            try:
                # the cascade's tube: the inner loop, from this f_hat, on the dataset's scenarios
                tube = dataset_tube(ds, dyn, dt_mpc, fhat=net, inner=DynamicInversionConfig(network=cfg.network))
                if tube.saturated:
                    why = tube.left_out()
                    notes.append("the tube leaves out " + "; ".join(f"{name} ({why[name]})" for name in tube.saturated))
                return recorded(constants_from_dataset(ds, dyn, inner.lam, inner.gamma, dt_mpc, horizon, net=net,
                                                       tighten_torque=tighten_torque, tube=tube.deviations,
                                                       quantile=TUBE_QUANTILE), tube)
            except ConfigError as exc:  # reported, not fatal: f_hat is trained and kept
                notes.append(f"constants not estimated: {exc}")
                return None

        columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
        with Progress(*columns, console=console) as progress, _report_interrupt(out):
            task = progress.add_task("f_hat epoch", total=epochs, info="")

            def on_progress(p) -> None:
                if p.val_mae is not None:
                    progress.update(task, completed=p.epoch, info=f"loss {p.loss:.3g}, val MAE {p.val_mae:.4g} rad/s^2")

            result = train_fhat(ds, dyn, cfg, out, resume=resume, overwrite=overwrite, on_progress=on_progress,
                                constants_fn=estimate if constants else None)
            value = None
            if value_rounds:
                vtask = progress.add_task("V_hat round", total=value_rounds, info="")
                vcfg = ValueTrainConfig(rounds=value_rounds, horizon=value_horizon, seed=seed)
                value = train_value(ds, dyn, vcfg, out_dir=out, resume=resume, overwrite=overwrite,
                                    tube=stored_tube(result.constants),  # (the tube the deep MPC will plan in)
                                    on_round=lambda r, m: progress.update(
                                        vtask, completed=r, info=f"loss {m['loss']:.3g}, held-out error {m['eval_error_rad']:.4g} rad"))
    best = result.best_epoch
    console.print(f"f_hat: validation MAE {result.val_mae[0]:.4g} -> {result.val_mae[-1]:.4g} rad/s^2 "
                  f"(the nominal model's: {result.zero_mae:.4g}), {result.transitions_per_s:,.0f} transitions/s; "
                  + (f"the checkpoint deploys epoch {best} ({result.val_mae[best]:.4g})" if best else
                     "no epoch beat the nominal model: the checkpoint deploys f_hat = 0"))
    c = result.constants
    if c is not None:
        console.print(f"constants: rho {c['rho']:.4f}, w_bar {c['w_bar']:.4g}, alpha {c['alpha']:.4g} (in the checkpoint)")
    for note in notes:
        console.print(note)
    console.print(f"checkpoint {result.checkpoint}; metrics {result.metrics_csv}; figures " +
                  ", ".join(str(f) for f in result.figures))
    if value is not None:
        e = value["eval_error_rad"]
        console.print(f"V_hat: held-out mean joint error {e[0]:.4g} rad without it, {e[-1]:.4g} rad after "
                      f"{value_rounds} rounds; checkpoint {value['checkpoint']}, figure {value['figure']}")


@contextlib.contextmanager
def _report_interrupt(out: Path):
    """Ctrl-C: say where the last checkpoint is and how to go on (each is saved whole), exit 130."""
    try:
        yield
    except KeyboardInterrupt:
        typer.echo(f"interrupted; the checkpoints in {out} are whole: rerun the same command with --resume",
                   err=True)
        raise typer.Exit(130) from None


@app.command()
@handle_errors
def constants(
    dataset: str = typer.Argument(..., help="A dataset (directory, .zarr.zip or URL) of the robot."),
    out: Path = typer.Option(Path("runs/constants.json"), "--out", "-o", help="JSON file to write."),
    robot: str = typer.Option(None, help="Shipped robot name, MJCF or URDF path [default: the MJCF the dataset carries]."),
    package_path: PackagePath = None,
    dt_mpc: float = typer.Option(0.01, help="The MPC's stage, s."),
    horizon: int = typer.Option(30, min=1, help="Stages N."),
    holdout: float = typer.Option(0.25, help="Share of the episodes held out for w_bar."),
    quantile: Optional[float] = typer.Option(None, help="w_bar is this quantile of the held-out one-stage errors "
                                                       "(default 1, the max), with --tube of each scenario's "
                                                       "deviations (default 0.99, as `dmpc train`)."),
    tighten_torque: bool = typer.Option(True, help="Tighten the torque limits too (else the actuators saturate)."),
    tube: bool = typer.Option(False, help="rho and w_bar of the cascade's tube (what `dmpc train` stores): the "
                                          "adaptive inner loop's deviation from its reference on the dataset's "
                                          "scenarios, not the nominal model's one-stage error."),
) -> None:
    """Estimate the robust MPC's rho, w_bar, c_j and alpha from a dataset (nominal model)."""
    quiet_warp()
    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.datasets import open_dataset
    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.jobs.tube import dataset_tube, recorded
    from warp_dmpc.planning.constants import TUBE_QUANTILE, constants_from_dataset
    from warp_dmpc.robots import dataset_robot

    if quantile is None:
        quantile = TUBE_QUANTILE if tube else 1.0
    with open_dataset(dataset) as ds:
        model = dataset_robot(ds, robot, package_path or "")
        dyn = ArmDynamics(model)
        inner = DynamicInversionConfig()
        measured = dataset_tube(ds, dyn, dt_mpc, inner=inner) if tube else None
        result = constants_from_dataset(ds, dyn, inner.lam, inner.gamma, dt_mpc, horizon, holdout=holdout,
                                        quantile=quantile, tighten_torque=tighten_torque,
                                        tube=None if measured is None else measured.deviations)
        if measured is not None:
            result = recorded(result, measured)
    path = result.save(out)
    table = Table(title=f"Robust MPC constants, {model.name}, dt_mpc = {dt_mpc} s, N = {horizon}")
    for h in ("constant", "value", "from"):
        table.add_column(h)
    proc = result.procedure
    table.add_row("rho", f"{result.rho:.4f}", proc["rho"]["source"] if tube else
                  f"worst contraction over {proc['rho']['samples']} perturbed states")
    table.add_row("w_bar", f"{result.w_bar:.4g}",
                  f"quantile {quantile} of the inner loop's deviation from its reference, the largest of "
                  f"{', '.join(proc['w_bar']['scenarios'])}'s ({proc['w_bar']['limiting']}'s), "
                  f"{proc['w_bar']['stages']} stages in all, / (1 + rho)" if tube else
                  f"quantile {quantile} of the model's one-stage error over {proc['stages_held_out']} held-out stages")
    table.add_row("alpha", f"{result.alpha:.4g}", proc["alpha"]["limiting"])
    table.add_row("c_q", ", ".join(f"{c:.3g}" for c in result.c_q), "position limits' Lipschitz constant in P")
    table.add_row("c_qd", ", ".join(f"{c:.3g}" for c in result.c_qd), "speed limits'")
    table.add_row("c_tau", ", ".join(f"{c:.3g}" for c in result.c_tau), "torque limits' under the inner loop")
    console.print(table)
    console.print(f"written to {path}")
