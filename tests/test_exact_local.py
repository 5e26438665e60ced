"""Exact-arithmetic checks of the local closure (``certificates/local.py``), issue 20.

``_closed_loop_matrix`` claims an enclosure ``Mc +- Mr`` of the exact matrix
``A + B (W_L D_L ... D_1 W_1 / s + K)`` of a piecewise-linear loop with a fixed activation pattern,
for every ``A, B`` within the plant radius; ``_linear_box`` claims the pattern is fixed and the
saturation inactive on the whole box. Both are checked against the stored float32 weights in
``fractions.Fraction`` with zero slack (tests/MUTANTS.md).
"""

from __future__ import annotations

import itertools
from fractions import Fraction as Fr

import numpy as np
import pytest
import torch

import nldpc
from conftest import psd_exact as _psd_exact
from nldpc.certificates.local import _closed_loop_matrix, _linear_box
from nldpc.certificates.networks import closed_loop_model
from nldpc.nn.policy import describe_policy

F64 = torch.float64


def _fr(t) -> Fr:
    return Fr(float(t))


def _mat(t) -> list[list[Fr]]:
    return [[_fr(v) for v in row] for row in t]


def _mul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(len(B))) for j in range(len(B[0]))] for i in range(len(A))]


def _loop(act: str, seed: int, sat: str = "none"):
    torch.manual_seed(seed)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=2, width=3, activation_name=act, zero_at_origin=True, saturation=sat,
                          u_lower=[-5.0], u_upper=[5.0], base_gains=np.array([[[-0.4, -0.9]]]), input_scale=[0.3, 3.0])
    pol = pol.eval()
    plant = nldpc.LinearPlant([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]])
    return plant, pol, closed_loop_model(plant, pol)


def _pre_activation_signs(pol, x: list[Fr]) -> list[list[int]]:
    """Signs of the hidden pre-activations at ``x`` (exact), layer by layer."""
    d = describe_policy(pol)
    slope = Fr(float(d.activation["slope"])) if d.activation.name == "leaky_relu" else Fr(0)
    z = [x[j] / _fr(d.input_scale[j]) for j in range(d.nx)]
    signs = []
    for lin in d.layers[:-1]:
        W, b = _mat(lin.weight.detach()), [_fr(v) for v in lin.bias.detach()]
        pre = [sum(W[r][c] * z[c] for c in range(len(z))) + b[r] for r in range(len(W))]
        signs.append([1 if v > 0 else (-1 if v < 0 else 0) for v in pre])
        z = [v if v > 0 else slope * v for v in pre]
    return signs


@pytest.mark.parametrize("act", ["relu", "leaky_relu"])
def test_closed_loop_matrix_encloses_the_exact_matrix_for_every_plant_in_the_radius(act):
    plant, pol, cl = _loop(act, 3)
    rho = 1e-3
    ok, masks = _linear_box(cl, rho)
    assert ok
    Mc, Mr = _closed_loop_matrix(cl, masks)
    d = describe_policy(pol)
    slope = Fr(float(d.activation["slope"])) if act == "leaky_relu" else Fr(0)
    # the exact Jacobian of the net for the pattern at 0 (the masks the box proved)
    W0 = _mat(d.layers[0].weight.detach())
    s = [_fr(v) for v in d.input_scale]
    J = [[W0[i][j] / s[j] for j in range(2)] for i in range(len(W0))]
    for lin, m in zip(d.layers[1:], masks, strict=True):
        Dg = [Fr(1) if float(v) > 0 else slope for v in m]
        J = _mul(_mat(lin.weight.detach()), [[Dg[i] * J[i][j] for j in range(2)] for i in range(len(J))])
    K = _mat(d.base_gains[0].detach())
    J = [[J[0][j] + K[0][j] for j in range(2)]]
    A0, B0 = _mat(cl.A), _mat(cl.B)
    Ar, Br = _mat(cl.A_rad), _mat(cl.B_rad)
    C, R = _mat(Mc), _mat(Mr)
    for sa in itertools.product((-1, 1), repeat=6):  # every corner of the plant's radius (M is affine in A, B)
        A = [[A0[i][j] + sa[2 * i + j] * Ar[i][j] for j in range(2)] for i in range(2)]
        B = [[B0[i][0] + sa[4 + i] * Br[i][0]] for i in range(2)]
        M = [[A[i][j] + v for j, v in enumerate(row)] for i, row in enumerate(_mul(B, J))]
        for i in range(2):
            for j in range(2):
                assert abs(M[i][j] - C[i][j]) <= R[i][j], (sa, i, j, float(abs(M[i][j] - C[i][j]) - R[i][j]))
    # and the enclosure is tight: only the float32 radius of the plant and rounding
    assert float(Mr.max()) <= 1e-6


@pytest.mark.parametrize("act", ["relu", "leaky_relu"])
def test_linear_box_proves_a_fixed_pattern_only_where_it_is_fixed(act):
    plant, pol, cl = _loop(act, 4)
    ref = _pre_activation_signs(pol, [Fr(0), Fr(0)])
    assert all(v != 0 for layer in ref for v in layer)
    # for growing boxes, wherever _linear_box says "fixed", no vertex or sampled point of the box has
    # another sign; and it must say "not fixed" once a point of the box does
    g = torch.Generator().manual_seed(5)
    seen_false = False
    for rho in (1e-4, 1e-3, 1e-2, 0.05, 0.1, 0.3, 1.0, 3.0):
        ok, masks = _linear_box(cl, rho)
        pts = [[Fr(a) * _fr(rho), Fr(b) * _fr(rho)] for a, b in itertools.product((-1, 1), repeat=2)]
        pts += [[_fr(v) * _fr(rho) for v in row] for row in (2 * torch.rand(30, 2, generator=g, dtype=F64) - 1)]
        same = all(_pre_activation_signs(pol, x) == ref for x in pts)
        if ok:
            assert same, rho
            assert [[1 if float(v) > 0 else -1 for v in m] for m in masks] == ref
        seen_false |= not ok
    assert seen_false  # the boxes grow until the pattern changes


def test_linear_box_refuses_a_box_where_the_saturation_is_active():
    plant, pol, cl = _loop("relu", 3, sat="clamp")
    ok_small, _ = _linear_box(cl, 1e-4)
    assert ok_small
    # the unsaturated action |u0| grows linearly: find a box where it reaches the clamp at +-5 while the
    # hidden pattern is still fixed, by shrinking the clamp instead (same weights, u in +-1e-4)
    torch.manual_seed(3)
    pol2 = nldpc.MLPPolicy(2, 1, 1, layers=2, width=3, zero_at_origin=True, saturation="clamp",
                           u_lower=[-1e-6], u_upper=[1e-6], base_gains=np.array([[[-0.4, -0.9]]]),
                           input_scale=[0.3, 3.0]).eval()
    cl2 = closed_loop_model(plant, pol2)
    ok, _ = _linear_box(cl2, 1e-4)
    assert not ok  # |K x| alone reaches 1.3e-4 > 1e-6 at a vertex


def _inverse_exact(P: list[list[Fr]]) -> list[list[Fr]]:
    """Gauss-Jordan in exact rationals."""
    n = len(P)
    A = [row[:] + [Fr(int(i == j)) for j in range(n)] for i, row in enumerate(P)]
    for k in range(n):
        piv = next(i for i in range(k, n) if A[i][k] != 0)
        A[k], A[piv] = A[piv], A[k]
        A[k] = [v / A[k][k] for v in A[k]]
        for i in range(n):
            if i != k and A[i][k] != 0:
                A[i] = [a - A[i][k] * b for a, b in zip(A[i], A[k], strict=True)]
    return [row[n:] for row in A]


def _spd(n: int, cond: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    Q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=F64))[0]
    lam = torch.logspace(0, np.log10(cond), n, dtype=F64)
    P = (Q * lam) @ Q.T
    return 0.5 * (P + P.T)


@pytest.mark.parametrize(("n", "cond"), [(2, 10.0), (3, 1e6), (4, 1e10)])
def test_inverse_diagonal_bound_encloses_the_exact_inverse(n, cond):
    from nldpc.certificates.local import _inverse_diagonal_upper

    P = _spd(n, cond, seed=n)
    w = _inverse_diagonal_upper(P)
    exact = _inverse_exact(_mat(P))
    for i in range(n):
        assert _fr(w[i]) >= exact[i][i], (i, float(w[i]), float(exact[i][i]))
    assert torch.all(w <= torch.diagonal(torch.linalg.inv(P)) * (1 + 1e-3) + 1e-300)  # and not loose


def test_box_of_the_local_sublevel_set_does_not_trust_the_inverse(monkeypatch):
    """The closure searches V_loc's decrease on a box that must contain S = {x' P x <= beta}, i.e.
    half_i^2 >= beta (P^-1)_ii exactly. Before the fix the box came from numpy's inverse with a 2 %
    margin: an inverse routine 10 % off gave a box that misses part of S. Now it comes from proven
    bounds of (P^-1)_ii, sound for any approximate inverse."""
    from nldpc.certificates import local

    _, _, cl = _loop("relu", seed=0)
    Mc = torch.tensor([[0.5, 0.1], [0.0, 0.6]], dtype=F64)
    Mr = torch.zeros(2, 2, dtype=F64)
    kw = dict(rho=1e-6, ball=0.05, t0=0.0, time_limit=None, rtol=1e-3, seed=0, max_cells=2000)
    real_inv, real_search = torch.linalg.inv, local.search_level
    monkeypatch.setattr(torch.linalg, "inv", lambda A: 0.9 * real_inv(A))
    monkeypatch.setattr(np.linalg, "inv", lambda A: 0.9 * np.asarray(real_inv(torch.as_tensor(A))))
    boxes = []

    def spy(cl, V, lo, hi, **kw):
        boxes.append(hi.clone())
        return real_search(cl, V, lo, hi, **kw)

    monkeypatch.setattr(local, "search_level", spy)
    res = local.close_with_matrix(cl, Mc, Mr, **kw)
    assert res.verified and res.beta > 0 and len(boxes) == 1
    Pinv = _inverse_exact(_mat(torch.tensor(res.P, dtype=F64)))
    for i in range(2):
        assert _fr(boxes[0][i]) ** 2 >= Fr(res.beta) * Pinv[i][i], i


@pytest.mark.parametrize("lie", [0.9, 1.1])
def test_inverse_diagonal_bound_is_sound_for_an_inaccurate_inverse(monkeypatch, lie):
    from nldpc.certificates.local import _inverse_diagonal_upper

    P = _spd(3, 1e3, seed=5)
    real = torch.linalg.inv
    monkeypatch.setattr(torch.linalg, "inv", lambda A: lie * real(A))
    w = _inverse_diagonal_upper(P)
    exact = _inverse_exact(_mat(P))
    assert all(_fr(w[i]) >= exact[i][i] for i in range(3))


def _small_loop(*, bias: float = 0.5, sat: str = "none", zero: bool = True, act: str = "relu",
                with_policy: bool = False):
    """x+ = A x + B pi(x) with pi(x) = w2' act(W1 x + b) + K x (one hidden layer of 2 units);
    the first unit's kink is at x1 = -bias, the second is on at 0."""
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, activation_name=act, zero_at_origin=zero, saturation=sat,
                          u_lower=[-5.0], u_upper=[5.0], base_gains=np.array([[[-4.0, -3.0]]]))
    with torch.no_grad():
        lin1, lin2 = pol.net[0], pol.net[2]
        lin1.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
        lin1.bias.copy_(torch.tensor([bias, 0.25]))
        lin2.weight.copy_(torch.tensor([[0.01, -0.02]]))
        lin2.bias.zero_()
    plant = nldpc.LinearPlant([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]])
    cl = closed_loop_model(plant, pol.eval())
    return (cl, pol) if with_policy else cl


def _timed(f, **kw):
    import time

    t = time.perf_counter()
    res = f(**kw)
    return res, time.perf_counter() - t


@pytest.mark.parametrize(("case", "reason"), [
    ("tanh units", "the closed loop is not piecewise linear (needs relu/leaky_relu hidden units and clamp or no "
                   "saturation)"),
    ("tanh saturation", "the closed loop is not piecewise linear (needs relu/leaky_relu hidden units and clamp or "
                        "no saturation)"),
    ("biases, no zero_at_origin", "pi(0) = 0 is not guaranteed: the policy has biases but no zero_at_origin"),
    ("kink at 0", "no box around the origin with a fixed activation pattern (a unit is exactly at its kink at x = 0?)"),
])
def test_local_stability_refusals_are_exact(case, reason):
    """Every path that cannot close the ball says why, verbatim, and claims nothing."""
    from nldpc.certificates.local import local_stability

    cl = {"tanh units": lambda: _small_loop(act="tanh"), "tanh saturation": lambda: _small_loop(sat="tanh"),
          "biases, no zero_at_origin": lambda: _small_loop(zero=False),
          "kink at 0": lambda: _small_loop(bias=0.0)}[case]()
    res, wall = _timed(local_stability, cl=cl, ball=0.1, time_limit=None, max_cells=1000)
    assert res.verified is False and res.reason == reason
    assert isinstance(res.seconds, float) and 0.0 <= res.seconds <= wall


@pytest.mark.parametrize("sat", ["none", "clamp"])
def test_local_stability_halves_the_box_until_the_pattern_is_fixed(sat):
    """The first unit's kink lies at x1 = -0.01, inside the ball 0.1: the closure must shrink the box to
    rho = 0.05 / 2^3 = 0.00625 (the first half-width with a fixed pattern) and then close the ball with
    the exact local matrix A + B (w2' D W1 + K); no saturation and a clamp are both piecewise linear."""
    from nldpc.certificates.local import local_stability

    cl = _small_loop(bias=0.01, sat=sat)
    res, wall = _timed(local_stability, cl=cl, ball=0.05, time_limit=None, max_cells=200_000)
    assert res.rho == 0.05 / 8
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    gain = np.array([[0.01 * 1.0, -0.02 * 1.0]]) + np.array([[-4.0, -3.0]])  # both units on at 0
    np.testing.assert_allclose(np.asarray(res.M), A + B @ gain, rtol=0, atol=1e-7)
    assert res.verified, res.reason
    assert res.kind == "linear" and res.mu > 0 and res.beta > 0 and 0.0 <= res.seconds <= wall
    assert res.P is not None and np.all(np.linalg.eigvalsh(np.asarray(res.P)) > 0)


def _close(cl, Mc, Mr=None, **kw):
    from nldpc.certificates.local import close_with_matrix

    Mc = torch.as_tensor(Mc, dtype=F64)
    Mr = torch.zeros_like(Mc) if Mr is None else torch.as_tensor(Mr, dtype=F64)
    opts = dict(rho=1e-3, ball=0.02, t0=0.0, time_limit=None, rtol=1e-3, seed=0, max_cells=100_000)
    opts.update(kw)
    return close_with_matrix(cl, Mc, Mr, **opts)


def test_close_with_matrix_every_outcome_with_its_reason_and_record():
    cl = _small_loop(bias=0.5)
    M = np.asarray(cl.A, dtype=float) + np.asarray(cl.B, dtype=float) @ np.array([[0.01 - 4.0, -0.02 - 3.0]])
    # spectral radius exactly 1 is not Schur (a strict inequality)
    r = _close(cl, [[1.0, 0.0], [0.0, 0.5]])
    assert r.verified is False and r.reason == "the local closed-loop matrix is not Schur (spectral radius 1)"
    assert r.spectral_radius == 1.0 and r.P == () and r.M == ((1.0, 0.0), (0.0, 0.5))
    # an enclosure too wide for a robust decrease
    r = _close(cl, 0.5 * np.eye(2), 0.6 * np.ones((2, 2)))
    assert r.verified is False and r.reason == "the local decrease could not be proven robustly (mu <= 0)"
    assert r.mu <= 0 and len(r.P) == 2 and r.M_radius == pytest.approx(1.2, rel=1e-12)
    # the exact matrix: V_loc decreases on S outside N (the search), kind passed through
    r = _close(cl, M, kind="jacobian")
    assert r.verified and r.reason.startswith("V_loc decreases on S outside the box |x|_inf <= rho (")
    assert r.kind == "jacobian" and r.rho == 1e-3 and r.mu > 0 and r.beta > 0
    P = np.asarray(r.P)
    np.testing.assert_allclose(M.T @ P @ M - P, -np.eye(2), atol=1e-9)  # the local Lyapunov equation, Q = I
    corners = np.array(list(itertools.product((-0.02, 0.02), repeat=2)))
    assert r.beta >= max(c @ P @ c for c in corners)  # S contains the ball
    # a cell limit too small to cover S
    r = _close(cl, M, max_cells=3)
    assert r.verified is False and r.reason == "cell limit reached before S was covered"
    assert len(r.P) == 2 and r.beta > 0 and r.mu > 0  # the record of what was tried
    # N so large that S lies inside it: no search
    r = _close(cl, M, rho=10.0)
    assert r.verified and r.reason == "S lies inside the box |x|_inf <= rho"
    # a claimed matrix that is not the loop's: V_loc of the claimed matrix fails on the real loop
    fast = _close(_small_loop(bias=0.5), 0.1 * np.eye(2), ball=0.05)
    assert fast.verified is False and fast.reason == "V_loc does not decrease on all of S (counterexample found)"


def test_robust_decrease_is_as_tight_as_its_best_bound():
    """_robust_decrease returns the best of three sound bounds. With a perturbation in one entry the
    entrywise bound is exact: M = diag(0.5 + d, 0.5), |d| <= 0.1, P = I gives max lambda(M'M - I) =
    0.6^2 - 1, so mu = 0.64, while the norm bound alone gives 0.536. A second case checks the value
    against the sign-pattern formula computed here (numpy, with a small allowance for the rounding
    pads)."""
    from nldpc.certificates.local import _robust_decrease

    P = torch.eye(2, dtype=F64)
    mu = _robust_decrease(torch.diag(torch.tensor([0.5, 0.5], dtype=F64)),
                          torch.tensor([[0.1, 0.0], [0.0, 0.0]], dtype=F64), P)
    assert 0.64 * (1 - 2e-9) <= mu <= 0.64  # the result keeps a relative 1e-9 of room
    Mc = np.array([[0.6, 0.3], [-0.2, 0.4]])
    Mr = np.array([[0.0, 0.05], [0.02, 0.0]])
    Pn = np.array([[2.0, 0.5], [0.5, 1.0]])
    S = Mc.T @ Pn @ Mc - Pn
    G = np.abs(Pn @ Mc)
    N = Mr.T @ G + G.T @ Mr + Mr.T @ np.abs(Pn) @ Mr
    sign = max(np.linalg.eigvalsh(S + np.outer(s, s) * N).max() for s in ([1, 1], [1, -1]))
    perron = np.linalg.eigvalsh(S).max() + np.linalg.eigvalsh(N).max()
    assert sign < perron - 1e-3  # the case separates the two bounds
    got = _robust_decrease(torch.tensor(Mc, dtype=F64), torch.tensor(Mr, dtype=F64), torch.tensor(Pn, dtype=F64))
    assert -sign * (1 - 2e-9) - 1e-12 <= got <= -sign + 1e-12


@pytest.mark.parametrize("seed", range(6))
def test_robust_decrease_covers_the_rounding_of_a_nearly_cancelling_s(seed):
    """M = c I with c = 1 - 2^-40: S = M'PM - P = (c^2 - 1) P cancels all but ~2^-39 of P, so the
    float S errs by about 2^-14 of itself, far beyond the result's relative 1e-9 room. mu must still
    satisfy P - M'PM - mu I >= 0 in exact arithmetic (the error term of S is what covers it)."""
    from nldpc.certificates.local import _robust_decrease

    P = _spd(3, 50.0, seed=seed) * 1e3
    c = 1.0 - 2.0**-40
    Mc = c * torch.eye(3, dtype=F64)
    mu = _robust_decrease(Mc, torch.zeros(3, 3, dtype=F64), P)
    Pe, ce = _mat(P), _fr(c)
    D = [[Pe[i][j] * (1 - ce * ce) - (Fr(mu) if i == j else 0) for j in range(3)] for i in range(3)]
    assert _psd_exact(D), (seed, mu)
    assert mu > 0


def test_robust_decrease_sign_patterns_in_four_dimensions():
    from nldpc.certificates.local import _robust_decrease

    Mr = torch.zeros(4, 4, dtype=F64)
    Mr[0, 0] = 0.1
    mu = _robust_decrease(0.5 * torch.eye(4, dtype=F64), Mr, torch.eye(4, dtype=F64))
    assert 0.64 * (1 - 2e-9) <= mu <= 0.64


@pytest.mark.parametrize("sat", ["none", "clamp"])
def test_local_stability_accepts_a_policy_whose_biases_are_all_zero(sat):
    """No zero_at_origin is needed when every bias is exactly 0 (pi(0) = 0 holds by construction): a
    linear policy without hidden layers closes the ball; only a non-zero bias is refused."""
    from nldpc.certificates.local import local_stability

    pol = nldpc.MLPPolicy(2, 1, 1, layers=0, zero_at_origin=False, saturation=sat,
                          u_lower=[-5.0], u_upper=[5.0], base_gains=np.array([[[-4.0, -3.0]]]))
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[0.01, -0.02]]))
        pol.net[0].bias.zero_()
    plant = nldpc.LinearPlant([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]])
    res = local_stability(closed_loop_model(plant, pol.eval()), ball=0.05, time_limit=None, max_cells=200_000)
    assert res.verified, res.reason
    with torch.no_grad():
        pol.net[0].bias.fill_(1e-3)
    res = local_stability(closed_loop_model(plant, pol.eval()), ball=0.05, time_limit=None, max_cells=200_000)
    assert not res.verified and res.reason.startswith("pi(0) = 0 is not guaranteed")


def test_inverse_diagonal_bound_with_a_poor_inverse_is_sound_or_refused(monkeypatch):
    """P = diag(1, 100), so |P^-1|_F is about (P^-1)_11: the radius |X|_F e / (1 - e) decides the bound
    alone. An inverse 30 % low (e = 0.42) still gives a bound above the exact diagonal; one 60 % low
    (e = 1.04 > 1/2) is refused with the exact message."""
    from nldpc.certificates.local import _inverse_diagonal_upper

    P = torch.diag(torch.tensor([1.0, 100.0], dtype=F64))
    real = torch.linalg.inv
    monkeypatch.setattr(torch.linalg, "inv", lambda A: 0.7 * real(A))
    w = _inverse_diagonal_upper(P)
    assert float(w[0]) >= 1.0 and float(w[1]) >= 0.01
    monkeypatch.setattr(torch.linalg, "inv", lambda A: 0.4 * real(A))
    with pytest.raises(ValueError, match=r"^P is too ill-conditioned for a rigorous inverse bound$"):
        _inverse_diagonal_upper(P)


@pytest.mark.parametrize("act", ["relu", "leaky_relu"])
def test_closed_loop_matrix_with_a_unit_that_is_off_at_the_origin(act):
    """The first unit's pre-activation at 0 is -0.5 (off), the second's +0.25 (on): the local matrix
    is A + B (w2' D W1 + K) with D = diag(slope_off, 1), slope_off = 0 for ReLU and the stored
    negative slope for LeakyReLU; the enclosure must contain it exactly."""
    cl, pol = _small_loop(bias=-0.5, act=act, with_policy=True)
    ok, masks = _linear_box(cl, 0.1)
    assert ok and [float(v) for v in masks[0]] == [0.0, 1.0]
    Mc, Mr = _closed_loop_matrix(cl, masks)
    slope = Fr(float(describe_policy(pol).activation["slope"])) if act == "leaky_relu" else Fr(0)
    w2 = [_fr(torch.tensor(v, dtype=torch.float32)) for v in (0.01, -0.02)]
    J = [w2[0] * slope, w2[1]]  # W1 = I, unit 1 off (slope), unit 2 on (1)
    K = [Fr(-4), Fr(-3)]
    A, B = _mat(cl.A), _mat(cl.B)
    C, R = _mat(Mc), _mat(Mr)
    for i in range(2):
        for j in range(2):
            exact = A[i][j] + B[i][0] * (J[j] + K[j])
            assert abs(exact - C[i][j]) <= R[i][j], (act, i, j)


def test_linear_box_refuses_a_box_where_only_the_upper_clamp_is_reached():
    """u_upper = 1e-6, u_lower = -5: on |x| <= 1e-4 the action reaches the upper clamp only."""
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, zero_at_origin=True, saturation="clamp",
                          u_lower=[-5.0], u_upper=[1e-6], base_gains=np.array([[[-4.0, -3.0]]]))
    plant = nldpc.LinearPlant([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]])
    cl = closed_loop_model(plant, pol.eval())
    assert _linear_box(cl, 1e-9)[0]
    assert not _linear_box(cl, 1e-4)[0]  # |K x| reaches 7e-4 > 1e-6 at a vertex, -7e-4 > -5 at the other


def test_linear_box_uses_the_half_width_in_float64():
    """A kink at x1 = -0.69999999 (w, s, b found by a search over float32 values) lies between the
    float32 rounding of 0.7 (0.699999988) and 0.7: the box |x| <= 0.7 crosses it."""
    w, s, b = 4.1597161293029785, 2.7644400596618652, 1.053305983543396
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=1, zero_at_origin=True, saturation="none",
                          u_lower=[-5.0], u_upper=[5.0], input_scale=[s, 1.0])
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[w, 0.0]]))
        pol.net[0].bias.fill_(b)
        pol.net[2].weight.fill_(0.1)
    cl = closed_loop_model(nldpc.LinearPlant([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]]), pol.eval())
    kink = Fr(b) * Fr(s) / Fr(w)
    assert Fr(float(np.float32(0.7))) < kink < Fr(0.7)
    assert not _linear_box(cl, 0.7)[0]
    assert _linear_box(cl, 0.69999998)[0]


def test_perron_bound_of_a_matrix_whose_largest_entry_is_one():
    from nldpc.certificates.local import _perron_upper

    N = torch.tensor([[1.0, 0.5], [0.5, 0.25]], dtype=F64)  # lambda_max = 1.25 exactly
    b = _perron_upper(N)
    assert 1.25 <= b <= 1.25 * (1 + 1e-5)
    assert _perron_upper(torch.zeros(3, 3, dtype=F64)) == 0.0


def test_close_with_matrix_refuses_when_the_box_of_s_is_not_proven(monkeypatch):
    """An inverse routine 60 % off leaves (P^-1)_ii unproven: the closure refuses, verbatim, claims nothing."""
    cl = _small_loop(bias=0.5)
    real = torch.linalg.inv
    monkeypatch.setattr(torch.linalg, "inv", lambda A: 0.4 * real(A))
    r = _close(cl, [[0.5, 0.1], [0.0, 0.6]])
    assert r.verified is False
    assert r.reason == ("the box around S = {V_loc <= beta} is not proven: P is too ill-conditioned for a "
                        "rigorous inverse bound")


@pytest.mark.parametrize("off", [0.3, -0.3])
def test_local_sublevel_set_contains_every_corner_of_the_ball(off):
    """beta is V_loc's maximum over all 2^n corners of the ball (V_loc is convex): with a coupled M the
    largest corner has mixed signs for one sign of the coupling and equal signs for the other."""
    cl = _small_loop(bias=0.5)
    r = _close(cl, [[0.5, off], [0.0, 0.5]], ball=0.02)
    P = [[Fr(v) for v in row] for row in r.P]
    corners = [[Fr(a) * _fr(0.02), Fr(b) * _fr(0.02)] for a, b in itertools.product((-1, 1), repeat=2)]
    worst = max(sum(c[i] * P[i][j] * c[j] for i in range(2) for j in range(2)) for c in corners)
    assert Fr(r.beta) >= worst
    assert r.beta <= float(worst) * (1 + 1e-6)
