"""The path's speed where its torque passes a budget: time scaling of the reference (a reference
governor in the sense of time-optimal path parameterisation, Bobrow et al. 1985; Pham 2014).

Passed at a rate sigma = d phase / dt, a path q_s(phase) needs the torque
    tau(sigma) = g(q) + o + sigma D q_s' + sigma^2 (M(q) q_s'' + c(q, q_s')) + sigma' M(q) q_s'
(D the joints' damping, o the torque the inner loop adds for f_hat: the learned part of the budget,
the payload it picked, either f_hat itself evaluated on the path or the payload identified from it,
whose torque scales with sigma as the arm's own (dynamics/payload.py); optionally also the torque
the inner loop is measured to ask beyond all that, low-passed and held ahead: `measured`). At
sigma' = 0 the largest rate that keeps every limit at each sample of the path ahead is found by
bisection on that quadratic. The rate now may be at
most what still lets it come down to every such bound ahead at |sigma'| <= `rate`: the
maximum-velocity curve's backward pass, on a lookahead window. The tracking MPC then follows a
reference its torque limits admit, and the flange follows the path, slower where it must.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_dmpc.core.config import ConfigError, check_non_negative, check_positive, multiple_of
from warp_dmpc.core.reference import JointReference
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.dynamics.payload import PathRegressors, PayloadEstimator

RETIME_STAGES = 4  # a retimed reference is computed this many horizons ahead (and retimed again half way)


@dataclass(frozen=True)
class TimeScalingConfig:
    enabled: bool = True  # off: the reference is followed at its own time, whatever torque it needs
    margin: float = 0.2  # share of each torque limit kept for the inner loop's feedback and f_hat's chatter
    rate: float = 1.0  # 1/s, the most |d sigma / dt| down: a change of speed along the path costs sigma' M q_s'
    # of torque (about 10 N m on the UR5e's shoulder at 1/s on scenario h's eight). Faster and with a wider
    # margin h saturates less, but the path is slowed where the arm has the torque. With dmpc train's
    # checkpoint, the share of h's steps saturated (UR5e, Panda) and the Panda's e (whose arm has the torque:
    # 0.03 % saturated at the nominal budget) RMS by the time where no limit binds, with the learned torque
    # budget: 0.2 and 1/s (a committed docs/results/deep_value run): 4.3-6.5 %, 18-29 %, e 0.13 mm; 0.3 and
    # 3/s (a committed run, since replaced): 1.1-2.5 %, 4.8-6.8 %, e 43 mm; diagnostic runs, 0.2 and 3/s:
    # 3.5-3.6 %, 12-13 %, e 2.7 mm; 0.25 and 3/s, e 13 mm. With the payload budget (the default) at 0.2 and
    # 1/s: 3.0-6.9 %, 8.8-14 %, e 0.036 mm (the inversion alone's); with the inner loop's compensation headroom
    # (a committed run, since replaced): 1.1-5.2 %, 1.9-8.2 %, e as the inversion alone's; with the rated payload
    # in reserve too (the committed run): 0 %, 0 %, e as the inversion alone's
    rise: float = 1.0  # 1/s, the most d sigma / dt back up
    lookahead: float = 0.5  # s of the path (at its own speed) the bounds are looked for ahead
    stride: float = 0.02  # s along the path between the samples checked
    floor: float = 0.2  # the slowest rate: the path is never stopped for good
    measured: float = 0.0  # s, the low-pass of the torque the inner loop commands beyond this model's
    # prediction at the path's point now, held in the budget ahead (0: not counted). Off by default: in the
    # nominal episodes with dmpc train's checkpoint (diagnostic, not a committed run), 0.05 s took h's
    # saturation from 1.8 to 0.7 % (UR5e) and 16 to 13 % (Panda), but it counts i's noise: the Panda's i
    # path was slowed until the arm crossed its range in 93 steps (0 without), and at 0.25 s its RMS where
    # no limit binds rose from 8.4 to 12.7 mm

    def validate(self, where: str = "time_scaling") -> None:
        check_positive(where, rate=self.rate, rise=self.rise, lookahead=self.lookahead, stride=self.stride)
        check_non_negative(where, measured=self.measured)
        if not 0.0 <= self.margin < 1.0:
            raise ConfigError(f"{where}.margin: expected a share in [0, 1), got {self.margin}")
        if not 0.0 < self.floor <= 1.0:
            raise ConfigError(f"{where}.floor: expected a rate in (0, 1], got {self.floor}")


def _torque_terms(dyn: ArmDynamics, src: JointReference, phases: np.ndarray, rate: float, learned=None,
                  payload=None, regressors: PathRegressors | None = None):
    """(hold, d1, d2) [S, n] of tau(sigma) = hold + sigma d1 + sigma^2 d2 at the source path's
    `phases` (s along it): d1 the joints' damping, d2 inertia and Coriolis, hold gravity with f_hat's
    compensation -M f_hat when `learned` (f_hat of states [S, 2n], on the path passed at `rate`);
    `payload`: theta = (m, m c) of a payload on the flange, its torque in each term, or thetas [P, 4] of
    payloads each of which the path must carry: then [P S, n], payload by payload (`regressors`: the
    source path's cached regressors; without them, those of these samples alone are computed)."""
    idx = np.clip(np.rint(phases / src.dt).astype(int), 0, len(src.t) - 1)
    q, qd, qdd = src.q[idx], src.qd[idx], src.qdd[idx]
    zeros = np.zeros_like(qd)
    rows = [(q, qd, qdd), (q, 0.5 * qd, 0.25 * qdd), (q, zeros, zeros)]  # sigma = 1, 1/2, at rest
    if learned is not None:  # -M f_hat as the torque of the acceleration -f_hat at rest, less gravity
        rows.append((q, zeros, -learned(np.concatenate([q, rate * qd], axis=1))))
    tau = dyn.inverse_dynamics(*(np.concatenate(a) for a in zip(*rows)))
    S, n = len(idx), dyn.n
    terms = tau[: 3 * S].reshape(1, 3, S, n)  # [P, (full, half, rest), S, n]
    if payload is not None:  # (its regressor is quadratic in qd and linear in qdd, as the arm's own torque)
        if regressors is None or regressors.path is not src:
            regressors = PathRegressors(dyn, src, chunk=1)
        y = regressors.at(idx, (1.0, 0.5, 0.0))  # [3, S, n, 4]
        thetas = np.atleast_2d(np.asarray(payload, dtype=np.float64))  # [P, 4]
        terms = terms + np.moveaxis(y @ thetas.T, -1, 0)
    full, half, rest = (terms[:, i].reshape(-1, n) for i in range(3))
    d1 = 4 * (half - rest) - (full - rest)
    hold = rest if learned is None else np.tile(tau[3 * S:], (len(terms), 1))
    return hold, d1, (full - rest) - d1


def source_path(reference: JointReference) -> JointReference:
    """The path as it was made, which a retimed reference passes at its rate."""
    return reference.source if reference.source is not None else reference


def _terms_now(dyn: ArmDynamics, reference: JointReference, step: int, learned=None, payload=None,
               regressors=None):
    """(hold, d1, d2) [n] of `_torque_terms` at control step `step` of `reference` (with the first of
    several payloads), and its rate there."""
    phase, rate = reference.phases()
    step = min(step, len(reference.t) - 1)
    if payload is not None:  # (only the first counts here: the others are not computed)
        payload = np.atleast_2d(payload)[:1]
    hold, d1, d2 = _torque_terms(dyn, source_path(reference), np.array([phase[step]]), float(rate[step]), learned,
                                 payload, regressors)
    return hold[0], d1[0], d2[0], rate[step]


def path_torque(dyn: ArmDynamics, reference: JointReference, step: int, learned=None, payload=None,
                regressors=None) -> np.ndarray:
    """[n] the torque this model says the path needs at control step `step` of `reference`, at its
    phase and rate there (learned, payload, regressors: as `rate_bounds`)."""
    hold, d1, d2, rate = _terms_now(dyn, reference, step, learned, payload, regressors)
    return hold + rate * d1 + rate ** 2 * d2


def holding_torque(dyn: ArmDynamics, reference: JointReference, step: int, learned=None, payload=None) -> np.ndarray:
    """[n] the part of `path_torque` no rate removes: the torque of holding the path still at control
    step `step` (gravity, with f_hat's compensation when `learned`, evaluated at the rate there).
    Where it passes a limit less the margin, slowing cannot keep the budget."""
    return _terms_now(dyn, reference, step, learned, payload)[0]


def rate_bounds(dyn: ArmDynamics, reference: JointReference, phase: float, rate: float, config: TimeScalingConfig,
                learned=None, offset=None, payload=None, regressors=None) -> tuple[np.ndarray, np.ndarray]:
    """(along-path times [S], the largest rate [S] at each) of the source path ahead of `phase` (s
    along it) whose torque keeps the limits less the margin, with the inner loop's f_hat
    compensation -M f_hat when `learned` (f_hat of states [S, 2n], evaluated on the path ahead passed
    at `rate`) is given, else the nominal model's torque alone; `offset` [n]: a torque held ahead;
    `payload`: theta = (m, m c), a payload's torque on the path ahead (dynamics/payload.py), or thetas
    [P, 4] of payloads it may carry, each of which must keep the limits, with the source path's
    `regressors` when cached."""
    ahead = np.arange(0.0, config.lookahead + 1e-9, config.stride)
    hold, d1, d2 = _torque_terms(dyn, source_path(reference), phase + ahead, rate, learned, payload, regressors)
    S = len(hold)  # (each payload's samples: the bound is the least of theirs)
    if offset is not None:
        hold = hold + offset
    limit = dyn.robot.torque_limit * (1.0 - config.margin)

    def keeps(sigma):  # [S] every joint within its limit at the rates sigma [S]
        s = sigma[:, None]
        return np.all(np.abs(hold + s * d1 + s * s * d2) <= limit, axis=1)

    lo, hi = np.zeros(S), np.ones(S)
    done = keeps(hi)
    if done.all():  # (the common case: the path ahead needs less than the budget)
        return ahead, np.ones(len(ahead))
    lo[done] = 1.0
    stuck = ~keeps(lo)  # not even held there
    for _ in range(24):  # bisection to the first rate where a limit is met (to 2^-24)
        mid = 0.5 * (lo + hi)
        ok = keeps(mid)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return ahead, np.where(done, 1.0, np.where(stuck, 0.0, lo)).reshape(-1, len(ahead)).min(axis=0)


def next_rate(dyn: ArmDynamics, reference: JointReference, step: int, dt_stage: float, config: TimeScalingConfig,
              learned=None, offset=None, payload=None, regressors=None) -> tuple[float, float]:
    """(the rate at control step `step`, the rate one stage later) for `reference` retimed from
    `step`: towards the largest rate that can still come down to every bound ahead, by at most
    `config.rate` dt_stage (learned, offset, payload, regressors: as `rate_bounds`)."""
    phase, rate = reference.phases()
    step = min(step, len(reference.t) - 1)
    now = float(rate[step])
    ahead, bound = rate_bounds(dyn, reference, float(phase[step]), now, config, learned, offset, payload,
                               regressors)
    allowed = float(np.min(bound + config.rate * ahead))  # (reaching a sample takes at least its path time)
    return now, float(np.clip(min(allowed, 1.0), max(now - config.rate * dt_stage, config.floor),
                              now + config.rise * dt_stage))


def counted_torque(config) -> tuple[bool, bool]:
    """(whether f_hat itself is evaluated on the path, whether a payload is identified from its compensation):
    what a cascade's (`config`, a CascadeConfig) time scaling counts beyond the nominal model. Both need an
    inner loop that learns, on a plan without f_hat in its model."""
    adapts = config.inner.adapt and not config.learned_plan
    return (adapts and config.torque_budget in ("learned", "learned-bounds"),
            adapts and config.torque_budget == "payload")


def counts_command(config) -> bool:
    """Whether a cascade's time scaling holds the torque its inner loop asks beyond the model (`measured`):
    only with a learned part of the budget to measure it against."""
    return any(counted_torque(config)) and config.time_scaling.measured > 0.0


class PathRetimer:
    """How a cascade's reference is retimed at each replan (`decide`), with what that carries over an episode:
    the payload identified from the inner loop's f_hat compensation (the "payload" budget) and the low-passed
    torque the model misses (`measured`). It runs beside the planner (control/planner_worker.py), so under the
    real-time runtime in the planner's process, where its ~1 ms a replan costs the inner loop's period nothing;
    a budget with f_hat itself on the path (`learned`) needs the inner loop's network, and runs in its process."""

    def __init__(self, dyn: ArmDynamics, config, dt: float, learned=None):
        """config: the cascade's (a CascadeConfig); dt: the control step; learned: f_hat of states [S, 2n] (the
        learned budget's; None: the payload or the nominal budget, as `config.torque_budget` says)."""
        self.dyn, self.config, self.learned = dyn, config, learned
        self.hold = multiple_of("controller.dt_mpc", config.dt_mpc, dt, "control step")
        self.span = RETIME_STAGES * (config.horizon + 1) * self.hold  # what a plan reads, with room for faults
        self.payload = PayloadEstimator(dyn, config.payload) if counted_torque(config)[1] else None
        self.counts_command = counts_command(config)
        self._regressors: PathRegressors | None = None

    def reset(self, reference: JointReference) -> None:
        """A new episode along `reference`: nothing identified, nothing missed."""
        self._unexplained = np.zeros(self.dyn.n)  # the low-passed torque the inner loop asked beyond this model's
        if self.payload is not None:
            self.payload.reset()
            self._regressors = PathRegressors(self.dyn, source_path(reference))

    def budget(self):
        """(learned, payload): what the time scaling adds to the nominal model's torque now (f_hat on the path,
        and the thetas [P, 4] it must carry, the identified one first; None where the budget does not count it)."""
        return self.learned, (None if self.payload is None else self.payload.budgeted)

    @property
    def payload_mass(self) -> float:
        """kg, the payload identified last (nan: none is)."""
        return float("nan") if self.payload is None else self.payload.mass

    def decide(self, reference: JointReference, step: int, seen=None, seen_time: float = 0.0,
               command=None) -> tuple[float, float, int] | None:
        """How `reference` is to be retimed from control step `step`: (its rate there, a stage later, the samples
        retimed), or None where the rate stays and the retimed samples reach far enough. seen [4n]: the means of
        (q, qd, qdd_d, f_hat) over the last `seen_time` s, the payload's sample; command [n]: the inner loop's mean
        torque over the last stage (`measured`); None where there was none (the sign law's chatter averages out)."""
        ts, dt_stage = self.config.time_scaling, self.config.dt_mpc
        if self.payload is not None and seen is not None:
            q, qd, qdd, f_hat = np.split(np.asarray(seen, dtype=np.float64), 4)
            torque = -self.dyn.mass_matrix(q[None])[0] @ f_hat  # what the inner loop adds for f_hat
            self.payload.update(q, qd, qdd, torque, seen_time)
        learned, payload = self.budget()
        offset = None
        if self.counts_command and command is not None:  # what the model misses now, held ahead
            missed = command - path_torque(self.dyn, reference, step, learned, payload, self._regressors)
            self._unexplained += dt_stage / (ts.measured + dt_stage) * (missed - self._unexplained)
            offset = self._unexplained
        now, rate = next_rate(self.dyn, reference, step, dt_stage, ts, learned, offset, payload, self._regressors)
        until = reference.valid_until
        if rate == now and (until is None or step + self.span // 2 < until):
            return None
        return now, rate, self.span
