"""The local-decrease repair of a quadratic V on the closed loop's linearization."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nldpc
from conftest import DI_A, DI_B, tiny_config_dict
from nldpc.training.local_decrease import closed_loop_jacobian, discrete_lyapunov, repair_local_decrease


def _lqr_policy():
    A, B = np.array(DI_A), np.array(DI_B)
    K, _ = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 3, layers=1, width=4, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=nldpc.MLPPolicy.predictive_gains(A, B, K, 3))
    with torch.no_grad():
        for p in pol.parameters():
            p.zero_()
    return pol, A + B @ K


def test_jacobian_and_lyapunov_equation(di_problem):
    pol, M_expected = _lqr_policy()
    M = closed_loop_jacobian(di_problem, pol)
    np.testing.assert_allclose(M, M_expected, atol=1e-6)  # gains stored in float32
    P = discrete_lyapunov(M, np.eye(2))
    np.testing.assert_allclose(M.T @ P @ M - P, -np.eye(2), atol=1e-9)


def test_repair_restores_a_strict_local_decrease_and_keeps_a_good_v(di_problem):
    pol, M = _lqr_policy()
    # A P stretched along an eigen-direction where M expands it: V grows near the origin.
    bad = np.array([[1.0, 0.0], [0.0, 400.0]])
    assert np.linalg.eigvalsh(M.T @ bad @ M - bad).max() > 0
    V = nldpc.QuadraticLyapunov(2)
    with torch.no_grad():
        V.L.copy_(torch.as_tensor(np.linalg.cholesky(bad - V.eps * np.eye(2)), dtype=torch.float32))
    mu = repair_local_decrease(di_problem, pol, V, rate=0.02)
    P = V.P.detach().double().numpy()
    assert mu > 0 and np.linalg.eigvalsh(P).min() > 0
    # x'M'PMx <= (1 - 0.02) x'Px for all x, checked on a sphere of directions.
    th = np.linspace(0, 2 * np.pi, 721)
    d = np.stack([np.cos(th), np.sin(th)], 1)
    ratio = np.einsum("ki,ij,kj->k", d @ M.T, P, d @ M.T) / np.einsum("ki,ij,kj->k", d, P, d)
    assert ratio.max() < 0.98
    # A V that already decreases is left alone.
    assert repair_local_decrease(di_problem, pol, V, rate=0.02) == 0.0


def test_repair_needs_a_learned_quadratic_and_a_schur_linearization(di_problem):
    pol, _ = _lqr_policy()
    with pytest.raises(ValueError, match="learned QuadraticLyapunov"):
        repair_local_decrease(di_problem, pol, nldpc.ICNNLyapunov(2, layers=1, width=4))
    with torch.no_grad():
        pol.base_gains.zero_()  # open loop: A has an eigenvalue 1.2
    with pytest.raises(ValueError, match="not Schur"):
        repair_local_decrease(di_problem, pol, nldpc.QuadraticLyapunov(2))


def test_config_option_needs_a_quadratic_v_and_records_mu(tmp_path):
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_local_decrease: needs lyapunov.type"):
        nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_local_decrease": True}))
    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"}, training={
        "lyapunov_epochs": 3, "lyapunov_local_decrease": True}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    info = run.info["training"]
    assert "lyapunov_local_mu" in info or "lyapunov_local_error" in info
    if "lyapunov_local_mu" in info:
        M = closed_loop_jacobian(run.problem, run.policy)
        P = run.lyapunov.P.detach().double().numpy()
        assert np.linalg.eigvalsh(M.T @ P @ M - P).max() < 0
