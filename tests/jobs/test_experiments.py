"""Metrics against hand-made cases, and the experiments end to end on short runs."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from warp_dmpc.cli import app
from warp_dmpc.sim.metrics import recovery_times, tracking_metrics

runner = CliRunner()


def test_recovery_times_on_a_made_up_error():
    t = np.arange(0, 10, 0.01)
    error = np.full_like(t, 1e-3)
    error[(t >= 2) & (t < 2.4)] = 5e-3  # back under 2 mm 0.4 s after the onset at 2 s
    error[t >= 7] = 5e-3  # never back after the onset at 7 s
    assert recovery_times(t, error, [2.0, 5.0, 7.0]) == pytest.approx([0.4, 0.0, float("inf")])


def test_tracking_metrics_of_a_constant_offset():
    t = np.arange(0, 4, 0.001)
    ref = np.zeros((len(t), 3))
    pos = ref + np.array([3e-3, 0, 4e-3])  # 5 mm everywhere
    tau = np.zeros((len(t), 2))
    tau[: len(t) // 2, 1] = 50.0
    m = tracking_metrics({"t": t, "flange_pos": pos, "flange_ref": ref, "tau": tau}, [1.0], torque_limit=[50.0, 50.0])
    assert m["rms_mm"] == pytest.approx(5.0) and m["max_mm"] == pytest.approx(5.0) and m["final_rms_mm"] == pytest.approx(5.0)
    assert m["recovery_s"] == [float("inf")] and m["saturation"] == pytest.approx(0.5)


SHORT = """
[[scenario]]
name = "push"
duration = 2.0
path = { kind = "circle", plane = "xz", radius = 0.1, period = 2.0 }
disturbances = [ { link = "forearm_link", profile = "step", force = [0, 0, -40], start = 0.8 } ]
"""


def test_adaptive_experiment_writes_its_table_and_figure(tmp_path):
    scenarios = tmp_path / "push.toml"
    scenarios.write_text(SHORT)
    out = tmp_path / "run"
    result = runner.invoke(app, ["experiment", "adaptive", "--scenarios", str(scenarios), "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = {r["controller"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert rows["adaptive"]["final_rms_mm"] < 0.2 * rows["nominal"]["final_rms_mm"]
    assert (out / "tracking_error.png").stat().st_size > 10_000 and "| push | adaptive |" in (out / "results.md").read_text()


def test_gradient_and_full_mode_experiments(tmp_path):
    result = runner.invoke(app, ["experiment", "gradients", "--duration", "0.5", "--hidden-layers", "6",
                                 "--out", str(tmp_path / "g")])
    assert result.exit_code == 0, result.output
    rows = json.loads((tmp_path / "g" / "gradients.json").read_text())["rows"]
    assert [r["law"] for r in rows][-1] == "sign" and all(len(r["median_grad_norm_per_layer"]) == 7 for r in rows)
    result = runner.invoke(app, ["experiment", "full-mode", "--robots", "planar2", "--out", str(tmp_path / "f")])
    assert result.exit_code == 0, result.output
    modes = {r["mode"]: r for r in json.loads((tmp_path / "f" / "full_mode.json").read_text())["rows"]}
    assert modes["full"]["final_rms_mm"] < 0.2 * modes["no adaptation"]["final_rms_mm"]


def test_experiment_bad_input(tmp_path):
    result = runner.invoke(app, ["experiment", "adaptive", "--law", "newton", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "update.law: unknown 'newton'" in result.output
    result = runner.invoke(app, ["experiment", "gradients", "--duration", "0", "--out", str(tmp_path / "y")])
    assert result.exit_code == 2 and "duration: must be positive" in result.output
