"""Closing the ball with the certificate's own quadratic ``V`` (``certificates/local.py``, issue 17).

``close_with_own_quadratic`` claims that ``V(F(x)) < V(x)`` on the whole ball minus the origin;
every claim here is checked by direct float64 evaluation of the real modules, and every broken
pair (a ``P`` that is not a Lyapunov matrix of the linear piece, a policy whose kink breaks the
decrease inside the ball, a ``P`` known too loosely) is refused with the reason.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import conftest
import nldpc
from nldpc.certificates import verify
from nldpc.certificates.local import LocalStability, close_with_own_quadratic
from nldpc.certificates.networks import QuadraticModel, closed_loop_model
from test_verifier_soundness import linear_policy, lqr, problem

F64 = torch.float64
DI_A, DI_B = np.array(conftest.DI_A), np.array(conftest.DI_B)
pytestmark = pytest.mark.usefixtures("one_thread")


def _kinked(K, *, kink: float, gain: float):
    """``clamp(K x + gain relu(x_1 - kink) - gain relu(-kink))``: exactly LQR on ``|x_1| < kink``."""
    pol = linear_policy(DI_A, DI_B, K, residual=1.0, layers=1, width=1)
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[1.0, 0.0]]))
        pol.net[0].bias.fill_(-kink)
        pol.net[-1].weight.fill_(gain)
        pol.net[-1].bias.zero_()
    return pol.eval()


def _direct(pol, P, x):
    """``V(x), V(F(x))`` for ``V = x' P x`` by direct float64 evaluation of the real modules."""
    Pd = torch.as_tensor(P, dtype=F64)
    plant = nldpc.LinearPlant(DI_A, DI_B).double()
    with torch.no_grad():
        xn = plant.step(x, pol.double().first_action(x))
    return ((x @ Pd) * x).sum(1), ((xn @ Pd) * xn).sum(1)


def test_own_closure_proves_the_decrease_on_the_ball_and_samples_agree():
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K, layers=2, width=8, residual=0.05, seed=1)
    cl = closed_loop_model(nldpc.LinearPlant(DI_A, DI_B), pol)
    r = 0.5
    res = close_with_own_quadratic(cl, QuadraticModel.from_matrix(P), ball=r, time_limit=None, max_cells=200_000)
    assert res.verified, res.reason
    assert res.kind == "own" and res.mu > 0 and 0 < res.rho < r  # the branch and bound had work to do
    np.testing.assert_allclose(np.array(res.P), P, rtol=0, atol=1e-12)
    x = (torch.rand(100_000, 2, generator=torch.Generator().manual_seed(3), dtype=F64) * 2 - 1) * r
    x = x[x.abs().amax(1) > 0]
    v, vn = _direct(pol, P, x)
    assert torch.all(vn < v)
    assert float(v.max()) <= res.beta  # beta bounds V on the ball


def test_a_p_that_is_not_a_lyapunov_matrix_of_the_linear_piece_is_refused():
    K, _ = lqr()
    pol = linear_policy(DI_A, DI_B, K, residual=0.0)
    M = DI_A + DI_B @ np.asarray(K)
    P = np.diag([1.0, 1e-3])  # M' P M - P has a positive eigenvalue (checked here, not assumed)
    assert np.linalg.eigvalsh(M.T @ P @ M - P).max() > 0
    cl = closed_loop_model(nldpc.LinearPlant(DI_A, DI_B), pol)
    res = close_with_own_quadratic(cl, QuadraticModel.from_matrix(P), ball=0.5, time_limit=None)
    assert not res.verified and "could not be proven" in res.reason and not res.mu > 0


def test_the_error_bound_of_p_is_charged_against_the_decrease():
    """The same good pair, but ``V``'s float ``P`` known only within a huge spectral error: refused."""
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K, residual=0.0)
    cl = closed_loop_model(nldpc.LinearPlant(DI_A, DI_B), pol)
    Vm = QuadraticModel.from_matrix(P)
    assert close_with_own_quadratic(cl, Vm, ball=0.5, time_limit=None).verified
    loose = dataclasses.replace(Vm, err=10.0 * float(np.linalg.eigvalsh(P).max()))
    res = close_with_own_quadratic(cl, loose, ball=0.5, time_limit=None)
    assert not res.verified and res.mu <= 0


def test_a_kink_inside_the_ball_that_breaks_the_decrease_gives_a_true_counterexample():
    K, P = lqr()
    pol = _kinked(K, kink=0.05, gain=-20.0)
    cl = closed_loop_model(nldpc.LinearPlant(DI_A, DI_B), pol)
    res = close_with_own_quadratic(cl, QuadraticModel.from_matrix(P), ball=0.5, time_limit=None,
                                   max_cells=200_000)
    assert not res.verified and "does not decrease" in res.reason
    assert res.rho < 0.05 and res.mu > 0  # the linear piece itself is fine
    x = torch.tensor([res.counterexample], dtype=F64)
    assert float(x.abs().max()) <= 0.5
    v, vn = _direct(pol, P, x)
    assert float(vn[0] - v[0]) >= 0  # a real violation


def test_verify_region_closes_the_ball_with_v_itself_and_falls_back(monkeypatch):
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K, layers=2, width=8, residual=0.05, seed=1)
    kw = dict(ball=0.3, time_limit=None, volume_samples=0, max_cells=200_000)
    cert = nldpc.certificates.verify_region(problem(DI_A, DI_B), pol, P, **kw)
    assert cert.verified and cert.asymptotically_stable and cert.local.kind == "own"
    assert "Closing the ball with V itself" in cert.statement()
    # an ICNN V is not quadratic: the closure of the linear piece's own P, as before
    V = nldpc.ICNNLyapunov(2, layers=1, width=4, offset="tangent", eps=0.5).eval()
    with torch.no_grad():
        V.W[-1].weight.mul_(0.01)
    icnn = nldpc.certificates.verify_region(problem(DI_A, DI_B), pol, V, **kw)
    assert icnn.local is not None and icnn.local.kind == "linear"
    # when V's own closure fails, the other one still runs, and its reason keeps both
    monkeypatch.setattr(verify, "close_with_own_quadratic",
                        lambda *a, **k: LocalStability(False, "with V itself: forced", kind="own"))
    back = nldpc.certificates.verify_region(problem(DI_A, DI_B), pol, P, **kw)
    assert back.local.kind == "linear"
    assert back.local.verified or "forced" in back.local.reason
