"""Sets, plants, policy, problem validation, rollouts and the loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nldpc
from conftest import DI_A, DI_B
from nldpc.nn.policy import MLPPolicy


def test_box_violation_and_contains():
    box = nldpc.Box(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0]))
    z = torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, -5.0]])
    assert box.contains(z).tolist() == [True, False, False]
    assert torch.allclose(box.violation(z), torch.tensor([0.0, 1.0, (1.0 + 9.0) ** 0.5]), atol=1e-6)
    assert torch.allclose(box.clamp(z), torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, -2.0]]))
    with pytest.raises(ValueError, match="lower bound above upper bound at index 1"):
        nldpc.Box(torch.tensor([0.0, 3.0]), torch.tensor([1.0, 2.0]))


def test_inequality_set_and_gradient_of_violation():
    disk = nldpc.InequalitySet(lambda z: (z * z).sum(-1, keepdim=True) - 1.0, dim=2)
    z = torch.tensor([[0.5, 0.0], [2.0, 0.0]], requires_grad=True)
    v = disk.violation(z)
    assert v.tolist() == pytest.approx([0.0, 3.0], abs=1e-6)
    v.sum().backward()
    assert torch.isfinite(z.grad).all()
    assert z.grad[0].abs().sum() == 0  # no gradient from a satisfied constraint


def test_linear_plant_and_function_plant_agree():
    lin = nldpc.LinearPlant(DI_A, DI_B)
    A, B = torch.tensor(DI_A), torch.tensor(DI_B)
    fun = nldpc.FunctionPlant(lambda x, u: x @ A.T + u @ B.T, nx=2, nu=1)
    x, u = torch.randn(7, 2), torch.randn(7, 1)
    assert torch.allclose(lin.step(x, u), fun.step(x, u))
    A_lin, B_lin = fun.linearization()
    assert np.allclose(A_lin, DI_A) and np.allclose(B_lin, DI_B)


def test_function_plant_probe_rejects_unbatched_and_nondifferentiable():
    with pytest.raises(ValueError, match="must be batched"):
        nldpc.FunctionPlant(lambda x, u: x[0], nx=2, nu=1)
    with pytest.raises(ValueError, match="not differentiable"):
        nldpc.FunctionPlant(lambda x, u: torch.as_tensor(x.detach().numpy() * 2), nx=2, nu=1)
    with pytest.raises(ValueError, match="failed on a probe batch"):
        nldpc.FunctionPlant(lambda x, u: x @ torch.ones(3, 3), nx=2, nu=1)


def test_problem_validation_names_the_field(di_problem):
    kw = dict(plant=di_problem.plant, horizon=3, Q_x=5.0, Q_u=0.5, state_set=di_problem.state_set,
              input_set=di_problem.input_set, initial_states=di_problem.initial_states)
    with pytest.raises(ValueError, match="objective.Q_V"):
        nldpc.ControlProblem(**kw | {"Q_V": -1.0})
    with pytest.raises(ValueError, match="objective.Q_x"):
        nldpc.ControlProblem(**kw | {"Q_x": [1.0, 2.0, 3.0]})
    with pytest.raises(ValueError, match="objective.Q_u.*positive semidefinite"):
        nldpc.ControlProblem(**kw | {"Q_u": -0.5})
    with pytest.raises(ValueError, match="objective.horizon"):
        nldpc.ControlProblem(**kw | {"horizon": 0})
    with pytest.raises(ValueError, match="state set has dimension 3"):
        nldpc.ControlProblem(**kw | {"state_set": nldpc.Box.symmetric(1.0, 3)})
    shifted = nldpc.FunctionPlant(lambda x, u: x + 1.0, nx=2, nu=1)
    with pytest.raises(ValueError, match=r"f\(0, 0\) must be 0"):
        nldpc.ControlProblem(**kw | {"plant": shifted})


@pytest.mark.parametrize("saturation", ["none", "clamp", "tanh"])
def test_policy_shapes_zero_at_origin_and_saturation(saturation):
    torch.manual_seed(0)
    pol = MLPPolicy(2, 2, 5, layers=2, width=8, saturation=saturation, u_lower=[-1.0, -0.5],
                    u_upper=[2.0, 0.5], zero_at_origin=True)
    x = torch.randn(100, 2) * 10
    U = pol(x)
    assert U.shape == (100, 5, 2)
    assert pol.first_action(x).shape == (100, 2)
    assert torch.equal(pol.first_action(torch.zeros(1, 2)), torch.zeros(1, 2))
    if saturation != "none":
        assert (U[..., 0] >= -1.0).all() and (U[..., 0] <= 2.0).all()
        assert (U[..., 1] >= -0.5).all() and (U[..., 1] <= 0.5).all()


def test_policy_with_zero_network_is_the_lqr_prediction():
    A, B = np.array(DI_A), np.array(DI_B)
    K, _ = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    gains = MLPPolicy.predictive_gains(A, B, K, 4)
    pol = MLPPolicy(2, 1, 4, layers=1, width=4, zero_at_origin=True, base_gains=gains)
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    x = torch.tensor([[0.3, -0.2]], dtype=torch.float32)
    traj = nldpc.open_loop(nldpc.LinearPlant(A, B), pol, x)
    # The open-loop prediction of the LQR law equals its closed loop.
    closed = nldpc.closed_loop(nldpc.LinearPlant(A, B), pol, x, 4)
    assert torch.allclose(traj.x, closed.x, atol=1e-6)
    assert torch.allclose(traj.u[0, 0], torch.as_tensor(K @ x[0].numpy(), dtype=torch.float32), atol=1e-6)


def test_dare_matches_scipy():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    rng = np.random.default_rng(0)
    for _ in range(5):
        A = rng.normal(size=(4, 4))
        B = rng.normal(size=(4, 2))
        Q = np.diag(rng.uniform(0.5, 2, 4))
        R = np.diag(rng.uniform(0.1, 1, 2))
        assert np.allclose(nldpc.solve_dare(A, B, Q, R), scipy_linalg.solve_discrete_are(A, B, Q, R), rtol=1e-8)


def test_loss_terms_and_decrease_on_closed_loop_map(di_problem):
    torch.manual_seed(0)
    pol = MLPPolicy(2, 1, 3, layers=2, width=8)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8)
    x0 = torch.randn(16, 2) * 3
    for rollout in ("open_loop", "closed_loop"):
        terms, traj = nldpc.nldpc_loss(di_problem, pol, V, x0, rollout=rollout, steps=3)
        assert set(terms.items()) == {"total", "objective", "lyapunov", "state", "input", "terminal", "local",
                                      "tangent"}
        expected = (terms.objective + 2.0 * terms.lyapunov + 10.0 * terms.state + 100.0 * terms.input
                    + 1.0 * terms.terminal)
        assert torch.allclose(terms.total, expected)
        assert traj.x.shape == (16, 4, 2) and traj.u.shape == (16, 3, 1)
    # Open loop: the decrease penalty is on F(x) = f(x, first_action(x)), not on the prediction.
    terms, traj = nldpc.nldpc_loss(di_problem, pol, V, x0, rollout="open_loop")
    flat = traj.x[:, :-1].reshape(-1, 2)
    F = di_problem.plant.step(flat, pol.first_action(flat))
    assert torch.allclose(terms.lyapunov, torch.relu(V(F) - V(flat)).mean())


def test_loss_gradients_pass_gradcheck(di_problem):
    torch.manual_seed(0)
    problem = nldpc.ControlProblem(
        plant=nldpc.LinearPlant(DI_A, DI_B).double(), horizon=2, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(1.0, 2).to(torch.float64),
        input_set=nldpc.Box.symmetric(0.5, 1).to(torch.float64),
        initial_states=di_problem.initial_states, Q_V=2.0, Q_h=10.0, Q_g=100.0,
    )
    pol = MLPPolicy(2, 1, 2, layers=1, width=4, activation_name="tanh").double()
    V = nldpc.ICNNLyapunov(2, layers=2, width=4, activation_name="softplus").double()
    x0 = torch.randn(6, 2, dtype=torch.float64) * 2
    names = [n for n, _ in pol.named_parameters()] + [n for n, _ in V.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_(True) for p in (*pol.parameters(), *V.parameters()))
    n_pol = len(list(pol.parameters()))

    def f(*ps):
        pd = dict(zip(names[:n_pol], ps[:n_pol], strict=True))
        vd = dict(zip(names[n_pol:], ps[n_pol:], strict=True))
        pol_f = lambda x: torch.func.functional_call(pol, pd, (x,))  # noqa: E731
        wrapped = _Wrap(pol, pol_f)
        V_f = _Wrap(V, lambda x: torch.func.functional_call(V, vd, (x,)))
        terms, _ = nldpc.nldpc_loss(problem, wrapped, V_f, x0, rollout="open_loop")
        return terms.total

    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-5)


class _Wrap(torch.nn.Module):
    """A policy or V evaluated with external parameters (for gradcheck)."""

    def __init__(self, module, fn):
        super().__init__()
        self.module, self.fn = module, fn

    def forward(self, x):
        return self.fn(x)

    def first_action(self, x):
        return self.fn(x)[:, 0]
