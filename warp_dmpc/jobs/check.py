"""Compare the Warp kernels with MuJoCo on random states: how a user confirms their arm is modelled right.

MuJoCo is run with actuation, contacts, joint limits and friction loss disabled, and with its Euler
integrator: what remains is the rigid-body dynamics with armature, damping, springs, gravity and
`xfrc_applied`, which is exactly what the Warp model holds. `compare_with_mujoco` returns every
error with its tolerance; `dmpc check` prints them and fails beyond tolerance.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from warp_dmpc.core.config import check_fits
from warp_dmpc.core.errors import DmpcError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots.model import RobotModel

# Errors are float64 round-off (1e-13 and below) on the shipped robots; the bounds leave room
# for ill-conditioned user models while still catching any modelling mistake.
TOLERANCES = {
    "qacc_rel": 1e-5,  # ||qdd - qacc|| / ||qacc|| per sample
    "inverse_rel": 1e-6,  # ||tau_rnea - qfrc_inverse|| / max(||qfrc_inverse||, 1 N m)
    "mass_matrix_rel": 1e-8,  # max |M - qM| / max |qM|
    "link_pos_m": 1e-6,
    "link_rot": 1e-6,  # max abs difference of rotation matrix entries
    "flange_pos_m": 1e-6,
    "flange_rot": 1e-6,
    "flange_jac": 1e-6,  # max abs difference of jacp (m/rad) and jacr (1)
    "step_state": 1e-9,  # one mj_step, max abs difference of (q, qd)
    "rollout_state": 1e-6,  # 100 mj_steps
}
ROLLOUT_STEPS = 100


@dataclass
class CheckReport:
    robot: str
    mjcf: str
    samples: int
    errors: dict[str, float]
    tolerances: dict[str, float]
    notes: list[str]

    @property
    def failures(self) -> list[str]:
        return [k for k, v in self.errors.items() if not v <= self.tolerances[k]]

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict:
        return {**asdict(self), "ok": self.ok, "failures": self.failures}


def reference_mjmodel(robot: RobotModel) -> mujoco.MjModel:
    """The robot's MuJoCo model reduced to what the Warp kernels model (see module docstring)."""
    m = robot.mjmodel()
    off = mujoco.mjtDisableBit
    m.opt.disableflags |= int(off.mjDSBL_ACTUATION | off.mjDSBL_CONTACT | off.mjDSBL_LIMIT | off.mjDSBL_FRICTIONLOSS)
    m.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_INVDISCRETE)  # mj_inverse in continuous time
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    return m


def transition_mjmodel(robot: RobotModel, dt: float) -> mujoco.MjModel:
    """`reference_mjmodel` stepped at dt with the torques through its gear-1 motors, their ranges
    lifted: the model whose `mjd_transitionFD` is the prediction model's stage Jacobian."""
    m = reference_mjmodel(robot)
    m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    m.opt.timestep = dt
    m.actuator_ctrllimited[:] = 0
    m.jnt_actfrclimited[:] = 0
    return m


def random_states(robot: RobotModel, samples: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random q in the joint ranges, qd, torques within the limits, and link wrenches."""
    rng = np.random.default_rng(seed)
    n = robot.n
    lo = np.maximum(robot.joint_range[:, 0], -np.pi)
    hi = np.minimum(robot.joint_range[:, 1], np.pi)
    speed = np.minimum(robot.velocity_limit, 2.0)
    torque = np.minimum(robot.torque_limit, 50.0)
    return {
        "q": rng.uniform(lo, hi, (samples, n)),
        "qd": rng.uniform(-speed, speed, (samples, n)),
        "tau": rng.uniform(-torque, torque, (samples, n)),
        "qdd": rng.normal(0.0, 2.0, (samples, n)),
        "wrench": np.concatenate(
            [rng.normal(0.0, 20.0, (samples, n, 3)), rng.normal(0.0, 2.0, (samples, n, 3))], axis=2
        ),
    }


def chain_indices(m: mujoco.MjModel, robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's qpos and qvel addresses of the robot's joints, in chain order."""
    joints = m.body_jntadr[robot.link_body_ids]
    return m.jnt_qposadr[joints], m.jnt_dofadr[joints]


def _set(m, d, robot, q, qd, tau=None, wrench=None):
    qadr, dofs = chain_indices(m, robot)
    d.qpos[:] = 0.0
    d.qvel[:] = 0.0
    d.qfrc_applied[:] = 0.0
    d.xfrc_applied[:] = 0.0
    d.qpos[qadr] = q
    d.qvel[dofs] = qd
    if tau is not None:
        d.qfrc_applied[dofs] = tau
    if wrench is not None:
        d.xfrc_applied[robot.link_body_ids] = wrench


def compare_with_mujoco(robot: RobotModel, samples: int = 200, seed: int = 0, device: str = "cpu") -> CheckReport:
    """Every kernel against MuJoCo on `samples` random states; errors are maxima over samples."""
    if samples < 1 or seed < 0:
        raise DmpcError(f"check needs samples >= 1 and seed >= 0, got samples={samples}, seed={seed}")
    n, links = robot.n, len(robot.link_names)  # per sample: states, torques, wrenches, M, kinematics, twice
    check_fits("--samples", 2 * 8 * samples * (12 * n + n * n + 24 * links), f"{samples:,} samples")
    m = reference_mjmodel(robot)
    d = mujoco.MjData(m)
    n = robot.n
    qadr, dofs = chain_indices(m, robot)
    dyn = ArmDynamics(robot, device)
    s = random_states(robot, samples, seed)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, robot.flange_site)

    qdd = dyn.forward_dynamics(s["q"], s["qd"], s["tau"], s["wrench"])
    tau_id = dyn.inverse_dynamics(s["q"], s["qd"], s["qdd"])
    mass = dyn.mass_matrix(s["q"])
    kin = dyn.kinematics(s["q"])
    x0 = np.concatenate([s["q"], s["qd"]], axis=1)
    x_step = dyn.rollout(x0, s["tau"][:, None], s["wrench"][:, None])

    err = dict.fromkeys(TOLERANCES, 0.0)
    full_m = np.zeros((m.nv, m.nv))
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for k in range(samples):
        _set(m, d, robot, s["q"][k], s["qd"][k], s["tau"][k], s["wrench"][k])
        mujoco.mj_forward(m, d)
        qacc = d.qacc[dofs]
        err["qacc_rel"] = max(err["qacc_rel"], np.linalg.norm(qdd[k] - qacc) / max(np.linalg.norm(qacc), 1e-12))
        mujoco.mj_fullM(m, d, full_m)
        full = full_m[np.ix_(dofs, dofs)]
        err["mass_matrix_rel"] = max(err["mass_matrix_rel"], np.abs(mass[k] - full).max() / np.abs(full).max())
        err["link_pos_m"] = max(err["link_pos_m"], np.abs(kin.link_pos[k] - d.xpos[robot.link_body_ids]).max())
        err["link_rot"] = max(
            err["link_rot"], np.abs(kin.link_rot[k].reshape(n, 9) - d.xmat[robot.link_body_ids]).max()
        )
        err["flange_pos_m"] = max(err["flange_pos_m"], np.abs(kin.flange_pos[k] - d.site_xpos[site]).max())
        err["flange_rot"] = max(err["flange_rot"], np.abs(kin.flange_rot[k].reshape(9) - d.site_xmat[site]).max())
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        jac = np.vstack([jacp[:, dofs], jacr[:, dofs]])
        err["flange_jac"] = max(err["flange_jac"], np.abs(kin.flange_jac[k] - jac).max())
        mujoco.mj_step(m, d)
        state = np.concatenate([d.qpos[qadr], d.qvel[dofs]])
        err["step_state"] = max(err["step_state"], np.abs(x_step[k, 1] - state).max())

        _set(m, d, robot, s["q"][k], s["qd"][k])
        d.qacc[dofs] = s["qdd"][k]
        mujoco.mj_inverse(m, d)
        ref = d.qfrc_inverse[dofs]
        err["inverse_rel"] = max(err["inverse_rel"], np.linalg.norm(tau_id[k] - ref) / max(np.linalg.norm(ref), 1.0))

    err["rollout_state"] = rollout_error(robot, m, dyn, s, steps=ROLLOUT_STEPS, count=min(samples, 8))
    notes = []
    if robot.integrator != "Euler":
        notes.append(f"the model's integrator is {robot.integrator}; the Warp rollout and this check use Euler")
    if np.any(robot.frictionloss > 0):
        notes.append("the model has joint friction loss; MuJoCo treats it as a constraint, the Warp model leaves it out")
    free = [name for name, limit in zip(robot.joint_names, robot.torque_limit) if not np.isfinite(limit)]
    if free:
        notes.append(f"no torque limit on {', '.join(free)} (no torque motor with a range, no actuatorfrcrange): "
                     "the controllers and the MPC's torque bounds leave those joints unlimited")
    return CheckReport(robot.name, str(robot.mjcf_path), samples, err, dict(TOLERANCES), notes)


def rollout_error(robot: RobotModel, m: mujoco.MjModel, dyn: ArmDynamics, s: dict, steps: int, count: int) -> float:
    """Max abs state difference over `steps` mj_steps from `count` of the random states.

    Torques are scaled down to a tenth so the arm stays near its sampled state over the run."""
    rng = np.random.default_rng(1)
    d = mujoco.MjData(m)
    n = robot.n
    qadr, dofs = chain_indices(m, robot)
    tau = 0.1 * s["tau"][:count, None, :] * rng.uniform(0.5, 1.5, (count, steps, n))
    wrench = 0.1 * np.repeat(s["wrench"][:count, None], steps, axis=1)
    x = dyn.rollout(np.concatenate([s["q"][:count], s["qd"][:count]], axis=1), tau, wrench)
    worst = 0.0
    for k in range(count):
        _set(m, d, robot, s["q"][k], s["qd"][k])
        for t in range(steps):
            d.qfrc_applied[dofs] = tau[k, t]
            d.xfrc_applied[robot.link_body_ids] = wrench[k, t]
            mujoco.mj_step(m, d)
            worst = max(worst, np.abs(x[k, t + 1] - np.concatenate([d.qpos[qadr], d.qvel[dofs]])).max())
    return worst
