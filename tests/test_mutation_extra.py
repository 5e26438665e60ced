"""Tests written to kill the survivors of the mutmut run (see tests/MUTANTS.md, "mutmut").

Each check is exact: float64 inputs and outputs are converted to :class:`fractions.Fraction` and
compared with the true value, or with the a-priori rounding bound the module documents
(Higham's ``gamma_n = n u / (1 - n u)`` for any summation order), with zero slack.
"""

from __future__ import annotations

from fractions import Fraction as Fr

import pytest
import torch

from nldpc.certificates.bounds import imatmul

F64 = torch.float64
U = Fr(1, 2**53)


def _higham(n: int) -> Fr:
    """Higham's gamma_n: ``|fl(a . b) - a . b| <= gamma_n |a| . |b|`` for any order of an n-term sum."""
    return n * U / (1 - n * U)


def _fr(t: torch.Tensor) -> list:
    """A tensor as nested lists of exact Fractions."""
    if t.dim() == 0:
        return Fr(float(t))
    return [_fr(x) for x in t]


def _as_matrix(t: torch.Tensor) -> torch.Tensor:
    return t[None] if t.dim() == 1 else t


# (p, q, r) with p = None for a vector left factor; the radii scale relative to the centres
CASES = [((2, 7, 3), 1e-6), ((None, 5, 2), 1e-6), ((1, 9, 2), 0.0), ((2, 2, 3), 0.0), ((3, 2, 2), 10.0),
         ((2, 3, 1), 1e3)]


@pytest.mark.parametrize(("shape", "rad"), CASES)
def test_imatmul_encloses_every_product_and_covers_any_rounding(shape, rad):
    p, q, r = shape
    g = torch.Generator().manual_seed(q + r)
    a_shape = (q,) if p is None else (p, q)
    # Decimal-like centres (inexact products and sums), radii from 0 to 1e3 times them.
    Ac = torch.round((2 * torch.rand(a_shape, generator=g, dtype=F64) - 1) * 1e4) / 1e3
    Bc = torch.round((2 * torch.rand(q, r, generator=g, dtype=F64) - 1) * 1e4) / 7e2
    Ar = rad * torch.rand(a_shape, generator=g, dtype=F64)
    Br = rad * torch.rand(q, r, generator=g, dtype=F64)
    C, R = imatmul(Ac, Ar, Bc, Br)
    assert C.shape == R.shape == ((r,) if p is None else (p, r))
    Ac2, Ar2, C2, R2 = (_fr(_as_matrix(t)) for t in (Ac, Ar, C, R))
    Bc2, Br2 = _fr(Bc), _fr(Br)
    inexact = 0
    for i in range(len(Ac2)):
        for k in range(r):
            lo = hi = Fr(0)
            base = mag = Fr(0)
            for j in range(q):
                a, ar, b, br = Ac2[i][j], Ar2[i][j], Bc2[j][k], Br2[j][k]
                ends = [x * y for x in (a - ar, a + ar) for y in (b - br, b + br)]
                lo, hi = lo + min(ends), hi + max(ends)
                base += abs(a) * br + ar * (abs(b) + br)
                mag += abs(a) * abs(b)
            exact_centre = sum(Ac2[i][j] * Bc2[j][k] for j in range(q))
            inexact += C2[i][k] != exact_centre
            # Every product A B of the intervals lies in [C - R, C + R] (exact hull: endpoint products).
            assert C2[i][k] - R2[i][k] <= lo and C2[i][k] + R2[i][k] >= hi, (i, k)
            # The radius covers the worst rounding of the centre product in any summation order, not
            # only the order this machine's BLAS happens to use ...
            assert R2[i][k] >= base + _higham(q) * mag, (i, k)
            # ... and stays tight: no more than the documented slack (twice gamma) on top.
            assert R2[i][k] <= (base + 2 * _higham(q + 2) * mag) * (1 + 4 * _higham(q + 4)) + Fr(2.0**-1000), (i, k)
    assert inexact > 0  # the centres do round: the test can tell a rounding slack from none


# ---------------------------------------------------------------------------------------------
# LinBounds.add: the band of z + w contains the exact sum of the two bands, for every s in the box


def _band_min(coef: list[Fr]) -> Fr:
    """Exact minimum over ``s in [-1, 1]^n`` of ``coef[:n] . s + coef[n]``."""
    return coef[-1] - sum(abs(c) for c in coef[:-1])


def _random_linbounds(g: torch.Generator, k: int, n: int, M: int):
    from nldpc.certificates.bounds import LinBounds

    def mags():
        return 10.0 ** torch.randint(-3, 17, (k, n + 1, M), generator=g).to(F64)

    C = (2 * torch.rand(k, n + 1, M, generator=g, dtype=F64) - 1) * mags()
    D = torch.rand(k, n + 1, M, generator=g, dtype=F64) * mags()
    return LinBounds(C, D)


@pytest.mark.parametrize("seed", [3, 4])
def test_linbounds_add_contains_the_exact_sum(seed):
    g = torch.Generator().manual_seed(seed)
    k, n, M = 2, 3, 60
    a, b = _random_linbounds(g, k, n, M), _random_linbounds(g, k, n, M)
    b = type(b)(b.C, b.D * 1e-6)  # masses unequal in both directions across cells
    out = a.add(b)
    rounded = 0
    for i in range(k):
        for m in range(M):
            ac, ad, bc, bd, oc, od = ([Fr(float(x)) for x in t[i, :, m]] for t in (a.C, a.D, b.C, b.D, out.C, out.D))
            cols = list(zip(oc, od, ac, ad, bc, bd, strict=True))
            upper = [o1 + o2 - (x1 + x2 + y1 + y2) for o1, o2, x1, x2, y1, y2 in cols]
            lower = [(x1 - x2 + y1 - y2) - (o1 - o2) for o1, o2, x1, x2, y1, y2 in cols]
            assert _band_min(upper) >= 0 and _band_min(lower) >= 0, (i, m)
            rounded += any(o != x + y for o, x, y in zip(oc, ac, bc, strict=True))
    assert rounded > M  # the coefficient sums do round: the slack is what keeps the band sound


# ---------------------------------------------------------------------------------------------
# quad_diff_upper: never below y' P y - x' P x, evaluated exactly at points of each cell


def _quad_case(seed: int, n: int = 2, M: int = 12):
    from nldpc.certificates.bounds import LinBounds

    g = torch.Generator().manual_seed(seed)
    centre = torch.round((2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * 1e3) / 7e2
    radius = torch.rand(M, n, generator=g, dtype=F64) * 0.3 + 1e-3
    xb = LinBounds.cells(centre, radius)
    A = torch.tensor([[0.9, 0.1], [-0.2, 0.7]], dtype=F64) + 0.3 * torch.rand(n, n, generator=g, dtype=F64)
    yb = xb.affine(A, torch.full((n,), 0.01, dtype=F64))  # a linear closed loop with a small offset
    R = torch.rand(n, n, generator=g, dtype=F64)
    P = R @ R.T + 0.1 * torch.eye(n, dtype=F64)
    return xb, yb, P


def _points(n: int, g: torch.Generator, count: int) -> list[list[Fr]]:
    corners = [[Fr(1 if (c >> j) & 1 else -1) for j in range(n)] for c in range(2 ** n)]
    rand = (2 * torch.rand(count, n, generator=g, dtype=F64) - 1).tolist()
    return corners + [[Fr(0)] * n] + [[Fr(v) for v in row] for row in rand]


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_quad_diff_upper_is_never_below_the_exact_difference(seed):
    from nldpc.certificates.bounds import quad_diff_upper

    xb, yb, P = _quad_case(seed)
    ub = quad_diff_upper(P, xb, yb)
    n, M = xb.n, xb.M
    Pf = [[Fr(float(P[i, j])) for j in range(n)] for i in range(n)]
    g = torch.Generator().manual_seed(100 + seed)
    pts = _points(n, g, 12)

    def quad(v):
        return sum(v[i] * Pf[i][j] * v[j] for i in range(n) for j in range(n))

    def values(b, m, s):
        # the band's centre and deviation at s; the quantity may be anywhere within centre -/+ deviation
        out = []
        for i in range(b.k):
            c = sum(Fr(float(b.C[i, j, m])) * s[j] for j in range(n)) + Fr(float(b.C[i, n, m]))
            d = sum(Fr(float(b.D[i, j, m])) * s[j] for j in range(n)) + Fr(float(b.D[i, n, m]))
            out.append((c, d))
        return out

    tight = 0
    for m in range(M):
        bound = Fr(float(ub[m]))
        best = None
        for s in pts:
            xs, ys = values(xb, m, s), values(yb, m, s)
            for sign in (-1, 0, 1):
                x = [c for c, _ in xs]
                y = [c + sign * d for c, d in ys]
                val = quad(y) - quad(x)
                assert bound >= val, (m, s, sign)
                best = val if best is None else max(best, val)
        tight += bound - best < Fr(1, 10**6) * (abs(best) + 1)
    assert tight > 0  # some cells' bounds are within 1e-6 of a sampled value: the check is not vacuous


# ---------------------------------------------------------------------------------------------
# LinBounds.affine (with an interval constant, so LinBounds.shift too): exact band containment


@pytest.mark.parametrize("seed", [8, 9])
def test_linbounds_affine_contains_the_exact_image(seed):
    g = torch.Generator().manual_seed(seed)
    k, n, M = 3, 2, 40
    b = _random_linbounds(g, k, n, M)
    D = b.D.clone()
    D[:, -1] = D[:, :-1].sum(1) + D[:, -1]  # a deviation >= 0 everywhere on the cell: a non-empty band
    b = type(b)(b.C, D)
    W = torch.round((2 * torch.rand(2, k, generator=g, dtype=F64) - 1) * 1e3) / 7e2
    c_lo = torch.tensor([0.1, -1e15 / 3], dtype=F64)
    c_hi = torch.tensor([0.3, 1e15 / 7], dtype=F64)
    for lo_c, hi_c in ((c_lo, c_hi), (c_lo, None)):
        out = b.affine(W, lo_c, hi_c)
        top = c_lo if hi_c is None else c_hi
        for i in range(2):
            for m in range(M):
                w = [Fr(float(x)) for x in W[i]]
                bc = [[Fr(float(x)) for x in b.C[j, :, m]] for j in range(k)]
                bd = [[Fr(float(x)) for x in b.D[j, :, m]] for j in range(k)]
                oc, od = ([Fr(float(x)) for x in t[i, :, m]] for t in (out.C, out.D))
                # max / min over the band of (W z)_i: sum_j W_ij C_j(s) +- |W_ij| D_j(s), then the constant
                hi_img = [sum(w[j] * bc[j][t] + abs(w[j]) * bd[j][t] for j in range(k)) for t in range(n + 1)]
                lo_img = [sum(w[j] * bc[j][t] - abs(w[j]) * bd[j][t] for j in range(k)) for t in range(n + 1)]
                hi_img[-1] += Fr(float(top[i]))
                lo_img[-1] += Fr(float(c_lo[i]))
                upper = [o + d - h for o, d, h in zip(oc, od, hi_img, strict=True)]
                lower = [lo - (o - d) for o, d, lo in zip(oc, od, lo_img, strict=True)]
                assert _band_min(upper) >= 0 and _band_min(lower) >= 0, (i, m, hi_c is None)
