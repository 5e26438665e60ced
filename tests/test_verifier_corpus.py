"""A verifier that cannot be fooled: deliberately broken (policy, V) pairs.

Every pair of the corpus has a true violation of the certificate's conditions: a state of
``Omega_c = {V <= c}`` where ``V`` does not decrease along the closed loop (outside the exempt
box), where the input leaves its box, or which lies outside the state box. For each pair
the test first finds such a witness itself on a grid (so the corpus is really broken), then
asks the verifier, and requires that

* it does not report the pair verified, and no level it claims proven contains the witness;
* it returns counterexamples, and each one, re-evaluated here in float64 independently of
  the verifier, truly violates a condition at a level the verifier says it refutes.

Pairs broken at every scale are given to :func:`verify_region` (the largest level); pairs
broken only far from the origin to :func:`verify_level` at a level that contains the violation.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import nldpc

cert = pytest.importorskip("nldpc.certificates")

A = np.array([[1.2, 1.0], [0.0, 1.0]])
B = np.array([[1.0], [0.5]])
K, P_DARE = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
MARGIN = 1e-6
TOL = 1e-9


def _problem(x_bound: float = 4.0, u_bound: float = 1.0) -> nldpc.ControlProblem:
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(x_bound, 2), input_set=nldpc.Box.symmetric(u_bound, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))


def _policy(gain=None, *, saturation: str = "none", bias: float = 0.0, bump: float = 0.0) -> nldpc.MLPPolicy:
    """``u = gain x + bias + bump * relu(x_1 - 1)``, as an MLPPolicy the verifier accepts."""
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, saturation=saturation, u_lower=[-1.0], u_upper=[1.0],
                          base_gains=None if gain is None else np.asarray(gain)[None])
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
        pol.net[0].weight[0, 0], pol.net[0].bias[0] = 1.0, -1.0
        pol.net[-1].weight[0, 0] = bump
        pol.net[-1].bias.fill_(bias)
    return pol.eval()


def _flat_icnn(eps: float) -> nldpc.ICNNLyapunov:
    """An ICNN whose convex part is constant: ``V = eps |x|^2``."""
    V = nldpc.ICNNLyapunov(2, layers=1, width=4, eps=eps)
    with torch.no_grad():
        for lin in V.W:
            lin.weight.zero_()
            lin.bias.zero_()
    return V.eval()


@dataclass(frozen=True)
class Broken:
    """A broken pair; ``level`` None: broken at every scale (largest-level search)."""

    name: str
    problem: nldpc.ControlProblem
    policy: nldpc.MLPPolicy
    lyapunov: object  # a matrix P or a module
    level: float | None = None
    expect: str = "decrease"  # the kind of violation built into the pair


def _V(lyapunov, x: torch.Tensor) -> torch.Tensor:
    if isinstance(lyapunov, np.ndarray):
        P = torch.as_tensor(lyapunov, dtype=torch.float64)
        return ((x @ P) * x).sum(-1)
    with torch.no_grad():
        return copy.deepcopy(lyapunov).double()(x)


def _violations(case: Broken, x: torch.Tensor, level: float, ball: float) -> torch.Tensor:
    """Which states truly violate a condition of ``Omega_level`` (float64, independent code)."""
    pb = case.problem
    pol = _policy_double(case.policy)
    with torch.no_grad():
        u = pol.first_action(x)
        xn = x @ torch.as_tensor(A).T + u @ torch.as_tensor(B).T
        v, vn = _V(case.lyapunov, x), _V(case.lyapunov, xn)
    inside = v <= level * (1 + TOL)
    xlo, xhi = pb.state_set.lower.double(), pb.state_set.upper.double()
    ulo, uhi = pb.input_set.lower.double(), pb.input_set.upper.double()
    out_of_box = ((x < xlo) | (x > xhi)).any(-1)  # floats against float bounds: exact
    bad_input = ((u < ulo - TOL) | (u > uhi + TOL)).any(-1)
    no_decrease = (x.abs().max(-1).values >= ball * (1 - TOL)) & (vn - v >= -MARGIN - TOL * (1 + v.abs()))
    return inside & (out_of_box | bad_input | no_decrease)


def _policy_double(policy):
    return copy.deepcopy(policy).double().eval()


def _grid(problem, scale: float, n: int = 161) -> torch.Tensor:
    b = problem.state_set.upper.double() * scale
    axes = [torch.linspace(-float(h), float(h), n, dtype=torch.float64) for h in b]
    return torch.cartesian_prod(*axes)


def _level_containing(P, x) -> float:
    x = np.asarray(x, dtype=float)
    return float(1.05 * x @ P @ x)


P_ANISO = np.diag([1.0, 100.0])
CORPUS = [
    Broken("open loop of an unstable plant, V = |x|^2", _problem(), _policy(None), np.eye(2)),
    Broken("open loop of an unstable plant, ICNN V = |x|^2", _problem(), _policy(None), _flat_icnn(1.0)),
    Broken("LQR gain with the wrong sign, V from the DARE", _problem(), _policy(-K), P_DARE),
    Broken("LQR, V not a Lyapunov function of it (diag(1, 100))", _problem(), _policy(K), P_ANISO),
    Broken("LQR with tanh saturation, V = diag(1, 100)", _problem(), _policy(K, saturation="tanh"), P_ANISO),
    Broken("policy with pi(0) != 0 (origin not an equilibrium)", _problem(), _policy(K, bias=0.5), P_DARE),
    Broken("unsaturated LQR: |u| > 1 inside Omega", _problem(x_bound=10.0), _policy(K), P_DARE,
           level=_level_containing(P_DARE, [2.5, 0.0]), expect="input"),
    Broken("LQR, V from the DARE: Omega leaves the state box", _problem(x_bound=2.0, u_bound=100.0), _policy(K),
           P_DARE, level=_level_containing(P_DARE, [2.2, 0.0]), expect="state_box"),
    Broken("saturated LQR at a level beyond the box", _problem(x_bound=2.0), _policy(K, saturation="clamp"),
           P_DARE, level=_level_containing(P_DARE, [2.2, 0.0])),
    Broken("LQR plus a destabilizing bump for x_1 > 1", _problem(x_bound=6.0, u_bound=50.0),
           _policy(K, bump=6.0), P_DARE, level=_level_containing(P_DARE, [2.5, 0.0])),
]


@pytest.mark.parametrize("case", CORPUS, ids=[c.name for c in CORPUS])
def test_broken_pair_is_never_verified_and_its_counterexamples_truly_violate(case):
    if case.level is None:
        result = cert.verify_region(case.problem, case.policy, case.lyapunov, margin=MARGIN, time_limit=20,
                                    close_ball=False, volume_samples=0)
        # Witnesses near the origin: the pair is broken at every scale.
        probe = _grid(case.problem, 4 * result.ball / float(case.problem.state_set.upper.min()))
        level = float(_V(case.lyapunov, probe).max())
    else:
        result = cert.verify_level(case.problem, case.policy, case.lyapunov, case.level, margin=MARGIN,
                                   time_limit=20, close_ball=False, volume_samples=0)
        probe, level = _grid(case.problem, 1.5), case.level
    witnesses = probe[_violations(case, probe, level, result.ball)]
    assert len(witnesses) > 0, "the corpus pair is not broken: fix the corpus"

    assert not result.verified, result.statement()
    assert "NOT VERIFIED" in result.statement()
    # Soundness: no level claimed proven may contain a true violation.
    assert result.proven_level < float(_V(case.lyapunov, witnesses).min())

    assert result.counterexamples, f"no counterexample returned ({result.status})"
    assert case.expect in {cex.kind for cex in result.counterexamples}
    for cex in result.counterexamples:
        assert cex.kind in ("decrease", "input", "state_box")
        x = torch.tensor([cex.x], dtype=torch.float64)
        if case.level is not None:  # it refutes the requested level
            assert cex.level <= case.level * (1 + TOL)
        assert bool(_violations(case, x, cex.level, result.ball)[0]), (
            f"counterexample {cex} does not violate anything when re-evaluated")

