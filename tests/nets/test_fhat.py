"""f_hat is defined once (the torch `UncertaintyNet`); every other evaluator of it agrees with it:
the one-sample numpy pass of the online loop (`FastMLP`, forward and backward), the batched numpy
pass and Jacobian of the planners (`network_forward`, `network_jacobian`). The Warp functions
(fhat_kernels.py) are checked against the same torch network through the prediction model's
rollout in tests/planning/test_prediction.py::test_exact_residual_matches_torch_bridge."""

import numpy as np
import pytest
import torch

from warp_dmpc.nets.fhat import ACTIVATIONS, FastMLP, NetworkConfig, UncertaintyNet, network_forward, network_jacobian


def _net(n, activation, seed=0):
    net = UncertaintyNet(n, NetworkConfig(hidden_layers=3, width=12, activation=activation), seed=seed)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.5, generator=torch.Generator().manual_seed(seed))
    return net


@pytest.mark.parametrize("activation", list(ACTIVATIONS))
def test_every_evaluator_equals_the_torch_network(activation, rng):
    n = 4
    net = _net(n, activation)
    x = np.concatenate([rng.uniform(-np.pi, np.pi, (5, n)), rng.normal(0, 2, (5, n))], 1)
    want = net(torch.from_numpy(x)).detach().numpy()
    assert np.abs(want).max() > 0.1  # a network far from its zero start
    # batched numpy, and its Jacobian against autograd
    np.testing.assert_allclose(network_forward(net, x), want, rtol=1e-12, atol=1e-12)
    f, jac = network_jacobian(net, x)
    np.testing.assert_allclose(f, want, rtol=1e-12, atol=1e-12)
    want_jac = np.stack([torch.autograd.functional.jacobian(net, torch.from_numpy(row)).numpy() for row in x])
    np.testing.assert_allclose(jac, want_jac, rtol=1e-10, atol=1e-12)
    # one sample at a time, forward and the weights' gradient of a seed . f_hat
    mlp = FastMLP(net)
    for row in x:
        np.testing.assert_allclose(mlp.forward(row), net(torch.from_numpy(row)).detach().numpy(), rtol=1e-12,
                                   atol=1e-12)
    seed = rng.normal(0, 1, n)
    net.zero_grad()
    net(torch.from_numpy(x[-1])).backward(torch.from_numpy(seed))
    for a, b in zip((p.grad for p in net.parameters()), mlp.backward(seed)):
        np.testing.assert_allclose(b, a.numpy(), rtol=1e-9, atol=1e-12)


def test_a_new_network_is_the_nominal_model_and_fast_mlp_shares_its_weights(rng):
    """The head starts at zero (adaptation starts from the nominal model), and FastMLP works on
    views of the torch parameters: an update through it is the module's."""
    net = UncertaintyNet(3, NetworkConfig(hidden_layers=2, width=8))
    x = rng.normal(0, 1, 6)
    assert np.all(net(torch.from_numpy(x)).detach().numpy() == 0)
    mlp = FastMLP(net)
    mlp.params[-1][...] = 0.1  # the output bias
    np.testing.assert_allclose(net(torch.from_numpy(x)).detach().numpy(), net.scale * 0.1, rtol=1e-15)
