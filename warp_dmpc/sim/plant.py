"""The plant: MuJoCo simulating the real arm, with what the nominal model does not know.

The robot's own MJCF plus a payload body welded at the flange, link masses and inertias scaled,
joint damping and friction changed, an actuator gain error, measurement noise, and external
wrenches on named links with time profiles (METHOD section 1). Torques enter through
`qfrc_applied` (the MJCF's own actuators are disabled, so any serial arm gets the same torque
interface); wrenches through `xfrc_applied`. The plant never imports a controller.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.errors import DmpcError, UnknownLinkError
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.disturbances import Uncertainty, WrenchDisturbance

PAYLOAD_BODY = "dmpc_payload"


class PlantDivergedError(DmpcError):
    """MuJoCo found a non-finite or huge acceleration (and reset its state): the episode is void."""
NOISE_SINUSOIDS = 32  # components of the band-limited noise
_BAD_QACC = int(mujoco.mjtWarning.mjWARN_BADQACC)


class WrenchProfile:
    """s(t) of one disturbance (see `WrenchDisturbance`), per wrench component: [..., 6]."""

    def __init__(self, disturbance: WrenchDisturbance, rng: np.random.Generator):
        self.d = disturbance
        self.amplitude = np.concatenate([disturbance.force, disturbance.torque]).astype(np.float64)
        if disturbance.profile == "noise":
            # Unit-variance band-limited noise: a sum of sinusoids with random frequencies in
            # (0, bandwidth] and random phases, independent per component; smooth and reproducible.
            self.freq = rng.uniform(0.0, disturbance.bandwidth, (NOISE_SINUSOIDS, 6))
            self.phase = rng.uniform(0.0, 2 * np.pi, (NOISE_SINUSOIDS, 6))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """The wrench [T, 6] (force, torque) at the times t [T]."""
        d = self.d
        t = np.asarray(t, dtype=np.float64)
        since = t - d.start
        if d.profile == "step":
            s = np.ones_like(t)
        elif d.profile == "ramp":
            s = np.minimum(1.0, since / d.ramp_time)
        elif d.profile == "sinusoid":
            s = np.sin(2 * np.pi * d.frequency * since + d.phase)
        elif d.profile == "impulse_train":
            s = (np.mod(since, d.period) < d.width).astype(np.float64)
        else:  # noise
            s = None
        active = ((t >= d.start) & (t < d.end)).astype(np.float64)
        if s is None:
            waves = np.cos(2 * np.pi * self.freq[None] * since[:, None, None] + self.phase[None])
            return math.sqrt(2.0 / NOISE_SINUSOIDS) * waves.sum(axis=1) * self.amplitude * active[:, None]
        return (s * active)[:, None] * self.amplitude[None, :]


class Plant:
    """MuJoCo simulation of `robot` under `uncertainty` and `disturbances`, stepped per control step."""

    def __init__(
        self,
        robot: RobotModel,
        uncertainty: Uncertainty = Uncertainty(),
        disturbances: tuple[WrenchDisturbance, ...] = (),
        dt_ctrl: float | None = None,
        seed: int = 0,
    ):
        uncertainty.validate()
        for i, d in enumerate(disturbances):
            d.validate(f"disturbances[{i}]")
        self.robot = robot
        self.uncertainty = uncertainty
        self.model = self._build_model(robot, uncertainty)
        self.data = mujoco.MjData(self.model)
        dt_ctrl = robot.timestep if dt_ctrl is None else dt_ctrl
        substeps = dt_ctrl / robot.timestep
        if dt_ctrl <= 0 or abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
            raise ConfigError(f"dt_ctrl: {dt_ctrl} s is not a positive multiple of the plant step {robot.timestep} s")
        self.dt_ctrl, self.substeps = float(dt_ctrl), int(round(substeps))
        # RobotModel admits only a serial chain of hinges, so its joints are the model's
        # degrees of freedom 0..n-1 in chain order: slices (views into MjData), no fancy indexing.
        joints = self.model.body_jntadr[robot.link_body_ids]
        assert self.model.nv == robot.n and np.array_equal(self.model.jnt_dofadr[joints], np.arange(robot.n))
        self.qadr = self.dofs = slice(0, robot.n)
        self.payload_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, PAYLOAD_BODY)
        self._limit = np.where(np.isfinite(robot.torque_limit), robot.torque_limit, np.inf)
        self._neg_limit = -self._limit
        self._gain = 1.0 + uncertainty.actuator_gain_error
        self._offset = uncertainty.torque_offset
        self._dt_sim = robot.timestep
        self._qfrc_view = self.data.qfrc_applied[self.dofs]
        self._qacc_view = self.data.qacc[self.dofs]
        self._qpos_view, self._qvel_view = self.data.qpos[self.qadr], self.data.qvel[self.dofs]
        self._bad_qacc = self.data.warning[_BAD_QACC]  # a view: MuJoCo counts diverged steps here
        rng = np.random.default_rng(seed)
        self.noise_rng = np.random.default_rng(rng.integers(2**63))
        self.disturbances = []  # (link index, profile)
        for d in disturbances:
            links = range(robot.n) if d.link == "*" else [self._link(d.link)]
            for link in links:
                self.disturbances.append((link, WrenchProfile(d, np.random.default_rng(rng.integers(2**63)))))
        self.reset(robot.home_q)

    @staticmethod
    def _build_model(robot: RobotModel, u: Uncertainty) -> mujoco.MjModel:
        spec = mujoco.MjSpec.from_file(str(robot.mjcf_path))
        site = spec.site(robot.flange_site)
        payload = site.parent.add_body(name=PAYLOAD_BODY, pos=site.pos, quat=site.quat)
        payload.explicitinertial = True
        payload.ipos = list(u.payload_com)
        payload.mass = 0.0
        payload.inertia = [0.0, 0.0, 0.0]
        model = spec.compile()
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        for body, (link, _) in robot.body_to_link.items():
            if link < 0:
                continue
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
            scale = u.link_mass_scale * u.link_scales.get(robot.link_names[link], 1.0)
            model.body_mass[b] *= scale
            model.body_inertia[b] *= scale
        unknown = set(u.link_scales) - set(robot.link_names)
        if unknown:
            raise UnknownLinkError(
                f"uncertainty.link_scales: unknown link {sorted(unknown)[0]!r} of robot {robot.name}: "
                f"expected one of {', '.join(robot.link_names)}"
            )
        model.dof_damping[:] *= u.damping_scale
        model.dof_frictionloss[:] = model.dof_frictionloss * u.friction_scale + u.friction_loss
        return model

    def _link(self, name: str) -> int:
        if name not in self.robot.link_names:
            raise UnknownLinkError(
                f"unknown link {name!r} of robot {self.robot.name}: expected one of {', '.join(self.robot.link_names)} or '*'"
            )
        return self.robot.link_names.index(name)

    def set_payload(self, mass: float) -> None:
        """Put a solid sphere of `mass` kg on the flange (0 removes it)."""
        radius = self.uncertainty.payload_radius
        self.model.body_mass[self.payload_id] = mass
        self.model.body_inertia[self.payload_id] = 0.4 * mass * radius**2

    @property
    def payload_mass(self) -> float:
        return float(self.model.body_mass[self.payload_id])

    def reset(self, q, qd=None) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qadr] = q
        self.data.qvel[self.dofs] = 0.0 if qd is None else qd
        self._sim_steps = 0  # time = steps * dt_sim: no drift from adding dt
        self.time = 0.0
        self._xfrc = np.zeros((0, self.model.nbody, 6))
        self._xfrc_index = 0
        self._noise = np.zeros((0, 2, self.robot.n))
        self._step_index = 0
        self.set_payload(self.uncertainty.payload_mass)
        self._pending_payload = list(self.uncertainty.payload_changes)
        self._next_payload_time = -math.inf
        self._apply_payload_changes()
        mujoco.mj_forward(self.model, self.data)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    @property
    def qd(self) -> np.ndarray:
        return self.data.qvel[self.dofs].copy()

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) as the sensors report them, with the measurement noise (drawn per control
        step: within a schedule from its precomputed draws, outside one afresh)."""
        q, qd = self._qpos_view, self._qvel_view
        if self._step_index < len(self._noise):
            noise = self._noise[self._step_index]
            return q + noise[0], qd + noise[1]
        noise = self._draw_noise(1)[0]
        return q + noise[0], qd + noise[1]

    def _draw_noise(self, steps: int) -> np.ndarray:
        """Measurement noise of `steps` control steps: [steps, 2, n] (q row, qd row)."""
        u, n = self.uncertainty, self.robot.n
        noise = np.zeros((steps, 2, n))
        if u.q_noise_std > 0:
            noise[:, 0] = self.noise_rng.normal(0.0, u.q_noise_std, (steps, n))
        if u.qd_noise_std > 0:
            noise[:, 1] = self.noise_rng.normal(0.0, u.qd_noise_std, (steps, n))
        return noise

    def link_wrenches(self, t: np.ndarray) -> np.ndarray:
        """The external wrench on each link at the times t [T]: [T, n, 6]."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        wrench = np.zeros((len(t), self.robot.n, 6))
        for link, profile in self.disturbances:
            wrench[:, link] += profile(t)
        return wrench

    def schedule(self, control_steps: int) -> np.ndarray:
        """Precompute the wrenches of the next `control_steps` steps from the current time (so a
        step costs little more than mj_step) and return them per control step, [steps, n, 6]:
        the mean over each step's substeps, which is what acts on the arm over the step."""
        times = (self._sim_steps + np.arange(control_steps * self.substeps)) * self.robot.timestep
        wrench = self.link_wrenches(times)
        self._xfrc = np.zeros((len(times), self.model.nbody, 6))
        self._xfrc[:, self.robot.link_body_ids] = wrench
        self._xfrc_index = 0
        self._noise = self._draw_noise(control_steps)
        self._step_index = 0
        return wrench.reshape(control_steps, self.substeps, self.robot.n, 6).mean(axis=1)

    def step(self, tau_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply the commanded torque [n] for one control step (held over the substeps).

        Returns (tau_applied [n]: what the actuators produced, qdd [n]: the true acceleration,
        mean over the substeps). Wrenches come from `schedule`; without one, none act. This is
        the hot loop of data generation: slices instead of fancy indexing, no temporaries."""
        d = self.data
        tau = self._qfrc_view  # the torque is clipped in place in MuJoCo's own buffer
        if self._gain != 1.0 or self._offset != 0.0:
            tau_cmd = np.multiply(tau_cmd, self._gain) + self._offset
        np.maximum(tau_cmd, self._neg_limit, out=tau)
        np.minimum(tau, self._limit, out=tau)
        qdd = None
        for _ in range(self.substeps):
            i = self._xfrc_index
            if i < len(self._xfrc):
                d.xfrc_applied[:] = self._xfrc[i]
                self._xfrc_index = i + 1
            elif i == len(self._xfrc):  # past the schedule: no wrench (cleared once)
                d.xfrc_applied[:] = 0.0
                self._xfrc_index = i + 1
            mujoco.mj_step(self.model, d)
            if self._bad_qacc.number:
                raise PlantDivergedError(
                    f"the simulation diverged at t = {self.time:.3f} s (MuJoCo: non-finite or huge acceleration)"
                )
            qdd = self._qacc_view.copy() if qdd is None else qdd + self._qacc_view
            self._sim_steps += 1
            self.time = self._sim_steps * self._dt_sim
            if self.time >= self._next_payload_time:  # due changes hold from this instant on
                self._apply_payload_changes()
        if self.substeps > 1:
            qdd /= self.substeps
        self._step_index += 1
        return tau.copy(), qdd

    def _apply_payload_changes(self) -> None:
        while self._pending_payload and self._pending_payload[0].time <= self.time + 1e-12:
            self.set_payload(self._pending_payload.pop(0).mass)
        self._next_payload_time = self._pending_payload[0].time - 1e-12 if self._pending_payload else math.inf
