"""The fused ReLU networks compute the layer graph's function and gradients (first and second order)."""

from __future__ import annotations

import pytest
import torch

from nldpc.nn.fused_relu import MIN_BATCH, relu_network, stack_layers
from nldpc.nn.lyapunov import ICNNLyapunov
from nldpc.nn.policy import MLPPolicy

N = MIN_BATCH + 3  # enough rows for the fused path


def _fused(t: torch.Tensor) -> bool:
    """Whether the fused network is among the last few nodes of ``t``'s graph."""
    nodes = [t.grad_fn]
    for _ in range(4):
        if any(type(n).__name__.startswith("_ReLUNetwork") for n in nodes):
            return True
        nodes = [m for n in nodes if n is not None for m, _ in n.next_functions if m is not None]
    return False


def _icnn(nx: int = 3, layers: int = 3, width: int = 5) -> ICNNLyapunov:
    torch.manual_seed(0)
    return ICNNLyapunov(nx, layers=layers, width=width, eps=0.01).double()


def _policy(*, bias: bool = True, zero_at_origin: bool = False) -> MLPPolicy:
    torch.manual_seed(1)
    return MLPPolicy(3, 2, 4, layers=3, width=6, activation_name="relu", bias=bias,
                     zero_at_origin=zero_at_origin).double()


@pytest.mark.parametrize("offset", ["value", "tangent"])
def test_icnn_matches_layer_graph_and_gradchecks(offset):
    V = _icnn()
    V.offset = offset
    x = torch.randn(N, 3, dtype=torch.float64, requires_grad=True)
    assert _fused(V.g(x)) and _fused(V.g(x[:1]))
    assert torch.allclose(V.g(x), V.g_layers(x), atol=1e-13, rtol=0)
    params = tuple(V.parameters())
    assert torch.autograd.gradcheck(lambda x, *p: V(x), (x, *params))
    # Second derivatives go through the recomputed layer graph (create_graph=True).
    assert torch.autograd.gradgradcheck(lambda x, *p: V(x), (x, *params))


def test_icnn_gradients_equal_layer_graph_gradients():
    V = _icnn(nx=2, layers=8, width=40)
    x = torch.randn(500, 2, dtype=torch.float64, requires_grad=True)
    params = [x, *V.parameters()]
    fused = torch.autograd.grad((V.g(x) ** 2).sum(), params)
    layered = torch.autograd.grad((V.g_layers(x) ** 2).sum(), params)
    for a, b in zip(fused, layered, strict=True):
        assert torch.allclose(a, b, atol=1e-10, rtol=1e-10)


def test_icnn_leading_dimensions_and_no_input_gradient():
    V = _icnn()
    x = torch.randn(4, N, 3, dtype=torch.float64)
    assert V.g(x).shape == (4, N)
    assert torch.allclose(V.g(x), V.g_layers(x), atol=1e-13, rtol=0)
    # Parameters only (the states are data): no gradient for x is asked or returned.
    (V(x.reshape(-1, 3)).sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in V.parameters())


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("zero_at_origin", [False, True])
def test_policy_matches_layer_graph_and_gradchecks(bias, zero_at_origin):
    pol = _policy(bias=bias, zero_at_origin=zero_at_origin)
    x = torch.randn(N, 3, dtype=torch.float64, requires_grad=True)
    assert _fused(pol.network(x)) and not _fused(pol.network(x[:3]))
    assert torch.allclose(pol.network(x), pol.net(x), atol=1e-13, rtol=0)
    params = tuple(pol.parameters())
    assert torch.autograd.gradcheck(lambda x, *p: pol(x), (x, *params))
    assert torch.autograd.gradgradcheck(lambda x, *p: pol(x), (x, *params))


def test_no_grad_path_equals_autograd_path():
    V = _icnn()
    A = stack_layers([m.weight for m in V.W], [m.bias for m in V.W], [V.U(i) for i in range(len(V.U_raw))])
    x = torch.randn(6, 3, dtype=torch.float64)
    with torch.no_grad():
        plain = relu_network(x, A, input_convex=True)
    tracked = relu_network(x.requires_grad_(True), A, input_convex=True)
    assert tracked.grad_fn is not None
    assert torch.equal(plain, tracked.detach())


def test_other_activations_keep_the_layer_graph():
    torch.manual_seed(0)
    pol = MLPPolicy(2, 1, 1, layers=2, width=4, activation_name="tanh").double()
    x = torch.randn(N, 2, dtype=torch.float64)
    assert torch.equal(pol.network(x), pol.net(x))
    V = ICNNLyapunov(2, layers=2, width=4, activation_name="softplus").double()
    assert torch.equal(V.g(x), V.g_layers(x))


def test_policy_with_a_replaced_activation_module_keeps_the_layer_graph():
    pol = _policy()
    pol.net[1] = torch.nn.Tanh()  # activation_name still says "relu": the modules decide
    x = torch.randn(N, 3, dtype=torch.float64, requires_grad=True)
    assert not _fused(pol.network(x))
    assert torch.equal(pol.network(x), pol.net(x))
