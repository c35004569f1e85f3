"""`dmpc tune`: a seeded search whose resume proposes what an uninterrupted one would, a TOML that
`dmpc evaluate --config` takes, and its bad input."""

import json
import math
import subprocess
import sys
from dataclasses import replace

import pytest

from warp_dmpc.control.registry import configure
from warp_dmpc.core.config import ConfigError, from_dict, load_toml
from warp_dmpc.jobs.evaluate import EvaluateConfig
from warp_dmpc.jobs.tune import FAIL_MM, TuneConfig, episode_score, nested, tune

SMALL = TuneConfig(robot="planar2", scenarios="a", budget=3, episodes=1, max_duration=0.4, seed=3)


def _trials(out):
    return [(t["number"], t["score"], t["params"]) for t in json.loads((out / "tune.json").read_text())["trials"]]


def test_episode_scores_count_failures_as_a_metre():
    assert episode_score({"final_rms_mm": 0.01}) == pytest.approx(-2.0)
    assert episode_score({"final_rms_mm": 0.0}) == pytest.approx(-4.0)  # the floor
    for bad in ({"final_rms_mm": 0.01, "faults": 3}, {"final_rms_mm": 0.01, "speed_violation_steps": 1},
                {"final_rms_mm": math.nan}):
        assert episode_score(bad) == pytest.approx(math.log10(FAIL_MM))
    assert nested({"inner.lam": 3.0, "inner.observer.gain_q": 4.0, "cost.q_weight": 5.0}) == \
        {"inner": {"lam": 3.0, "observer": {"gain_q": 4.0}}, "cost": {"q_weight": 5.0}}


@pytest.mark.slow
def test_a_resumed_search_proposes_what_an_uninterrupted_one_does(tmp_path):
    """3 trials straight; 2 trials, a trial proposed and never finished (a kill), then resumed to 3:
    the same completed trials, parameters and scores, the same best, the same tuned TOML."""
    import optuna

    straight = tmp_path / "straight"
    tune(SMALL, straight)
    parted = tmp_path / "parted"
    with pytest.raises(ConfigError, match="budget"):
        tune(replace(SMALL, budget=0), parted)
    tune(replace(SMALL, budget=2), parted)
    study = optuna.load_study(study_name="dmpc-tune", storage=f"sqlite:///{parted / 'study.db'}")
    study.ask()  # killed while this trial ran
    with pytest.raises(ConfigError, match="--resume"):
        tune(SMALL, parted)
    with pytest.raises(ConfigError, match="another config"):
        tune(replace(SMALL, seed=4), parted, resume=True)
    tune(SMALL, parted, resume=True)
    ours, theirs = _trials(straight), _trials(parted)
    assert [t[1:] for t in ours] == [t[1:] for t in theirs] and len(ours) == 3
    assert (straight / "tuned.toml").read_text() == (parted / "tuned.toml").read_text()
    # the TOML is an evaluate config whose deep MPC has the best trial's gains
    best = json.loads((straight / "tune.json").read_text())["best"]["params"]
    cfg = from_dict(EvaluateConfig, load_toml(straight / "tuned.toml"), "tuned.toml")
    cfg.validate()
    deep = configure(cfg.controller)["deep-mpc"]
    assert deep.inner.lam == best["inner.lam"] and deep.cost.q_weight == best["cost.q_weight"]
    assert deep.gauss_newton.horizon == best["gauss_newton.horizon"] and cfg.robot == "planar2"
    table = (straight / "tune.md").read_text()
    assert "| a |" in table and "deep-mpc-tuned" in table


def test_cli_bad_input_is_one_line(tmp_path):
    dmpc = [sys.executable, "-m", "warp_dmpc.cli", "tune", "--out", str(tmp_path / "t")]
    for args, message in ((["--controller", "computed-torque"], "not a tunable preset"),
                          (["--robot", "nope"], "unknown robot"),
                          (["--max-duration", "nan"], "max_duration"),
                          (["--resume", "--overwrite"], "exclude each other")):
        proc = subprocess.run([*dmpc, *args], capture_output=True, text=True, timeout=300)
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], (args, proc.stderr)
    assert not (tmp_path / "t").exists()
