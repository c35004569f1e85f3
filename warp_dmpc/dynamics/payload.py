"""A payload on the flange as four inertial parameters, and their estimate from the torque the inner loop adds.

A point mass m at c (the flange frame) needs the joint torque
    tau_p = J_c^T m (a_c - g),   a_c = a_f + alpha x r + omega x (omega x r),   r = R c,
which, dropping the terms of order m |c|^2 (the moment of the inertial forces about the flange,
0.3 % of the gravity moment for 5 cm at 10 rad/s^2), is linear in theta = (m, m c):
    tau_p = Y(q, qd, qdd) theta,
    Y_0 = J_v^T (a_f - g),   Y_i = J_v^T (alpha x e_i + omega x (omega x e_i)) + J_w^T (e_i x (a_f - g)),
e_i the flange's axes in the world (the regressor of Atkeson, An and Hollerbach 1986, for one body).
Y is quadratic in qd and linear in qdd, so a path passed at a rate sigma needs sigma^2 of its
inertial part and all of its gravity: what time scaling needs to know of a payload.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive
from warp_dmpc.dynamics.arm import ArmDynamics

PARAMETERS = 4  # m, and m c along the flange's x, y, z
_DT = 1e-5  # s, the central difference of the flange Jacobian along qd (J-dot qd)
_CHUNK = 256  # samples of a path whose regressors are computed together, when the first of them is asked for


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis, broadcast (np.cross's axis handling costs more than the product on a few rows)."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def payload_regressor(dyn: ArmDynamics, q, qd, qdd) -> np.ndarray:
    """Y [K, n, 4] with tau_p = Y theta for a payload theta = (m, m c) at the flange (c in its frame)."""
    q, qd, qdd = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (q, qd, qdd))
    K = len(q)
    kin = dyn.kinematics(np.concatenate([q, q + _DT * qd, q - _DT * qd]))
    jac = kin.flange_jac[:K]
    jac_dot = (kin.flange_jac[K: 2 * K] - kin.flange_jac[2 * K:]) / (2 * _DT)
    acc = jac @ qdd[:, :, None] + jac_dot @ qd[:, :, None]  # [K, 6, 1] a_f and alpha
    lin, alpha = acc[:, None, :3, 0] - dyn.robot.gravity, acc[:, None, 3:, 0]  # [K, 1, 3]
    omega = (jac[:, 3:] @ qd[:, :, None])[:, None, :, 0]
    axes = kin.flange_rot[:K].transpose(0, 2, 1)  # [K, 3 axes, 3]
    force = _cross(alpha, axes) + _cross(omega, _cross(omega, axes))  # [K, 3 axes, 3]
    jv_t, jw_t = jac[:, :3].transpose(0, 2, 1), jac[:, 3:].transpose(0, 2, 1)  # [K, n, 3]
    y = np.empty((K, dyn.n, PARAMETERS))
    y[:, :, 0] = (jv_t @ lin.transpose(0, 2, 1))[:, :, 0]
    y[:, :, 1:] = jv_t @ force.transpose(0, 2, 1) + jw_t @ _cross(axes, lin).transpose(0, 2, 1)
    return y


def payload_torque(dyn: ArmDynamics, theta, q, qd, qdd) -> np.ndarray:
    """[K, n] the torque the payload theta = (m, m c) needs at (q, qd, qdd)."""
    return payload_regressor(dyn, q, qd, qdd) @ np.asarray(theta, dtype=np.float64)


@dataclass(frozen=True)
class PayloadEstimateConfig:
    window: float = 0.3  # s, the least squares' exponential forgetting: a picked payload is known after about this
    regularisation: float = 1e-3  # the least squares' ridge, relative to each parameter's own squared regressor:
    # a little shrinkage of what the motion does not excite
    reach: float = 0.2  # m, the farthest from the flange a payload's centre of mass is taken to be: its offset is
    # excited only by the flange's turning, and unbounded, the fit explained a torque step at a pick (Panda, e) or
    # a force on another link with a centre of mass metres out (-63 m), whose torque on the path ahead then
    # slowed a path the arm had the torque for
    max_mass: float = 3.0  # share of the arm's rated payload (RobotModel.rated_payload) the identified mass is
    # bounded by (its centre of mass kept): three times what the maker rates the arm for is no payload it carries
    # but a force elsewhere fitted as one. Unbounded, the 320 N push of the sweep's 8x on scenario a was fitted as
    # 17.2 kg on the UR5e's flange and the path slowed to 0.35 of its speed, where the arm had the torque for it
    # (0.025 mm in the final window with the bound, 98 mm behind the reference's time without); the built-in
    # episodes a-i (nominal, and g-i's randomised trials) identify at most 1.67x the rated payload
    reserve: float = 1.0  # share of the arm's rated payload (RobotModel.rated_payload, in `dmpc robots`) the torque
    # budget keeps for a payload not yet seen: the path must keep every limit both with the payload identified and
    # with this mass on the flange (0: with the identified one alone, which learns of a pick only after it, as the
    # arm saturates: on h 1.1-5.2 % of the UR5e's steps and 1.9-8.2 % of the Panda's, against none with it)
    reserve_offset: float = 0.05  # m, the reserve's centre of mass at the flange and this far out along each of the
    # flange's six axis directions: every payload up to the mass, centred within this 1-norm of the flange, is kept

    def validate(self, where: str = "payload") -> None:
        check_positive(where, window=self.window, reach=self.reach, max_mass=self.max_mass)
        check_non_negative(where, reserve=self.reserve, reserve_offset=self.reserve_offset)
        if not self.regularisation >= 0:
            raise ConfigError(f"{where}.regularisation: must be >= 0, got {self.regularisation}")


class PayloadEstimator:
    """Recursive least squares with exponential forgetting of theta from samples of the torque a
    payload is seen to need (the inner loop's compensation -M f_hat) at the states it was applied in.
    Whatever else that torque holds (an external force, a mass error of the links) is fitted as the
    payload that explains it best."""

    def __init__(self, dyn: ArmDynamics, config: PayloadEstimateConfig | None = None):
        self.dyn, self.config = dyn, config or PayloadEstimateConfig()
        self._max_mass = self.config.max_mass * dyn.robot.rated_payload
        mass, out = self.config.reserve * dyn.robot.rated_payload, self.config.reserve_offset
        offsets = np.concatenate([np.zeros((1, 3)), out * np.eye(3), -out * np.eye(3)])  # [7, 3]
        # the reserve's thetas (m, m c): fixed by the config and the arm, so made once
        self._reserve = (mass * np.concatenate([np.ones((7, 1)), offsets], axis=1) if mass > 0.0
                         else np.zeros((0, PARAMETERS)))
        self.reset()

    def reset(self) -> None:
        self._normal = np.zeros((PARAMETERS, PARAMETERS))
        self._moment = np.zeros(PARAMETERS)
        self.theta = np.zeros(PARAMETERS)

    @property
    def mass(self) -> float:
        return float(self.theta[0])

    def update(self, q, qd, qdd, torque, dt: float) -> np.ndarray:
        """Fold in one sample (torque [n] seen at q, qd, qdd [n]) dt seconds after the last; the estimate.
        A sample with a non-finite value is passed over (it would poison every estimate after it)."""
        torque = np.asarray(torque, dtype=np.float64)
        if not (np.isfinite(torque).all() and all(np.isfinite(a).all() for a in (q, qd, qdd))):
            return self.theta
        y = payload_regressor(self.dyn, q, qd, qdd)[0]
        keep = np.exp(-dt / self.config.window)
        self._normal = keep * self._normal + y.T @ y
        self._moment = keep * self._moment + y.T @ torque
        self.theta = self._fit()
        return self.theta

    def _fit(self) -> np.ndarray:
        """The ridge least squares' theta with m >= 0 and |c| <= reach: where the offset passes it, the
        fit whose offset is penalised by the multiplier mu that puts it on the bound (regula falsi on log mu,
        Illinois' variant; as mu grows m c goes to 0, so the bound is met)."""
        normal = self._normal + np.diag(self.config.regularisation * np.diag(self._normal) + 1e-12)
        offset = np.diag([0.0, 1.0, 1.0, 1.0]) * (np.trace(normal) + 1e-12)

        def solve(mu: float) -> np.ndarray:
            return np.linalg.solve(normal + mu * offset, self._moment)

        def excess(theta: np.ndarray) -> float:  # > 0 outside the reach
            return float(np.linalg.norm(theta[1:]) - self.config.reach * max(theta[0], 0.0))

        theta = solve(0.0)
        if excess(theta) > 0.0:
            (lo, f_lo), hi = (-12.0, excess(solve(1e-12))), 6.0  # log10 mu: outside, inside
            theta = solve(10.0 ** hi)
            f_hi = excess(theta)
            if f_hi > 0.0:
                return np.zeros(PARAMETERS)  # (no positive mass explains it)
            side = 0
            for _ in range(40):
                mid = hi - f_hi * (hi - lo) / (f_hi - f_lo) if f_lo > 0.0 else 0.5 * (lo + hi)
                trial = solve(10.0 ** mid)
                f_mid = excess(trial)
                if f_mid > 0.0:
                    lo, f_lo = mid, f_mid
                    f_hi, side = (0.5 * f_hi, 1) if side == 1 else (f_hi, 1)  # (Illinois: halve the end kept)
                else:
                    hi, f_hi, theta = mid, f_mid, trial
                    f_lo, side = (0.5 * f_lo, -1) if side == -1 else (f_lo, -1)
                if -f_hi <= 1e-7 * self.config.reach * theta[0] or hi - lo < 1e-9:
                    break
        if theta[0] <= 0.0:  # no negative mass: the torque then holds no payload
            return np.zeros(PARAMETERS)
        if theta[0] > self._max_mass:  # (m c scaled with m: the centre of mass as fitted)
            theta = theta * (self._max_mass / theta[0])
        return theta

    @property
    def budgeted(self) -> np.ndarray:
        """[P, 4] the payloads a torque budget must carry: the one identified, and where the config keeps a
        reserve its mass at the flange and `reserve_offset` out along each of the flange's axes, both ways (the
        torque is linear in theta, so a payload between these keeps the limits too)."""
        return np.concatenate([self.theta[None], self._reserve])

    def torque(self, q, qd, qdd) -> np.ndarray:
        """[K, n] the estimated payload's torque at (q, qd, qdd) [K, n]."""
        return payload_torque(self.dyn, self.theta, q, qd, qdd)


class PathRegressors:
    """The payload regressor along a sampled path (q, qd, qdd [T, n]), at rest and at full rate,
    computed once per sample (in chunks from the first asked for): the time scaling reads the same
    samples ahead at every replan, and only the payload's estimate changes between them."""

    def __init__(self, dyn: ArmDynamics, path, chunk: int = _CHUNK):
        self.dyn, self.path, self.chunk = dyn, path, chunk  # chunk 1: only the samples asked for (a one-off)
        T = len(path.q)
        self._y = np.zeros((2, T, dyn.n, PARAMETERS))  # at rest (gravity only), at rate 1
        self._known = np.zeros(T, dtype=bool)

    def at(self, idx: np.ndarray, rates) -> np.ndarray:
        """[len(rates), S, n, 4] the regressor at samples `idx` [S] passed at each of `rates`
        (Y(q, s qd, s^2 qdd) = Y_rest + s^2 (Y_1 - Y_rest): quadratic in qd, linear in qdd)."""
        idx = np.asarray(idx, dtype=int)
        missing = idx[~self._known[idx]]
        if len(missing):
            # each missing sample and the chunk - 1 after it (overlapping windows: one span from the first)
            span = np.unique(np.minimum((missing[:, None] + np.arange(self.chunk)).ravel(), len(self._known) - 1))
            new = span[~self._known[span]]
            p = self.path
            zeros = np.zeros_like(p.qd[new])
            y = payload_regressor(self.dyn, np.concatenate([p.q[new], p.q[new]]),
                                  np.concatenate([zeros, p.qd[new]]), np.concatenate([zeros, p.qdd[new]]))
            self._y[0, new], self._y[1, new] = y[: len(new)], y[len(new):]
            self._known[new] = True
        rest, full = self._y[0, idx], self._y[1, idx]
        return np.stack([rest + s * s * (full - rest) for s in rates])
