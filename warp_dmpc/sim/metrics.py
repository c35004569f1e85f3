"""Tracking metrics of an episode record: what the paper's claims are measured with."""

from __future__ import annotations

import numpy as np

from warp_dmpc.robots.model import RobotModel

RECOVERY_THRESHOLD = 2e-3  # m: "back within 2 mm"
FINAL_FRACTION = 0.25  # the final window: the last quarter of the run


def flange_error(record: dict) -> np.ndarray:
    """[T] distance between the flange and its reference (m)."""
    return np.linalg.norm(record["flange_pos"] - record["flange_ref"], axis=1)


def path_distance(points: np.ndarray, path: np.ndarray, stride: int = 20, candidates: int = 4,
                  nearest: bool = False):
    """[T] distance (m) from each point [T, 3] to the polyline through `path` [P, 3]: how far the
    flange is from the path, whenever along it (a controller that slows down where it must is not
    charged for the delay, only for leaving the path). The nearest of every `stride`-th sample
    picks `candidates` stretches of the path, and the segments within a stride of each are measured.
    nearest: also [T] the path sample each point is nearest (the start of its nearest segment)."""
    P = len(path)
    if P < 2:
        d = np.linalg.norm(points - path[:1], axis=1)
        return (d, np.zeros(len(points), dtype=int)) if nearest else d
    coarse = path[::stride]
    d2 = ((points[:, None, :] - coarse[None]) ** 2).sum(-1)  # [T, P / stride]
    k = min(candidates, len(coarse))
    best = np.argpartition(d2, k - 1, axis=1)[:, :k] * stride  # [T, k] sample indices
    window = np.arange(-stride, stride + 1)
    idx = np.clip((best[:, :, None] + window).reshape(len(points), -1), 0, P - 2)  # [T, W] segment indices
    a, seg = path[idx], path[idx + 1] - path[idx]
    rel = points[:, None, :] - a
    s = np.clip(np.einsum("twi,twi->tw", rel, seg) / np.maximum(np.einsum("twi,twi->tw", seg, seg), 1e-300), 0.0, 1.0)
    gap = rel - s[..., None] * seg
    d2 = np.einsum("twi,twi->tw", gap, gap)
    best = d2.argmin(axis=1)
    d = np.sqrt(d2[np.arange(len(points)), best])
    return (d, idx[np.arange(len(points)), best]) if nearest else d


def recovery_times(t: np.ndarray, error: np.ndarray, onsets, threshold: float = RECOVERY_THRESHOLD) -> list[float]:
    """Per onset: the time after it until the error is below `threshold` for good (until the next
    onset or the end); 0 if it never left, inf if it never came back."""
    onsets = sorted(onsets)
    times = []
    for i, onset in enumerate(onsets):
        end = onsets[i + 1] if i + 1 < len(onsets) else np.inf
        window = (t >= onset) & (t < end)
        above = np.flatnonzero(window & (error > threshold))
        if len(above) == 0:
            times.append(0.0)
        elif above[-1] + 1 >= len(t) or not window[above[-1] + 1]:
            times.append(float("inf"))  # still above at the end of its window
        else:
            times.append(float(t[above[-1] + 1] - onset))
    return times


def tracking_metrics(record: dict, onsets=(), torque_limit=None, threshold: float = RECOVERY_THRESHOLD) -> dict:
    """RMS, max and final-window RMS of the flange error (mm), recovery time after each onset (s),
    and the fraction of steps with a torque at its limit."""
    error = flange_error(record)
    t = record["t"]
    final = error[int((1 - FINAL_FRACTION) * len(error)) :]
    recovery = recovery_times(t, error, onsets, threshold)
    return {
        "rms_mm": float(np.sqrt(np.mean(error**2)) * 1e3),
        "max_mm": float(error.max() * 1e3),
        "final_rms_mm": float(np.sqrt(np.mean(final**2)) * 1e3),
        "recovery_s": recovery,
        "worst_recovery_s": max(recovery) if recovery else 0.0,
        "saturation": 0.0 if torque_limit is None
        else float(np.mean(np.any(np.abs(record["tau"]) >= np.asarray(torque_limit) - 1e-9, axis=1))),
        "faults": int(np.sum(record["fault"])) if "fault" in record else 0,
    }


def half_space_excess(robot: RobotModel, dyn, q: np.ndarray, constraints) -> np.ndarray:
    """[T, C] how far each constrained point lies beyond its half-space at the configurations q
    [T, n] (m; negative inside), from the Warp forward kinematics of `dyn`."""
    frames = [robot.point_on(c.link, c.point) for c in constraints]
    points = dyn.link_points(q, [f[0] for f in frames], [f[1] for f in frames])  # [T, C, 3]
    normals = np.array([c.unit_normal for c in constraints])
    return np.array([c.offset for c in constraints]) - np.einsum("tck,ck->tc", points, normals)


def constraint_violations(robot: RobotModel, record: dict, dyn=None, constraints=()) -> dict:
    """What the plant did outside the original limits: steps past a joint range or speed limit,
    and the largest excess of each; with task-space `constraints` (and the Warp dynamics `dyn`
    for the kinematics), the steps a constrained point spent beyond its half-space and the
    largest distance beyond it (m)."""
    q, qd = record["q"], record["qd"]
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    over_q = np.maximum(q - hi, lo - q)
    over_qd = np.abs(qd) - robot.velocity_limit
    out = {"position_violation_steps": int(np.sum(np.any(over_q > 0, axis=1))),
           "speed_violation_steps": int(np.sum(np.any(over_qd > 0, axis=1))),
           "worst_position_excess_rad": float(max(over_q.max(), 0.0)),
           "worst_speed_excess_rad_s": float(max(over_qd.max(), 0.0))}
    if constraints:
        beyond = half_space_excess(robot, dyn, q, constraints)
        out.update(task_violation_steps=int(np.sum(np.any(beyond > 0, axis=1))),
                   worst_task_excess_m=float(max(beyond.max(), 0.0)))
    return out


FREE_MARGIN_S = 0.3  # s kept away from where the reference crosses a limit: a planner leaves the
# reference a horizon before it crosses and rejoins it after


def reference_beyond_limits(robot: RobotModel, record: dict, dyn=None, constraints=()) -> np.ndarray:
    """[T] bool: steps at which the reference itself is past a joint range, a speed limit or a
    task-space constraint (`constraints`, with the Warp dynamics `dyn` for the kinematics)."""
    q, qd = record["q_ref"], record["qd_ref"]
    beyond = np.any((q > robot.joint_range[:, 1]) | (q < robot.joint_range[:, 0]), axis=1)
    beyond |= np.any(np.abs(qd) > robot.velocity_limit, axis=1)
    if constraints:
        beyond |= np.any(half_space_excess(robot, dyn, q, constraints) > 0, axis=1)
    return beyond


def _near(record: dict, beyond: np.ndarray, margin_s: float) -> np.ndarray:
    """[T] bool: the steps within `margin_s` of a step in `beyond`."""
    t = record["t"]
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    reach = int(round(margin_s / dt))
    return np.convolve(beyond.astype(np.float64), np.ones(2 * reach + 1), mode="same") > 0 if beyond.any() else beyond


def _rms_mm(error: np.ndarray) -> float:
    return float(np.sqrt(np.mean(error**2)) * 1e3) if len(error) else float("nan")


def free_rms_mm(record: dict, beyond: np.ndarray, margin_s: float = FREE_MARGIN_S) -> float:
    """RMS flange error (mm) over the steps at least `margin_s` away from any step in `beyond`:
    the tracking where no constraint binds (nan when there is none)."""
    return _rms_mm(flange_error(record)[~_near(record, beyond, margin_s)])


def path_rms_mm(record: dict, beyond: np.ndarray | None = None, margin_s: float = FREE_MARGIN_S) -> float:
    """RMS distance (mm) of the flange from the reference's path (`path_distance`), over the steps
    whose nearest point of the path is at least `margin_s` (of the reference's own time) away from
    where the reference crosses a limit (`beyond`, [T] along the reference; None: every step): the
    path followed where it can be, whenever along it."""
    d, at = path_distance(record["flange_pos"], record["flange_ref"], nearest=True)
    return _rms_mm(d if beyond is None else d[~_near(record, beyond, margin_s)[at]])


def episode_metrics(robot: RobotModel, dyn, scenario, record: dict) -> dict:
    """Tracking (`tracking_metrics`) and limits (`constraint_violations`) of an episode of
    `scenario`, against the limits its controllers were given: the arm's own narrowed by the
    scenario's joint limits, and its task-space constraints; `free_rms_mm`, the RMS where the
    reference keeps every position, speed and task-space limit (`FREE_MARGIN_S` away from
    where it does not; a torque budget is not judged there), and `path_rms_mm` over the same
    part of the path."""
    limited = scenario.controlled_robot(robot)
    out = {**tracking_metrics(record, scenario.onsets, limited.torque_limit),
           **constraint_violations(limited, record, dyn, scenario.constraints)}
    beyond = reference_beyond_limits(limited, record, dyn, scenario.constraints) if "q_ref" in record else None
    out["path_rms_mm"] = path_rms_mm(record, beyond)
    if beyond is not None:
        out["free_rms_mm"] = free_rms_mm(record, beyond)
    return out
