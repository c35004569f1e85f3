"""Bad input to the launcher API and the command line."""

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from warp_dmpc.cli import app
from warp_dmpc.core.errors import NonFiniteError, ShapeError, UnknownLinkError

runner = CliRunner()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda d: d.forward_dynamics(np.zeros((3, 5)), np.zeros((3, 6)), np.zeros((3, 6))), r"q: expected shape \[K, 6\]"),
        (lambda d: d.forward_dynamics(np.zeros((3, 6)), np.zeros((2, 6)), np.zeros((3, 6))), r"qd: expected shape \[3, 6\]"),
        (lambda d: d.forward_dynamics(np.zeros((3, 6)), np.zeros((3, 6)), np.array([["a"] * 6] * 3)), "tau: expected an array of floats"),
        (lambda d: d.forward_dynamics(np.zeros((3, 6)), np.zeros((3, 6)), np.zeros((3, 6)), np.zeros((3, 6, 3))), r"wrench: expected shape \[3, 6, 6\]"),
        (lambda d: d.rollout(np.zeros((2, 12)), np.zeros((2, 6))), r"tau: expected shape \[K, T, 6\]"),
        (lambda d: d.rollout(np.zeros((2, 11)), np.zeros((2, 4, 6))), r"x0: expected shape \[2, 12\]"),
        (lambda d: d.rollout_problem(0, 5), "K >= 1"),
    ],
)
def test_launcher_rejects_wrong_shapes_and_dtypes(cpu_dynamics, call, message):
    with pytest.raises(ShapeError, match=message):
        call(cpu_dynamics["ur5e"])


def test_launcher_rejects_nan(cpu_dynamics):
    tau = np.zeros((2, 3, 6))
    tau[1, 2, 4] = np.nan
    with pytest.raises(NonFiniteError, match=r"tau: non-finite value nan at index \[1, 2, 4\]"):
        cpu_dynamics["ur5e"].rollout(np.zeros((2, 12)), tau)


def test_unknown_link_names_the_choices(robots):
    assert robots["ur5e"].link_index("forearm_link") == 2
    with pytest.raises(UnknownLinkError, match="unknown link 'gripper' of robot ur5e: expected one of shoulder_link"):
        robots["ur5e"].link_index("gripper")
    with pytest.raises(UnknownLinkError, match="unknown link 'base'"):
        robots["ur5e"].link_index("base")  # the fixed base is not a link


def test_robots_command_lists_shipped_models():
    result = runner.invoke(app, ["robots"])
    assert result.exit_code == 0
    for name in ("ur5e", "panda", "planar2"):
        assert name in result.output
    assert "rated" in result.output  # the payload the cascade's torque budget keeps in reserve


def test_the_rated_payload_is_the_makers_or_the_ur5es_scaled_by_mass(robots):
    assert robots["ur5e"].rated_payload == 5.0 and robots["panda"].rated_payload == 3.0
    assert robots["planar2"].rated_payload == pytest.approx(5.0 * robots["planar2"].total_mass / robots["ur5e"].total_mass,
                                                            rel=1e-4)


def test_check_command_passes_and_writes_json(tmp_path):
    out = tmp_path / "sub" / "check.json"
    result = runner.invoke(app, ["check", "planar2", "--samples", "20", "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["ok"] and report["samples"] == 20 and report["errors"]["qacc_rel"] < 1e-5


def test_check_command_fails_beyond_tolerance(tmp_path, monkeypatch):
    import warp_dmpc.jobs.check as check

    monkeypatch.setitem(check.TOLERANCES, "qacc_rel", 0.0)
    result = runner.invoke(app, ["check", "planar2", "--samples", "5"])
    assert result.exit_code == 1
    assert "beyond tolerance: qacc_rel" in result.output


def test_bench_dynamics_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "dynamics", "--robot", "planar2", "--horizon", "3", "--repeats", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    rows = json.loads(out.read_text())["rows"]
    assert [r["K"] for r in rows] == [1, 16, 256]
    assert all(r["warp_forward_steps_per_s"] > 0 and r["mujoco_1_thread_steps_per_s"] > 0 for r in rows)


@pytest.mark.parametrize(
    "args, message",
    [
        (["check", "ur10"], "error: unknown robot 'ur10'"),
        (["check", "/nonexistent/arm.xml"], "error: MJCF file not found"),
        (["evaluate", "--scenarios", "q", "--out", "/nonexistent/run"], "error: unknown scenario 'q'"),
        (["evaluate", "--robot", "ur10", "--out", "/nonexistent/run"], "error: unknown robot 'ur10'"),
        (["evaluate", "--value", "--out", "/nonexistent/run"], "error: --value: the deep MPC's V_hat comes from a checkpoint"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(args, message):
    proc = subprocess.run([sys.executable, "-m", "warp_dmpc.cli", *args], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert lines and lines[0].startswith(message)
    assert "Traceback" not in proc.stderr


def test_cli_malformed_and_unsupported_mjcf(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody>")
    free = tmp_path / "free.xml"
    free.write_text('<mujoco><worldbody><body name="b"><freejoint name="f"/><geom size="0.1"/></body></worldbody></mujoco>')
    for path, message in ((bad, "MuJoCo cannot load"), (free, "joint 'f' is a free joint")):
        result = runner.invoke(app, ["check", str(path)])
        assert result.exit_code == 2 and message in result.output


def test_check_json_to_unwritable_path_fails_cleanly(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = runner.invoke(app, ["check", "planar2", "--samples", "2", "--json", str(blocker / "report.json")])
    assert result.exit_code == 2 and "cannot write" in result.output


def test_readme_python_example_runs():
    """The README's Python API example is code that runs, not prose."""
    import re
    from pathlib import Path

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    block = re.search(r"## Python API\n\n```python\n(.*?)```", readme, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    assert namespace["u"].grad.shape == (4, 30, 6) and np.isfinite(namespace["u"].grad.numpy()).all()
    assert namespace["kin"].flange_jac.shape == (4, 6, 6)
