"""The self-adaptive dynamic inversion: observer, update laws, controller, on the MuJoCo plant."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion, DynamicInversionConfig
from warp_dmpc.core.config import ConfigError
from warp_dmpc.nets.fhat import FastMLP, NetworkConfig, UncertaintyNet
from warp_dmpc.nets.update_laws import UpdateLaw, UpdateLawConfig
from warp_dmpc.sim.disturbances import Uncertainty, WrenchDisturbance
from warp_dmpc.sim.episode import EpisodeSpec, run_episode
from warp_dmpc.sim.paths import PathSpec, joint_reference
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.scenarios import Scenario

CIRCLE = PathSpec(kind="circle", plane="xz", radius=0.1, period=4.0, start_time=0.2, ramp_time=0.5)


def _run(robots, cpu_dynamics, uncertainty=Uncertainty(), disturbances=(), config=DynamicInversionConfig(),
         duration=3.0, robot="ur5e", trace=None):
    """Closed loop of the adaptive controller on the plant, with its per-step diagnostics; `trace`,
    a dict, gets the measured positions "q" [T, n] and the learned "f_hat" [T, n] of every step."""
    r, dyn = robots[robot], cpu_dynamics[robot]
    ref = joint_reference(r, CIRCLE, duration, 1e-3)
    plant = Plant(r, uncertainty, disturbances, seed=1)
    plant.reset(ref.q[0], ref.qd[0])
    plant.schedule(len(ref.t))
    ctrl = AdaptiveDynamicInversion(dyn, config)
    q_err, obs_err, loss = [], [], []
    for k in range(len(ref.t)):
        q, qd = plant.measure()
        tau, info = ctrl.track(q, qd, ref.q[k], ref.qd[k], ref.qdd[k])
        q_err.append(np.abs(q - ref.q[k]).max())
        obs_err.append(np.abs(info.observer_error[r.n:]).max())
        loss.append(info.loss)
        if trace is not None:
            trace.setdefault("q", []).append(q)
            trace.setdefault("f_hat", []).append(info.f_hat)
        plant.step(tau)
    if trace is not None:
        trace.update({k: np.array(v) for k, v in trace.items()})
    return np.array(q_err), np.array(obs_err), np.array(loss), ctrl


@pytest.mark.slow
def test_exact_model_tracks_within_1e_4_rad(robots, cpu_dynamics):
    q_err, obs_err, _, ctrl = _run(robots, cpu_dynamics, duration=2.0)
    assert q_err.max() < 1e-4
    assert obs_err.max() < 1e-3  # rad/s: the sign law chattering at its fixed step around the dead zone
    assert ctrl.faults == 0 and ctrl.saturated_steps == 0


@pytest.mark.slow
def test_observer_error_vanishes_for_a_payload(robots, cpu_dynamics):
    """A 2 kg payload (unknown to the model): the observer's velocity error and the tracking
    error shrink as f_hat learns it; without adaptation they stay."""
    u = Uncertainty(payload_mass=2.0)
    q_err, obs_err, loss, _ = _run(robots, cpu_dynamics, uncertainty=u, duration=4.0)
    q0, obs0, loss0, _ = _run(robots, cpu_dynamics, uncertainty=u, duration=4.0,
                              config=DynamicInversionConfig(adapt=False))
    late = slice(3000, 4000)
    assert obs_err[late].mean() < 0.1 * obs0[late].mean()
    assert q_err[late].max() < 0.1 * q0[late].max()
    assert loss[late].mean() < 0.01 * loss0[late].mean()  # the sign law lowers the observer loss


@pytest.mark.slow
def test_observer_error_vanishes_for_a_constant_torque_offset(robots, cpu_dynamics):
    """A constant 3 N m actuator bias on every joint: the analytic case, f_check = M(q)^-1 d (the
    plant is the nominal model otherwise), which the learned f_hat is compared with along the
    states it visits. Measured over the last second (ur5e, the circle): M^-1 d is 0.8-30 rad/s^2
    by joint (the wrists' small inertia); f_hat's mean is within 0.010 rad/s^2 of its mean on every
    joint, and its 50 ms moving average within 0.31 rad/s^2 of it at every step. Each step f_hat
    chatters by up to 2.7 rad/s^2 (the sign law's fixed step), which the moving average removes."""
    u = Uncertainty(torque_offset=3.0)
    trace = {}
    q_err, obs_err, loss, ctrl = _run(robots, cpu_dynamics, uncertainty=u, duration=4.0, trace=trace)
    q0, obs0, _, _ = _run(robots, cpu_dynamics, uncertainty=u, duration=4.0, config=DynamicInversionConfig(adapt=False))
    late = slice(3000, 4000)
    assert obs_err[late].mean() < 0.1 * obs0[late].mean() and q_err[late].max() < 0.1 * q0[late].max()
    n = ctrl.n
    mass = cpu_dynamics["ur5e"].mass_matrix(trace["q"])
    f_check = np.linalg.solve(mass, np.full((len(mass), n, 1), 3.0))[..., 0]  # M(q)^-1 d
    f_hat = trace["f_hat"]
    assert np.abs(f_check[late]).min() > 0.5 and np.abs(f_check[late]).max() > 20.0  # not a vanishing target
    # the late means: 10x the measured 0.010 rad/s^2 (0.3% of the largest joint's f_check)
    np.testing.assert_allclose(f_hat[late].mean(0), f_check[late].mean(0), rtol=0, atol=0.1)
    # step by step, the 50 ms moving average (the window's middle): 2x the measured 0.31 rad/s^2
    smooth = np.stack([np.convolve(f_hat[:, j], np.ones(50) / 50, mode="valid") for j in range(n)], 1)
    steps = np.arange(3000, 3950)  # smooth[k - 25] averages steps k - 25 .. k + 24
    np.testing.assert_allclose(smooth[steps - 25], f_check[steps], rtol=0, atol=0.6)


@pytest.mark.slow
def test_observer_error_vanishes_for_a_constant_wrench(robots, cpu_dynamics):
    d = (WrenchDisturbance("forearm_link", "step", force=(0.0, 0.0, -40.0), start=0.5),)
    q_err, obs_err, loss, _ = _run(robots, cpu_dynamics, disturbances=d, duration=4.0)
    assert obs_err[3500:].max() < 0.1 * obs_err[500:1000].max()
    assert q_err[3500:].max() < 1e-3


@pytest.mark.slow
def test_weights_stay_bounded_and_finite_under_a_1000_newton_impulse(robots, cpu_dynamics):
    d = (WrenchDisturbance("forearm_link", "impulse_train", force=(0.0, 1000.0, 0.0), start=1.0, period=10.0, width=0.05),)
    config = DynamicInversionConfig(update=UpdateLawConfig(rate=1e-3, bound=5.0))
    q_err, _, _, ctrl = _run(robots, cpu_dynamics, disturbances=d, config=config, duration=3.0)
    for p in ctrl.net.parameters():  # the torch module sees the online updates (shared memory)
        assert torch.isfinite(p).all() and torch.linalg.vector_norm(p) <= 5.0 + 1e-9
    assert q_err[1000:1100].max() > 0.1  # the impulse really threw the arm off ...
    assert q_err[2800:].max() < 1e-3  # ... and the controller brought it back
    assert any(torch.linalg.vector_norm(p) > 0 for p in ctrl.net.head.parameters())
    assert np.isfinite(q_err).all()


def test_observer_kernel_and_loss_gradient_match_torch_autograd(robots, cpu_dynamics, rng):
    """The one-step sensitivity route (grad -dt P e pushed through f_hat) equals autograd of
    L(W) = 1/2 e^T P e with x_hat_next(W) written out in torch; the Warp observer kernel gives
    the same x_hat_next."""
    r = robots["ur5e"]
    n = r.n
    ctrl = AdaptiveDynamicInversion(cpu_dynamics["ur5e"], DynamicInversionConfig(
        network=NetworkConfig(hidden_layers=3, width=16)))
    with torch.no_grad():
        for p in ctrl.net.parameters():
            p.normal_(0, 0.3)
    q, qd = r.home_q + rng.normal(0, 0.1, n), rng.normal(0, 0.5, n)
    ref = (r.home_q, np.zeros(n), np.zeros(n))
    tau, _ = ctrl.track(q, qd, *ref)
    x, x_hat_next = np.concatenate([q, qd]), ctrl.x_hat.copy()
    # the same prediction in torch
    o, dt = ctrl.config.observer, ctrl.dt
    # (the observer gain K_o multiplies x - x_hat, zero at the first step)
    xt = torch.from_numpy(x)
    qdd_model = torch.from_numpy(cpu_dynamics["ur5e"].forward_dynamics(q[None], qd[None], tau[None])[0])
    f = ctrl.net(xt)
    drift = torch.cat([xt[n:], qdd_model + f])
    pred = xt + dt * drift  # x_hat = x at the first step
    np.testing.assert_allclose(pred.detach().numpy(), x_hat_next, rtol=0, atol=1e-12)
    # the next measurement, and the loss gradient both ways
    x_next = x + rng.normal(0, 1e-3, 2 * n)
    weight = torch.tensor(np.concatenate([np.full(n, o.weight_q), np.full(n, o.weight_qd)]))
    loss = 0.5 * ((torch.from_numpy(x_next) - pred) ** 2 * weight).sum()
    ctrl.net.zero_grad()
    loss.backward()
    autograd = [p.grad.clone() for p in ctrl.net.parameters()]
    e = x_next - x_hat_next
    ctrl.mlp.forward(x)  # the controller's own (numpy) pass
    fast = ctrl.mlp.backward(-dt * (weight.numpy()[n:] * e[n:]))
    assert len(fast) == len(autograd)
    for a, b in zip(autograd, fast):
        np.testing.assert_allclose(b, a.numpy(), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("activation", ["tanh", "relu", "elu", "silu", "softplus"])
def test_fast_mlp_matches_the_torch_module(activation, rng):
    net = UncertaintyNet(3, NetworkConfig(hidden_layers=3, width=10, activation=activation))
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.5)
    mlp = FastMLP(net)
    x = rng.normal(0, 1, 6)
    xt = torch.from_numpy(x)
    out = net(xt)
    np.testing.assert_allclose(mlp.forward(x), out.detach().numpy(), rtol=1e-12, atol=1e-12)
    seed = rng.normal(0, 1, 3)
    out.backward(torch.from_numpy(seed))
    for a, b in zip((p.grad for p in net.parameters()), mlp.backward(seed)):
        np.testing.assert_allclose(b, a.numpy(), rtol=1e-9, atol=1e-12)


def test_update_laws_do_what_they_say(rng):
    params = [rng.normal(0, 1, (4, 3)), rng.normal(0, 1, 4)]
    grads = [rng.normal(0, 1, (4, 3)), rng.normal(0, 1, 4)]
    before = [p.copy() for p in params]
    UpdateLaw(params, UpdateLawConfig(law="sign", rate=1e-3, bound=1e6)).step(grads)
    for b, p, g in zip(before, params, grads):
        np.testing.assert_allclose(p - b, -1e-3 * np.sign(g), atol=1e-15)
    before = [p.copy() for p in params]
    UpdateLaw(params, UpdateLawConfig(law="gradient", rate=1e-2, bound=1e6)).step(grads)
    for b, p, g in zip(before, params, grads):
        np.testing.assert_allclose(p - b, -1e-2 * g, atol=1e-15)
    params[0] *= 100.0
    UpdateLaw(params, UpdateLawConfig(law="sign", rate=1e-3, bound=0.5)).step(grads)
    assert all(np.linalg.norm(p) <= 0.5 + 1e-12 for p in params)
    before = [p.copy() for p in params]
    UpdateLaw(params, UpdateLawConfig(law="sign", rate=1e-3, bound=1e6, bound_mode="sigma", sigma=0.1)).step(grads)
    for b, p, g in zip(before, params, grads):  # W - eta (sign(g) + sigma W'), W' the stepped W
        np.testing.assert_allclose(p, (b - 1e-3 * np.sign(g)) * (1 - 1e-3 * 0.1))
    # Adam's first step moves every weight by about the rate, against its gradient's sign
    before = [p.copy() for p in params]
    UpdateLaw(params, UpdateLawConfig(law="adam", rate=1e-3, bound=1e6)).step(grads)
    for b, p, g in zip(before, params, grads):
        np.testing.assert_allclose(p - b, -1e-3 * np.sign(g), rtol=1e-4)
    # a law run every 2 ms (time_scale 2) steps twice the rate given per millisecond, its leak too
    before = [p.copy() for p in params]
    UpdateLaw(params, UpdateLawConfig(law="sign", rate=1e-3, bound=1e6, bound_mode="sigma", sigma=0.1),
              time_scale=2.0).step(grads)
    for b, p, g in zip(before, params, grads):
        np.testing.assert_allclose(p, (b - 2e-3 * np.sign(g)) * (1 - 2e-3 * 0.1))
    with pytest.raises(ConfigError, match="time_scale"):
        UpdateLaw(params, UpdateLawConfig(), time_scale=0.0)


@pytest.mark.parametrize("law,bound_mode", [("sign", "projection"), ("gradient", "projection"), ("adam", "projection"),
                                             ("sign", "sigma")])
def test_the_law_on_one_flat_buffer_steps_as_the_law_per_tensor(law, bound_mode, rng):
    """The online loop's law updates f_hat's parameters as one buffer (`UpdateLaw(flat=...)`): over 50
    steps, with the norm bound reached, the same weights as the law tensor by tensor."""
    shapes = [(8, 5), (8,), (3, 8), (3,)]
    start = [rng.normal(0, 1, s) for s in shapes]
    config = UpdateLawConfig(law=law, rate=0.05, bound=3.0, bound_mode=bound_mode, sigma=0.1)
    per_tensor = [p.copy() for p in start]
    flat = np.concatenate([p.ravel() for p in start])
    views, at = [], 0
    for s in shapes:
        views.append(flat[at: at + int(np.prod(s))].reshape(s))
        at += int(np.prod(s))
    a, b = UpdateLaw(per_tensor, config, time_scale=2.0), UpdateLaw(views, config, time_scale=2.0, flat=flat)
    for _ in range(50):
        grads = [rng.normal(0, 1, s) for s in shapes]
        a.step(grads)
        b.step(np.concatenate([g.ravel() for g in grads]))
    for p, q in zip(per_tensor, views):
        np.testing.assert_allclose(q, p, rtol=1e-12, atol=1e-12)
    if bound_mode == "projection":
        assert max(np.linalg.norm(p) for p in per_tensor) == pytest.approx(3.0)  # the bound was reached
    with pytest.raises(ConfigError, match="not views of the flat buffer"):
        UpdateLaw([p.copy() for p in views], config, flat=flat)


def test_non_finite_input_and_weights_are_caught_and_the_run_goes_on(robots, cpu_dynamics):
    r = robots["ur5e"]
    ctrl = AdaptiveDynamicInversion(cpu_dynamics["ur5e"])
    ref = (r.home_q, np.zeros(r.n), np.zeros(r.n))
    bad = r.home_q.copy()
    bad[2] = np.nan
    # a fault before any good step holds gravity compensation at the reference
    held, info = ctrl.track(bad, np.zeros(r.n), *ref)
    gravity = cpu_dynamics["ur5e"].bias_forces(r.home_q[None], np.zeros((1, r.n)))[0]
    assert info.fault == "non-finite measurement"
    np.testing.assert_allclose(held, gravity, atol=1e-9)
    tau, info = ctrl.track(r.home_q, np.zeros(r.n), *ref)
    assert not info.fault and np.all(np.isfinite(tau))
    held, info = ctrl.track(bad, np.zeros(r.n), *ref)
    assert info.fault == "non-finite measurement"
    np.testing.assert_array_equal(held, tau)  # then the last safe torque
    # NaN weights: the network falls back to its initial weights (f_hat = 0) and learning goes on
    with torch.no_grad():
        ctrl.net.body[0].weight.fill_(np.nan)
    tau2, info = ctrl.track(r.home_q, np.zeros(r.n), *ref)
    assert info.fault == "non-finite network output: weights reset" and np.all(np.isfinite(tau2))
    assert np.all(info.f_hat == 0) and all(torch.isfinite(p).all() for p in ctrl.net.parameters())
    tau3, info = ctrl.track(r.home_q + 1e-3, np.zeros(r.n), *ref)
    assert not info.fault and np.all(np.isfinite(tau3)) and ctrl.faults == 3


@pytest.mark.slow
def test_adaptive_controller_in_an_episode(robots, cpu_dynamics):
    """The same controller runs inside the episode loop (what generate and evaluate use) and tracks
    there as it does on its own: to 1e-4 rad on the exact model before the 40 N step at 0.3 s, a
    few mrad at the step, learned away within 0.5 s. Measured (episode seeds 3, 0, 7): 4.4e-6 rad
    before the step; a peak of 1.8-2.0e-3 rad 30 ms after it; 3.1-6.6e-5 rad over the last 0.2 s."""
    r = robots["ur5e"]
    s = Scenario("x", 1.0, CIRCLE, (WrenchDisturbance("forearm_link", "step", force=(0, 0, -40), start=0.3),))
    ref = joint_reference(r, s.path, s.duration, 1e-3)
    rec = run_episode(r, cpu_dynamics["ur5e"], ref, EpisodeSpec(s, 3, 1e-3, DynamicInversionConfig()))
    assert np.all(np.isfinite(rec["tau"])) and not np.any(rec["fault"])
    error = np.abs(rec["q"] - rec["q_ref"]).max(axis=1)
    assert error[:300].max() < 1e-4  # the exact-model bound (test_exact_model_tracks_within_1e_4_rad)
    assert 1e-3 < error[300:].max() < 3e-3  # the step was felt; 1.5x the measured peak
    assert error[800:].max() < 2e-4  # 3x the worst seed's 6.6e-5 rad


def test_a_saturating_compensation_moves_towards_its_filtered_value_only_as_far_as_the_limit_asks(cpu_dynamics):
    """u(f) = ID(q, qd, a - f) is affine in the compensated f: the torque returned is u at the f
    nearest f_hat, on the segment to the filtered estimate, whose torque keeps every limit less the
    headroom (checked against the Warp inverse dynamics), and u at the filtered estimate where no
    point of it does, which is inside the limits where that estimate is. Where the torque without
    any compensation, u(0), already asks more than the limit less the headroom, that joint's bound is
    what u(0) asks: the headroom is taken from f_hat's compensation, never from the plan's torque."""
    dyn = cpu_dynamics["planar2"]
    ctrl = AdaptiveDynamicInversion(dyn, replace(DynamicInversionConfig(), compensation_headroom=0.05))
    q, qd, a = np.array([0.3, -0.5]), np.array([0.2, 0.1]), np.array([1.0, -2.0])

    def torque(f):
        return dyn.inverse_dynamics(q[None], qd[None], (a - f)[None])[0]

    def least_departure(bound, towards):  # u at the f nearest f_hat on the segment to `towards` whose torque
        lam = np.linspace(0.0, 1.0, 100001)  # keeps `bound`, to 1e-5
        keeps = [np.all(np.abs(torque(f_hat + x * (towards - f_hat))) <= bound + 1e-9) for x in lam]
        first = lam[int(np.argmax(keeps))]
        return torque(f_hat + first * (towards - f_hat)), first

    f_hat, f_bar = np.array([-40.0, 25.0]), np.array([-2.0, 1.0])
    headroom = ctrl.config.compensation_headroom
    assert np.all(np.abs(torque(np.zeros(2))) < np.abs(torque(f_bar)))  # (u(0) sets no bound below)
    ctrl.limit = (np.abs(torque(f_bar)) + np.array([0.5, 3.0])) / (1 - headroom)  # the filtered torque keeps both
    raw = torque(f_hat)
    assert np.any(np.abs(raw) > ctrl.limit)
    ctrl.compensation = f_bar
    out = ctrl._towards_filtered(q, raw, f_hat, None)
    inside = ctrl.limit * (1.0 - headroom)
    expected, first = least_departure(inside, f_bar)
    np.testing.assert_allclose(out, expected, atol=1e-4 * np.abs(raw).max())
    assert np.all(np.abs(out) <= inside + 1e-9) and 0.0 < first < 1.0
    assert np.abs(out).max() / ctrl.limit[np.argmax(np.abs(out))] == pytest.approx(1 - headroom, abs=1e-6)  # at no limit
    # the filtered estimate inside the limits, not inside the headroom: all the way to it, unsaturated
    ctrl.limit = np.abs(torque(f_bar)) / (1 - headroom / 2)
    out = ctrl._towards_filtered(q, raw, f_hat, None)
    np.testing.assert_allclose(out, torque(f_bar), atol=1e-9)
    assert np.all(np.abs(out) < ctrl.limit)
    ctrl.limit = np.abs(torque(f_bar)) - 0.1  # not even the filtered estimate fits: all the way to it
    np.testing.assert_allclose(ctrl._towards_filtered(q, raw, f_hat, None), torque(f_bar), atol=1e-9)
    # a joint whose uncompensated torque asks more than the limit less the headroom keeps what it asks
    wide = AdaptiveDynamicInversion(dyn, replace(DynamicInversionConfig(), compensation_headroom=0.5))
    wide.limit, wide.compensation = np.array([32.0, 8.0]), -f_bar  # (a filtered estimate that lowers the torque)
    plan = np.abs(torque(np.zeros(2)))
    assert np.all(plan > 0.5 * wide.limit) and np.all(np.abs(torque(-f_bar)) < 0.5 * wide.limit)
    out = wide._towards_filtered(q, raw, f_hat, None)
    expected, first = least_departure(plan, -f_bar)
    np.testing.assert_allclose(out, expected, atol=1e-4 * np.abs(raw).max())
    assert 0.0 < first < 1.0 and np.isclose(np.abs(out) / plan, 1.0, atol=1e-6).any()  # on u(0), not on 0.5 L
    # without the headroom the least departure lands on the limit itself
    plain = AdaptiveDynamicInversion(dyn, replace(DynamicInversionConfig(), compensation_headroom=0.0))
    plain.limit, plain.compensation = np.abs(torque(f_bar)) + np.array([0.5, 3.0]), f_bar
    out = plain._towards_filtered(q, raw, f_hat, None)
    assert np.all(np.abs(out) <= plain.limit + 1e-9) and np.isclose(np.abs(out) / plain.limit, 1.0).any()


def test_bad_adaptive_config():
    with pytest.raises(ConfigError, match="update.law: unknown 'newton'"):
        DynamicInversionConfig(update=UpdateLawConfig(law="newton")).validate()
    with pytest.raises(ConfigError, match="network.activation: unknown 'sigmoidal'"):
        DynamicInversionConfig(network=NetworkConfig(activation="sigmoidal")).validate()
    with pytest.raises(ConfigError, match="lam: must be positive"):
        replace(DynamicInversionConfig(), lam=0.0).validate()
    with pytest.raises(ConfigError, match="compensation_filter: must be >= 0"):
        replace(DynamicInversionConfig(), compensation_filter=-0.01).validate()
    with pytest.raises(ConfigError, match="compensation_headroom: expected a share in"):
        replace(DynamicInversionConfig(), compensation_headroom=1.0).validate()


@pytest.mark.slow
def test_numpy_and_torch_learning_give_the_same_controller(robots, cpu_dynamics):
    """The fast numpy pass and torch autograd (the benchmark's baseline) update identically."""
    u = Uncertainty(payload_mass=2.0)
    runs = []
    for learning in ("numpy", "torch"):
        r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
        ref = joint_reference(r, CIRCLE, 0.3, 1e-3)
        plant = Plant(r, u, seed=1)
        plant.reset(ref.q[0], ref.qd[0])
        ctrl = AdaptiveDynamicInversion(dyn, learning=learning)
        taus = []
        for k in range(len(ref.t)):
            tau, _ = ctrl.track(*plant.measure(), ref.q[k], ref.qd[k], ref.qdd[k])
            taus.append(tau)
            plant.step(tau)
        runs.append(np.array(taus))
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-9, atol=1e-9)
    assert np.abs(runs[0]).max() > 0


def test_observer_kernel_is_batched(rng):
    """K observers in one launch: each row follows the documented update."""
    import warp as wp

    from warp_dmpc.control.observer_kernels import observer_step_kernel

    K, n, dt = 5, 3, 1e-3
    x, x_hat = rng.normal(0, 1, (K, 2 * n)), rng.normal(0, 1, (K, 2 * n))
    qdd, f_hat, gain = rng.normal(0, 1, (K, n)), rng.normal(0, 1, (K, n)), rng.uniform(10, 50, 2 * n)
    out = wp.zeros((K, 2 * n), dtype=wp.float64)
    arrays = [wp.array(a, dtype=wp.float64) for a in (x, x_hat, qdd, f_hat)]
    wp.launch(observer_step_kernel, (K, 2 * n), [*arrays, wp.array(gain, dtype=wp.float64), wp.float64(dt)], [out])
    drift = np.concatenate([x[:, n:], qdd + f_hat], axis=1)
    np.testing.assert_allclose(out.numpy(), x_hat + dt * (drift + gain * (x - x_hat)), rtol=0, atol=1e-14)


def test_controllers_own_their_arrays(robots, cpu_dynamics):
    """Other single-sample calls on the same ArmDynamics (with a wrench) leave a controller alone."""
    from warp_dmpc.control.computed_torque import ComputedTorque

    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    ref = (r.home_q, np.zeros(r.n), np.zeros(r.n))
    for make, torque in ((lambda: AdaptiveDynamicInversion(dyn), lambda c, *a: c.track(*a)[0]),
                         (lambda: ComputedTorque(dyn), lambda c, *a: c.torque(*a))):
        clean = torque(make(), r.home_q, np.zeros(r.n), *ref)
        ctrl = make()
        dyn.inverse_dynamics(r.home_q[None], np.zeros((1, r.n)), np.zeros((1, r.n)), np.full((1, r.n, 6), 50.0))
        np.testing.assert_array_equal(torque(ctrl, r.home_q, np.zeros(r.n), *ref), clean)


@pytest.mark.slow
def test_the_sign_law_adapts_as_fast_per_second_at_a_2_ms_period(robots, cpu_dynamics):
    """The UR5e's scenario f (random forces on three links) at a UR e-series' 2 ms period, the plant at
    its 1 ms: the law's rate is per millisecond, so each 2 ms step moves the weights twice as far.
    Measured: final-window RMS 0.079 mm, as at 1 ms (0.045); with the rate taken per step (half the
    adaptation per second) 1.89 mm, the forces never learned."""
    from warp_dmpc.sim.metrics import tracking_metrics
    from warp_dmpc.sim.scenarios import builtin_scenarios

    robot, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    scenario = builtin_scenarios(robot, ["f"])["f"]
    ref = joint_reference(robot, scenario.path, scenario.duration, 0.002)
    final = {}
    for rate in (1e-3, 0.5e-3):  # (0.5e-3 per ms: what 1e-3 per step was at 2 ms)
        config = DynamicInversionConfig(update=UpdateLawConfig(rate=rate))
        ctrl = AdaptiveDynamicInversion(dyn, config, dt=0.002)
        assert ctrl.law.rate == pytest.approx(2 * rate)
        record = run_episode(robot, dyn, ref, EpisodeSpec(scenario, 0, 0.002, config), controller=ctrl)
        final[rate] = tracking_metrics(record, scenario.onsets, robot.torque_limit)["final_rms_mm"]
    assert final[1e-3] < 0.25 and final[0.5e-3] > 4 * final[1e-3], final
