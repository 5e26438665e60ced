"""The Lyapunov candidates: V(0) = 0, positive definiteness, convexity, U_i >= 0."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import nldpc
from nldpc.nn.activations import SmoothReLU

CASES = [("relu", "value"), ("relu", "tangent"), ("smooth_relu", "value"), ("smooth_relu", "tangent"),
         ("softplus", "value")]


@pytest.mark.parametrize(("act", "offset"), CASES)
def test_icnn_is_positive_definite_and_zero_at_origin(act, offset):
    torch.manual_seed(1)
    V = nldpc.ICNNLyapunov(3, layers=3, width=16, activation_name=act, eps=1e-3, offset=offset)
    assert V(torch.zeros(1, 3)).item() == pytest.approx(0.0, abs=1e-7)
    x = torch.randn(4000, 3) * torch.logspace(-3, 1, 4000)[:, None]
    v = V(x)
    assert v.shape == (4000,)
    # The eps ||x||^2 term is a lower bound by construction.
    assert torch.all(v >= 1e-3 * (x * x).sum(1) * (1 - 1e-4))
    assert torch.all(v > 0)


@pytest.mark.parametrize(("act", "offset"), CASES)
def test_icnn_is_convex(act, offset):
    torch.manual_seed(2)
    V = nldpc.ICNNLyapunov(2, layers=4, width=12, activation_name=act, offset=offset).double()
    a, b = torch.randn(5000, 2, dtype=torch.float64) * 3, torch.randn(5000, 2, dtype=torch.float64) * 3
    t = torch.rand(5000, 1, dtype=torch.float64)
    lhs = V(t * a + (1 - t) * b)
    rhs = t[:, 0] * V(a) + (1 - t[:, 0]) * V(b)
    assert torch.all(lhs <= rhs + 1e-9)


def test_icnn_weights_nonnegative_for_any_parameters():
    V = nldpc.ICNNLyapunov(2, layers=3, width=5)
    with torch.no_grad():
        for p in V.U_raw:
            p.copy_(torch.randn_like(p) * 10)
    assert all((V.U(i) >= 0).all() for i in range(len(V.U_raw)))


def test_tangent_offset_makes_origin_the_minimum_of_the_learned_part():
    torch.manual_seed(4)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, activation_name="smooth_relu", offset="tangent").double()
    x = torch.randn(2000, 2, dtype=torch.float64)
    assert torch.all(V.centered(x) >= -1e-12)
    # With the paper's offset the learned part is negative somewhere for a generic network.
    W = nldpc.ICNNLyapunov(2, layers=2, width=8, activation_name="smooth_relu", offset="value").double()
    W.load_state_dict(V.state_dict())
    assert (W.centered(x) < -1e-6).any()


def test_icnn_rejects_nonconvex_activation():
    with pytest.raises(ValueError, match="convex non-decreasing"):
        nldpc.ICNNLyapunov(2, activation_name="tanh")


def test_smooth_relu_is_c1():
    f = SmoothReLU(0.5)
    z = torch.tensor([-1.0, 0.0, 0.25, 0.5, 2.0], dtype=torch.float64, requires_grad=True)
    y = f(z)
    assert torch.allclose(y, torch.tensor([0.0, 0.0, 0.0625, 0.25, 1.75], dtype=torch.float64))
    (g,) = torch.autograd.grad(y.sum(), z)
    assert torch.allclose(g, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0], dtype=torch.float64))


def test_quadratic_lyapunov():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    V = nldpc.QuadraticLyapunov(2, P=P)
    x = torch.tensor([[1.0, -1.0], [0.0, 0.0]])
    assert torch.allclose(V(x), torch.tensor([2.0, 0.0]))
    with pytest.raises(ValueError, match="positive definite"):
        nldpc.QuadraticLyapunov(2, P=-P)
    learned = nldpc.QuadraticLyapunov(3)
    assert torch.linalg.eigvalsh(learned.P.detach()).min() > 0


def test_init_scale_starts_the_kinks_inside_a_small_region():
    """On a region of maglev's size (|x_1| <= 0.003, |x_2| <= 0.05) the default draw puts the
    first layer's kinks at |x| ~ 1, outside it; drawn for that scale, most of them cross it
    (a unit's kink W x + b = 0 meets the box iff |b| < sum_j |W_j| s_j)."""
    s = torch.tensor([0.003, 0.05])
    torch.manual_seed(3)
    plain = nldpc.ICNNLyapunov(2, layers=4, width=32, offset="tangent")
    torch.manual_seed(3)
    scaled = nldpc.ICNNLyapunov(2, layers=4, width=32, offset="tangent", init_scale=s.tolist())
    for a, b in zip(plain.W, scaled.W, strict=True):  # the same draw, the weights of x divided by the scale
        assert torch.allclose(b.weight, a.weight / s[None, :]) and torch.equal(a.bias, b.bias)

    def crossing(V):
        lin = V.W[0]
        return float((lin.bias.abs() < (lin.weight.abs() * s).sum(1)).float().mean())

    assert crossing(plain) < 0.1 and crossing(scaled) > 0.5, (crossing(plain), crossing(scaled))
    nldpc.describe_lyapunov(scaled)  # an ordinary ICNN for the verifier and the exporters
    with pytest.raises(ValueError, match="lyapunov.init_scale"):
        nldpc.ICNNLyapunov(2, init_scale=[1.0, 0.0])
    with pytest.raises(ValueError, match="lyapunov.init_scale"):
        nldpc.ICNNLyapunov(2, init_scale=[1.0])


def test_config_init_scale_region_scales_the_draw_by_the_region():
    from conftest import tiny_config_dict
    from nldpc.run.build import build_lyapunov, build_problem

    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "icnn", "init_scale": "region"}))
    problem = build_problem(cfg)
    torch.manual_seed(0)
    V = build_lyapunov(cfg, problem)
    torch.manual_seed(0)
    ref = build_lyapunov(dataclasses.replace(cfg, lyapunov=dataclasses.replace(cfg.lyapunov, init_scale="none")),
                         problem)
    half = torch.maximum(torch.as_tensor(problem.initial_states.low).abs(),
                         torch.as_tensor(problem.initial_states.high).abs())
    assert torch.allclose(V.W[0].weight, ref.W[0].weight / half[None, :].to(ref.W[0].weight))
    with pytest.raises(nldpc.ConfigError, match="lyapunov.init_scale"):
        nldpc.config_from_dict(tiny_config_dict(lyapunov={"init_scale": "box"}))


@pytest.mark.parametrize("offset", ["tangent", "value"])
def test_icnn_on_an_empty_batch(offset):
    """Bug: the tangent offset read V's gradient at 0 from ``x[:1]``, which an empty batch lacks."""
    V = nldpc.ICNNLyapunov(3, layers=2, width=4, offset=offset, quadratic_rank=1)
    v = V(torch.zeros(0, 3))
    assert v.shape == (0,)
