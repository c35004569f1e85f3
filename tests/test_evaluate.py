"""`dmpc evaluate`'s run directory, the start from a trained f_hat, and its bad input (planar2,
short episodes)."""

import json

import numpy as np
import pytest

from warp_dmpc.checkpoint import CheckpointError
from warp_dmpc.config import ConfigError
from warp_dmpc.errors import DmpcError
from warp_dmpc.evaluate import EvaluateConfig, evaluate
from warp_dmpc.generate import GenerateConfig, generate
from warp_dmpc.train import FHatTrainConfig, train_fhat

SMALL = EvaluateConfig(robot="planar2", scenarios="a", controllers="computed-torque,deep-mpc", trials=1, max_duration=0.3)


@pytest.fixture(scope="module")
def fhat_checkpoint(tmp_path_factory, cpu_dynamics):
    folder = tmp_path_factory.mktemp("train")
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.3), folder / "d.zarr")
    result = train_fhat(folder / "d.zarr", cpu_dynamics["planar2"], FHatTrainConfig(epochs=1), folder)
    return result.checkpoint, result.net


def test_evaluate_writes_the_run_directory(tmp_path):
    result = evaluate(SMALL, tmp_path / "run")
    assert len(result["rows"]) == 4  # 1 scenario x (nominal + 1 trial) x 2 controllers
    for name in ("metrics.json", "metrics.csv", "tracking_error.png", "report.md"):
        assert (tmp_path / "run" / name).exists(), name
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert {r["controller"] for r in saved["rows"]} == {"computed-torque", "deep-mpc"}
    deep = [r for r in result["rows"] if r["controller"] == "deep-mpc"]
    assert all(r["solve_p99_ms"] > 0 and r["real_time_factor"] > 0 and np.isfinite(r["rms_mm"]) for r in deep)
    report = (tmp_path / "run" / "report.md").read_text()
    assert "## Robustness over the randomised trials" in report and "| a | deep-mpc |" in report


def test_evaluate_starts_from_a_trained_fhat(tmp_path, fhat_checkpoint, monkeypatch):
    path, trained = fhat_checkpoint
    import warp_dmpc.evaluate as ev

    seen = []
    original = ev._start_from
    monkeypatch.setattr(ev, "_start_from", lambda ctrl, net: (original(ctrl, net), seen.append(ctrl))[0])
    evaluate(EvaluateConfig(robot="planar2", scenarios="a", controllers="deep-mpc", max_duration=0.05), tmp_path, path)
    inner = seen[0].inner
    assert all(np.array_equal(p.detach().numpy(), q) for p, q in zip(trained.parameters(), inner._initial_params))


def test_evaluate_bad_input(tmp_path, fhat_checkpoint):
    path, _ = fhat_checkpoint
    with pytest.raises(CheckpointError, match="planar2"):
        evaluate(EvaluateConfig(robot="ur5e", scenarios="a", controllers="deep-mpc"), tmp_path / "x", path)
    with pytest.raises(ConfigError, match="controllers: unknown"):
        evaluate(EvaluateConfig(controllers="pid"), tmp_path / "y")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(DmpcError, match="cannot create"):
        evaluate(SMALL, blocker / "run")
