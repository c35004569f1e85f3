"""`dmpc evaluate --config FILE`: the options as TOML keys (the command line overrides them) and
[controller.NAME] tables that set any controller's parameters; a bad key is one line, exit 2,
and no run directory is left behind."""

import json
import subprocess
import sys

import pytest


def dmpc(*args):
    return subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *args], capture_output=True, text=True)


@pytest.mark.slow
def test_evaluate_takes_controller_settings_from_toml(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text('controllers = "deep-mpc,mppi-fine"\nscenarios = "a"\nmax_duration = 5.0\n\n'
                      '[controller.deep-mpc.solver]\niterations = 4\n\n'
                      '[controller.mppi-fine]\nkind = "cascade"\nplanner = "mppi"\n[controller.mppi-fine.mppi]\nnoise = 0.4\n')
    proc = dmpc("evaluate", "--config", str(config), "--robot", "planar2", "--max-duration", "0.05",
                "--out", str(tmp_path / "run"))
    assert proc.returncode == 0, proc.stderr
    result = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert result["config"]["max_duration"] == 0.05 and result["config"]["robot"] == "planar2"  # the options win
    assert [r["controller"] for r in result["rows"]] == ["deep-mpc", "mppi-fine"]
    assert result["controllers"]["deep-mpc"]["solver"]["iterations"] == 4
    assert result["controllers"]["deep-mpc"]["solver"]["horizon"] == 30  # the rest stays the preset's
    assert result["controllers"]["mppi-fine"]["mppi"]["noise"] == 0.4


@pytest.mark.slow
def test_a_bad_controller_key_is_one_line(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text('[controller.deep-mpc]\nreset_radus = 2.0\n')
    proc = dmpc("evaluate", "--config", str(config), "--out", str(tmp_path / "run"))
    assert proc.returncode == 2 and not (tmp_path / "run").exists()
    assert proc.stderr.strip().splitlines() == [
        "error: controller.deep-mpc.reset_radus: unknown key; expected one of cost, euler_velocities, gauss_newton, inner, "
        "learned_plan, mppi, payload, planner, replan_from, reset_radius, solver, time_scaling, torque_budget"]
    config.write_text('controllers = "deep-mpc,nobody"\n')
    proc = dmpc("evaluate", "--config", str(config), "--out", str(tmp_path / "run"))
    assert proc.returncode == 2 and "controllers: unknown ['nobody']" in proc.stderr
