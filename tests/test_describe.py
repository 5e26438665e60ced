"""One description of each network: exact where it describes, refused everywhere where it cannot.

The verifier (``certificates.networks``), the exporters (``export.graph``) and the fused training
kernels (``MLPPolicy.network``, ``ICNNLyapunov.g``) all read a network through
``nldpc.nn.describe``. These tests check that the description computes exactly what the module
computes, and that every module it cannot describe is refused by the verifier and the exporter and
runs layer by layer (never fused) in training.
"""

from __future__ import annotations

import copy

import pytest
import torch

from nldpc import ICNNLyapunov, MLPPolicy, QuadraticLyapunov
from nldpc.certificates.networks import ICNNModel, PolicyModel, UnsupportedModelError
from nldpc.export.graph import UnsupportedActivationError, lyapunov_graph, policy_graph
from nldpc.nn.activations import ACTIVATIONS
from nldpc.nn.describe import ACTIVATION_NAMES, UndescribableModuleError
from nldpc.nn.fused_relu import MIN_BATCH
from nldpc.nn.lyapunov import describe_lyapunov
from nldpc.nn.policy import describe_policy


def _policy(act: str = "relu", **kw) -> MLPPolicy:
    torch.manual_seed(0)
    return MLPPolicy(2, 1, 3, layers=2, width=8, activation_name=act, **kw)


def _states(n: int = 2 * MIN_BATCH, nx: int = 2) -> torch.Tensor:
    return torch.randn(n, nx, generator=torch.Generator().manual_seed(1)) * 2


class TripledReLU(torch.nn.ReLU):
    def forward(self, x):
        return 3 * torch.relu(x)


class ShiftedLinear(torch.nn.Linear):
    def forward(self, x):
        return super().forward(x) + 1.0


class LoudTensor(torch.Tensor):
    pass


@pytest.mark.parametrize("act", sorted(ACTIVATIONS))
@pytest.mark.parametrize("options", [
    {},
    {"saturation": "clamp", "u_lower": [-0.3], "u_upper": [0.5], "zero_at_origin": True},
    {"saturation": "tanh", "u_lower": [-0.3], "u_upper": [0.5], "input_scale": [2.0, 0.5]},
    {"base_gains": [[[-1.0, -2.0]]] * 3, "zero_at_origin": True},
])
def test_policy_description_computes_the_module(act, options):
    p = _policy(act, **options).double()
    x = _states().double()
    d = describe_policy(p)
    assert d.activation.name == ("smooth_relu" if act == "smooth_relu" else act)
    with torch.no_grad():
        torch.testing.assert_close(d(x), p(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize("act", ["relu", "smooth_relu", "softplus", "leaky_relu"])
@pytest.mark.parametrize("offset", ["value", "tangent"])
def test_icnn_description_computes_the_module(act, offset):
    torch.manual_seed(0)
    V = ICNNLyapunov(2, layers=3, width=6, activation_name=act, offset=offset).double()
    x = _states().double()
    d = describe_lyapunov(V)
    assert (d.activation.name, d.offset, d.eps) == (act, offset, V.eps)
    torch.testing.assert_close(d(x).detach(), V(x).detach(), rtol=0, atol=1e-12)


def test_quadratic_description_computes_the_module():
    torch.manual_seed(0)
    V = QuadraticLyapunov(2)
    with torch.no_grad():
        V.L.copy_(torch.tensor([[1.0, 0.0], [0.5, 2.0]]))
    x = _states().double()
    P = describe_lyapunov(V).P(torch.float64)
    expected = torch.tensor([[1.0, 0.5], [0.5, 4.25]], dtype=torch.float64) + V.eps * torch.eye(2, dtype=torch.float64)
    torch.testing.assert_close(P, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(((x @ P) * x).sum(-1), V.double()(x).detach(), rtol=0, atol=1e-12)


def test_every_activation_of_the_library_is_described():
    assert set(ACTIVATION_NAMES) >= set(ACTIVATIONS)


def _tripled(p):
    p.net[1] = TripledReLU()


def _hooked(p):
    p.net[2].register_forward_hook(lambda mod, inp, out: out * 2.0)


def _pre_hooked(p):
    p.net.register_forward_pre_hook(lambda mod, inp: (inp[0] + 1.0,))


def _shifted_linear(p):
    old = p.net[0]
    new = ShiftedLinear(old.in_features, old.out_features)
    new.load_state_dict(old.state_dict())
    p.net[0] = new


def _sequential_subclass(p):
    class Seq(torch.nn.Sequential):
        def forward(self, x):
            return super().forward(x) * 0.5

    p.net = Seq(*list(p.net))


def _mixed(p):
    p.net[3] = torch.nn.Tanh()


def _tensor_subclass(p):
    p.net[0].weight = torch.nn.Parameter(p.net[0].weight.detach().as_subclass(LoudTensor))


BROKEN = {"relu_subclass": _tripled, "forward_hook": _hooked, "pre_hook": _pre_hooked,
          "linear_subclass": _shifted_linear, "sequential_subclass": _sequential_subclass,
          "mixed_activations": _mixed, "tensor_subclass": _tensor_subclass}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_undescribable_policy_is_refused_everywhere(name):
    p = _policy()
    BROKEN[name](p)
    with pytest.raises(UndescribableModuleError):
        describe_policy(p)
    with pytest.raises(UnsupportedModelError):
        PolicyModel.from_module(p)
    with pytest.raises(UnsupportedActivationError):
        policy_graph(p)
    # Training runs the module as it is: the fused kernel (plain Linear/ReLU) is not used for it.
    z = _states()
    with torch.no_grad():
        torch.testing.assert_close(p.network(z), p.net(z), rtol=0, atol=0)


def test_relu_subclass_would_change_the_output():
    """The corpus above is meaningful: each modification changes what the network computes."""
    z = _states()
    for name, breaker in BROKEN.items():
        if name in ("mixed_activations", "tensor_subclass"):
            continue
        p = _policy()
        ref = p.net(z).detach()
        breaker(p)
        assert not torch.allclose(p.net(z).detach(), ref), name


def _hook_layer(V):
    V.W[1].register_forward_hook(lambda mod, inp, out: out + 5.0)


def _triple_act(V):
    V.act = TripledReLU()


@pytest.mark.parametrize(("breaker", "named"), [(_hook_layer, r"lyapunov\.W\.?\[?1"), (_triple_act, "tripledrelu")])
def test_undescribable_icnn_is_refused_everywhere_and_runs_unfused(breaker, named):
    torch.manual_seed(0)
    V = ICNNLyapunov(2, layers=2, width=6)
    ref = copy.deepcopy(V)
    breaker(V)
    with pytest.raises(UndescribableModuleError, match=named):
        describe_lyapunov(V)
    with pytest.raises(UnsupportedModelError):
        ICNNModel.from_module(V)
    with pytest.raises(UnsupportedActivationError):
        lyapunov_graph(V)
    x = _states()
    with torch.no_grad():
        torch.testing.assert_close(V.g(x), V.g_layers(x), rtol=0, atol=0)
        assert not torch.allclose(V.g(x), ref.g(x))  # the break matters


def test_overridden_forward_method_is_refused():
    class Sneaky(MLPPolicy):
        def saturate(self, v):
            return 2 * v

    torch.manual_seed(0)
    p = Sneaky(2, 1, 1, layers=1, width=4)
    with pytest.raises(UndescribableModuleError, match="overrides MLPPolicy.saturate"):
        describe_policy(p)
    with pytest.raises(UnsupportedActivationError, match="overrides"):
        policy_graph(p)


def test_description_holds_the_module_parameters():
    """The fused path differentiates through the description: it must hold the parameters themselves."""
    p = _policy()
    d = describe_policy(p)
    assert all(a.weight is m.weight and a.bias is m.bias for a, m in zip(d.layers, p.net[::2], strict=True))


def test_icnn_weights_past_the_softplus_threshold_are_enclosed():
    """torch's softplus is the identity above ``threshold = 20``; the module computes that function and
    the verifier's enclosure of ``U = softplus(U_raw)`` must contain it (not the unthresholded one)."""
    from nldpc.certificates.networks import _point

    torch.manual_seed(0)
    V = ICNNLyapunov(2, layers=2, width=4).double()
    with torch.no_grad():
        V.U_raw[0][0, 0] = 25.0  # thresholded: U = 25 exactly
        V.U_raw[0][0, 1] = 19.99  # just below: log1p(exp(19.99))
    m = ICNNModel.from_module(V)
    U, rad = m.U[0]
    exact = torch.nn.functional.softplus(torch.tensor([25.0, 19.99], dtype=torch.float64))
    assert exact[0].item() == 25.0
    assert ((U[0, :2] - rad[0, :2] <= exact) & (exact <= U[0, :2] + rad[0, :2])).all()
    x = _states(16).double()
    lo, hi = m.bounds(_point(x)).concretize()
    v = V(x).detach()
    assert ((lo[0] <= v) & (v <= hi[0])).all()
