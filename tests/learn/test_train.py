"""Offline f_hat training and checkpoints: targets, learning, bitwise resume, atomic and data-only
checkpoints, one-line errors."""

import json
import pickle
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from warp_dmpc.core.config import ConfigError, dumps_toml, from_dict
from warp_dmpc.datasets import DatasetError, open_dataset
from warp_dmpc.jobs.bench import bench_train
from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.learn import checkpoint as ck
from warp_dmpc.learn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from warp_dmpc.learn.train import FHatTrainConfig, TrainProgress, fhat_targets, load_fhat, train_fhat
from warp_dmpc.nets.fhat import NetworkConfig
from warp_dmpc.planning.constants import constants_from_dataset
from warp_dmpc.sim.scenarios import NO_RANDOMIZATION, builtin_scenarios, scenarios_to_toml_data

SMALL = NetworkConfig(hidden_layers=2, width=16)


@pytest.fixture(scope="module")
def dataset_a(tmp_path_factory):
    """Scenario a, 3 episodes of 1 s (episode 0 nominal, 1 and 2 randomised)."""
    path = tmp_path_factory.mktemp("data") / "a.zarr"
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=3, max_duration=1.0), path)
    with open_dataset(path) as ds:
        yield ds


@pytest.fixture(scope="module")
def dataset_w(tmp_path_factory, robots):
    """A pure known wrench: scenario a's forearm force from t = 0, nothing else unmodelled, every
    episode alike (no randomisation): f = M^-1 J^T F is a function of q alone."""
    folder = tmp_path_factory.mktemp("data")
    a = builtin_scenarios(robots["planar2"])["a"]
    w = replace(a, name="w", disturbances=tuple(replace(d, start=0.0) for d in a.disturbances))
    (folder / "w.toml").write_text(dumps_toml(scenarios_to_toml_data([w])))
    generate(GenerateConfig(robot="planar2", scenarios=str(folder / "w.toml"), episodes=3, max_duration=1.0,
                            randomization=NO_RANDOMIZATION), folder / "w.zarr")
    with open_dataset(folder / "w.zarr") as ds:
        yield ds


@pytest.fixture(scope="module")
def dyn(cpu_dynamics):
    return cpu_dynamics["planar2"]


def _one_line(exc_info, *parts):
    text = str(exc_info.value)
    assert "\n" not in text and text
    for p in parts:
        assert p in text, text
    return text


# ---- targets --------------------------------------------------------------------------------


def test_target_is_the_mass_inverse_mismatch_and_closes_the_plant_dynamics(dataset_a, dyn):
    n = dyn.n
    e = dataset_a.episode(1, ["q", "qd", "tau", "qdd", "tau_mismatch"])
    x = np.concatenate([e["q"], e["qd"]], 1).astype(np.float64)
    f = fhat_targets(dyn, x, e["tau_mismatch"])
    mass = dyn.mass_matrix(x[:, :n])
    np.testing.assert_allclose(f, np.linalg.solve(mass, e["tau_mismatch"].astype(np.float64)[..., None])[..., 0])
    assert np.abs(f).max() > 0.1  # randomised damping, masses and gain error: not round-off
    # nominal acceleration under the commanded torque + target = the plant's true acceleration
    qdd = dyn.forward_dynamics(x[:, :n], x[:, n:], e["tau"])
    np.testing.assert_allclose(qdd + f, e["qdd"], rtol=1e-4, atol=2e-3)
    # full mode: M^-1 u + f_full = qdd
    f_full = fhat_targets(dyn, x, e["tau_mismatch"], "full")
    np.testing.assert_allclose(np.linalg.solve(mass, e["tau"].astype(np.float64)[..., None])[..., 0] + f_full,
                               e["qdd"], rtol=1e-4, atol=2e-3)


def test_target_of_a_pure_wrench_is_mass_inverse_jacobian_transpose_force(dataset_w, dyn):
    e = dataset_w.episode(2, ["q", "qd", "tau_mismatch", "tau_ext"])
    x = np.concatenate([e["q"], e["qd"]], 1)
    f = fhat_targets(dyn, x, e["tau_mismatch"])
    jtf = np.linalg.solve(dyn.mass_matrix(x[:, :2]), e["tau_ext"].astype(np.float64)[..., None])[..., 0]
    assert np.abs(jtf).min() > 0.1
    np.testing.assert_allclose(f, jtf, rtol=1e-4, atol=1e-4)


# ---- learning ---------------------------------------------------------------------------------


def test_training_learns_the_wrench_writes_metrics_figures_and_constants(dataset_w, dyn, tmp_path):
    events = []
    constants = lambda net: constants_from_dataset(dataset_w, dyn, 20.0, 20.0, 0.01, 10, net=net)  # noqa: E731
    r = train_fhat(dataset_w, dyn, FHatTrainConfig(epochs=8, law="adam", rate=3e-3), tmp_path,
                   on_progress=events.append, constants_fn=constants)
    assert r.val_mae[0] == r.zero_mae  # the head starts at zero: f_hat = 0 is the nominal model
    assert r.val_mae[-1] < 0.1 * r.zero_mae, (r.val_mae, r.zero_mae)
    sign = train_fhat(dataset_w, dyn, FHatTrainConfig(epochs=3, law="sign", rate=1e-3), tmp_path / "sign")
    assert sign.val_mae[-1] < 0.3 * sign.zero_mae, (sign.val_mae, sign.zero_mae)
    # progress: every batch, plus one summary per epoch with the validation MAE
    assert len(events) == 8 * (r.batches_per_epoch + 1) and all(isinstance(p, TrainProgress) for p in events)
    assert [p.val_mae for p in events if p.val_mae is not None] == r.val_mae[1:]
    # metrics CSV: epoch 0, then per epoch its batches and a summary row
    rows = (tmp_path / "metrics_fhat.csv").read_text().splitlines()
    assert rows[0] == "epoch,batch,train_loss,val_mae,val_mae_zero"
    summary = [row.split(",") for row in rows[1:] if row.split(",")[1] == ""]
    assert [float(s[3]) for s in summary] == r.val_mae
    assert len(rows) == 1 + 1 + 8 * (r.batches_per_epoch + 1)
    for name in ("fig3_validation_mae.png", "fig4_training_loss.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    # the checkpoint: the same network back, the constants of the learned model, the provenance
    net, c = load_fhat(r.checkpoint, expect_robot="planar2")
    x = torch.from_numpy(dataset_w.transitions([2]).x.numpy().astype(np.float64))
    assert torch.equal(net(x), r.net(x))
    m = c.meta
    assert m["kind"] == "fhat" and m["robot"] == "planar2" and m["n"] == 2 and m["progress"]["complete"]
    assert m["dataset"]["sha256"] == ck.dataset_sha256(dataset_w) and m["dataset"]["val_episodes"] == [2]
    assert m["package_versions"]["torch"] == torch.__version__
    assert from_dict(FHatTrainConfig, m["config"]["fhat"]) == FHatTrainConfig(epochs=8, law="adam", rate=3e-3)
    assert m["constants"]["robot"] == "planar2" and 0 < m["constants"]["rho"] < 1
    # learned f_hat shrinks w_bar well below the nominal model's (which here leaves no terminal set)
    with pytest.raises(ConfigError, match="w_bar = "):
        constants_from_dataset(dataset_w, dyn, 20.0, 20.0, 0.01, 10, net=None)


# ---- resume -----------------------------------------------------------------------------------


def _snapshot(folder: Path):
    c = load_checkpoint(folder / "fhat.ckpt")
    meta = {k: v for k, v in c.meta.items() if k not in ("created", "weights_sha256")}
    return c.tensors, meta, (folder / "metrics_fhat.csv").read_text()


@pytest.mark.parametrize("law", ["adam", "sign"])
def test_resume_after_an_interruption_is_bitwise_identical(dataset_a, dyn, tmp_path, law):
    cfg = FHatTrainConfig(epochs=4, law=law, network=SMALL, batch_size=400)
    train_fhat(dataset_a, dyn, cfg, tmp_path / "straight")
    # stopped after epoch 2, then continued to 4
    train_fhat(dataset_a, dyn, replace(cfg, epochs=2), tmp_path / "split")
    resumed = train_fhat(dataset_a, dyn, cfg, tmp_path / "split", resume=True)
    assert resumed.epochs_run == 2
    # killed in the middle of epoch 3
    def stop(p):
        if p.epoch == 3 and p.batch == 2:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        train_fhat(dataset_a, dyn, cfg, tmp_path / "killed", on_progress=stop)
    assert load_checkpoint(tmp_path / "killed" / "fhat.ckpt").meta["progress"]["epoch"] == 2
    train_fhat(dataset_a, dyn, cfg, tmp_path / "killed", resume=True)
    ref_t, ref_m, ref_csv = _snapshot(tmp_path / "straight")
    for other in ("split", "killed"):
        t, m, text = _snapshot(tmp_path / other)
        assert sorted(t) == sorted(ref_t)
        for k in ref_t:
            assert torch.equal(t[k], ref_t[k]), (other, k)
        assert m == ref_m and text == ref_csv
    if law == "adam":
        assert ref_t["optim/t"].item() == 4 * resumed.batches_per_epoch and "optim/m/0" in ref_t
    # a resume of a complete run trains nothing and changes nothing
    again = train_fhat(dataset_a, dyn, cfg, tmp_path / "straight", resume=True)
    assert again.epochs_run == 0 and again.val_mae == resumed.val_mae


def test_the_checkpoint_deploys_the_best_validation_epoch(dataset_a, dyn, tmp_path):
    """Early stopping's choice: the checkpoint keeps the last epoch's state for a resume and deploys
    the epoch of the lowest validation MAE (load_fhat, the result's net, the constants' f_hat); a
    fit that never beats the nominal model (a step size that throws it about) deploys f_hat = 0."""
    for name, cfg, expect_zero in (("fit", FHatTrainConfig(epochs=4, network=SMALL, batch_size=400), False),
                                   ("thrown", FHatTrainConfig(epochs=2, network=SMALL, batch_size=400, rate=3.0), True)):
        seen = []
        result = train_fhat(dataset_a, dyn, cfg, tmp_path / name, constants_fn=lambda net: seen.append(net) or None)
        meta = load_checkpoint(tmp_path / name / "fhat.ckpt").meta
        best = int(np.argmin(result.val_mae))
        assert result.best_epoch == best == meta["progress"]["best_epoch"], (name, result.val_mae)
        assert meta["metrics"]["best_val_mae"] == min(result.val_mae)
        net, _ = load_fhat(tmp_path / name / "fhat.ckpt")
        x = torch.randn(16, 2 * dyn.n, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        for other in (result.net, seen[0]):
            assert torch.equal(net(x), other(x)), name
        assert (best == 0) == expect_zero and (torch.count_nonzero(net(x)) == 0) == expect_zero, (name, result.val_mae)


def test_resume_refuses_another_config_dataset_or_robot(dataset_a, dataset_w, dyn, cpu_dynamics, tmp_path):
    cfg = FHatTrainConfig(epochs=1, network=SMALL)
    train_fhat(dataset_a, dyn, cfg, tmp_path)
    with pytest.raises(CheckpointError) as e:
        train_fhat(dataset_a, dyn, cfg, tmp_path)
    _one_line(e, "already exists")
    with pytest.raises(ConfigError) as e:
        train_fhat(dataset_a, dyn, replace(cfg, rate=2e-3), tmp_path, resume=True)
    _one_line(e, "cannot resume", "rate = 0.001", "0.002")
    with pytest.raises(ConfigError) as e:
        train_fhat(dataset_a, dyn, replace(cfg, network=replace(SMALL, width=8)), tmp_path, resume=True)
    _one_line(e, "network.width")
    with pytest.raises(CheckpointError) as e:
        train_fhat(dataset_w, dyn, cfg, tmp_path, resume=True)
    _one_line(e, "trained on dataset", str(dataset_w.url))
    with pytest.raises(ConfigError) as e:  # the dataset of another robot than the model
        train_fhat(dataset_a, cpu_dynamics["ur5e"], cfg, tmp_path, resume=True)
    _one_line(e, "'planar2'", "'ur5e'")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "fhat.ckpt", expect_robot="ur5e")
    _one_line(e, "robot 'planar2'", "'ur5e'")
    meta = dict(load_checkpoint(tmp_path / "fhat.ckpt").meta, robot="ur5e")
    with pytest.raises(CheckpointError) as e:
        ck.check_dataset(meta, dataset_a, "x.ckpt")
    _one_line(e, "x.ckpt is for robot 'ur5e'")
    train_fhat(dataset_a, dyn, cfg, tmp_path, overwrite=True)  # overwrite starts over


# ---- checkpoint files -------------------------------------------------------------------------


def _tensors(value=1.0):
    return {"w": torch.full((3, 2), value, dtype=torch.float64), "i": torch.arange(4)}


def test_a_failing_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "m.ckpt"
    save_checkpoint(path, _tensors(1.0), {"kind": "test", "robot": "planar2"})
    real = torch.save

    def half_then_fail(obj, f, *a, **k):
        real(obj, f, *a, **k)
        Path(f).write_bytes(Path(f).read_bytes()[:50])  # torn mid-way
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", half_then_fail)
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(path, _tensors(2.0), {"kind": "test", "robot": "planar2"})
    _one_line(e, str(path), "No space left")
    monkeypatch.undo()
    assert torch.equal(load_checkpoint(path).tensors["w"], _tensors(1.0)["w"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ckpt"]  # no temporary left
    # killed between its two renames: the old checkpoint was moved aside, and is put back
    save_checkpoint(path, _tensors(3.0), {"kind": "test"})
    aside = tmp_path / ".m.ckpt.0123456789ab.old"
    path.rename(aside)
    assert torch.equal(load_checkpoint(path).tensors["w"], _tensors(3.0)["w"]) and not aside.exists()


class _Evil:
    """Unpickling this runs code: it writes the marker file."""

    marker = ""

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def _swap_weights(path: Path, obj) -> None:
    """Replace weights.pt with `obj` and fix up the hash in meta.json (as an attacker would)."""
    real = torch.save
    real(obj, path / "weights.pt")
    meta = json.loads((path / "meta.json").read_text())
    meta["weights_sha256"] = ck._sha256_file(path / "weights.pt")
    (path / "meta.json").write_text(json.dumps(meta))


def test_a_pickled_object_in_the_weights_is_refused_and_never_run(tmp_path):
    marker = tmp_path / "marker"
    _Evil.marker = str(marker)
    pickle.loads(pickle.dumps(_Evil()))  # the payload is live: plain unpickling runs it
    assert marker.exists()
    marker.unlink()
    path = save_checkpoint(tmp_path / "m.ckpt", _tensors(), {"kind": "test"})
    _swap_weights(path, {"w": torch.zeros(1), "evil": _Evil()})
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    _one_line(e, str(path), "pickled object", "refused")
    assert not marker.exists()
    _swap_weights(path, {"w": torch.zeros(1), "n": 3})  # allowed by the unpickler, still not a tensor
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    _one_line(e, "'n' is a int, not a dense tensor")
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(tmp_path / "x.ckpt", {"w": [1.0]}, {})
    _one_line(e, "'w' is a list")


def test_a_missing_or_corrupt_dataset_is_a_one_line_error(dyn, tmp_path):
    from warp_dmpc.datasets import DatasetError
    with pytest.raises(DatasetError) as e:
        train_fhat(tmp_path / "none.zarr", dyn, FHatTrainConfig(epochs=1), tmp_path / "out")
    _one_line(e, "none.zarr")
    (tmp_path / "junk.zarr").mkdir()
    (tmp_path / "junk.zarr" / "zarr.json").write_text("{broken")
    with pytest.raises(DatasetError) as e:
        train_fhat(tmp_path / "junk.zarr", dyn, FHatTrainConfig(epochs=1), tmp_path / "out")
    _one_line(e, "junk.zarr")


def test_bad_checkpoints_give_one_line_errors(tmp_path):
    good = save_checkpoint(tmp_path / "good.ckpt", _tensors(), {"kind": "fhat", "robot": "planar2"})

    def bad(name, change):
        p = tmp_path / name
        shutil.copytree(good, p)
        change(p)
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(p, expect_robot="planar2", expect_kind="fhat")
        return _one_line(e, str(p))

    def meta_edit(**kw):
        def change(p):
            meta = json.loads((p / "meta.json").read_text())
            meta.update(kw)
            (p / "meta.json").write_text(json.dumps(meta))
        return change

    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "none.ckpt")
    _one_line(e, "no checkpoint at", "none.ckpt")
    (tmp_path / "file.ckpt").write_text("x")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "file.ckpt")
    _one_line(e, "not a checkpoint")
    assert "meta.json is missing" in bad("m1.ckpt", lambda p: (p / "meta.json").unlink())
    assert "meta.json is corrupt" in bad("m2.ckpt", lambda p: (p / "meta.json").write_text("{not json"))
    assert "meta.json is corrupt" in bad("m3.ckpt", lambda p: (p / "meta.json").write_text("[1, 2]"))
    assert "schema version 2" in bad("m4.ckpt", meta_edit(schema_version=2))
    assert "schema 'other'" in bad("m5.ckpt", meta_edit(schema="other"))
    assert "robot 'ur5e'" in bad("m6.ckpt", meta_edit(robot="ur5e"))
    assert "'vhat' checkpoint" in bad("m7.ckpt", meta_edit(kind="vhat"))
    assert "weights.pt is missing" in bad("w1.ckpt", lambda p: (p / "weights.pt").unlink())
    assert "does not match the hash" in bad("w2.ckpt", lambda p: (p / "weights.pt").write_bytes(b"garbage"))

    def truncate(p):
        (p / "weights.pt").write_bytes((p / "weights.pt").read_bytes()[:100])
        meta_edit(weights_sha256=ck._sha256_file(p / "weights.pt"))(p)

    assert "weights.pt is corrupt" in bad("w3.ckpt", truncate)
    assert "does not hold the tensors" in bad("w4.ckpt", lambda p: _swap_weights(p, {"w": torch.zeros(2)}))
    with pytest.raises(CheckpointError) as e:  # an f_hat checkpoint without its config
        load_fhat(good)
    _one_line(e, "f_hat config")


def test_rng_states_are_plain_data(tmp_path):
    gen = np.random.default_rng(7)
    gen.normal(size=3)
    state = json.loads(json.dumps(ck.numpy_rng_state(gen)))
    assert np.array_equal(ck.numpy_rng(state).normal(size=5), gen.normal(size=5))
    with pytest.raises(CheckpointError):
        ck.numpy_rng({"bit_generator": "os.system"})
    tg = torch.Generator().manual_seed(3)
    path = save_checkpoint(tmp_path / "r.ckpt", {ck.RNG_PREFIX + "torch": ck.torch_rng_state(tg)},
                           {"rng": {"numpy": state}})
    expected = torch.rand(4, generator=tg)
    restored = torch.Generator()
    restored.set_state(load_checkpoint(path).tensors[ck.RNG_PREFIX + "torch"])
    assert torch.equal(torch.rand(4, generator=restored), expected)


# ---- config and benchmark ---------------------------------------------------------------------


@pytest.mark.parametrize("change, where", [
    ({"epochs": 0}, "fhat.epochs"), ({"batch_size": 0}, "fhat.batch_size"), ({"law": "rmsprop"}, "fhat.law"),
    ({"rate": -1.0}, "fhat.rate"), ({"bound": 0.0}, "fhat.bound"), ({"validation_fraction": 1.0}, "fhat.validation"),
    ({"stride": 0}, "fhat.stride"), ({"network": NetworkConfig(width=0)}, "fhat.network"),
    ({"network": NetworkConfig(mode="both")}, "fhat.network.mode"),
])
def test_config_errors_are_one_line(change, where):
    with pytest.raises(ConfigError) as e:
        replace(FHatTrainConfig(), **change).validate()
    _one_line(e, where)


def test_config_round_trips_and_refuses_unknown_keys():
    cfg = FHatTrainConfig(law="sign", network=SMALL)
    from warp_dmpc.core.config import to_dict
    assert from_dict(FHatTrainConfig, to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="lr: unknown key"):
        from_dict(FHatTrainConfig, {"lr": 1.0})


def test_bench_train_reports_throughput():
    before = torch.get_num_threads()
    r = bench_train(n=2, batch_size=128, transitions=1024, epochs=1, network=SMALL, threads=1)
    assert r["transitions"] == 1024 and r["transitions_per_s"] > 0 and r["parameters"] > 0
    assert r["torch_threads"] == 1 and torch.get_num_threads() == before


# ---- the command line ------------------------------------------------------------------------

def _train_cli(*args):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "train", *args], capture_output=True, text=True)


@pytest.mark.slow
def test_dmpc_train_end_to_end_and_its_bad_input(dataset_w, tmp_path):
    """The CLI trains, writes the checkpoint, CSV and figures; then bad input gives one line,
    exit 2, and the checkpoint already written survives."""
    url = str(dataset_w.url)
    out = tmp_path / "run"
    proc = _train_cli(url, "--out", str(out), "--epochs", "2", "--no-constants", "--value-rounds", "0")
    assert proc.returncode == 0, proc.stderr
    assert "validation MAE" in proc.stdout
    for name in ("fhat.ckpt/meta.json", "fhat.ckpt/weights.pt", "metrics_fhat.csv", "fig3_validation_mae.png",
                 "fig4_training_loss.png"):
        assert (out / name).exists(), name
    before = (out / "fhat.ckpt" / "weights.pt").read_bytes()
    for args, message in ((("/nonexistent/data.zarr", "--out", str(tmp_path / "x")), "no dataset at"),
                          ((url, "--out", str(out), "--epochs", "2"), "exists"),
                          ((url, "--out", str(out), "--law", "bogus", "--overwrite"), "law"),
                          ((url, "--out", str(out), "--resume", "--overwrite"), "exclude each other")):
        proc = _train_cli(*args)
        lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], (args, proc.stderr)
    assert (out / "fhat.ckpt" / "weights.pt").read_bytes() == before


@pytest.mark.slow
def test_a_dataset_names_its_robot_by_the_mjcf_it_carries(tmp_path):
    """A dataset made from a user's MJCF trains after the file is gone (the robot is the MJCF the
    dataset carries); a robot name edited to a path never opens that path, and text that does not
    match its hash is refused: each a one-line error, exit 2."""
    import zarr

    from warp_dmpc.robots import MODELS_DIR

    arm = tmp_path / "my_arm.xml"
    shutil.copy(MODELS_DIR / "planar2.xml", arm)
    data = tmp_path / "mine.zarr"
    generate(GenerateConfig(robot=str(arm), scenarios="a", episodes=2, max_duration=0.3), data)
    arm.unlink()
    proc = _train_cli(str(data), "--out", str(tmp_path / "run"), "--epochs", "1", "--no-constants", "--value-rounds", "0")
    assert proc.returncode == 0, proc.stderr
    assert load_checkpoint(tmp_path / "run" / "fhat.ckpt").meta["robot"] == "my_arm"
    group = zarr.open_group(str(data), mode="r+")
    for robot, mjcf, message in (("/etc/hostname", None, "is not a plain name"),
                                 ("my_arm", "<mujoco/>", "does not match its hash")):
        group.attrs["robot"] = robot
        if mjcf is not None:
            group.attrs["mjcf"] = mjcf
        proc = _train_cli(str(data), "--out", str(tmp_path / "x"), "--epochs", "1", "--no-constants",
                          "--value-rounds", "0")
        lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], proc.stderr


@pytest.mark.slow
def test_value_training_resumes_to_the_same_bits(dataset_a, dyn, tmp_path):
    """Algorithm 1 in `dmpc train`: 1 round then resumed to 2 equals 2 rounds straight, every
    tensor (networks, Adam, replay buffer, metrics) bitwise."""
    from dataclasses import replace as change

    from warp_dmpc.learn.train import ValueTrainConfig, train_value

    cfg = ValueTrainConfig(rounds=2, fit_steps=10, starts=2, eval_starts=1, replans=5, horizon=5)
    straight = train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "a")
    train_value(dataset_a, dyn, change(cfg, rounds=1), out_dir=tmp_path / "b")
    resumed = train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "b", resume=True)
    assert straight["eval_error_rad"] == resumed["eval_error_rad"] and len(straight["eval_error_rad"]) == 3
    a, b = (ck.load_checkpoint(p / "vhat.ckpt", expect_kind="vhat") for p in (tmp_path / "a", tmp_path / "b"))
    assert set(a.tensors) == set(b.tensors) and any(k.startswith("buffer/") for k in a.tensors)
    assert all(torch.equal(a.tensors[k], b.tensors[k]) for k in a.tensors)
    assert (tmp_path / "a" / "fig_value.png").exists() and (tmp_path / "a" / "metrics_vhat.csv").exists()
    with pytest.raises(ck.CheckpointError, match="already exists"):
        train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "a")
    # the tube it learned in (the deep MPC's default without one) is recorded, and a resume in another refused
    assert a.meta["config"]["tube"] == {"rho": 0.1, "w_bar": 0.05}
    with pytest.raises(ConfigError, match="another tube"):
        train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "b", resume=True, tube=(0.1, 0.0855))
    # in the tube f_hat's checkpoint stored (dmpc train passes it): the planner V_hat learns is tightened by it
    tubed = train_value(dataset_a, dyn, change(cfg, rounds=1), out_dir=tmp_path / "c", tube=(0.1, 0.0855))
    assert tubed["learner"].cost.w_bar == 0.0855 and tubed["learner"].mpc.cost_config.w_bar == 0.0855
    assert ck.load_checkpoint(tmp_path / "c" / "vhat.ckpt").meta["config"]["tube"] == {"rho": 0.1, "w_bar": 0.0855}


@pytest.mark.slow
@pytest.mark.parametrize("killed_after_save", [1, 2, 3])
def test_value_training_killed_after_any_save_resumes_to_the_same_bits(dataset_a, dyn, tmp_path, monkeypatch,
                                                                      killed_after_save):
    """A kill right after the k-th checkpoint save (k = 1: the round-0 save, after the dataset's
    plans and the baseline; k = 2: after round 1; k = 3: after the last, before the CSV and the
    figure), then a resume, equals the uninterrupted run:
    every tensor bitwise, the same error per round, and a metrics CSV with one row per round."""
    import warp_dmpc.learn.train as train
    from warp_dmpc.learn.train import ValueTrainConfig, train_value

    cfg = ValueTrainConfig(rounds=2, fit_steps=10, starts=2, eval_starts=1, replans=5, horizon=5)
    straight = train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "a")
    saves, original = [], ck.save_checkpoint

    def save_then_die(*args, **kwargs):
        result = original(*args, **kwargs)
        saves.append(args[0])
        if len(saves) == killed_after_save:
            raise KeyboardInterrupt  # as a SIGINT between the rename and the next round
        return result

    monkeypatch.setattr(train.ck, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "b")
    monkeypatch.setattr(train.ck, "save_checkpoint", original)
    resumed = train_value(dataset_a, dyn, cfg, out_dir=tmp_path / "b", resume=True)
    assert resumed["eval_error_rad"] == straight["eval_error_rad"] and len(straight["eval_error_rad"]) == 3
    a, b = (ck.load_checkpoint(p / "vhat.ckpt", expect_kind="vhat") for p in (tmp_path / "a", tmp_path / "b"))
    assert set(a.tensors) == set(b.tensors) and all(torch.equal(a.tensors[k], b.tensors[k]) for k in a.tensors)
    assert a.meta["progress"] == b.meta["progress"]
    rows = (tmp_path / "b" / "metrics_vhat.csv").read_text().splitlines()
    assert rows == (tmp_path / "a" / "metrics_vhat.csv").read_text().splitlines() and len(rows) == 4


def test_the_tube_comes_from_the_inner_loops_closed_loop(dataset_w, dyn):
    """The cascade's tube (`dmpc train` stores it): the adaptive inner loop on the dataset's own
    scenario (recorded in its attributes), its deviation from the reference every stage; w_bar is
    their 99 % quantile in P over 1 + rho, rho the tube design's 0.1. The dataset's episodes, under
    computed torque with exploration, stray far further from their reference: they would not do."""
    from warp_dmpc.jobs.tube import closed_loop_deviations, dataset_scenarios
    from warp_dmpc.planning.constants import TUBE_QUANTILE, TUBE_RHO, metric_weights, tube_w_bar
    from warp_dmpc.planning.cost import p_norm

    (scenario,) = dataset_scenarios(dataset_w)
    assert scenario.name == "w" and scenario.duration == 1.0
    (deviations,) = closed_loop_deviations(dyn, [scenario], hold=10)
    assert deviations.shape == (100, 2 * dyn.n)
    metric = metric_weights(20.0)
    d = p_norm(deviations, metric)
    c = constants_from_dataset(dataset_w, dyn, 20.0, 20.0, 0.01, 10, tube=deviations, quantile=TUBE_QUANTILE)
    assert c.rho == TUBE_RHO and c.w_bar == pytest.approx(np.quantile(d, 0.99) / 1.1, rel=1e-12)
    assert c.w_bar < 0.05 and c.alpha > 0
    e = dataset_w.episode(dataset_w.done_episodes()[1], ["q", "qd", "q_ref", "qd_ref"])
    recorded = np.concatenate([e["q"] - e["q_ref"], e["qd"] - e["qd_ref"]], axis=1).astype(np.float64)
    assert np.quantile(p_norm(recorded, metric), 0.99) > 3 * np.quantile(d, 0.99)
    # one array per scenario: the tube holds under each, the largest of their quantiles, where
    # pooled the calm stages would dilute the rough ones below the rough scenario's own quantile
    rough = 3.0 * deviations
    w_each, info = tube_w_bar([deviations, rough], *metric)
    assert w_each == pytest.approx(3.0 * c.w_bar, rel=1e-12) and info["group_quantiles"][1] == max(info["group_quantiles"])
    assert tube_w_bar(np.concatenate([deviations, rough]), *metric)[0] < 0.9 * w_each
    # the quantile's bounds, in one line
    with pytest.raises(ConfigError, match=r"w_bar.quantile: must be in \(0, 1\]"):
        tube_w_bar(deviations, *metric[:2], quantile=0.0)


def test_the_tube_is_measured_on_every_scenario_where_the_arm_has_the_torque(monkeypatch):
    """`dataset_tube` runs the inner loop on each of the dataset's scenarios, the constraint ones
    too (their limits are the controllers', and the plant follows the reference past them under
    their disturbance: i's noise sets the UR5e's tube). A scenario whose inner loop saturates in
    more than 1 % of its steps is left out (h's torque budget; the Panda's f: 7 %, whose 0.92
    P-norm deviation made w_bar 0.36), and says why; with every scenario saturating, all are kept."""
    from types import SimpleNamespace

    import warp_dmpc.jobs.tube as tube
    from warp_dmpc.core.config import to_dict
    from warp_dmpc.robots.model import as_robot
    from warp_dmpc.sim.scenarios import load_scenarios

    robot = as_robot("planar2")
    seen, saturation = [], {"a": 0.0, "b": 0.07, "g": 0.0, "h": 0.3, "i": 0.0}
    monkeypatch.setattr(tube, "scenario_deviations", lambda dyn, s, hold, **k: (
        seen.append((s.name, hold)) or np.full((2, 4), len(seen)), saturation[s.name]))
    names = "a,b,g,h,i"
    data = SimpleNamespace(url=names, attrs={"dt_ctrl": 0.001, "config": {
        "scenarios": [to_dict(s) for s in load_scenarios(names, robot)]}})
    result = tube.dataset_tube(data, None, 0.01)
    assert seen == [(name, 10) for name in names.split(",")] and result.scenarios == ("a", "g", "i")
    for deviation, value in zip(result.deviations, (1, 3, 5)):  # each scenario's own, in order
        np.testing.assert_array_equal(deviation, np.full((2, 4), value))
    assert result.saturated == {"b": 0.07, "h": 0.3}
    assert result.left_out() == {"b": "the inner loop saturated in 7.0% of its steps",
                                 "h": "the inner loop saturated in 30.0% of its steps"}
    saturation.update(a=0.5, g=0.5, i=0.5)  # every scenario saturating: the tube is measured on them all
    assert tube.dataset_tube(data, None, 0.01).scenarios == tuple(names.split(","))


def test_the_tube_counts_saturation_at_the_torque_the_controller_was_given(cpu_dynamics):
    """h's torque budget narrows the arm's limit: following its reference, the inner loop saturates
    at the budget (so h is left out of the tube) though never at the arm's own limits."""
    from warp_dmpc.jobs.tube import scenario_deviations
    from warp_dmpc.sim.scenarios import builtin_scenarios

    planar = cpu_dynamics["planar2"]
    h = builtin_scenarios(planar.robot, ["h"])["h"]
    _, at_budget = scenario_deviations(planar, h, 10)  # the payload, picked at 2 s, needs more than the budget
    _, at_arm = scenario_deviations(planar, replace(h, joint_limits=()), 10)
    assert at_budget > 0.05 and at_arm == 0.0


def test_training_refuses_what_validate_rejects(tmp_path, dyn):
    """One reader, one set of checks: a status code validate rejects (and the first of its
    problems) refuses f_hat's training, the constants and V_hat's, before any work."""
    import zarr

    from warp_dmpc.learn.train import ValueTrainConfig, train_value

    path = tmp_path / "d.zarr"
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.2), path)
    zarr.open_group(str(path), mode="r+")["meta/status"][1] = 7
    with open_dataset(path) as ds:
        assert any("unknown codes [7]" in p for p in ds.validate())
        for run in (lambda: train_fhat(ds, dyn, FHatTrainConfig(epochs=1, network=SMALL), tmp_path / "f"),
                    lambda: constants_from_dataset(ds, dyn, 20.0, 20.0, 0.01, 10),
                    lambda: train_value(ds, dyn, ValueTrainConfig(rounds=1), out_dir=tmp_path / "v")):
            with pytest.raises(DatasetError) as e:
                run()
            _one_line(e, "not a valid dataset", "unknown codes [7]")
    assert not (tmp_path / "f").exists() and not (tmp_path / "v").exists()
