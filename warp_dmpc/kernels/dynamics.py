"""Warp kernels for the rigid-body dynamics of a fixed-base serial chain of hinge joints.

Only `@wp.func`, `@wp.struct` and `@wp.kernel` live here; `warp_dmpc.dynamics` allocates and launches.

Spatial algebra (Featherstone) with every quantity expressed in the world frame, at the world
origin, angular part first: a motion vector is (omega, v_O), a force vector is (n_O, f). With all
links in one frame the recursions need no frame transforms: v_i = v_{i-1} + S_i qd_i, the
articulated inertia of a child adds to its parent as is, and gravity enters as the base
acceleration (0, -g). Everything is float64.

Differentiability: one thread per sample; the horizon and the links are dynamic loops, and Warp's
adjoint replays a dynamic loop's body without keeping its local variables. So every value carried
from one link or time step to the next lives in a scratch array indexed [sample, step, link] that is
written exactly once per launch, which keeps `wp.Tape` gradients exact.

Index conventions of the scratch arrays (K samples, T steps, n links):
  pose/velocity/acceleration arrays have n + 1 entries: entry 0 is the fixed base, entry i + 1 is link i;
  art_inertia/art_bias have n + 1 entries: entry i is link i's contribution to its parent, entry n is zero.
"""

import warp as wp

F64 = wp.float64


@wp.struct
class ChainModel:
    """Parameters of the chain (see `warp_dmpc.robots.RobotModel`); arrays have n entries."""

    n: int
    tree_pos: wp.array(dtype=wp.vec3d)
    tree_rot: wp.array(dtype=wp.mat33d)
    axis: wp.array(dtype=wp.vec3d)
    anchor: wp.array(dtype=wp.vec3d)
    qpos_ref: wp.array(dtype=wp.float64)
    mass: wp.array(dtype=wp.float64)
    com: wp.array(dtype=wp.vec3d)
    inertia: wp.array(dtype=wp.mat33d)
    wrench_point: wp.array(dtype=wp.vec3d)
    armature: wp.array(dtype=wp.float64)
    damping: wp.array(dtype=wp.float64)
    stiffness: wp.array(dtype=wp.float64)
    spring_ref: wp.array(dtype=wp.float64)
    gravity: wp.vec3d
    flange_link: int
    flange_pos: wp.vec3d
    flange_rot: wp.mat33d


@wp.struct
class Workspace:
    """Per-launch scratch of the recursions, shapes [K, T, n + 1] or [K, T, n]."""

    pos: wp.array3d(dtype=wp.vec3d)  # [K, T, n+1] link frame origin, world
    rot: wp.array3d(dtype=wp.mat33d)  # [K, T, n+1] link frame orientation, world
    vel: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n+1] spatial velocity
    acc: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n+1] spatial acceleration (gravity included)
    motion: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n] joint motion axis S_i
    bias_acc: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n] velocity-product acceleration c_i
    art_inertia: wp.array3d(dtype=wp.spatial_matrixd)  # [K, T, n+1] articulated inertia passed to the parent
    art_bias: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n+1] articulated bias force passed to the parent
    joint_inertia_axis: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n] U_i = IA_i S_i
    joint_inertia: wp.array3d(dtype=wp.float64)  # [K, T, n] D_i = S_i^T U_i + armature (+ dt damping)
    joint_force: wp.array3d(dtype=wp.float64)  # [K, T, n] u_i = tau_i - S_i^T pA_i
    force: wp.array3d(dtype=wp.spatial_vectord)  # [K, T, n+1] RNEA: force transmitted to link i by its parent
    composite: wp.array3d(dtype=wp.spatial_matrixd)  # [K, T, n+1] CRBA: composite inertia of links i..n-1


@wp.func
def spatial(w: wp.vec3d, v: wp.vec3d):
    return wp.spatial_vectord(w[0], w[1], w[2], v[0], v[1], v[2])


@wp.func
def hinge_rotation(axis: wp.vec3d, angle: wp.float64):
    """Rodrigues: rotation by `angle` about the unit `axis`."""
    k = wp.skew(axis)
    return wp.identity(n=3, dtype=wp.float64) + wp.sin(angle) * k + (F64(1.0) - wp.cos(angle)) * (k * k)


@wp.func
def spatial_inertia_world(mass: wp.float64, com: wp.vec3d, inertia_com: wp.mat33d):
    """6x6 spatial inertia at the world origin of a body with world centre of mass and inertia."""
    c = wp.skew(com)
    a = inertia_com - mass * (c * c)
    b = mass * c
    return wp.spatial_matrixd(
        a[0, 0], a[0, 1], a[0, 2], b[0, 0], b[0, 1], b[0, 2],
        a[1, 0], a[1, 1], a[1, 2], b[1, 0], b[1, 1], b[1, 2],
        a[2, 0], a[2, 1], a[2, 2], b[2, 0], b[2, 1], b[2, 2],
        b[0, 0], b[1, 0], b[2, 0], mass, F64(0.0), F64(0.0),
        b[0, 1], b[1, 1], b[2, 1], F64(0.0), mass, F64(0.0),
        b[0, 2], b[1, 2], b[2, 2], F64(0.0), F64(0.0), mass,
    )


@wp.func
def link_inertia_world(model: ChainModel, ws: Workspace, k: int, t: int, i: int):
    r = ws.rot[k, t, i + 1]
    com_w = ws.pos[k, t, i + 1] + r * model.com[i]
    return spatial_inertia_world(model.mass[i], com_w, r * model.inertia[i] * wp.transpose(r))


@wp.func
def external_force_world(
    model: ChainModel, ws: Workspace, wrench: wp.array3d(dtype=wp.spatial_vectord), k: int, t: int, i: int
):
    """A wrench in MuJoCo's xfrc_applied layout (force, torque; world frame; at the body's centre
    of mass) as a spatial force at the world origin."""
    w = wrench[k, t, i]
    force = wp.vec3d(w[0], w[1], w[2])
    torque = wp.vec3d(w[3], w[4], w[5])
    point = ws.pos[k, t, i + 1] + ws.rot[k, t, i + 1] * model.wrench_point[i]
    return spatial(torque + wp.cross(point, force), force)


@wp.func
def kinematics_pass(model: ChainModel, x: wp.array3d(dtype=wp.float64), ws: Workspace, k: int, t: int):
    """Link poses, motion axes, spatial velocities and velocity-product accelerations at x[k, t]."""
    n = model.n
    ws.pos[k, t, 0] = wp.vec3d()
    ws.rot[k, t, 0] = wp.identity(n=3, dtype=wp.float64)
    ws.vel[k, t, 0] = wp.spatial_vectord()
    for i in range(n):
        qd = x[k, t, n + i]
        r_parent = ws.rot[k, t, i]
        r_body = r_parent * model.tree_rot[i]
        p_body = ws.pos[k, t, i] + r_parent * model.tree_pos[i]
        r_link = r_body * hinge_rotation(model.axis[i], x[k, t, i] - model.qpos_ref[i])
        anchor_w = p_body + r_body * model.anchor[i]
        axis_w = r_body * model.axis[i]
        s = spatial(axis_w, wp.cross(anchor_w, axis_w))
        v = ws.vel[k, t, i] + s * qd
        ws.pos[k, t, i + 1] = anchor_w - r_link * model.anchor[i]
        ws.rot[k, t, i + 1] = r_link
        ws.vel[k, t, i + 1] = v
        ws.motion[k, t, i] = s
        ws.bias_acc[k, t, i] = wp.spatial_cross(v, s * qd)


@wp.func
def passive_torque(model: ChainModel, x: wp.array3d(dtype=wp.float64), k: int, t: int, i: int):
    """Joint damping and spring torque (MuJoCo's qfrc_passive for a hinge)."""
    n = model.n
    return -model.damping[i] * x[k, t, n + i] - model.stiffness[i] * (x[k, t, i] - model.spring_ref[i])


@wp.func
def articulated_body_accelerations(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),
    tau: wp.array3d(dtype=wp.float64),
    wrench: wp.array3d(dtype=wp.spatial_vectord),
    implicit_damping_dt: wp.float64,
    ws: Workspace,
    k: int,
    t: int,
    qdd: wp.array3d(dtype=wp.float64),
):
    """qdd[k, t] from x[k, t], tau[k, t], wrench[k, t] by the articulated-body algorithm.

    With implicit_damping_dt = h > 0 it solves (M + h diag(damping)) qdd = tau + passive - bias, the
    velocity update of MuJoCo's Euler integrator with implicit joint damping; h = 0 is mj_forward.
    """
    n = model.n
    kinematics_pass(model, x, ws, k, t)
    ws.art_inertia[k, t, n] = wp.spatial_matrixd()
    ws.art_bias[k, t, n] = wp.spatial_vectord()
    for j in range(n):
        i = n - 1 - j
        inertia = link_inertia_world(model, ws, k, t, i)
        v = ws.vel[k, t, i + 1]
        s = ws.motion[k, t, i]
        ia = inertia + ws.art_inertia[k, t, i + 1]
        pa = (
            wp.spatial_cross_dual(v, inertia * v)
            - external_force_world(model, ws, wrench, k, t, i)
            + ws.art_bias[k, t, i + 1]
        )
        u_axis = ia * s
        d = wp.dot(s, u_axis) + model.armature[i] + implicit_damping_dt * model.damping[i]
        u = tau[k, t, i] + passive_torque(model, x, k, t, i) - wp.dot(s, pa)
        ia_parent = ia - wp.outer(u_axis, u_axis) / d
        ws.art_inertia[k, t, i] = ia_parent
        ws.art_bias[k, t, i] = pa + ia_parent * ws.bias_acc[k, t, i] + u_axis * (u / d)
        ws.joint_inertia_axis[k, t, i] = u_axis
        ws.joint_inertia[k, t, i] = d
        ws.joint_force[k, t, i] = u
    ws.acc[k, t, 0] = spatial(wp.vec3d(), -model.gravity)
    for i in range(n):
        a = ws.acc[k, t, i] + ws.bias_acc[k, t, i]
        qdd_i = (ws.joint_force[k, t, i] - wp.dot(ws.joint_inertia_axis[k, t, i], a)) / ws.joint_inertia[k, t, i]
        ws.acc[k, t, i + 1] = a + ws.motion[k, t, i] * qdd_i
        qdd[k, t, i] = qdd_i


@wp.kernel
def forward_dynamics_kernel(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),  # [K, 1, 2n] (q, qd)
    tau: wp.array3d(dtype=wp.float64),  # [K, 1, n]
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, 1, n]
    ws: Workspace,  # T = 1
    qdd: wp.array3d(dtype=wp.float64),  # [K, 1, n]
):
    k = wp.tid()
    articulated_body_accelerations(model, x, tau, wrench, F64(0.0), ws, k, 0, qdd)


@wp.kernel
def rollout_kernel(
    model: ChainModel,
    x0: wp.array2d(dtype=wp.float64),  # [K, 2n]
    tau: wp.array3d(dtype=wp.float64),  # [K, T, n]
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, T, n]
    dt: wp.float64,
    implicit_damping_dt: wp.float64,  # dt: MuJoCo's Euler (damping implicit); 0: explicit damping
    horizon: int,
    ws: Workspace,  # T = horizon
    qdd: wp.array3d(dtype=wp.float64),  # [K, T, n]
    x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n]
):
    """Semi-implicit Euler: qd' = qd + dt qdd, q' = q + dt qd' (MuJoCo's Euler with implicit_damping_dt = dt)."""
    k = wp.tid()
    n = model.n
    for i in range(2 * n):
        x[k, 0, i] = x0[k, i]
    for t in range(horizon):
        articulated_body_accelerations(model, x, tau, wrench, implicit_damping_dt, ws, k, t, qdd)
        for i in range(n):
            qd_next = x[k, t, n + i] + dt * qdd[k, t, i]
            x[k, t + 1, n + i] = qd_next
            x[k, t + 1, i] = x[k, t, i] + dt * qd_next


@wp.kernel
def inverse_dynamics_kernel(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),  # [K, 1, 2n]
    qdd: wp.array3d(dtype=wp.float64),  # [K, 1, n]
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, 1, n]
    ws: Workspace,  # T = 1
    tau: wp.array3d(dtype=wp.float64),  # [K, 1, n]
):
    """Recursive Newton-Euler: the joint torque giving qdd, net of passive forces and wrenches."""
    k = wp.tid()
    t = 0
    n = model.n
    kinematics_pass(model, x, ws, k, t)
    ws.acc[k, t, 0] = spatial(wp.vec3d(), -model.gravity)
    for i in range(n):
        ws.acc[k, t, i + 1] = ws.acc[k, t, i] + ws.bias_acc[k, t, i] + ws.motion[k, t, i] * qdd[k, t, i]
    ws.force[k, t, n] = wp.spatial_vectord()
    for j in range(n):
        i = n - 1 - j
        inertia = link_inertia_world(model, ws, k, t, i)
        v = ws.vel[k, t, i + 1]
        f = (
            inertia * ws.acc[k, t, i + 1]
            + wp.spatial_cross_dual(v, inertia * v)
            - external_force_world(model, ws, wrench, k, t, i)
            + ws.force[k, t, i + 1]
        )
        ws.force[k, t, i] = f
        tau[k, t, i] = (
            wp.dot(ws.motion[k, t, i], f) + model.armature[i] * qdd[k, t, i] - passive_torque(model, x, k, t, i)
        )


@wp.kernel
def mass_matrix_kernel(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),  # [K, 1, 2n] (only q is used)
    ws: Workspace,  # T = 1
    mass_matrix: wp.array3d(dtype=wp.float64),  # [K, n, n]
):
    """Composite-rigid-body algorithm, armature on the diagonal (MuJoCo's qM)."""
    k = wp.tid()
    t = 0
    n = model.n
    kinematics_pass(model, x, ws, k, t)
    ws.composite[k, t, n] = wp.spatial_matrixd()
    for j in range(n):
        i = n - 1 - j
        ws.composite[k, t, i] = link_inertia_world(model, ws, k, t, i) + ws.composite[k, t, i + 1]
    for j in range(n):
        f = ws.composite[k, t, j] * ws.motion[k, t, j]
        for i in range(j + 1):
            m_ij = wp.dot(ws.motion[k, t, i], f)
            if i == j:
                m_ij = m_ij + model.armature[i]
            mass_matrix[k, i, j] = m_ij
            if i != j:
                mass_matrix[k, j, i] = m_ij


@wp.kernel
def forward_kinematics_kernel(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),  # [K, 1, 2n] (only q is used)
    ws: Workspace,  # T = 1
    link_pos: wp.array2d(dtype=wp.vec3d),  # [K, n] world position of each link frame (MuJoCo xpos)
    link_rot: wp.array2d(dtype=wp.mat33d),  # [K, n] world orientation (MuJoCo xmat)
    flange_pos: wp.array(dtype=wp.vec3d),  # [K] (MuJoCo site_xpos)
    flange_rot: wp.array(dtype=wp.mat33d),  # [K] (MuJoCo site_xmat)
    flange_jac: wp.array3d(dtype=wp.float64),  # [K, 6, n] rows 0-2 translational, 3-5 rotational
):
    k = wp.tid()
    t = 0
    n = model.n
    kinematics_pass(model, x, ws, k, t)
    for i in range(n):
        link_pos[k, i] = ws.pos[k, t, i + 1]
        link_rot[k, i] = ws.rot[k, t, i + 1]
    r_link = ws.rot[k, t, model.flange_link + 1]
    p_flange = ws.pos[k, t, model.flange_link + 1] + r_link * model.flange_pos
    flange_pos[k] = p_flange
    flange_rot[k] = r_link * model.flange_rot
    for i in range(n):
        s = ws.motion[k, t, i]
        w = wp.spatial_top(s)
        # velocity of the flange point from joint i: v_O + omega x p
        v = wp.spatial_bottom(s) + wp.cross(w, p_flange)
        on_path = F64(0.0)
        if i <= model.flange_link:
            on_path = F64(1.0)
        for r in range(3):
            flange_jac[k, r, i] = on_path * v[r]
            flange_jac[k, 3 + r, i] = on_path * w[r]
