"""A dead zone of the residual at the origin (``policy.dead_zone``): a constraint on the weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.run.config import ConfigError, config_from_dict

F64 = torch.float64


def _policy(dz=0.05, seed=0):
    torch.manual_seed(seed)
    gains = np.random.default_rng(seed).normal(size=(3, 1, 2))
    return nldpc.MLPPolicy(2, 1, 3, layers=2, width=16, saturation="clamp", u_lower=[-9.0], u_upper=[9.0],
                           zero_at_origin=True, base_gains=gains, input_scale=[2.0, 0.5], dead_zone=dz)


def test_the_policy_is_its_base_law_on_a_neighbourhood_of_the_origin():
    pol = _policy()
    b0 = pol.net[0].bias
    assert bool((b0 <= -0.05).all()) and bool((b0 == -0.05).any())  # the positive ones were clamped
    pol = pol.double()
    W0 = pol.net[0].weight / pol.input_scale  # w_i' x / s
    radius = 0.05 / float(W0.abs().sum(1).max())  # every unit off on |x|_inf < radius
    x = (2 * torch.rand(500, 2, dtype=F64) - 1) * 0.999 * radius
    base = (x @ pol.base_gains.reshape(3, 2).T).reshape(500, 3, 1)
    with torch.no_grad():
        assert float((pol(x) - base).abs().max()) == 0.0  # the residual is exactly 0 there
        far = torch.tensor([[3.0, -1.0], [-2.0, 4.0]], dtype=F64)
        assert float((pol(far) - (far @ pol.base_gains.reshape(3, 2).T).reshape(2, 3, 1)).abs().max()) > 1e-3
    J = torch.autograd.functional.jacobian(lambda z: pol.raw(z).reshape(-1), torch.zeros(1, 2, dtype=F64))
    np.testing.assert_array_equal(J.reshape(3, 2).numpy(), pol.base_gains.reshape(3, 2).numpy())


def test_training_keeps_the_biases_in_the_set(tmp_path):
    cfg = config_from_dict(tiny_config_dict(policy={"dead_zone": 0.1, "width": 8}, training={"epochs": 4}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    b0 = run.policy.net[0].bias.detach()
    assert bool((b0 <= -0.1).all())
    assert bool((b0 == -0.1).any())  # some step pushed one up to the bound and was projected back
    off = config_from_dict(tiny_config_dict(training={"epochs": 4}))  # (the option changes the run)
    other = nldpc.train_run(off, tmp_path / "off", progress=False)
    assert bool((other.policy.net[0].bias.detach() > 0).any())


def test_refused_where_it_does_not_hold():
    with pytest.raises(ValueError, match=r"policy\.dead_zone: needs a ReLU network.*'tanh'"):
        nldpc.MLPPolicy(2, 1, 3, activation_name="tanh", dead_zone=0.1)
    with pytest.raises(ValueError, match=r"policy\.dead_zone: needs a ReLU network.*bias = False"):
        nldpc.MLPPolicy(2, 1, 3, bias=False, dead_zone=0.1)
    with pytest.raises(ValueError, match=r"policy\.dead_zone: expected a finite number >= 0, got -0\.1"):
        nldpc.MLPPolicy(2, 1, 3, dead_zone=-0.1)
    with pytest.raises(ConfigError, match=r"policy\.dead_zone"):
        config_from_dict(tiny_config_dict(policy={"dead_zone": -1.0}))
    with pytest.raises(ConfigError, match=r"policy\.dead_zone: needs a ReLU network.*'tanh'"):
        config_from_dict(tiny_config_dict(policy={"dead_zone": 0.1, "activation": "tanh"}))
