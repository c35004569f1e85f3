"""`dmpc evaluate`'s run directory, the start from a trained f_hat, and its bad input (planar2,
short episodes)."""

import json

import numpy as np
import pytest

from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.errors import DmpcError
from warp_dmpc.jobs.evaluate import EvaluateConfig, evaluate
from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.learn.checkpoint import CheckpointError
from warp_dmpc.learn.train import FHatTrainConfig, train_fhat

SMALL = EvaluateConfig(robot="planar2", scenarios="a", controllers="computed-torque,deep-mpc", trials=1, max_duration=0.3)


@pytest.fixture(scope="module")
def fhat_checkpoint(tmp_path_factory, cpu_dynamics):
    folder = tmp_path_factory.mktemp("train")
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.3), folder / "d.zarr")
    result = train_fhat(folder / "d.zarr", cpu_dynamics["planar2"], FHatTrainConfig(epochs=1), folder)
    return result.checkpoint, result.net


@pytest.mark.slow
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


@pytest.mark.slow
def test_evaluate_starts_from_a_trained_fhat(tmp_path, fhat_checkpoint, monkeypatch):
    path, trained = fhat_checkpoint
    import warp_dmpc.jobs.evaluate as ev

    seen = []
    original = ev.scenario_controller
    monkeypatch.setattr(ev, "scenario_controller", lambda *a, **k: seen.append(original(*a, **k)) or seen[-1])
    result = evaluate(EvaluateConfig(robot="planar2", scenarios="a", controllers="deep-mpc", max_duration=0.05),
                      tmp_path, path)
    inner = seen[0].inner
    # it started from the trained weights (and adapted from there: the fallback is the trained f_hat)
    assert all(np.array_equal(p.detach().numpy(), q) for p, q in zip(trained.parameters(), inner._initial_params))
    # the ablation rows: without the prior (the same deep MPC, its f_hat learned from zero), and with
    # the nominal torque budget (the time scaling blind to f_hat's compensation), the learned one
    # (f_hat itself on the path) and the payload budget without the rated payload in reserve, from the prior
    names = [r["controller"] for r in result["rows"]]
    assert names[-4:] == [ev.NO_PRIOR, ev.NOMINAL_BUDGET, ev.LEARNED_BUDGET, ev.NO_RESERVE]
    assert [c.config.torque_budget for c in seen[-4:]] == ["payload", "nominal", "learned", "payload"]
    assert [c.config.payload.reserve for c in seen[-4:]] == [1.0, 1.0, 1.0, 0.0]
    assert seen[0].config.torque_budget == "payload"
    assert all(np.array_equal(p.detach().numpy(), q) for p, q in zip(trained.parameters(), seen[-1].inner._initial_params))
    fresh = seen[names.index(ev.NO_PRIOR)].inner
    assert not all(np.array_equal(p.detach().numpy(), q) for p, q in zip(trained.parameters(), fresh._initial_params))
    assert ev.NO_PRIOR in (tmp_path / "report.md").read_text()
    assert f"`{ev.NO_RESERVE}` slows it for the payload identified alone" in (tmp_path / "report.md").read_text()
    # the training figures next to the checkpoint come into the run directory and its report
    for name in ("fig3_validation_mae.png", "fig4_training_loss.png"):
        assert (tmp_path / name).exists() and f"]({name})" in (tmp_path / "report.md").read_text()


def test_evaluate_bad_input(tmp_path, fhat_checkpoint):
    path, _ = fhat_checkpoint
    with pytest.raises(CheckpointError, match="planar2"):
        evaluate(EvaluateConfig(robot="ur5e", scenarios="a", controllers="deep-mpc"), tmp_path / "x", path)
    assert not (tmp_path / "x").exists()  # nothing written for a refused run
    with pytest.raises(ConfigError, match="controllers: unknown"):
        evaluate(EvaluateConfig(controllers="pid"), tmp_path / "y")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(DmpcError, match="cannot create"):
        evaluate(SMALL, blocker / "run")


@pytest.mark.slow
def test_disturbance_sweep_finds_the_largest_survived_factor(tmp_path):
    """Scaling scenario a's forearm force on planar2 (3 s, the force on for its last second):
    computed torque on the nominal model fails first (measured: survives 1x, fails at 4x), the
    adaptive plain-gradient law later (survives 4x, fails at 16x). Each controller's sweep stops
    at its first failure, so 64x is never run. Measured final-window RMS (seeds 0, 1, 2):
    computed torque 8.461 mm at 1x and 34.14 mm at 4x (the same on every seed: no randomness;
    linear in the force, 4.04x); the gradient law 0.0205-0.0209 mm at 1x, 0.029-0.033 mm at 4x,
    2528-2529 mm at 16x (the arm falls)."""
    from dataclasses import replace as change

    from warp_dmpc.jobs.evaluate import SUCCESS_MM, disturbance_sweep, scale_disturbances
    from warp_dmpc.sim.scenarios import load_scenarios

    s = load_scenarios("a", _planar2())[0]
    doubled = scale_disturbances(s, 2.0)
    assert all(np.allclose(np.array(d2.force), 2 * np.array(d.force)) for d, d2 in zip(s.disturbances, doubled.disturbances))
    cfg = change(SMALL, controllers="computed-torque,gradient-law", trials=0, max_duration=3.0)
    result = disturbance_sweep(cfg, tmp_path, factors=(1.0, 4.0, 16.0, 64.0))
    rows = {r["controller"]: r for r in result["rows"]}
    assert list(rows) == ["computed-torque", "gradient-law"] and all(r["scenario"] == "a" for r in rows.values())
    survived = {name: r["largest_factor_survived"] for name, r in rows.items()}
    assert survived == {"computed-torque": 1.0, "gradient-law": 4.0}
    ct, gl = rows["computed-torque"]["final_rms_mm"], rows["gradient-law"]["final_rms_mm"]
    assert list(ct) == ["1.0", "4.0"] and list(gl) == ["1.0", "4.0", "16.0"]  # each stops at its first failure
    # computed torque: deterministic, so 2% for the platform; just inside SUCCESS_MM at 1x
    assert ct["1.0"] == pytest.approx(8.46, rel=0.02) and ct["1.0"] < SUCCESS_MM
    assert ct["4.0"] == pytest.approx(34.1, rel=0.02) and ct["4.0"] / ct["1.0"] == pytest.approx(4.0, rel=0.03)
    # the gradient law: 2x the largest of seeds 0-2 at 1x and 4x; at 16x it falls (metres, not millimetres)
    assert gl["1.0"] < 0.042 and gl["4.0"] < 0.066 and gl["16.0"] > 1000.0
    # what it writes: sweep.json is the result, sweep.md the table of the factors survived
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved["rows"] == result["rows"] and saved["factors"] == [1.0, 4.0, 16.0, 64.0]
    assert saved["robot"] == "planar2" and saved["success_mm"] == SUCCESS_MM
    assert (tmp_path / "sweep.md").read_text().splitlines()[2:] == [
        "| scenario | computed-torque | gradient-law |", "|---|---|---|", "| a | 1x | 4x |"]


def _planar2():
    from warp_dmpc.robots import RobotModel

    return RobotModel.from_mjcf("planar2")


@pytest.mark.slow
def test_video_renders_the_episode_with_its_forces(tmp_path):
    """`dmpc evaluate --video a` writes an MP4 of the nominal episode (EGL offscreen rendering,
    imageio-ffmpeg); skipped where neither is available."""
    import subprocess
    import sys

    pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "evaluate", "--robot", "planar2", "--scenarios", "a",
                           "--max-duration", "0.3", "--controllers", "computed-torque", "--video", "a", "--out", str(out)],
                          capture_output=True, text=True)
    if proc.returncode != 0 and "cannot render offscreen" in proc.stderr:
        pytest.skip("no offscreen OpenGL here: " + proc.stderr.strip().splitlines()[-1])
    assert proc.returncode == 0, proc.stderr
    import imageio_ffmpeg

    frames = imageio_ffmpeg.read_frames(str(out / "video_a_computed-torque.mp4"))
    meta = next(frames)
    count = sum(1 for _ in frames)
    assert meta["size"] == (640, 480) and count == 10  # 300 steps of 1 ms, every 33rd: 30 frames/s
    bad = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "evaluate", "--robot", "planar2", "--scenarios", "a",
                          "--max-duration", "0.1", "--video", "z", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "--video: scenario 'z' is not evaluated" in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_evaluate_into_the_checkpoints_own_folder(fhat_checkpoint):
    """`--out` the folder `dmpc train` wrote: the training figures are already there (they were
    copied onto themselves, a SameFileError after every episode had run) and the metrics land."""
    path, _ = fhat_checkpoint
    folder = path.parent
    result = evaluate(EvaluateConfig(robot="planar2", scenarios="a", controllers="computed-torque", max_duration=0.05),
                      folder, path)
    assert {"fig3_validation_mae.png", "fig4_training_loss.png"} <= set(result["training_figures"])
    assert (folder / "metrics.json").exists() and "](fig3_validation_mae.png)" in (folder / "report.md").read_text()


def test_a_reused_run_directory_keeps_no_stale_outputs(tmp_path):
    """An earlier run's video, sweep and training figures go; other files stay."""
    out = tmp_path / "run"
    out.mkdir()
    stale = ["video_a_deep-mpc.mp4", "sweep.md", "sweep.json", "fig3_validation_mae.png"]
    for name in [*stale, "notes.txt"]:
        (out / name).write_text("old")
    evaluate(EvaluateConfig(robot="planar2", scenarios="a", controllers="computed-torque", max_duration=0.05), out)
    assert not any((out / name).exists() for name in stale)
    assert (out / "notes.txt").read_text() == "old" and (out / "metrics.json").exists()


def test_wilson_interval_of_a_success_rate():
    """Wilson's 95 % score interval against its closed form at three known points (and never
    outside [0, 1], never empty at 0 or n successes)."""
    from warp_dmpc.jobs.evaluate import success_interval

    for k, n, expected in ((0, 10, (0.0, 0.2775)), (10, 10, (0.7225, 1.0)), (5, 10, (0.2366, 0.7634)),
                           (99, 100, (0.9455, 0.9982))):
        np.testing.assert_allclose(success_interval(k, n), expected, atol=1e-4)


@pytest.mark.slow
def test_evaluate_with_workers_gives_the_rows_of_a_serial_run(tmp_path):
    """Episodes are functions of their seeds: two worker processes, and Ray tasks, give the rows of
    one process (the timings aside), in the same order, and the report has the success intervals."""
    cfg = EvaluateConfig(robot="planar2", scenarios="a", controllers="adaptive,deep-mpc", trials=1, max_duration=0.3)
    serial = evaluate(cfg, tmp_path / "one")
    parallel = evaluate(cfg, tmp_path / "two", workers=2)
    timing = ("real_time_factor", "solve_p50_ms", "solve_p99_ms")
    assert [{k: v for k, v in r.items() if k not in timing} for r in serial["rows"]] == \
        [{k: v for k, v in r.items() if k not in timing} for r in parallel["rows"]]
    assert "| all | deep-mpc | 2/2 | 34.2-100.0 % |" in (tmp_path / "two" / "report.md").read_text()
    pytest.importorskip("ray")
    on_ray = evaluate(cfg, tmp_path / "ray", ray_address="local")  # the same rows as Ray tasks
    assert [{k: v for k, v in r.items() if k not in timing} for r in serial["rows"]] == \
        [{k: v for k, v in r.items() if k not in timing} for r in on_ray["rows"]]


def test_an_episode_that_diverges_is_a_failed_row_not_a_crash(tmp_path, monkeypatch):
    """MuJoCo diverging under a controller (a tuning trial's stiff gains can) fails that episode:
    infinite errors, a fault, no success, and the rest of the run's rows and its report."""
    import warp_dmpc.jobs.evaluate as ev
    from warp_dmpc.sim.plant import PlantDivergedError

    real = ev.run_episode

    def diverging(robot, dyn, reference, spec, controller=None):
        if spec.scenario.name == "b":
            raise PlantDivergedError("MuJoCo diverged")
        return real(robot, dyn, reference, spec, controller=controller)

    monkeypatch.setattr(ev, "run_episode", diverging)
    cfg = EvaluateConfig(robot="planar2", scenarios="a,b", controllers="adaptive", max_duration=0.2)
    rows = {r["scenario"]: r for r in evaluate(cfg, tmp_path / "run")["rows"]}
    assert rows["a"]["success"] and np.isfinite(rows["a"]["final_rms_mm"])
    assert not rows["b"]["success"] and rows["b"]["faults"] == 1 and rows["b"]["final_rms_mm"] == np.inf
    assert (tmp_path / "run" / "report.md").exists() and (tmp_path / "run" / "tracking_error.png").exists()
