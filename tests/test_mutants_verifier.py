"""Verifier and statistical certificate on hand-built cases whose right answer is known here.

* Input mode: a clamp saturation wider than the input box (+-3 against +-1) proves nothing
  about the inputs; the verified set must keep every input inside the box (checked by
  sampling the set), and the certificate must say the inputs were ``"verified"``.
* Statistical certificate: a fixed point outside the ball, ``V(x_{k+1}) == V(x_k)``, is *not*
  a decrease; the counts and the Hoeffding / Clopper-Pearson numbers are recomputed here
  (``scipy.stats.beta`` for the exact binomial bound).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

import nldpc

cert = pytest.importorskip("nldpc.certificates")
from nldpc.certificates import statistical as st  # noqa: E402
from nldpc.certificates import verify_region  # noqa: E402
from nldpc.problem import InitialStates  # noqa: E402

F64 = torch.float64
A = np.array([[1.2, 1.0], [0.0, 1.0]])
B = np.array([[1.0], [0.5]])
K, P_DARE = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))


# ---------------------------------------------------------------------------------------------
# Input mode


def _wide_clamp_case():
    pb = nldpc.ControlProblem(
        plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(4.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, saturation="clamp", u_lower=[-3.0], u_upper=[3.0],
                          base_gains=np.asarray(K)[None])
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    return pb, pol.eval()


def test_saturation_wider_than_the_input_box_is_not_an_input_proof(one_thread):
    pb, pol = _wide_clamp_case()
    # A work limit, not a wall-clock one: the outcome is the same on any machine (it converges in
    # about 2100 cells); a mutant that slows the search down stops at the cell limit, not the clock.
    c = verify_region(pb, pol, P_DARE, ball=0.05, time_limit=None, max_cells=50_000, volume_samples=0,
                      close_ball=False)
    assert c.verified
    assert c.inputs == "verified"
    # Every input over the verified set {x' P x <= c} respects the input box |u| <= 1.
    g = torch.Generator().manual_seed(0)
    x = (2 * torch.rand(200_000, 2, generator=g, dtype=F64) - 1) * 4.0
    P = torch.as_tensor(P_DARE, dtype=F64)
    inside = x[((x @ P) * x).sum(-1) <= c.level]
    assert inside.shape[0] > 100
    with torch.no_grad():
        u = copy.deepcopy(pol).double().first_action(inside)
    assert float(u.abs().max()) <= 1.0 + 1e-9
    # The unconstrained linear law reaches |u| = 1 on the boundary of the largest such set: the
    # verified level is the input-limited one (the state box alone would allow far more).
    Kt = torch.as_tensor(K, dtype=F64)
    c_input = 1.0 / float(Kt @ torch.linalg.solve(P, Kt.T))  # max of (K x)^2 / x'Px is K P^-1 K'
    assert c.level <= c_input * (1 + 1e-9)


# ---------------------------------------------------------------------------------------------
# Statistical certificate


class _Fixed(InitialStates):
    """The given states, in order (cycled)."""

    def __init__(self, states):
        self.states = torch.as_tensor(states, dtype=torch.get_default_dtype())

    def sample(self, n, *, generator):
        idx = torch.arange(n) % self.states.shape[0]
        return self.states[idx]


class _SqNorm(torch.nn.Module):
    def forward(self, x):
        return (x * x).sum(-1)


STATES = [[0.5, 0.0],    # fixed point of diag(1, 0.5) outside the ball: V(x_{k+1}) == V(x_k), a failure
          [0.5, 0.3],    # strictly decreasing
          [0.0, 0.0],    # inside the ball: exempt
          [-0.25, 0.0]]  # another tie


def _stat_case():
    pb = nldpc.ControlProblem(
        plant=nldpc.LinearPlant(np.diag([1.0, 0.5]), np.zeros((2, 1))), horizon=1, Q_x=1.0, Q_u=1.0,
        state_set=nldpc.Box.symmetric(1.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=_Fixed(STATES))
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2)
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    return pb, pol.eval()


def test_statistical_certificate_counts_ties_as_not_decreasing():
    pb, pol = _stat_case()
    m = 40
    c = st.statistical_certificate(pb, pol, _SqNorm(), m=m, delta=1e-3, steps=3, distribution=_Fixed(STATES),
                                   ball=0.01, terminal=None)
    ties = m // 2  # states 0 and 3 of every cycle of four
    assert c.failures["decrease"] == ties
    assert c.failures["any"] == ties
    assert c.successes == m - ties
    s = m - ties
    assert c.sigma_tilde == s / m
    assert c.hoeffding_lower == pytest.approx(s / m - math.sqrt(math.log(2 / 1e-3) / (2 * m)), rel=1e-12)
    assert c.clopper_pearson_lower == st.clopper_pearson_lower(s, m, 1e-3)


def test_binomial_log_tail_against_exact_sums_and_at_its_ends():
    """log P(Binomial(m, p) >= k) against the exact rational sum of the binomial terms."""
    from fractions import Fraction

    cases = [(1, 7, Fraction(1, 20)), (3, 10, Fraction(3, 10)), (9, 9, Fraction(1, 2)), (40, 50, Fraction(7, 8))]
    for k, m, p in cases:
        exact = sum(math.comb(m, j) * p ** j * (1 - p) ** (m - j) for j in range(k, m + 1))
        assert st._log_tail(k, m, float(p)) == pytest.approx(math.log(exact), rel=1e-12, abs=1e-13)
    # Certain events, exactly 0 (summing the terms gives +2.2e-16 at (0, 10, 0.5): a log-probability > 0).
    assert st._log_tail(0, 10, 0.5) == 0.0 and st._log_tail(0, 1000, 0.3) == 0.0 and st._log_tail(-2, 10, 0.3) == 0.0
    assert st._log_tail(3, 10, 1.0) == 0.0
    assert st._log_tail(3, 10, 0.0) == -math.inf  # impossible: no success can happen


@pytest.mark.parametrize(("s", "m", "delta"), [(20, 40, 1e-3), (1, 7, 0.05), (990, 1000, 1e-6), (5, 5, 0.1)])
def test_binomial_bounds_against_independent_formulas(s, m, delta):
    beta = pytest.importorskip("scipy.stats").beta
    assert st.hoeffding_lower(s, m, delta) == pytest.approx(s / m - math.sqrt(math.log(2 / delta) / (2 * m)),
                                                            rel=1e-12, abs=1e-15)
    exact = float(beta.ppf(delta, s, m - s + 1))  # the one-sided Clopper-Pearson lower bound
    cp = st.clopper_pearson_lower(s, m, delta)
    # Rounded down: by a relative 1e-12 after the bisection, by an ulp on the closed form for s = m.
    assert cp <= exact * (1 - 1e-13) if s < m else cp < exact
    assert cp == pytest.approx(exact, rel=1e-9)
    assert st.clopper_pearson_lower(0, m, delta) == 0.0
