"""The MPC's prediction model (planning/prediction.py, prediction_kernels.py) against independent references.

Nominal model: MuJoCo's own Euler step at dt_mpc, and the plant's `RolloutProblem`. Learned
residual: the stage-by-stage torch bridge (autograd through `rollout_torch` and the torch network),
central finite differences, and torch's Jacobian of the network. Then the linearised residual's
second-order convergence, `sync`, and the refusals. Everything is float64 on the CPU (the model's
inputs and outputs are numpy views of its Warp arrays).
"""

import mujoco
import numpy as np
import pytest
import torch

from warp_dmpc.core.errors import ShapeError
from warp_dmpc.jobs.check import random_states
from warp_dmpc.nets.fhat import ACTIVATIONS, NetworkConfig, UncertaintyNet, network_jacobian
from warp_dmpc.planning.prediction import ModelRollout, torch_bridge_rollout

DT = 0.01  # s per stage: the MPC's default dt_mpc, ten plant steps of the shipped robots


def _inputs(robot, K, N, seed, rng):
    """Random x0 [K, 2n] (q in the joint ranges) and stage torques [K, N, n] around a random state's."""
    s = random_states(robot, K, seed=seed)
    x0 = np.concatenate([s["q"], s["qd"]], 1)
    return x0, 0.2 * s["tau"][:, None] + rng.normal(0, 1, (K, N, robot.n))


def _net(n, activation="tanh", hidden_layers=2, width=16, seed=0, std=0.05):
    """A residual-mode network whose zero-initialised head is randomised, so f_hat is not zero."""
    net = UncertaintyNet(n, NetworkConfig(hidden_layers=hidden_layers, width=width, activation=activation), seed)
    gen = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        net.head.weight.normal_(0, std, generator=gen)
        net.head.bias.normal_(0, std, generator=gen)
    return net


def _rel(got, want):
    return np.abs(got - want).max() / np.abs(want).max()


def _bridge(dyn, net, x0, tau, weight):
    """States and the gradients (d/dx0, d/dtau) of sum(weight * x) from the torch bridge."""
    x0_t = torch.tensor(x0, requires_grad=True)
    tau_t = torch.tensor(tau, requires_grad=True)
    x = torch_bridge_rollout(dyn, net, x0_t, tau_t, DT)
    (x * torch.from_numpy(weight)).sum().backward()
    return x.detach().numpy(), x0_t.grad.numpy(), tau_t.grad.numpy()


@pytest.mark.parametrize("name", ["ur5e", "panda"])
def test_nominal_model_matches_mujoco_euler_at_dt_mpc(robots, cpu_dynamics, name, rng):
    """net=None is MuJoCo's Euler step (joint damping implicit, as the MJCF leaves eulerdamp on)
    with the timestep set to dt_mpc and the stage torques held in qfrc_applied (which bypasses the
    actuators, their gear and ctrl ranges). Actuation, contacts, limits and friction loss are off
    in MuJoCo: the kernels model none of them. The two agree to float64 round-off (about 3e-15
    over 10 stages), so 1e-10 catches any modelling difference at dt_mpc, e.g. explicit damping."""
    r = robots[name]
    assert r.implicit_damping and r.damping.max() > 0  # the implicit damping term is exercised
    K, N, n = 3, 10, r.n
    x0, tau = _inputs(r, K, N, 21, rng)
    x = ModelRollout(cpu_dynamics[name], K, N, DT).forward(x0, tau).copy()

    m = r.mjmodel()
    off = mujoco.mjtDisableBit
    m.opt.disableflags |= int(off.mjDSBL_ACTUATION | off.mjDSBL_CONTACT | off.mjDSBL_LIMIT | off.mjDSBL_FRICTIONLOSS)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.opt.timestep = DT
    d = mujoco.MjData(m)
    joints = m.body_jntadr[r.link_body_ids]  # the chain's joints, in chain order
    qadr, dofs = m.jnt_qposadr[joints], m.jnt_dofadr[joints]
    worst = 0.0
    for k in range(K):
        mujoco.mj_resetData(m, d)
        d.qpos[qadr], d.qvel[dofs] = x0[k, :n], x0[k, n:]
        for t in range(N):
            d.qfrc_applied[dofs] = tau[k, t]
            mujoco.mj_step(m, d)
            worst = max(worst, np.abs(x[k, t + 1] - np.concatenate([d.qpos[qadr], d.qvel[dofs]])).max())
    assert np.abs(x[:, -1] - x[:, 0]).max() > 0.05  # the arm really moved
    assert worst <= 1e-10


@pytest.mark.parametrize("name", ["ur5e", "panda", "planar2"])
def test_nominal_model_matches_rollout_problem(robots, cpu_dynamics, name, rng):
    """Without a network the learned kernels reduce to the plant's rollout at dt: the same
    states and, seeded alike, the same adjoints of x0 and tau (the one-launch adjoint against the
    per-step `rollout_step_adjoint_kernel`). Both run the same float64 operations, so they agree
    to round-off (bitwise in practice); 1e-12 relative. A second backward gives the same numbers:
    no adjoint scratch leaks from one call into the next."""
    r = robots[name]
    dyn = cpu_dynamics[name]
    K, N = 3, 10
    x0, tau = _inputs(r, K, N, 22, rng)
    model = ModelRollout(dyn, K, N, DT)
    problem = dyn.rollout_problem(K, N, dt=DT)
    x = model.forward(x0, tau).copy()
    x_ref = problem.forward(x0, tau)
    assert _rel(x, x_ref) <= 1e-12
    seed = rng.normal(0, 1, x.shape)
    g_x0, g_tau = (a.copy() for a in model.backward(seed))
    r_x0, r_tau, _ = problem.backward(seed)
    assert _rel(g_x0, r_x0) <= 1e-12 and _rel(g_tau, r_tau) <= 1e-12
    again = model.backward(seed)
    np.testing.assert_array_equal(again[0], g_x0)
    np.testing.assert_array_equal(again[1], g_tau)


@pytest.mark.parametrize("activation", list(ACTIVATIONS))
def test_exact_residual_matches_torch_bridge(robots, cpu_dynamics, activation, rng):
    """The MLP inside the kernel and its hand-written vector-Jacobian product against the bridge:
    the nominal step through `rollout_torch` plus f_hat in torch, autograd for the gradients of a
    random linear functional of every state. Measured differences are round-off (states 3e-15,
    gradients 2e-15 relative); the bounds, 1e-12 and 1e-10, catch a wrong weight layout, a wrong
    activation slope or a missing path (f_hat, up to 2.5 rad/s^2, moves the states by 0.1)."""
    r = robots["ur5e"]
    dyn = cpu_dynamics["ur5e"]
    K, N = 2, 8
    x0, tau = _inputs(r, K, N, 23, rng)
    net = _net(r.n, activation)
    model = ModelRollout(dyn, K, N, DT, net, residual="exact")
    x = model.forward(x0, tau).copy()
    assert np.abs(model.f_hat.numpy()).max() > 0.5  # rad/s^2: the network matters
    assert np.abs(x - ModelRollout(dyn, K, N, DT).forward(x0, tau)).max() > 1e-4
    weight = rng.normal(0, 1, x.shape)
    g_x0, g_tau = (a.copy() for a in model.backward(weight))
    x_t, t_x0, t_tau = _bridge(dyn, net, x0, tau, weight)
    np.testing.assert_allclose(x, x_t, rtol=0, atol=1e-12)
    assert _rel(g_x0, t_x0) <= 1e-10 and _rel(g_tau, t_tau) <= 1e-10


@pytest.mark.parametrize("residual", ["exact", "linear"])
def test_learned_model_adjoints_match_finite_differences(robots, cpu_dynamics, residual, rng):
    """d/dx0 and d/dtau of sum(w * x) on a handful of entries, against central differences of the
    same model (the linear one expanded about a plan 0.05 away from its trajectory, so the J (x -
    x_ref) term carries gradient). Steps: 1e-6 on x0 (measured 6e-9 relative); 1e-4 N m on tau
    (measured 2e-9), since a torque moves the states by only about dt^2 / M per N m: at 1e-6 N m
    the difference of the two rollouts is mostly round-off (1.5e-7 relative, too close to the
    bound). Truncation (step^2) stays far below the 1e-6 relative bound at both steps."""
    r = robots["ur5e"]
    dyn = cpu_dynamics["ur5e"]
    K, N, n = 2, 8, r.n
    x0, tau = _inputs(r, K, N, 24, rng)
    net = _net(n, "tanh")
    model = ModelRollout(dyn, K, N, DT, net, residual=residual)
    if residual == "linear":
        plan = ModelRollout(dyn, 1, N, DT, net, residual="exact").forward(x0[:1], tau[:1])[0]
        model.linearise(plan + rng.normal(0, 0.05, plan.shape))
    weight = rng.normal(0, 1, (K, N + 1, 2 * n))
    model.forward(x0, tau)
    g_x0, g_tau = (a.copy() for a in model.backward(weight))

    def value(x0_, tau_):
        return float((weight * model.forward(x0_, tau_)).sum())

    def central(wrt, index, eps):
        plus, minus = [x0.copy(), tau.copy()], [x0.copy(), tau.copy()]
        plus[wrt][index] += eps
        minus[wrt][index] -= eps
        return (value(*plus) - value(*minus)) / (2 * eps)

    scale = max(np.abs(g_x0).max(), np.abs(g_tau).max())
    for index in [(0, 0), (0, 3), (1, n + 1), (1, 2 * n - 1)]:
        assert abs(g_x0[index] - central(0, index, 1e-6)) <= 1e-6 * abs(g_x0[index]) + 1e-9 * scale
    for index in [(0, 0, 0), (0, 5, 2), (1, 7, 5), (1, 3, 1)]:
        assert abs(g_tau[index] - central(1, index, 1e-4)) <= 1e-6 * abs(g_tau[index]) + 1e-9 * scale


@pytest.mark.parametrize("activation", list(ACTIVATIONS))
def test_network_jacobian_matches_torch(robots, activation, rng):
    """The batched numpy f_hat and df_hat/dx that `linearise` uses, against the torch network and
    torch.autograd.functional.jacobian, with one and with three hidden layers. Measured: 5e-16 relative;
    the bound 1e-12 (relative to the largest entry) catches any wrong slope or chain-rule term.
    (Inputs stay far below 20, where torch's Softplus switches to the identity and the numpy one
    does not: there they differ by up to exp(-20) = 2e-9 per unit.)"""
    n = robots["ur5e"].n
    x = np.concatenate([rng.uniform(-np.pi, np.pi, (6, n)), rng.normal(0, 2, (6, n))], 1)
    for layers, width in ((1, 8), (3, 16)):
        net = _net(n, activation, layers, width, seed=layers, std=0.5)
        f, jac = network_jacobian(net, x)
        want_f = net(torch.from_numpy(x)).detach().numpy()
        want_jac = np.stack([torch.autograd.functional.jacobian(net, torch.from_numpy(row)).numpy() for row in x])
        assert f.shape == (6, n) and jac.shape == (6, n, 2 * n)
        assert np.abs(want_jac).max() > 0.05  # a non-trivial Jacobian
        assert _rel(f, want_f) <= 1e-12 and _rel(jac, want_jac) <= 1e-12


def test_linear_residual_converges_quadratically_under_relinearisation(robots, cpu_dynamics, rng):
    """Expanded about the exact model's own states the linear residual is exact there (1e-12).
    Expanded about a plan 1 rad (rad/s) off, then re-expanded about each new rollout, as the
    solver does, it converges as Newton's method: e_{j+1} <= C e_j^2. Measured with this seed:
    7.5e-2, 4.1e-5, 2.6e-12, then round-off (2e-16), C below 0.008; bounded by C = 0.1 while the
    error is above round-off, and 1e-12 after four expansions."""
    r = robots["ur5e"]
    dyn = cpu_dynamics["ur5e"]
    N = 8
    x0, tau = _inputs(r, 1, N, 25, rng)
    net = _net(r.n, "tanh", std=0.5)  # a curved f_hat, so the second-order term is visible
    exact = ModelRollout(dyn, 1, N, DT, net, residual="exact").forward(x0, tau)[0].copy()
    model = ModelRollout(dyn, 1, N, DT, net, residual="linear")
    model.linearise(exact)
    assert np.abs(model.forward(x0, tau)[0] - exact).max() <= 1e-12

    plan = exact + rng.normal(0, 1.0, exact.shape)
    errors = []
    for _ in range(4):
        model.linearise(plan)
        plan = model.forward(x0, tau)[0].copy()
        errors.append(np.abs(plan - exact).max())
    assert errors[0] > 1e-3  # the expansion point matters
    for before, after in zip(errors[:-1], errors[1:]):
        if before > 1e-7:  # above round-off
            assert after <= 0.1 * before**2
    assert errors[1] < 1e-2 * errors[0] and errors[2] < 1e-3 * errors[1]  # orders of magnitude per step
    assert errors[-1] <= 1e-12


def test_sync_copies_the_current_weights(robots, cpu_dynamics, rng):
    """The exact residual holds a copy of the torch weights: changing them in place (a hidden layer
    and the head) leaves the rollout bitwise as it was until `sync()`, after which it is the torch
    bridge's with the new weights (1e-12, round-off as above)."""
    r = robots["ur5e"]
    dyn = cpu_dynamics["ur5e"]
    K, N = 2, 8
    x0, tau = _inputs(r, K, N, 26, rng)
    net = _net(r.n, "tanh")
    model = ModelRollout(dyn, K, N, DT, net, residual="exact")
    before = model.forward(x0, tau).copy()
    with torch.no_grad():
        net.body[0].weight.mul_(-1.3)
        net.head.weight.add_(torch.full_like(net.head.weight, 0.05))
    np.testing.assert_array_equal(model.forward(x0, tau), before)
    model.sync()
    after = model.forward(x0, tau).copy()
    x_t, _, _ = _bridge(dyn, net, x0, tau, np.zeros_like(after))
    assert np.abs(after - before).max() > 1e-4
    np.testing.assert_allclose(after, x_t, rtol=0, atol=1e-12)


def test_bad_inputs_raise_shape_error(robots, cpu_dynamics):
    """An unknown residual, an empty batch or horizon, and a full-mode network (it estimates the
    whole drift, not a residual on top of the nominal model) in the exact kernel are refused."""
    dyn = cpu_dynamics["planar2"]
    net = _net(2, "tanh", 1, 4)
    with pytest.raises(ShapeError, match="residual"):
        ModelRollout(dyn, 1, 4, DT, net, residual="bogus")
    with pytest.raises(ShapeError, match="K=0"):
        ModelRollout(dyn, 0, 4, DT, net, residual="exact")
    with pytest.raises(ShapeError, match="horizon=0"):
        ModelRollout(dyn, 1, 0, DT)
    full = UncertaintyNet(2, NetworkConfig(hidden_layers=1, width=4, mode="full"))
    with pytest.raises(ShapeError, match="residual"):
        ModelRollout(dyn, 1, 4, DT, full, residual="exact")
