"""The joint-space reference that flows from the scenarios' paths (sim/paths.py, inverse
kinematics) to every controller and planner."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class JointReference:
    """A joint reference on the grid t_k = k dt, k = 0 .. N-1 (N = round(duration / dt)).

    t [T]; q, qd, qdd [T, n]; flange_pos, flange_vel, flange_acc [T, 3]: the Cartesian target and its
    derivatives; flange_rot: the orientation target [3, 3] when the task holds the orientation
    (task == "pose"), else [T, 3, 3] the orientation the reference happens to have. All float64.
    task: "pose" (n >= 6), "plane" (planar arm, in-plane position) or "position".
    stats: accuracy and timing figures (max_position_error, max_orientation_error, nodes, seconds).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    flange_pos: np.ndarray
    flange_rot: np.ndarray
    flange_vel: np.ndarray
    flange_acc: np.ndarray
    task: str = "pose"
    stats: dict = field(default_factory=dict)
    episode_steps: int | None = None  # the episode's control steps; the samples after them are a
    # preview of the path that a planner looks ahead into at the episode's end (None: all samples)
    # A retimed reference (`retimed`, `paused`): the same path, passed at another speed. phase [T]: the
    # time along `source` (the reference as the path made it) of each sample; rate [T]: d phase / dt
    source: "JointReference | None" = None
    phase: np.ndarray | None = None
    rate: np.ndarray | None = None
    valid_until: int | None = None  # a retimed reference's samples from here on are not yet retimed (`retimed`'s span)

    @property
    def steps(self) -> int:
        """The episode's length in control steps (the preview excluded)."""
        return len(self.t) if self.episode_steps is None else self.episode_steps

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0

    def phases(self) -> tuple[np.ndarray, np.ndarray]:
        """(phase [T], rate [T]): each sample's time along the source path and how fast it passes."""
        if self.phase is None:
            return self.t - self.t[0], np.ones(len(self.t))
        return self.phase, self.rate

    def paused(self, at: int, steps: int) -> "JointReference":
        """This reference with the task paused at sample `at` for `steps` samples (the point held at
        rest), the rest of it coming that much later; the episode's length unchanged. What a
        controller follows after a hold (control/realtime.py)."""
        at = min(max(at, 0), len(self.t) - 1)

        def held(a, zero=False):
            still = np.zeros_like(a[at: at + 1]) if zero else a[at: at + 1]
            return np.concatenate([a[:at], np.repeat(still, steps, axis=0), a[at:]])

        rot = self.flange_rot if self.flange_rot.ndim == 2 else held(self.flange_rot)
        phase, rate = self.phases()
        return JointReference(self.t[0] + self.dt * np.arange(len(self.t) + steps), held(self.q), held(self.qd, True),
                              held(self.qdd, True), held(self.flange_pos), rot, held(self.flange_vel, True),
                              held(self.flange_acc, True), self.task, self.stats, self.steps,
                              self.source if self.source is not None else self, held(phase), held(rate, True),
                              None if self.valid_until is None else self.valid_until + (steps if at < self.valid_until else 0))

    def _stacked(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(values [T, F], their time derivatives [T, F], n): q, qd, flange_pos, flange_vel, qdd,
        flange_acc side by side (the last two without derivatives), built once per reference."""
        if getattr(self, "_stack", None) is None:
            zeros = np.zeros((len(self.t), self.q.shape[1] + 3))
            self._stack = (np.concatenate([self.q, self.qd, self.flange_pos, self.flange_vel, self.qdd, self.flange_acc], 1),
                           np.concatenate([self.qd, self.qdd, self.flange_vel, self.flange_acc, zeros], 1))
        return (*self._stack, self.q.shape[1])

    def retimed(self, at: int, rate_from: float, rate_to: float, ramp: int, span: int | None = None) -> "JointReference":
        """This reference from sample `at` on passing its source path at a rate (d phase / dt) that runs
        linearly from `rate_from` to `rate_to` over `ramp` samples, then stays: q(t) = q_s(phase(t)),
        qd = rate qd_s, qdd = rate^2 qdd_s + rate' qd_s (the time scaling of a path, as in time-optimal
        path parameterisation). The samples before `at` are kept and the length is unchanged; the tail
        is always sampled from the source, so retiming again does not interpolate an interpolation.
        `span`: only that many samples from `at` are computed (`valid_until` says where they end; the
        rest keep this reference's): a controller that retimes every stage needs no more."""
        at = min(max(int(at), 0), len(self.t) - 1)
        src = self.source if self.source is not None else self
        phase, rate = self.phases()
        dt = self.dt
        end = len(self.t) if span is None else min(len(self.t), at + max(int(span), 1))
        m = np.arange(end - at, dtype=np.float64)
        ramp = max(int(ramp), 1)
        slope = (rate_to - rate_from) / ramp
        r = rate_from + slope * np.minimum(m, ramp)
        # the phase integrates the rate (exactly: it is piecewise linear in the samples)
        ramped = np.minimum(m, ramp)
        p_tail = phase[at] + dt * (rate_from * ramped + 0.5 * slope * ramped**2 + rate_to * np.maximum(m - ramp, 0.0))
        r_dot = np.where(m < ramp, slope / dt, 0.0)
        u = np.clip(p_tail / src.dt, 0.0, len(src.t) - 1.0)
        i0 = np.minimum(np.floor(u).astype(int), len(src.t) - 2)
        w = (u - i0)[:, None]
        # cubic Hermite between the source's samples, with its own derivatives: positions and speeds
        # consistent with each other to O(h^3) (linear ones would give speeds off by h qdd / 2); every
        # field in one pass over the source's stacked samples
        values, slopes, n = src._stacked()
        h = src.dt
        h00, h10, h01, h11 = 2 * w**3 - 3 * w**2 + 1, (w**3 - 2 * w**2 + w) * h, 3 * w**2 - 2 * w**3, (w**3 - w**2) * h
        v = h00 * values[i0] + h10 * slopes[i0] + h01 * values[i0 + 1] + h11 * slopes[i0 + 1]
        v[:, 2 * n + 6:] = (1.0 - w) * values[i0, 2 * n + 6:] + w * values[i0 + 1, 2 * n + 6:]  # qdd, flange_acc
        r_, rd = r[:, None], r_dot[:, None]
        q, qd_s, p, v_s = v[:, :n], v[:, n: 2 * n], v[:, 2 * n: 2 * n + 3], v[:, 2 * n + 3: 2 * n + 6]
        qdd_s, a_s = v[:, 2 * n + 6: 3 * n + 6], v[:, 3 * n + 6:]
        tail = {"q": q, "qd": r_ * qd_s, "qdd": r_**2 * qdd_s + rd * qd_s, "flange_pos": p, "flange_vel": r_ * v_s,
                "flange_acc": r_**2 * a_s + rd * v_s, "phase": p_tail, "rate": r}
        if self.flange_rot.ndim == 3:
            tail["flange_rot"] = src.flange_rot[np.rint(u).astype(int)]
        out = {"phase": phase, "rate": rate, **{k: getattr(self, k) for k in tail if k not in ("phase", "rate")}}
        out = {k: a.copy() for k, a in out.items()}
        for k, a in tail.items():
            out[k][at:end] = a
        rot = out.pop("flange_rot", self.flange_rot)
        return JointReference(self.t, out["q"], out["qd"], out["qdd"], out["flange_pos"], rot, out["flange_vel"],
                              out["flange_acc"], self.task, self.stats, self.episode_steps, src, out["phase"], out["rate"],
                              valid_until=None if end == len(self.t) else end)
