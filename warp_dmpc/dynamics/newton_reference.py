"""Independent reference dynamics for fixed-base serial-chain arms using Newton's Featherstone solver.

This module imports an MJCF file with ``newton.ModelBuilder.add_mjcf`` (Newton's own
MJCF parser, not MuJoCo) and evaluates the arm with
:class:`newton.solvers.SolverFeatherstone` (CRBA + RNEA, dense Cholesky solve,
semi-implicit Euler).  It is meant as a cross-check for the project's own
dynamics kernels and their gradients; it is *not* fast and not used at run time.

Modelled physics (chosen to match MuJoCo's ``mj_forward`` with
``qfrc_applied = tau``, ``opt.disableflags |= mjDSBL_ACTUATION | mjDSBL_CONTACT``,
and no active joint-limit / friction-loss constraints)::

    (M(q) + diag(armature)) qdd = tau - damping * qd - stiffness * (q - springref)
                                  - C(q, qd) - g(q)

* rigid-body dynamics from the MJCF inertials (or geom-derived inertia when a body
  has no ``<inertial>``; Newton's geom-inertia may differ from MuJoCo's for meshes),
* ``armature``: Newton's Featherstone solver adds ``Model.joint_armature`` to the
  diagonal of the joint-space mass matrix (same as MuJoCo),
* ``damping``: imported into ``Model.joint_damping``; Featherstone applies it as a
  passive generalized force ``-damping * qd`` (same as MuJoCo's ``qfrc_passive``),
* ``stiffness``/``springref``: imported into ``Model.joint_stiffness``/``joint_rest_q``
  (same as MuJoCo's passive spring); zero for typical robot files,
* gravity: taken from ``<option gravity=...>`` (default ``0 0 -9.81``, z-up) and
  ``<flag gravity="disable"/>``,
* what is removed: actuator PD gains imported from ``<position>``/``<velocity>``
  actuators (``joint_target_ke/kd`` are zeroed), joint-limit penalty springs
  (``joint_limit_ke/kd`` are zeroed, so *no* limit force anywhere, even outside the
  range), contacts (no collision pipeline is run).  ``frictionloss`` is imported into
  ``Model.joint_friction`` but ignored by Featherstone (so compare against MuJoCo with
  ``mjDSBL_FRICTIONLOSS`` or frictionloss-free models).

Importer traps (newton 1.8, ``add_mjcf``), handled here
--------------------------------------------------------
* ``floating=False`` does not just "fix the base": it *replaces the root body's own
  joints* by a FIXED joint, so an arm whose first hinge sits on the MJCF root body loses
  that DOF.  ``floating=None`` (default) is used instead.
* ``<option gravity="...">`` is not imported (the builder keeps -9.81 along z); only
  ``<flag gravity="disable"/>`` is.  The vector is parsed here and passed to the builder.
* ``<position kp kv>`` / ``<velocity kv>`` actuators become joint PD drives
  (``joint_target_ke/kd``) that Featherstone applies; they are zeroed here.
* Joint ranges become penalty springs (``joint_limit_ke=1e4, kd=10`` by default) that act
  only outside the range; they are zeroed here.
* ``ref`` is folded into the joint frame (Newton q = qpos - ref, ``model.mujoco.dof_ref``).

Conventions
-----------
* ``n`` = number of hinge/slide DOFs of the arm, ordered like MuJoCo's ``qpos``/``qvel``
  (depth-first body order of the MJCF; for a serial chain this is the chain order).
  The MJCF is imported with ``floating=None`` so that the root body keeps its own joints
  (a joint-less root is welded to the world); ``<freejoint>``/ball joints are rejected.
* ``q`` is MuJoCo's ``qpos``.  Newton stores ``qpos - ref`` internally; joint ``ref``
  values are subtracted/added back transparently.
* ``K`` samples are simulated as ``K`` independent Newton worlds in one model (one
  kernel launch per stage for all samples).
* Inputs are converted to float32 (Warp/Newton ``float`` is 32-bit); outputs are
  returned as float64 numpy arrays but carry float32 precision (relative error about
  1e-6..1e-5 vs a float64 implementation).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import newton
import numpy as np
import warp as wp

__all__ = ["newton_accelerations", "newton_step_grad", "build_newton_arm"]


# --------------------------------------------------------------------------------------
# model construction
# --------------------------------------------------------------------------------------


def _mjcf_source(mjcf: str | Path) -> tuple[str, str]:
    """Return (source passed to add_mjcf, xml text)."""
    if isinstance(mjcf, Path) or (isinstance(mjcf, str) and "<" not in mjcf and os.path.exists(mjcf)):
        path = str(Path(mjcf).resolve())
        return path, Path(path).read_text()
    return str(mjcf), str(mjcf)


def _mjcf_gravity(xml_text: str) -> tuple[float, float, float]:
    """Gravity vector from the top-level ``<option gravity>`` (MuJoCo default 0 0 -9.81).

    Newton's MJCF importer honours ``<flag gravity="disable"/>`` but not the
    ``gravity`` vector itself, so it is read here.  ``<include>``d files are not searched.
    """
    g = (0.0, 0.0, -9.81)
    root = ET.fromstring(xml_text)
    for opt in root.findall("option"):
        if "gravity" in opt.attrib:
            vals = [float(v) for v in opt.attrib["gravity"].split()]
            if len(vals) != 3:
                raise ValueError(f"bad <option gravity>: {opt.attrib['gravity']!r}")
            g = tuple(vals)
    return g


def build_newton_arm(mjcf: str | Path, num_worlds: int, *, requires_grad: bool = False, device: str = "cpu"):
    """Build a Newton model with ``num_worlds`` copies of the fixed-base arm in ``mjcf``.

    Returns ``(model, info)`` where ``info`` is a dict with ``n`` (DOFs per world),
    ``ref`` (float64 [n], MuJoCo joint ``ref`` so that newton_q = qpos - ref) and
    ``joint_labels`` (list[str], joint names of world 0 in DOF order).
    """

    source, xml_text = _mjcf_source(mjcf)
    gravity = _mjcf_gravity(xml_text)

    arm = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=gravity)
    arm.add_mjcf(
        source,
        # NOTE: floating=None (the default) keeps the MJCF's own joints of the root body
        # (e.g. a hinge to the world) and welds a joint-less root to the world.
        # floating=False would REPLACE the root body's joints by a FIXED joint, silently
        # dropping the first hinge of arms whose first moving link is the MJCF root body.
        floating=None,
        up_axis=newton.Axis.Z,  # MuJoCo is z-up; no re-orientation
        parse_visuals=False,
        parse_sites=False,
        enable_self_collisions=False,
        collapse_fixed_joints=False,
        skip_equality_constraints=True,
    )

    n_dof = arm.joint_dof_count
    if arm.joint_coord_count != n_dof:
        raise ValueError(
            f"{mjcf}: joint_coord_count={arm.joint_coord_count} != joint_dof_count={n_dof}; "
            "only hinge/slide (1-coordinate) joints are supported"
        )
    allowed = {int(newton.JointType.REVOLUTE), int(newton.JointType.PRISMATIC), int(newton.JointType.FIXED)}
    bad = [int(t) for t in arm.joint_type if int(t) not in allowed]
    if bad:
        raise ValueError(f"{mjcf}: unsupported joint types {bad} (fixed-base hinge/slide chains only)")

    # strip everything that is not rigid-body dynamics + armature + damping + springs + gravity
    for j in range(n_dof):
        arm.joint_target_ke[j] = 0.0
        arm.joint_target_kd[j] = 0.0
        arm.joint_limit_ke[j] = 0.0
        arm.joint_limit_kd[j] = 0.0

    builder = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=gravity)
    builder.replicate(arm, num_worlds)
    model = builder.finalize(device=device, requires_grad=requires_grad)

    ref = np.zeros(n_dof)
    mj_attrs = getattr(model, "mujoco", None)
    dof_ref = getattr(mj_attrs, "dof_ref", None) if mj_attrs is not None else None
    if dof_ref is not None:
        ref = dof_ref.numpy().astype(np.float64).reshape(num_worlds, n_dof)[0].copy()

    labels = []
    for j, lab in enumerate(arm.joint_label):
        if int(arm.joint_type[j]) != int(newton.JointType.FIXED):
            labels.append(str(lab))
    info = {"n": n_dof, "ref": ref, "joint_labels": labels, "gravity": np.asarray(gravity, dtype=np.float64)}
    return model, info


def _make_solver(model):
    # angular_damping only affects free rigid bodies/particles, set to 0 anyway
    return newton.solvers.SolverFeatherstone(model, angular_damping=0.0, update_mass_matrix_interval=1)


def _check_inputs(n: int, **arrays) -> tuple[int, dict]:
    out = {}
    K = None
    for name, a in arrays.items():
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2 or a.shape[1] != n:
            raise ValueError(f"{name} must have shape [K, {n}], got {a.shape}")
        if K is None:
            K = a.shape[0]
        elif a.shape[0] != K:
            raise ValueError(f"{name} has {a.shape[0]} rows, expected {K}")
        out[name] = a
    return K, out


# --------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------


def newton_accelerations(mjcf: str | Path, q, qd, tau, device: str = "cpu") -> np.ndarray:
    """Joint accelerations of the fixed-base arm from Newton's Featherstone solver.

    Args:
        mjcf: path to an MJCF file (or the XML string itself).
        q:   float64 [K, n] joint positions (MuJoCo ``qpos`` order and convention).
        qd:  float64 [K, n] joint velocities (``qvel``).
        tau: float64 [K, n] generalized forces applied at the joints (MuJoCo ``qfrc_applied``).
        device: Warp device, e.g. ``"cpu"`` or ``"cuda:0"``.

    Returns:
        qdd: float64 [K, n] (computed in float32), the ``joint_qdd`` that Featherstone solves
        from ``(H + diag(armature)) qdd = tau - damping*qd + spring - C - g`` for each sample.
        Equivalent to MuJoCo's ``qacc`` with actuation and contacts disabled and no active
        limit/frictionloss constraints.
    """
    model, info = build_newton_arm(mjcf, np.atleast_2d(np.asarray(q)).shape[0], device=device)
    n = info["n"]
    K, a = _check_inputs(n, q=q, qd=qd, tau=tau)

    solver = _make_solver(model)
    s0, s1 = model.state(), model.state()
    ctrl = model.control()
    s0.joint_q.assign((a["q"] - info["ref"]).astype(np.float32).ravel())
    s0.joint_qd.assign(a["qd"].astype(np.float32).ravel())
    ctrl.joint_f.assign(a["tau"].astype(np.float32).ravel())
    # tiny step: we only read the accelerations, which depend on the input state only
    solver.step(s0, s1, ctrl, None, 1.0e-4)
    wp.synchronize_device(model.device)
    qdd_arr = getattr(s1, "joint_qdd", None) if model.requires_grad else getattr(solver, "joint_qdd", None)
    if qdd_arr is None:  # fall back to the integration identity qd_next = qd + qdd*dt
        return (s1.joint_qd.numpy().astype(np.float64).reshape(K, n) - a["qd"]) / 1.0e-4
    return qdd_arr.numpy().astype(np.float64).reshape(K, n)


def newton_step_grad(
    mjcf: str | Path, q, qd, tau, dt: float, weights_q, weights_qd, device: str = "cpu"
) -> dict:
    """One Featherstone semi-implicit Euler step and the gradient of a linear loss through it.

    The step is ``qd_next = qd + dt * qdd(q, qd, tau)``, ``q_next = q + dt * qd_next``
    (float32).  The loss is ``L = sum(weights_q * q_next + weights_qd * qd_next)`` summed over
    all samples and DOFs; gradients are obtained with ``wp.Tape`` (Newton's adjoint kernels,
    including the custom adjoint of the dense Cholesky solve).

    Args:
        mjcf: path to an MJCF file (or XML string).
        q, qd, tau: float64 [K, n] state and applied joint forces (see :func:`newton_accelerations`).
        dt: step size [s].
        weights_q, weights_qd: float64 [K, n] (or [n], broadcast) loss weights.
        device: Warp device.

    Returns:
        dict with float64 numpy arrays
        ``q_next`` [K, n], ``qd_next`` [K, n], ``loss`` (float), ``dL_dtau`` [K, n],
        ``dL_dq`` [K, n], ``dL_dqd`` [K, n].
    """
    model, info = build_newton_arm(mjcf, np.atleast_2d(np.asarray(q)).shape[0], requires_grad=True, device=device)
    n = info["n"]
    K, a = _check_inputs(n, q=q, qd=qd, tau=tau)
    wq = np.broadcast_to(np.asarray(weights_q, dtype=np.float64), (K, n))
    wqd = np.broadcast_to(np.asarray(weights_qd, dtype=np.float64), (K, n))

    solver = _make_solver(model)
    s0, s1 = model.state(requires_grad=True), model.state(requires_grad=True)
    ctrl = model.control(requires_grad=True)
    s0.joint_q.assign((a["q"] - info["ref"]).astype(np.float32).ravel())
    s0.joint_qd.assign(a["qd"].astype(np.float32).ravel())
    ctrl.joint_f.assign(a["tau"].astype(np.float32).ravel())

    dev = model.device
    w_q = wp.array(np.ascontiguousarray(wq, dtype=np.float32).ravel(), dtype=float, device=dev)
    w_qd = wp.array(np.ascontiguousarray(wqd, dtype=np.float32).ravel(), dtype=float, device=dev)
    loss = wp.zeros(1, dtype=float, device=dev, requires_grad=True)

    tape = wp.Tape()
    with tape:
        solver.step(s0, s1, ctrl, None, float(dt))
        wp.launch(_linear_loss_kernel, dim=K * n, inputs=[s1.joint_q, s1.joint_qd, w_q, w_qd], outputs=[loss], device=dev)
    tape.backward(loss=loss)
    wp.synchronize_device(dev)

    def g(arr):
        return arr.grad.numpy().astype(np.float64).reshape(K, n).copy()

    out = {
        "q_next": s1.joint_q.numpy().astype(np.float64).reshape(K, n) + info["ref"],
        "qd_next": s1.joint_qd.numpy().astype(np.float64).reshape(K, n),
        "loss": None,
        "dL_dtau": g(ctrl.joint_f),
        "dL_dq": g(s0.joint_q),
        "dL_dqd": g(s0.joint_qd),
    }
    # loss evaluated in float64 from the (float32) next state; the tape's own float32 loss is
    # taken on Newton's coordinates (qpos - ref), which only shifts it by a constant.
    out["loss"] = float(np.sum(wq * out["q_next"] + wqd * out["qd_next"]))
    tape.zero()
    return out


@wp.kernel
def _linear_loss_kernel(
    q: wp.array(dtype=float),
    qd: wp.array(dtype=float),
    wq: wp.array(dtype=float),
    wqd: wp.array(dtype=float),
    loss: wp.array(dtype=float),
):
    i = wp.tid()
    wp.atomic_add(loss, 0, wq[i] * q[i] + wqd[i] * qd[i])
