"""`dmpc tune`: the controller's gains fitted to an arm by a seeded search on randomised episodes.

The cascade's defaults were measured on the UR5e. For another arm, `tune` searches the gains of one
preset (the deep MPC by default): the inner loop's lambda and gamma, the observer's gains, the sign
law's rate, and for a cascade the MPC's position and speed weights and its horizon. Optuna's TPE
sampler proposes each trial; a trial runs the controller on `episodes` randomised episodes of
every scenario (seeded by `seed`: the same episodes for every trial) and scores their final-window
RMS by its mean log10 (every scenario counts alike, whatever its scale). An episode that faults,
passes a limit or diverges scores as FAIL_MM.

The study lives in `out/study.db` (SQLite): `--resume` continues an interrupted search. Every
trial's sampler is seeded by (seed, trials finished), so a resumed search proposes what an
uninterrupted one would. At the end the best gains are written as `out/tuned.toml`, a config of
`dmpc evaluate --config`, and the default and tuned controller, with the inversion alone, are run
on held-out episodes (the nominal one and `episodes` randomised with another seed): `tune.md`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import optuna
import tomli_w

from warp_dmpc.control.registry import configure
from warp_dmpc.core.atomic import atomic_write_text
from warp_dmpc.core.config import ConfigError, to_dict
from warp_dmpc.jobs.evaluate import LIMIT_STEPS, EpisodePool, EvaluateConfig, evaluation_context
from warp_dmpc.jobs.reporting import out_dir

FAIL_MM = 1000.0  # the score of an episode that faulted, passed a limit or diverged
FLOOR_MM = 1e-4  # errors below this count as this (numerical floor)
STUDY = "study.db"
HELD_OUT_SEED = 1_000_003  # added to the seed for the before/after episodes
STARTUP_TRIALS = 9  # random trials before TPE models the scores; not a share of the budget, so that a
# search resumed with a larger budget proposes what one started with it does


@dataclass(frozen=True)
class Param:
    """One gain of the search: `path` into the controller's table, its range, log-scaled or not."""

    path: tuple[str, ...]
    low: float
    high: float
    log: bool = True
    choices: tuple[int, ...] = ()  # an integer from these instead of a range


INNER = (
    Param(("lam",), 5.0, 80.0),
    Param(("gamma",), 5.0, 80.0),
    Param(("observer", "gain_q"), 10.0, 160.0),
    Param(("observer", "gain_qd"), 10.0, 160.0),
    Param(("update", "rate"), 1e-4, 1e-2),
)
SPACES = {
    "adaptive": INNER,
    "cascade": tuple(replace(p, path=("inner", *p.path)) for p in INNER) + (
        Param(("cost", "q_weight"), 1e4, 1e8),
        Param(("cost", "qd_weight"), 0.1, 100.0),
        Param(("gauss_newton", "horizon"), 0, 0, choices=(10, 20, 30, 40)),
    ),
}


@dataclass(frozen=True)
class TuneConfig:
    robot: str = "ur5e"  # a shipped robot, an MJCF or a URDF path
    flange: str = ""
    package_path: str = ""
    scenarios: str = "a,b,c,d,e,f"
    controller: str = "deep-mpc"  # the preset whose gains are tuned
    budget: int = 30  # trials of the search
    episodes: int = 1  # randomised episodes per scenario in every trial (and held out for the table)
    max_duration: float = 6.0  # s, every scenario cut to this
    seed: int = 0

    def validate(self) -> None:
        if self.budget < 1 or self.episodes < 1:
            raise ConfigError(f"budget and episodes: must be at least 1, got {self.budget} and {self.episodes}")
        if not (self.max_duration > 0 and math.isfinite(self.max_duration)):
            raise ConfigError(f"max_duration: must be a positive number of seconds, got {self.max_duration}")
        if self.seed < 0:
            raise ConfigError(f"seed: must be >= 0, got {self.seed}")
        presets = configure(None)
        if self.controller not in presets or presets[self.controller].kind not in SPACES:
            tunable = [name for name, c in presets.items() if c.kind in SPACES]
            raise ConfigError(f"controller: {self.controller!r} is not a tunable preset; expected one of "
                              f"{', '.join(tunable)}")

    def evaluation(self, seed: int, controllers: str, table: dict | None = None) -> EvaluateConfig:
        return EvaluateConfig(robot=self.robot, flange=self.flange, package_path=self.package_path,
                              scenarios=self.scenarios, controllers=controllers, trials=self.episodes,
                              max_duration=self.max_duration, seed=seed, constants=False,
                              controller={} if table is None else table)


def nested(params: dict[str, float]) -> dict:
    """{"inner.lam": 20} -> {"inner": {"lam": 20}}: a [controller.NAME] table."""
    table: dict = {}
    for key, value in params.items():
        *heads, last = key.split(".")
        node = table
        for head in heads:
            node = node.setdefault(head, {})
        node[last] = value
    return table


def episode_score(row: dict) -> float:
    """log10 of the final-window RMS in mm, FAIL_MM for an episode that faulted or passed a limit."""
    error = row.get("final_rms_mm", math.nan)
    failed = row.get("faults", 0) or any(row.get(k, 0) for k in LIMIT_STEPS) or not math.isfinite(error)
    return math.log10(FAIL_MM if failed else min(max(error, FLOOR_MM), FAIL_MM))


def _tasks(scenarios: int, name: str, trials) -> list:
    return [(i, trial, name, False) for i in range(scenarios) for trial in trials]


def _study(config: TuneConfig, out: Path, resume: bool, overwrite: bool):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    path = out / STUDY
    if path.exists() and not (resume or overwrite):
        raise ConfigError(f"{path} exists: --resume to continue its search, --overwrite to start over")
    if path.exists() and overwrite:
        path.unlink()
    study = optuna.create_study(study_name="dmpc-tune", storage=f"sqlite:///{path}", direction="minimize",
                                load_if_exists=True)
    recorded = study.user_attrs.get("config")
    if recorded is None:
        study.set_user_attr("config", to_dict(config))
    elif {k: v for k, v in recorded.items() if k != "budget"} != {k: v for k, v in to_dict(config).items()
                                                                  if k != "budget"}:
        raise ConfigError(f"{path}: a search of another config ({json.dumps(recorded)}); --overwrite to start over")
    for trial in study.get_trials(deepcopy=False):  # an interrupted trial: proposed again
        if trial.state == optuna.trial.TrialState.RUNNING:
            study.tell(trial.number, state=optuna.trial.TrialState.FAIL)
    return study


def _distributions(space) -> dict:
    return {".".join(p.path): (optuna.distributions.CategoricalDistribution(p.choices) if p.choices else
                               optuna.distributions.FloatDistribution(p.low, p.high, log=p.log)) for p in space}


def tune(config: TuneConfig, out="runs/tune", workers: int = 1, resume: bool = False, overwrite: bool = False,
         on_trial=None, on_episode=None, ray_address: str | None = None) -> dict:
    """Search, write tuned.toml, tune.json and tune.md into `out`; the result as a dict.
    on_trial(done, budget, best score); on_episode(done, total) as each held-out episode finishes."""
    config.validate()
    name = config.controller
    kind = configure(None)[name].kind
    space = SPACES[kind]
    search = config.evaluation(config.seed, name)
    n = len(evaluation_context(search, None, fresh=True).scenarios)  # every check of the robot and scenarios, first
    out = out_dir(out)
    study = _study(config, out, resume, overwrite)
    distributions = _distributions(space)
    complete = optuna.trial.TrialState.COMPLETE
    with EpisodePool(workers, ray_address) as pool:
        done = len(study.get_trials(deepcopy=False, states=(complete,)))
        while done < config.budget:
            seed = int(np.random.SeedSequence([config.seed, done]).generate_state(1)[0])
            study.sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=STARTUP_TRIALS)
            trial = study.ask(distributions)
            table = {name: nested(trial.params)}
            cfg = replace(search, controller=table)
            cfg.validate()
            rows = [row for row, _, _ in pool.run(cfg, None, _tasks(n, name, range(1, config.episodes + 1)))]
            score = float(np.mean([episode_score(r) for r in rows]))
            trial.set_user_attr("final_rms_mm", {r["scenario"]: r["final_rms_mm"] for r in rows if r["trial"] == 1})
            study.tell(trial, score)
            done += 1
            if on_trial:
                on_trial(done, config.budget, study.best_value)
        best = study.best_trial
        table = {name: nested(best.params)}
        tuned = f"{name}-tuned"
        held = config.evaluation(config.seed + HELD_OUT_SEED, f"adaptive,{name},{tuned}",
                                 {tuned: {"kind": kind, **table[name]}})
        held.validate()
        tasks = [t for c in ("adaptive", name, tuned) for t in _tasks(n, c, range(config.episodes + 1))]
        finished = []

        def held_done(task):
            finished.append(task)
            if on_episode:
                on_episode(len(finished), len(tasks))

        rows = [row for row, _, _ in pool.run(held, None, tasks, held_done)]
    result = {"config": to_dict(config), "controller": name, "space": [".".join(p.path) for p in space],
              "best": {"number": best.number, "score": best.value, "params": best.params},
              "trials": [{"number": t.number, "score": t.value, "params": t.params}
                         for t in study.get_trials(deepcopy=False, states=(complete,))],
              "held_out_seed": held.seed, "rows": rows}
    atomic_write_text(out / "tune.json", json.dumps(result, indent=2, default=str))
    atomic_write_text(out / "tuned.toml", tuned_toml(config, name, table[name], best.value))
    atomic_write_text(out / "tune.md", report(result, name, tuned))
    return result


def tuned_toml(config: TuneConfig, name: str, table: dict, score: float) -> str:
    """A config of `dmpc evaluate --config` with the tuned gains in [controller.NAME]."""
    doc = {"robot": config.robot, **({"flange": config.flange} if config.flange else {}),
           **({"package_path": config.package_path} if config.package_path else {}),
           "scenarios": config.scenarios, "controllers": f"adaptive,{name}", "controller": {name: table}}
    head = (f"# dmpc tune --robot {config.robot} --controller {name} --budget {config.budget} --episodes "
            f"{config.episodes} --seed {config.seed}: the best trial's gains (mean log10 final RMS {score:.3f}).\n"
            f"# Use: dmpc evaluate --config tuned.toml\n")
    return head + tomli_w.dumps(doc)


def report(result: dict, name: str, tuned: str) -> str:
    """The before/after table: final-window RMS per scenario over the held-out episodes (geometric
    mean over the episodes), and each controller's ratio to the inversion alone."""
    rows = result["rows"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))

    def gmean(s, c):
        values = [10 ** episode_score(r) for r in rows if r["scenario"] == s and r["controller"] == c]
        return float(np.exp(np.mean(np.log(values)))) if values else math.nan

    def passed(s, c):
        return sum(bool(r["success"]) for r in rows if r["scenario"] == s and r["controller"] == c)

    episodes = sum(1 for r in rows if r["scenario"] == scenarios[0] and r["controller"] == "adaptive")
    lines = [f"# dmpc tune: {name} on {result['config']['robot']}", "",
             f"Best of {len(result['trials'])} trials (mean log10 final RMS {result['best']['score']:.3f}): "
             + ", ".join(f"{k} = {v:.4g}" for k, v in result["best"]["params"].items()) + ".", "",
             f"Held-out episodes (the nominal one and {episodes - 1} randomised, seed {result['held_out_seed']}): "
             f"final-window RMS in mm, geometric mean over the {episodes} episodes (a failed episode counts as "
             f"{FAIL_MM:g} mm); x: over the inversion alone.", "",
             f"| scenario | adaptive mm | {name} mm | x | {tuned} mm | x | succeeded (adaptive / default / tuned) |",
             "|---|---|---|---|---|---|---|"]
    for s in scenarios:
        a, d, t = gmean(s, "adaptive"), gmean(s, name), gmean(s, tuned)
        lines.append(f"| {s} | {a:.4g} | {d:.4g} | {d / a:.2f} | {t:.4g} | {t / a:.2f} | "
                     f"{passed(s, 'adaptive')} / {passed(s, name)} / {passed(s, tuned)} of {episodes} |")
    return "\n".join(lines) + "\n"

