"""`dmpc generate`: seeded disturbed episodes of the scenarios, written to a zarr dataset.

Every episode is fixed by (config, episode index): its scenario, its random variation, its seeds.
So episodes can run in any order, in any process, and a rerun after an interruption only redoes
the episodes whose status is not done: the arrays end identical to an uninterrupted run. Each
episode owns whole chunks of the dataset (see `datasets.choose_chunk_len`), which is what lets
worker processes write their episodes into the same store concurrently.
"""

from __future__ import annotations

import contextlib
import fcntl
import multiprocessing as mp
import os
import socket
import time
import zlib
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import warp as wp

from warp_dmpc.control.computed_torque import ComputedTorqueConfig
from warp_dmpc.control.registry import ControllerConfig
from warp_dmpc.core import atomic
from warp_dmpc.core.config import ConfigError, check_positive, join_key, to_dict
from warp_dmpc.core.errors import DmpcError
from warp_dmpc.core.processes import start_worker
from warp_dmpc.core.reference import JointReference
from warp_dmpc.datasets import DONE, FAILED, DatasetWriter, config_sha256, open_dataset
from warp_dmpc.datasets.store import check_replaceable
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.episode import EpisodeSpec, episode_fields, run_episode
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.plant import PlantDivergedError
from warp_dmpc.sim.scenarios import Randomization, Scenario, load_scenarios

EXPLORATION = 0.02  # the behaviour controller's torque noise, a fraction of the torque limit


@dataclass(frozen=True)
class GenerateConfig:
    robot: str = "ur5e"  # a shipped robot, an MJCF or a URDF path
    flange: str = ""  # the tracked frame: a site or body of the MJCF, a link of the URDF ("": its default)
    package_path: str = ""  # folders holding a URDF's packages (os.pathsep-separated)
    scenarios: str = "a,b,c,d,e,f"  # built-in names or a TOML file
    episodes: int = 4  # per scenario; episode 0 of each scenario is the nominal (unrandomised) one
    seed: int = 0
    dt_ctrl: float = 0.001  # s, a multiple of the model's timestep
    max_duration: float = float("inf")  # s, cuts every scenario short (quick runs)
    # the behaviour controller: computed torque with exploration, the adaptive dynamic inversion,
    # or the full cascade (robust MPC + adaptive dynamic inversion)
    controller: ControllerConfig = ComputedTorqueConfig(exploration=EXPLORATION)
    randomization: Randomization = field(default_factory=Randomization)

    def validate(self, where: str = "") -> None:
        """`where`: the config's name in errors (none: the command's own options)."""
        if self.episodes < 1:
            raise ConfigError(f"{join_key(where, 'episodes')}: must be at least 1, got {self.episodes}")
        check_positive(where or "generate", dt_ctrl=self.dt_ctrl)
        if not self.max_duration > 0:
            raise ConfigError(f"{join_key(where, 'max_duration')}: must be positive, got {self.max_duration}")
        if self.seed < 0:
            raise ConfigError(f"{join_key(where, 'seed')}: must be >= 0, got {self.seed}")
        self.controller.validate(join_key(where, "controller"))
        self.randomization.validate(join_key(where, "randomization"))


@dataclass
class Plan:
    """The resolved episodes of a config: what each index is, before anything runs."""

    config: GenerateConfig
    robot: RobotModel
    scenarios: list[Scenario]  # durations already cut to max_duration
    references: dict[str, JointReference]
    episode_scenario: list[int]  # index into scenarios, per episode
    episode_seed: list[int]

    @property
    def n_episodes(self) -> int:
        return len(self.episode_seed)

    def episode_length(self, index: int) -> int:
        return len(self.references[self.scenarios[self.episode_scenario[index]].name].t)

    def episode_spec(self, index: int) -> EpisodeSpec:
        scenario = self.scenarios[self.episode_scenario[index]]
        seed = self.episode_seed[index]
        first_of_scenario = self.episode_scenario.index(self.episode_scenario[index]) == index
        if not first_of_scenario:
            scenario = self.config.randomization.apply(scenario, np.random.default_rng(seed))
        return EpisodeSpec(scenario, seed, self.config.dt_ctrl, self.config.controller)

    def attrs(self) -> dict:
        """Root attributes of the dataset (the writer adds schema, versions and hashes)."""
        return {
            "robot": self.robot.name,
            "mjcf": self.robot.mjcf_path.read_bytes().decode("utf-8"),  # its bytes: the hash is the file's
            "flange": self.robot.flange_frame,  # the tracked frame in the model the user gave
            "flange_site": self.robot.flange_site,  # its site in the MJCF carried here
            "dt_sim": self.robot.timestep,
            "dt_ctrl": self.config.dt_ctrl,
            "config": {  # what resuming must match: the MJCF's content too, not only its path
                "generate": to_dict(self.config),
                "scenarios": [to_dict(s) for s in self.scenarios],
                "mjcf_sha256": self.robot.mjcf_sha256,
            },
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }


def plan(config: GenerateConfig) -> Plan:
    """Resolve robot, scenarios and joint references; raises on bad input before anything runs."""
    config.validate()
    robot = RobotModel.from_mjcf(config.robot, flange=config.flange or None, package_path=config.package_path)
    substeps = config.dt_ctrl / robot.timestep
    if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
        raise ConfigError(f"dt_ctrl: {config.dt_ctrl} s is not a positive multiple of the plant step {robot.timestep} s")
    scenarios = [replace(s, duration=min(s.duration, config.max_duration)) for s in load_scenarios(config.scenarios, robot)]
    references = {s.name: joint_reference(robot, s.path, s.duration, config.dt_ctrl) for s in scenarios}
    episode_scenario, episode_seed = [], []
    for si, scenario in enumerate(scenarios):
        # Seeded by the scenario's name, not its position: `--scenarios f` and `a,f` agree on f.
        key = zlib.crc32(scenario.name.encode())
        for e in range(config.episodes):
            episode_scenario.append(si)
            episode_seed.append(int(np.random.SeedSequence([config.seed, key, e]).generate_state(1, np.uint64)[0] >> 1))
    return Plan(config, robot, scenarios, references, episode_scenario, episode_seed)


def staging_path(out: Path) -> Path:
    """Where `generate --overwrite` builds the new dataset until it replaces the one at `out`."""
    return out.parent / f".{out.name}.overwrite"


def episodes_written(out: Path) -> int | None:
    """Episodes done in the dataset a generate of `out` writes (its overwrite's, while one is under
    way), read from the store: what an interrupted run really left, whatever its workers reported."""
    target = staging_path(out) if staging_path(out).is_dir() else out
    try:
        with open_dataset(target) as ds:
            return int((ds.status == DONE).sum())
    except DmpcError:
        return None


def open_writer(p: Plan, out: Path, resume: bool, overwrite: bool) -> DatasetWriter:
    attrs = p.attrs()
    if resume and Path(out).exists():
        return DatasetWriter.open_for_resume(out, config_sha256=config_sha256(attrs["config"]))
    return DatasetWriter.create(
        out,
        attrs=attrs,
        fields=episode_fields(p.robot.n),
        episode_lengths=[p.episode_length(i) for i in range(p.n_episodes)],
        scenarios=[p.scenarios[s].name for s in p.episode_scenario],
        seeds=p.episode_seed,
        overwrite=overwrite,
    )


# ---- running episodes -------------------------------------------------------------------------

_CONTEXTS: dict = {}  # per process: (config, out) -> (plan, dynamics, writer), built once


def _context(config: GenerateConfig, out: str):
    key = (config, out)
    if key not in _CONTEXTS:
        wp.config.log_level = wp.LOG_WARNING
        p = plan(config)
        writer = DatasetWriter.open_for_resume(out, config_sha256=config_sha256(p.attrs()["config"]))
        _CONTEXTS[key] = (p, ArmDynamics(p.robot), writer)
    return _CONTEXTS[key]


def run_shard(config: GenerateConfig, out: str, indices: list[int]) -> list[int]:
    """Run and write the episodes `indices` of the dataset at `out`: the unit of work that runs
    in this process, in a spawned worker or as a Ray task. Each episode owns its chunks, so
    shards never collide."""
    p, dyn, writer = _context(config, out)
    for index in indices:
        _run_and_write(p, dyn, writer, index)
    return indices


def _run_and_write(p: Plan, dyn: ArmDynamics, writer: DatasetWriter, index: int) -> None:
    reference = p.references[p.scenarios[p.episode_scenario[index]].name]
    try:
        record = run_episode(p.robot, dyn, reference, p.episode_spec(index))
    except PlantDivergedError as exc:  # a void episode is recorded as failed; the others go on
        writer.mark_failed(index, str(exc))
        return
    writer.write_episode(index, {k: v.astype(np.float32) for k, v in record.items()})


def _run_shards_in_processes(config, out: str, shards: list[list[int]], workers: int, on_done) -> None:
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=start_worker,
                             initargs=(os.getpid(), wp.config.log_level)) as pool:
        futures = [pool.submit(run_shard, config, out, s) for s in shards]
        try:
            for future in as_completed(futures):
                for index in future.result():
                    on_done(index)
        except BrokenProcessPool:
            raise DmpcError("a worker process died; the episodes done so far are kept: rerun with --resume") from None
        except BaseException:  # a stop request: the running shards finish and write, the rest is dropped
            pool.shutdown(wait=True, cancel_futures=True)
            raise


RAY_CONNECT_TIMEOUT = 5.0  # s: an address nothing answers at is refused this fast (Ray's own wait is minutes)


def connect_ray(address: str) -> None:
    """Join the Ray cluster at `address` ('local' starts one here), before anything is written: an
    address nothing answers at is one line, and no empty dataset is left behind."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray-address needs Ray: pip install 'warp-dmpc[ray]'") from None
    if address != "local" and address != "auto":
        host, _, port = address.removeprefix("ray://").rpartition(":")
        try:
            socket.create_connection((host or "127.0.0.1", int(port)), timeout=RAY_CONNECT_TIMEOUT).close()
        except (OSError, ValueError) as exc:
            raise DmpcError(f"--ray-address {address}: no Ray cluster answers there ({atomic.one_line(exc)})") from None
    ray.init(address=None if address == "local" else address, ignore_reinit_error=True, include_dashboard=False,
             log_to_driver=False, logging_level="ERROR")


def _run_shards_on_ray(config, out: str, shards: list[list[int]], address: str, on_done) -> None:
    import ray

    if not ray.is_initialized():  # generate joined it before writing anything; run_pending alone has not
        connect_ray(address)
    remote = ray.remote(run_shard)
    refs = [remote.remote(config, out, s) for s in shards]
    while refs:
        ready, refs = ray.wait(refs, num_returns=1)
        for index in ray.get(ready[0]):
            on_done(index)


def run_pending(
    p: Plan, writer: DatasetWriter, out: Path, workers: int = 1, ray_address: str | None = None,
    on_done: Callable[[int], None] | None = None,
) -> list[int]:
    """Run every pending episode: here, in `workers` spawned processes, or on Ray; one episode
    per shard so progress is per episode. Returns the indices run."""
    pending = writer.pending_episodes()
    on_done = on_done or (lambda index: None)
    out = str(Path(out).resolve())  # workers (and Ray nodes: a shared file system) open it by path
    shards = [[i] for i in pending]
    if ray_address:
        ArmDynamics(p.robot).rollout_problem(1, 1)  # warm the Warp kernel cache once
        _run_shards_on_ray(p.config, out, shards, ray_address, on_done)
    elif workers > 1 and len(pending) > 1:
        ArmDynamics(p.robot).rollout_problem(1, 1)
        _run_shards_in_processes(p.config, out, shards, min(workers, len(pending)), on_done)
    else:
        _CONTEXTS[(p.config, out)] = (p, ArmDynamics(p.robot), writer)
        for index in pending:
            run_shard(p.config, out, [index])
            on_done(index)
    return pending


def generate(
    config: GenerateConfig,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    ray_address: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    on_start: Callable[[int, int], None] | None = None,
    on_done: Callable[[int], None] | None = None,
) -> dict:
    """Plan, create (or resume) the dataset at `out`, run the pending episodes. Returns a summary.

    `overwrite` builds the new dataset beside the old one (`staging_path(out)`) and swaps it in
    once every episode has run, so an interrupted overwrite leaves the old dataset whole;
    `resume` then finishes the interrupted overwrite (and swaps it in)."""
    if workers < 1:
        raise ConfigError(f"workers: must be at least 1, got {workers}")
    out = Path(out)
    p = plan(config)  # every check of the input happens here, before anything is written
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DmpcError(f"cannot create {out.parent}: {exc.strerror or exc}") from None
    if ray_address:
        connect_ray(ray_address)
    with writer_lock(out):
        return _generate(p, out, workers, ray_address, resume, overwrite, on_start, on_done)


@contextlib.contextmanager
def writer_lock(out: Path):
    """Hold `out`'s writer lock (an exclusive flock on the hidden `.NAME.lock` beside it) while a
    generate writes it or its replacement: a second generate of the same dataset (a resume beside a
    run still going) is refused in one line. The kernel releases the lock when its holder dies."""
    path = out.parent / f".{out.name}.lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise DmpcError(f"cannot lock {out}: {atomic.one_line(exc)}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DmpcError(f"{out} is being written by another dmpc generate; wait for it or stop it first") from None
        yield
    finally:
        os.close(fd)


def _generate(p: Plan, out: Path, workers, ray_address, resume, overwrite, on_start, on_done) -> dict:
    atomic.recover(out)  # a kill between the swap's two renames left the old dataset aside
    staging = staging_path(out)
    # an interrupted overwrite to finish, or a dataset to replace (refused here unless it is one)
    swap = (resume and staging.is_dir()) or (overwrite and check_replaceable(out, True) and any(out.iterdir()))
    target = staging if swap else out
    writer = open_writer(p, target, resume, overwrite)
    pending = writer.pending_episodes()
    if on_start:
        on_start(p.n_episodes, len(pending))
    start = time.perf_counter()
    run_pending(p, writer, target, workers, ray_address, on_done)
    seconds = time.perf_counter() - start
    steps = sum(p.episode_length(i) for i in pending)
    failed = {i: writer.failure(i) for i in pending if writer.status()[i] == FAILED}
    if swap:
        try:
            atomic.replace_folder(staging, out)
        except OSError as exc:
            raise DmpcError(f"cannot replace {out} by the new dataset {staging}: {atomic.one_line(exc)}") from None
    return {"episodes": p.n_episodes, "ran": len(pending), "seconds": seconds, "steps": steps, "failed": failed,
            "episodes_per_s": len(pending) / seconds if seconds > 0 else float("nan"),
            "steps_per_s": steps / seconds if seconds > 0 else float("nan")}

