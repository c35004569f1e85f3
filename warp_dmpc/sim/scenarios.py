"""Scenarios: a flange path, a duration, the disturbances and the uncertainty of one task.

The six of METHOD section 9 are built in as `a` to `f` for every shipped robot (and any serial arm:
links are chosen by their role along the chain), and three where the constraints bind as `g`
(table), `h` (torque budget) and `i` (work-cell limits); users add their own in TOML:

    [[scenario]]
    name = "push"
    duration = 6.0
    path = { kind = "circle", plane = "xz", radius = 0.1, period = 3.0 }
    disturbances = [ { link = "forearm_link", profile = "step", force = [0, 0, -30], start = 2.0 } ]
    uncertainty = { payload_mass = 1.0 }
    constraints = [ { link = "flange", normal = [0, 0, 1], offset = 0.3 } ]
    joint_limits = [ { joint = "shoulder_pan_joint", lower = -0.5, upper = 0.5, speed = 1.0 } ]

`Randomization` turns one scenario into many seeded episodes (magnitudes, onsets, payloads...).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive, from_dict, load_toml, to_dict
from warp_dmpc.core.constraints import JointLimit, TaskConstraint
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots.model import UR5E_MOVING_MASS, RobotModel
from warp_dmpc.sim.disturbances import PayloadChange, Uncertainty, WrenchDisturbance
from warp_dmpc.sim.paths import (
    DEFAULT_PATHS,
    PathError,
    PathSpec,
    default_paths,
    joint_reference,
    motion_plane_normal,
    path_positions,
    via_duration,
)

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
    joint_limits: tuple[JointLimit, ...] = ()  # a work cell's joint limits, narrower than the arm's

    def validate(self, where: str = "") -> None:
        where = where or f"scenario {self.name!r}"
        check_positive(where, duration=self.duration)
        self.path.validate()
        self.uncertainty.validate(f"{where}.uncertainty")
        for i, d in enumerate(self.disturbances):
            d.validate(f"{where}.disturbances[{i}]")
        for i, c in enumerate(self.constraints):
            c.validate(f"{where}.constraints[{i}]")
        for i, c in enumerate(self.joint_limits):
            c.validate(f"{where}.joint_limits[{i}]")

    def check_links(self, robot: RobotModel) -> None:
        """Every link the scenario names exists on the robot (UnknownLinkError names the choices)."""
        for link in [d.link for d in self.disturbances if d.link != "*"] + list(self.uncertainty.link_scales):
            robot.link_index(link)
        for c in self.constraints:  # a link or the flange site
            robot.point_on(c.link)
        self.controlled_robot(robot)

    @property
    def constrained(self) -> bool:
        """Whether the scenario states limits of its own (task-space constraints or joint limits)."""
        return bool(self.constraints or self.joint_limits)

    def controlled_robot(self, robot: RobotModel) -> RobotModel:
        """The arm as the controllers see it: with the scenario's joint limits (the plant keeps its own)."""
        return robot.with_limits(self.joint_limits)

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


CONSTRAINT_SCENARIOS = ("g", "h", "i")  # where a controller that ignores limits fails
SCENARIOS = DEFAULT_PATHS + CONSTRAINT_SCENARIOS
_PATH_OF = {"g": "a", "h": "b", "i": "f"}  # the constraint scenarios' paths are variations of these
# Scenario h's budget: this share of the torque the reference needs on one joint, the one it loads most
# among those on which holding the path still with the payload takes at most H_HOLD_SHARE of the
# budget. The UR5e's shoulder lift holds it with 78 %; the Panda's joint 2 needed 97 %, leaving no
# torque to move (every controller lost the path), so the Panda's budget is on another joint.
H_BUDGET_SHARE, H_HOLD_SHARE = 0.85, 0.8
# The most of a joint's torque limit scenario i's noise may take (every link pushed its worst way, at
# the reference's poses): the UR5e's 25 N take 72 % of its shoulder lift's 150 N m. The Panda's
# mass-scaled 24.7 N took 106 % of its joint 2's 87 N m: no controller keeps a limit where the noise
# alone can overpower a joint (its inner loop saturated in 19 % of i's steps); fitted, 17 N.
I_NOISE_TORQUE_SHARE = 0.73


def builtin_scenarios(robot: RobotModel, names=None) -> dict[str, Scenario]:
    """The built-in scenarios for `robot` in `names` (default: the six of METHOD section 9, "a" to "f").

    a-f are the six of METHOD section 9. g-i are where the constraints bind (a controller that
    ignores them crosses):
      g "table": a's circle, whose lowest third dips 5 cm (for the UR5e) through a table the flange
        must stay above, under a's 40 N push down on the forearm;
      h "torque budget": b's figure-eight at 1.5 s per loop (smaller where the arm is too slow), a payload at the arm's rated maximum
        picked at 2 s, and a torque budget on the joint that payload loads most: 85 % of the
        torque the reference then needs (the point-mass payload on the nominal model), so the
        reference cannot be followed at full speed in parts of each loop; among the joints that
        can hold the path still with the payload within 80 % of that budget (the Panda's joint 2
        cannot, and its budget goes on joint 5);
      i "limits": f's line at twice its speed, with work-cell joint limits the reference runs
        0.15 rad past (on the joint that moves the flange furthest; half its stroke if that is
        shorter) and 20 % past (the speed limit of the joint that moves the flange fastest) in
        every cycle, under band-limited 25 N on every link (less where that could take more than
        73 % of a joint's torque, about what it takes of the UR5e's: the Panda's 17 N).
    The table's forces and payloads are the UR5e's; another arm gets them scaled by its moving
    mass (the Panda: x0.99, the 2 kg planar arm: x0.12), so that each task stays within the
    arm's torque limits as it does for the UR5e. A user's arm gets the paths scaled to its reach
    and fitted into its workspace (`paths.default_paths`): only the named ones, as each is checked."""
    names = list(DEFAULT_PATHS if names is None else names)
    for name in names:
        if name not in SCENARIOS:
            raise ConfigError(f"unknown scenario {name!r}: expected one of {', '.join(SCENARIOS)} or a .toml file")
    paths = default_paths(robot, sorted({_PATH_OF.get(name, name) for name in names}))
    k = 1.0 if robot.name == "ur5e" else robot.total_mass / UR5E_MOVING_MASS
    link = lambda role: role_link(robot, role)  # noqa: E731
    normal = motion_plane_normal(robot)
    force = lambda f: tuple(k * c for c in in_motion_plane(normal, f))  # noqa: E731
    push_a = lambda: (WrenchDisturbance(link("forearm"), "step", force=force((0, 0, -40)), start=2.0),)  # noqa: E731
    noise = lambda: (WrenchDisturbance("*", "noise", force=(25.0 * k, 25.0 * k, 25.0 * k), bandwidth=2.0, start=1.0),)  # noqa: E731
    table = {
        "a": lambda: Scenario("a", 8.0, paths["a"], push_a(),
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
        "f": lambda: Scenario("f", 8.0, paths["f"], noise(),
                              Uncertainty(damping_scale=2.0, friction_loss=0.5 * k),
                              description="line back and forth; band-limited 25 N on every link, doubled damping, 0.5 N m friction"),
        "g": lambda: _table_scenario(robot, paths["a"], push_a()),
        "h": lambda: _torque_budget_scenario(robot, replace(paths["b"], period=1.5), robot.rated_payload),
        "i": lambda: _limits_scenario(robot, replace(paths["f"], period=paths["f"].period / 2), noise()[0]),
    }
    return {key: table[key]() for key in names}


def _table_scenario(robot: RobotModel, circle: PathSpec, push) -> Scenario:
    duration = 8.0
    pos = path_positions(robot, circle, duration)
    radius = circle.radius
    offset = float(pos[:, 2].min() + radius / 3)  # the circle's lowest third below the table: 5 cm for r = 15 cm
    table = TaskConstraint(link=robot.flange_site, normal=(0.0, 0.0, 1.0), offset=offset)
    return Scenario("g", duration, circle, push, constraints=(table,),
                    description=f"table: a's circle dips {100 * radius / 3:.3g} cm through a table the flange must stay "
                                "above; 40 N down on the forearm from t = 2 s")


def _torque_budget_scenario(robot: RobotModel, eight: PathSpec, payload: float) -> Scenario:
    duration, pick = 8.0, 2.0
    for shrink in (1.0, 0.8, 0.6):  # the eight made smaller where an arm cannot run it at 1.5 s per loop
        try:
            candidate = replace(eight, amplitude=shrink * eight.amplitude)
            ref = joint_reference(robot, candidate, duration, robot.timestep)
            eight = candidate
            break
        except PathError:
            if shrink == 0.6:
                raise
    dyn = ArmDynamics(robot)
    after = ref.t >= pick
    q = ref.q[after]
    jac = dyn.kinematics(q).flange_jac[:, :3]  # [T, 3, n] translational
    tau = dyn.inverse_dynamics(q, ref.qd[after], ref.qdd[after])
    need = np.abs(tau + payload * np.einsum("tkj,tk->tj", jac, ref.flange_acc[after] - robot.gravity)).max(axis=0)
    zeros = np.zeros_like(q)
    hold = np.abs(dyn.inverse_dynamics(q, zeros, zeros) - payload * np.einsum("tkj,k->tj", jac, robot.gravity)).max(axis=0)
    # the joint the task loads most among those that can still hold the path with the payload within
    # the budget (H_HOLD_SHARE of it), so that the path can be followed slower where it must
    holds = hold <= H_HOLD_SHARE * H_BUDGET_SHARE * need
    if not holds.any():
        raise ConfigError(f"scenario h: no joint of {robot.name} holds the path with {payload:g} kg within "
                          f"{H_HOLD_SHARE * 100:.0f} % of a budget of {H_BUDGET_SHARE * 100:.0f} % of what it needs")
    j = int(np.argmax(np.where(holds, need / robot.torque_limit, -np.inf)))
    budget = JointLimit(robot.joint_names[j], torque=float(H_BUDGET_SHARE * need[j]))
    return Scenario("h", duration, eight, (), Uncertainty(payload_changes=(PayloadChange(pick, payload),)),
                    joint_limits=(budget,),
                    description=f"torque budget: b's figure-eight ({eight.amplitude:g} m) at 1.5 s per loop, {payload:g} kg picked at 2 s, "
                                f"{robot.joint_names[j]} limited to {budget.torque:.3g} N m ({H_BUDGET_SHARE * 100:.0f} % of what the "
                                "reference needs)")


def _limits_scenario(robot: RobotModel, line: PathSpec, noise: WrenchDisturbance) -> Scenario:
    duration = 8.0
    ref = joint_reference(robot, line, duration, robot.timestep)
    q0 = ref.q[0]
    reach_up, reach_down = ref.q.max(0) - q0, q0 - ref.q.min(0)
    dyn = ArmDynamics(robot)
    jac = dyn.kinematics(q0[None]).flange_jac[0, :3]
    lever = np.linalg.norm(jac, axis=0)  # m/rad: how far the flange moves per radian of each joint
    j = int(np.argmax(np.maximum(reach_up, reach_down) * lever))  # the joint that moves the flange most
    excursion = max(reach_up[j], reach_down[j])
    if excursion < 0.02:
        raise ConfigError(f"scenario i: the line moves no joint of {robot.name} by 0.02 rad from its start")
    past = min(0.15, excursion / 2)  # rad the reference runs past the range (half the way there on a short stroke)
    position = (JointLimit(robot.joint_names[j], upper=float(ref.q[:, j].max() - past)) if reach_up[j] >= reach_down[j]
                else JointLimit(robot.joint_names[j], lower=float(ref.q[:, j].min() + past)))
    s = int(np.argmax(np.abs(ref.qd).max(0) * lever))  # the joint that moves the flange fastest
    speed = JointLimit(robot.joint_names[s], speed=float(np.abs(ref.qd[:, s]).max() / 1.2))
    limits = (position, speed) if s != j else (replace(position, speed=speed.speed),)
    share = noise_torque_share(dyn, ref.q[::20], noise.force)
    if share > I_NOISE_TORQUE_SHARE:  # the arm has the torque to keep a tube under the noise, as the UR5e has
        noise = replace(noise, force=tuple(f * I_NOISE_TORQUE_SHARE / share for f in noise.force))
    return Scenario("i", duration, line, (noise,), joint_limits=limits,
                    description=f"limits: f's line at twice its speed; {robot.joint_names[j]}'s range {past:.3g} rad short of "
                                f"the reference, {robot.joint_names[s]}'s speed limit 20 % below it; band-limited "
                                f"{noise.force[0]:.3g} N on every link")


def noise_torque_share(dyn: ArmDynamics, q: np.ndarray, force) -> float:
    """The largest share of a joint's torque limit that a force of `force` (N per world axis) on
    every link can take at the configurations q [K, n], each link and axis pushing its worst way:
    max over q and joints of sum_links,axes |J^T f| / torque limit."""
    n, k = dyn.n, len(q)
    pushes = 3 * n + 1  # each link and axis alone, then none: one batched inverse dynamics
    wrench = np.zeros((pushes, k, n, 6))
    for link in range(n):
        wrench[3 * link : 3 * link + 3, :, link, :3] = np.diag(np.asarray(force, dtype=np.float64))[:, None]
    zeros = np.zeros((pushes * k, n))
    tau = dyn.inverse_dynamics(np.tile(q, (pushes, 1)), zeros, zeros, wrench.reshape(pushes * k, n, 6))
    tau = tau.reshape(pushes, k, n)
    reach = np.abs(tau[:-1] - tau[-1]).sum(axis=0)
    return float((reach / dyn.robot.torque_limit).max())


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
        builtin = builtin_scenarios(robot, names) if names else {}  # (unknown names refused there)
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
    "CONSTRAINT_SCENARIOS", "LINK_ROLES", "SCENARIOS", "NO_RANDOMIZATION", "Randomization", "Scenario", "builtin_scenarios", "load_scenarios",
    "role_link", "scenario_from_dict", "scenarios_to_toml_data",
]
