"""Cartesian flange paths and their joint references by batched inverse kinematics.

A `PathSpec` is a small, TOML-friendly description of a flange path (circle, figure-eight, square,
helix, via points, line). `cartesian_path` evaluates it with analytic velocity and acceleration;
`joint_reference` turns it into joint positions, velocities and accelerations on a time grid by
inverse kinematics with pytorch-kinematics, and checks reachability, joint ranges, speed limits
and continuity. `default_paths(robot)` gives the six paths of METHOD section 9.

Geometry conventions (all in the robot's base = world frame, metres, seconds):

- The *reference point* of a path is `origin + center`, with `origin` the home flange position.
  Every path starts there (phase 0) and `via_points.points` are offsets from it.
- `plane` names the plane of the 2-D shapes and its in-plane axes (u1, u2) and normal w:
  "xz": u1 = x, u2 = z, w = y;  "yz": u1 = y, u2 = z, w = x;  "xy": u1 = x, u2 = y, w = z.
- circle:       p = ref + r (cos phi - 1) u1 + r sin phi u2       (centre at ref - r u1)
- figure_eight: lemniscate of Gerono, p = ref + A sin phi u1 + (A/2) sin 2phi u2
                (crossing point at ref; width 2A along u1, height A along u2)
- line:         p = ref + (L/2) sin phi u1     (back and forth over a segment of length L centred on ref)
- helix:        the circle plus a rise h(phi) = (rise/2) (1 - cos(phi / (2 turns))) along w (or along
                u2 when rise_along = "in_plane": the helix seen from the side, which stays in the plane).
                The height reaches `rise` after `turns` loops, then descends the same way: smooth, and
                bounded for any episode length.
- square:       corners ref, ref + s u1, ref + s u1 + s u2, ref + s u2, each side a minimum-jerk
                segment of period/4 seconds (the flange stops at every corner, so velocity and
                acceleration are continuous).
- via_points:   minimum-jerk segments of `segment_time` from ref through ref + points[k], in order,
                then holding at the last point.

Timing: the flange holds still at ref until `start_time`. The periodic shapes (circle, figure-eight,
line, helix) then ramp their phase up with a minimum-jerk speed profile over `ramp_time`:
phi(t) = 2 pi / period * sigma(t - start_time), sigma' rising from 0 to 1 as 10u^3 - 15u^4 + 6u^5, so
the path's velocity, acceleration and jerk are continuous and start at zero. Square and via points
are made of rest-to-rest minimum-jerk segments and need no ramp (`ramp_time` is unused there).
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from warp_dmpc.core.errors import DmpcError
from warp_dmpc.core.reference import JointReference
from warp_dmpc.robots import pk_compat
from warp_dmpc.robots.model import MODELS_DIR, SHIPPED_ROBOTS, RobotModel, quat_to_mat

KINDS = ("circle", "figure_eight", "square", "helix", "via_points", "line")
PLANES = ("xz", "yz", "xy")
RISE_ALONG = ("normal", "in_plane")
PERIODIC_KINDS = ("circle", "figure_eight", "helix", "line")

_AXES = {  # plane -> (u1, u2, w)
    "xz": (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),
    "yz": (np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([1.0, 0, 0])),
    "xy": (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])),
}

# Acceptance thresholds of `joint_reference`.
UNREACHABLE_POSITION = 1e-5  # m, IK residual beyond which a path is unreachable
UNREACHABLE_ORIENTATION = 1e-4  # rad
TRACKING_TOLERANCE = 1e-9  # m / rad: FK of the interpolated reference vs the path on the grid (refine beyond)
JUMP_FACTOR = 10.0  # a step |q[k+1] - q[k]| above this times the local speed * dt is a discontinuity


class PathError(DmpcError):
    """A path spec with a bad value, or a path the robot cannot follow (unreachable, a limit)."""


# ---------------------------------------------------------------------------------------------
# The spec
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PathSpec:
    """A Cartesian flange path; see the module docstring for the geometry of each kind.

    Only plain fields (str, float, tuples of floats), so it round-trips through TOML. Fields not
    used by `kind` are ignored (but still type-checked by `validate`).
    """

    kind: str = "circle"  # one of KINDS
    plane: str = "xz"  # one of PLANES: the plane of the 2-D shapes; the helix rises along its normal
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, reference point minus home flange position
    radius: float = 0.15  # m, circle and helix
    amplitude: float = 0.15  # m, figure-eight (lemniscate of Gerono): half its width
    side: float = 0.2  # m, square
    rise: float = 0.2  # m, helix: total height change after `turns` loops
    turns: float = 2.0  # helix: loops over which the height goes from 0 to `rise`
    rise_along: str = "normal"  # helix: "normal" (a true helix) or "in_plane" (its side view)
    length: float = 0.4  # m, line: back and forth along the plane's first axis
    period: float = 4.0  # s, per loop (circle, figure-eight, helix, square) or back-and-forth (line)
    points: tuple[tuple[float, float, float], ...] = ()  # m, via points as offsets from the reference point
    segment_time: float = 1.5  # s, per via-point segment
    start_time: float = 0.5  # s, holding still at the first path point before moving
    ramp_time: float = 1.0  # s, phase speed-up of the periodic kinds

    def __post_init__(self):
        # Lists from TOML become tuples so the spec stays immutable and hashable.
        try:
            object.__setattr__(self, "center", tuple(float(c) for c in self.center))
            object.__setattr__(self, "points", tuple(tuple(float(c) for c in p) for p in self.points))
        except (TypeError, ValueError) as exc:
            raise PathError(f"path: center and points must be numbers ({exc})") from exc

    # -- checks --------------------------------------------------------------------------------

    def validate(self, where: str = "path") -> None:
        """Raise PathError with a one-line message naming the first bad field."""
        if self.kind not in KINDS:
            raise PathError(f"{where}.kind: unknown kind {self.kind!r}; expected one of {', '.join(KINDS)}")
        if self.plane not in PLANES:
            raise PathError(f"{where}.plane: unknown plane {self.plane!r}; expected one of {', '.join(PLANES)}")
        if self.rise_along not in RISE_ALONG:
            raise PathError(f"{where}.rise_along: {self.rise_along!r}; expected one of {', '.join(RISE_ALONG)}")
        if len(self.center) != 3 or not all(math.isfinite(c) for c in self.center):
            raise PathError(f"{where}.center: expected 3 finite numbers, got {list(self.center)}")
        for name in ("radius", "amplitude", "side", "rise", "turns", "length", "period", "segment_time",
                     "start_time", "ramp_time"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise PathError(f"{where}.{name}: expected a finite number, got {value!r}")
        need_positive = {
            "circle": ("radius", "period", "ramp_time"),
            "figure_eight": ("amplitude", "period", "ramp_time"),
            "line": ("length", "period", "ramp_time"),
            "helix": ("radius", "period", "ramp_time", "turns"),
            "square": ("side", "period"),
            "via_points": ("segment_time",),
        }[self.kind]
        for name in need_positive:
            if getattr(self, name) <= 0:
                raise PathError(f"{where}.{name}: must be > 0 for a {self.kind}, got {getattr(self, name)}")
        if self.start_time < 0:
            raise PathError(f"{where}.start_time: must be >= 0, got {self.start_time}")
        if self.kind == "via_points":
            if not self.points:
                raise PathError("path.points: a via_points path needs at least one point")
            for i, p in enumerate(self.points):
                if len(p) != 3 or not all(math.isfinite(c) for c in p):
                    raise PathError(f"{where}.points[{i}]: expected 3 finite numbers, got {list(p)}")

    # -- plain data ----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """Plain data (str, float, lists), ready for TOML."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "center":
                v = list(v)
            elif f.name == "points":
                v = [list(p) for p in v]
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "PathSpec":
        """Inverse of `to_dict` (missing keys take their defaults); validates the result."""
        if not isinstance(data, dict):
            raise PathError(f"path: expected a table, got {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        for key in data:
            if key not in names:
                raise PathError(f"path.{key}: unknown key; expected one of {', '.join(names)}")
        try:
            spec = cls(**data)
        except TypeError as exc:
            raise PathError(f"path: {exc}") from exc
        spec.validate()
        return spec

    # -- timing --------------------------------------------------------------------------------

    @property
    def motion_end(self) -> float:
        """Time at which a via-point path comes to rest at its last point (inf for the others)."""
        if self.kind == "via_points":
            return self.start_time + len(self.points) * self.segment_time
        return math.inf

    def breakpoints(self, t_end: float) -> list[float]:
        """Times in (0, t_end) where the path changes formula (it is C^2 across each)."""
        if self.kind in PERIODIC_KINDS:
            times = [self.start_time, self.start_time + self.ramp_time]
        elif self.kind == "square":
            quarter = self.period / 4
            times = [self.start_time + k * quarter for k in range(int((t_end - self.start_time) / quarter) + 2)]
        else:
            times = [self.start_time + k * self.segment_time for k in range(len(self.points) + 1)]
        return sorted({t for t in times if 1e-9 < t < t_end - 1e-9})


# ---------------------------------------------------------------------------------------------
# Cartesian paths
# ---------------------------------------------------------------------------------------------


def _min_jerk(u: np.ndarray, duration: float):
    """Minimum-jerk blend s(u) = 10u^3 - 15u^4 + 6u^5 of u in [0, 1] and its time derivatives."""
    u = np.clip(u, 0.0, 1.0)
    s = u**3 * (10 - 15 * u + 6 * u**2)
    ds = 30 * u**2 * (1 - u) ** 2 / duration
    dds = 60 * u * (1 - u) * (1 - 2 * u) / duration**2
    return s, ds, dds


def _ramped_phase(spec: PathSpec, t: np.ndarray):
    """phi, phi', phi'' [T] of the periodic kinds: held at 0, a minimum-jerk speed-up, then constant rate."""
    omega = 2 * np.pi / spec.period
    tr = spec.ramp_time
    tau = t - spec.start_time
    u = np.clip(tau / tr, 0.0, 1.0)
    # sigma' = s(u) (the minimum-jerk blend); sigma = integral = tr (2.5u^4 - 3u^5 + u^6), then tau - tr/2.
    sigma = np.where(tau >= tr, tau - tr / 2, tr * u**4 * (2.5 - 3 * u + u**2))
    dsigma = u**3 * (10 - 15 * u + 6 * u**2)
    ddsigma = np.where((tau > 0) & (tau < tr), 30 * u**2 * (1 - u) ** 2 / tr, 0.0)
    return omega * sigma, omega * dsigma, omega * ddsigma


def _segments(corners: np.ndarray, t0: float, seg: float, t: np.ndarray, cyclic: bool):
    """Rest-to-rest minimum-jerk segments through `corners` [K, 3] (offsets), seg seconds each.

    cyclic: go round the corners forever (square); else hold at the last one (via points).
    Returns pos, vel, acc [T, 3].
    """
    tau = np.maximum(t - t0, 0.0)
    k = np.floor(tau / seg).astype(np.int64)
    u = tau / seg - k
    K = len(corners)
    if cyclic:
        a, b = corners[k % K], corners[(k + 1) % K]
    else:
        done = k >= K - 1
        k = np.minimum(k, K - 2) if K > 1 else np.zeros_like(k)
        u = np.where(done, 1.0, u)
        a, b = (corners[k], corners[k + 1]) if K > 1 else (corners[k], corners[k])
    s, ds, dds = _min_jerk(u, seg)
    d = b - a
    return a + s[:, None] * d, ds[:, None] * d, dds[:, None] * d


def cartesian_path(spec: PathSpec, t: np.ndarray, origin: np.ndarray):
    """Flange position, velocity and acceleration of `spec` at times t [T] (s).

    origin [3]: the home flange position (m). Returns pos, vel, acc, each [T, 3] float64, with
    analytic derivatives.
    """
    spec.validate()
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    ref = np.asarray(origin, dtype=np.float64).reshape(3) + np.array(spec.center)
    u1, u2, w = _AXES[spec.plane]

    if spec.kind == "square":
        s = spec.side
        corners = np.array([[0, 0], [s, 0], [s, s], [0, s]], dtype=np.float64)
        corners = corners[:, :1] * u1 + corners[:, 1:] * u2
        p, v, a = _segments(corners, spec.start_time, spec.period / 4, t, cyclic=True)
        return ref + p, v, a
    if spec.kind == "via_points":
        corners = np.vstack([np.zeros(3), np.array(spec.points)])
        p, v, a = _segments(corners, spec.start_time, spec.segment_time, t, cyclic=False)
        return ref + p, v, a

    phi, dphi, ddphi = _ramped_phase(spec, t)
    c, s = np.cos(phi), np.sin(phi)
    # Shape f(phi) in (u1, u2, w) coordinates and its first two phi-derivatives.
    zero = np.zeros_like(phi)
    if spec.kind in ("circle", "helix"):
        r = spec.radius
        f = [r * (c - 1), r * s, zero]
        f1 = [-r * s, r * c, zero]
        f2 = [-r * c, -r * s, zero]
        if spec.kind == "helix":
            k = 1.0 / (2 * spec.turns)
            h = spec.rise / 2
            f[2], f1[2], f2[2] = h * (1 - np.cos(k * phi)), h * k * np.sin(k * phi), h * k * k * np.cos(k * phi)
    elif spec.kind == "figure_eight":
        A = spec.amplitude
        s2, c2 = np.sin(2 * phi), np.cos(2 * phi)
        f = [A * s, A / 2 * s2, zero]
        f1 = [A * c, A * c2, zero]
        f2 = [-A * s, -2 * A * s2, zero]
    else:  # line
        L2 = spec.length / 2
        f, f1, f2 = [L2 * s, zero, zero], [L2 * c, zero, zero], [-L2 * s, zero, zero]
    third = u2 if (spec.kind == "helix" and spec.rise_along == "in_plane") else w
    basis = np.stack([u1, u2, third])  # [3 coords, 3 xyz]
    F, F1, F2 = (np.stack(x, axis=1) @ basis for x in (f, f1, f2))
    pos = ref + F
    vel = F1 * dphi[:, None]
    acc = F2 * (dphi**2)[:, None] + F1 * ddphi[:, None]
    return pos, vel, acc


# ---------------------------------------------------------------------------------------------
# Joint references
# ---------------------------------------------------------------------------------------------


class _Task:
    """The IK task of a robot: which rows of the flange Jacobian are controlled, and how."""

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.xml = pk_compat.standalone_xml(robot.mjcf_path)
        self.site = robot.flange_site
        self.q0 = np.asarray(robot.home_q, dtype=np.float64)
        pos, rot, jac = self.fk(self.q0[None])
        self.home_pos, self.home_rot = pos[0], rot[0]
        n = robot.n
        self.plane_name = None
        self.normal = None
        if n >= 6:
            self.kind, self.m = "pose", 6
        else:
            axes = jac[0, 3:].T  # [n, 3]: world joint axes (unit columns of the rotational Jacobian)
            axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
            if n >= 2 and np.all(np.linalg.norm(np.cross(axes, axes[0]), axis=1) < 1e-9):
                self.kind, self.m = "plane", 2
                self.normal = axes[0]
                named = [p for p, (_, _, w) in _AXES.items() if abs(abs(w @ self.normal) - 1) < 1e-9]
                if named:
                    self.plane_name = named[0]
                    u1, u2, _ = _AXES[named[0]]
                else:  # a tilted plane: any orthonormal in-plane basis
                    u1 = np.cross(self.normal, [0.0, 0, 1] if abs(self.normal[2]) < 0.9 else [1.0, 0, 0])
                    u1 /= np.linalg.norm(u1)
                    u2 = np.cross(self.normal, u1)
                self.basis = np.stack([u1, u2])  # [2, 3]
            else:
                self.kind, self.m = "position", 3

    def fk(self, q: np.ndarray):
        """pk flange pose and Jacobian of q [K, n]: pos [K,3], rot [K,3,3], jac [K,6,n] (numpy)."""
        out = [[], [], []]
        qt = torch.from_numpy(np.ascontiguousarray(q, dtype=np.float64))
        # pk gets slow on very large batches (memory traffic); chunks of 2000 keep it ~3 us/sample.
        for chunk in qt.split(2000):
            with torch.no_grad():
                res = pk_compat.flange_pose_and_jacobian(self.xml, chunk, site=self.site)
            for o, r in zip(out, res):
                o.append(r.numpy())
        return tuple(np.concatenate(o) for o in out)

    def residual(self, q: np.ndarray, target: np.ndarray):
        """Task error e [K, m], task Jacobian [K, m, n], position and orientation error norms [K]."""
        pos, rot, jac = self.fk(q)
        dp = target - pos
        if self.kind == "pose":
            r_err = self.home_rot @ np.swapaxes(rot, 1, 2)  # R* R^T: the rotation still to go
            skew = r_err - np.swapaxes(r_err, 1, 2)
            vee = 0.5 * np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=1)  # sin(th) axis
            cos_th = 0.5 * (np.trace(r_err, axis1=1, axis2=2) - 1)
            sin_th = np.linalg.norm(vee, axis=1)
            th = np.arctan2(sin_th, cos_th)
            # Rotation vector th * axis (exact, so Newton's step is right for larger errors too).
            scale = np.where(sin_th > 1e-12, th / np.maximum(sin_th, 1e-300), 1.0)
            e = np.concatenate([dp, vee * scale[:, None]], axis=1)
            return e, jac, np.linalg.norm(dp, axis=1), th
        if self.kind == "plane":
            e = dp @ self.basis.T
            J = self.basis @ jac[:, :3]
            return e, J, np.linalg.norm(e, axis=1), np.zeros(len(q))
        return dp, jac[:, :3], np.linalg.norm(dp, axis=1), np.zeros(len(q))

    def step(self, q: np.ndarray, e: np.ndarray, J: np.ndarray, damping: float) -> np.ndarray:
        """One Gauss-Newton step [K, n] towards e = 0 and, where redundant, towards home.

        Redundant (m < n): dq = d0 + J^T (J J^T + mu^2 I)^-1 (e - J d0), d0 = q0 - q: the smallest
        step to q0 in the joint metric that satisfies the linearised task. Its fixed points are the
        configurations closest to home on the task's solution manifold (q - q0 in the row space of J).
        Square or over-determined: damped least squares.
        """
        K, m, n = J.shape
        if m < n:
            d0 = self.q0 - q
            rhs = e - np.einsum("kmn,kn->km", J, d0)
            A = J @ np.swapaxes(J, 1, 2) + damping * np.eye(m)
            dq = d0 + np.einsum("kmn,km->kn", J, np.linalg.solve(A, rhs[..., None])[..., 0])
        else:
            A = np.swapaxes(J, 1, 2) @ J + damping * np.eye(n)
            dq = np.linalg.solve(A, np.einsum("kmn,km->kn", J, e)[..., None])[..., 0]
        # Limit the step so a far target cannot throw the iteration onto another IK branch.
        big = np.abs(dq).max(axis=1, keepdims=True)
        return dq * np.minimum(1.0, 0.3 / np.maximum(big, 1e-300))


def _time_grid(duration: float, dt: float) -> np.ndarray:
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise PathError(f"duration: must be > 0, got {duration}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise PathError(f"dt: must be > 0, got {dt}")
    N = int(round(duration / dt))
    if N < 2:
        raise PathError(f"duration {duration} s at dt = {dt} s gives {N} samples; need at least 2")
    return np.arange(N) * dt


def _nodes(spec: PathSpec, t_end: float, vmax: float, H: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """IK nodes in [0, t_end]: every breakpoint, and at most H (and 1 cm of path) apart.

    Returns the node times [M] and a side flag [M] for the derivative stencil: 0 central,
    +1 one-sided forward (at breakpoints and t = 0), -1 backward (at t_end).
    """
    H = max(min(H, 0.01 / max(vmax, 1e-12)), 0.5 * dt)  # nodes closer than the grid are no use
    inner = spec.breakpoints(t_end)
    edges = [0.0] + inner + [t_end]
    # The path is smooth across t = 0 and t_end (it is defined beyond both) unless a breakpoint
    # sits there: the path's formula changes at start_time and, e.g., at square corners.
    near_end = spec.breakpoints(t_end + 0.02)
    kink_at_0 = spec.start_time <= 1e-9
    kink_at_end = any(t_end - 1e-9 <= b for b in near_end)
    times, side = [], []
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        m = max(1, int(math.ceil((b - a) / H - 1e-9)))
        times.extend(a + (b - a) * np.arange(m) / m)
        side.extend([1 if (k > 0 or kink_at_0) else 0] + [0] * (m - 1))
    times.append(t_end)
    side.append(-1 if kink_at_end else 0)
    return np.array(times), np.array(side)


# Five-point finite-difference stencils (offsets in units of h) for d/dt and d2/dt2 at the node.
_STENCILS = {
    0: (np.array([-2, -1, 1, 2]), np.array([1, -8, 8, -1]) / 12.0, np.array([-1, 16, 16, -1]) / 12.0, -30 / 12.0),
    1: (np.array([1, 2, 3, 4]), np.array([48, -36, 16, -3]) / 12.0, np.array([-104, 114, -56, 11]) / 12.0, 35 / 12.0),
}
_STENCILS[-1] = (-_STENCILS[1][0], -_STENCILS[1][1], _STENCILS[1][2], _STENCILS[1][3])


def _hermite5(tn, qn, vn, an, t):
    """Quintic Hermite interpolation of nodes (tn [M], q/v/a [M, n]) at t [T]: q, qd, qdd [T, n]."""
    i = np.clip(np.searchsorted(tn, t, side="right") - 1, 0, len(tn) - 2)
    D = (tn[i + 1] - tn[i])[:, None]
    s = ((t - tn[i]) / D[:, 0])[:, None]
    p0, p1, v0, v1, a0, a1 = qn[i], qn[i + 1], vn[i] * D, vn[i + 1] * D, an[i] * D**2, an[i + 1] * D**2
    dp = p1 - p0
    c3 = 10 * dp - 6 * v0 - 4 * v1 - (3 * a0 - a1) / 2
    c4 = -15 * dp + 8 * v0 + 7 * v1 + (3 * a0 - 2 * a1) / 2
    c5 = 6 * dp - 3 * v0 - 3 * v1 - (a0 - a1) / 2
    c2 = a0 / 2
    q = p0 + s * (v0 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
    qd = (v0 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))) / D
    qdd = (2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))) / D**2
    return q, qd, qdd


def _solve_nodes(task: _Task, targets: np.ndarray, q_init: np.ndarray, iters: int = 60, damping: float = 1e-18,
                 tol: float = 5e-14):
    """Batched IK polish of all rows at once: q [K, n] and the final position/orientation errors [K].

    Stops when the largest step is below `tol` (round-off is ~4e-15 rad) or stops shrinking.
    """
    q = q_init.copy()
    history = []
    for _ in range(iters):
        e, J, _, _ = task.residual(q, targets)
        dq = task.step(q, e, J, damping)
        q += dq
        history.append(np.abs(dq).max())
        if history[-1] < tol or (len(history) > 10 and history[-1] < 1e-10 and history[-1] > 0.5 * min(history[-6:-1])):
            break
    _, _, ep, eo = task.residual(q, targets)
    return q, ep, eo


PREVIEW = 0.5  # s of the path past an episode's end that the planners see (their horizon is 0.3 s)


def joint_reference(robot: RobotModel, spec: PathSpec, duration: float, dt: float,
                    node_spacing: float = 0.05, preview: float = 0.0) -> JointReference:
    """Joint reference following `spec` on t_k = k dt, k = 0 .. round(duration/dt) - 1 (end exclusive).

    preview: seconds of the path past the episode's end, sampled too (`episode_steps` marks the
    end): a planner near the end then plans along the path, not along a straight continuation of
    its last speed. Where the path cannot be continued (it would leave the workspace or a limit),
    the reference ends with the episode instead.

    Method (all kinematics by pytorch-kinematics, float64):
    1. IK nodes at most `node_spacing` s (and 1 cm of path) apart, plus every breakpoint of the path.
    2. Continuation along the nodes, one node after the other, from robot.home_q at t = 0, with a
       linear predictor and a few damped Gauss-Newton steps each: this keeps one IK branch.
    3. A batched Gauss-Newton polish of every node together with four stencil points around it
       (t +- h, t +- 2h, one-sided at breakpoints) down to round-off; the node's qd and qdd are the
       5-point finite differences of these exact IK solutions (the IK map t -> q is smooth between
       breakpoints and C^2 across them).
    4. Quintic Hermite interpolation of (q, qd, qdd) from the nodes onto the grid, verified by FK of
       every grid sample against the path (position and held orientation to TRACKING_TOLERANCE); the
       node spacing is halved, up to three times, if it is not met.

    The task: n >= 6: flange position on the path and orientation held at home; planar arms (n < 6,
    all joint axes parallel): position in the plane of motion, and the path must lie in that plane;
    other arms with n < 6: position. Redundant arms (Panda) take the solution closest to home_q.

    Raises PathError when the path is unreachable (IK residual above 1e-5 m or 1e-4 rad), leaves
    the arm's plane, takes a joint out of its range or above its speed limit, or jumps.
    """
    spec.validate()
    if preview > 0:
        episode = len(_time_grid(duration, dt))
        try:
            longer = joint_reference(robot, spec, duration + preview, dt, node_spacing)
        except PathError:
            return joint_reference(robot, spec, duration, dt, node_spacing)
        longer.episode_steps = episode
        return longer
    t0_clock = _time.perf_counter()
    t = _time_grid(duration, dt)
    task = _Task(robot)
    pos, vel, acc = cartesian_path(spec, t, task.home_pos)

    if task.kind == "plane":
        off = (pos - task.home_pos) @ task.normal
        worst = int(np.argmax(np.abs(off)))
        if abs(off[worst]) > 1e-9:
            arm_plane = repr(task.plane_name) if task.plane_name else f"normal {np.round(task.normal, 3).tolist()}"
            raise PathError(
                f"path plane {spec.plane!r} is not the plane of motion {arm_plane} of planar arm {robot.name}: "
                f"the path leaves it by {abs(off[worst]):.3g} m at t = {t[worst]:.3f} s")

    vmax = float(np.linalg.norm(vel, axis=1).max())
    H = node_spacing
    for attempt in range(4):
        tn, side = _nodes(spec, float(t[-1]), vmax, H, dt)
        qn, vn, an = _node_solutions(task, spec, tn, side)
        q, qd, qdd = _hermite5(tn, qn, vn, an, t)
        ep, eo = _tracking_errors(task, q, pos)
        if max(ep.max(), eo.max()) <= TRACKING_TOLERANCE:
            break
        H /= 2
    worst = int(np.argmax(np.maximum(ep, eo)))
    if max(ep[worst], eo[worst]) > 1e-6:  # the accuracy every reference promises
        raise PathError(f"discontinuous joint reference at t = {t[worst]:.3f} s: no smooth IK solution "
                        f"(flange error {max(ep[worst], eo[worst]):.3g} between IK nodes)")

    _check_limits(robot, t, q, qd, dt)
    rot = task.home_rot if task.kind == "pose" else task.fk(q)[1]
    return JointReference(
        t=t, q=q, qd=qd, qdd=qdd, flange_pos=pos, flange_rot=rot, flange_vel=vel, flange_acc=acc,
        task=task.kind,
        stats={"max_position_error": float(ep.max()), "max_orientation_error": float(eo.max()),
               "nodes": int(len(tn)), "node_spacing": float(np.diff(tn).max()),
               "seconds": _time.perf_counter() - t0_clock},
    )


def _node_solutions(task: _Task, spec: PathSpec, tn: np.ndarray, side: np.ndarray):
    """Exact IK q [M, n] at the nodes and their qd, qdd [M, n] from IK at stencil times."""
    targets = cartesian_path(spec, tn, task.home_pos)[0]
    M, n = len(tn), task.robot.n

    # Continuation, node after node (single-sample pk calls: keep it to a few steps each).
    qs = np.empty((M, n))
    q = task.q0.copy()
    for k in range(M):
        if k >= 2:  # linear predictor from the last two nodes
            q = qs[k - 1] + (qs[k - 1] - qs[k - 2]) * (tn[k] - tn[k - 1]) / (tn[k - 1] - tn[k - 2])
        qk = q[None].copy()
        for _ in range(12 if k == 0 else 6):
            e, J, ep, eo = task.residual(qk, targets[k:k + 1])
            if ep[0] < 1e-7 and eo[0] < 1e-7:  # the batched polish below takes it to round-off
                break
            qk += task.step(qk, e, J, 1e-8)
        if ep[0] > 1e-3 or eo[0] > 1e-2:  # far off: converge this node fully before going on
            qk, ep, eo = _solve_nodes(task, targets[k:k + 1], qk, iters=60, damping=1e-8, tol=1e-12)
            if ep[0] > UNREACHABLE_POSITION or eo[0] > UNREACHABLE_ORIENTATION:
                raise PathError(_unreachable(tn[k], ep[0], eo[0]))
        qs[k] = q = qk[0]

    # Batched polish of the nodes and their stencil points (4 per node), all at once.
    gaps = np.diff(tn)
    h = min(2e-3, 0.2 * gaps.min())
    # One-sided stencils span 4 steps and are one order less accurate: half the step there.
    hs = np.where(side == 0, h, h / 2)
    offsets = np.stack([_STENCILS[int(s)][0] for s in side]) * hs[:, None]  # [M, 4]
    ts = (tn[:, None] + offsets).reshape(-1)
    slope = np.gradient(qs, tn, axis=0) if M > 1 else np.zeros_like(qs)
    q_st = (qs[:, None, :] + offsets[..., None] * slope[:, None, :]).reshape(-1, n)
    all_t = np.concatenate([tn, ts])
    all_targets = cartesian_path(spec, all_t, task.home_pos)[0]
    q_all, ep, eo = _solve_nodes(task, all_targets, np.vstack([qs, q_st]))

    bad = np.nonzero((ep > UNREACHABLE_POSITION) | (eo > UNREACHABLE_ORIENTATION))[0]
    if len(bad):
        k = int(bad[np.argmin(all_t[bad])])
        raise PathError(_unreachable(all_t[k], ep[k], eo[k]))

    qn = q_all[:M]
    qst = q_all[M:].reshape(M, 4, n)
    vn, an = np.empty((M, n)), np.empty((M, n))
    for s in (-1, 0, 1):
        rows = side == s
        if rows.any():
            _, _, w2, w2c = _STENCILS[s]
            hh = h if s == 0 else h / 2
            vn[rows] = _first(s, qn[rows], qst[rows], hh)
            an[rows] = (np.einsum("j,mjn->mn", w2, qst[rows]) + w2c * qn[rows]) / hh**2
    return qn, vn, an


def _unreachable(t: float, ep: float, eo: float) -> str:
    what = f"flange error {ep:.3g} m" if ep > UNREACHABLE_POSITION else f"orientation error {eo:.3g} rad"
    return f"path unreachable at t = {max(t, 0.0):.3f} s: {what}"


def _first(s: int, q0: np.ndarray, qst: np.ndarray, h: float) -> np.ndarray:
    """First derivative at the node from the stencil samples (side s: 0 central, +1 forward, -1 backward)."""
    if s == 0:
        return np.einsum("j,mjn->mn", _STENCILS[0][1], qst) / h
    w = _STENCILS[1][1]
    d = (np.einsum("j,mjn->mn", w, qst) - 25 / 12.0 * q0) / h
    return d if s == 1 else -d


def _tracking_errors(task: _Task, q: np.ndarray, target: np.ndarray):
    """FK (pk) of the reference vs the target: position and orientation error [T]."""
    _, _, ep, eo = task.residual(q, target)
    return ep, eo


def _check_limits(robot: RobotModel, t: np.ndarray, q: np.ndarray, qd: np.ndarray, dt: float) -> None:
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    out = (q < lo - 1e-12) | (q > hi + 1e-12)
    if out.any():
        k, j = _first_hit(out)
        raise PathError(f"joint {robot.joint_names[j]} leaves its range at t = {t[k]:.3f} s: "
                        f"q = {q[k, j]:.4f} rad, range [{lo[j]:.4f}, {hi[j]:.4f}]")
    fast = np.abs(qd) > robot.velocity_limit
    if fast.any():
        k, j = _first_hit(fast)
        raise PathError(f"joint {robot.joint_names[j]} speed {abs(qd[k, j]):.3f} rad/s exceeds its limit "
                        f"{robot.velocity_limit[j]:.3f} rad/s at t = {t[k]:.3f} s")
    step = np.abs(np.diff(q, axis=0))
    local = np.maximum(np.abs(qd[:-1]), np.abs(qd[1:]))
    jump = step > JUMP_FACTOR * local * dt + 1e-9
    if jump.any():
        k, j = _first_hit(jump)
        raise PathError(f"discontinuous joint reference at t = {t[k]:.3f} s: joint {robot.joint_names[j]} "
                        f"jumps by {step[k, j]:.4g} rad in one step (local speed {local[k, j]:.4g} rad/s)")


def _first_hit(mask: np.ndarray) -> tuple[int, int]:
    k = int(np.nonzero(mask.any(axis=1))[0][0])
    return k, int(np.nonzero(mask[k])[0][0])


# ---------------------------------------------------------------------------------------------
# The six default paths (METHOD section 9)
# ---------------------------------------------------------------------------------------------

DEFAULT_PATHS = ("a", "b", "c", "d", "e", "f")
DEFAULT_DURATIONS = {"a": 8.0, "b": 12.0, "c": 8.0, "d": 8.0, "f": 8.0}  # s; "e": via_duration(path)

# Reference points moved off home (m) where a shape would leave a shipped arm's workspace. The Panda's
# home flange is near the edge of its reach for a downward-pointing flange: forward (+x) and upward
# shapes there are unreachable or fold joint 4 past its range, so those start further back/lower.
# planar2's home is 1.76 m from its shoulder (reach 2 m): the square goes down instead of up.
_CENTERS = {
    "panda": {"b": (-0.1, 0.0, 0.0), "c": (-0.1, 0.0, -0.2), "f": (-0.15, 0.0, 0.0)},
    "planar2": {"c": (0.0, 0.0, -0.2)},
}


def via_duration(spec: PathSpec, hold: float = 1.0) -> float:
    """Start hold + all via segments + a final `hold` at the last point (s)."""
    return spec.start_time + len(spec.points) * spec.segment_time + hold


def path_positions(robot: RobotModel, spec: PathSpec, duration: float, dt: float = 0.01) -> np.ndarray:
    """[T, 3] the flange targets of `spec` for `robot` every `dt` over `duration` (no IK)."""
    return cartesian_path(spec, np.arange(0.0, duration, dt), _Task(robot).home_pos)[0]


def motion_plane_normal(robot: RobotModel) -> np.ndarray | None:
    """The common joint axis (world frame, at home) of a planar arm (n < 6, all axes parallel),
    the normal of its plane of motion; None for other arms."""
    task = _Task(robot)
    return task.normal if task.kind == "plane" else None


def default_paths(robot: RobotModel, names=None) -> dict[str, PathSpec]:
    """The six paths of METHOD section 9 for `robot`, keyed "a" to "f" (or only those in `names`).

    UR5e (and any arm that is not planar): (a) circle r 0.15 in the vertical x-z plane, period 4 s;
    (b) figure-eight (Gerono) amplitude 0.15 in the horizontal x-y plane, period 6 s; (c) square side
    0.2 in the x-z plane, 8 s per loop; (d) helix r 0.1 in the x-y plane, loops of 4 s, rising 0.2
    along z over 1.75 loops, so the rise is complete at t = 8 s; (e) pick and place: above the pick
    point, the pick point (the second via point), above the place point, the place point, 1.5 s
    each (total via_duration = 7.5 s); (f) line 0.4 along x, back and forth every 4 s. Each holds
    0.5 s at the start and ramps up over 1 s.
    The Panda gets the same shapes, sizes and planes, with b, c and f moved back (and c down) into its
    workspace (`_CENTERS`). Planar arms get every path in their plane of motion (x-z for planar2):
    the figure-eight too, and the helix seen from the side (rise_along = "in_plane": a circle whose
    centre rises 0.2 along z).
    Any other arm (a user's MJCF) gets these shapes with every length times reach(arm) / reach(UR5e)
    (`reach`), the periods and durations unchanged, each checked by `joint_reference` over its
    scenario's duration and, where it fails, fitted by `_fit` (moved towards the base, then shrunk).
    Raises PathError naming the scenario that cannot be fitted into the arm's workspace.
    """
    names = sorted(set(DEFAULT_PATHS if names is None else names))
    for key in names:
        if key not in DEFAULT_PATHS:
            raise PathError(f"unknown default path {key!r}: expected some of {', '.join(DEFAULT_PATHS)}")
    task = _Task(robot)
    if is_shipped(robot):
        paths = _ur5e_sized_paths(task, _CENTERS.get(robot.name, {}))
        return {key: paths[key] for key in names}
    paths = _ur5e_sized_paths(task, {})
    scale = reach(robot) / reach(RobotModel.from_mjcf("ur5e"))
    return {key: _fit(robot, task, key, _resized(paths[key], scale), scale) for key in names}


def _ur5e_sized_paths(task: _Task, centers: dict) -> dict[str, PathSpec]:
    """The six shapes at the UR5e's sizes around `task`'s home flange (see `default_paths`)."""
    robot = task.robot
    plane = task.plane_name if task.kind == "plane" else None
    if task.kind == "plane" and plane is None:
        raise PathError(f"robot {robot.name}: default paths need a planar arm moving in the x-z, y-z or x-y plane")
    vertical = plane or "xz"
    horizontal = plane or "xy"
    u1 = _AXES[vertical][0]
    lateral = np.zeros(3) if plane else _AXES[horizontal][1]  # y for 3-D arms; planar arms stay in plane
    up = np.array([0.0, 0.0, 1.0])
    pick, place = 0.12 * u1 + 0.05 * lateral, -0.12 * u1 - 0.05 * lateral
    points = tuple(tuple(float(c) for c in p)
                   for p in (pick - 0.05 * up, pick - 0.15 * up, place - 0.05 * up, place - 0.15 * up))
    c = lambda key: centers.get(key, (0.0, 0.0, 0.0))  # noqa: E731
    return {
        "a": PathSpec(kind="circle", plane=vertical, center=c("a"), radius=0.15, period=4.0),
        "b": PathSpec(kind="figure_eight", plane=horizontal, center=c("b"), amplitude=0.15, period=6.0),
        "c": PathSpec(kind="square", plane=vertical, center=c("c"), side=0.2, period=8.0),
        "d": PathSpec(kind="helix", plane=horizontal, center=c("d"), radius=0.1, rise=0.2, turns=1.75, period=4.0,
                      rise_along="in_plane" if plane else "normal"),
        "e": PathSpec(kind="via_points", center=c("e"), points=points, segment_time=1.5),
        "f": PathSpec(kind="line", plane=vertical, center=c("f"), length=0.4, period=4.0),
    }


# ---------------------------------------------------------------------------------------------
# Other arms: the paths scaled to the arm's reach, and fitted into its workspace
# ---------------------------------------------------------------------------------------------

REACH_SAMPLES = 8192
# Fallback of `_fit`, tried in order: the shape at full size moved towards the base, then shrunk.
FIT_SHRINK = (1.0, 0.75, 0.5)
FIT_SHIFT = 0.1  # m at UR5e scale (times the reach ratio): the Panda's hand-placed moves are 0.1-0.2 m

_reach_cache: dict = {}
_fit_cache: dict = {}


def is_shipped(robot: RobotModel) -> bool:
    """A shipped model, by name and file: it keeps its own (published) paths."""
    if robot.name not in SHIPPED_ROBOTS:
        return False
    return Path(robot.mjcf_path).resolve() == (MODELS_DIR / f"{robot.name}.xml").resolve()


def _robot_key(robot: RobotModel) -> tuple:
    return (str(Path(robot.mjcf_path).resolve()), robot.mjcf_sha256, robot.flange_site)


def first_joint_anchor(robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """World position of the first joint's anchor and its unit axis. The anchor lies on the axis,
    so it does not move with that joint; the placement is the model's, at q = qpos_ref."""
    R = quat_to_mat(robot.tree_quat[0])
    axis = R @ robot.joint_axis[0]
    return robot.tree_pos[0] + R @ robot.joint_anchor[0], axis / np.linalg.norm(axis)


def reach(robot: RobotModel, samples: int = REACH_SAMPLES) -> float:
    """Reach estimate (m): the largest distance from the first joint's anchor to the flange site
    over `samples` configurations drawn uniformly (seed 0) within the joint ranges (one full turn
    where a joint is unlimited or turns further), by the pytorch-kinematics FK of the IK.

    Sampled FK rather than the sum of the link lengths: it honours joint ranges (an elbow that
    cannot straighten), lets offsets that fold back cancel (the Panda's +-0.0825 m) and needs no
    rule for which offsets are links. As a maximum over samples it is a lower bound; on the shipped
    arms 8192 samples are within 0.1% of 100000. It is measured to the flange site, so wrist and
    tool offsets count; the UR5e's estimate (0.969 m) is higher than its published 0.85 m, which is
    why the scale of other arms is this estimate over the UR5e's own, like for like.
    """
    key = _robot_key(robot) + (samples,)
    if key not in _reach_cache:
        lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
        turn = hi - lo >= 2 * np.pi  # FK is 2 pi periodic: one turn covers such a joint
        lo, hi = np.where(turn, -np.pi, lo), np.where(turn, np.pi, hi)
        q = np.random.default_rng(0).uniform(lo, hi, (samples, robot.n))
        anchor, _ = first_joint_anchor(robot)
        pos = _Task(robot).fk(q)[0]
        _reach_cache[key] = float(np.linalg.norm(pos - anchor, axis=1).max())
    return _reach_cache[key]


def _resized(spec: PathSpec, factor: float, center=None) -> PathSpec:
    """`spec` with every length times `factor` (periods and times kept), and its centre replaced."""
    return dataclasses.replace(
        spec, radius=spec.radius * factor, amplitude=spec.amplitude * factor, side=spec.side * factor,
        rise=spec.rise * factor, length=spec.length * factor,
        points=tuple(tuple(c * factor for c in p) for p in spec.points),
        center=spec.center if center is None else tuple(float(c) for c in center))


def _shifts(robot: RobotModel, task: _Task, scale: float) -> list[np.ndarray]:
    """Centre offsets `_fit` tries: none, back (horizontally towards the first joint's axis), down,
    and both; each FIT_SHIFT * scale long, kept in the plane of a planar arm (a direction with
    nothing left in it is dropped)."""
    anchor, _ = first_joint_anchor(robot)
    keep = np.eye(3) if task.kind != "plane" else np.eye(3) - np.outer(task.normal, task.normal)
    back = (anchor - task.home_pos) * [1.0, 1.0, 0.0]
    units = []
    for d in (keep @ back, keep @ np.array([0.0, 0.0, -1.0])):
        if np.linalg.norm(d) > 1e-6:
            units.append(d / np.linalg.norm(d))
    if len(units) == 2:
        units.append(units[0] + units[1])
    return [np.zeros(3)] + [u * FIT_SHIFT * scale for u in units]


def _fit(robot: RobotModel, task: _Task, key: str, spec: PathSpec, scale: float) -> PathSpec:
    """The first of `spec` moved (`_shifts`) and shrunk (FIT_SHRINK) that `joint_reference` accepts
    from the home pose over the scenario's duration (reachable, in range, below the speed limits,
    continuous). Deterministic, so the outcome (a path or the error) is cached per model file,
    flange site and path."""
    cache = _robot_key(robot) + (key, spec, FIT_SHRINK)
    if isinstance(_fit_cache.get(cache), str):
        raise PathError(_fit_cache[cache])
    if cache in _fit_cache:
        return _fit_cache[cache]
    duration = DEFAULT_DURATIONS.get(key) or via_duration(spec)
    last = None
    for shrink in FIT_SHRINK:
        for shift in _shifts(robot, task, scale):
            candidate = _resized(spec, shrink, np.array(spec.center) + shift)
            try:
                joint_reference(robot, candidate, duration, robot.timestep)
            except PathError as exc:
                last = exc
                continue
            _fit_cache[cache] = candidate
            return candidate
    _fit_cache[cache] = (
        f"scenario {key}: the {spec.kind} path cannot be fitted into the workspace of {robot.name} "
        f"(sizes x{scale:.3f} of the UR5e's by reach {reach(robot):.3f} m, moved up to "
        f"{FIT_SHIFT * scale:.3f} m towards the base and shrunk to x{FIT_SHRINK[-1]}): {last}")
    raise PathError(_fit_cache[cache])


__all__ = [
    "DEFAULT_DURATIONS", "DEFAULT_PATHS", "JointReference", "KINDS", "PLANES", "PREVIEW", "PathError", "PathSpec",
    "cartesian_path",
    "default_paths", "first_joint_anchor", "is_shipped", "joint_reference", "motion_plane_normal", "path_positions",
    "reach",
    "via_duration",
]
