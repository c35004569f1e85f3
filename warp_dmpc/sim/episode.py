"""The closed loop: a controller on the plant over a scenario, recorded step by step.

generate, train and evaluate all run episodes through `run_episode` (simulated time); sim/realtime.py
runs the same loop paced by the wall clock. These are the only two modules where the plant and a
controller meet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.control.base import Controller
from warp_dmpc.control.registry import ControllerConfig, build_controller, with_constraints
from warp_dmpc.core.reference import JointReference
from warp_dmpc.datasets.schema import resolve_shapes
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.scenarios import Scenario


def episode_fields(n: int) -> dict[str, tuple[int, ...]]:
    """Per-step shape of every recorded field: the dataset schema's fields for n joints."""
    return resolve_shapes(n)


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything one episode depends on: the same spec gives the same arrays."""

    scenario: Scenario  # already randomised
    seed: int
    dt_ctrl: float
    controller: ControllerConfig


_LIMITED: dict = {}  # (the arm's dynamics, a scenario's joint limits) -> the dynamics with them


def controlled_dynamics(dyn: ArmDynamics, scenario: Scenario) -> ArmDynamics:
    """The nominal model a scenario's controllers run on: the arm with the scenario's joint limits
    (a work cell's, `Scenario.joint_limits`) or, without any, `dyn` itself."""
    if not scenario.joint_limits:
        return dyn
    key = (id(dyn), scenario.joint_limits)
    if key not in _LIMITED:
        _LIMITED[key] = (dyn, ArmDynamics(scenario.controlled_robot(dyn.robot), dyn.device))  # dyn kept: id stays its
    return _LIMITED[key][1]


def scenario_controller(dyn: ArmDynamics, config: ControllerConfig, scenario: Scenario, dt: float, seed: int,
                        **kwargs) -> Controller:
    """`config` built for `scenario`: on the arm with its joint limits, its task-space constraints
    given to the planners that keep them (kwargs: build_controller's fhat, value_term)."""
    return build_controller(controlled_dynamics(dyn, scenario), with_constraints(config, scenario.constraints), dt,
                            seed, **kwargs)


def run_episode(robot: RobotModel, dyn: ArmDynamics, reference: JointReference, spec: EpisodeSpec,
                controller: Controller | None = None) -> dict[str, np.ndarray]:
    """Run one episode and return its record: {field: array [T, *shape]} (float64).

    `controller`: one already built (to inspect it afterwards, or started from a trained model);
    by default the spec's, seeded."""
    scenario = spec.scenario
    steps = reference.steps  # the samples after them are the planners' preview of the path
    seeds = np.random.SeedSequence(spec.seed).spawn(2)
    plant = Plant(robot, scenario.uncertainty, scenario.disturbances, spec.dt_ctrl, seed=int(seeds[0].generate_state(1)[0]))
    if controller is None:
        controller = scenario_controller(dyn, spec.controller, scenario, spec.dt_ctrl, int(seeds[1].generate_state(1)[0]))
    plant.reset(reference.q[0], reference.qd[0])
    wrench = plant.schedule(steps)
    controller.reset(reference)

    n = robot.n
    rec = {name: np.zeros((steps, *shape)) for name, shape in episode_fields(n).items()}
    for k in range(steps):
        rec["q"][k], rec["qd"][k] = plant.q, plant.qd
        q_m, qd_m = plant.measure()
        rec["q_meas"][k], rec["qd_meas"][k] = q_m, qd_m
        rec["payload_mass"][k] = plant.payload_mass
        tau, info = controller.step(k, q_m, qd_m)
        rec["fault"][k] = bool(info.fault)
        rec["tau"][k] = tau
        rec["tau_applied"][k], rec["qdd"][k] = plant.step(tau)

    return finish_record(rec, robot, dyn, reference, wrench)


def finish_record(rec: dict[str, np.ndarray], robot: RobotModel, dyn: ArmDynamics, reference: JointReference,
                  wrench: np.ndarray) -> dict[str, np.ndarray]:
    """An episode's record completed from what its loop recorded (q, qd, the measurements, tau,
    tau_applied, qdd, fault, payload_mass) and the wrenches per control step [T, n, 6]: the
    reference, the saturation, and what the nominal model says of the motion."""
    steps, n = len(rec["q"]), robot.n
    rec["saturated"][:] = np.any(np.abs(rec["tau"]) >= robot.torque_limit - 1e-9, axis=1)
    rec["t"][:] = reference.t[:steps]
    rec["wrench"][:] = wrench
    rec["q_ref"][:], rec["qd_ref"][:], rec["qdd_ref"][:] = (reference.q[:steps], reference.qd[:steps],
                                                            reference.qdd[:steps])
    rec["flange_ref"][:] = reference.flange_pos[:steps]
    # Batched over the episode on the nominal Warp model (its kinematics are the plant's):
    zeros = np.zeros((steps, n))
    rec["tau_ext"][:] = dyn.inverse_dynamics(rec["q"], zeros, zeros) - dyn.inverse_dynamics(rec["q"], zeros, zeros, wrench)
    # What the nominal model misses: M qdd + h of the nominal model minus the commanded torque.
    rec["tau_mismatch"][:] = dyn.inverse_dynamics(rec["q"], rec["qd"], rec["qdd"]) - rec["tau"]
    rec["flange_pos"][:] = dyn.kinematics(rec["q"]).flange_pos
    return rec
