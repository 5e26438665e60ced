"""Closing the ball for nonlinear plants: the Jacobian enclosure of a traced step and the local proof.

The interval Jacobian of :mod:`nldpc.certificates.jacobian` must contain the autograd Jacobian
(and the step itself) at every sampled point of random boxes; the closure of
:mod:`nldpc.certificates.local_nonlinear` must succeed on a stabilized pendulum and must fail on
planted broken cases (a destabilizing policy, an origin that is not an equilibrium, a kink at 0).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

import nldpc
from nldpc.certificates import UnsupportedModelError, verify_level
from nldpc.certificates.jacobian import NotDifferentiable, step_jacobian
from nldpc.certificates.local_nonlinear import nonlinear_local_stability
from nldpc.certificates.traced import trace_step
from nldpc.lqr import lqr_gain, solve_dare

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def _load(path: str):
    spec = importlib.util.spec_from_file_location(Path(path).stem + "_plant_file", ROOT / path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_plant()


_A = torch.tensor([[0.5, -1.0], [2.0, 0.25]], dtype=F64)


def _smooth_fn(x, u):
    """Most modelled ops (no kinks): products, powers, division by a positive quantity, matmul."""
    A = _A.to(x)
    th, om = x[:, 0], x[:, 1]
    v = torch.stack([torch.sin(th) * om, torch.cos(2.0 * th) - om ** 3], dim=-1)
    q = torch.exp(-0.5 * om) + torch.sqrt(2.0 + th * th) / (2.0 + torch.cos(om))
    w = (x @ A.T + torch.tanh(u)).reshape(-1, 2, 1)
    return torch.cat([w, w], dim=2).sum(dim=2) + v + torch.stack([q, torch.square(u[:, 0]) / 3.0], 1)


PLANTS = {"smooth": lambda: nldpc.FunctionPlant(_smooth_fn, nx=2, nu=1),
          "pendulum": lambda: _load("examples/pendulum.py"),
          "cartpole": lambda: _load("configs/suite/cartpole.py")}


@pytest.mark.parametrize(("name", "seed"), [("smooth", 0), ("smooth", 1), ("smooth", 2), ("pendulum", 0),
                                            ("pendulum", 2), ("cartpole", 1)])
def test_jacobian_enclosure_contains_autograd(name, seed):
    plant = PLANTS[name]().double()
    ts = trace_step(plant)
    g = torch.Generator().manual_seed(seed)
    n, m = plant.nx, plant.nu
    xc, uc = torch.rand(n, generator=g, dtype=F64) - 0.5, 2 * torch.rand(m, generator=g, dtype=F64) - 1
    xr, ur = 0.3 * torch.rand(n, generator=g, dtype=F64), 0.3 * torch.rand(m, generator=g, dtype=F64)
    if seed == 2:
        xr, ur = torch.zeros(n, dtype=F64), torch.zeros(m, dtype=F64)  # a point box
    J = step_jacobian(ts, xc - xr, xc + xr, uc - ur, uc + ur)
    s = 2 * torch.rand(50, n + m, generator=g, dtype=F64) - 1
    xs, us = xc + xr * s[:, :n], uc + ur * s[:, n:]
    xs, us = xs.requires_grad_(), us.requires_grad_()
    y = plant.step(xs, us)  # rows are independent: one backward pass per output entry
    rows = [torch.autograd.grad(y[:, i].sum(), (xs, us), retain_graph=True) for i in range(n)]
    Jx, Ju = torch.stack([r[0] for r in rows], 1), torch.stack([r[1] for r in rows], 1)
    y, tol = y.detach(), 1e-12
    assert bool(((Jx >= J.Jx_lo - tol) & (Jx <= J.Jx_hi + tol)).all()), (Jx, J.Jx_lo, J.Jx_hi)
    assert bool(((Ju >= J.Ju_lo - tol) & (Ju <= J.Ju_hi + tol)).all())
    assert bool(((y >= J.value_lo - tol) & (y <= J.value_hi + tol)).all())
    width = float((J.Jx_hi - J.Jx_lo).max())
    assert width < (1e-9 if seed == 2 else 50.0)


def test_kinks_and_singularities_are_not_differentiated():
    for fn, what in ((lambda x, u: torch.abs(x) + u, "abs"), (lambda x, u: torch.relu(x) + u, "relu"),
                     (lambda x, u: x.clamp(-0.1, 0.1) + u, "clamp"), (lambda x, u: 1.0 / x + u, "reciprocal")):
        ts = trace_step(nldpc.FunctionPlant(fn, nx=1, nu=1))
        one = torch.ones(1, dtype=F64)
        with pytest.raises(NotDifferentiable, match=what):
            step_jacobian(ts, -one, one, 0 * one, 0 * one)
        step_jacobian(ts, 0.5 * one, one, 0 * one, 0 * one)  # away from the kink: fine
    ts = trace_step(nldpc.FunctionPlant(lambda x, u: torch.atan(x) + u, nx=1, nu=1))
    with pytest.raises(UnsupportedModelError, match="atan"):
        step_jacobian(ts, -torch.ones(1, dtype=F64), torch.ones(1, dtype=F64), torch.zeros(1, dtype=F64),
                      torch.zeros(1, dtype=F64))


def _pendulum_loop(gain_sign: float = 1.0):
    plant = _load("examples/pendulum.py")
    A, B = plant.linearization()
    K, _ = lqr_gain(A, B, np.eye(2), 0.05 * np.eye(1))
    torch.manual_seed(0)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4, activation_name="tanh", saturation="clamp",
                          u_lower=[-6.0], u_upper=[6.0], zero_at_origin=True, base_gains=gain_sign * K.reshape(1, 1, 2))
    with torch.no_grad():
        for p in pol.net[-1].parameters():
            p.mul_(0.05)  # a small learned part on top of the LQR law: smooth (tanh), exercised
    return plant, pol, A, B


def pendulum_problem(plant):
    return nldpc.ControlProblem(
        plant=plant, horizon=1, Q_x=1.0, Q_u=0.05, state_set=nldpc.Box.symmetric(4.0, 2),
        input_set=nldpc.Box.symmetric(6.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))


def test_pendulum_ball_is_closed_and_stated():
    """The DARE quadratic verified on a small level; the ball closed by the Jacobian enclosure."""
    plant, pol, A, B = _pendulum_loop()
    problem = pendulum_problem(plant)
    P = solve_dare(A, B, np.eye(2), 0.05 * np.eye(1))
    cert = verify_level(problem, pol, P, 0.5, ball=0.05, time_limit=None, max_cells=200_000, volume_samples=0)
    assert cert.verified and cert.asymptotically_stable, cert.statement()
    assert cert.local.kind == "own_jacobian"  # V's own P first (tests/test_own_closure_nonlinear.py)
    assert "F(0) = 0 is proven exactly" in cert.statement()
    loc = nonlinear_local_stability(nldpc.certificates.closed_loop_model(plant, pol), ball=0.05, time_limit=None,
                                    max_cells=200_000)
    assert loc.verified, loc.reason
    assert loc.kind == "jacobian" and loc.mu > 0 and loc.spectral_radius < 1 and 0 < loc.rho <= 0.05
    corners = torch.tensor([[a, b] for a in (-0.05, 0.05) for b in (-0.05, 0.05)], dtype=F64)
    Ploc = torch.tensor(loc.P, dtype=F64)
    assert float(((corners @ Ploc) * corners).sum(1).max()) <= loc.beta  # S contains the ball
    assert "converges to the origin" in cert.statement()


def test_destabilizing_policy_is_not_closed():
    """Positive feedback (the LQR gain with the wrong sign): the linearization is not Schur."""
    plant, pol, _, _ = _pendulum_loop(gain_sign=-1.0)
    loc = nonlinear_local_stability(nldpc.certificates.closed_loop_model(plant, pol), ball=0.05)
    assert not loc.verified and "not Schur" in loc.reason and loc.spectral_radius > 1


def test_origin_that_is_not_an_equilibrium_is_not_closed():
    plant = nldpc.FunctionPlant(lambda x, u: 0.5 * x + 0.1 * u + 1e-9, nx=1, nu=1)
    pol = nldpc.MLPPolicy(1, 1, 1, layers=1, width=2, zero_at_origin=True, activation_name="tanh")
    loc = nonlinear_local_stability(nldpc.certificates.closed_loop_model(plant, pol), ball=0.1)
    assert not loc.verified and "F(0) = 0 is not proven" in loc.reason


def test_kink_at_the_origin_is_not_closed():
    plant = nldpc.FunctionPlant(lambda x, u: 0.5 * x + 0.1 * torch.abs(x) + 0.1 * u, nx=1, nu=1)
    pol = nldpc.MLPPolicy(1, 1, 1, layers=1, width=2, zero_at_origin=True, activation_name="tanh")
    loc = nonlinear_local_stability(nldpc.certificates.closed_loop_model(plant, pol), ball=0.1)
    assert not loc.verified and "C^1" in loc.reason and "abs" in loc.reason


def test_origin_stays_exact_through_matmul_and_constants():
    """``F(0) = 0`` is decided exactly: matmul with a constant, sums and products of zeros stay 0."""
    W = torch.tensor([[0.9, 0.1], [-0.2, 0.8]], dtype=F64)

    def f(x, u):
        return x @ W.T.to(x) + 0.1 * torch.sin(x) * torch.cos(x) + torch.stack([0 * u[:, 0], u[:, 0]], 1)

    ts = trace_step(nldpc.FunctionPlant(f, nx=2, nu=1))
    z2, z1 = torch.zeros(2, dtype=F64), torch.zeros(1, dtype=F64)
    J = step_jacobian(ts, z2, z2, z1, z1)
    assert bool((J.value_lo == 0).all() and (J.value_hi == 0).all())
    J = step_jacobian(ts, z2, z2, z1 + 1e-3, z1 + 1e-3)  # u != 0: not zero, and enclosed
    assert float(J.value_hi[1]) >= 1e-3 >= float(J.value_lo[1]) > 0


def test_policy_without_zero_at_origin_but_zero_biases_closes_a_nonlinear_loop():
    """pi(x) = K x with every bias exactly 0 and no zero_at_origin: the nonlinear closed loop is built
    (the policy's dimensions read from its description) and its ball is closed."""
    plant = nldpc.FunctionPlant(lambda x, u: 0.5 * x + 0.1 * torch.sin(x) + 0.1 * u, nx=1, nu=1)
    pol = nldpc.MLPPolicy(1, 1, 1, layers=0, zero_at_origin=False, saturation="none",
                          u_lower=[-5.0], u_upper=[5.0])
    with torch.no_grad():
        pol.net[0].weight.fill_(-1.0)
        pol.net[0].bias.zero_()
    loc = nonlinear_local_stability(nldpc.certificates.closed_loop_model(plant, pol.eval()), ball=0.1)
    assert loc.verified, loc.reason
