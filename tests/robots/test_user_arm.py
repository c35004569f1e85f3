"""A user's MJCF (tests/data/arm6.xml, a made-up 6-DoF arm about half the UR5e's size): its reach,
the six default paths scaled to it and fitted into its workspace, and `dmpc evaluate` on it."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import warp_dmpc.sim.paths as paths_module
from warp_dmpc.cli import app
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots import MODELS_DIR, RobotModel
from warp_dmpc.sim.paths import (
    DEFAULT_DURATIONS,
    FIT_SHIFT,
    REACH_SAMPLES,
    PathError,
    default_paths,
    first_joint_anchor,
    is_shipped,
    joint_reference,
    reach,
    via_duration,
)

DATA = Path(__file__).parents[1] / "data"
ARM = DATA / "arm6.xml"


@pytest.fixture(scope="module")
def arm():
    return RobotModel.from_mjcf(ARM)


@pytest.fixture(scope="module")
def ur5e():
    return RobotModel.from_mjcf("ur5e")


def test_reach_of_the_shipped_arms_is_near_the_published_values():
    """Panda: 0.855 m published (Franka's data sheet; measured 0.858). UR5e: 0.85 m published
    (shared/robots/FACTS.md); the estimate to the flange site is 0.969 m, 14% above, as the same
    estimate to the wrist-2 and wrist-3 joints is 0.83 and 0.93 m; so a user's arm is scaled by
    its estimate over the UR5e's own. planar2: two 1 m links."""
    assert reach(RobotModel.from_mjcf("panda")) == pytest.approx(0.855, rel=0.01)
    assert reach(RobotModel.from_mjcf("planar2")) == pytest.approx(2.0, abs=1e-3)
    # The UR5e: not a window around the published 0.85 m, but where the 14% comes from. The same
    # estimate (reach's samples, the Warp kinematics) to the link frames: measured 0.8279 m to the
    # wrist-2 joint, 0.9266 m to the wrist-3 joint, 0.9690 m to the flange site (= reach, to
    # rounding). The published figure lies between the two wrist joints: the gap is the wrist-3
    # and flange offsets, which the flange estimate counts and the data sheet does not.
    ur5e = RobotModel.from_mjcf("ur5e")
    lo, hi = ur5e.joint_range[:, 0], ur5e.joint_range[:, 1]
    turn = hi - lo >= 2 * np.pi
    q = np.random.default_rng(0).uniform(np.where(turn, -np.pi, lo), np.where(turn, np.pi, hi), (REACH_SAMPLES, ur5e.n))
    anchor, _ = first_joint_anchor(ur5e)
    kin = ArmDynamics(ur5e).kinematics(q)
    to = {name: np.linalg.norm(kin.link_pos[:, i] - anchor, axis=1).max() for i, name in enumerate(ur5e.link_names)}
    flange = np.linalg.norm(kin.flange_pos - anchor, axis=1).max()
    assert reach(ur5e) == pytest.approx(flange, abs=1e-9) and flange == pytest.approx(0.969, abs=1e-3)
    assert to["wrist_2_link"] == pytest.approx(0.828, abs=1e-3) and to["wrist_3_link"] == pytest.approx(0.927, abs=1e-3)
    assert to["wrist_2_link"] < 0.85 < to["wrist_3_link"]
    assert reach(ur5e) / 0.85 - 1 == pytest.approx(0.14, abs=0.005)  # measured 0.140: the known gap, pinned


def test_user_arm_paths_are_scaled_by_its_reach_and_reachable(arm, ur5e, monkeypatch):
    assert not is_shipped(arm) and is_shipped(ur5e)
    ratio = reach(arm) / reach(ur5e)
    assert reach(arm) == pytest.approx(0.4865, abs=1e-3) and ratio == pytest.approx(0.502, abs=1e-3)
    # Keep the references the fit accepts, to check them here without computing them again.
    accepted = {}

    def spy(robot, spec, duration, dt, **kw):
        ref = joint_reference(robot, spec, duration, dt, **kw)
        accepted[spec] = (ref, duration, dt)
        return ref

    monkeypatch.setattr(paths_module, "_fit_cache", {})
    monkeypatch.setattr(paths_module, "joint_reference", spy)
    ours, theirs = default_paths(arm), default_paths(ur5e)
    a, b, c, d, e, f = (ours[k] for k in "abcdef")
    assert a.radius == pytest.approx(0.15 * ratio) and b.amplitude == pytest.approx(0.15 * ratio)
    assert c.side == pytest.approx(0.2 * ratio)
    assert d.radius == pytest.approx(0.1 * ratio) and d.rise == pytest.approx(0.2 * ratio)
    np.testing.assert_allclose(e.points, ratio * np.array(theirs["e"].points), rtol=1e-12)
    assert f.length == pytest.approx(0.4 * ratio)
    for key in "abcdef":  # shapes, planes and timing are the UR5e's
        assert (ours[key].kind, ours[key].plane, ours[key].period, ours[key].segment_time) == \
            (theirs[key].kind, theirs[key].plane, theirs[key].period, theirs[key].segment_time)
        if key != "c":
            assert ours[key].center == (0.0, 0.0, 0.0), key
    # The full-size square rises out of reach above the home flange (measured: 2.5 mm short at
    # t = 3.75 s); the fallback's first try moves it back, horizontally towards the first axis.
    anchor, _ = first_joint_anchor(arm)
    home = ArmDynamics(arm).kinematics(arm.home_q[None]).flange_pos[0]
    back = (anchor - home) * [1, 1, 0]
    np.testing.assert_allclose(c.center, FIT_SHIFT * ratio * back / np.linalg.norm(back), atol=1e-12)

    # Reachable over the whole scenario on the 1 ms grid, by the Warp kinematics (the IK used pk).
    dyn = ArmDynamics(arm)
    for key, spec in ours.items():
        ref, duration, dt = accepted[spec]
        assert dt == arm.timestep and duration == (DEFAULT_DURATIONS.get(key) or via_duration(spec)), key
        assert np.linalg.norm(dyn.kinematics(ref.q).flange_pos - ref.flange_pos, axis=1).max() < 1e-6, key
        assert np.all(np.abs(ref.qd) <= arm.velocity_limit), key
        assert np.all(ref.q >= arm.joint_range[:, 0]) and np.all(ref.q <= arm.joint_range[:, 1]), key


def test_shipped_paths_are_unchanged_and_a_copy_is_scaled_like_for_like(tmp_path, ur5e):
    """tests/data/shipped_paths.json: default_paths of the shipped arms before paths were scaled
    to other arms (commit 49721dd)."""
    before = json.loads((DATA / "shipped_paths.json").read_text())
    for name, table in before.items():
        now = default_paths(RobotModel.from_mjcf(name))
        assert {k: s.to_dict() for k, s in now.items()} == table, name
    # A user's copy of the UR5e file is not the shipped model, but its ratio is exactly 1.
    copy = tmp_path / "my_ur5e.xml"
    copy.write_text((MODELS_DIR / "ur5e.xml").read_text())
    mine = RobotModel.from_mjcf(copy)
    assert not is_shipped(mine) and reach(mine) == reach(ur5e)
    assert default_paths(mine, ["a"])["a"] == default_paths(ur5e)["a"]


def test_a_path_that_cannot_be_fitted_is_a_one_line_error(tmp_path, monkeypatch):
    """Speed limits of 0.05 rad/s: no size or place of scenario a fits; the fallback is cut to
    its last shrink factor to keep the test short."""
    slow = tmp_path / "slow_arm.xml"
    slow.write_text(ARM.read_text().replace("3.141592653589793 " * 5 + "3.141592653589793", " ".join(["0.05"] * 6)))
    monkeypatch.setattr(paths_module, "FIT_SHRINK", (0.5,))
    with pytest.raises(PathError, match=r"^scenario a: the circle path cannot be fitted into the workspace of "
                                        r"slow_arm .*speed .* exceeds its limit 0.050 rad/s") as info:
        default_paths(RobotModel.from_mjcf(slow), ["a"])
    assert "\n" not in str(info.value)
    result = CliRunner().invoke(app, ["evaluate", "--robot", str(slow), "--scenarios", "a", "--out", str(tmp_path / "run")])
    assert result.exit_code == 2 and "scenario a: the circle path cannot be fitted" in result.output
    assert not (tmp_path / "run").exists()
    with pytest.raises(PathError, match="unknown default path 'g'"):
        default_paths(RobotModel.from_mjcf(slow), ["g"])


@pytest.mark.slow
def test_evaluate_on_the_user_arm(tmp_path):
    """`dmpc evaluate --robot tests/data/arm6.xml`, scenario a, 3 s (the 8.2 N forearm force from
    2 s is on over the whole final window). Measured: deep MPC final-window RMS 0.124 mm (nominal
    and trial), computed torque 6.7 and 8.0 mm; bound 1 mm."""
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["evaluate", "--robot", str(ARM), "--scenarios", "a", "--controllers",
                                      "computed-torque,deep-mpc", "--trials", "1", "--max-duration", "3",
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    for name in ("metrics.json", "metrics.csv", "tracking_error.png", "report.md"):
        assert (out / name).exists(), name
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["robot"] == "arm6" and len(saved["rows"]) == 4
    deep = [r for r in saved["rows"] if r["controller"] == "deep-mpc"]
    assert all(r["final_rms_mm"] < 1.0 and r["success"] for r in deep), [r["final_rms_mm"] for r in deep]
    assert "| a | deep-mpc |" in (out / "report.md").read_text()
