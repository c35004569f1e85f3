"""Results that must not lie: a checkpoint with non-finite weights is refused at load, and an
episode whose steps faulted is a failure in the report, with its faulted steps counted."""

import subprocess
import sys

import pytest
import torch

from warp_dmpc.jobs.evaluate import EvaluateConfig, evaluate
from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.learn import checkpoint as ck
from warp_dmpc.learn.train import FHatTrainConfig, load_fhat, train_fhat
from warp_dmpc.nets.fhat import NetworkConfig, UncertaintyNet


@pytest.fixture(scope="module")
def poisoned_checkpoint(tmp_path_factory, cpu_dynamics):
    """A trained f_hat whose weights were all replaced by NaN, saved with a matching hash and
    manifest (what an edited or diverged file looks like to the loader)."""
    folder = tmp_path_factory.mktemp("poisoned")
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.2), folder / "d.zarr")
    path = train_fhat(folder / "d.zarr", cpu_dynamics["planar2"], FHatTrainConfig(epochs=1), folder).checkpoint
    good = ck.load_checkpoint(path)
    poisoned = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in good.tensors.items()}
    meta = {k: v for k, v in good.meta.items() if k not in ("tensors", "weights_sha256")}
    ck.save_checkpoint(path, poisoned, meta)
    return path


def test_a_checkpoint_with_non_finite_weights_is_refused(poisoned_checkpoint, tmp_path):
    with pytest.raises(ck.CheckpointError, match=r"tensor '.*' has non-finite values \(\d+ of \d+\); refused"):
        load_fhat(poisoned_checkpoint)
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "evaluate", "--robot", "planar2", "--scenarios", "a",
                           "--checkpoint", str(poisoned_checkpoint), "--out", str(tmp_path / "run")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and not (tmp_path / "run").exists()
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]  # (Warp's own CUDA
    # warning may precede it: native code prints it, issue 17 item 9)
    assert len(errors) == 1 and "has non-finite values" in errors[0] and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_an_episode_whose_steps_faulted_is_a_failure(tmp_path, monkeypatch):
    """The all-NaN network reaching a controller (here past the loader): every step holds a safe
    torque, and the run, whatever its error, is reported as failed with 300 of 300 steps faulted."""
    import warp_dmpc.jobs.evaluate as ev

    nan_net = UncertaintyNet(2, NetworkConfig())
    with torch.no_grad():
        for p in nan_net.parameters():
            p.fill_(float("nan"))
    original = ev.scenario_controller

    def build(dyn, config, scenario, dt, seed=0, fhat=None, value_term=None, **kwargs):
        poisoned = nan_net if config.kind == "adaptive" else fhat
        return original(dyn, config, scenario, dt, seed, fhat=poisoned, value_term=value_term, **kwargs)

    monkeypatch.setattr(ev, "scenario_controller", build)
    config = EvaluateConfig(robot="planar2", scenarios="a", controllers="computed-torque,adaptive", max_duration=0.3)
    rows = {r["controller"]: r for r in evaluate(config, tmp_path / "run")["rows"]}
    assert rows["computed-torque"]["faults"] == 0 and rows["computed-torque"]["success"]
    assert rows["adaptive"]["faults"] == 300 and not rows["adaptive"]["success"]
    report = (tmp_path / "run" / "report.md").read_text()
    assert "| faulted steps | success |" in report
    adaptive_line = next(line for line in report.splitlines() if line.startswith("| a | adaptive |"))
    assert "| 300 | no |" in adaptive_line
    header = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "faults" in header and "success" in header
