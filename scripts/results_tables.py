"""Print the README's result tables from the committed result files, so the README follows a rerun:

    python scripts/results_tables.py mpc                 # docs/results/mpc/mpc.json (dmpc experiment mpc)
    python scripts/results_tables.py bench               # docs/results/mpc/bench_mpc.json (dmpc bench mpc --json)
    python scripts/results_tables.py evaluate [NAME]     # docs/results/NAME/metrics.json (dmpc evaluate), default
                                                         # "evaluate": final-window RMS of the nominal episodes
    python scripts/results_tables.py sweep               # docs/results/sweep/sweep.json (dmpc evaluate --sweep)
    python scripts/results_tables.py constraints ROBOT   # docs/results/constraints/ROBOT/metrics.json (g, h, i)
    python scripts/results_tables.py tune NAME           # docs/results/tune/NAME/tune.json (dmpc tune): before/after
    python scripts/results_tables.py check NAME          # docs/results/NAME/check.json (dmpc check --json)
    python scripts/results_tables.py control [concurrent [NAME]]  # docs/results/NAME (dmpc bench control --json),
                                                         # default bench_control.json
    python scripts/results_tables.py realtime            # docs/results/realtime/*/metrics.json (dmpc evaluate
                                                         # --realtime): deadlines and tracking vs simulated time
    python scripts/results_tables.py realtime_constraints  # docs/results/realtime/realtime_ghi (g, h, i at 1 ms
                                                         # on the wall clock) against sim_ghi

The README's tables between `<!-- results: WHICH ARGS -->` and `<!-- end results -->` are checked
against this script's output by tests/test_readme.py; `--write` rewrites them in README.md.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs" / "results"
RESULTS = DOCS / "mpc"


def fmt(v: float) -> str:
    return f"{v:.3g}"


def mpc_table(path: Path = RESULTS / "mpc.json") -> str:
    rows = json.loads(path.read_text())["rows"]
    labels = list(dict.fromkeys(r["controller"] for r in rows))
    alone = {r["scenario"]: r for r in rows if r["controller"] == "adaptive inversion alone"}
    lines = ["| scenario | " + " | ".join(labels) + " | cascade / alone, final |", "|" + " --- |" * (len(labels) + 2)]
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        by = {r["controller"]: r for r in rows if r["scenario"] == scenario}
        cells = [f"{fmt(by[c]['rms_mm'])} / {fmt(by[c]['final_rms_mm'])}" for c in labels]
        ratio = by["cascade"]["final_rms_mm"] / alone[scenario]["final_rms_mm"]
        lines.append(f"| {scenario} | " + " | ".join(cells) + f" | {ratio:.2f}x |")
    return "\n".join(lines)


def bench_table(path: Path = RESULTS / "bench_mpc.json") -> str:
    rows = json.loads(path.read_text())["rows"]
    phases = [p for p in ("rollout", "linearise", "qp", "backward", "forward", "update", "expand", "cost", "adjoint")
              if any(p in r["phases_ms"] for r in rows)]
    quality = (("iterations_mean", "iterations", ".2f"), ("stationarity_max", "KKT max", ".1e"),
               ("violation_max", "violation max", ".1e"), ("max_rad_from_reference", "rad from reference", ".1e"),
               ("max_rad_from_converged", "rad from converged", ".1e"))
    head = ["planner", "p50 ms", "p99 ms", *[f"{p} ms" for p in phases], *[q[1] for q in quality]]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        cells = [r["planner"], f"{r['p50_ms']:.2f}", f"{r['p99_ms']:.2f}",
                 *[f"{r['phases_ms'][p]:.2f}" if p in r["phases_ms"] else "" for p in phases],
                 *[format(r[k], f) if k in r else "" for k, _, f in quality]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate_table(name: str = "evaluate") -> str:
    data = json.loads((DOCS / name / "metrics.json").read_text())
    rows = data["rows"]
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    lines = ["| scenario | " + " | ".join(controllers) + " |", "|" + " --- |" * (len(controllers) + 1)]
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        by = {r["controller"]: r for r in rows if r["scenario"] == scenario and r["trial"] == 0}
        lines.append(f"| {scenario} | " + " | ".join(fmt(by[c]["final_rms_mm"]) for c in controllers) + " |")
    wins = {c: sum(bool(r["success"]) for r in rows if r["controller"] == c) for c in controllers}
    episodes = sum(1 for r in rows if r["controller"] == controllers[0])
    slowest = min(r["real_time_factor"] for r in rows if r["controller"] == controllers[-1])
    lines.append("")
    lines.append(f"success over {episodes} episodes: " + ", ".join(f"{c} {wins[c]}" for c in controllers)
                 + f"; slowest {controllers[-1]} episode at {slowest:.2f}x real time")
    return "\n".join(lines)


def sweep_table(path: Path = DOCS / "sweep" / "sweep.json") -> str:
    rows = json.loads(path.read_text())["rows"]
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    lines = ["| scenario | " + " | ".join(controllers) + " |", "|" + " --- |" * (len(controllers) + 1)]
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        by = {r["controller"]: r for r in rows if r["scenario"] == scenario}
        lines.append(f"| {scenario} | " + " | ".join(f"{by[c]['largest_factor_survived']:g}x" for c in controllers) + " |")
    return "\n".join(lines)


LIMIT_STEPS = ("position_violation_steps", "speed_violation_steps", "task_violation_steps")


def constraints_table(robot: str = "ur5e") -> str:
    """The constraint scenarios' nominal episodes: steps past a limit and the worst excess, the
    tracking where no limit binds, saturation and success; and over every episode (the nominal one
    and the randomised trials), how many kept every limit and how many succeeded."""
    rows = json.loads((DOCS / "constraints" / robot / "metrics.json").read_text())["rows"]
    lines = ["| scenario | controller | steps past a limit (range / speed / task) | worst excess (rad / rad/s / mm) "
             "| RMS where no limit binds, mm | saturation | success | episodes within every limit | episodes succeeded |",
             "|" + " --- |" * 9]
    for r in (r for r in rows if r["trial"] == 0):
        task = "task_violation_steps" in r
        steps = [r["position_violation_steps"], r["speed_violation_steps"]] + ([r["task_violation_steps"]] if task else [])
        excess = [fmt(r["worst_position_excess_rad"]), fmt(r["worst_speed_excess_rad_s"])] + (
            [fmt(1e3 * r["worst_task_excess_m"])] if task else [])
        every = [e for e in rows if e["scenario"] == r["scenario"] and e["controller"] == r["controller"]]
        within = sum(sum(e.get(k, 0) for k in LIMIT_STEPS) == 0 for e in every)
        lines.append(f"| {r['scenario']} | {r['controller']} | {' / '.join(map(str, steps))} | {' / '.join(excess)} | "
                     f"{fmt(r['free_rms_mm'])} | {fmt(r['saturation'])} | {'yes' if r['success'] else 'no'} | "
                     f"{within} / {len(every)} | {sum(bool(e['success']) for e in every)} / {len(every)} |")
    return "\n".join(lines)


def deep_value_table(robot: str = "ur5e") -> str:
    """The deep value MPC through the pipeline (scripts/deep_value_runs.sh): on g-i with the
    checkpoint's f_hat, tube and V_hat, each ablation row, and the deep MPC without V_hat (its default
    30-stage plan); over the nominal episode and the randomised trials, how many kept every limit."""
    base = DOCS / "deep_value" / robot
    runs = [json.loads((base / name / "metrics.json").read_text()) for name in ("limits", "limits_no_value")]
    lines = ["| scenario | controller | planner | episodes within every limit | steps past a limit, nominal "
             "(range / speed / task) | saturation | RMS where no limit binds, mm | RMS from the path, mm | final RMS mm, median "
             "| solve p50 / p99 ms |",
             "|" + " --- |" * 10]
    for scenario in dict.fromkeys(r["scenario"] for r in runs[0]["rows"]):
        for k, data in enumerate(runs):
            for name in dict.fromkeys(r["controller"] for r in data["rows"]):
                if k and name != "deep-mpc":
                    continue  # the run without V_hat: its deep MPC only (the ablations are the first run's)
                every = [r for r in data["rows"] if r["scenario"] == scenario and r["controller"] == name]
                r = next(e for e in every if e["trial"] == 0)
                cfg = data["controllers"][name]
                planner = (f"N = {cfg['gauss_newton']['horizon']}" + (", V_hat" if data["value_horizon"] and name in
                           ("deep-mpc", "deep-mpc, w_bar 0", "deep-mpc, no f_hat prior", "deep-mpc, nominal budget",
                            "deep-mpc, learned budget", "deep-mpc, no payload reserve") else "")) if "gauss_newton" in cfg else ""
                steps = [r.get(k, 0) for k in ("position_violation_steps", "speed_violation_steps")]
                steps += [r["task_violation_steps"]] if "task_violation_steps" in r else []
                within = sum(sum(e.get(k, 0) for k in LIMIT_STEPS) == 0 for e in every)
                v = sorted(e["final_rms_mm"] for e in every)
                median = 0.5 * (v[(len(v) - 1) // 2] + v[len(v) // 2])
                solve = f"{fmt(r['solve_p50_ms'])} / {fmt(r['solve_p99_ms'])}" if r.get("solve_p50_ms") else ""
                lines.append(f"| {scenario} | {name} | {planner} | {within} / {len(every)} | {' / '.join(map(str, steps))} | "
                             f"{fmt(r['saturation'])} | {fmt(r['free_rms_mm'])} | "
                             f"{fmt(r['path_rms_mm']) if 'path_rms_mm' in r else ''} | {fmt(median)} | {solve} |")
    return "\n".join(lines)


def gradients_table(path: Path = DOCS / "gradients" / "gradients.json") -> str:
    """`dmpc experiment gradients`: per-layer median gradient norms, the largest, and the tracking."""
    rows = json.loads(path.read_text())["rows"]

    def g(v: float) -> str:
        return "0" if v == 0 else f"{v:.1e}"

    lines = ["| law | median gradient norm, layer 1 ... output | largest gradient norm | final-window RMS mm | max mm |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['law']} | {' '.join(g(v) for v in r['median_grad_norm_per_layer'])} | {g(r['max_grad_norm'])} "
                     f"| {r['final_rms_mm']:.3f} | {r['max_mm']:.2f} |")
    return "\n".join(lines)


def montecarlo_table(name: str = "montecarlo") -> str:
    """Per controller over every episode of a run (nominal and randomised): successes, Wilson's 95 %
    interval of the success rate, and the final-window RMS's median, 99th percentile and maximum."""
    import numpy as np

    from warp_dmpc.jobs.evaluate import success_interval

    data = json.loads((DOCS / name / "metrics.json").read_text())
    rows = data["rows"]
    lines = ["| controller | episodes succeeded | 95 % interval | final RMS under 1 mm | 95 % interval "
             "| final RMS mm, median | p99 | max |", "|" + " --- |" * 8]
    for controller in dict.fromkeys(r["controller"] for r in rows):
        rs = [r for r in rows if r["controller"] == controller]
        f = np.array([r["final_rms_mm"] for r in rs])
        cells = []
        for k in (sum(bool(r["success"]) for r in rs), int(np.sum(f < 1.0))):
            lo, hi = success_interval(k, len(rs))
            cells += [f"{k} / {len(rs)}", f"{100 * lo:.1f}-{100 * hi:.1f} %"]
        lines.append(f"| {controller} | {' | '.join(cells)} | {fmt(float(np.median(f)))} | "
                     f"{fmt(float(np.percentile(f, 99)))} | {fmt(float(f.max()))} |")
    return "\n".join(lines)


def tune_table(name: str = "panda") -> str:
    """The before/after table of `dmpc tune` (jobs.tune.report) from its committed tune.json."""
    from warp_dmpc.jobs.tune import report

    data = json.loads((DOCS / "tune" / name / "tune.json").read_text())
    return report(data, data["controller"], f"{data['controller']}-tuned")


def check_table(name: str) -> str:
    """`dmpc check`'s largest errors against MuJoCo and their tolerances."""
    data = json.loads((DOCS / name / "check.json").read_text())
    lines = ["| quantity | max error | tolerance |", "| --- | --- | --- |"]
    for key, value in data["errors"].items():
        lines.append(f"| {key} | {value:.2e} | {data['tolerances'][key]:.0e} |")
    return "\n".join(lines)


def control_table(which: str = "step", name: str = "bench_control.json") -> str:
    """`dmpc bench control --json DOCS/NAME`: the adaptive step against torch autograd, or
    (`concurrent`) the step at a 1 ms period beside the replanning planner."""
    data = json.loads((DOCS / name).read_text())
    if which == "concurrent":
        lines = ["| planner | p50 us | p99 us | max us | p99 vs alone | after-step p99 us | periods over 1 ms | replans "
                 "| late replans |", "|---|---|---|---|---|---|---|---|---|"]
        for r in data["concurrent"]:
            after = f"{r['after_step_p99_us']:.0f}" if "after_step_p99_us" in r else ""
            lines.append(f"| {r['mode']} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['max_us']:.0f} | "
                         f"{r['p99_vs_alone']:.2f}x | {after} | {r['overruns']} | {r['replans']} | {r['late_replans']} |")
        return "\n".join(lines)
    lines = ["| network pass | p50 us | p99 us | p99 vs torch | p50 us, update steps | p99 us, update steps |",
             "|---|---|---|---|---|---|"]
    for r in data["rows"]:
        label = "numpy on torch's weights" if r["learning"] == "numpy" else "torch autograd (baseline)"
        lines.append(f"| {label} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['p99_vs_torch']:.2f}x | "
                     f"{r['update_p50_us']:.0f} | {r['update_p99_us']:.0f} |")
    return "\n".join(lines)


# (run folder, what it injects, the simulated-time run its tracking is compared with)
REALTIME_RUNS = (("realtime_1ms", "none", "sim_1ms"), ("realtime_2ms", "none", "sim_2ms"),
                 ("realtime_stall", "planner stall 200 ms at 3 s", "sim_1ms"),
                 ("realtime_latency", "actuator latency 2 ms", "sim_1ms"))


def realtime_table() -> str:
    """`dmpc evaluate --realtime` on the UR5e's six scenarios (docs/results/realtime): per run and
    controller, the deadlines over all six episodes and the tracking against the same episodes in
    simulated time (the worst ratio of the six)."""
    lines = ["| run | injected | controller | missed deadlines / periods | step p99 us, worst | after-step p99 us, "
             "worst | late plans | steps on the previous plan | holds | safe stops | steps past a limit | tube max "
             "| final RMS mm, worst | final RMS / simulated time, worst | RMS / simulated time, worst |",
             "|" + "---|" * 15]
    for run, injected, baseline in REALTIME_RUNS:
        rows = json.loads((DOCS / "realtime" / run / "metrics.json").read_text())["rows"]
        sim = {(r["scenario"], r["controller"]): r
               for r in json.loads((DOCS / "realtime" / baseline / "metrics.json").read_text())["rows"]}
        for (scenario, controller), r in list(sim.items()):  # a controller told the latency: against its own
            sim[(scenario, controller + "-known-delay")] = r
        period = rows[0]["period_ms"]
        for controller in dict.fromkeys(r["controller"] for r in rows):
            rs = [r for r in rows if r["controller"] == controller and r["trial"] == 0]
            missed, periods = sum(r["missed_deadlines"] for r in rs), sum(r["periods"] for r in rs)
            planned = "late_plans" in rs[0]

            def total(key):
                return str(sum(r[key] for r in rs)) if planned else ""

            limits = sum(r.get(k, 0) for r in rs for k in LIMIT_STEPS)
            ratio = max(r["final_rms_mm"] / sim[(r["scenario"], controller)]["final_rms_mm"] for r in rs)
            ratio_rms = max(r["rms_mm"] / sim[(r["scenario"], controller)]["rms_mm"] for r in rs)
            tube = fmt(max(r["tube_max"] for r in rs)) if planned else ""
            lines.append(f"| {period:g} ms | {injected} | {controller} | {missed} / {periods} | "
                         f"{max(r['step_p99_us'] for r in rs):.0f} | {max(r['after_step_p99_us'] for r in rs):.0f} | "
                         f"{total('late_plans')} | "
                         f"{total('previous_plan_steps')} | {total('holds')} | "
                         f"{sum(bool(r['safe_stop']) for r in rs) if planned else ''} | {limits} | {tube} | "
                         f"{fmt(max(r['final_rms_mm'] for r in rs))} | {ratio:.2f}x | {ratio_rms:.2f}x |")
    return "\n".join(lines)


def realtime_constraints_table() -> str:
    """`dmpc evaluate --realtime --scenarios g,h,i` on the UR5e at 1 ms (docs/results/realtime/realtime_ghi):
    per scenario and controller, the deadlines, the steps past each limit, the saturation and the distance from
    the path, against the same episode in simulated time (sim_ghi)."""
    lines = ["| scenario | controller | missed deadlines / periods | after-step p99 us | late plans | tube resets | "
             "steps past a limit (simulated time) | saturated % (simulated time) | RMS from the path mm "
             "(simulated time) |", "|" + "---|" * 9]
    rows = json.loads((DOCS / "realtime" / "realtime_ghi" / "metrics.json").read_text())["rows"]
    sim = {(r["scenario"], r["controller"]): r
           for r in json.loads((DOCS / "realtime" / "sim_ghi" / "metrics.json").read_text())["rows"]}
    for r in rows:
        if r["trial"] != 0:
            continue
        s = sim[(r["scenario"], r["controller"])]
        planned = "late_plans" in r

        def limits(row):
            return sum(row.get(k, 0) for k in LIMIT_STEPS)

        lines.append(f"| {r['scenario']} | {r['controller']} | {r['missed_deadlines']} / {r['periods']} | "
                     f"{r['after_step_p99_us']:.0f} | {r['late_plans'] if planned else ''} | "
                     f"{r['tube_resets'] if planned else ''} | {limits(r)} ({limits(s)}) | "
                     f"{100 * r['saturation']:.2g} ({100 * s['saturation']:.2g}) | "
                     f"{fmt(r['path_rms_mm'])} ({fmt(s['path_rms_mm'])}) |")
    return "\n".join(lines)


TABLES = {"mpc": mpc_table, "bench": bench_table, "sweep": sweep_table, "evaluate": evaluate_table,
          "constraints": constraints_table, "deep_value": deep_value_table, "montecarlo": montecarlo_table, "gradients": gradients_table,
          "tune": tune_table, "check": check_table, "control": control_table, "realtime": realtime_table,
          "realtime_constraints": realtime_constraints_table}
MARKER = re.compile(r"(<!-- results: (\w+)([^>]*?) -->\n)(.*?)(\n?<!-- end results -->)", re.S)  # body may be empty


def table_lines(which: str, args) -> str:
    """The table rows of a result table (the lines that follow it, such as success counts, left out)."""
    return "\n".join(line for line in TABLES[which](*args).splitlines() if line.startswith("|"))


def readme_tables(text: str):
    """(which, args, the table in the text, the table from the results) of each marked table."""
    for m in MARKER.finditer(text):
        which, args = m.group(2), m.group(3).split()
        yield which, args, m.group(4), table_lines(which, args)


def write_readme(path: Path = DOCS.parent.parent / "README.md") -> None:
    text = path.read_text()
    path.write_text(MARKER.sub(lambda m: m.group(1) + table_lines(m.group(2), m.group(3).split()) + "\n<!-- end results -->",
                               text))


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        write_readme()
    else:
        which = sys.argv[1] if len(sys.argv) > 1 else "mpc"
        print(TABLES[which](*sys.argv[2:]))
