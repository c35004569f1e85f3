"""Print the README's MPC tables from the committed result files, so the README follows a rerun:

    python scripts/results_tables.py mpc     # docs/results/mpc/mpc.json       (dmpc experiment mpc)
    python scripts/results_tables.py bench   # docs/results/mpc/bench_mpc.json (dmpc bench mpc --json)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results" / "mpc"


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


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else "mpc"
    print({"mpc": mpc_table, "bench": bench_table}[which]())
