"""The exporters' folded graphs against the modules, evaluated by a numpy reader written here.

:func:`~nldpc.export.graph.policy_graph` and :func:`~nldpc.export.graph.lyapunov_graph` fold the
input scaling, ``pi(0)``, ``g(0)`` and the ICNN's tangent plane into plain layers. The ONNX, C and
TorchScript tests compile those graphs (slow); here each graph is evaluated in float64 by
``_policy_np`` / ``_lyapunov_np``, written from the graphs' documented meaning only, with every
activation's formula and parameters spelt out, and compared with the torch module on random
states. Every option that changes the folding is exercised: each activation with parameters
other than torch's defaults, ``zero_at_origin``, ``input_scale``, ``base_gains``, layers without
bias, the three saturations with an asymmetric box, an operating point ``(x_e, u_e)``, a horizon
``N > 1`` and ``nu > 1``, both ICNN offsets.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import nldpc
from nldpc.export.graph import UnsupportedActivationError, lyapunov_graph, policy_graph
from nldpc.nn.activations import SmoothReLU

F64 = torch.float64
_erf = np.vectorize(math.erf)


def _act(name: str, p: dict, z: np.ndarray) -> np.ndarray:
    if name == "relu":
        return np.maximum(z, 0.0)
    if name == "tanh":
        return np.tanh(z)
    if name == "elu":
        return np.where(z > 0, z, p["alpha"] * np.expm1(np.minimum(z, 0.0)))
    if name == "gelu":
        return 0.5 * z * (1.0 + _erf(z / math.sqrt(2.0)))
    if name == "gelu_tanh":
        return 0.5 * z * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (z + 0.044715 * z ** 3)))
    if name == "softplus":
        b, t = p["beta"], p["threshold"]
        return np.where(b * z > t, z, np.log1p(np.exp(np.minimum(b * z, t))) / b)
    if name == "leaky_relu":
        return np.where(z >= 0, z, p["slope"] * z)
    if name == "smooth_relu":
        d = p["d"]
        return np.where(z <= 0, 0.0, np.where(z < d, z * z / (2 * d), z - d / 2))
    raise AssertionError(name)


def _policy_np(g, x: np.ndarray) -> np.ndarray:
    """u = sat(W_L s(... s(W_0 (x - x_e) + b_0) ...) + b_L + G (x - x_e)) + u_e, shape (m, N, nu)."""
    z = x - g.x_e
    h = z
    p = dict(g.activation.params)
    for W, b in zip(g.weights[:-1], g.biases[:-1], strict=True):
        h = _act(g.activation.name, p, h @ W.T + b)
    v = h @ g.weights[-1].T + g.biases[-1]
    if g.gain is not None:
        v = v + z @ g.gain.T
    v = v.reshape(len(x), g.horizon, g.nu)
    if g.saturation == "clamp":
        v = np.minimum(np.maximum(v, g.u_lower), g.u_upper)
    elif g.saturation == "tanh":
        v = np.where(v >= 0, g.u_upper * np.tanh(v / g.u_upper), g.u_lower * np.tanh(v / g.u_lower))
    return v + g.u_e


def _lyapunov_np(g, x: np.ndarray) -> np.ndarray:
    z = x - g.x_e
    if g.kind == "quadratic":
        return np.einsum("mi,ij,mj->m", z, g.P, z)
    p = dict(g.activation.params)
    h = _act(g.activation.name, p, z @ g.weights[0].T + g.biases[0])
    for i in range(1, len(g.weights)):
        pre = z @ g.weights[i].T + g.biases[i] + h @ g.U[i].T
        h = pre if i == len(g.weights) - 1 else _act(g.activation.name, p, pre)
    out = _act(g.out_activation.name, dict(g.out_activation.params), h[:, 0])
    return out + g.eps * (z * z).sum(-1)


_ACTS = {
    "relu": torch.nn.ReLU(),
    "tanh": torch.nn.Tanh(),
    "elu": torch.nn.ELU(alpha=0.7),
    "gelu": torch.nn.GELU(),
    "gelu_tanh": torch.nn.GELU(approximate="tanh"),
    "softplus": torch.nn.Softplus(beta=2.0, threshold=1.5),
    "leaky_relu": torch.nn.LeakyReLU(negative_slope=0.07),
    "smooth_relu": SmoothReLU(d=0.3),
}


def _policy(act: str, *, zero: bool, scale: bool, gains: bool, bias: bool, saturation: str, seed: int):
    torch.manual_seed(seed)
    nx, nu, N = 3, 2, 2
    kw = {}
    if saturation != "none":
        kw = dict(u_lower=[-0.4, -1.5], u_upper=[0.9, 0.6])
    G = np.random.default_rng(seed).normal(size=(N, nu, nx)) if gains else None
    pol = nldpc.MLPPolicy(nx, nu, N, layers=2, width=5, bias=bias, saturation=saturation, zero_at_origin=zero,
                          base_gains=G, input_scale=[0.5, 2.0, 3.0] if scale else None, **kw).double()
    for i, mod in enumerate(pol.net):
        if not isinstance(mod, torch.nn.Linear):
            pol.net[i] = _ACTS[act]
    with torch.no_grad():
        for prm in pol.net.parameters():
            prm.mul_(3.0)  # pre-activations over several units, so every activation branch is visited
    return pol.eval()


_CASES = [
    (act, zero, scale, gains, bias, sat)
    for act in _ACTS
    for (zero, scale, gains, bias, sat) in [(True, True, True, True, "tanh"), (False, False, False, True, "none"),
                                             (True, False, True, False, "clamp")]
]


@pytest.mark.parametrize(("act", "zero", "scale", "gains", "bias", "sat"), _CASES)
def test_policy_graph_computes_the_policy(act, zero, scale, gains, bias, sat):
    pol = _policy(act, zero=zero, scale=scale, gains=gains, bias=bias, saturation=sat, seed=len(act))
    x_e, u_e = np.array([0.3, -1.0, 2.0]), np.array([0.25, -0.5])
    g = policy_graph(pol, x_e=x_e, u_e=u_e)
    assert g.sizes == [3, 5, 5, 4] and (g.nx, g.nu, g.horizon) == (3, 2, 2)
    assert g.activation.name == act and g.saturation == sat
    x = np.random.default_rng(1).uniform(-3, 3, size=(64, 3)) + x_e
    with torch.no_grad():
        want = pol(torch.as_tensor(x - x_e, dtype=F64)).numpy() + u_e
    got = _policy_np(g, x)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    if zero:  # pi(0) = 0 folded into the last bias: the graph gives u_e at x_e exactly (to rounding)
        np.testing.assert_allclose(_policy_np(g, x_e[None]), u_e[None, None].repeat(2, 1), atol=1e-13)
    if sat != "none":
        assert (got >= g.u_lower + u_e - 1e-15).all() and (got <= g.u_upper + u_e + 1e-15).all()
    else:  # no box to write: the emitters skip the saturation on None
        assert g.u_lower is None and g.u_upper is None


def test_policy_graph_defaults_the_operating_point_to_zero_and_broadcasts_a_scalar():
    pol = _policy("relu", zero=True, scale=False, gains=False, bias=True, saturation="none", seed=3)
    g = policy_graph(pol)
    assert g.x_e.tolist() == [0.0, 0.0, 0.0] and g.u_e.tolist() == [0.0, 0.0]
    g2 = policy_graph(pol, x_e=1.5, u_e=[2.0])
    assert g2.x_e.tolist() == [1.5, 1.5, 1.5] and g2.u_e.tolist() == [2.0, 2.0]
    g3 = policy_graph(pol, x_e=np.array([[1], [2], [3]]), u_e=(4, 5))  # a column of integers: flattened, float64
    assert g3.x_e.tolist() == [1.0, 2.0, 3.0] and g3.x_e.dtype == np.float64 and g3.u_e.dtype == np.float64


def test_graphs_of_float32_modules_are_float64_arrays_holding_the_same_numbers():
    """The emitters write float64 constants: every array is float64, and equal to the float32 weights."""
    torch.manual_seed(4)
    pol = nldpc.MLPPolicy(3, 2, 2, layers=2, width=5, saturation="clamp", u_lower=[-1, -1], u_upper=[1, 2],
                          base_gains=np.ones((2, 2, 3)))
    g = policy_graph(pol, x_e=[1, 0, 0], u_e=[0, 1])
    arrays = [*g.weights, *g.biases, g.gain, g.u_lower, g.u_upper, g.x_e, g.u_e]
    assert all(a.dtype == np.float64 for a in arrays)
    assert np.array_equal(g.weights[1], pol.net[2].weight.detach().double().numpy())
    V = nldpc.ICNNLyapunov(3, layers=2, width=4, offset="tangent")
    gv = lyapunov_graph(V)
    assert all(a.dtype == np.float64 for a in (*gv.weights, *gv.biases, *gv.U[1:], gv.x_e))
    # U = softplus(U_raw) formed in float64 from the stored float32 numbers (as P is), not rounded to float32.
    exact_U = torch.nn.functional.softplus(V.U_raw[0].detach().double()).numpy()
    np.testing.assert_allclose(gv.U[1], exact_U, rtol=1e-15, atol=0)
    gq = lyapunov_graph(nldpc.QuadraticLyapunov(3))
    assert gq.P.dtype == np.float64


@pytest.mark.parametrize(("kw", "msg"), [
    (dict(x_e=[1.0, 2.0]), r"x_e: expected 3 finite numbers, got \[1.0, 2.0\]"),
    (dict(x_e=[0.0, math.nan, 0.0]), r"x_e: expected 3 finite numbers"),
    (dict(u_e=[0.0, 1.0, 2.0]), r"u_e: expected 2 finite numbers, got \[0.0, 1.0, 2.0\]"),
    (dict(u_e=[math.inf, 0.0]), r"u_e: expected 2 finite numbers"),
])
def test_policy_graph_refuses_a_bad_operating_point_by_name(kw, msg):
    pol = _policy("relu", zero=False, scale=False, gains=False, bias=True, saturation="none", seed=0)
    with pytest.raises(ValueError, match=msg):
        policy_graph(pol, **kw)


def test_graphs_refuse_modules_their_description_refuses():
    class Tripled(torch.nn.ReLU):
        def forward(self, x):
            return 3 * super().forward(x)

    pol = _policy("relu", zero=False, scale=False, gains=False, bias=True, saturation="none", seed=0)
    pol.net[1] = Tripled()
    with pytest.raises(UnsupportedActivationError, match=r"cannot export the policy: policy\.net\[1\]: the activation "
                                                         r"'tripled' .*subclasses are refused"):
        policy_graph(pol)
    V = nldpc.ICNNLyapunov(2, layers=2, width=4)
    V.act = Tripled()
    with pytest.raises(UnsupportedActivationError,
                       match=r"cannot export the Lyapunov function: lyapunov\.act: .*'tripled'"):
        lyapunov_graph(V)


@pytest.mark.parametrize("act", ["relu", "smooth_relu", "softplus", "leaky_relu"])
@pytest.mark.parametrize("offset", ["value", "tangent"])
def test_lyapunov_graph_computes_the_icnn(act, offset):
    torch.manual_seed(7)
    V = nldpc.ICNNLyapunov(3, layers=3, width=6, activation_name=act, eps=0.05, smooth_d=0.4, offset=offset).double()
    with torch.no_grad():
        for lin in V.W:
            lin.bias.normal_()  # g(0) and grad g(0) far from zero, so the folding matters
    x_e = np.array([1.0, -2.0, 0.5])
    g = lyapunov_graph(V, x_e=x_e)
    assert g.kind == "icnn" and g.nx == 3 and g.eps == 0.05 and g.U[0] is None
    assert len(g.U) == len(g.weights) == 4  # 3 hidden layers and the output
    # Every array has its layer's shape (a folding that broadcasts g(0) over extra rows would not).
    assert [w.shape for w in g.weights] == [(lin.out_features, 3) for lin in V.W]
    assert [b.shape for b in g.biases] == [(lin.out_features,) for lin in V.W]
    pairs = zip(V.W[:-1], V.W[1:], strict=True)
    assert [u.shape for u in g.U[1:]] == [(lin.out_features, prev.out_features) for prev, lin in pairs]
    assert g.out_activation.name == ("smooth_relu" if act == "smooth_relu" else "relu")
    x = np.random.default_rng(2).uniform(-2, 2, size=(200, 3)) + x_e
    with torch.no_grad():
        want = V(torch.as_tensor(x - x_e, dtype=F64)).numpy()
    got = _lyapunov_np(g, x)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-12)
    assert abs(_lyapunov_np(g, x_e[None])[0]) <= 1e-13  # V(x_e) = 0 after the folding
    if offset == "tangent":  # g minus its tangent plane is >= 0 by convexity: V >= eps |z|^2 everywhere
        assert (got >= 0.05 * ((x - x_e) ** 2).sum(-1) - 1e-12).all()


def test_lyapunov_graph_of_an_icnn_layer_without_bias_reads_a_zero_bias():
    torch.manual_seed(3)
    V = nldpc.ICNNLyapunov(2, layers=2, width=4, offset="tangent").double()
    V.W[1].bias = None  # a layer without bias: the description gives None, the graph zeros
    g = lyapunov_graph(V)
    assert g.biases[1].shape == (4,) and not g.biases[1].any()
    x = np.random.default_rng(1).uniform(-1, 1, size=(50, 2))
    with torch.no_grad():
        want = V(torch.as_tensor(x, dtype=F64)).numpy()
    np.testing.assert_allclose(_lyapunov_np(g, x), want, rtol=1e-11, atol=1e-12)


def test_lyapunov_graph_of_a_quadratic_is_its_matrix():
    torch.manual_seed(0)
    V = nldpc.QuadraticLyapunov(3, eps=0.2)
    with torch.no_grad():
        for p in V.parameters():
            p.normal_()
    g = lyapunov_graph(V, x_e=[0.5, 0.0, -1.0])
    assert g.kind == "quadratic" and g.nx == 3 and g.weights == () and g.biases == () and g.U == ()
    assert g.activation is None and g.out_activation is None and g.eps == 0.0
    x = np.random.default_rng(0).normal(size=(50, 3))
    with torch.no_grad():
        want = V(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(_lyapunov_np(g, x + [0.5, 0.0, -1.0]), want, rtol=1e-5)
    L = V.L.detach().double().numpy()
    np.testing.assert_allclose(g.P, L @ L.T + 0.2 * np.eye(3), rtol=1e-13, atol=1e-14)  # formed in float64
    with pytest.raises(ValueError, match=r"x_e: expected 3 finite numbers, got \[1.0, 2.0\]"):
        lyapunov_graph(V, x_e=[1.0, 2.0])


def test_policy_without_hidden_layers_is_one_affine_layer_named_relu_for_the_emitters():
    """layers = 0: no activation is applied, but the emitters still get a known one to name."""
    torch.manual_seed(5)
    pol = nldpc.MLPPolicy(3, 2, 2, layers=0, zero_at_origin=True, input_scale=[2.0, 1.0, 4.0]).double()
    g = policy_graph(pol)
    assert g.activation.name == "relu" and g.activation.params == () and g.sizes == [3, 4]
    x = np.random.default_rng(0).normal(size=(20, 3))
    with torch.no_grad():
        want = pol(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(_policy_np(g, x), want, rtol=1e-12, atol=1e-12)
