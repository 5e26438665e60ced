"""The policy's tangent at the origin against its LQR base (``objective.Q_tangent``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.run.config import ConfigError, config_from_dict
from nldpc.run.recipe import derive
from nldpc.training.local_lyapunov import policy_jacobian, tangent_penalty
from nldpc.training.loss import nldpc_loss
from test_local_decrease import _lqr_policy
from test_recipe import PROBLEM_ONLY


def _perturbed(seed=0):
    pol, _ = _lqr_policy()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in pol.parameters():
            p.copy_(2.0 * torch.randn(p.shape, generator=g))
        pol.net[0].bias.abs_()  # every hidden unit active at the origin: the residual has a tangent there
    return pol


def _finite_difference_jacobian(pol, nx, h=1e-3):
    cols = []
    for i in range(nx):
        e = torch.zeros(1, nx, dtype=torch.float64)
        e[0, i] = h
        with torch.no_grad():
            cols.append((pol.double().first_action(e) - pol.double().first_action(-e))[0] / (2 * h))
    return torch.stack(cols, 1)


def test_zero_for_the_lqr_law_and_the_relative_frobenius_error_otherwise(di_problem):
    pol, _ = _lqr_policy()  # residual network 0: the policy is the LQR law near 0
    assert float(tangent_penalty(di_problem, pol)) == 0.0
    pol = _perturbed()
    K = pol.base_gains[0].double()
    J_fd = _finite_difference_jacobian(pol, 2)
    J = policy_jacobian(di_problem, pol).double()
    np.testing.assert_allclose(J.detach().numpy(), J_fd.numpy(), atol=1e-6)
    expected = float(((J_fd - K) ** 2).sum() / (K * K).sum())
    assert expected > 1e-3
    assert float(tangent_penalty(di_problem, pol)) == pytest.approx(expected, rel=1e-6)


def test_its_gradient_moves_the_policy_towards_the_lqr_tangent(di_problem):
    pol = _perturbed(1)
    opt = torch.optim.SGD(pol.parameters(), lr=0.05)
    first = float(tangent_penalty(di_problem, pol))
    assert first > 1e-2
    for _ in range(50):
        opt.zero_grad()
        tangent_penalty(di_problem, pol).backward()
        opt.step()
    assert float(tangent_penalty(di_problem, pol)) < 0.1 * first


def test_refused_without_a_base_gain(di_problem):
    pol = nldpc.MLPPolicy(2, 1, 3, layers=1, width=4)
    with pytest.raises(ValueError, match=r"objective\.Q_tangent.*policy\.base = 'lqr'"):
        tangent_penalty(di_problem, pol)
    d = tiny_config_dict(objective={"Q_tangent": 1.0}, policy={"base": "none"})
    with pytest.raises(ConfigError, match=r"objective\.Q_tangent.*policy\.base = 'lqr'.*got 'none'"):
        config_from_dict(d)
    with pytest.raises(ConfigError, match=r"objective\.Q_tangent"):
        config_from_dict(tiny_config_dict(objective={"Q_tangent": -1.0}))


def test_the_loss_adds_q_tangent_times_the_term(di_problem):
    pol = _perturbed(2)
    V = nldpc.QuadraticLyapunov(2)
    x0 = torch.rand(16, 2) * 2 - 1
    off, _ = nldpc_loss(di_problem, pol, V, x0)
    on, _ = nldpc_loss(dataclasses.replace(di_problem, Q_tangent=3.0), pol, V, x0)
    assert float(off.tangent) == 0.0 and float(on.tangent) == pytest.approx(float(tangent_penalty(di_problem, pol)))
    assert float(on.total - off.total) == pytest.approx(3.0 * float(on.tangent), rel=1e-5)


def test_the_recipe_prices_it_as_ten_average_steps():
    d = derive(config_from_dict(PROBLEM_ONLY))
    # Q_V is the average step c0 / T (both rounded to 3 digits from the same c0 / T)
    assert d.values["objective.Q_tangent"] == pytest.approx(10 * d.values["objective.Q_V"], rel=5e-3)
    assert d.values["objective.Q_V"] > 0
    given_none = {**PROBLEM_ONLY, "policy": {"base": "none"}}
    assert derive(config_from_dict(given_none)).values["objective.Q_tangent"] == 0.0


def test_model_selection_prices_the_tangent_with_its_weight(di_problem):
    from nldpc.training.multipliers import DualAscent

    dev = {"objective": 1.0, "lyapunov": 0.0, "state": 0.0, "input": 0.0, "terminal": 0.0, "local": 0.0}
    m = DualAscent(dataclasses.replace(di_problem, Q_tangent=3.0), rate=0.1, max_factor=10.0)
    assert m.score({**dev, "tangent": 0.5}) - m.score({**dev, "tangent": 0.0}) == pytest.approx(1.5)


def test_an_override_of_q_tangent_leaves_policy_base_to_the_recipe():
    # Bug: with_overrides validated as if every key had been given, so the check refused a base
    # the recipe had not derived yet ('none' before derivation, 'lqr' after).
    from nldpc.run.config import with_overrides
    from nldpc.run.recipe import derive_config

    cfg = with_overrides(config_from_dict(PROBLEM_ONLY), objective={"Q_tangent": 2.5})
    assert "objective.Q_tangent" in cfg.given and "policy.base" not in cfg.given
    done = derive_config(cfg)
    assert done.objective.Q_tangent == 2.5 and done.policy.base == "lqr"
    given_none = with_overrides(config_from_dict({**PROBLEM_ONLY, "policy": {"base": "none"}}), training={"epochs": 3})
    with pytest.raises(ConfigError, match=r"overrides: objective\.Q_tangent"):
        with_overrides(given_none, objective={"Q_tangent": 1.0})
