"""Adjoints against central finite differences and analytic derivatives (float64 throughout)."""

import numpy as np
import pytest
import torch
import warp as wp

from warp_dmpc.dynamics.arm import ArmDynamics, rollout_torch
from warp_dmpc.jobs.check import random_states


def _central_difference(fn, x, eps):
    grad = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = eps
        grad[idx] = (fn(x + e) - fn(x - e)) / (2 * eps)
    return grad


def _rollout_inputs(robot, K, T, seed, rng):
    """Random x0 [K, 2n], torques [K, T, n] around a random state's, wrenches [K, T, n, 6]."""
    s = random_states(robot, K, seed=seed)
    x0 = np.concatenate([s["q"], s["qd"]], 1)
    tau = 0.2 * s["tau"][:, None] + rng.normal(0, 1, (K, T, robot.n))
    return x0, tau, rng.normal(0, 5, (K, T, robot.n, 6))


@pytest.mark.parametrize("name", ["ur5e", "panda"])
def test_rollout_adjoints_match_finite_differences(robots, name, rng):
    """Gradient of a quadratic rollout cost w.r.t. x0, every torque and every wrench."""
    r = robots[name]
    dyn = ArmDynamics(r)
    K, T, n = 2, 12, r.n
    x0, tau, wrench = _rollout_inputs(r, K, T, 11, rng)
    weight = rng.normal(0, 1, (K, T + 1, 2 * n))
    problem = dyn.rollout_problem(K, T)

    def cost(x0_, tau_, wrench_):
        x = problem.forward(x0_, tau_, wrench_)
        return float((weight * x).sum() + 0.5 * (x**2).sum())

    x = problem.forward(x0, tau, wrench)
    g_x0, g_tau, g_wrench = problem.backward(weight + x)
    fd_x0 = _central_difference(lambda v: cost(v, tau, wrench), x0, 1e-6)
    fd_tau = _central_difference(lambda v: cost(x0, v, wrench), tau, 1e-5)
    fd_wrench = _central_difference(lambda v: cost(x0, tau, v), wrench, 1e-5)
    for got, want in ((g_x0, fd_x0), (g_tau, fd_tau), (g_wrench, fd_wrench)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_torch_bridge_gradcheck(robots):
    """torch.autograd.gradcheck through the Warp adjoint, on x0, tau and wrench."""
    dyn = ArmDynamics(robots["planar2"])
    gen = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 4, dtype=torch.float64, generator=gen).requires_grad_()
    tau = torch.randn(2, 6, 2, dtype=torch.float64, generator=gen).requires_grad_()
    wrench = torch.randn(2, 6, 2, 6, dtype=torch.float64, generator=gen).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b, c: rollout_torch(dyn, a, b, c), (x0, tau, wrench), atol=1e-6, rtol=1e-5)


def test_torch_bridge_replays_when_scratch_was_reused(robots):
    """Two rollouts of the same size in one graph share scratch; gradients stay right."""
    dyn = ArmDynamics(robots["planar2"])
    gen = torch.Generator().manual_seed(1)
    x0a, x0b = (torch.randn(1, 4, dtype=torch.float64, generator=gen).requires_grad_() for _ in range(2))
    tau = torch.randn(1, 5, 2, dtype=torch.float64, generator=gen)
    loss = (rollout_torch(dyn, x0a, tau) ** 2).sum() + 3 * (rollout_torch(dyn, x0b, tau) ** 2).sum()
    loss.backward()
    for x0, scale in ((x0a, 1.0), (x0b, 3.0)):
        x0r = x0.detach().clone().requires_grad_()
        (scale * (rollout_torch(dyn, x0r, tau) ** 2).sum()).backward()
        torch.testing.assert_close(x0.grad, x0r.grad, rtol=1e-12, atol=1e-12)


def test_tape_kinematics_gradient_is_the_jacobian(robots, device):
    """wp.Tape through forward kinematics: d(flange_pos . e_r)/dq equals row r of mj-matching jacp."""
    r = robots["ur5e"]
    dyn = ArmDynamics(r, device)
    s = random_states(r, 4, seed=2)
    p = dyn.point_evaluation(4, requires_grad=True)
    p.set_state(s["q"])
    jac = None
    for row in range(3):
        tape = wp.Tape()
        with tape:
            p.launch_kinematics()
        seed = np.zeros((4, 3))
        seed[:, row] = 1.0
        tape.backward(grads={p.flange_pos: wp.array(seed, dtype=wp.vec3d, device=device)})
        grad_q = p.x.grad.numpy()[:, 0, : r.n]
        jac = p.flange_jac.numpy()
        np.testing.assert_allclose(grad_q, jac[:, row], atol=1e-12)
        tape.zero()


def test_tape_forward_dynamics_gradient(robots, rng):
    """wp.Tape through the articulated-body kernel against central differences of qdd."""
    r = robots["ur5e"]
    dyn = ArmDynamics(r)
    K = 3
    s = random_states(r, K, seed=4)
    weight = rng.normal(0, 1, (K, r.n))
    p = dyn.point_evaluation(K, requires_grad=True)
    p.set_state(s["q"], s["qd"], tau=s["tau"], wrench=s["wrench"])
    tape = wp.Tape()
    with tape:
        p.launch_forward_dynamics()
    tape.backward(grads={p.qdd: wp.array(weight[:, None], dtype=wp.float64)})
    grad_x = p.x.grad.numpy()[:, 0]
    grad_tau = p.tau.grad.numpy()[:, 0]

    def f(q, qd, tau):
        return float((weight * dyn.forward_dynamics(q, qd, tau, s["wrench"])).sum())

    fd_q = _central_difference(lambda v: f(v, s["qd"], s["tau"]), s["q"], 1e-6)
    fd_qd = _central_difference(lambda v: f(s["q"], v, s["tau"]), s["qd"], 1e-6)
    fd_tau = _central_difference(lambda v: f(s["q"], s["qd"], v), s["tau"], 1e-4)
    np.testing.assert_allclose(grad_x[:, : r.n], fd_q, rtol=1e-5, atol=1e-6 * np.abs(fd_q).max())
    np.testing.assert_allclose(grad_x[:, r.n :], fd_qd, rtol=1e-5, atol=1e-6 * np.abs(fd_qd).max())
    np.testing.assert_allclose(grad_tau, fd_tau, rtol=1e-5, atol=1e-6 * np.abs(fd_tau).max())
    # d qdd / d tau is the inverse mass matrix: an analytic check of the torque adjoint.
    minv = np.linalg.inv(dyn.mass_matrix(s["q"]))
    np.testing.assert_allclose(grad_tau, np.einsum("ki,kij->kj", weight, minv), rtol=1e-9, atol=1e-12)


def test_hand_written_rollout_adjoint_matches_warp_tape(robots, rng):
    """The rollout kernel is differentiable by wp.Tape too (given a workspace with gradients):
    Warp's automatic adjoint and the hand-written backward pass agree to round-off."""
    from warp_dmpc.dynamics import kernels as kern
    from warp_dmpc.dynamics.arm import workspace

    r = robots["panda"]
    dyn = ArmDynamics(r)
    K, T, n = 3, 8, r.n
    x0, tau, wrench = _rollout_inputs(r, K, T, 13, rng)
    seed = rng.normal(0, 1, (K, T + 1, 2 * n))

    problem = dyn.rollout_problem(K, T)
    problem.forward(x0, tau, wrench)
    g_x0, g_tau, g_wrench = problem.backward(seed)

    arrays = {
        "x0": wp.array(x0, dtype=wp.float64, requires_grad=True),
        "tau": wp.array(tau, dtype=wp.float64, requires_grad=True),
        "wrench": wp.array(wrench, dtype=wp.spatial_vectord, requires_grad=True),
        "qdd": wp.zeros((K, T, n), dtype=wp.float64, requires_grad=True),
        "x": wp.zeros((K, T + 1, 2 * n), dtype=wp.float64, requires_grad=True),
    }
    ws = workspace(K, T, n, "cpu", requires_grad=True, used_by="rollout")
    dt = wp.float64(r.timestep)
    tape = wp.Tape()
    with tape:
        wp.launch(
            kern.rollout_kernel, K,
            [dyn.model, arrays["x0"], arrays["tau"], arrays["wrench"], dt, dt, T, ws],
            [arrays["qdd"], arrays["x"]],
        )
    tape.backward(grads={arrays["x"]: wp.array(seed, dtype=wp.float64)})
    np.testing.assert_allclose(arrays["x"].numpy(), problem.x.numpy(), rtol=0, atol=1e-14)
    np.testing.assert_allclose(arrays["x0"].grad.numpy(), g_x0, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(arrays["tau"].grad.numpy(), g_tau, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(arrays["wrench"].grad.numpy(), g_wrench, rtol=1e-9, atol=1e-12)
