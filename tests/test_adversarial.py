"""The V phase's search for states where V fails to decrease (``training.lyapunov_adversarial``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

import nldpc
from conftest import DI_A, DI_B
from nldpc.training.adversarial import decrease_adversaries


def _policy():
    K, _ = nldpc.lqr_gain(np.array(DI_A), np.array(DI_B), 5 * np.eye(2), 0.5 * np.eye(1))
    torch.manual_seed(0)
    return nldpc.MLPPolicy(2, 1, 3, layers=2, width=8, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                           zero_at_origin=True, base_gains=np.repeat(np.asarray(K).reshape(1, 1, 2), 3, 0))


@pytest.fixture
def rel_problem(di_problem):
    return replace(di_problem, decrease_penalty="relative", decrease_ball=0.01, decrease_rate=0.02)


def test_adversaries_violate_the_training_condition(rel_problem):
    policy = _policy()
    torch.manual_seed(1)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, offset="tangent")  # untrained: fails in many places
    starts = 6 * torch.rand(300, 2) - 3
    x = decrease_adversaries(rel_problem, policy, V, starts, scale=torch.tensor([3.0, 3.0]))
    assert x.shape[0] > 0
    with torch.no_grad():
        v, vf = V(x), V(rel_problem.plant.step(x, policy.first_action(x)))
    assert bool((vf > 0.98 * v).all())  # every one found violates the 2 % decrease, evaluated again
    assert bool((x.norm(dim=-1) >= 0.01).all())
    assert bool(rel_problem.state_set.contains(x, tol=0.0).all())
    # The ascent finds more violators than its starts hold.
    with torch.no_grad():
        at_start = (V(rel_problem.plant.step(starts, policy.first_action(starts))) > 0.98 * V(starts)).sum()
    assert x.shape[0] > int(at_start)


def test_the_phase_adds_converging_trajectories_and_refuses_resume(rel_problem):
    policy = _policy()
    gen = torch.Generator().manual_seed(1)
    X, Xdev = 6 * torch.rand(40, 2, generator=gen) - 3, 6 * torch.rand(10, 2, generator=gen) - 3
    torch.manual_seed(2)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, offset="tangent")
    r = nldpc.refine_lyapunov(rel_problem, policy, V, X, Xdev, epochs=10, lr=1e-2, steps=15, progress=False,
                              adversarial=64)
    added = [h.train["added_states"] for h in r.history]
    assert added[0] == 0 and added[-1] > 0 and added == sorted(added)
    assert r.best_epoch >= 8  # chosen after the last round (epoch 8 of 10), on the larger dev set
    with pytest.raises(ValueError, match="lyapunov_adversarial"):
        nldpc.refine_lyapunov(rel_problem, policy, V, X, Xdev, epochs=10, start_epoch=3, progress=False,
                              adversarial=64)
    with pytest.raises(ValueError, match="lyapunov_adversarial"):
        nldpc.refine_lyapunov(rel_problem, policy, V, X, Xdev, epochs=1, progress=False, adversarial=-1)
    with pytest.raises(ValueError, match="lyapunov_adversarial.*distributed"):  # checked before the group is used
        nldpc.refine_lyapunov(rel_problem, policy, V, X, Xdev, epochs=1, progress=False, adversarial=8,
                              group=object())


def test_config_refuses_a_negative_search():
    cfg = nldpc.load_config(nldpc.default_config_path("double_integrator"))
    from nldpc.run.config import with_overrides

    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_adversarial"):
        with_overrides(cfg, training={"lyapunov_adversarial": -3})
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_lr_schedule"):
        with_overrides(cfg, training={"lyapunov_lr_schedule": "step"})
