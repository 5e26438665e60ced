"""States for the V-only phase beyond the training distribution: drawn, filtered, validated."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import nldpc
from conftest import DI_A, DI_B, tiny_config_dict
from nldpc.training.lyapunov_states import converging_states, near_origin_states


def _lqr_policy(problem):
    A, B = np.array(DI_A), np.array(DI_B)
    K, _ = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    torch.manual_seed(0)
    pol = nldpc.MLPPolicy(2, 1, 3, layers=1, width=4, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=nldpc.MLPPolicy.predictive_gains(A, B, K, 3))
    with torch.no_grad():
        for p in pol.parameters():
            p.zero_()  # residual 0: the clipped LQR law
    return pol


def test_converging_states_are_exactly_those_the_closed_loop_brings_home(di_problem):
    pol = _lqr_policy(di_problem)
    kept = converging_states(di_problem, pol, region=10.0, count=2000, steps=60, seed=1)
    # Only part of |x_i| <= 10 is stabilizable with |u| <= 1 (about a quarter): some kept, many not.
    assert 50 < kept.shape[0] < 1500 and kept.shape[1] == 2
    traj = nldpc.closed_loop(di_problem.plant, pol, kept, 60)
    assert (traj.x.abs() <= 10).all() and (traj.x[:, -1].norm(dim=-1) < 0.01).all()
    # Deterministic in the seed, and inside the sampling box.
    again = converging_states(di_problem, pol, region=10.0, count=2000, steps=60, seed=1)
    assert torch.equal(kept, again)
    small = converging_states(di_problem, pol, region=0.5, count=200, steps=60, seed=2)
    assert small.shape[0] == 200 and (small.abs() <= 0.5).all()  # near the origin every state converges


def test_converging_states_rejects_bad_arguments(di_problem):
    pol = _lqr_policy(di_problem)
    with pytest.raises(ValueError, match="region > 0"):
        converging_states(di_problem, pol, region=0.0, count=10, steps=5, seed=0)


def test_refinement_region_is_validated_before_training():
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_samples"):
        nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_epochs": 5, "lyapunov_region": 4.0}))
    # Unused without the V-only phase (e.g. a config whose phase is switched off by an override).
    nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_region": 4.0}))
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_region: expected a number >= 0"):
        nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_region": -1.0}))


def test_run_with_a_refinement_region_records_the_extra_states(tmp_path):
    cfg = nldpc.config_from_dict(tiny_config_dict(training={
        "lyapunov_epochs": 3, "lyapunov_steps": 20, "lyapunov_region": 6.0, "lyapunov_samples": 200}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    extra = run.info["training"]["lyapunov_extra_states"]
    assert 0 < extra <= 200


def test_converging_states_of_a_float64_policy(di_problem):
    """A policy trained in float64 (``torch.set_default_dtype``) gets float64 states: the draw
    used to be rounded to float32 whatever the policy, and its rollout then failed (dtype mismatch)."""
    pol = _lqr_policy(di_problem).double()
    plant = nldpc.LinearPlant(DI_A, DI_B).double()
    problem = dataclasses.replace(di_problem, plant=plant)
    kept = converging_states(problem, pol, region=10.0, count=500, steps=60, seed=1)
    assert kept.dtype == torch.float64 and 0 < kept.shape[0] < 500
    single = converging_states(di_problem, _lqr_policy(di_problem), region=10.0, count=500, steps=60, seed=1)
    assert single.dtype == torch.float32 and torch.equal(single, kept.float())  # the same draw, the same verdicts


def test_near_origin_states_span_every_direction_and_the_decades(di_problem):
    pol = _lqr_policy(di_problem)
    scale = torch.tensor([4.0, 1.0])
    x = near_origin_states(di_problem, pol, scale=scale, count=3000, steps=60, seed=3).double()
    assert x.shape[0] == 3000  # this close to the origin the clipped LQR law brings every state home
    r = (x / scale).norm(dim=1)
    assert float(r.min()) >= 10 ** -2.5 * (1 - 1e-6) and float(r.max()) <= 1 + 1e-6
    # log-uniform: about a fifth of the states in each half decade
    counts = torch.histc(torch.log10(r), bins=5, min=-2.5, max=0.0)
    assert bool((counts > 450).all()), counts
    angle = torch.atan2(x[:, 1] / scale[1], x[:, 0] / scale[0])
    assert bool((torch.histc(angle, bins=8, min=-np.pi, max=np.pi) > 250).all())  # every direction
    assert torch.equal(near_origin_states(di_problem, pol, scale=scale, count=3000, steps=60, seed=3).double(), x)
    with pytest.raises(ValueError, match="near_origin_states"):
        near_origin_states(di_problem, pol, scale=torch.tensor([1.0, 0.0]), count=10, steps=5, seed=0)
    # Only converging states are kept: a scale reaching beyond the stabilizable set drops some.
    far = near_origin_states(di_problem, pol, scale=torch.tensor([10.0, 10.0]), count=2000, steps=60, seed=4)
    assert 0 < far.shape[0] < 2000
    traj = nldpc.closed_loop(di_problem.plant, pol, far, 60)
    assert (traj.x.abs() <= 10).all() and (traj.x[:, -1].norm(dim=-1) < 0.01).all()


def test_run_with_near_origin_states_records_them(tmp_path):
    cfg = nldpc.config_from_dict(tiny_config_dict(training={
        "lyapunov_epochs": 3, "lyapunov_steps": 20, "lyapunov_near_origin": 100}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    assert run.info["training"]["lyapunov_near_origin_states"] == 100
    assert "lyapunov_extra_states" not in run.info["training"]
    from nldpc.run.experiment import lyapunov_training_states

    tr, dv = lyapunov_training_states(nldpc.load(tmp_path / "run"))
    assert (tr.shape[0], dv.shape[0]) == (64 + 50, 32 + 50)
