"""The value function's pieces: the torch -> Warp bridge (V_hat's gradient in the MPC's objective,
against finite differences), the Warp -> torch bridge (the plan's adjoint is the gradient of its
cost-to-go), the n-step targets, the quadratic form's shape, that Algorithm 1's fit lowers its
loss, and that the learned V_hat lets a short horizon track as a twice longer one does (planar2)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from warp_dmpc.core.config import ConfigError
from warp_dmpc.learn.value import ValueLearner, stage_costs
from warp_dmpc.nets.value import ValueConfig, ValueNet, ValueTerm
from warp_dmpc.planning.cost import CostConfig
from warp_dmpc.planning.gradient import GradientMPC, SolverConfig
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.scenarios import load_scenarios

N = 10


@pytest.fixture(scope="module")
def starts(robots):
    r = robots["planar2"]
    s = load_scenarios("a", r)[0]
    ref = joint_reference(r, s.path, s.duration, r.timestep)
    stages = np.concatenate([ref.q[::10], ref.qd[::10]], 1)
    rng = np.random.default_rng(0)
    ks = rng.integers(0, len(stages) - N - 1, 24)
    x0 = stages[ks] + np.concatenate([rng.normal(0, 0.02, (24, 2)), rng.normal(0, 0.1, (24, 2))], 1)
    return x0, np.stack([stages[k : k + N + 1] for k in ks])


def test_value_gradient_enters_the_mpc_objective(cpu_dynamics, starts):
    """d objective / d controls with V_hat in it (terminal and running) against central differences."""
    x0, refs = starts
    for mode in ("terminal", "running"):
        learner = ValueLearner(cpu_dynamics["planar2"], ValueConfig(mode=mode, value_scale=50.0), CostConfig(),
                               SolverConfig(horizon=N))
        mpc = learner.mpc
        v, qz = mpc.v + 0.5, mpc.q_zeta.copy()
        value, gv, _ = mpc.objective(x0[0], refs[0], v, qz)
        plain = learner.term(mpc.model.x_view[0].copy(), refs[0])[0]
        assert plain > 0 and value > plain
        for idx in [(0, 0), (5, 1), (9, 0)]:
            e = np.zeros_like(v)
            e[idx] = 1e-5
            fd = (mpc.objective(x0[0], refs[0], v + e, qz, False)[0] - mpc.objective(x0[0], refs[0], v - e, qz, False)[0]) / 2e-5
            assert gv[idx] == pytest.approx(fd, rel=1e-6, abs=1e-7 * np.abs(gv).max()), (mode, idx)


def test_the_plans_adjoint_is_the_gradient_of_its_cost_to_go(cpu_dynamics, starts):
    """solve(adjoint=True) returns dJ/dx_i; at stage 0 it equals the objective's finite
    difference in x0 with the controls held (the Sobolev target the value is fitted to)."""
    x0, refs = starts
    learner = ValueLearner(cpu_dynamics["planar2"], ValueConfig(value_scale=50.0), CostConfig(), SolverConfig(horizon=N))
    mpc = learner.mpc
    result = mpc.solve(x0[0], refs[0], adjoint=True)
    v, qz = result.controls, result.setpoint[:2]
    mpc.v[...] = v  # undo the warm-start shift: evaluate the returned plan itself
    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-6
        fd = (mpc.objective(x0[0] + e, refs[0], v, qz, False)[0] - mpc.objective(x0[0] - e, refs[0], v, qz, False)[0]) / 2e-6
        assert result.adjoint[0, j] == pytest.approx(fd, rel=1e-5, abs=1e-3 * np.abs(result.adjoint[0]).max())


def test_n_step_targets_and_stage_costs(cpu_dynamics, starts):
    x0, refs = starts
    learner = ValueLearner(cpu_dynamics["planar2"], ValueConfig(n_step=3, value_scale=1.0, form="mlp"), CostConfig(),
                           SolverConfig(horizon=N))
    plan = refs[0] + 0.01
    costs = stage_costs(plan, refs[0], learner.cost, learner.config)
    np.testing.assert_allclose(costs, CostConfig().q_weight * 2e-4 + CostConfig().qd_weight * 2e-4)
    learner.buffer.add(plan, refs[0], np.arange(N, dtype=float), np.zeros_like(plan))
    with torch.no_grad():
        for p in learner.target.parameters():
            p.zero_()  # V_target = softplus(0) = log 2 everywhere
    _, _, y, _ = learner._targets(np.zeros(3, dtype=int), np.array([0, 5, 8]))
    np.testing.assert_allclose(y.numpy(), [0 + 1 + 2 + np.log(2), 5 + 6 + 7 + np.log(2), 8 + 9 + np.log(2)])
    sparse = ValueConfig(cost="sparse", epsilon=0.05)
    np.testing.assert_array_equal(stage_costs(plan + np.r_[0.1, 0, 0, 0], refs[0], learner.cost, sparse), np.ones(N))
    np.testing.assert_array_equal(stage_costs(plan, refs[0], learner.cost, sparse), np.zeros(N))
    assert ValueLearner(cpu_dynamics["planar2"], sparse, CostConfig(), SolverConfig(horizon=N)).cost.q_weight == 0.0


def test_algorithm_1_fit_lowers_its_loss(cpu_dynamics, starts):
    x0, refs = starts
    # The unstructured form: the quadratic one starts near its fit (L = I), so its loss has less to lose
    # while its bootstrapped targets move; the test below measures what it does.
    learner = ValueLearner(cpu_dynamics["planar2"], ValueConfig(batch_size=64, seed=3, sobolev_weight=0.1, form="mlp"),
                           CostConfig(), SolverConfig(horizon=N))
    learner.collect(x0, refs)
    assert learner.buffer.size == len(x0) and float(learner.value.scale) > 0
    history = learner.fit(300)
    first = np.mean([h["loss"] for h in history[:20]])
    last = np.mean([h["loss"] for h in history[-20:]])
    assert last < 0.5 * first, (first, last)
    assert all(np.isfinite(h["loss"]) for h in history)


def test_value_bad_input(cpu_dynamics):
    with pytest.raises(ConfigError, match="mode: unknown 'always'"):
        ValueConfig(mode="always").validate()
    with pytest.raises(ConfigError, match="cost: unknown"):
        ValueNet(2, ValueConfig(cost="binary"))
    with pytest.raises(ConfigError, match="replay buffer is empty"):
        ValueLearner(cpu_dynamics["planar2"], ValueConfig(), CostConfig(), SolverConfig(horizon=N)).fit(1)
    term = ValueTerm(ValueNet(2, ValueConfig(mode="running")), ValueConfig(mode="running", running_weight=0.5))
    np.testing.assert_array_equal(term.weights(4), [0.0, 0.5, 0.5, 1.0])


def test_cost_to_go_sobolev_target_is_the_gradient_of_the_summed_costs(cpu_dynamics, starts):
    """sobolev_target="cost-to-go": the stored adjoint at stage 0 is the finite difference in x0
    of sum_i c_i + V_hat(x_N) along the plan with its controls held."""
    x0, refs = starts
    learner = ValueLearner(cpu_dynamics["planar2"], ValueConfig(value_scale=50.0, sobolev_target="cost-to-go"),
                           CostConfig(), SolverConfig(horizon=N))
    mpc = learner.mpc
    result = mpc.solve(x0[0], refs[0])
    learner.record(result, refs[0])
    adjoint = learner.buffer.adjoint[0, 0]

    def total(x):
        plan = mpc.model.forward(x[None], result.controls[None])[0].copy()
        return stage_costs(plan, refs[0], learner.cost, learner.config).sum() + learner.term(plan, refs[0])[0]

    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-6
        fd = (total(x0[0] + e) - total(x0[0] - e)) / 2e-6
        assert adjoint[j] == pytest.approx(fd, rel=1e-5, abs=1e-4 * np.abs(adjoint).max())


def test_quadratic_value_vanishes_with_its_gradient_on_the_reference_only():
    """V = s ||L(r)^T z||^2 + EPS: zero with a zero gradient at x = r (no pull off the reference),
    positive elsewhere, an exact quadratic in x - r for a fixed r (its Hessian is constant and
    positive definite), whatever the network's weights."""
    config = ValueConfig(seed=5)
    net = ValueNet(2, config)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    r = torch.tensor([0.3, -1.1, 0.8, -0.2], dtype=torch.float64)
    x = r.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(net(x, r), x)
    assert net(r, r).item() == 0.0 and torch.all(grad == 0)
    hess = [torch.autograd.functional.hessian(lambda x: net(x, r), r + d) for d in (0.0, 0.5, -2.0)]
    torch.testing.assert_close(hess[1], hess[0], rtol=1e-10, atol=0)
    torch.testing.assert_close(hess[2], hess[0], rtol=1e-10, atol=0)
    assert torch.linalg.eigvalsh(hess[0]).min() > 2 * ValueNet.EPS * float(net.scale) * 0.99
    e = torch.randn(100, 4, generator=g, dtype=torch.float64)
    assert torch.all(net(r + e, r.expand(100, 4)) > 0)
    with pytest.raises(ConfigError, match="form: unknown 'cubic'"):
        ValueConfig(form="cubic").validate()


@pytest.mark.slow
def test_learned_value_lets_a_short_horizon_track_like_a_longer_one(cpu_dynamics):
    """Deep Value MPC's claim: with V_hat as terminal cost, N = 5 tracks as well as N = 10 without
    one. planar2, scenario a, nominal model, perturbed starts (0.1 rad, 0.3 rad/s): one round of
    Algorithm 1 (16 plans, 200 fit steps). Measured: mean joint error 0.061 rad without V_hat at
    N = 5, 0.038 at N = 10, 0.037 with V_hat at N = 5; final errors 0.016 and 0.0003 rad."""
    dyn = cpu_dynamics["planar2"]
    s = load_scenarios("a", dyn.robot)[0]
    ref = joint_reference(dyn.robot, s.path, s.duration, dyn.robot.timestep)
    stages = np.concatenate([ref.q[::10], ref.qd[::10]], 1)
    rng, replans = np.random.default_rng(0), 40

    def draw(m):
        k = rng.integers(0, len(stages) - replans - 41, m)
        return stages[k] + np.concatenate([rng.normal(0, 0.1, (m, 2)), rng.normal(0, 0.3, (m, 2))], 1), k

    train_x, train_k = draw(16)
    eval_x, eval_k = draw(6)
    short = SolverConfig(horizon=5)
    learner = ValueLearner(dyn, ValueConfig(), CostConfig(), short)
    without = learner.closed_loop(stages, eval_x, eval_k, replans, mpc=GradientMPC(dyn, CostConfig(), short))
    longer = ValueLearner(dyn, ValueConfig(), CostConfig(), SolverConfig(horizon=10))
    twice = longer.closed_loop(stages, eval_x, eval_k, replans, mpc=GradientMPC(dyn, CostConfig(), SolverConfig(horizon=10)))
    learner.collect(train_x, np.stack([stages[k : k + 6] for k in train_k]))
    learner.fit(200)
    with_value = learner.closed_loop(stages, eval_x, eval_k, replans, record=False)
    assert with_value["mean_error_rad"] < 0.75 * without["mean_error_rad"], (with_value, without)
    assert with_value["mean_error_rad"] < 1.1 * twice["mean_error_rad"], (with_value, twice)
    assert with_value["final_error_rad"] < 0.1 * without["final_error_rad"], (with_value, without)


@pytest.mark.slow
def test_evaluate_runs_the_deep_mpc_with_the_trained_value(tmp_path, cpu_dynamics, monkeypatch):
    """`dmpc evaluate --checkpoint`: the V_hat `dmpc train` left beside the f_hat checkpoint is the
    deep MPC planner's terminal value by default, on the sqp planner at the horizon it was trained
    at, with the same planner without it as a row; without one, the deep MPC runs as before."""
    import warp_dmpc.jobs.evaluate as ev
    from warp_dmpc.jobs.generate import GenerateConfig, generate
    from warp_dmpc.learn.train import FHatTrainConfig, ValueTrainConfig, train_fhat, train_value
    from warp_dmpc.planning.sqp import SQPRTI

    dyn = cpu_dynamics["planar2"]
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.3), tmp_path / "d.zarr")
    fhat = train_fhat(tmp_path / "d.zarr", dyn, FHatTrainConfig(epochs=1), tmp_path / "ck").checkpoint
    config = ev.EvaluateConfig(robot="planar2", scenarios="a", controllers="deep-mpc", max_duration=0.05)
    before = ev.evaluate(config, tmp_path / "before", fhat)
    assert before["value_horizon"] is None and ev.NO_VALUE not in {r["controller"] for r in before["rows"]}
    train_value(tmp_path / "d.zarr", dyn, ValueTrainConfig(rounds=1, fit_steps=5, starts=2, eval_starts=1, replans=3,
                                                           horizon=5), out_dir=tmp_path / "ck")
    seen = []
    original = ev.scenario_controller
    monkeypatch.setattr(ev, "scenario_controller", lambda *a, **k: seen.append(original(*a, **k)) or seen[-1])
    result = ev.evaluate(config, tmp_path / "run", fhat)
    planners = {name: c.planner for name, c in zip([r["controller"] for r in result["rows"]], seen)}
    deep, plain = planners["deep-mpc"], planners[ev.NO_VALUE]
    assert isinstance(deep, SQPRTI) and isinstance(deep.value_term, ValueTerm) and deep.N == 5
    assert isinstance(plain, SQPRTI) and plain.value_term is None and plain.N == 5
    assert result["value_horizon"] == 5
    assert "V_hat as terminal value, horizon 5" in (tmp_path / "run" / "report.md").read_text()
    off = ev.evaluate(replace(config, value=False), tmp_path / "off", fhat)
    assert off["value_horizon"] is None


def test_value_term_of_the_quadratic_form_equals_autograd_and_follows_new_weights():
    """The value term's numpy path (the metric once per reference) gives V_hat and its autograd
    gradient to rounding, terminal and running, and a fit step or a load of new weights is seen."""
    rng = np.random.default_rng(0)
    states, reference = rng.normal(size=(11, 12)), rng.normal(size=(11, 12))
    for mode in ("terminal", "running"):
        config = ValueConfig(mode=mode, seed=2, value_scale=7.0)
        net = ValueNet(6, config)
        with torch.no_grad():
            net.error_scale.copy_(torch.from_numpy(rng.uniform(0.1, 1.0, 12)))
        term = ValueTerm(net, config)
        optimizer = torch.optim.Adam(net.parameters(), lr=0.1)
        for _ in range(2):
            value, grad = term(states, reference)
            x = torch.tensor(states, requires_grad=True)
            total = (net(x, torch.from_numpy(reference)) * torch.from_numpy(term.weights(11))).sum()
            (expected,) = torch.autograd.grad(total, x)
            assert value == pytest.approx(total.item(), rel=1e-12)
            np.testing.assert_allclose(grad, expected.numpy(), rtol=1e-10, atol=1e-12 * np.abs(grad).max())
            net(x, torch.from_numpy(reference)).sum().backward()
            optimizer.step()  # new weights: the next call must not reuse the metric
        fresh = ValueNet(6, ValueConfig(mode=mode, seed=9, value_scale=7.0))
        net.load_state_dict(fresh.state_dict())
        assert term(states, reference)[0] == pytest.approx(ValueTerm(fresh, config)(states, reference)[0], rel=1e-12)
