"""The local Lyapunov term at the equilibrium (``objective.Q_local``, :mod:`nldpc.training.local_lyapunov`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.run.config import config_to_toml
from nldpc.training.local_lyapunov import (
    closed_loop_matrix,
    feasible_start,
    local_excess,
    local_form,
    local_lyapunov_penalty,
)
from test_local_decrease import _lqr_policy


def _problem(di_problem, **kw):
    return dataclasses.replace(di_problem, decrease_penalty="relative", **kw)


def test_term_matches_the_generalized_eigenvalue_of_a_known_p_and_k(di_problem):
    pol, M_expected = _lqr_policy()
    M = closed_loop_matrix(di_problem, pol)
    np.testing.assert_allclose(M.detach().numpy(), M_expected, atol=1e-6)  # A + B K, K stored in float32
    P = np.array([[1.0, 0.3], [0.3, 400.0]])
    V = nldpc.QuadraticLyapunov(2, P=P)
    # Independent: the largest generalized eigenvalue of (M'PM - P, P), and the unnormalized LMI.
    gen = scipy.linalg.eigh(M_expected.T @ P @ M_expected - P, P, eigvals_only=True).max()
    assert gen > 0  # this P grows along M near the origin
    e = float(local_excess(torch.as_tensor(M_expected), torch.as_tensor(P)))
    assert e == pytest.approx(gen, rel=1e-9)
    for margin in (0.0, 0.05):
        got = float(local_lyapunov_penalty(di_problem, pol, V, margin=margin))
        assert got == pytest.approx(max(gen + margin, 0.0), rel=1e-5)
    check = nldpc.local_lyapunov_check(di_problem, pol, V)
    S = M_expected.T @ P @ M_expected - P
    assert check.lambda_max == pytest.approx(np.linalg.eigvalsh(S).max(), rel=1e-5)
    assert check.spectral_radius == pytest.approx(np.abs(np.linalg.eigvals(M_expected)).max(), rel=1e-6)
    # A P the closed loop contracts (its own Lyapunov P): no penalty once the margin is met.
    Pc = scipy.linalg.solve_discrete_lyapunov(M_expected.T, np.eye(2))
    assert float(local_lyapunov_penalty(di_problem, pol, nldpc.QuadraticLyapunov(2, P=Pc), margin=0.05)) == 0.0


def test_icnn_local_form_is_half_its_hessian_at_the_origin():
    torch.manual_seed(0)
    V = nldpc.ICNNLyapunov(3, layers=2, width=6, activation_name="softplus", offset="tangent").double()
    P = local_form(V).detach().numpy()
    h, E = 1e-4, np.eye(3)

    def v(x):
        return float(V(torch.as_tensor(x, dtype=torch.float64)[None])[0].detach())

    fd = np.array([[(v(h * (E[i] + E[j])) - v(h * E[i]) - v(h * E[j]) + v(0 * E[0])) / (2 * h * h)
                    for j in range(3)] for i in range(3)])
    np.testing.assert_allclose(P, fd, rtol=1e-4, atol=1e-6)
    assert np.linalg.eigvalsh(P).min() >= V.eps * (1 - 1e-9)
    # A ReLU ICNN is eps |x|^2 near the origin whatever its weights (piecewise-linear g).
    R = nldpc.ICNNLyapunov(3, layers=2, width=6, offset="tangent").double()
    np.testing.assert_allclose(local_form(R).detach().numpy(), R.eps * np.eye(3), atol=1e-15)
    with pytest.raises(ValueError, match="offset = 'tangent'"):
        local_form(nldpc.ICNNLyapunov(3, layers=1, width=4))


def test_training_with_the_term_satisfies_the_local_condition_where_without_it_fails(di_problem, one_thread):
    pol, _ = _lqr_policy()  # saturates at |u| = 1: trajectories from |x| <= 4 show V little of M
    g = torch.Generator().manual_seed(0)
    X = (torch.rand(256, 2, generator=g) * 2 - 1) * 4
    out = {}
    for q in (0.0, 10.0):
        torch.manual_seed(0)
        prob = _problem(di_problem, Q_local=q, local_margin=0.05)
        V = nldpc.QuadraticLyapunov(2)
        nldpc.refine_lyapunov(prob, pol, V, X[:128], X[128:], epochs=100, lr=0.05, steps=10, progress=False)
        out[q] = nldpc.local_lyapunov_check(prob, pol, V)
    assert out[0.0].lambda_max > 0 and out[0.0].excess > 0
    assert out[10.0].lambda_max < 0 and out[10.0].excess <= -0.05 + 1e-3


def test_feasible_start_meets_the_margin_and_leaves_a_good_v(di_problem):
    pol, M = _lqr_policy()
    prob = _problem(di_problem, Q_local=1.0, local_margin=0.2)
    Mt = torch.as_tensor(M)
    V = nldpc.QuadraticLyapunov(2, eps=1e-3)
    with torch.no_grad():  # stretched along a direction M expands: e > 0
        V.L.copy_(torch.tensor([[1.0, 0.0], [0.0, 20.0]]))
    assert float(local_excess(Mt, local_form(V))) > 0
    assert feasible_start(prob, V, Mt) > 0
    assert float(local_excess(Mt, local_form(V))) <= -0.2
    before = V.L.detach().clone()
    assert feasible_start(prob, V, Mt) == 0.0  # already met: untouched
    assert torch.equal(V.L, before)
    fixed = nldpc.QuadraticLyapunov(2, P=np.eye(2))
    assert feasible_start(prob, fixed, Mt) == 0.0  # a fixed P is not moved
    # No P meets a margin beyond 1 - rho(M)^2: nothing is done.
    rho2 = np.abs(np.linalg.eigvals(M)).max() ** 2
    assert feasible_start(_problem(di_problem, local_margin=1 - rho2 / 2), nldpc.QuadraticLyapunov(2), Mt) == 0.0


def test_joint_training_records_the_term_and_the_run_its_local_condition(tmp_path, one_thread):
    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"}, objective={"Q_local": 10.0},
                                                  training={"epochs": 3, "lyapunov_epochs": 5}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    log = (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()
    assert '"local"' in log[0]
    rec = run.info["training"]
    check = nldpc.local_lyapunov_check(run.problem, run.policy, run.lyapunov)
    assert rec["local_excess"] == pytest.approx(check.excess)
    assert rec["local_lambda_max"] == pytest.approx(check.lambda_max)


def test_spectral_hinge_reaches_the_policy_only_when_its_radius_lacks_the_margin(di_problem):
    pol, _ = _lqr_policy()
    torch.manual_seed(0)
    with torch.no_grad():  # a residual network that is not dead (all-zero weights pass no gradient)
        for p in pol.parameters():
            p.normal_(0.0, 0.1)
    V = nldpc.QuadraticLyapunov(2)
    M = closed_loop_matrix(di_problem, pol).detach().numpy()
    rho2 = np.abs(np.linalg.eigvals(M)).max() ** 2
    params = [p for p in pol.parameters() if p.requires_grad]
    for margin, active in ((0.5, False), (1 - rho2 / 2, True)):
        pol.zero_grad()
        V.zero_grad()
        local_lyapunov_penalty(di_problem, pol, V, margin=margin).backward()
        grads = [p.grad for p in params if p.grad is not None and p.grad.abs().sum() > 0]
        assert bool(grads) == active
        assert V.L.grad is not None and V.L.grad.abs().sum() > 0  # P = I: the V hinge is active


def test_config_key_defaults_and_validation():
    quad = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"}))
    assert quad.objective.Q_local == 0.0 and nldpc.build_problem(quad).Q_local == 0.0  # off unless asked for
    on = nldpc.config_from_dict(tiny_config_dict(objective={"Q_local": 10.0}, lyapunov={"type": "quadratic"}))
    assert nldpc.build_problem(on).Q_local == 10.0
    given = nldpc.config_from_dict(tiny_config_dict(objective={"Q_local": 2.5, "local_margin": 0.1},
                                                    lyapunov={"offset": "tangent"}))
    p = nldpc.build_problem(given)
    assert (p.Q_local, p.local_margin) == (2.5, 0.1)
    with pytest.raises(nldpc.ConfigError, match="objective.Q_local: the local Lyapunov term needs lyapunov.offset"):
        nldpc.config_from_dict(tiny_config_dict(objective={"Q_local": 1.0}))  # ICNN with offset 'value'
    with pytest.raises(nldpc.ConfigError, match="objective.Q_local"):
        nldpc.config_from_dict(tiny_config_dict(objective={"Q_local": -1.0}))
    with pytest.raises(nldpc.ConfigError, match=r"objective.local_margin.*\[0, 1\)"):
        nldpc.config_from_dict(tiny_config_dict(objective={"local_margin": 1.0}))
    with pytest.raises(ValueError, match="objective.local_margin"):
        dataclasses.replace(nldpc.build_problem(quad), local_margin=1.5)
    text = config_to_toml(given)
    assert "Q_local = 2.5" in text and "local_margin = 0.1" in text
