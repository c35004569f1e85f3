"""Launchers over the Warp dynamics kernels: allocate once per problem size, launch many times.

    dyn = ArmDynamics(RobotModel.from_mjcf("ur5e"))
    qdd = dyn.forward_dynamics(q, qd, tau, wrench)      # [K, n]
    roll = dyn.rollout_problem(K=256, horizon=30)       # allocates once
    x = roll.forward(x0, tau)                           # [K, T+1, 2n]
    g_x0, g_tau, g_wrench = roll.backward(grad_x)       # adjoints of sum(grad_x * x)
    x = rollout_torch(dyn, x0, tau)                     # torch autograd through the Warp adjoint

Shapes: K samples, n joints, T steps; x = (q, qd) is [.., 2n]; a wrench is [K, (T,) n, 6] with
MuJoCo's `xfrc_applied` layout (force then torque, world frame, at the link body's centre of mass).
Inputs are numpy or torch arrays of floats; results are float64 numpy arrays (torch from the bridge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from warp_dmpc.core.errors import NonFiniteError, ShapeError
from warp_dmpc.dynamics import kernels as kern
from warp_dmpc.robots.model import RobotModel

_WORKSPACE_FIELDS = [name for name in kern.Workspace.vars if not name.startswith("stride")]


def as_float64(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """`value` as float64 numpy, checked against `shape` (-1: any size, shown as K) and for NaN or infinity.

    Raises ShapeError or NonFiniteError naming the argument."""
    try:
        if isinstance(value, torch.Tensor):
            value = value.detach().to("cpu", torch.float64).numpy()
        arr = np.asarray(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ShapeError(f"{name}: not an array of floats ({exc})") from None
    if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
        raise ShapeError(f"{name}: expected an array of floats, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape)):
        want = "[" + ", ".join("K" if s == -1 else str(s) for s in shape) + "]"
        raise ShapeError(f"{name}: expected shape {want}, got {list(arr.shape)}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise NonFiniteError(f"{name}: non-finite value {arr[bad]} at index {list(bad)}")
    return arr


def chain_model(robot: RobotModel, device: str = "cpu") -> kern.ChainModel:
    """The kernel-side parameters of a robot."""

    def vec(values):
        return wp.array(np.asarray(values, dtype=np.float64), dtype=wp.vec3d, device=device)

    def scalars(values):
        return wp.array(np.asarray(values, dtype=np.float64), dtype=wp.float64, device=device)

    def mats(values):
        return wp.array(np.asarray(values, dtype=np.float64), dtype=wp.mat33d, device=device)

    m = kern.ChainModel()
    m.n = robot.n
    m.tree_pos = vec(robot.tree_pos)
    m.tree_rot = mats(robot.tree_rot)
    m.axis = vec(robot.joint_axis)
    m.anchor = vec(robot.joint_anchor)
    m.qpos_ref = scalars(robot.qpos_ref)
    m.mass = scalars(robot.mass)
    m.com = vec(robot.com)
    m.inertia = mats(robot.inertia)
    m.wrench_point = vec(robot.wrench_point)
    m.armature = scalars(robot.armature)
    m.damping = scalars(robot.damping)
    m.stiffness = scalars(robot.stiffness)
    m.spring_ref = scalars(robot.spring_ref)
    m.gravity = wp.vec3d(*robot.gravity)
    m.flange_link = robot.flange_link
    m.flange_pos = wp.vec3d(*robot.flange_pos)
    m.flange_rot = wp.mat33d(*robot.flange_rot.reshape(-1))
    return m


_PER_JOINT_FIELDS = ("motion", "bias_acc", "joint_inertia_axis", "joint_inertia", "joint_force", "force_adjoint")
_USED_BY = {
    "all": tuple(_WORKSPACE_FIELDS),
    "rollout": tuple(f for f in _WORKSPACE_FIELDS if f != "composite"),
}


def workspace(K: int, T: int, n: int, device: str, requires_grad: bool, used_by: str = "all") -> kern.Workspace:
    """Scratch for one kernel family (fields it never touches get a 1-element placeholder), rows
    sample-major (row k * T + t: one thread walks its own horizon through contiguous rows)."""
    ws = kern.Workspace()
    ws.stride_k, ws.stride_t = T, 1
    for name in _WORKSPACE_FIELDS:
        dtype = kern.Workspace.vars[name].type.dtype
        shape = (K * T, n if name in _PER_JOINT_FIELDS else n + 1) if name in _USED_BY[used_by] else (1, 1)
        setattr(ws, name, wp.zeros(shape, dtype=dtype, device=device, requires_grad=requires_grad))
    return ws


@dataclass(frozen=True)
class Kinematics:
    """Forward kinematics of K configurations (world frame)."""

    link_pos: np.ndarray  # [K, n, 3] link frame origins (MuJoCo xpos)
    link_rot: np.ndarray  # [K, n, 3, 3] link orientations (MuJoCo xmat)
    flange_pos: np.ndarray  # [K, 3] (MuJoCo site_xpos)
    flange_rot: np.ndarray  # [K, 3, 3] (MuJoCo site_xmat)
    flange_jac: np.ndarray  # [K, 6, n] rows 0-2 translational (jacp), 3-5 rotational (jacr)


class PointEvaluation:
    """Single-instant kernels for K samples: forward and inverse dynamics, mass matrix, kinematics.

    The Warp arrays are public so a `wp.Tape` can record `launch_*` and differentiate:
    x [K, 1, 2n], tau [K, 1, n], wrench [K, 1, n] (spatial_vectord), qdd [K, 1, n],
    mass_matrix [K, n, n], link_pos [K, n], link_rot [K, n], flange_pos [K], flange_rot [K],
    flange_jac [K, 6, n].
    """

    def __init__(self, model: kern.ChainModel, K: int, n: int, device: str, requires_grad: bool = False):
        self.model, self.K, self.n, self.device, self.requires_grad = model, K, n, device, requires_grad

        def zeros(shape, dtype=wp.float64):
            return wp.zeros(shape, dtype=dtype, device=device, requires_grad=requires_grad)

        self.x = zeros((K, 1, 2 * n))
        self.tau = zeros((K, 1, n))
        self.wrench = zeros((K, 1, n), wp.spatial_vectord)
        self.qdd = zeros((K, 1, n))
        self.mass_matrix = zeros((K, n, n))
        self.link_pos = zeros((K, n), wp.vec3d)
        self.link_rot = zeros((K, n), wp.mat33d)
        self.flange_pos = zeros((K,), wp.vec3d)
        self.flange_rot = zeros((K,), wp.mat33d)
        self.flange_jac = zeros((K, 6, n))
        self.ws = workspace(K, 1, n, device, requires_grad)
        self._recorded: dict[str, wp.Launch] = {}

    def set_state(self, q, qd=None, tau=None, wrench=None, qdd=None) -> None:
        K, n = self.K, self.n
        x = self.x.numpy()
        x[:, 0, :n] = as_float64("q", q, (K, n))
        x[:, 0, n:] = 0.0 if qd is None else as_float64("qd", qd, (K, n))
        self.x.assign(x)
        if tau is not None:
            self.tau.assign(as_float64("tau", tau, (K, n)).reshape(K, 1, n))
        if qdd is not None:
            self.qdd.assign(as_float64("qdd", qdd, (K, n)).reshape(K, 1, n))
        w = np.zeros((K, 1, n, 6)) if wrench is None else as_float64("wrench", wrench, (K, n, 6)).reshape(K, 1, n, 6)
        self.wrench.assign(w)

    def _launch(self, name: str, kernel, inputs, dim=None) -> None:
        # Recorded on first use: a controller calls these every control step, and a recorded
        # launch skips the per-call argument packing (about 25 us -> 6 us on the CPU). With
        # gradients asked for, a plain launch, so that a wp.Tape sees it.
        if self.requires_grad:
            wp.launch(kernel, dim or self.K, inputs, device=self.device)
            return
        if name not in self._recorded:
            self._recorded[name] = wp.launch(kernel, dim or self.K, inputs, device=self.device, record_cmd=True)
        self._recorded[name].launch()

    def warm_up(self) -> None:
        """Load and record every launch now (at q = 0): the first launch of a module hashes and loads
        it, about 10 ms on the CPU, which a control loop's first period must not pay."""
        self.launch_kinematics()
        self.launch_mass_matrix()
        self.launch_inverse_dynamics()
        self.launch_forward_dynamics()

    def launch_forward_dynamics(self) -> None:
        self._launch("fd", kern.forward_dynamics_kernel, [self.model, self.x, self.tau, self.wrench, self.ws, self.qdd])

    def launch_inverse_dynamics(self) -> None:
        inputs = [self.model, self.x, self.qdd, self.wrench, 0, self.ws, self.tau]
        self._launch("id", kern.inverse_dynamics_kernel, inputs, dim=(1, self.K))

    def launch_mass_matrix(self) -> None:
        self._launch("crba", kern.mass_matrix_kernel, [self.model, self.x, self.ws, self.mass_matrix])

    def launch_kinematics(self) -> None:
        outputs = [self.link_pos, self.link_rot, self.flange_pos, self.flange_rot, self.flange_jac]
        self._launch("fk", kern.forward_kinematics_kernel, [self.model, self.x, self.ws, *outputs])


class RolloutProblem:
    """K rollouts of T steps with the model's timestep: semi-implicit Euler, joint damping implicit
    as in MuJoCo's Euler integrator (`implicit_damping=True`) or explicit (as newton's solvers).

    Arrays: x0 [K, 2n], tau [K, T, n], wrench [K, T, n] (spatial_vectord), x [K, T+1, 2n],
    qdd [K, T, n]; their `.grad` arrays hold the adjoints after `backward`.

    The forward pass is one kernel with the horizon inside (one launch). The backward pass is
    written by hand, one launch per step (`rollout_step_adjoint_kernel`: an inverse-mass solve on
    the stored articulated quantities and a reverse sweep of the RNEA), instead of Warp's
    automatic adjoint of the whole rollout, which replays every loop and cost about 5x the
    forward pass. All launches are recorded once, so a call packs no Python arguments.
    """

    def __init__(
        self, model: kern.ChainModel, K: int, T: int, n: int, dt: float, device: str, implicit_damping: bool = True
    ):
        self.K, self.T, self.n, self.dt, self.device = K, T, n, dt, device

        def zeros(shape, dtype=wp.float64, requires_grad=True):
            return wp.zeros(shape, dtype=dtype, device=device, requires_grad=requires_grad)

        self.x0 = zeros((K, 2 * n))
        self.tau = zeros((K, T, n))
        self.wrench = zeros((K, T, n), wp.spatial_vectord)
        self.qdd = zeros((K, T, n))
        self.x = zeros((K, T + 1, 2 * n))
        self.ws = workspace(K, T, n, device, requires_grad=False, used_by="rollout")
        damping_dt = wp.float64(dt if implicit_damping else 0.0)
        inputs = [model, self.x0, self.tau, self.wrench, wp.float64(dt), damping_dt, T, self.ws]
        self._forward = wp.launch(kern.rollout_kernel, K, inputs, [self.qdd, self.x], device=device, record_cmd=True)

        self._neg_lambda = zeros((K, T, n), requires_grad=False)
        self._rnea_tau = zeros((K, T, n), requires_grad=False)
        self._adjoint_steps = [
            wp.launch(
                kern.rollout_step_adjoint_kernel,
                K,
                [
                    model, self.x, self.qdd, self.wrench, self.ws, t, wp.float64(dt),
                    self.qdd.grad, self.x.grad, self.tau.grad, self.wrench.grad, self.x0.grad,
                    self._neg_lambda, self._rnea_tau,
                ],
                device=device,
                record_cmd=True,
            )
            for t in reversed(range(T))
        ]
        self.generation = 0  # counts forward runs, so a stale backward can replay its own forward

    def set_inputs(self, x0, tau, wrench=None) -> None:
        K, T, n = self.K, self.T, self.n
        self.generation += 1  # the backward pass reads the inputs too: a stale one must replay
        self.x0.assign(as_float64("x0", x0, (K, 2 * n)))
        self.tau.assign(as_float64("tau", tau, (K, T, n)))
        if wrench is None:
            self.wrench.zero_()
        else:
            self.wrench.assign(as_float64("wrench", wrench, (K, T, n, 6)))

    def launch(self) -> None:
        """Run the rollout on the arrays as they are (recorded launch)."""
        self._forward.launch()
        self.generation += 1

    def forward(self, x0, tau, wrench=None) -> np.ndarray:
        """States [K, T+1, 2n] from x0 [K, 2n] under tau [K, T, n] and wrench [K, T, n, 6]."""
        self.set_inputs(x0, tau, wrench)
        self.launch()
        return self.x.numpy().copy()

    def launch_backward(self) -> None:
        """Adjoints into x0.grad, tau.grad, wrench.grad from the seeds in x.grad and qdd.grad.

        Overwrites x.grad with the adjoints of every state (x.grad[:, 0] is d/dx0)."""
        for step in self._adjoint_steps:
            step.launch()

    def backward(self, grad_x, grad_qdd=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Adjoints (d/dx0 [K, 2n], d/dtau [K, T, n], d/dwrench [K, T, n, 6]) of
        sum(grad_x * x) + sum(grad_qdd * qdd) at the inputs of the last forward run."""
        K, T, n = self.K, self.T, self.n
        self.x.grad.assign(as_float64("grad_x", grad_x, (K, T + 1, 2 * n)))
        if grad_qdd is None:
            self.qdd.grad.zero_()
        else:
            self.qdd.grad.assign(as_float64("grad_qdd", grad_qdd, (K, T, n)))
        self.launch_backward()
        return self.x0.grad.numpy().copy(), self.tau.grad.numpy().copy(), self.wrench.grad.numpy().copy()


def _pad_rows(a: np.ndarray, rows: int) -> np.ndarray:
    """`a` [k, ...] with its last row repeated up to `rows` rows."""
    if len(a) == rows:
        return a
    return np.concatenate([a, np.repeat(a[-1:], rows - len(a), axis=0)])


class ArmDynamics:
    """Nominal dynamics of one robot on one Warp device; problems are cached per size."""

    MAX_BATCH = 1024  # point evaluations of more samples run in chunks of this size

    def __init__(self, robot: RobotModel, device: str = "cpu"):
        self.robot = robot
        self.n = robot.n
        self.device = device
        self.model = chain_model(robot, device)
        self._points: dict[tuple[int, bool], PointEvaluation] = {}
        self._rollouts: dict[tuple[int, int, bool, float], RolloutProblem] = {}

    def point_evaluation(self, K: int, requires_grad: bool = False) -> PointEvaluation:
        """The cached single-instant kernels for K samples. With requires_grad the arrays carry
        gradients and the launches are plain ones that a `wp.Tape` records."""
        key = (K, requires_grad)
        if key not in self._points:
            self._points[key] = PointEvaluation(self.model, K, self.n, self.device, requires_grad)
        return self._points[key]

    def rollout_problem(self, K: int, horizon: int, implicit_damping: bool | None = None,
                        dt: float | None = None) -> RolloutProblem:
        """The cached problem of K rollouts over `horizon` steps of dt (allocated on first use).

        implicit_damping: None follows the MJCF (MuJoCo's Euler unless eulerdamp is disabled).
        dt: None is the MJCF's timestep (the plant's); an MPC steps its model at its own dt_mpc."""
        if implicit_damping is None:
            implicit_damping = self.robot.implicit_damping
        dt = self.robot.timestep if dt is None else float(dt)
        if K < 1 or horizon < 1:
            raise ShapeError(f"rollout needs K >= 1 and horizon >= 1, got K={K}, horizon={horizon}")
        if not (np.isfinite(dt) and dt > 0):
            raise ShapeError(f"rollout needs a positive finite dt, got {dt}")
        key = (K, horizon, implicit_damping, dt)
        if key not in self._rollouts:
            self._rollouts[key] = RolloutProblem(self.model, K, horizon, self.n, dt, self.device, implicit_damping)
        return self._rollouts[key]

    def _evaluate(self, launch: str, outputs: tuple[str, ...], q, qd=None, tau=None, qdd=None, wrench=None):
        """Run one point kernel over K samples, in chunks of at most MAX_BATCH (one cached scratch
        serves every K); returns the named output arrays [K, ...] (float64 copies)."""
        q = as_float64("q", q, (-1, self.n))
        K, n = q.shape[0], self.n
        args = {
            "qd": None if qd is None else as_float64("qd", qd, (K, n)),
            "tau": None if tau is None else as_float64("tau", tau, (K, n)),
            "qdd": None if qdd is None else as_float64("qdd", qdd, (K, n)),
            "wrench": None if wrench is None else as_float64("wrench", wrench, (K, n, 6)),
        }
        size = max(1, min(K, self.MAX_BATCH))
        p = self.point_evaluation(size)
        results = {name: [] for name in outputs}
        for start in range(0, K, size):
            rows = min(size, K - start)
            pad = lambda a: None if a is None else _pad_rows(a[start : start + rows], size)  # noqa: E731
            p.set_state(pad(q), **{k: pad(v) for k, v in args.items()})
            getattr(p, launch)()
            for name in outputs:
                results[name].append(getattr(p, name).numpy()[:rows].copy())
        return [np.concatenate(results[name]) for name in outputs]

    def forward_dynamics(self, q, qd, tau, wrench=None) -> np.ndarray:
        """Joint accelerations [K, n] (as mj_forward's qacc with qfrc_applied = tau)."""
        (qdd,) = self._evaluate("launch_forward_dynamics", ("qdd",), q, qd, tau=tau, wrench=wrench)
        return qdd[:, 0]

    def inverse_dynamics(self, q, qd, qdd, wrench=None) -> np.ndarray:
        """Joint torques [K, n] that give qdd, net of joint damping, springs and the wrenches."""
        (tau,) = self._evaluate("launch_inverse_dynamics", ("tau",), q, qd, qdd=qdd, wrench=wrench)
        return tau[:, 0]

    def bias_forces(self, q, qd) -> np.ndarray:
        """h(q, qd) [K, n]: Coriolis, centrifugal, gravity and passive torques (tau = M qdd + h)."""
        return self.inverse_dynamics(q, qd, np.zeros(np.shape(q)))

    def mass_matrix(self, q) -> np.ndarray:
        """Joint-space inertia [K, n, n], armature included (MuJoCo's full qM)."""
        (mass,) = self._evaluate("launch_mass_matrix", ("mass_matrix",), q)
        return mass

    def kinematics(self, q) -> Kinematics:
        fields = ("link_pos", "link_rot", "flange_pos", "flange_rot", "flange_jac")
        return Kinematics(*self._evaluate("launch_kinematics", fields, q))

    def link_points(self, q, links, points, jacobians: bool = False):
        """World positions [P, T, 3] of T points (points [T, 3], each in the frame of its link
        links[t]) at the configurations q [P, n], from one forward-kinematics launch; with
        `jacobians`, also their translational Jacobians [P, T, 3, n]: column j is
        axis_j x (p - anchor_j) for the joints j up to the point's link (a serial chain)."""
        kin = self.kinematics(q)
        positions = np.stack([kin.link_pos[:, link] + kin.link_rot[:, link] @ np.asarray(point, dtype=np.float64)
                              for link, point in zip(links, points)], axis=1)
        if not jacobians:
            return positions
        robot = self.robot
        axes = np.einsum("pjab,jb->pja", kin.link_rot, robot.joint_axis)
        anchors = kin.link_pos + np.einsum("pjab,jb->pja", kin.link_rot, robot.joint_anchor)
        jac = np.zeros((*positions.shape, self.n))
        for t, link in enumerate(links):
            lever = np.cross(axes[:, : link + 1], positions[:, t, None] - anchors[:, : link + 1])  # [P, joints, 3]
            jac[:, t, :, : link + 1] = lever.transpose(0, 2, 1)
        return positions, jac

    def rollout(self, x0, tau, wrench=None) -> np.ndarray:
        """States [K, T+1, 2n] of K rollouts; T is tau's second dimension."""
        shape = np.shape(tau)
        if len(shape) != 3:
            raise ShapeError(f"tau: expected shape [K, T, {self.n}], got {list(shape)}")
        return self.rollout_problem(shape[0], shape[1]).forward(x0, tau, wrench)


class _RolloutFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, problem: RolloutProblem, x0: torch.Tensor, tau: torch.Tensor, wrench: torch.Tensor | None):
        problem.set_inputs(x0, tau, wrench)
        problem.launch()
        ctx.problem = problem
        ctx.generation = problem.generation
        ctx.dtype = x0.dtype
        ctx.device = x0.device
        ctx.has_wrench = wrench is not None
        ctx.save_for_backward(x0.detach(), tau.detach(), *(() if wrench is None else (wrench.detach(),)))
        return torch.from_numpy(problem.x.numpy().copy()).to(dtype=x0.dtype, device=x0.device)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_x: torch.Tensor):
        problem: RolloutProblem = ctx.problem
        if problem.generation != ctx.generation:
            # The shared scratch was overwritten by another rollout since: replay ours first.
            saved = ctx.saved_tensors
            problem.forward(saved[0], saved[1], saved[2] if ctx.has_wrench else None)
        g_x0, g_tau, g_wrench = problem.backward(grad_x.detach().to(torch.float64).cpu().numpy())
        to = lambda a: torch.from_numpy(a).to(dtype=ctx.dtype, device=ctx.device)  # noqa: E731
        return None, to(g_x0), to(g_tau), (to(g_wrench) if ctx.has_wrench else None)


def rollout_torch(dyn: ArmDynamics, x0: torch.Tensor, tau: torch.Tensor, wrench: torch.Tensor | None = None,
                  dt: float | None = None) -> torch.Tensor:
    """Differentiable rollout: x [K, T+1, 2n] from x0 [K, 2n], tau [K, T, n], wrench [K, T, n, 6],
    in steps of dt (None: the model's timestep).

    Gradients flow to x0, tau and wrench through the Warp adjoint (computed in float64).
    """
    for name, value in (("x0", x0), ("tau", tau), ("wrench", wrench)):
        if value is not None and not isinstance(value, torch.Tensor):
            raise ShapeError(f"{name}: expected a torch tensor, got {type(value).__name__}")
    if tau.ndim != 3:
        raise ShapeError(f"tau: expected shape [K, T, {dyn.n}], got {list(tau.shape)}")
    problem = dyn.rollout_problem(tau.shape[0], tau.shape[1], dt=dt)
    return _RolloutFunction.apply(problem, x0, tau, wrench)
