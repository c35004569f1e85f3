"""Warp kernels for the rigid-body dynamics of a fixed-base serial chain of hinge joints.

Only `@wp.func`, `@wp.struct` and `@wp.kernel` live here; `warp_dmpc.dynamics` allocates and launches.

Spatial algebra (Featherstone) with every quantity expressed in the world frame, at the world
origin, angular part first: a motion vector is (omega, v_O), a force vector is (n_O, f). With all
links in one frame the recursions need no frame transforms: v_i = v_{i-1} + S_i qd_i, the
articulated inertia of a child adds to its parent as is, and gravity enters as the base
acceleration (0, -g). Everything is float64.

Differentiability: one thread per sample; the horizon and the links are dynamic loops, and Warp's
adjoint replays a dynamic loop's body without keeping its local variables (nor does it rerun whole
loops before reversing them). So every value carried from one link or time step to the next lives
in a scratch row of a `Workspace`, written exactly once per launch, which keeps `wp.Tape`
gradients of these kernels exact, provided the forward launch ran first. The rollout's own
backward pass is written by hand (`rollout_step_adjoint_kernel` plus the RNEA adjoint).

Scratch entries per row (one row per sample and step): pose/velocity/acceleration fields have
n + 1 entries, entry 0 the fixed base and entry i + 1 link i; art_inertia/art_bias/force have
n + 1 entries, entry i link i's contribution to its parent and entry n zero.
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
    """Per-launch scratch of the recursions: rows of n + 1 or n entries, one row per (sample k,
    step t) at row k * stride_k + t * stride_t (the launchers lay them out sample-major)."""

    stride_k: int
    stride_t: int

    pos: wp.array2d(dtype=wp.vec3d)  # [rows, n+1] link frame origin, world
    rot: wp.array2d(dtype=wp.mat33d)  # [rows, n+1] link frame orientation, world
    vel: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n+1] spatial velocity
    acc: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n+1] spatial acceleration (gravity included)
    motion: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n] joint motion axis S_i
    bias_acc: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n] velocity-product acceleration c_i
    art_inertia: wp.array2d(dtype=wp.spatial_matrixd)  # [rows, n+1] articulated inertia passed to the parent
    art_bias: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n+1] articulated bias force passed to the parent
    joint_inertia_axis: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n] U_i = IA_i S_i
    joint_inertia: wp.array2d(dtype=wp.float64)  # [rows, n] D_i = S_i^T U_i + armature (+ dt damping)
    joint_force: wp.array2d(dtype=wp.float64)  # [rows, n] u_i = tau_i - S_i^T pA_i
    force: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n+1] RNEA: force transmitted to link i by its parent
    force_adjoint: wp.array2d(dtype=wp.spatial_vectord)  # [rows, n] RNEA reverse: adjoint of that force
    composite: wp.array2d(dtype=wp.spatial_matrixd)  # [rows, n+1] CRBA: composite inertia of links i..n-1


@wp.func
def ws_row(ws: Workspace, k: int, t: int):
    return k * ws.stride_k + t * ws.stride_t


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
    row = ws_row(ws, k, t)
    rot = ws.rot[row, i + 1]
    com_w = ws.pos[row, i + 1] + rot * model.com[i]
    return spatial_inertia_world(model.mass[i], com_w, rot * model.inertia[i] * wp.transpose(rot))


@wp.func
def link_rigid_force(model: ChainModel, ws: Workspace, k: int, t: int, i: int, a: wp.spatial_vectord):
    """I_i a + v_i x* (I_i v_i) of link i with 3-vector algebra: no 6x6 inertia is formed,
    which keeps the RNEA adjoint (the rollout's backward pass) cheap."""
    row = ws_row(ws, k, t)
    rot = ws.rot[row, i + 1]
    c = ws.pos[row, i + 1] + rot * model.com[i]
    inertia_c = rot * model.inertia[i] * wp.transpose(rot)
    m = model.mass[i]
    v = ws.vel[row, i + 1]
    omega = wp.spatial_top(v)
    alpha = wp.spatial_top(a)
    momentum = m * (wp.spatial_bottom(v) + wp.cross(omega, c))
    angular_momentum = inertia_c * omega + wp.cross(c, momentum)
    force = m * (wp.spatial_bottom(a) + wp.cross(alpha, c))
    torque = inertia_c * alpha + wp.cross(c, force)
    return spatial(
        torque + wp.cross(omega, angular_momentum) + wp.cross(wp.spatial_bottom(v), momentum),
        force + wp.cross(omega, momentum),
    )


@wp.func
def external_force_world(
    model: ChainModel, ws: Workspace, wrench: wp.array3d(dtype=wp.spatial_vectord), k: int, t: int, i: int
):
    """A wrench in MuJoCo's xfrc_applied layout (force, torque; world frame; at the body's centre
    of mass) as a spatial force at the world origin."""
    r = ws_row(ws, k, t)
    w = wrench[k, t, i]
    force = wp.vec3d(w[0], w[1], w[2])
    torque = wp.vec3d(w[3], w[4], w[5])
    point = ws.pos[r, i + 1] + ws.rot[r, i + 1] * model.wrench_point[i]
    return spatial(torque + wp.cross(point, force), force)


@wp.func
def kinematics_pass(model: ChainModel, x: wp.array3d(dtype=wp.float64), ws: Workspace, k: int, t: int):
    """Link poses, motion axes, spatial velocities and velocity-product accelerations at x[k, t]."""
    n = model.n
    r = ws_row(ws, k, t)
    ws.pos[r, 0] = wp.vec3d()
    ws.rot[r, 0] = wp.identity(n=3, dtype=wp.float64)
    ws.vel[r, 0] = wp.spatial_vectord()
    for i in range(n):
        qd = x[k, t, n + i]
        r_parent = ws.rot[r, i]
        r_body = r_parent * model.tree_rot[i]
        p_body = ws.pos[r, i] + r_parent * model.tree_pos[i]
        r_link = r_body * hinge_rotation(model.axis[i], x[k, t, i] - model.qpos_ref[i])
        anchor_w = p_body + r_body * model.anchor[i]
        axis_w = r_body * model.axis[i]
        s = spatial(axis_w, wp.cross(anchor_w, axis_w))
        v = ws.vel[r, i] + s * qd
        ws.pos[r, i + 1] = anchor_w - r_link * model.anchor[i]
        ws.rot[r, i + 1] = r_link
        ws.vel[r, i + 1] = v
        ws.motion[r, i] = s
        ws.bias_acc[r, i] = wp.spatial_cross(v, s * qd)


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
    r = ws_row(ws, k, t)
    kinematics_pass(model, x, ws, k, t)
    ws.art_inertia[r, n] = wp.spatial_matrixd()
    ws.art_bias[r, n] = wp.spatial_vectord()
    for j in range(n):
        i = n - 1 - j
        s = ws.motion[r, i]
        ia = link_inertia_world(model, ws, k, t, i) + ws.art_inertia[r, i + 1]
        pa = (
            link_rigid_force(model, ws, k, t, i, wp.spatial_vectord())
            - external_force_world(model, ws, wrench, k, t, i)
            + ws.art_bias[r, i + 1]
        )
        u_axis = ia * s
        d = wp.dot(s, u_axis) + model.armature[i] + implicit_damping_dt * model.damping[i]
        u = tau[k, t, i] + passive_torque(model, x, k, t, i) - wp.dot(s, pa)
        ia_parent = ia - wp.outer(u_axis, u_axis) / d
        ws.art_inertia[r, i] = ia_parent
        ws.art_bias[r, i] = pa + ia_parent * ws.bias_acc[r, i] + u_axis * (u / d)
        ws.joint_inertia_axis[r, i] = u_axis
        ws.joint_inertia[r, i] = d
        ws.joint_force[r, i] = u
    ws.acc[r, 0] = spatial(wp.vec3d(), -model.gravity)
    for i in range(n):
        a = ws.acc[r, i] + ws.bias_acc[r, i]
        qdd_i = (ws.joint_force[r, i] - wp.dot(ws.joint_inertia_axis[r, i], a)) / ws.joint_inertia[r, i]
        ws.acc[r, i + 1] = a + ws.motion[r, i] * qdd_i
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


@wp.func
def rnea_accelerations(model: ChainModel, qdd: wp.array3d(dtype=wp.float64), ws: Workspace, k: int, t: int):
    """Spatial accelerations of every link for qdd[k, t], gravity as the base acceleration."""
    n = model.n
    r = ws_row(ws, k, t)
    ws.acc[r, 0] = spatial(wp.vec3d(), -model.gravity)
    for i in range(n):
        ws.acc[r, i + 1] = ws.acc[r, i] + ws.bias_acc[r, i] + ws.motion[r, i] * qdd[k, t, i]


@wp.func
def rnea_torques(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),
    qdd: wp.array3d(dtype=wp.float64),
    wrench: wp.array3d(dtype=wp.spatial_vectord),
    ws: Workspace,
    k: int,
    t: int,
    tau: wp.array3d(dtype=wp.float64),
):
    """Backward sweep of the recursive Newton-Euler algorithm: link forces, then joint torques."""
    n = model.n
    r = ws_row(ws, k, t)
    ws.force[r, n] = wp.spatial_vectord()
    for j in range(n):
        i = n - 1 - j
        f = (
            link_rigid_force(model, ws, k, t, i, ws.acc[r, i + 1])
            - external_force_world(model, ws, wrench, k, t, i)
            + ws.force[r, i + 1]
        )
        ws.force[r, i] = f
        tau[k, t, i] = wp.dot(ws.motion[r, i], f) + model.armature[i] * qdd[k, t, i] - passive_torque(model, x, k, t, i)


@wp.kernel
def inverse_dynamics_kernel(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),  # [K, >=T, 2n]
    qdd: wp.array3d(dtype=wp.float64),  # [K, T, n]
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, T, n]
    first_step: int,  # launched over (steps, K): thread (j, k) evaluates step first_step + j
    ws: Workspace,
    tau: wp.array3d(dtype=wp.float64),  # [K, T, n]
):
    """Recursive Newton-Euler: the joint torque giving qdd, net of passive forces and wrenches.

    The kernel body is three function calls and no loop: Warp's adjoint kernel runs calls forward
    before reversing them (it only replays loop bodies), so an adjoint launch of this kernel fills
    its own scratch and needs no forward launch first."""
    j_step, k = wp.tid()
    t = first_step + j_step
    kinematics_pass(model, x, ws, k, t)
    rnea_accelerations(model, qdd, ws, k, t)
    rnea_torques(model, x, qdd, wrench, ws, k, t, tau)


@wp.func
def inverse_mass_solve(ws: Workspace, r: int, n: int, rhs: wp.array3d(dtype=wp.float64), k: int, t: int):
    """rhs[k, t] <- (M + h D)^-1 rhs[k, t] by the articulated-body recursions on the stored
    U_i, D_i of row r (no velocity or gravity terms: an O(n) solve)."""
    bias = wp.spatial_vectord()
    for j in range(n):
        i = n - 1 - j
        u = rhs[k, t, i] - wp.dot(ws.motion[r, i], bias)
        rhs[k, t, i] = u  # the articulated joint force, until the forward sweep below
        bias = bias + ws.joint_inertia_axis[r, i] * (u / ws.joint_inertia[r, i])
    acc = wp.spatial_vectord()
    for i in range(n):
        lam = (rhs[k, t, i] - wp.dot(ws.joint_inertia_axis[r, i], acc)) / ws.joint_inertia[r, i]
        acc = acc + ws.motion[r, i] * lam
        rhs[k, t, i] = lam


@wp.func
def rnea_reverse(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),
    qdd: wp.array3d(dtype=wp.float64),
    wrench: wp.array3d(dtype=wp.spatial_vectord),
    ws: Workspace,
    k: int,
    t: int,
    tau_adjoint: wp.array3d(dtype=wp.float64),
    adj_x: wp.array3d(dtype=wp.float64),
    adj_wrench: wp.array3d(dtype=wp.spatial_vectord),
):
    """Reverse mode of the RNEA at fixed qdd, written by hand: adds mu^T dtau/dq and mu^T dtau/dqd
    to adj_x[k, t] and writes mu^T dtau/dwrench to adj_wrench[k, t], for mu = tau_adjoint[k, t].

    Needs the forward RNEA's scratch in row r. Links are swept once from the tip: each link's
    force adjoint is the prefix sum Lambda_i = sum_{l <= i} mu_l S_l (forces add up towards the
    base), then the rigid-body force, the wrench, the accelerations, the velocities and the pose
    recursion are reversed in turn, with the parent's adjoints carried in local variables.
    """
    n = model.n
    r = ws_row(ws, k, t)
    prefix = wp.spatial_vectord()
    for i in range(n):
        prefix = prefix + ws.motion[r, i] * tau_adjoint[k, t, i]
        ws.force_adjoint[r, i] = prefix

    adj_acc_child = wp.spatial_vectord()
    adj_vel_child = wp.spatial_vectord()
    adj_rot_child = wp.mat33d()
    adj_pos_child = wp.vec3d()
    for j in range(n):
        i = n - 1 - j
        mu = tau_adjoint[k, t, i]
        q_i = x[k, t, i]
        qd_i = x[k, t, n + i]
        s = ws.motion[r, i]
        rot = ws.rot[r, i + 1]
        pos = ws.pos[r, i + 1]
        v = ws.vel[r, i + 1]
        a = ws.acc[r, i + 1]
        lam_f = ws.force_adjoint[r, i]
        adj_s = ws.force[r, i] * mu
        adj_q = mu * model.stiffness[i]
        adj_qd = mu * model.damping[i]

        # f = I a + v x* I v (3-vector form of link_rigid_force), adjoint lam_f.
        com_local = model.com[i]
        inertia_local = model.inertia[i]
        m = model.mass[i]
        c = pos + rot * com_local
        inertia_c = rot * inertia_local * wp.transpose(rot)
        omega = wp.spatial_top(v)
        v_o = wp.spatial_bottom(v)
        alpha = wp.spatial_top(a)
        a_o = wp.spatial_bottom(a)
        momentum = m * (v_o + wp.cross(omega, c))
        ang_momentum = inertia_c * omega + wp.cross(c, momentum)
        force = m * (a_o + wp.cross(alpha, c))
        adj_ang = wp.spatial_top(lam_f)
        adj_lin = wp.spatial_bottom(lam_f)
        adj_torque = adj_ang
        adj_omega = wp.cross(ang_momentum, adj_ang) + wp.cross(momentum, adj_lin)
        adj_ang_momentum = wp.cross(adj_ang, omega)
        adj_v_o = wp.cross(momentum, adj_ang)
        adj_momentum = wp.cross(adj_ang, v_o) + wp.cross(adj_lin, omega)
        adj_force = adj_lin + wp.cross(adj_torque, c)
        adj_inertia_c = wp.outer(adj_torque, alpha) + wp.outer(adj_ang_momentum, omega)
        adj_alpha = wp.transpose(inertia_c) * adj_torque + m * wp.cross(c, adj_force)
        adj_c = wp.cross(force, adj_torque) + m * wp.cross(adj_force, alpha)
        adj_a_o = m * adj_force
        adj_omega = adj_omega + wp.transpose(inertia_c) * adj_ang_momentum
        adj_c = adj_c + wp.cross(momentum, adj_ang_momentum)
        adj_momentum = adj_momentum + wp.cross(adj_ang_momentum, c)
        adj_v_o = adj_v_o + m * adj_momentum
        adj_omega = adj_omega + m * wp.cross(c, adj_momentum)
        adj_c = adj_c + m * wp.cross(adj_momentum, omega)
        adj_rot = (adj_inertia_c + wp.transpose(adj_inertia_c)) * rot * inertia_local + wp.outer(adj_c, com_local)
        adj_pos = adj_c

        # f -= (torque + p x F, F) of the wrench at p = pos + rot * wrench_point.
        w = wrench[k, t, i]
        w_force = wp.vec3d(w[0], w[1], w[2])
        point = pos + rot * model.wrench_point[i]
        adj_point = -wp.cross(w_force, adj_ang)
        adj_w_force = -(adj_lin + wp.cross(adj_ang, point))
        adj_wrench[k, t, i] = wp.spatial_vectord(
            adj_w_force[0], adj_w_force[1], adj_w_force[2], -adj_ang[0], -adj_ang[1], -adj_ang[2]
        )
        adj_pos = adj_pos + adj_point
        adj_rot = adj_rot + wp.outer(adj_point, model.wrench_point[i])

        # a_i = a_{i-1} + c_i + S_i qdd_i, c_i = v_i x (S_i qd_i).
        adj_a = spatial(adj_alpha, adj_a_o) + adj_acc_child
        adj_acc_child = adj_a
        adj_s = adj_s + adj_a * qdd[k, t, i]
        s_qd = s * qd_i
        adj_s_qd = -wp.spatial_cross_dual(v, adj_a)
        adj_v = spatial(adj_omega, adj_v_o) + adj_vel_child + wp.spatial_cross_dual(s_qd, adj_a)
        adj_s = adj_s + adj_s_qd * qd_i + adj_v * qd_i
        adj_qd = adj_qd + wp.dot(s, adj_s_qd) + wp.dot(s, adj_v)
        adj_vel_child = adj_v  # v_i = v_{i-1} + S_i qd_i

        # Pose: S_i = (axis_w, anchor_w x axis_w), pos = anchor_w - rot * anchor, rot = r_body * hinge.
        adj_rot = adj_rot + adj_rot_child
        adj_pos = adj_pos + adj_pos_child
        r_parent = ws.rot[r, i]
        r_body = r_parent * model.tree_rot[i]
        anchor = model.anchor[i]
        axis = model.axis[i]
        angle = q_i - model.qpos_ref[i]
        hinge = hinge_rotation(axis, angle)
        skew_axis = wp.skew(axis)
        d_hinge = wp.cos(angle) * skew_axis + wp.sin(angle) * (skew_axis * skew_axis)
        anchor_w = pos + rot * anchor
        axis_w = r_body * axis
        adj_axis_w = wp.spatial_top(adj_s) + wp.cross(wp.spatial_bottom(adj_s), anchor_w)
        adj_anchor_w = wp.cross(axis_w, wp.spatial_bottom(adj_s)) + adj_pos
        adj_rot = adj_rot - wp.outer(adj_pos, anchor)
        adj_r_body = adj_rot * wp.transpose(hinge) + wp.outer(adj_axis_w, axis) + wp.outer(adj_anchor_w, anchor)
        adj_q = adj_q + wp.ddot(wp.transpose(r_body) * adj_rot, d_hinge)
        adj_rot_child = adj_r_body * wp.transpose(model.tree_rot[i]) + wp.outer(adj_anchor_w, model.tree_pos[i])
        adj_pos_child = adj_anchor_w

        adj_x[k, t, i] = adj_x[k, t, i] + adj_q
        adj_x[k, t, n + i] = adj_x[k, t, n + i] + adj_qd


@wp.kernel
def rollout_step_adjoint_kernel(
    model: ChainModel,
    x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n] the forward rollout's states
    qdd: wp.array3d(dtype=wp.float64),  # [K, T, n] its accelerations
    wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, T, n]
    ws: Workspace,  # the forward rollout's scratch (its kinematics and accelerations are the RNEA's)
    t: int,
    dt: wp.float64,
    adj_qdd_seed: wp.array3d(dtype=wp.float64),  # [K, T, n] seed on qdd itself (usually zero)
    adj_x: wp.array3d(dtype=wp.float64),  # [K, T+1, 2n] in: complete at t+1; out: step-t terms added at t
    adj_tau: wp.array3d(dtype=wp.float64),  # [K, T, n] out
    adj_wrench: wp.array3d(dtype=wp.spatial_vectord),  # [K, T, n] out
    adj_x0: wp.array2d(dtype=wp.float64),  # [K, 2n] out, written by the t = 0 launch
    neg_lambda: wp.array3d(dtype=wp.float64),  # [K, T, n] scratch: the RNEA's torque adjoint
    rnea_tau: wp.array3d(dtype=wp.float64),  # [K, T, n] scratch: the RNEA's torques (unused)
):
    """Reverse of one Euler step, written by hand.

    qdd = FD(q, qd, tau, w) solves ID(q, qd, qdd, w) + h D qdd = tau, so for an adjoint qdd_bar:
    tau_bar = lambda = (M + h D)^-1 qdd_bar and (q, qd, w)_bar = -lambda^T dID/d(q, qd, w).
    lambda comes from the forward pass's stored U_i, D_i; the RNEA term from `rnea_reverse`, on
    the forward pass's stored kinematics.
    Not differentiated itself, so locals may carry across loop iterations.
    """
    k = wp.tid()
    n = model.n
    # Reverse of q' = q + dt qd', qd' = qd + dt qdd.
    for i in range(n):
        adj_q_next = adj_x[k, t + 1, i]
        adj_qd_next = adj_x[k, t + 1, n + i] + dt * adj_q_next
        adj_x[k, t, i] = adj_x[k, t, i] + adj_q_next
        adj_x[k, t, n + i] = adj_x[k, t, n + i] + adj_qd_next
        adj_tau[k, t, i] = dt * adj_qd_next + adj_qdd_seed[k, t, i]
    inverse_mass_solve(ws, ws_row(ws, k, t), n, adj_tau, k, t)
    for i in range(n):
        neg_lambda[k, t, i] = -adj_tau[k, t, i]
    # The forward pass left this step's link poses, velocities and accelerations (the ABA's
    # accelerations with the qdd it found are the RNEA's); only the link forces are missing.
    rnea_torques(model, x, qdd, wrench, ws, k, t, rnea_tau)
    rnea_reverse(model, x, qdd, wrench, ws, k, t, neg_lambda, adj_x, adj_wrench)
    if t == 0:
        for i in range(2 * n):
            adj_x0[k, i] = adj_x[k, 0, i]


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
    r = ws_row(ws, k, t)
    kinematics_pass(model, x, ws, k, t)
    ws.composite[r, n] = wp.spatial_matrixd()
    for j in range(n):
        i = n - 1 - j
        ws.composite[r, i] = link_inertia_world(model, ws, k, t, i) + ws.composite[r, i + 1]
    for j in range(n):
        f = ws.composite[r, j] * ws.motion[r, j]
        for i in range(j + 1):
            m_ij = wp.dot(ws.motion[r, i], f)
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
    r = ws_row(ws, k, t)
    kinematics_pass(model, x, ws, k, t)
    for i in range(n):
        link_pos[k, i] = ws.pos[r, i + 1]
        link_rot[k, i] = ws.rot[r, i + 1]
    r_link = ws.rot[r, model.flange_link + 1]
    p_flange = ws.pos[r, model.flange_link + 1] + r_link * model.flange_pos
    flange_pos[k] = p_flange
    flange_rot[k] = r_link * model.flange_rot
    for i in range(n):
        s = ws.motion[r, i]
        w = wp.spatial_top(s)
        # velocity of the flange point from joint i: v_O + omega x p
        v = wp.spatial_bottom(s) + wp.cross(w, p_flange)
        on_path = F64(0.0)
        if i <= model.flange_link:
            on_path = F64(1.0)
        for axis in range(3):
            flange_jac[k, axis, i] = on_path * v[axis]
            flange_jac[k, 3 + axis, i] = on_path * w[axis]
