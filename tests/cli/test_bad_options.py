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
    # sizes that cannot fit: refused with the estimate before any work, not a MemoryError after minutes
    (["check", "planar2", "--samples", "1000000000"], "--samples: 1,000,000,000 samples need about"),
    (["bench", "dynamics", "--robot", "planar2", "--horizon", "1000000000"], "--horizon: rollouts of 256 x"),
    (["bench", "train", "--n", "100000"], "--n: 16,384 transitions of a 100,000-joint arm need about"),
    # the wall-clock loop's timing (issue 16)
    (["evaluate", "--robot", "planar2", "--realtime", "--jitter", "-0.001", "--out", "{out}"], "timing.jitter: must be >= 0"),
    (["evaluate", "--robot", "planar2", "--realtime", "--actuator-latency", "0.5", "--out", "{out}"],
     "timing.actuator_latency: 0.5 s is not shorter than the plan (0.3 s)"),
    (["evaluate", "--robot", "planar2", "--period", "0.0015", "--out", "{out}"], "period: 0.0015 s is not a multiple of the plant step"),
    (["evaluate", "--robot", "planar2", "--period", "0.003", "--out", "{out}"], "dt_mpc: 0.01 s is not a multiple of the control period"),
    (["evaluate", "--robot", "planar2", "--jitter", "0.0002", "--out", "{out}"], "act on the wall clock: give --realtime"),
    (["evaluate", "--robot", "planar2", "--realtime", "--stall", "3", "--out", "{out}"], "--stall: expected AT:SECONDS"),
    (["evaluate", "--robot", "planar2", "--realtime", "--workers", "2", "--out", "{out}"], "--realtime runs one episode at a time"),
    (["evaluate", "--robot", "planar2", "--realtime", "--sweep", "1,2", "--out", "{out}"], "--sweep runs in simulated time"),
    # an address no Ray cluster answers at: refused in seconds (Ray waits minutes), no empty dataset left
    (["generate", "--robot", "planar2", "--ray-address", "127.0.0.1:1", "--out", "{out}"], "no Ray cluster answers there"),
])
def test_bad_option_values_are_one_line(args, message, dataset, tmp_path):
    out = tmp_path / "out"
    args = [a.format(out=out, dataset=dataset) for a in args]
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *args], capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1 and message in errors[0], proc.stderr
    assert "episodes" not in proc.stdout + proc.stderr.replace(errors[0], "")  # no empty progress bar first
    assert not out.exists()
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


@pytest.mark.parametrize("data, shown", [("5 nan", "nan"), ("5 -1", "-1.0"), ("0 5", "0.0")])
def test_a_speed_limit_that_is_not_positive_is_refused_at_load(data, shown, tmp_path):
    """A MJCF whose velocity_limit is NaN, negative or zero: `dmpc check` says which joint, in one
    line, instead of checking against it (or, in generate, reporting 'speed 0.000 rad/s exceeds
    its limit -1.000')."""
    from warp_dmpc.robots.model import resolve_mjcf

    text = resolve_mjcf("planar2").read_text().replace('name="velocity_limit" data="5 5"', f'name="velocity_limit" data="{data}"')
    arm = tmp_path / "arm.xml"
    arm.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "check", str(arm)], capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1, proc.stderr
    assert "speed limit must be positive, got " + shown in errors[0] and "Traceback" not in proc.stderr


@pytest.mark.parametrize("table, message", [
    ("magnitude = [0.7, inf]", "randomization.magnitude: expected factors 0 <= low <= high <= 10"),
    ("payload = [1.0, 1e308]", "randomization.payload: expected factors 0 <= low <= high <= 10"),
    ("onset_jitter = inf", "randomization.onset_jitter: must be >= 0, got inf"),
    ("gain_error = 1.5", "randomization.gain_error: must be below 1"),
])
def test_unbounded_randomisation_is_refused_before_any_episode(table, message, tmp_path):
    config = tmp_path / "gen.toml"
    config.write_text(f"robot = \"planar2\"\nepisodes = 1\n[randomization]\n{table}\n")
    out = tmp_path / "d.zarr"
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "generate", "--config", str(config), "--out", str(out)],
                          capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1 and message in errors[0], proc.stderr
    assert not out.exists()


def test_a_command_on_the_cpu_prints_no_warp_start_up_chatter(tmp_path):
    """Warp's native library writes the CUDA driver's absence to stderr on a machine without a GPU,
    and Warp its banner to stdout: neither reaches a command's output (a failure would still), nor
    that of its worker processes (generate's printed the driver's note once per worker)."""
    for args in (["check", "planar2", "--samples", "4"],
                 ["generate", "--robot", "planar2", "--scenarios", "a,b", "--episodes", "1", "--max-duration", "0.2",
                  "--workers", "2", "--out", str(tmp_path / "ds.zarr")]):
        proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *args], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        assert "CUDA" not in proc.stderr and "Warp" not in proc.stderr and "initialized" not in proc.stdout, proc.stderr


def test_a_non_finite_actuator_range_is_refused_and_a_missing_torque_limit_is_said(tmp_path):
    """A NaN ctrlrange was read as a NaN torque limit, and a model with no torque limits got
    infinite ones silently: the first is one error line naming the actuator (exit 2), the second a
    note of `dmpc check` naming the joints."""
    import re

    from warp_dmpc.robots import MODELS_DIR

    text = (MODELS_DIR / "planar2.xml").read_text()
    nan = tmp_path / "nan.xml"
    nan.write_text(re.sub(r'ctrlrange="[^"]*"', 'ctrlrange="nan nan"', text, count=1))
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "check", str(nan)], capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 1 and "ctrlrange of" in errors[0] and "not finite" in errors[0]
    free = tmp_path / "free.xml"
    free.write_text(re.sub(r"<actuator>.*?</actuator>", "", re.sub(r' actuatorfrcrange="[^"]*"', "", text), flags=re.S))
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "check", str(free), "--samples", "4"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "note: no torque limit on joint1, joint2" in " ".join(proc.stdout.split())


def test_validate_finds_a_robot_whose_joints_are_not_the_datas(dataset, tmp_path):
    """A dataset claiming the UR5e (its MJCF and hash, consistent) over a 2-joint arm's data passed
    validate: the robot is built from the MJCF it carries and its joint count checked."""
    import hashlib
    import shutil

    import zarr

    from warp_dmpc.robots import MODELS_DIR

    copy = tmp_path / "d.zarr"
    shutil.copytree(dataset, copy)
    text = (MODELS_DIR / "ur5e.xml").read_text()
    attrs = zarr.open_group(str(copy), mode="r+").attrs
    attrs.update(robot="ur5e", mjcf=text, mjcf_sha256=hashlib.sha256(text.encode()).hexdigest())
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", "dataset", "validate", str(copy)],
                          capture_output=True, text=True)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 1 and errors == ["error: robot 'ur5e' (the MJCF it carries) has 6 joints, its q [2] per step"]
