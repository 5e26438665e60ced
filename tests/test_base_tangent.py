"""The base law's tangent at the origin by construction (``policy.base_tangent``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.certificates.bounds import LinBounds
from nldpc.certificates.networks import PolicyModel, UnsupportedModelError, origin_tangent_enclosure
from nldpc.nn.policy import describe_policy
from nldpc.rollout import closed_loop_jacobian
from nldpc.run.config import ConfigError, config_from_dict
from nldpc.run.recipe import derive
from nldpc.training.local_lyapunov import tangent_penalty
from test_exact_networks import _contains, _fr, _make_policy, _points, _policy_exact
from test_recipe import DI_A, DI_B, PROBLEM_ONLY

F64 = torch.float64


def _policy(act="relu", seed=0, *, kink=False, dtype=F64):
    torch.manual_seed(seed)
    gains = np.random.default_rng(seed).normal(size=(3, 2, 4))
    pol = nldpc.MLPPolicy(4, 2, 3, layers=3, width=8, activation_name=act, saturation="clamp", u_lower=[-5, -5],
                          u_upper=[5, 5], zero_at_origin=True, base_gains=gains, input_scale=[1.0, 2.0, 0.5, 4.0],
                          base_tangent=True)
    if kink:
        with torch.no_grad():  # two first-layer units exactly at their kink at the origin
            pol.net[0].bias[:2] = 0.0
    return pol.to(dtype).eval(), gains


@pytest.mark.parametrize("act", ["relu", "leaky_relu"])
def test_the_jacobian_at_the_origin_is_the_base_law_in_every_predicted_step(act):
    pol, gains = _policy(act)
    J = torch.autograd.functional.jacobian(lambda x: pol(x).reshape(-1), torch.zeros(1, 4, dtype=F64))
    base = pol.base_gains.reshape(6, 4).numpy()  # (the gains as stored: float32 numbers)
    np.testing.assert_allclose(J.reshape(6, 4).numpy(), base, rtol=0, atol=1e-12)
    assert float(pol(torch.zeros(1, 4, dtype=F64)).abs().max()) == 0.0  # pi(0) = 0 stays exact
    off = nldpc.MLPPolicy(4, 2, 3, layers=3, width=8, activation_name=act, saturation="clamp", u_lower=[-5, -5],
                          u_upper=[5, 5], zero_at_origin=True, base_gains=gains,
                          input_scale=[1.0, 2.0, 0.5, 4.0]).double()
    off.load_state_dict(pol.state_dict())
    J_off = torch.autograd.functional.jacobian(lambda x: off(x).reshape(-1), torch.zeros(1, 4, dtype=F64))
    assert float(np.abs(J_off.reshape(6, 4).numpy() - base).max()) > 0.01  # (it was not)
    x = torch.randn(50, 4, dtype=F64)  # the same network: the two differ by a linear map only
    with torch.no_grad():
        tangent = pol.tangent_at_origin() / pol.input_scale
        np.testing.assert_allclose((off.raw(x) - pol.raw(x)).reshape(50, 6).numpy(), (x @ tangent.T).numpy(),
                                   atol=1e-12)


def test_float32_training_policy_and_the_closed_loop_linearization(di_problem):
    torch.manual_seed(1)
    A, B = np.array(DI_A), np.array(DI_B)
    K, _ = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 3, layers=2, width=6, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=nldpc.MLPPolicy.predictive_gains(A, B, K, 3),
                          base_tangent=True)
    with torch.no_grad():
        for p in pol.parameters():
            p.mul_(4.0)
    np.testing.assert_allclose(closed_loop_jacobian(di_problem, pol), A + B @ K, atol=1e-5)
    assert float(tangent_penalty(di_problem, pol)) < 1e-10
    opt = torch.optim.SGD(pol.parameters(), lr=1e-2)  # gradients flow through the tangent's weights
    x = torch.rand(64, 2) * 4 - 2
    pol.first_action(x).square().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in pol.parameters())
    opt.step()
    np.testing.assert_allclose(closed_loop_jacobian(di_problem, pol), A + B @ K, atol=1e-5)


def test_the_description_and_the_verifier_read_it():
    pol, _ = _policy("leaky_relu", 2)
    d = describe_policy(pol)
    assert d.base_tangent
    x = torch.randn(200, 4, dtype=F64) * 2
    with torch.no_grad():
        np.testing.assert_allclose(d(x).numpy(), pol(x).numpy(), rtol=0, atol=1e-12)
    model = PolicyModel.from_module(pol)
    assert model.K_rad is not None and float(model.K_rad.max()) < 1e-12
    J = (pol.tangent_at_origin() / pol.input_scale)[:2]
    np.testing.assert_allclose(model.K.numpy(), (pol.base_gains[0] - J).detach().numpy(), atol=1e-12)


@pytest.mark.parametrize("act", ["relu", "leaky_relu"])
def test_a_unit_at_its_kink_takes_the_left_slope_and_the_enclosure_holds_both(act):
    pol, _ = _policy(act, 3, kink=True)
    with torch.no_grad():
        runtime = pol.tangent_at_origin()
        pol.net[0].bias[:2] = 1e-30  # the other one-sided tangent: those two units on
        right = pol.tangent_at_origin()
        pol.net[0].bias[:2] = 0.0
    assert float((right - runtime).abs().max()) > 1e-3  # the kink matters
    ad = torch.autograd.functional.jacobian(lambda z: pol.net(z)[0], torch.zeros(1, 4, dtype=F64))
    np.testing.assert_allclose(runtime.numpy(), ad.reshape(6, 4).numpy(), atol=1e-12)  # autograd's convention
    model = PolicyModel.from_module(pol)
    Jc, Jr = origin_tangent_enclosure(model.layers, model.first_rad, model.act, 4)
    s = pol.input_scale
    for tangent in (runtime, right):
        t = (tangent / s)[:2]
        assert bool(((t >= Jc - Jr) & (t <= Jc + Jr)).all())


@pytest.mark.parametrize("case", [("relu", "clamp"), ("leaky_relu", "none")])
def test_bands_contain_the_exact_action_with_units_at_their_kink(case):
    # the exact-arithmetic oracle of tests/test_exact_networks.py, on a policy whose first layer has a
    # unit exactly at its kink at the origin (its tangent takes the left slope)
    pol = _make_policy(*case, 7, base_tangent=True)
    with torch.no_grad():
        pol.net[0].bias[1] = 0.0
    model = PolicyModel.from_module(pol)
    centre = torch.tensor([[0.0, 0.0], [0.4, -0.3], [1e-3, -2e-3]], dtype=F64)
    radius = torch.tensor([[0.2, 0.1], [0.1, 0.3], [1e-3, 1e-3]], dtype=F64)
    xb = LinBounds.cells(centre, radius)
    raw, u = model.bounds(xb)
    for m in range(xb.M):
        for s in _points(2, xb.M, m):
            x = [_fr(centre[m, j]) + _fr(radius[m, j]) * s[j] for j in range(2)]
            _, e_raw, e_u = _policy_exact(pol, x)
            _contains(raw, 0, m, s, e_raw[0])
            _contains(u, 0, m, s, e_u[0])


def test_refused_where_it_is_not_defined():
    with pytest.raises(ValueError, match=r"policy\.base_tangent: needs zero_at_origin"):
        nldpc.MLPPolicy(2, 1, 3, base_tangent=True)
    with pytest.raises(ValueError, match=r"policy\.base_tangent: needs a piecewise-linear activation.*'tanh'"):
        nldpc.MLPPolicy(2, 1, 3, activation_name="tanh", zero_at_origin=True, base_tangent=True)
    with pytest.raises(ConfigError, match=r"policy\.base_tangent: needs policy\.zero_at_origin"):
        config_from_dict(tiny_config_dict(policy={"base_tangent": True, "zero_at_origin": False}))
    with pytest.raises(ConfigError, match=r"policy\.base_tangent: needs a piecewise-linear.*got 'tanh'"):
        config_from_dict(tiny_config_dict(policy={"base_tangent": True, "zero_at_origin": True,
                                                  "activation": "tanh"}))
    pol = nldpc.MLPPolicy(2, 1, 3, activation_name="tanh", zero_at_origin=True).double()
    pol.base_tangent = True  # set behind the constructor's back: the verifier still refuses it
    with pytest.raises(UnsupportedModelError, match=r"base_tangent.*ReLU and leaky-ReLU"):
        PolicyModel.from_module(pol)


def test_the_recipe_leaves_it_off_and_prices_the_tangent_instead():
    # (measured: with it the wide regions broke, RESULTS.md "Problem suite"; the option stays)
    v = derive(config_from_dict(PROBLEM_ONLY)).values
    assert "policy.base_tangent" not in v and v["objective.Q_tangent"] > 0
    done = nldpc.run.recipe.derive_config(config_from_dict(PROBLEM_ONLY))
    assert done.policy.base_tangent is False and done.policy.dead_zone == 0.0


def test_the_local_closures_see_the_lqr_loop_at_the_origin():
    # the closures that read the policy's layers and gain directly (certificates/local.py's exactly
    # linear box, local_nonlinear's Jacobian enclosure) must charge the subtracted tangent: at the
    # origin's activation pattern the policy's Jacobian is the base gain, exactly
    from nldpc.certificates.local import _closed_loop_matrix, _linear_box
    from nldpc.certificates.local_nonlinear import policy_jacobian
    from nldpc.certificates.networks import closed_loop_model

    torch.manual_seed(4)
    A, B = np.array(DI_A), np.array(DI_B)
    K, _ = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 3, layers=2, width=6, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=nldpc.MLPPolicy.predictive_gains(A, B, K, 3),
                          input_scale=[4.0, 4.0], base_tangent=True)
    with torch.no_grad():
        for p in pol.parameters():
            p.mul_(3.0)
    k32 = pol.base_gains[0].double()
    cl = closed_loop_model(nldpc.LinearPlant(DI_A, DI_B), pol)
    ok, masks = _linear_box(cl, 1e-4)
    assert ok
    Mc, Mr = _closed_loop_matrix(cl, masks)
    exact = cl.A + cl.B @ k32
    assert bool(((Mc - Mr <= exact) & (exact <= Mc + Mr)).all()) and float(Mr.max()) < 1e-6
    Jl, Jh, _, _ = policy_jacobian(cl.policy, 1e-4)
    assert bool(((Jl <= k32) & (k32 <= Jh)).all()) and float((Jh - Jl).max()) < 1e-9
    # (the network's own tangent is far from 0: a closure that forgot K - J_net(0) / s would miss K)
    assert float((cl.policy.K - k32).abs().max()) > 1e-3


def test_a_unit_beside_its_kink_gets_both_slopes_a_float32_evaluation_could_pick():
    # a second-layer unit whose exact pre-activation at 0 is 1e-9 of its size above its kink: float64
    # puts it on, float32's rounding (~1e-7) could put it off, and the tangent would then differ by
    # that unit's whole contribution; the enclosure must hold both
    pol, _ = _policy("relu", 5)
    with torch.no_grad():
        a1 = torch.relu(pol.net[0].bias)
        W2, b2 = pol.net[2].weight, pol.net[2].bias
        for j in range(W2.shape[0]):  # the first unit whose side matters
            keep, size = float(b2[j]), float(W2[j].abs() @ a1)
            b2[j] = -(W2[j] @ a1) + 1e-9 * size
            on = pol.tangent_at_origin()
            b2[j] -= 2e-9 * size
            off = pol.tangent_at_origin()
            b2[j] += 2e-9 * size
            if float((on - off).abs().max()) > 1e-3:
                break
            b2[j] = keep
    assert float((on - off).abs().max()) > 1e-3
    model = PolicyModel.from_module(pol)
    Jc, Jr = origin_tangent_enclosure(model.layers, model.first_rad, model.act, 4)
    for tangent in (on, off):
        t = (tangent / pol.input_scale)[:2]
        assert bool(((t >= Jc - Jr) & (t <= Jc + Jr)).all())
