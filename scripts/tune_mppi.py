"""MPPI's settings tuned with the budget the gradient planner's were: a grid over its noise,
temperature and sample count, the cascade's adaptive inner loop under it, on the UR5e's scenarios
a and d (5 s each, the onsets and the payload inside), scored by the larger final-window RMS of the
two. Writes docs/results/mppi_tuning.json (the settings already in it are not run again); the best
setting becomes the `mppi` preset's (control/registry.py).

    python scripts/tune_mppi.py [--out docs/results/mppi_tuning.json]
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from warp_dmpc.control.registry import presets
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.scenarios import load_scenarios

NOISE = (0.05, 0.1, 0.2, 0.4, 1.0, 4.0)
TEMPERATURE = (0.03, 0.1, 0.3)
SAMPLES = (64, 128)


def main(out: Path) -> None:
    robot = RobotModel.from_mjcf("ur5e")
    dyn = ArmDynamics(robot)
    scenarios = [replace(s, duration=5.0) for s in load_scenarios("a,d", robot)]
    refs = {s.name: joint_reference(robot, s.path, s.duration, robot.timestep, preview=PREVIEW) for s in scenarios}
    base = presets()["mppi"]
    rows = json.loads(out.read_text())["rows"] if out.exists() else []
    done = {(r["noise"], r["temperature"], r["samples"]) for r in rows}
    for noise, temperature, samples in itertools.product(NOISE, TEMPERATURE, SAMPLES):
        if (noise, temperature, samples) in done:
            continue
        cfg = replace(base, mppi=replace(base.mppi, noise=noise, temperature=temperature, samples=samples))
        row = {"noise": noise, "temperature": temperature, "samples": samples}
        start = time.perf_counter()
        for s in scenarios:
            ctrl = scenario_controller(dyn, cfg, s, robot.timestep, 0)
            record = run_episode(robot, dyn, refs[s.name], EpisodeSpec(s, 0, robot.timestep, cfg), controller=ctrl)
            row[f"final_rms_mm_{s.name}"] = episode_metrics(robot, dyn, s, record)["final_rms_mm"]
        row["score_mm"] = max(row[f"final_rms_mm_{s.name}"] for s in scenarios)
        row["seconds"] = time.perf_counter() - start
        rows.append(row)
        print(row, flush=True)
    best = min(rows, key=lambda r: r["score_mm"])
    out.write_text(json.dumps({"robot": "ur5e", "scenarios": "a,d", "duration_s": 5.0, "preset": {
        "noise": base.mppi.noise, "temperature": base.mppi.temperature, "samples": base.mppi.samples},
        "best": best, "rows": sorted(rows, key=lambda r: (r["noise"], r["temperature"], r["samples"]))}, indent=2))
    print("best", best)


if __name__ == "__main__":
    args = sys.argv[1:]
    main(Path(args[args.index("--out") + 1]) if "--out" in args else Path("docs/results/mppi_tuning.json"))
