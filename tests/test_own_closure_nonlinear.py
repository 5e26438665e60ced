"""Closing the ball of a nonlinear loop with the certificate's own quadratic ``V`` (issue 16).

``nonlinear_close_with_own_quadratic`` claims ``V(F(x)) < V(x)`` on the whole ball minus the origin
for a traced plant step. Every claim is checked by direct float64 evaluation of the real plant and
policy; every broken case (a ``P`` that is not Lyapunov for the loop, an origin that is not an
equilibrium, a plant kink inside the ball that breaks the decrease) is refused with the reason.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nldpc
from nldpc.certificates import closed_loop_model, verify_level
from nldpc.certificates.local_nonlinear import nonlinear_close_with_own_quadratic
from nldpc.certificates.networks import QuadraticModel
from nldpc.lqr import lqr_gain, solve_dare
from test_nonlinear_closure import _pendulum_loop, pendulum_problem

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")


def _direct(plant, pol, P, x):
    """``V(x), V(F(x))`` for ``V = x' P x`` by direct float64 evaluation of the real modules."""
    Pd = torch.as_tensor(P, dtype=F64)
    with torch.no_grad():
        xn = plant.double().step(x, pol.double().first_action(x))
    return ((x @ Pd) * x).sum(1), ((xn @ Pd) * xn).sum(1)


def _ball_samples(r: float, n: int = 2, count: int = 50_000, seed: int = 3):
    x = (torch.rand(count, n, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1) * r
    return x[x.abs().amax(1) > 0]


def test_pendulum_decrease_of_v_itself_on_the_ball_is_proven_and_samples_agree():
    plant, pol, A, B = _pendulum_loop()
    P = solve_dare(A, B, np.eye(2), 0.05 * np.eye(1))
    r = 0.1
    res = nonlinear_close_with_own_quadratic(closed_loop_model(plant, pol), QuadraticModel.from_matrix(P), ball=r,
                                             time_limit=None, max_cells=200_000)
    assert res.verified, res.reason
    assert res.kind == "own_jacobian" and res.mu > 0 and 0 < res.rho <= r
    np.testing.assert_allclose(np.array(res.P), P, rtol=0, atol=1e-12)
    v, vn = _direct(plant, pol, P, _ball_samples(r))
    assert torch.all(vn < v)
    assert float(v.max()) <= res.beta


def test_relu_policy_switching_near_the_origin_uses_the_generalized_jacobian():
    """A ReLU unit with its kink at ``theta = 0.01``: the classical Jacobian is refused on boxes that
    reach it, the generalized one (slopes ``[0, 1]``) is used, and the sampled decrease agrees."""
    plant, _, A, B = _pendulum_loop()
    K, _ = lqr_gain(A, B, np.eye(2), 0.05 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=1, activation_name="relu", saturation="clamp",
                          u_lower=[-6.0], u_upper=[6.0], zero_at_origin=True, base_gains=K.reshape(1, 1, 2))
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[1.0, 0.0]]))
        pol.net[0].bias.fill_(-0.01)
        pol.net[-1].weight.fill_(-0.5)
        pol.net[-1].bias.zero_()
    pol = pol.eval()
    P = solve_dare(A, B, np.eye(2), 0.05 * np.eye(1))
    res = nonlinear_close_with_own_quadratic(closed_loop_model(plant, pol), QuadraticModel.from_matrix(P), ball=0.1,
                                             time_limit=None, max_cells=200_000)
    assert res.verified, res.reason
    assert res.rho > 0.01  # the box reaches the kink: only the generalized Jacobian is defined there
    v, vn = _direct(plant, pol, P, _ball_samples(0.1))
    assert torch.all(vn < v)


def test_a_p_that_is_not_lyapunov_for_the_loop_is_refused():
    plant, pol, A, B = _pendulum_loop()
    P = np.diag([1e-3, 1.0])
    cl = closed_loop_model(plant, pol)
    res = nonlinear_close_with_own_quadratic(cl, QuadraticModel.from_matrix(P), ball=0.05, time_limit=None)
    assert not res.verified and "could not be proven" in res.reason and not res.mu > 0
    # and it really is not: some small state increases V (direct evaluation)
    v, vn = _direct(plant, pol, P, _ball_samples(1e-3))
    assert bool((vn >= v).any())


def test_an_origin_that_is_not_an_equilibrium_is_refused():
    plant = nldpc.FunctionPlant(lambda x, u: 0.5 * x + 0.1 * u + 1e-9, nx=1, nu=1)
    pol = nldpc.MLPPolicy(1, 1, 1, layers=1, width=2, zero_at_origin=True, activation_name="tanh")
    res = nonlinear_close_with_own_quadratic(closed_loop_model(plant, pol), QuadraticModel.from_matrix(np.eye(1)),
                                             ball=0.1)
    assert not res.verified and "F(0) = 0 is not proven" in res.reason and res.kind == "own_jacobian"


def test_a_plant_kink_inside_the_ball_that_breaks_the_decrease_gives_a_true_counterexample():
    """``x+ = 0.5 x + 3 relu(x - 0.05) + u`` with ``u = 0``: V = x^2 decreases below 0.05, not
    beyond 0.06; the counterexample is confirmed by direct evaluation."""
    plant = nldpc.FunctionPlant(lambda x, u: 0.5 * x + 3.0 * torch.relu(x - 0.05) + u, nx=1, nu=1)
    pol = nldpc.MLPPolicy(1, 1, 1, layers=0, zero_at_origin=False, saturation="none", u_lower=[-5.0], u_upper=[5.0])
    with torch.no_grad():
        pol.net[0].weight.zero_()
        pol.net[0].bias.zero_()
    pol = pol.eval()
    res = nonlinear_close_with_own_quadratic(closed_loop_model(plant, pol), QuadraticModel.from_matrix(np.eye(1)),
                                             ball=0.2, time_limit=None, max_cells=200_000)
    assert not res.verified and "does not decrease" in res.reason and res.mu > 0
    x = torch.tensor([res.counterexample], dtype=F64)
    assert float(x.abs().max()) <= 0.2
    v, vn = _direct(plant, pol, np.eye(1), x)
    assert float(vn[0] - v[0]) >= 0


def test_verify_level_states_the_closure_with_v_itself_for_a_traced_plant():
    plant, pol, A, B = _pendulum_loop()
    P = solve_dare(A, B, np.eye(2), 0.05 * np.eye(1))
    cert = verify_level(pendulum_problem(plant), pol, P, 0.5, ball=0.05, time_limit=None, max_cells=200_000,
                        volume_samples=0)
    assert cert.verified and cert.asymptotically_stable and cert.local.kind == "own_jacobian"
    s = cert.statement()
    assert "Closing the ball with V itself" in s and "every directional derivative" in s
    assert "continuously differentiable" not in s  # the generalized wording, true with or without kinks
