"""The robust MPC's constants rho, w_bar, c_j and alpha, estimated from data (METHOD section 6).

The tube is measured in V_delta(x, z) = ||x - z||_P^2, P made of per-joint blocks
[[p_q, p_x], [p_x, p_qd]] on (e_j, e_dot_j) (`metric_weights`):
- rho: the inner closed loop's contraction, sqrt(V_delta) after one MPC stage <= rho * before
  (`estimate_rho`: simulated on the nominal model from perturbed data states, saturation counted);
- w_bar: the MPC model's one-step error ||x_next - F(x, v)||_P on held-out transitions (`estimate_w_bar`);
- c_j: Lipschitz constants of the limits in the P metric, |g_j(x) - g_j(z)| <= c_j ||x - z||_P
  (`lipschitz_constants`), so g_j + c_j (1 - rho^i)/(1 - rho) w_bar <= 0 keeps the real state inside;
- alpha: the terminal set's size, the largest that keeps the tightened limits around every
  setpoint (`estimate_alpha`).
`estimate_constants` runs the four and returns a `RobustConstants`, saved as JSON with the model.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from warp_dmpc.core.atomic import atomic_write_text
from warp_dmpc.core.config import ConfigError, check_positive, multiple_of
from warp_dmpc.core.errors import ShapeError
from warp_dmpc.datasets import check_dataset_robot
from warp_dmpc.datasets.splits import split_episodes
from warp_dmpc.dynamics.arm import ArmDynamics, as_float64
from warp_dmpc.planning.cost import p_norm, tube_radius
from warp_dmpc.planning.prediction import ModelRollout
from warp_dmpc.robots.model import RobotModel

_FLOATS = ("rho", "w_bar", "alpha", "p_q", "p_qd", "dt_mpc")
_ARRAYS = ("c_q", "c_qd", "c_tau")


@dataclass(frozen=True)
class RobustConstants:
    """The constants of one trained model; `procedure` records how each was obtained."""

    rho: float
    w_bar: float
    alpha: float
    c_q: tuple[float, ...]  # per joint
    c_qd: tuple[float, ...]
    c_tau: tuple[float, ...]
    p_q: float  # P's per-joint block [[p_q, p_x], [p_x, p_qd]] on (e_j, e_dot_j)
    p_qd: float
    dt_mpc: float
    horizon: int  # N of alpha's margin (1 - rho^N) / (1 - rho) w_bar
    robot: str
    p_x: float = 0.0  # P's cross term per joint: V = sum_j p_q e_j^2 + 2 p_x e_j e_dot_j + p_qd e_dot_j^2
    procedure: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.c_q)

    def tightening(self, i) -> np.ndarray:
        """(1 - rho^i) / (1 - rho) w_bar: the tube's radius at stage i."""
        return tube_radius(self.rho, self.w_bar, i)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update({k: list(getattr(self, k)) for k in _ARRAYS}, procedure=_plain(self.procedure))
        return d

    @classmethod
    def from_dict(cls, data) -> RobustConstants:
        where = "robust_constants"
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
        names = [f for f in cls.__dataclass_fields__]
        for key in data:
            if key not in names:
                raise ConfigError(f"{where}.{key}: unknown key; expected one of {', '.join(names)}")
        for key in (k for k in names if k not in ("p_x", "procedure")):
            if key not in data:
                raise ConfigError(f"{where}.{key}: missing")

        def number(key, value):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"{where}.{key}: expected a finite number, got {value!r}")
            return float(value)

        kw = {k: number(k, data[k]) for k in _FLOATS}
        kw["p_x"] = number("p_x", data.get("p_x", 0.0))
        if kw["p_q"] * kw["p_qd"] <= kw["p_x"] ** 2:
            raise ConfigError(f"{where}: P is not positive definite (p_q p_qd <= p_x^2)")
        n = len(data["c_q"]) if isinstance(data["c_q"], list) else 0
        for k in _ARRAYS:
            v = data[k]
            if not isinstance(v, list) or len(v) != n or n == 0:
                raise ConfigError(f"{where}.{k}: expected a list of n = {n or '>= 1'} numbers, got {v!r}")
            kw[k] = tuple(number(f"{k}[{j}]", x) for j, x in enumerate(v))
            if min(kw[k]) < 0:
                raise ConfigError(f"{where}.{k}: must be >= 0, got {list(kw[k])}")
        if not 0.0 < kw["rho"] < 1.0:
            raise ConfigError(f"{where}.rho: must be in (0, 1), got {kw['rho']}")
        if kw["w_bar"] < 0:
            raise ConfigError(f"{where}.w_bar: must be >= 0, got {kw['w_bar']}")
        for k in ("alpha", "p_q", "p_qd", "dt_mpc"):
            if kw[k] <= 0:
                raise ConfigError(f"{where}.{k}: must be positive, got {kw[k]}")
        if isinstance(data["horizon"], bool) or not isinstance(data["horizon"], int) or data["horizon"] < 1:
            raise ConfigError(f"{where}.horizon: expected an integer >= 1, got {data['horizon']!r}")
        if not isinstance(data["robot"], str):
            raise ConfigError(f"{where}.robot: expected a string, got {data['robot']!r}")
        if not isinstance(data.get("procedure", {}), dict):
            raise ConfigError(f"{where}.procedure: expected a table, got {data['procedure']!r}")
        return cls(horizon=data["horizon"], robot=data["robot"], procedure=data.get("procedure", {}), **kw)

    def save(self, path: str | Path) -> Path:
        """Write JSON atomically (no torn file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> RobustConstants:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"robust constants file not found: {path}") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: not a robust constants file ({str(exc).splitlines()[0]})") from None
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None


def _plain(value):
    """JSON-safe plain data: numpy to Python, non-finite floats as strings (strict JSON has none)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else str(float(value))
    return value


def metric_weights(lam: float) -> tuple[float, float, float]:
    """(p_q, p_qd, p_x) of V = sum_j (lam e_j)^2 + s_j^2, s = e_dot + lam e: P_j = [[2 lam^2, lam], [lam, 1]].

    The inner loop's error is triangular in (e, s): s' = -gamma s, e' = -lam e + s, and this metric
    contracts at every step size (for lam = gamma = 20 by 0.905 over 10 ms). A diagonal P cannot:
    a critically damped loop first grows in any diagonal metric (0.9986 over 10 ms at best, and
    saturation pushes it past 1). Both parts are rad/s, and |s_j| <= ||(e_j, e_dot_j)||_P."""
    check_positive("metric", lam=lam)
    return 2.0 * float(lam) ** 2, 1.0, float(lam)


def _metric(p_q: float, p_qd: float, p_x: float = 0.0) -> tuple[float, float, float]:
    check_positive("metric", p_q=p_q, p_qd=p_qd)
    if p_q * p_qd <= p_x * p_x:
        raise ConfigError(f"metric: P is not positive definite (p_q p_qd = {p_q * p_qd:.4g} <= p_x^2 = {p_x * p_x:.4g})")
    return float(p_q), float(p_qd), float(p_x)


def _block_cholesky(metric) -> np.ndarray:
    """L with P_j = L L^T for one joint's block: ||d_j||_P = ||L^T d_j||."""
    p_q, p_qd, p_x = metric
    return np.linalg.cholesky(np.array([[p_q, p_x], [p_x, p_qd]]))


def linear_transition(lam: float, gamma: float, t: float) -> np.ndarray:
    """exp(A t) of one joint's unsaturated error, A = [[0, 1], [-lam gamma, -(lam + gamma)]] on
    (e, e_dot) (s' = -gamma s, e' = -lam e + s); eigenvalues -lam and -gamma."""
    a = np.array([[0.0, 1.0], [-lam * gamma, -(lam + gamma)]])
    if abs(lam - gamma) < 1e-9 * max(lam, gamma):  # repeated eigenvalue: e^{-lam t} ((1 + lam t) I + t A)
        return math.exp(-lam * t) * ((1.0 + lam * t) * np.eye(2) + t * a)
    ea, eb = math.exp(-lam * t), math.exp(-gamma * t)  # Sylvester's formula with a = -lam, b = -gamma
    return (-gamma * ea + lam * eb) / (lam - gamma) * np.eye(2) + (eb - ea) / (lam - gamma) * a


def estimate_rho(dyn: ArmDynamics, lam: float, gamma: float, dt_ctrl: float, dt_mpc: float, states,
                 p_q: float, p_qd: float, perturbation=(0.02, 0.1), samples: int = 256,
                 seed: int = 0, p_x: float = 0.0) -> tuple[float, dict]:
    """rho: the worst P-norm contraction of the inner closed loop over one MPC stage.

    For sample states x_ref = (q_r, qd_r) (rows of `states`, e.g. the dataset's) the reference is
    the constant-velocity one x_d(t) = (q_r + qd_r t, qd_r), qdd_d = 0: what an MPC stage looks like
    between its knots, and it keeps the Coriolis load of the data's speeds. The nominal model starts
    at x_ref + d and runs the dynamic inversion with f_hat = 0,
    u = M(q)(qdd_d - lam (qd - qd_d) - gamma s) + h(q, qd) (one inverse-dynamics call), saturated
    at the torque limit and held for dt_ctrl over `timestep` semi-implicit Euler substeps, for
    dt_mpc. rho = max ||e(dt_mpc)||_P / ||e(0)||_P. Half the perturbations d are Gaussian (std
    `perturbation` rad, rad/s); half lie along the unsaturated linear loop's worst direction (per
    joint, random sign and size), so sampling cannot miss the worst case where nothing saturates.
    The perturbations should reach as far as the tube (w_bar / (1 - rho)): rho holds where measured.
    Raises ConfigError when rho >= 1."""
    check_positive("rho", lam=lam, gamma=gamma, dt_ctrl=dt_ctrl, dt_mpc=dt_mpc)
    robot, n = dyn.robot, dyn.n
    steps = multiple_of("dt_mpc", dt_mpc, dt_ctrl, "control step")
    sub = multiple_of("dt_ctrl", dt_ctrl, robot.timestep, "plant step")
    states = as_float64("states", states, (-1, 2 * n))
    w = _metric(p_q, p_qd, p_x)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(states), samples, replace=False) if len(states) > samples else np.arange(len(states))
    ref = np.concatenate([states[rows], states[rows]])
    B = len(ref)
    std_q, std_qd = perturbation
    d_random = rng.normal(size=(B // 2, 2 * n)) * np.repeat([std_q, std_qd], n)
    chol = _block_cholesky(w)
    phi = linear_transition(lam, gamma, dt_mpc)
    scaled = chol.T @ phi @ np.linalg.inv(chol.T)  # the transition in coordinates where P is I
    worst = np.linalg.solve(chol.T, np.linalg.svd(scaled)[2][0])  # (dq, dqd) of the top singular vector
    worst /= p_norm(worst, w)
    size = p_norm(np.array([std_q, std_qd]), w) * rng.normal(size=(B - B // 2, n, 1))
    d_worst = (size * worst).transpose(0, 2, 1).reshape(-1, 2 * n)
    x = ref + np.concatenate([d_random, d_worst])
    q, qd = x[:, :n].copy(), x[:, n:].copy()
    q_r, qd_r = ref[:, :n], ref[:, n:]
    limit = robot.torque_limit
    e0 = p_norm(x - ref, w)
    h, t, saturated = robot.timestep, 0.0, np.zeros(B, dtype=bool)
    for _ in range(steps):
        e, ed = q - (q_r + qd_r * t), qd - qd_r
        u = dyn.inverse_dynamics(q, qd, -lam * ed - gamma * (ed + lam * e))
        saturated |= np.any(np.abs(u) > limit, axis=1)
        u = np.clip(u, -limit, limit)
        for _ in range(sub):
            qd += h * dyn.forward_dynamics(q, qd, u)
            q += h * qd
            t += h
    ratio = p_norm(np.concatenate([q - (q_r + qd_r * t), qd - qd_r], 1), w) / e0
    rho = float(ratio.max())
    info = {"samples": B, "states": int(len(rows)), "perturbation": list(perturbation), "seed": seed,
            "reference": "constant velocity from each sample state, qdd_d = 0", "controls_per_stage": steps,
            "substeps": sub, "max_ratio": rho, "mean_ratio": float(ratio.mean()),
            "saturated_fraction": float(saturated.mean()),
            "linear_rate": float(np.linalg.norm(scaled, 2))}
    if not (math.isfinite(rho) and rho < 1.0):
        raise ConfigError(f"rho: {rho:.4g} >= 1: the inner loop does not contract over dt_mpc = {dt_mpc} s in the "
                          f"P metric (lam = {lam}, gamma = {gamma}; saturated in {info['saturated_fraction']:.0%})")
    return rho, info


def stage_transitions(x, u, hold: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_i, v_i, x_{i+1}) of MPC stages of `hold` control steps from one control-rate episode.

    x [T, 2n] are the states at the control steps and u [T, n] (or [T-1, n]) the torques applied
    from each; v_i is the mean torque over the stage: the MPC holds one torque per stage, and the
    mean is the constant torque of the same impulse. Rows with NaN raise NonFiniteError."""
    if isinstance(hold, bool) or not isinstance(hold, (int, np.integer)) or hold < 1:
        raise ShapeError(f"hold: expected an integer >= 1, got {hold!r}")
    u = as_float64("u", u, (-1, -1))
    n = u.shape[1]
    x = as_float64("x", x, (-1, 2 * n))
    T = len(x)
    if len(u) not in (T, T - 1):
        raise ShapeError(f"u: expected {T} or {T - 1} rows (one per state of x), got {len(u)}")
    m = (T - 1) // hold
    if m < 1:
        raise ShapeError(f"x: {T} states hold no stage of {hold} steps")
    v = u[: m * hold].reshape(m, hold, n).mean(1)
    return x[: m * hold : hold].copy(), v, x[hold : (m + 1) * hold : hold].copy()


def estimate_w_bar(predict: Callable[[np.ndarray, np.ndarray], np.ndarray], x, v, x_next, p_q: float,
                   p_qd: float, quantile: float = 1.0, p_x: float = 0.0) -> tuple[float, dict]:
    """w_bar = the `quantile` (default 1: the max) of ||x_next - predict(x, v)||_P over held-out
    transitions; `predict` is the MPC model's one-step map over dt_mpc, [B, 2n], [B, n] -> [B, 2n]."""
    v = as_float64("v", v, (-1, -1))
    B, n = v.shape
    x, x_next = as_float64("x", x, (B, 2 * n)), as_float64("x_next", x_next, (B, 2 * n))
    if B == 0:
        raise ShapeError("x: no held-out transitions")
    if not 0.0 < quantile <= 1.0:
        raise ConfigError(f"w_bar.quantile: must be in (0, 1], got {quantile}")
    pred = as_float64("predict(x, v)", predict(x, v), (B, 2 * n))
    err = p_norm(x_next - pred, _metric(p_q, p_qd, p_x))
    w_bar = float(np.quantile(err, quantile))
    return w_bar, {"transitions": B, "quantile": quantile, "max": float(err.max()), "mean": float(err.mean()),
                   "median": float(np.median(err))}


def lipschitz_constants(dyn: ArmDynamics, lam: float, gamma: float, states, p_q: float, p_qd: float,
                        qdd=None, step: float = 1e-6, p_x: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(c_q, c_qd, c_tau) [n] each: |g_j(x) - g_j(z)| <= c_j ||x - z||_P for the position, speed and
    torque limits.

    With P's per-joint block B = [[p_q, p_x], [p_x, p_qd]], a linear g = r^T d has the constant
    sqrt(r^T P^-1 r) (Cauchy-Schwarz in the P inner product). Position q_j - q_max (or q_min - q_j):
    c_q = sqrt((B^-1)_qq) = sqrt(p_qd / det B); speed |qd_j| - qd_max: c_qd = sqrt(p_q / det B).
    Torque: the inner loop applies u(x) = ID(q, qd, qdd_d - (lam + gamma)(qd - qd_d) - lam gamma (q - q_d))
    (ID = M qdd + h) around the plan's z = x_d, where u(z) = v. To first order in d = x - z,
    u(x) - v = J d with J = [dID/dq - lam gamma M, dID/dqd - (lam + gamma) M] (dID/dqdd = M), and by
    Cauchy-Schwarz |J_j d| <= ||P^-1/2 J_j^T|| ||d||_P, so c_tau_j = max over states sqrt(J_j P^-1 J_j^T).
    The feedback part alone is sqrt(sum_k M_jk^2 ((lam gamma)^2 / p_q + (lam + gamma)^2 / p_qd));
    the model's own variation (gravity's gradient, Coriolis, M(q) qdd_d) comes from central
    differences of ID at the sample states with qdd_d = `qdd` (default 0). f_hat's variation is not
    counted (the network is bounded by its update law, not Lipschitz by construction)."""
    check_positive("lipschitz", lam=lam, gamma=gamma)
    n = dyn.n
    states = as_float64("states", states, (-1, 2 * n))
    B = len(states)
    qdd = np.zeros((B, n)) if qdd is None else as_float64("qdd", qdd, (B, n))
    p_q, p_qd, p_x = _metric(p_q, p_qd, p_x)
    det = p_q * p_qd - p_x * p_x
    eye = np.eye(2 * n) * step
    xs = np.concatenate([states[None] + eye[:, None], states[None] - eye[:, None]]).reshape(-1, 2 * n)
    tau = dyn.inverse_dynamics(xs[:, :n], xs[:, n:], np.tile(qdd, (4 * n, 1))).reshape(2, 2 * n, B, n)
    jac = ((tau[0] - tau[1]) / (2 * step)).transpose(1, 2, 0)  # [B, n, 2n]: dID/dx
    mass = dyn.mass_matrix(states[:, :n])
    jac -= np.concatenate([lam * gamma * mass, (lam + gamma) * mass], 2)
    a, b = jac[..., :n], jac[..., n:]  # per joint k: the q_k and qd_k entries
    c_tau = np.sqrt(((p_qd * a * a - 2.0 * p_x * a * b + p_q * b * b) / det).sum(2)).max(0)
    return np.full(n, math.sqrt(p_qd / det)), np.full(n, math.sqrt(p_q / det)), c_tau


def estimate_alpha(robot: RobotModel, dyn: ArmDynamics, setpoints_q, c_q, c_qd, c_tau, rho: float, w_bar: float,
                   horizon: int, tighten_torque: bool = True) -> tuple[float, dict]:
    """alpha: the largest radius such that every x with ||x - x_zeta||_P <= alpha around each
    setpoint x_zeta = (q_s, 0) keeps the limits tightened by the full margin t_N = (1 - rho^N)/(1 - rho) w_bar:
        alpha = min over setpoints, joints and limits of (margin_j - c_j t_N) / c_j,
    margins q_max - q_s, q_s - q_min, qd_max, tau_max - |g(q_s)| (g = h(q_s, 0), the setpoint's
    torque v_zeta); infinite limits impose nothing. Raises ConfigError when alpha <= t_N: then the
    MPC's terminal set sqrt(V_delta) + t_N <= alpha is empty. `info["invariant"]` says whether
    alpha >= w_bar / (1 - rho), which keeps that set robustly invariant under the setpoint's loop.
    tighten_torque=False leaves the torque limit to the actuators' saturation (c_tau = 0): with a
    stiff inner loop c_tau is large (its feedback gain times the inertia), and a tube of any
    useful size then leaves no torque at all."""
    n = robot.n
    qs = as_float64("setpoints_q", setpoints_q, (-1, n))
    if len(qs) == 0:
        raise ShapeError("setpoints_q: no setpoints")
    if not 0.0 < rho < 1.0 or not (math.isfinite(w_bar) and w_bar >= 0):
        raise ConfigError(f"alpha: needs rho in (0, 1) and w_bar >= 0, got rho = {rho}, w_bar = {w_bar}")
    t_n = float(tube_radius(rho, w_bar, horizon))
    g = dyn.bias_forces(qs, np.zeros_like(qs))
    zeros = np.zeros_like(qs)
    limits = {  # name: (margin [S, n], c [n])
        "upper position": (robot.joint_range[:, 1] - qs, c_q), "lower position": (qs - robot.joint_range[:, 0], c_q),
        "speed": (robot.velocity_limit + zeros, c_qd)}
    if tighten_torque:
        limits["torque"] = (robot.torque_limit - np.abs(g), c_tau)
    best, info = (math.inf, None, None, None), {"tightening_N": t_n, "setpoints": len(qs), "horizon": horizon}
    for name, (margin, c) in limits.items():
        c = np.broadcast_to(np.asarray(c, dtype=np.float64), (n,))
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(np.isfinite(margin), margin / c - t_n, np.inf)
        info[f"alpha_{name.replace(' ', '_')}"] = float(a.min())
        s, j = np.unravel_index(np.argmin(a), a.shape)
        if a[s, j] < best[0]:
            best = (float(a[s, j]), name, int(j), int(s))
    alpha, name, j, s = best
    if not math.isfinite(alpha):
        raise ConfigError("alpha: no finite limit bounds the terminal set")
    info.update(limiting=f"{name} of joint {j} at setpoint {s}", invariant=alpha >= w_bar / (1.0 - rho))
    if alpha <= t_n:
        raise ConfigError(f"alpha: {alpha:.4g} <= t_N = {t_n:.4g} at the {name} limit of joint {robot.joint_names[j]} "
                          f"(setpoint {s}): the tightened constraints leave no terminal set: w_bar too large "
                          "or setpoints at the limits")
    return alpha, info


TUBE_RHO = 0.1  # the cascade's tube: nearly constant from stage 1 on (control/cascade.py says why)
TUBE_QUANTILE = 0.99  # of the closed loop's deviations: the tube covers all but the rarest stages
TUBE_SOURCE = "the closed loop's deviation from its reference"  # w_bar's procedure, as the checkpoint records it


def stored_tube(constants: dict | None) -> tuple[float, float] | None:
    """(rho, w_bar) of the cascade's tube in constants as a checkpoint stores them (RobustConstants as a
    dict), or None where there are none or w_bar came by another procedure than the tube's."""
    if not constants or constants.get("procedure", {}).get("w_bar", {}).get("source") != TUBE_SOURCE:
        return None
    return float(constants["rho"]), float(constants["w_bar"])


def tube_w_bar(deviations, p_q: float, p_qd: float, p_x: float = 0.0, quantile: float = TUBE_QUANTILE
               ) -> tuple[float, dict]:
    """w_bar of the cascade's tube: the `quantile` of ||x - x_ref||_P over a closed loop's stages,
    deviations [B, 2n] of the measured state from the reference the inner loop was following (in
    the cascade that reference is the plan, and the tube is how far the inner loop lets the arm
    stray from it), or a sequence of such arrays, one per disturbance (scenario): then the largest
    of their quantiles, since the tube must hold under each, and pooled, the calm ones would dilute
    the rough one (the UR5e's a-f with i: 0.030 pooled, where i alone needs 0.085). Divided by
    1 + TUBE_RHO, so that the tube's radius (1 - rho^i)/(1 - rho) w_bar reaches the quantile from
    stage 2 on."""
    if not 0.0 < quantile <= 1.0:
        raise ConfigError(f"w_bar.quantile: must be in (0, 1], got {quantile}")
    groups = [deviations] if isinstance(deviations, np.ndarray) else list(deviations)
    groups = [np.asarray(g, dtype=np.float64) for g in groups]
    if not groups or any(len(g) == 0 for g in groups):
        raise ShapeError("deviations: no held-out stages")
    metric = _metric(p_q, p_qd, p_x)
    norms = [p_norm(g, metric) for g in groups]
    quantiles = [float(np.quantile(d, quantile)) for d in norms]
    d = np.concatenate(norms)
    w_bar = max(quantiles) / (1.0 + TUBE_RHO)
    return w_bar, {"source": TUBE_SOURCE, "stages": int(len(d)), "quantile": quantile, "max": float(d.max()),
                   "median": float(np.median(d)), "group_quantiles": quantiles}


def estimate_constants(dyn: ArmDynamics, lam: float, gamma: float, dt_ctrl: float, dt_mpc: float, horizon: int,
                       states, predict, held_out, setpoints_q, quantile: float = 1.0, seed: int = 0,
                       perturbation=(0.02, 0.1), tighten_torque: bool = True, tube=None) -> RobustConstants:
    """All four from data: rho from `states` (e.g. the dataset's), w_bar from held_out = (x, v, x_next)
    under `predict`, c_j at `states`, alpha around `setpoints_q`. The procedure records the tube's
    radius w_bar / (1 - rho) next to the perturbations' P-size: rho is only measured out to the latter.
    tube: deviations [B, 2n] of a closed loop from its reference (or one such array per scenario):
    then rho = TUBE_RHO and w_bar their quantile (`tube_w_bar`), the cascade's tube, in place of
    the model's one-stage error."""
    p_q, p_qd, p_x = metric_weights(lam)
    if tube is None:
        rho, rho_info = estimate_rho(dyn, lam, gamma, dt_ctrl, dt_mpc, states, p_q, p_qd, perturbation, seed=seed,
                                     p_x=p_x)
        w_bar, w_info = estimate_w_bar(predict, *held_out, p_q, p_qd, quantile, p_x=p_x)
    else:
        rho, rho_info = TUBE_RHO, {"source": "the cascade's tube design (TUBE_RHO)"}
        w_bar, w_info = tube_w_bar(tube, p_q, p_qd, p_x, quantile)
    c_q, c_qd, c_tau = lipschitz_constants(dyn, lam, gamma, states, p_q, p_qd, p_x=p_x)
    if not tighten_torque:
        c_tau = np.zeros_like(c_tau)
    alpha, a_info = estimate_alpha(dyn.robot, dyn, setpoints_q, c_q, c_qd, c_tau, rho, w_bar, horizon, tighten_torque)
    rho_info.update(tube_radius=w_bar / (1.0 - rho), perturbation_radius=float(
        p_norm(np.repeat(np.asarray(perturbation, dtype=np.float64), dyn.n), (p_q, p_qd, p_x))))
    procedure = {"metric": "V = sum_j (lam e_j)^2 + (e_dot_j + lam e_j)^2", "lam": lam, "gamma": gamma, "dt_ctrl": dt_ctrl, "rho": rho_info,
                 "w_bar": w_info, "alpha": a_info,
                 "c": {"states": len(states), "torque": "inner-loop Jacobian at the states, qdd_d = 0"}}
    return RobustConstants(rho, w_bar, alpha, tuple(map(float, c_q)), tuple(map(float, c_qd)), tuple(map(float, c_tau)),
                           p_q, p_qd, float(dt_mpc), int(horizon), dyn.robot.name, p_x, _plain(procedure))


def model_predictor(dyn: ArmDynamics, dt_mpc: float, net=None) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The MPC's one-stage map F(x, v) as a batched callable: the nominal Warp model plus f_hat
    (exact, the MLP in the kernel), one Euler step of dt_mpc (prediction.ModelRollout)."""
    def predict(x, v):
        rollout = ModelRollout(dyn, len(x), 1, dt_mpc, net, residual="exact")
        return rollout.forward(x, np.asarray(v)[:, None]).copy()[:, 1]

    return predict


def constants_from_dataset(dataset, dyn: ArmDynamics, lam: float, gamma: float, dt_mpc: float, horizon: int,
                           net=None, holdout: float = 0.25, quantile: float = 1.0, max_states: int = 256,
                           seed: int = 0, tighten_torque: bool = True, tube=None) -> RobustConstants:
    """The documented procedure on a trajectory dataset (`datasets.open_dataset`):

    1. its done episodes are cut into MPC stages (`stage_transitions` on the measured-free true
       state (q, qd) and the applied torque); the last `holdout` of every scenario's episodes
       (datasets.split_episodes, f_hat's validation split) is held out, and w_bar is the `quantile`
       of the model's one-stage error over their stages;
    2. rho and the c_j are measured at up to `max_states` states drawn from the other episodes;
    3. alpha is taken around setpoints at the reference's joint angles of every episode.
    `net`: the learned f_hat the MPC plans with (None: the nominal model, so w_bar bounds the
    whole disturbance). `tube`: deviations [B, 2n] of the cascade's inner loop from what it
    followed, or one such array per scenario (jobs/tube.py): then rho and w_bar are its tube's
    (`tube_w_bar`, their `quantile`)."""
    robot = dyn.robot
    check_dataset_robot(dataset, robot)
    dt_ctrl = float(dataset.attrs["dt_ctrl"])
    hold = multiple_of("dt_mpc", dt_mpc, dt_ctrl, "control step")
    episodes = dataset.done_episodes()
    if len(episodes) < 2:
        raise ConfigError(f"{dataset.url}: needs at least 2 done episodes (one held out), has {len(episodes)}")
    if not 0.0 < holdout < 1.0:
        raise ConfigError(f"holdout: must be in (0, 1), got {holdout}")
    fit, held = split_episodes(dataset, holdout)  # the same hold-out as f_hat's validation
    fields = ["q", "qd", "tau_applied", "q_ref"]
    stages, states, setpoints = [], [], []
    for i in episodes:
        e = dataset.episode(i, fields)
        x = np.concatenate([e["q"], e["qd"]], axis=1).astype(np.float64)
        setpoints.append(e["q_ref"][:: max(1, len(x) // 16)])
        if i in held:
            stages.append(stage_transitions(x, e["tau_applied"], hold))
        else:
            states.append(x)
    rng = np.random.default_rng(seed)
    states = np.concatenate(states)
    states = states[rng.choice(len(states), size=min(max_states, len(states)), replace=False)]
    held_out = tuple(np.concatenate(part) for part in zip(*stages))
    try:
        constants = estimate_constants(dyn, lam, gamma, dt_ctrl, dt_mpc, horizon, states,
                                       model_predictor(dyn, dt_mpc, net), held_out,
                                       np.concatenate(setpoints).astype(np.float64), quantile=quantile, seed=seed,
                                       tighten_torque=tighten_torque, tube=tube)
    except ConfigError as exc:
        if "leave no terminal set" not in str(exc) or tube is not None:
            raise
        p_q, p_qd, p_x = metric_weights(lam)
        w_bar, _ = estimate_w_bar(model_predictor(dyn, dt_mpc, net), *held_out, p_q, p_qd, quantile, p_x=p_x)
        raise ConfigError(f"{exc} (the {'nominal' if net is None else 'learned'} model's one-stage error on "
                          f"these data gives w_bar = {w_bar:.3g}; a learned f_hat, a lower quantile or "
                          "undisturbed data shrink it)") from None
    procedure = dict(constants.procedure, dataset=str(dataset.url), episodes_fit=fit, episodes_held_out=held,
                     stages_held_out=int(len(held_out[0])), model="nominal" if net is None else "nominal + f_hat")

    return replace(constants, procedure=_plain(procedure))
