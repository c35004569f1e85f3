"""Scenarios, episodes and `dmpc generate`: physics sanity, determinism, resume, workers, bad input."""

import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from warp_dmpc.cli import app
from warp_dmpc.control.computed_torque import ComputedTorqueConfig
from warp_dmpc.core.config import ConfigError, dumps_toml
from warp_dmpc.core.errors import UnknownLinkError
from warp_dmpc.datasets import DONE, PENDING, open_dataset
from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.sim.disturbances import Uncertainty, WrenchDisturbance
from warp_dmpc.sim.episode import EpisodeSpec, run_episode
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.scenarios import (
    NO_RANDOMIZATION,
    Randomization,
    builtin_scenarios,
    load_scenarios,
    scenarios_to_toml_data,
)

runner = CliRunner()


@pytest.fixture(scope="module")
def ur5e_scenarios(robots):
    return builtin_scenarios(robots["ur5e"])


def _episode(robots, cpu_dynamics, scenario, duration=1.0, exploration=0.0):
    r = robots["ur5e"]
    scenario = replace(scenario, duration=duration)
    ref = joint_reference(r, scenario.path, scenario.duration, 0.001)
    return run_episode(r, cpu_dynamics["ur5e"], ref, EpisodeSpec(scenario, 7, 0.001, ComputedTorqueConfig(exploration=exploration)))


def test_six_scenarios_on_every_shipped_robot(robots):
    for name, robot in robots.items():
        scenarios = builtin_scenarios(robot)
        assert sorted(scenarios) == list("abcdef"), name
        for s in scenarios.values():
            s.validate()
            s.check_links(robot)
            for d in s.disturbances:
                assert d.link == "*" or d.link in robot.link_names


@pytest.mark.slow
def test_nominal_plant_leaves_no_mismatch(robots, cpu_dynamics, ur5e_scenarios):
    """Without uncertainty or wrenches the plant is the nominal model: MuJoCo's qacc satisfies
    the Warp inverse dynamics exactly, and computed torque tracks the reference."""
    rec = _episode(robots, cpu_dynamics, replace(ur5e_scenarios["a"], disturbances=(), uncertainty=Uncertainty()))
    assert np.abs(rec["tau_mismatch"]).max() < 1e-8
    assert np.abs(rec["q"] - rec["q_ref"]).max() < 1e-4
    np.testing.assert_allclose(rec["tau_applied"], rec["tau"])


@pytest.mark.slow
def test_mismatch_of_a_pure_wrench_is_its_generalised_torque(robots, cpu_dynamics, ur5e_scenarios):
    s = replace(ur5e_scenarios["a"], uncertainty=Uncertainty(),
                disturbances=(WrenchDisturbance("forearm_link", "step", force=(0, 10, -40), start=0.3),))
    rec = _episode(robots, cpu_dynamics, s)
    assert np.abs(rec["tau_ext"][:300]).max() == 0  # the step starts at t = 0.3 s: sample 300
    assert np.abs(rec["tau_ext"][300:, :2]).min() > 0  # joints beyond the forearm feel nothing
    assert np.all(rec["tau_ext"][:, 3:] == 0)
    np.testing.assert_allclose(rec["tau_mismatch"], rec["tau_ext"], atol=1e-8)
    assert np.all(rec["wrench"][300:, 2, 2] == -40.0) and np.all(rec["wrench"][:300] == 0)


@pytest.mark.slow
def test_payload_and_gain_error_show_up_in_the_mismatch(robots, cpu_dynamics, ur5e_scenarios):
    s = replace(ur5e_scenarios["a"], disturbances=(), uncertainty=Uncertainty(actuator_gain_error=-0.1, payload_mass=2.0))
    rec = _episode(robots, cpu_dynamics, s)
    np.testing.assert_allclose(rec["tau_applied"], 0.9 * rec["tau"])
    assert np.all(rec["payload_mass"] == 2.0)
    assert np.abs(rec["tau_mismatch"]).max() > 1.0  # 2 kg at the flange: newtons, not round-off


def test_randomization_is_seeded_and_bounded(ur5e_scenarios):
    """Every factor of `Randomization` over 200 seeds: the wrench magnitude (one draw per wrench,
    on its force and its torque alike), the onset jitter (each start, a finite end moved with its
    start, each payload change), the payload (the mass at t = 0 and every change alike), the link
    masses, the damping (both on top of the scenario's own) and the actuator gain error (added to
    the scenario's); each stays in its range and spreads over it (the extremes of 200 uniform draws
    within 10% of the range's ends: each misses with probability 0.9^200 < 1e-9; measured within
    1.6%); nothing else moves."""
    base = ur5e_scenarios["d"]  # a ramp force from 1.5 s and a 2 kg payload from 3 s
    # and a second wrench, with a torque and an end; a payload at t = 0; link, damping and gain errors
    pulse = WrenchDisturbance("wrist_1_link", "step", force=(0, 4.0, 0), torque=(1.0, 0, -2.0), start=2.0, end=2.5)
    s = replace(base, disturbances=base.disturbances + (pulse,), uncertainty=replace(
        base.uncertainty, payload_mass=1.5, link_mass_scale=1.1, damping_scale=2.0, actuator_gain_error=0.05))
    assert NO_RANDOMIZATION.apply(s, np.random.default_rng(1)) == s
    rnd = Randomization()
    a, b = (rnd.apply(s, np.random.default_rng(k)) for k in (1, 1))
    assert a == b and rnd.apply(s, np.random.default_rng(2)) != a
    drawn = {name: [] for name in ("magnitude 0", "magnitude 1", "jitter 0", "jitter 1", "jitter change", "payload",
                                   "link_mass", "damping", "gain_error")}
    for seed in range(200):
        c = rnd.apply(s, np.random.default_rng(seed))
        assert (c.name, c.duration, c.path, c.description) == (s.name, s.duration, s.path, s.description)
        for i, (d, dc) in enumerate(zip(s.disturbances, c.disturbances)):
            axis = np.flatnonzero(d.force)[0]
            k = dc.force[axis] / d.force[axis]
            np.testing.assert_allclose(dc.force, k * np.array(d.force), rtol=1e-12)
            np.testing.assert_allclose(dc.torque, k * np.array(d.torque), rtol=1e-12)
            assert replace(dc, force=d.force, torque=d.torque, start=d.start, end=d.end) == d
            drawn[f"magnitude {i}"].append(k)
            drawn[f"jitter {i}"].append(dc.start - d.start)
        assert c.disturbances[0].end == np.inf  # an open-ended wrench stays so
        assert c.disturbances[1].end - c.disturbances[1].start == pytest.approx(0.5, abs=1e-12)
        u, uc = s.uncertainty, c.uncertainty
        p = uc.payload_mass / u.payload_mass
        (change,) = uc.payload_changes
        assert change.mass == pytest.approx(p * u.payload_changes[0].mass, rel=1e-12)
        drawn["jitter change"].append(change.time - u.payload_changes[0].time)
        drawn["payload"].append(p)
        drawn["link_mass"].append(uc.link_mass_scale / u.link_mass_scale)
        drawn["damping"].append(uc.damping_scale / u.damping_scale)
        drawn["gain_error"].append(uc.actuator_gain_error - u.actuator_gain_error)
        assert replace(uc, payload_mass=u.payload_mass, payload_changes=u.payload_changes,
                       link_mass_scale=u.link_mass_scale, damping_scale=u.damping_scale,
                       actuator_gain_error=u.actuator_gain_error) == u
    j, g = rnd.onset_jitter, rnd.gain_error
    ranges = {"magnitude 0": rnd.magnitude, "magnitude 1": rnd.magnitude, "jitter 0": (-j, j), "jitter 1": (-j, j),
              "jitter change": (-j, j), "payload": rnd.payload, "link_mass": rnd.link_mass, "damping": rnd.damping,
              "gain_error": (-g, g)}
    for name, (lo, hi) in ranges.items():
        values, margin = np.array(drawn[name]), 0.1 * (hi - lo)
        assert lo - 1e-12 <= values.min() <= lo + margin and hi - margin <= values.max() <= hi + 1e-12, \
            (name, values.min(), values.max())
    # independent draws: the two wrenches' magnitudes do not move together (measured r = -0.006)
    assert abs(np.corrcoef(drawn["magnitude 0"], drawn["magnitude 1"])[0, 1]) < 0.3


def test_scenarios_round_trip_through_a_toml_file(tmp_path, robots, ur5e_scenarios):
    path = tmp_path / "mine.toml"
    path.write_text(dumps_toml(scenarios_to_toml_data([ur5e_scenarios["b"], ur5e_scenarios["e"]])))
    loaded = load_scenarios(str(path), robots["ur5e"])
    assert loaded == [ur5e_scenarios["b"], ur5e_scenarios["e"]]


@pytest.mark.parametrize(
    "text, error, message",
    [
        ('[[scenario]]\nname = "x"\nduration = -1.0\npath = { kind = "circle" }\n', ConfigError, "duration: must be positive"),
        ('[[scenario]]\nname = "x"\nduration = 2.0\npath = { kind = "circle" }\n'
         'disturbances = [ { link = "elbow", force = [0, 0, 1] } ]\n', UnknownLinkError, "unknown link 'elbow'"),
        ('[[scenario]]\nname = "x"\nduration = 2.0\npath = { kind = "circle" }\n'
         'disturbances = [ { link = "forearm_link", profile = "ramp", ramp_time = 0 } ]\n', ConfigError, "ramp_time: must be positive"),
        ('[[scenario]]\nname = "x"\nduration = 2.0\npath = { kind = "circle" }\nspeed = 3\n', ConfigError, "speed: unknown key"),
        ('[[scenario]]\nname = "x"\nduration = 2.0\n', ConfigError, "path: missing"),
        ("not toml [", ConfigError, "not valid TOML"),
    ],
)
def test_bad_scenario_files(tmp_path, robots, text, error, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(error, match=message):
        load_scenarios(str(path), robots["ur5e"])


def test_unknown_builtin_scenario(robots):
    with pytest.raises(ConfigError, match="unknown scenario 'z'"):
        load_scenarios("a,z", robots["ur5e"])


SMALL = GenerateConfig(scenarios="a,f", episodes=2, max_duration=1.5, seed=5)  # f's noise starts at ~1 s


def _arrays(url):
    with open_dataset(url) as ds:
        return {name: ds.array(name)[:] for name in ds.fields}, ds.status.copy()


@pytest.mark.slow
def test_generate_is_deterministic_and_valid(tmp_path):
    generate(SMALL, tmp_path / "one.zarr")
    generate(SMALL, tmp_path / "two.zarr")
    a, status = _arrays(tmp_path / "one.zarr")
    b, _ = _arrays(tmp_path / "two.zarr")
    assert np.all(status == DONE)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    with open_dataset(tmp_path / "one.zarr") as ds:
        assert ds.validate() == []
        assert list(ds.scenarios) == ["a", "a", "f", "f"]
        x, u, x_next, d = ds.transitions()[0]
        assert x.shape == (12,) and u.shape == (6,) and d.shape == (6,)
    # episode 3 is a random variation of f, episode 2 the nominal one: their wrenches differ
    f_nominal, f_random = a["wrench"][3000:4500], a["wrench"][4500:6000]
    assert np.abs(f_nominal).max() > 0 and not np.array_equal(f_nominal, f_random)


@pytest.mark.slow
def test_two_workers_write_the_same_dataset(tmp_path):
    generate(SMALL, tmp_path / "serial.zarr")
    generate(SMALL, tmp_path / "parallel.zarr", workers=2)
    a, _ = _arrays(tmp_path / "serial.zarr")
    b, status = _arrays(tmp_path / "parallel.zarr")
    assert np.all(status == DONE)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.slow
def test_half_written_episode_is_redone_on_resume(tmp_path):
    generate(SMALL, tmp_path / "ref.zarr")
    out = tmp_path / "broken.zarr"
    generate(SMALL, out)
    import zarr

    group = zarr.open_group(str(out), mode="r+")
    group["data/q"][1500:3000] = np.nan  # episode 1 half rewritten, then the writer died
    group["meta/status"][1] = PENDING
    summary = generate(SMALL, out, resume=True)
    assert summary["ran"] == 1
    a, _ = _arrays(tmp_path / "ref.zarr")
    b, status = _arrays(out)
    assert np.all(status == DONE)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def _cli(*args):
    return [sys.executable, "-m", "warp_dmpc.cli", "generate", *args]


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
@pytest.mark.slow
def test_interrupted_generate_resumes_to_the_same_arrays(tmp_path, sig):
    args = ["--scenarios", "a", "--episodes", "10", "--max-duration", "6", "--seed", "9"]
    subprocess.run(_cli("--out", str(tmp_path / "clean.zarr"), *args), check=True, capture_output=True)
    out = tmp_path / "cut.zarr"
    proc = subprocess.Popen(_cli("--out", str(out), *args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    done = 0
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if (out / "zarr.json").exists():
            try:
                with open_dataset(out) as ds:
                    done = int((ds.status == DONE).sum())
            except Exception:
                done = 0
            if done >= 2:
                proc.send_signal(sig)
                break
        time.sleep(0.02)
    rc = proc.wait(60)
    stderr = proc.stderr.read().decode()
    assert 2 <= done < 10, "the run ended before it could be interrupted"
    if sig == signal.SIGINT:
        assert rc == 130 and "rerun the same command with --resume" in stderr
    _, status = _arrays(out)
    assert (status == DONE).sum() < 10
    refused = subprocess.run(_cli("--out", str(out), *args), capture_output=True, text=True)
    assert refused.returncode == 2 and "error:" in refused.stderr
    subprocess.run(_cli("--out", str(out), *args, "--resume"), check=True, capture_output=True)
    a, _ = _arrays(tmp_path / "clean.zarr")
    b, status = _arrays(out)
    assert np.all(status == DONE)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.slow
def test_generate_on_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'warp-dmpc[ray]'")
    import ray

    config = replace(SMALL, episodes=1)
    generate(config, tmp_path / "serial.zarr")
    try:
        generate(config, tmp_path / "ray.zarr", ray_address="local")
    finally:
        ray.shutdown()
    a, _ = _arrays(tmp_path / "serial.zarr")
    b, status = _arrays(tmp_path / "ray.zarr")
    assert np.all(status == DONE)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenarios", "q"], "unknown scenario 'q'"),
        (["--robot", "ur10"], "unknown robot 'ur10'"),
        (["--episodes", "0"], "episodes: must be at least 1"),
        (["--max-duration", "-1"], "max_duration: must be positive"),
        (["--exploration", "-0.5"], "exploration: must be >= 0"),
        (["--resume", "--overwrite"], "exclude each other"),
    ],
)
def test_generate_bad_input(tmp_path, args, message):
    result = runner.invoke(app, ["generate", "--out", str(tmp_path / "new" / "x.zarr"), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not (tmp_path / "new").exists()  # nothing created, not even the folder


@pytest.mark.slow
def test_a_diverging_episode_is_marked_failed_and_the_rest_go_on(tmp_path):
    path = tmp_path / "blowup.toml"
    path.write_text(
        '[[scenario]]\nname = "boom"\nduration = 0.5\npath = { kind = "line", plane = "xz", length = 0.1, period = 2.0 }\n'
        'disturbances = [ { link = "wrist_3_link", force = [1e12, 0, 0], start = 0.2 } ]\n'
        '[[scenario]]\nname = "calm"\nduration = 0.5\npath = { kind = "line", plane = "xz", length = 0.1, period = 2.0 }\n'
    )
    out = tmp_path / "d.zarr"
    result = runner.invoke(app, ["generate", "--out", str(out), "--scenarios", str(path), "--episodes", "1"])
    assert result.exit_code == 1 and "episode 0 failed: the simulation diverged at t = 0.2" in result.output
    with open_dataset(out) as ds:
        assert list(ds.status) == [2, DONE] and ds.validate() != []


def test_bad_dt_ctrl_is_refused_before_anything_is_written(tmp_path):
    config = tmp_path / "g.toml"
    config.write_text("dt_ctrl = 0.0015\n")
    out = tmp_path / "new" / "x.zarr"
    result = runner.invoke(app, ["generate", "--config", str(config), "--out", str(out)])
    assert result.exit_code == 2 and "not a positive multiple of the plant step" in result.output
    assert not (tmp_path / "new").exists()


@pytest.mark.slow
def test_seeds_follow_the_scenario_name_not_its_position(tmp_path):
    one = replace(SMALL, scenarios="f", episodes=2)
    generate(one, tmp_path / "f.zarr")
    generate(SMALL, tmp_path / "af.zarr")
    f, _ = _arrays(tmp_path / "f.zarr")
    af, _ = _arrays(tmp_path / "af.zarr")
    np.testing.assert_array_equal(f["q"], af["q"][3000:])


@pytest.mark.slow
def test_generate_refuses_an_existing_dataset_and_keeps_it(tmp_path):
    out = tmp_path / "d.zarr"
    generate(SMALL, out)
    before, _ = _arrays(out)
    result = runner.invoke(app, ["generate", "--out", str(out), "--scenarios", "a", "--episodes", "1", "--max-duration", "0.5"])
    assert result.exit_code == 2 and "error:" in result.output
    after, _ = _arrays(out)
    for name in before:
        np.testing.assert_array_equal(before[name], after[name])
    # resuming with another config is refused too, naming the hashes
    result = runner.invoke(app, ["generate", "--out", str(out), "--scenarios", "a", "--episodes", "1", "--resume"])
    assert result.exit_code == 2 and "config" in result.output


def test_an_interrupted_overwrite_keeps_the_old_dataset_and_resume_finishes_it(tmp_path):
    """--overwrite builds the new dataset beside the old one and swaps it in at the end: stopped
    after one of its episodes, the old dataset is whole and untouched; --resume then finishes the
    new one and swaps it in, bit for bit an uninterrupted run's, leaving nothing hidden behind."""
    old = GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.2, seed=1)
    new = replace(old, seed=2)
    out = tmp_path / "d.zarr"
    generate(old, out)
    before, _ = _arrays(out)

    def stop(index):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(new, out, overwrite=True, on_done=stop)
    kept, status = _arrays(out)
    assert np.all(status == DONE)
    for name in before:
        np.testing.assert_array_equal(kept[name], before[name], err_msg=name)
    with open_dataset(out) as ds:
        assert ds.attrs["config"]["generate"]["seed"] == 1
    assert generate(new, out, resume=True)["ran"] == 1  # the interrupted overwrite's other episode
    generate(new, tmp_path / "clean.zarr")
    after, status = _arrays(out)
    clean, _ = _arrays(tmp_path / "clean.zarr")
    assert np.all(status == DONE)
    for name in clean:
        np.testing.assert_array_equal(after[name], clean[name], err_msg=name)
    # no staging folder or old dataset left (only the writer locks, which stay by design)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")) == ["clean.zarr", "d.zarr"]


def _children(pid: int) -> list[int]:
    """The pids whose parent is `pid` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _cmdline(pid: int) -> str:
    """A process's command line; "" for one that ended since it was listed."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_an_interrupt_with_workers_reports_the_episodes_the_dataset_holds(tmp_path):
    """Ctrl-C of `generate --workers 2`: the running episodes finish and are written, and the message
    counts what the dataset holds (it said "0 of 24" with 4 done)."""
    out = tmp_path / "d.zarr"
    proc = subprocess.Popen(_cli("--out", str(out), "--robot", "planar2", "--scenarios", "a", "--episodes", "12",
                                 "--max-duration", "3", "--workers", "2"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline, done = time.time() + 120, 0
    while time.time() < deadline and proc.poll() is None and done < 2:
        try:
            with open_dataset(out) as ds:
                done = int((ds.status == DONE).sum())
        except Exception:
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stderr = proc.communicate(timeout=120)[1]
    with open_dataset(out) as ds:
        held = int((ds.status == DONE).sum())
    assert proc.returncode == 130 and 2 <= held < 12, stderr
    assert f"interrupted after {held} of 12 episodes" in stderr


@pytest.mark.slow
def test_workers_die_with_a_killed_generate_and_a_second_writer_is_refused(tmp_path):
    """SIGKILL of `generate --workers 2` once its workers have written an episode: they die with it
    (none writes on); a generate of the dataset while its writer lock is held (as a run still going
    holds it) is refused in one line (exit 2); then a resume finishes it."""
    from warp_dmpc.jobs.generate import writer_lock

    out, episodes = tmp_path / "d.zarr", 12
    args = ["--out", str(out), "--robot", "planar2", "--scenarios", "a", "--episodes", str(episodes),
            "--max-duration", "4"]
    proc = subprocess.Popen(_cli(*args, "--workers", "2"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, workers, done = time.time() + 120, [], 0
    while time.time() < deadline and proc.poll() is None and (len(workers) < 2 or done < 1):
        workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
        try:
            with open_dataset(out) as ds:
                done = int((ds.status == DONE).sum())
        except Exception:
            pass
        time.sleep(0.05)
    assert proc.poll() is None and len(workers) == 2 and done >= 1, "the run ended before its workers ran"
    proc.kill()
    proc.wait(30)
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)
    with open_dataset(out) as ds:
        done = int((ds.status == DONE).sum())
    time.sleep(1.0)
    with open_dataset(out) as ds:
        assert int((ds.status == DONE).sum()) == done < episodes  # nothing wrote on after the kill
    with writer_lock(out):
        beside = subprocess.run(_cli(*args, "--resume"), capture_output=True, text=True)
    assert beside.returncode == 2 and "is being written by another dmpc generate" in beside.stderr
    assert len(beside.stderr.strip().splitlines()) == 1
    summary = generate(GenerateConfig(robot="planar2", scenarios="a", episodes=episodes, max_duration=4.0), out,
                       resume=True)
    assert summary["ran"] == episodes - done


@pytest.mark.slow
def test_generate_with_the_adaptive_controller(tmp_path):
    out = tmp_path / "adaptive.zarr"
    result = runner.invoke(app, ["generate", "--out", str(out), "--scenarios", "a", "--episodes", "1",
                                 "--max-duration", "3", "--controller", "adaptive"])
    assert result.exit_code == 0, result.output
    with open_dataset(out) as ds:
        assert "lam" in ds.attrs["config"]["generate"]["controller"]
        ep = ds.episode(0)
    error = np.linalg.norm(ep["flange_pos"] - ep["flange_ref"], axis=1)
    assert error[2500:].max() < 1e-3  # adapted to the forearm force that starts at 2 s
    bad = runner.invoke(app, ["generate", "--out", str(tmp_path / "x.zarr"), "--controller", "pid"])
    assert bad.exit_code == 2 and "unknown controller 'pid'" in bad.output


@pytest.mark.slow
def test_dataset_cli_info_validate_pack(tmp_path):
    out = tmp_path / "d.zarr"
    generate(SMALL, out)
    assert runner.invoke(app, ["dataset", "validate", str(out)]).exit_code == 0
    info = runner.invoke(app, ["dataset", "info", str(out), "--json", str(tmp_path / "info.json")])
    assert info.exit_code == 0 and "ur5e" in info.output
    packed = tmp_path / "d.zarr.zip"
    assert runner.invoke(app, ["dataset", "pack", str(out), str(packed)]).exit_code == 0
    assert runner.invoke(app, ["dataset", "validate", str(packed)]).exit_code == 0
    bad = runner.invoke(app, ["dataset", "validate", str(tmp_path / "nothing.zarr")])
    assert bad.exit_code == 2 and "error:" in bad.output
