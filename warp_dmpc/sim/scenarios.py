"""Scenarios: a flange path, a duration, the disturbances and the uncertainty of one task.

The six of METHOD section 9 are built in as `a` to `f` for every shipped robot (and any serial arm:
links are chosen by their role along the chain); users add their own in TOML:

    [[scenario]]
    name = "push"
    duration = 6.0
    path = { kind = "circle", plane = "xz", radius = 0.1, period = 3.0 }
    disturbances = [ { link = "forearm_link", profile = "step", force = [0, 0, -30], start = 2.0 } ]
    uncertainty = { payload_mass = 1.0 }

`Randomization` turns one scenario into many seeded episodes (magnitudes, onsets, payloads...).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive, from_dict, load_toml, to_dict
from warp_dmpc.core.constraints import TaskConstraint
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.disturbances import PayloadChange, Uncertainty, WrenchDisturbance
from warp_dmpc.sim.paths import DEFAULT_PATHS, PathSpec, default_paths, motion_plane_normal, via_duration

# Which link plays which role in the scenario table, per shipped robot; other arms by position.
LINK_ROLES = {
    "ur5e": {"shoulder": "shoulder_link", "upper_arm": "upper_arm_link", "forearm": "forearm_link",
             "wrist_1": "wrist_1_link", "wrist_3": "wrist_3_link"},
    "panda": {"shoulder": "link1", "upper_arm": "link2", "forearm": "link4", "wrist_1": "link6", "wrist_3": "link7"},
    "planar2": {"shoulder": "link1", "upper_arm": "link1", "forearm": "link2", "wrist_1": "link2", "wrist_3": "link2"},
}
_ROLE_FRACTION = {"shoulder": 0.0, "upper_arm": 0.2, "forearm": 0.4, "wrist_1": 0.6, "wrist_3": 1.0}


def role_link(robot: RobotModel, role: str) -> str:
    """The link name that plays `role` (shoulder, upper_arm, forearm, wrist_1, wrist_3)."""
    if robot.name in LINK_ROLES:
        return LINK_ROLES[robot.name][role]
    return robot.link_names[int(round(_ROLE_FRACTION[role] * (robot.n - 1)))]


def in_motion_plane(plane_normal: np.ndarray | None, force) -> tuple[float, float, float]:
    """A force direction a planar arm (joint axes all along `plane_normal`) can feel: its
    component along the axis is turned into the plane's horizontal direction; a 3-D arm
    (`plane_normal` None) gets the force as given."""
    force = np.asarray(force, dtype=np.float64)
    if plane_normal is None:
        return tuple(force)
    along = force @ plane_normal
    horizontal = np.cross(plane_normal, [0.0, 0.0, 1.0])
    horizontal = horizontal / np.linalg.norm(horizontal) if np.linalg.norm(horizontal) > 1e-9 else np.array([1.0, 0, 0])
    return tuple(force - along * plane_normal + along * horizontal)


@dataclass(frozen=True)
class Scenario:
    name: str
    duration: float  # s
    path: PathSpec
    disturbances: tuple[WrenchDisturbance, ...] = ()
    uncertainty: Uncertainty = Uncertainty()
    description: str = ""
    constraints: tuple[TaskConstraint, ...] = ()  # task-space half-spaces the planners must keep

    def validate(self, where: str = "") -> None:
        where = where or f"scenario {self.name!r}"
        check_positive(where, duration=self.duration)
        self.path.validate()
        self.uncertainty.validate(f"{where}.uncertainty")
        for i, d in enumerate(self.disturbances):
            d.validate(f"{where}.disturbances[{i}]")
        for i, c in enumerate(self.constraints):
            c.validate(f"{where}.constraints[{i}]")

    def check_links(self, robot: RobotModel) -> None:
        """Every link the scenario names exists on the robot (UnknownLinkError names the choices)."""
        for link in [d.link for d in self.disturbances if d.link != "*"] + list(self.uncertainty.link_scales):
            robot.link_index(link)
        for c in self.constraints:  # a link or the flange site
            robot.point_on(c.link)

    @property
    def onsets(self) -> tuple[float, ...]:
        """Times at which a disturbance starts or the payload changes, sorted."""
        times = {d.start for d in self.disturbances} | {c.time for c in self.uncertainty.payload_changes}
        return tuple(sorted(t for t in times if t < self.duration))


MAX_FACTOR = 10.0  # the largest factor a randomisation range may reach (beyond: a different scenario, not a variation)


@dataclass(frozen=True)
class Randomization:
    """Per-episode seeded variation of a scenario. Each factor is drawn uniformly in its range."""

    magnitude: tuple[float, float] = (0.7, 1.3)  # factor on every wrench's force and torque
    onset_jitter: float = 0.25  # s, every disturbance start and payload change moves by up to this
    payload: tuple[float, float] = (0.7, 1.3)  # factor on every payload mass
    link_mass: tuple[float, float] = (0.95, 1.05)  # factor on link masses and inertias
    damping: tuple[float, float] = (0.8, 1.25)  # factor on joint damping
    gain_error: float = 0.02  # actuator gain error drawn in +-this, added to the scenario's

    def validate(self, where: str = "randomization") -> None:
        for name in ("magnitude", "payload", "link_mass", "damping"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi <= MAX_FACTOR):
                raise ConfigError(f"{where}.{name}: expected factors 0 <= low <= high <= {MAX_FACTOR:g}, got {[lo, hi]}")
        check_non_negative(where, onset_jitter=self.onset_jitter, gain_error=self.gain_error)
        if not self.gain_error < 1:
            raise ConfigError(f"{where}.gain_error: must be below 1 (a gain error of 100% removes the actuator), "
                              f"got {self.gain_error}")

    def apply(self, scenario: Scenario, rng: np.random.Generator) -> Scenario:
        """One random variation of `scenario` (the nominal one when every range is a point)."""

        def draw(bounds):
            return float(rng.uniform(*bounds))

        def jitter(t):
            return max(0.0, t + float(rng.uniform(-self.onset_jitter, self.onset_jitter)))

        disturbances = []
        for d in scenario.disturbances:
            k = draw(self.magnitude)
            start = jitter(d.start)
            end = d.end if not np.isfinite(d.end) else max(start + 1e-3, d.end + (start - d.start))
            disturbances.append(replace(d, force=tuple(k * f for f in d.force),
                                        torque=tuple(k * t for t in d.torque), start=start, end=end))
        u = scenario.uncertainty
        p = draw(self.payload)
        changes = sorted((PayloadChange(jitter(c.time), p * c.mass) for c in u.payload_changes), key=lambda c: c.time)
        uncertainty = replace(
            u,
            payload_mass=p * u.payload_mass,
            payload_changes=tuple(changes),
            link_mass_scale=u.link_mass_scale * draw(self.link_mass),
            damping_scale=u.damping_scale * draw(self.damping),
            actuator_gain_error=u.actuator_gain_error + float(rng.uniform(-self.gain_error, self.gain_error)),
        )
        return replace(scenario, disturbances=tuple(disturbances), uncertainty=uncertainty)


NO_RANDOMIZATION = Randomization((1.0, 1.0), 0.0, (1.0, 1.0), (1.0, 1.0), (1.0, 1.0), 0.0)


UR5E_MOVING_MASS = 16.9949  # kg: the forces and payloads of the table are the UR5e's


def builtin_scenarios(robot: RobotModel, names=None) -> dict[str, Scenario]:
    """The six scenarios of METHOD section 9 for `robot`, keyed "a" to "f" (or those in `names`).

    The table's forces and payloads are the UR5e's; another arm gets them scaled by its moving
    mass (the Panda: x0.99, the 2 kg planar arm: x0.12), so that each task stays within the
    arm's torque limits as it does for the UR5e. A user's arm gets the paths scaled to its reach
    and fitted into its workspace (`paths.default_paths`): only the named ones, as each is checked."""
    paths = default_paths(robot, names)
    k = 1.0 if robot.name == "ur5e" else robot.total_mass / UR5E_MOVING_MASS
    link = lambda role: role_link(robot, role)  # noqa: E731
    normal = motion_plane_normal(robot)
    force = lambda f: tuple(k * c for c in in_motion_plane(normal, f))  # noqa: E731
    table = {
        "a": lambda: Scenario("a", 8.0, paths["a"],
                              (WrenchDisturbance(link("forearm"), "step", force=force((0, 0, -40)), start=2.0),),
                              description="circle, vertical plane; 40 N down on the forearm from t = 2 s"),
        "b": lambda: Scenario("b", 12.0, paths["b"],
                              (WrenchDisturbance(link("wrist_3"), "sinusoid", force=force((0, 30, 0)), frequency=1.0, start=1.5),),
                              description="figure-eight, horizontal plane; 30 N lateral at 1 Hz on wrist 3"),
        "c": lambda: Scenario("c", 8.0, paths["c"],
                              (WrenchDisturbance(link("upper_arm"), "impulse_train", force=force((0, 0, -60)), period=1.5,
                                                 width=0.05, start=1.5),),
                              description="square, vertical plane; 60 N impulses of 50 ms every 1.5 s on the upper arm"),
        "d": lambda: Scenario("d", 8.0, paths["d"],
                              (WrenchDisturbance(link("shoulder"), "ramp", force=force((50, 0, 0)), ramp_time=2.0, start=1.5),),
                              Uncertainty(payload_changes=(PayloadChange(3.0, 2.0 * k),)),
                              description="helix; force ramping to 50 N on the shoulder, 2 kg payload from t = 3 s"),
        "e": lambda: Scenario("e", via_duration(paths["e"]), paths["e"],
                              (WrenchDisturbance(link("wrist_1"), "step", force=force((0, 20, 0)), start=1.0),),
                              Uncertainty(payload_changes=(PayloadChange(_second_via_time(paths["e"]), 3.0 * k),)),
                              description="pick and place through four via points; 3 kg picked at the second, 20 N on wrist 1"),
        "f": lambda: Scenario("f", 8.0, paths["f"],
                              (WrenchDisturbance("*", "noise", force=(25.0 * k, 25.0 * k, 25.0 * k), bandwidth=2.0, start=1.0),),
                              Uncertainty(damping_scale=2.0, friction_loss=0.5 * k),
                              description="line back and forth; band-limited 25 N on every link, doubled damping, 0.5 N m friction"),
    }
    return {key: table[key]() for key in paths}


def _second_via_time(path: PathSpec) -> float:
    """When the via-point path reaches its second point (the pick)."""
    return path.start_time + 2 * path.segment_time


def scenario_from_dict(data: dict, where: str = "scenario") -> Scenario:
    return from_dict(Scenario, data, where)


def load_scenarios(spec: str, robot: RobotModel) -> list[Scenario]:
    """Scenarios from "a,c,f" (built-in names) or a TOML file with [[scenario]] tables."""
    if spec.endswith(".toml") or Path(spec).is_file():
        data = load_toml(spec)
        unknown = set(data) - {"scenario"}
        if unknown:
            raise ConfigError(f"{spec}: unknown top-level key {sorted(unknown)[0]!r}; expected [[scenario]] tables")
        tables = data.get("scenario", [])
        if not tables:
            raise ConfigError(f"{spec}: no [[scenario]] table")
        scenarios = [scenario_from_dict(t, f"{spec}: scenario[{i}]") for i, t in enumerate(tables)]
    else:
        names = [s.strip() for s in spec.split(",") if s.strip()]
        for name in names:
            if name not in DEFAULT_PATHS:
                raise ConfigError(f"unknown scenario {name!r}: expected one of {', '.join(DEFAULT_PATHS)} or a .toml file")
        builtin = builtin_scenarios(robot, names) if names else {}
        scenarios = [builtin[name] for name in names]
    if not scenarios:
        raise ConfigError("no scenario given")
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise ConfigError(f"scenario names repeat: {names}")
    for s in scenarios:
        s.validate()
        s.check_links(robot)
    return scenarios


def scenarios_to_toml_data(scenarios: list[Scenario]) -> dict:
    return {"scenario": [to_dict(s) for s in scenarios]}


__all__ = [
    "LINK_ROLES", "NO_RANDOMIZATION", "Randomization", "Scenario", "builtin_scenarios", "load_scenarios",
    "role_link", "scenario_from_dict", "scenarios_to_toml_data",
]
