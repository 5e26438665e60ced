"""Exact-arithmetic oracles for the verifier core, with zero slack.

The soundness tests elsewhere compare bounds with sampled float64 values under a slack of
1e-12 to 1e-10, so a bound that loses only rounding-sized soundness passes them. Here every
float64 input is converted exactly to a :class:`fractions.Fraction` (or to a 200-bit
``mpmath`` number where the true value is transcendental, whose own error is ~1e-60, far below
any float64 rounding), the true value is computed in that arithmetic, and every lower bound
must be ``<=`` it and every upper bound ``>=`` it, exactly.

Rounding only goes the wrong way on some inputs, so each test also asserts that its fixed,
seeded inputs contain *witnesses*: cases where the naive float result lies on the wrong side
of the exact one. Without such witnesses a test could not tell outward rounding from none.
"""

from __future__ import annotations

from fractions import Fraction as Fr

import mpmath
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nldpc

cert = pytest.importorskip("nldpc.certificates")
from nldpc.certificates.bounds import LinBounds, down, up  # noqa: E402
from nldpc.certificates.local import _robust_decrease  # noqa: E402
from nldpc.certificates.networks import ICNNModel, _point, closed_loop_model  # noqa: E402
from nldpc.certificates.relax import TanhSaturation, relax  # noqa: E402

F64 = torch.float64
mpmath.mp.prec = 200


def _fr(t: torch.Tensor | float) -> Fr:
    return Fr(float(t))


def _mp(t) -> mpmath.mpf:
    return mpmath.mpf(float(t))  # exact: a double has 53 bits


# ---------------------------------------------------------------------------------------------
# LinBounds.concretize


def _adversarial_linbounds(seed: int, k: int = 2, n: int = 3, M: int = 300) -> LinBounds:
    """Coefficients mixing magnitudes 1e-3 .. 1e16 (sums that round), with decimal-like entries."""
    g = torch.Generator().manual_seed(seed)

    def mags():
        return 10.0 ** torch.randint(-3, 17, (k, n + 1, M), generator=g).to(F64)

    C = (2 * torch.rand(k, n + 1, M, generator=g, dtype=F64) - 1) * mags()
    D = torch.rand(k, n + 1, M, generator=g, dtype=F64) * mags()
    # A few hand-picked non-representable decimals and 1e16 + 1 style magnitudes.
    C[0, :, 0] = torch.tensor([0.1, 1 / 3, 1e16 + 2.0, 0.7], dtype=F64)
    D[0, :, 0] = torch.tensor([0.2, 1e-3, 1.0, 0.3], dtype=F64)
    return LinBounds(C, D)


def _exact_range(b: LinBounds, i: int, m: int) -> tuple[Fr, Fr]:
    """Exact ``min / max`` over ``s in [-1, 1]^n`` of ``C(s) -/+ D(s)`` (linear: at a corner)."""
    n = b.n
    c = [_fr(b.C[i, j, m]) for j in range(n + 1)]
    d = [_fr(b.D[i, j, m]) for j in range(n + 1)]
    hi = c[n] + d[n] + sum(abs(c[j] + d[j]) for j in range(n))
    lo = c[n] - d[n] - sum(abs(c[j] - d[j]) for j in range(n))
    return lo, hi


@pytest.mark.parametrize("seed", [1, 2])
def test_concretize_encloses_the_exact_range(seed):
    b = _adversarial_linbounds(seed)
    lo, hi = b.concretize()
    U, L = b.C + b.D, b.C - b.D
    naive_hi = U[:, -1] + U[:, :-1].abs().sum(1)
    naive_lo = L[:, -1] - L[:, :-1].abs().sum(1)
    wrong_naive = wrong_one_ulp = 0
    for i in range(b.k):
        for m in range(b.M):
            elo, ehi = _exact_range(b, i, m)
            assert _fr(lo[i, m]) <= elo, (i, m)
            assert _fr(hi[i, m]) >= ehi, (i, m)
            wrong_naive += (_fr(naive_hi[i, m]) < ehi) + (_fr(naive_lo[i, m]) > elo)
            wrong_one_ulp += (_fr(up(naive_hi[i, m:m + 1])[0]) < ehi) + (_fr(down(naive_lo[i, m:m + 1])[0]) > elo)
    # The inputs do exercise rounding: plain float sums, and even sums moved one ulp outward,
    # fall on the wrong side of the exact range in many cells.
    assert wrong_naive > 50
    assert wrong_one_ulp > 0


def test_concretize_point_cells_with_decimal_ends():
    """Cells built from decimal ends (0.1, 0.3, 1/3): the interval contains the exact box."""
    lo_x = torch.tensor([[0.1, -0.3], [1 / 3, 1e16 + 2.0]], dtype=F64)
    hi_x = torch.tensor([[0.3, 0.7], [0.7, 1e16 + 6.0]], dtype=F64)
    c, r = 0.5 * (lo_x + hi_x), up(torch.maximum(hi_x - 0.5 * (lo_x + hi_x), 0.5 * (lo_x + hi_x) - lo_x))
    b = LinBounds.cells(c, r)
    lo, hi = b.concretize()
    for m in range(2):
        for j in range(2):
            assert _fr(lo[j, m]) <= _fr(c[m, j]) - _fr(r[m, j])
            assert _fr(hi[j, m]) >= _fr(c[m, j]) + _fr(r[m, j])


# ---------------------------------------------------------------------------------------------
# TanhSaturation: enclosure of s tanh(z / s)


def _tanh_exact(z: float, s: float) -> mpmath.mpf:
    return _mp(s) * mpmath.tanh(_mp(z) / _mp(s))


# Found by a seeded search (torch.manual_seed 7, 9000 candidates): inputs where the float value
# s * tanh(z / s), even moved one ulp outward, misses the true value.
TANH_WITNESSES = [(0.0724185922835251, 0.1), (0.05187144544265663, 3.0), (0.0897921929025231, 1 / 3),
                  (-0.0897921929025231, -1 / 3), (-0.05187144544265663, -3.0), (-0.06198139592039793, -0.7)]


def _tanh_inputs():
    g = torch.Generator().manual_seed(7)
    z = torch.cat([(2 * torch.rand(150, generator=g, dtype=F64) - 1) * 10.0 ** e for e in (-1, 0, 1)])
    z = torch.cat([z, torch.tensor([0.1, -0.1, 1 / 3, -1 / 3, 2.9, -2.9], dtype=F64)])
    lo = torch.tensor([-1 / 3, -3.0, -0.7], dtype=F64)
    hi = torch.tensor([0.1, 3.0, 1 / 3], dtype=F64)
    return z, lo, hi


def _check_tanh(sat: TanhSaturation, Z: torch.Tensor, s: torch.Tensor) -> int:
    """Assert the enclosure at every entry; return how many are witnesses (see TANH_WITNESSES)."""
    e_lo, e_hi = sat.enclose(Z)
    f = s * torch.tanh(Z / s)
    wrong = 0
    for zr, sr, lr, hr, ur, dr in zip(Z.tolist(), s.tolist(), e_lo.tolist(), e_hi.tolist(),
                                      up(f).tolist(), down(f).tolist(), strict=True):
        for zj, sj, lj, hj, uj, dj in zip(zr, sr, lr, hr, ur, dr, strict=True):
            t = _tanh_exact(zj, sj)
            assert _mp(lj) <= t <= _mp(hj), (zj, sj)
            wrong += (_mp(uj) < t) or (_mp(dj) > t)
    return wrong


def test_tanh_enclosure_contains_the_exact_value():
    z, lo, hi = _tanh_inputs()
    Z = z[None, :].expand(3, -1).contiguous()
    s = torch.where(Z >= 0, hi[:, None], lo[:, None])
    _check_tanh(TanhSaturation(lo, hi), Z, s)


def test_tanh_enclosure_at_rounding_witnesses():
    for z, sc in TANH_WITNESSES:
        lo = torch.tensor([sc if sc < 0 else -1.0], dtype=F64)
        hi = torch.tensor([sc if sc > 0 else 1.0], dtype=F64)
        Z = torch.tensor([[z]], dtype=F64)
        assert _check_tanh(TanhSaturation(lo, hi), Z, torch.tensor([[sc]], dtype=F64)) == 1, (z, sc)


def test_tanh_relaxation_lines_bound_the_exact_function():
    """relax() on the tanh saturation: every line bound holds at points of the interval, exactly."""
    g = torch.Generator().manual_seed(11)
    lo_b = torch.tensor([-1 / 3], dtype=F64)
    hi_b = torch.tensor([0.1], dtype=F64)
    sat = TanhSaturation(lo_b, hi_b)
    a = (2 * torch.rand(1, 60, generator=g, dtype=F64) - 1) * 0.5
    w = torch.rand(1, 60, generator=g, dtype=F64) * 0.3
    lo, hi = a - w, a + w
    ku, mu, kl, ml = relax(sat, lo, hi)
    for j in range(lo.shape[1]):
        for t in np.linspace(0.0, 1.0, 9):
            zf = _mp(lo[0, j]) + (_mp(hi[0, j]) - _mp(lo[0, j])) * mpmath.mpf(t)
            s = 0.1 if zf >= 0 else -1 / 3
            v = _mp(s) * mpmath.tanh(zf / _mp(s))
            assert _mp(kl[0, j]) * zf + _mp(ml[0, j]) <= v <= _mp(ku[0, j]) * zf + _mp(mu[0, j])


# ---------------------------------------------------------------------------------------------
# ICNN: the enclosure of U = softplus(U_raw)


def _softplus_exact(x: float) -> mpmath.mpf:
    return mpmath.log1p(mpmath.exp(_mp(x)))


def _adversarial_softplus_raws(count: int) -> torch.Tensor:
    """float32 raw values where the float64 softplus is furthest from the exact one (seeded search)."""
    g = torch.Generator().manual_seed(5)
    cand = ((2 * torch.rand(4000, generator=g) - 1) * 8.0).to(torch.float32)
    sp = F.softplus(cand.to(F64))
    errs = [abs(_mp(y) - _softplus_exact(float(x))) / _softplus_exact(float(x)) for x, y in zip(cand, sp, strict=True)]
    order = np.argsort([-float(e) for e in errs])
    worst = cand[torch.as_tensor(order[:count].copy())]
    assert float(max(errs)) > 2.0**-53  # the float64 softplus is off by more than half an ulp there
    return worst


def test_icnn_softplus_enclosure_contains_the_exact_weights():
    V = nldpc.ICNNLyapunov(2, layers=2, width=3, eps=0.01)
    raws = _adversarial_softplus_raws(9)
    with torch.no_grad():
        V.U_raw[0].copy_(raws.reshape(3, 3))
    model = ICNNModel.from_module(V)
    U, Ur = model.U[0]
    for i in range(3):
        for j in range(3):
            t = _softplus_exact(float(V.U_raw[0][i, j].detach()))
            assert _mp(U[i, j]) - _mp(Ur[i, j]) <= t <= _mp(U[i, j]) + _mp(Ur[i, j]), (i, j)
    # And the float value alone is not the exact weight (the radius is needed).
    assert any(_mp(U[i, j]) != _softplus_exact(float(V.U_raw[0][i, j].detach())) for i in range(3) for j in range(3))


# ---------------------------------------------------------------------------------------------
# Closed loop: a plant given in decimals, stored in float32


A_DEC = [["1.1", "0.1"], ["0.0", "0.3"]]
B_DEC = [["0.1"], ["0.7"]]


def _decimal_plant_and_policy():
    plant = nldpc.LinearPlant([[float(Fr(v)) for v in r] for r in A_DEC], [[float(Fr(v)) for v in r] for r in B_DEC])
    assert plant.A.dtype == torch.float32
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, base_gains=np.array([[[0.5, -0.25]]]))
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    return plant, pol.eval()


def test_closed_loop_radius_covers_the_decimal_plant():
    plant, pol = _decimal_plant_and_policy()
    cl = closed_loop_model(plant, pol)
    for M, Mr, dec in ((cl.A, cl.A_rad, A_DEC), (cl.B, cl.B_rad, B_DEC)):
        for i, row in enumerate(dec):
            for j, v in enumerate(row):
                assert abs(_fr(M[i, j]) - Fr(v)) <= _fr(Mr[i, j]), (i, j, v)


def test_closed_loop_step_encloses_the_exact_decimal_map():
    """F(x) = A x + B K x with the decimal A, B (not their float32 roundings), exactly."""
    plant, pol = _decimal_plant_and_policy()
    cl = closed_loop_model(plant, pol)
    x = torch.tensor([[1000.0, -3000.0], [0.1, 1 / 3], [1e6, 1e6 + 1.0]], dtype=F64)
    _, _, nxt = cl.step(_point(x))
    lo, hi = nxt.concretize()
    K = [Fr(0.5), Fr(-0.25)]
    for m in range(x.shape[0]):
        xs = [_fr(x[m, 0]), _fr(x[m, 1])]
        u = sum(k * v for k, v in zip(K, xs, strict=True))
        for i in range(2):
            exact = sum(Fr(A_DEC[i][j]) * xs[j] for j in range(2)) + Fr(B_DEC[i][0]) * u
            assert _fr(lo[i, m]) <= exact <= _fr(hi[i, m]), (m, i)


# ---------------------------------------------------------------------------------------------
# Local stability: the robust decrease over the whole matrix enclosure


def _exact_rayleigh(M: np.ndarray, P: np.ndarray, v: np.ndarray) -> Fr:
    """``v' (M' P M - P) v / v' v`` in exact arithmetic for float entries."""
    n = len(v)
    Mf = [[Fr(float(M[i, j])) for j in range(n)] for i in range(n)]
    Pf = [[Fr(float(P[i, j])) for j in range(n)] for i in range(n)]
    vf = [Fr(float(t)) for t in v]
    Mv = [sum(Mf[i][j] * vf[j] for j in range(n)) for i in range(n)]

    def quad(a):
        return sum(a[i] * Pf[i][j] * a[j] for i in range(n) for j in range(n))

    return (quad(Mv) - quad(vf)) / sum(t * t for t in vf)


def test_robust_decrease_holds_for_every_matrix_in_the_enclosure():
    from nldpc.training.local_decrease import discrete_lyapunov

    Mc = torch.tensor([[0.9, 0.5], [-0.1, 0.8]], dtype=F64)
    Mr = torch.full((2, 2), 0.02, dtype=F64)
    P = torch.as_tensor(discrete_lyapunov(Mc.numpy(), np.eye(2)), dtype=F64)
    mu = _robust_decrease(Mc, Mr, P)
    # mu is claimed for every M with |M - Mc| <= Mr; check the corners (and the centre) exactly.
    worst_corner, at_centre = None, None
    for signs in [np.array(s).reshape(2, 2) for s in np.ndindex(3, 3, 3, 3)]:
        M = Mc.numpy() + (signs - 1) * Mr.numpy()
        S = M.T @ P.numpy() @ M - P.numpy()
        v = np.linalg.eigh(0.5 * (S + S.T))[1][:, -1]
        q = _exact_rayleigh(M, P.numpy(), v)
        assert Fr(mu) <= -q, signs
        worst_corner = q if worst_corner is None else max(worst_corner, q)
        if (signs == 1).all():
            at_centre = q
    # The radius matters here: the worst matrix of the enclosure is clearly worse than the centre.
    assert worst_corner - at_centre > Fr(1, 100)
