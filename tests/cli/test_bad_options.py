"""Bad option values found by the hostile-input sweep (issue 17): each is one `error:` line and
exit 2 before any work, and leaves nothing behind."""

import subprocess
import sys

import pytest

from warp_dmpc.jobs.generate import GenerateConfig, generate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("bad") / "d.zarr"
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.1), path)
    return path


@pytest.mark.parametrize("args, message", [
    (["generate", "--robot", "planar2", "--seed", "-3", "--out", "{out}"], "seed: must be >= 0, got -3"),
    (["evaluate", "--robot", "planar2", "--seed", "-3", "--out", "{out}"], "seed: must be >= 0, got -3"),
    (["evaluate", "--robot", "planar2", "--sweep", "1,nan", "--out", "{out}"], "--sweep: expected positive finite"),
    (["constants", "{dataset}", "--dt-mpc", "nan", "--out", "{out}"], "dt_mpc: expected a positive number of seconds"),
])
def test_bad_option_values_are_one_line(args, message, dataset, tmp_path):
    out = tmp_path / "out"
    args = [a.format(out=out, dataset=dataset) for a in args]
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *args], capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1 and message in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()


@pytest.mark.parametrize("args, message", [
    (["experiment", "gradients", "--scenario", "a,b", "--out", "{out}"], "this experiment runs one scenario, got 2"),
    (["experiment", "value", "--scenario", "a,b", "--out", "{out}"], "this experiment runs one scenario, got 2"),
    (["experiment", "full-mode", "--robots", " ", "--out", "{out}"], "robots: none given"),
])
def test_experiments_refuse_what_they_would_silently_ignore(args, message, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *[a.format(out=out) for a in args]],
                          capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1 and message in errors[0], proc.stderr
    assert not out.exists()
