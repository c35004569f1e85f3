"""`dmpc bench ...`: each benchmark prints a table and writes the same figures to --json."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from rich.table import Table

from warp_dmpc.cli.app import Flange, PackagePath, bench_app, console, handle_errors, load_robot, quiet_warp, write_json


@bench_app.command("dynamics")
@handle_errors
def bench_dynamics_cmd(
    robot: str = typer.Option("ur5e", help="Robot to benchmark: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    horizon: int = typer.Option(30, min=1, help="Steps per rollout."),
    repeats: int = typer.Option(20, min=1, help="Timed repetitions (the median is reported)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Warp rollout forward and forward+backward vs mujoco.rollout, K in {1, 16, 256}."""
    quiet_warp()
    from warp_dmpc.jobs.bench import bench_dynamics

    rows = bench_dynamics(load_robot(robot, flange, package_path), horizon=horizon, repeats=repeats)
    cores = os.cpu_count() or 1
    table = Table(title=f"Rollout of {horizon} steps, {robot}: sample-steps per second (median of {repeats})")
    headers = ["K", "Warp fwd", "Warp fwd+bwd", "fwd+bwd ms", "MuJoCo 1 thread", f"MuJoCo {cores} threads",
               "Warp fwd / MuJoCo 1 thr", "bwd cost / fwd"]
    for h in headers:
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(
            str(r["K"]),
            f"{r['warp_forward_steps_per_s']:,.0f}",
            f"{r['warp_forward_backward_steps_per_s']:,.0f}",
            f"{r['warp_forward_backward_ms']:.3f}",
            f"{r['mujoco_1_thread_steps_per_s']:,.0f}",
            f"{r[f'mujoco_{cores}_threads_steps_per_s']:,.0f}",
            f"{r['warp_forward_vs_mujoco_1_thread']:.2f}x",
            f"{r['backward_cost_vs_forward']:.2f}x",
        )
    console.print(table)
    if json_path is not None:
        write_json(json_path, {"benchmark": "dynamics", "robot": robot, "cpu_count": cores, "rows": rows})


@bench_app.command("generate")
@handle_errors
def bench_generate_cmd(
    robot: str = typer.Option("ur5e", help="Robot to simulate: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    episodes: int = typer.Option(16, min=4, help="Episodes per run (scenario a, cut to --max-duration)."),
    max_duration: float = typer.Option(4.0, help="Seconds per episode."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Episodes and steps per second with 1 and 2 workers; the plant's step against a bare mj_step."""
    quiet_warp()
    from warp_dmpc.jobs.bench import bench_generate, bench_plant_step

    step = bench_plant_step(load_robot(robot, flange, package_path))
    rows = bench_generate(robot, episodes=episodes, max_duration=max_duration, flange=flange or "",
                          package_path=package_path or "")
    table = Table(title=f"dmpc generate, {robot}, scenario a, {episodes} episodes of {max_duration} s")
    for h in ("workers", "wall s", "start-up s", "steady episodes/s", "steady steps/s", "speed-up"):
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(str(r["workers"]), f"{r['wall_seconds']:.2f}", f"{r['startup_seconds']:.2f}",
                      f"{r['steady_episodes_per_s']:.2f}", f"{r['steady_steps_per_s']:,.0f}",
                      f"{r['speedup_vs_1_worker']:.2f}x")
    console.print(table)
    console.print(f"plant step {step['plant_step_us']:.2f} us vs bare mj_step loop {step['bare_mj_step_us']:.2f} us: "
                  f"{step['plant_overhead']:.2f}x")
    if json_path is not None:
        write_json(json_path, {"benchmark": "generate", "robot": robot, "cpu_count": os.cpu_count(),
                               "rows": rows, "plant_step": step})


@bench_app.command("control")
@handle_errors
def bench_control_cmd(
    robot: str = typer.Option("ur5e", help="Robot to control: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    steps: int = typer.Option(6000, min=100, help="Control steps of scenario a to time (its force starts at 2 s)."),
    concurrent: bool = typer.Option(True, help="Also the step at a 1 ms period beside a replanning planner "
                                    "(in a thread; the real-time runtime's, in a process)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """p50 and p99 latency of the adaptive control step on one core, vs the same step in plain torch."""
    quiet_warp()
    from warp_dmpc.jobs.bench import bench_control, bench_control_concurrent

    model = load_robot(robot, flange, package_path)
    rows = bench_control(model, steps)
    table = Table(title=f"Adaptive dynamic inversion step, {robot}, scenario a, one core")
    for h in ("network pass", "steps", "p50 us", "p99 us", "max us", "p99 / torch", "update steps",
              "p50 us (updates)", "p99 us (updates)"):
        table.add_column(h, justify="right")
    for r in rows:
        label = "numpy on torch's weights" if r["learning"] == "numpy" else "torch autograd (baseline)"
        table.add_row(label, str(r["steps"]), f"{r['p50_us']:.0f}", f"{r['p99_us']:.0f}", f"{r['max_us']:.0f}",
                      f"{r['p99_vs_torch']:.2f}x", f"{r['update_fraction']:.0%}", f"{r['update_p50_us']:.0f}",
                      f"{r['update_p99_us']:.0f}")
    console.print(table)
    concurrent = bench_control_concurrent(model, min(steps, 6000)) if concurrent else []
    if concurrent:
        table = Table(title=f"The inner step at a 1 ms period while the planner replans every 10 ms, {robot}")
        for h in ("planner", "p50 us", "p99 us", "max us", "p99 / alone", "after-step p99 us", "overran 1 ms",
                  "replans", "late replans"):
            table.add_column(h, justify="right")
        for r in concurrent:
            table.add_row(r["mode"], f"{r['p50_us']:.0f}", f"{r['p99_us']:.0f}", f"{r['max_us']:.0f}",
                          f"{r['p99_vs_alone']:.2f}x", f"{r['after_step_p99_us']:.0f}", str(r["overruns"]),
                          str(r["replans"]), str(r["late_replans"]))
        console.print(table)
    if json_path is not None:
        write_json(json_path, {"benchmark": "control", "robot": robot, "rows": rows, "concurrent": concurrent})


@bench_app.command("train")
@handle_errors
def bench_train_cmd(
    n: int = typer.Option(6, min=1, help="Joints of the synthetic arm."),
    batch_size: int = typer.Option(256, min=1, help="Samples per batch."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Training throughput on this machine: f_hat (Adam, sign law) and V_hat (with and without the Sobolev term)."""
    from warp_dmpc.jobs.bench import bench_train, bench_value_fit

    rows = [bench_train(n=n, batch_size=batch_size, law=law, threads=1) for law in ("adam", "sign")]
    rows += [bench_value_fit(n=n, batch_size=batch_size, sobolev_weight=w) for w in (1.0, 0.0)]
    table = Table(title=f"Training throughput, {n} joints, batch {batch_size}, one torch thread")
    for h in ("network", "update", "samples / s"):
        table.add_column(h, justify="right")
    for r in rows:
        if r["stage"] == "fhat":
            table.add_row("f_hat (4 x 64)", r["law"], f"{r['transitions_per_s']:,.0f}")
        else:
            table.add_row("V_hat (3 x 64)", "Adam + Sobolev" if r["sobolev_weight"] else "Adam, values only",
                          f"{r['samples_per_s']:,.0f}")
    console.print(table)
    if json_path is not None:
        write_json(json_path, {"benchmark": "train", "rows": rows})


@bench_app.command("mpc")
@handle_errors
def bench_mpc_cmd(
    robot: str = typer.Option("ur5e", help="Robot to plan for: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    horizon: int = typer.Option(30, min=1, help="Stages N."),
    iterations: int = typer.Option(10, min=1, help="Gradient steps per replan."),
    replans: int = typer.Option(1000, min=10, help="Replans to time (p99 needs many: the machine adds outliers)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Replan latency and precision of the Gauss-Newton planners (sqp, ilqr: one warm-started iteration
    and converged) and the gradient MPC, by phase, next to MPPI at the gradient MPC's budget."""
    quiet_warp()
    from warp_dmpc.jobs.bench import bench_mpc

    result = bench_mpc(load_robot(robot, flange, package_path), horizon, iterations, replans)
    table = Table(title=f"MPC replan along scenario a, {robot}, N = {horizon}, dt_mpc = {result['dt_mpc']} s, one core")
    phases = ("rollout", "linearise", "qp", "backward", "forward", "update", "expand", "cost", "adjoint")
    shown = [p for p in phases if any(p in r["phases_ms"] for r in result["rows"])]
    quality = (("iterations_mean", "iters", ".2f"), ("stationarity_max", "KKT max", ".1e"),
               ("violation_max", "violation max", ".1e"), ("max_rad_from_reference", "rad from ref", ".1e"),
               ("max_rad_from_converged", "rad from converged", ".1e"))
    for h in ("planner", "p50 ms", "p99 ms", *[f"{p} ms" for p in shown], *[q[1] for q in quality]):
        table.add_column(h, justify="right")
    for r in result["rows"]:
        ph = r["phases_ms"]
        table.add_row(r["planner"], f"{r['p50_ms']:.2f}", f"{r['p99_ms']:.2f}",
                      *[f"{ph[p]:.2f}" if p in ph else "" for p in shown],
                      *[format(r[key], fmt) if key in r else "" for key, _, fmt in quality])
    console.print(table)
    passes = Table(title=f"Rollout forward + backward, N = {horizon}, one sample")
    for h in ("implementation", "us", "vs torch bridge"):
        passes.add_column(h, justify="right")
    for p in result["rollout_passes"]:
        passes.add_row(p["rollout"], f"{p['forward_backward_us']:.0f}", f"{p['speedup_vs_torch_bridge']:.1f}x")
    console.print(passes)
    jac = Table(title=f"Stage Jacobians A_i, B_i of all {horizon} stages (for Gauss-Newton solvers), one core")
    for h in ("method", "p50 ms", "p99 ms", "speed-up vs differences"):
        jac.add_column(h, justify="right" if h != "method" else "left")
    for r in result["stage_jacobians"]:
        jac.add_row(r["method"], f"{r['p50_ms']:.3f}", f"{r['p99_ms']:.3f}", f"{r['speedup_vs_differences']:.1f}x")
    console.print(jac)
    if json_path is not None:
        write_json(json_path, {"benchmark": "mpc", **result})
