"""Exact-arithmetic checks of the verifier core's bounds (``certificates/bounds.py``), issue 20.

Written against the survivors of the mutmut run (tests/MUTANTS.md). Every float64 input and output
is converted exactly to :class:`fractions.Fraction`; soundness is asserted with zero slack, and
tightness against the exact optimum with a documented tolerance, so that a bound made looser by
more than rounding fails as well as one made unsound.

* ``quad_diff_upper``: the exact maximum of ``y' P y - x' P x`` over the cell ``s in [-1, 1]^n``
  (both affine in ``s``) is found by enumerating the faces of the box (each coordinate at -1, +1 or
  free) and the stationary point of the quadratic on each face (``n <= 2``, solved in Fraction).
* ``LinBounds.affine`` / ``shift`` / ``lines``: the output band must contain the exact image of the
  input band, checked as affine functions of ``s`` over the whole box; the inputs are cancelling
  sums whose float64 rounding error exceeds a reduced slack.
"""

from __future__ import annotations

import itertools
from fractions import Fraction as Fr

import pytest
import torch

from nldpc.certificates.bounds import LinBounds, quad_diff_upper

F64 = torch.float64
U = Fr(1, 2**53)


def _fr(t: torch.Tensor):
    """A tensor as (nested lists of) exact Fractions."""
    if t.dim() == 0:
        return Fr(float(t))
    return [_fr(x) for x in t]


# ---------------------------------------------------------------------------------------------
# an exact maximiser of a quadratic over the box [-1, 1]^n


def _solve(A: list[list[Fr]], b: list[Fr]) -> list[Fr] | None:
    """The solution of ``A x = b`` in exact arithmetic (Gauss-Jordan), None when ``A`` is singular."""
    m = len(b)
    M = [row[:] + [b[i]] for i, row in enumerate(A)]
    for c in range(m):
        piv = next((r for r in range(c, m) if M[r][c] != 0), None)
        if piv is None:
            return None
        M[c], M[piv] = M[piv], M[c]
        for r in range(m):
            if r != c and M[r][c] != 0:
                f = M[r][c] / M[c][c]
                M[r] = [x - f * y for x, y in zip(M[r], M[c], strict=True)]
    return [M[i][m] / M[i][i] for i in range(m)]


def exact_box_max(Q: list[list[Fr]], lin: list[Fr], c0: Fr) -> tuple[Fr, list[Fr]]:
    """``max s' Q s + lin' s + c0`` over ``s in [-1, 1]^n`` (``Q`` symmetric) and a maximiser, exactly.

    The maximum lies in the relative interior of some face of the box (each coordinate at -1, +1 or
    free); there the gradient in the free coordinates vanishes. A face whose reduced ``Q`` is
    singular needs no visit: the quadratic is then unbounded or constant along a line of the face,
    so its maximum over the closed face is also attained on a smaller face, which is enumerated.
    """
    n = len(lin)

    def value(s):
        quad = sum(s[i] * Q[i][j] * s[j] for i in range(n) for j in range(n))
        return quad + sum(a * b for a, b in zip(lin, s, strict=True)) + c0

    best, arg = None, None
    for pattern in itertools.product((-1, 1, None), repeat=n):
        free = [i for i in range(n) if pattern[i] is None]
        s = [Fr(p) if p is not None else Fr(0) for p in pattern]
        if free:
            # d/ds_F: 2 Q_FF s_F + 2 Q_F,fixed s_fixed + lin_F = 0
            A = [[2 * Q[i][j] for j in free] for i in free]
            rhs = [-lin[i] - 2 * sum(Q[i][j] * s[j] for j in range(n) if j not in free) for i in free]
            sol = _solve(A, rhs)
            if sol is None or any(abs(v) > 1 for v in sol):
                continue
            for i, v in zip(free, sol, strict=True):
                s[i] = v
        val = value(s)
        if best is None or val > best:
            best, arg = val, s
    return best, arg


def test_exact_box_max_by_hand():
    # -(s1 - 1/2)^2 - 2 (s2 + 2)^2: interior in s1, clamped at s2 = -1
    Q = [[Fr(-1), Fr(0)], [Fr(0), Fr(-2)]]
    lin = [Fr(1), Fr(-8)]
    c0 = Fr(-1, 4) - 8
    assert exact_box_max(Q, lin, c0) == (-2, [Fr(1, 2), Fr(-1)])
    # a convex one: the best vertex
    assert exact_box_max([[Fr(1), Fr(1, 2)], [Fr(1, 2), Fr(1)]], [Fr(0), Fr(1, 10)], Fr(0)) == (Fr(31, 10), [1, 1])
    assert exact_box_max([[Fr(-3)]], [Fr(9)], Fr(1)) == (Fr(7), [1])  # s* = 3/2 lies outside: the end s = 1


# ---------------------------------------------------------------------------------------------
# quad_diff_upper against the exact maximum


def _difference_form(P, xb: LinBounds, yb: LinBounds, m: int):
    """``y' P y - x' P x = s' Q s + lin' s + c0`` on cell ``m`` in exact arithmetic (``D = 0``)."""
    n = xb.n
    Pf = _fr(P)

    def parts(b):
        G = [[Fr(float(b.C[i, j, m])) for j in range(n)] for i in range(b.k)]
        h = [Fr(float(b.C[i, n, m])) for i in range(b.k)]
        return G, h

    Q = [[Fr(0)] * n for _ in range(n)]
    lin = [Fr(0)] * n
    c0 = Fr(0)
    for sign, b in ((1, yb), (-1, xb)):
        G, h = parts(b)
        k = len(h)
        PG = [[sum(Pf[i][a] * G[a][j] for a in range(k)) for j in range(n)] for i in range(k)]
        for i in range(n):
            for j in range(n):
                Q[i][j] += sign * sum(G[a][i] * PG[a][j] for a in range(k))
            lin[i] += sign * 2 * sum(h[a] * PG[a][i] for a in range(k))
        c0 += sign * sum(h[a] * Pf[a][b2] * h[b2] for a in range(k) for b2 in range(k))
    return Q, lin, c0


def _magnitude(P, xb: LinBounds, yb: LinBounds, m: int) -> Fr:
    """``sum |y| |P| |y| + |x| |P| |x|`` over the cell (with |s| = 1): the scale of the rounding."""
    n = xb.n
    Pa = [[abs(v) for v in row] for row in _fr(P)]
    tot = Fr(0)
    for b in (yb, xb):
        w = [sum(abs(Fr(float(b.C[i, j, m]))) for j in range(n + 1)) for i in range(b.k)]
        tot += sum(w[i] * Pa[i][j] * w[j] for i in range(b.k) for j in range(b.k))
    return tot


def _affine_in_s(G: torch.Tensor, h: torch.Tensor) -> LinBounds:
    """A LinBounds with no deviation: ``z = G[m] s + h[m]``, ``G (M, k, n)``, ``h (M, k)``."""
    C = torch.cat([G, h[:, :, None]], 2).permute(1, 2, 0).contiguous()
    return LinBounds(C, torch.zeros_like(C))


# Tightness: where the projected gradient steps reach the concave part's maximiser exactly, the bound
# exceeds the exact maximum only by its rounding slacks, a few hundred u times the magnitude of the
# terms. That is the case for n = 1 (one step lands on the maximiser, or the clamp on the end) and for
# a maximiser at a vertex of the box (the clamp reaches it), the cells where tightness is asserted. At
# an interior maximiser for n >= 2 the twelve steps leave s0 off by a factor (1 - |lambda_min| /
# ||H||_F)^12, and the plane's maximum over the box exceeds q(s*) by first order in that distance.
# TIGHT allows 1e-12 of the magnitude: any change of the plane, the gradient, the clamp or a slack
# that loosens the bound by more than rounding fails.
TIGHT = Fr(1, 10**12)


def _check(P, xb, yb, *, tight: bool = True):
    """Soundness (zero slack) on every cell, tightness where the maximiser is a vertex or ``n = 1``."""
    ub = quad_diff_upper(P, xb, yb)
    assert ub.shape == (xb.M,)
    gaps, checked = [], 0
    for m in range(xb.M):
        exact, arg = exact_box_max(*_difference_form(P, xb, yb, m))
        bound = Fr(float(ub[m]))
        assert bound >= exact, (m, float(bound - exact))  # sound, with zero slack
        gaps.append(bound - exact)
        if tight and (xb.n == 1 or all(abs(v) == 1 for v in arg)):
            assert bound - exact <= TIGHT * _magnitude(P, xb, yb, m), (m, float(bound - exact))
            checked += 1
    return gaps, checked


def _contracting_case(seed: int, n: int, M: int, scale: float = 1.0):
    """Cells and a P-contracting linear map ``y = A x + c``: H is negative definite (the verifier's case).

    The offset ``c`` is of the order of the cell: some maximisers are interior, many at a vertex.
    """
    g = torch.Generator().manual_seed(seed)
    centre = torch.round((2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * 1e3) / 7e2 * scale
    radius = (torch.rand(M, n, generator=g, dtype=F64) * 0.5 + 0.05) * scale
    xb = LinBounds.cells(centre, radius)
    A = 0.4 * torch.eye(n, dtype=F64) + 0.2 * (2 * torch.rand(n, n, generator=g, dtype=F64) - 1)
    c = (2 * torch.rand(n, generator=g, dtype=F64) - 1) * scale
    Gx = xb.C[:, :n].permute(2, 0, 1)
    G = A @ Gx
    h = centre @ A.T + c
    R = torch.rand(n, n, generator=g, dtype=F64)
    P = R @ R.T + 0.5 * torch.eye(n, dtype=F64)
    return P, xb, _affine_in_s(G, h)


@pytest.mark.parametrize("n", [1, 2])
def test_quad_diff_upper_is_sound_and_tight_for_contracting_maps(n):
    # Mixed scales in one batch (1e-3 .. 1e4): a slack summed over the batch instead of per cell,
    # or scaled by the wrong magnitude, loosens the small cells' bounds by far more than TIGHT.
    parts = [_contracting_case(10 + n, n, 8, s) for s in (1e-3, 1.0, 1e4)]
    P = parts[0][0]
    xb = LinBounds(torch.cat([p[1].C for p in parts], 2), torch.cat([p[1].D for p in parts], 2))
    yb = LinBounds(torch.cat([p[2].C for p in parts], 2), torch.cat([p[2].D for p in parts], 2))
    gaps, checked = _check(P, xb, yb)
    assert checked >= len(gaps) // 3  # enough cells where tightness is asserted, at every scale
    assert min(gaps) > 0  # and never exactly on the exact value: the slack is there


def test_quad_diff_upper_clamps_the_tangent_point_to_the_cell():
    # n = 1, P = 1, x = s, y = g s + h: q(s) = (g^2 - 1) s^2 + 2 g h s + h^2, concave for |g| < 1.
    # The unconstrained maximiser s* = g h / (1 - g^2) lies outside the cell (|s*| in (1, 2)) on either
    # side, and inside for the last cells. The tangent plane must touch at the clamped point s0 = +-1:
    # a tangent point outside the cell (clamp bound dropped) gives q(s*) > q(+-1) (by (|s*| - 1)^2 (1 - g^2)).
    g = torch.tensor([0.5, 0.5, -0.5, 0.5, 0.25, 0.5], dtype=F64)
    h = torch.tensor([2.25, -2.25, 2.25, 2.75, 5.5, 0.75], dtype=F64)  # s* = 1.5, -1.5, -1.5, 1.83, 1.47, 0.5
    M = len(g)
    xb = LinBounds.cells(torch.zeros(M, 1, dtype=F64), torch.ones(M, 1, dtype=F64))
    yb = _affine_in_s(g[:, None, None], h[:, None])
    P = torch.ones(1, 1, dtype=F64)
    gaps, checked = _check(P, xb, yb)
    assert checked == M


def test_quad_diff_upper_is_sound_when_the_gradient_steps_have_not_converged():
    # An ill-conditioned H (eigenvalues -1 and -1e-4 times the scale): twelve projected gradient steps
    # leave s0 far from the maximiser, so the plane's slope term is large. The tangent plane at any s0
    # is still an upper bound; subtracting its slope term (instead of adding) is not.
    n, M = 2, 6
    g = torch.Generator().manual_seed(21)
    xb = LinBounds.cells(torch.zeros(M, n, dtype=F64), torch.ones(M, n, dtype=F64))
    eps = 1e-4
    Gy = torch.zeros(M, n, n, dtype=F64)
    Gy[:, 1, 1] = (1 - eps) ** 0.5  # y2 = sqrt(1 - eps) s2: q = -eps s2^2 + ..., and y1 = 0: -s1^2
    hy = torch.zeros(M, n, dtype=F64)
    hy[:, 1] = (2 * torch.rand(M, generator=g, dtype=F64) - 1) * 3e-4  # maximiser s2* = hy Gy / eps, within the cell
    hy[:, 0] = (2 * torch.rand(M, generator=g, dtype=F64) - 1) * 0.5
    yb = _affine_in_s(Gy, hy)
    P = torch.eye(n, dtype=F64)
    _check(P, xb, yb, tight=False)  # no tightness: the steps have not converged


def test_quad_diff_upper_is_sound_under_catastrophic_cancellation():
    # y = x + d with a large centre: y'Py and x'Px are ~1e8 and cancel to ~1e4 d; their float64
    # rounding (~1e-8) is far above a slack computed from the small result. H = 0 exactly (the
    # pure-translation case), so the bound is linear in s and must be tight too.
    n, M = 2, 24
    g = torch.Generator().manual_seed(22)
    centre = torch.round((2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * 1e7) / 1e3 + 1e4
    radius = torch.rand(M, n, generator=g, dtype=F64) * 1e-2 + 1e-3
    xb = LinBounds.cells(centre, radius)
    d = torch.round((2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * 1e3) / 7e4
    yb = LinBounds(xb.C.clone(), xb.D.clone())
    yb.C[:, n] += d.T
    R = torch.rand(n, n, generator=g, dtype=F64)
    P = R @ R.T / 3 + 0.5 * torch.eye(n, dtype=F64)
    gaps, checked = _check(P, xb, yb)
    assert checked == M and min(gaps) > 0  # H = 0: the maximiser is a vertex


# ---------------------------------------------------------------------------------------------
# LinBounds.affine / shift / lines: the output band contains the exact image of the input band


def _vertices(n: int) -> list[list[Fr]]:
    return [[Fr(v) for v in p] for p in itertools.product((-1, 1), repeat=n)]


def _at(b: LinBounds, i: int, m: int, s: list[Fr]) -> tuple[Fr, Fr]:
    """Centre and deviation of entry ``i`` of the band at ``s`` on cell ``m``, exactly."""
    n = b.n
    c = sum(Fr(float(b.C[i, j, m])) * s[j] for j in range(n)) + Fr(float(b.C[i, n, m]))
    d = sum(Fr(float(b.D[i, j, m])) * s[j] for j in range(n)) + Fr(float(b.D[i, n, m]))
    return c, d


def _assert_affine_image(b: LinBounds, out: LinBounds, W, c_lo=None, c_hi=None, W_rad=None) -> None:
    """``out`` contains ``W' z + c`` for every ``z`` in the band ``b``, ``|W' - W| <= W_rad``, ``c`` in range.

    The extremes over the uncertain ``z``, ``W'`` and ``c`` are convex (maximum) and concave (minimum)
    in ``s``, so the affine output band contains them on the whole box iff it does at its vertices.
    """
    Wf, Rf = _fr(W), (_fr(W_rad) if W_rad is not None else None)
    lo_c = _fr(c_lo) if c_lo is not None else None
    hi_c = _fr(c_hi if c_hi is not None else c_lo) if c_lo is not None else None
    for m in range(b.M):
        for s in _vertices(b.n):
            zs = [_at(b, j, m, s) for j in range(b.k)]
            assert all(d >= 0 for _, d in zs)  # the input band is not empty
            for i in range(len(Wf)):
                hi = lo = Fr(0)
                for j, (zc, zd) in enumerate(zs):
                    r = Rf[i][j] if Rf is not None else Fr(0)
                    ends = [w * z for w in (Wf[i][j] - r, Wf[i][j] + r) for z in (zc - zd, zc + zd)]
                    hi, lo = hi + max(ends), lo + min(ends)
                if lo_c is not None:
                    hi, lo = hi + hi_c[i], lo + lo_c[i]
                oc, od = _at(out, i, m, s)
                assert oc + od >= hi and oc - od <= lo, (i, m, s, float(oc + od - hi), float(lo - oc + od))


def _point_band(z: torch.Tensor, n: int = 1, grad: torch.Tensor | None = None) -> LinBounds:
    """A band with no deviation: ``z (k, M)`` plus ``grad (k, n, M)`` times ``s``."""
    k, M = z.shape
    C = torch.zeros(k, n + 1, M, dtype=F64)
    C[:, n] = z
    if grad is not None:
        C[:, :n] = grad
    return LinBounds(C, torch.zeros_like(C))


@pytest.mark.parametrize("k", [1, 2])
def test_affine_rounding_slack_covers_cancelling_sums(k):
    # W z with |W z| << |W| |z|: the float64 sum rounds by about u |W| |z| and, with no input deviation,
    # only the slack gamma(k + 2) |W| mass covers it (a slack of gamma(k - 2) <= 0 does not, for k <= 2).
    g = torch.Generator().manual_seed(30 + k)
    M = 40
    z = 1e8 * (1 + torch.rand(k, M, generator=g, dtype=F64))
    grad = torch.rand(k, 1, M, generator=g, dtype=F64)
    b = _point_band(z, 1, grad)
    W = torch.tensor([[1.0, -1.0][:k], [1 / 3, -2 / 7][:k], [0.1, 0.7][:k]], dtype=F64)
    out = b.affine(W)
    _assert_affine_image(b, out, W)
    exact = [[sum(Fr(float(W[i, j])) * Fr(float(z[j, m])) for j in range(k)) for m in range(M)] for i in range(3)]
    assert sum(Fr(float(out.C[i, 1, m])) != exact[i][m] for i in range(3) for m in range(M)) > M  # it rounds


def test_affine_matrix_radius_is_covered_beyond_the_centre_product():
    # W = 0 with a radius: the whole image is W_rad |z|, covered only by the W_rad term, rounded up by
    # (1 + gamma(k + 2)). A factor 1 - gamma(k + 2) loses ~(k + 2) u more than concretize's padding of
    # |z| gives back for k = 10; a band with s-dependence and deviation exercises the vertices.
    g = torch.Generator().manual_seed(40)
    k, M = 10, 30
    z = (1 + torch.rand(k, M, generator=g, dtype=F64)) * 10.0 ** torch.randint(-2, 3, (k, M), generator=g)
    cases = [(_point_band(z), torch.zeros(2, k, dtype=F64))]
    grad = 0.1 * z[:, None] * (2 * torch.rand(k, 1, M, generator=g, dtype=F64) - 1)
    b = _point_band(z, 1, grad)
    D = b.D.clone()
    D[:, 1] = 1e-3 * z
    cases.append((LinBounds(b.C, D), (2 * torch.rand(2, k, generator=g, dtype=F64) - 1) / 3))
    for band, W in cases:
        W_rad = torch.full((2, k), 1 / 3, dtype=F64)
        W_rad[1] = torch.rand(k, generator=g, dtype=F64)
        out = band.affine(W, W_rad=W_rad)
        _assert_affine_image(band, out, W, W_rad=W_rad)


def test_shift_slack_covers_the_rounding_of_a_large_intercept():
    # intercept 1e16 (ulp 2) plus c = 0.3 rounds by up to 1: only the gamma(4) |intercept| term covers
    # it (the s-coefficients are 0 and 1e-300, so a slack taken from one of them is far too small;
    # n = 2, so that no s-column is also the last one)
    z = torch.tensor([[1e16, -1e16 / 3, 3e15, 7e16, -1e16, 1e16 + 2]], dtype=F64)
    grad = torch.tensor([[[0.0, 1e-300, 0.0, 1e-300, 0.0, 0.0], [1e-300, 0.0, 0.0, 1e-300, 0.0, 1e-300]]], dtype=F64)
    b = _point_band(z, 2, grad)
    c3, c7 = torch.tensor([0.3], dtype=F64), torch.tensor([0.7], dtype=F64)
    for c_lo, c_hi in ((c3, None), (c3, c7)):
        out = b.shift(c_lo, c_lo if c_hi is None else c_hi)
        _assert_affine_image(b, out, torch.ones(1, 1, dtype=F64), c_lo, c_hi)
        out = b.affine(torch.ones(1, 1, dtype=F64), c_lo, c_hi)
        _assert_affine_image(b, out, torch.ones(1, 1, dtype=F64), c_lo, c_hi)


def test_lines_band_contains_both_lines_over_the_input_band():
    # kl z + ml <= f(z) <= ku z + mu for every z in [C(s) - D(s), C(s) + D(s)]: the output band must
    # contain ku z + mu and kl z + ml at both ends of the input band (slopes of any sign, |ku| != |kl|)
    g = torch.Generator().manual_seed(50)
    k, n, M = 3, 2, 30
    mags = 10.0 ** torch.randint(-2, 6, (k, n + 1, M), generator=g)
    C = (2 * torch.rand(k, n + 1, M, generator=g, dtype=F64) - 1) * mags
    D = torch.rand(k, n + 1, M, generator=g, dtype=F64) * C.abs() * 1e-2
    D[:, n] += D[:, :n].sum(1)  # non-empty band on the whole cell
    b = LinBounds(C, D)
    ku, kl = (2 * torch.rand(2, k, M, generator=g, dtype=F64) - 1) * 3
    mu = torch.rand(k, M, generator=g, dtype=F64) * 1e3 / 7
    ml = -torch.rand(k, M, generator=g, dtype=F64) * 1e3 / 7
    out = b.lines(ku, mu, kl, ml)
    for m in range(M):
        for s in _vertices(n):
            for i in range(k):
                zc, zd = _at(b, i, m, s)
                oc, od = _at(out, i, m, s)
                a_u, a_l = Fr(float(ku[i, m])), Fr(float(kl[i, m]))
                top = max(a_u * (zc - zd), a_u * (zc + zd)) + Fr(float(mu[i, m]))
                bot = min(a_l * (zc - zd), a_l * (zc + zd)) + Fr(float(ml[i, m]))
                assert oc + od >= top and oc - od <= bot, (i, m, s)


@pytest.mark.parametrize("diagonal", [True, False])
def test_quad_diff_upper_covers_the_rounding_of_the_deviation_term(diagonal):
    # y = h + delta with |delta_i| <= d_i (a band with a wide deviation and no s-dependence), x = r s:
    # the maximum is max_delta (h + delta)' P (h + delta) - min_s x' P x, at a vertex of the delta box
    # and s = 0. The deviation term 2 d' |P| |h| + d' |P| d is summed in plain float64; only the final
    # slack gamma(n + 8) (|total| + extra) covers that rounding. For diagonal P the bound is exact up
    # to rounding, so it must also be tight.
    n, M = 2, 40
    g = torch.Generator().manual_seed(60 + diagonal)
    xb = LinBounds.cells(torch.zeros(M, n, dtype=F64), torch.rand(M, n, generator=g, dtype=F64) * 1e-3 + 1e-4)
    h = (2 * torch.rand(M, n, generator=g, dtype=F64) - 1) / 7
    d = (1 + torch.rand(M, n, generator=g, dtype=F64)) * 10.0 ** torch.randint(0, 4, (M, 1), generator=g) / 3
    C = torch.zeros(n, n + 1, M, dtype=F64)
    C[:, n] = h.T
    D = torch.zeros_like(C)
    D[:, n] = d.T
    yb = LinBounds(C, D)
    P = torch.diag(torch.tensor([1.0, 0.7], dtype=F64)) / 3
    if not diagonal:
        P = P + torch.tensor([[0.0, 0.1], [0.1, 0.0]], dtype=F64)
    ub = quad_diff_upper(P, xb, yb)
    Pf = _fr(P)
    for m in range(M):
        hm, dm = _fr(h[m]), _fr(d[m])
        exact = None
        for signs in itertools.product((-1, 1), repeat=n):
            y = [hm[i] + signs[i] * dm[i] for i in range(n)]
            val = sum(y[i] * Pf[i][j] * y[j] for i in range(n) for j in range(n))
            exact = val if exact is None else max(exact, val)
        bound = Fr(float(ub[m]))
        assert bound >= exact, (m, float(bound - exact))
        if diagonal:
            assert bound - exact <= TIGHT * exact, (m, float(bound - exact))


def _cancelling_case(kind: str, n: int, M: int, seed: int):
    """Cells where every term of ``y'Py - x'Px`` cancels to a few ulps (found by
    ``benchmarks/quad_margin_search.py``): ``y = x (1 + j 2^-52)`` entrywise with small integers ``j``.

    ``"H"``: no centre (``h = 0``), only the quadratic part ``H = Gy' P Gy - Gx' P Gx`` is left, and its
    float64 value is rounding noise of the size of its exact value. ``"balanced"``: ``|h| = |G|``, where
    the margins of ``c0``, ``lin`` and ``H`` are of one size. Scales of ``P`` and of the cells span
    ``1e-9 .. 1e8``.
    """
    g = torch.Generator().manual_seed(seed)
    ulp = 2.0**-52
    scale = 10.0 ** (-9 + 17 * torch.rand(M, 1, generator=g, dtype=F64))
    rad = scale * (0.5 + torch.rand(M, n, generator=g, dtype=F64))
    hx = torch.zeros(M, n, dtype=F64) if kind == "H" else torch.where(torch.rand(M, n, generator=g) < 0.5, -rad, rad)
    Gx = torch.diag_embed(rad)
    Gy = Gx * (1 + torch.randint(-4, 5, (M, n, n), generator=g).to(F64) * ulp)
    hy = hx * (1 + torch.randint(-4, 5, (M, n), generator=g).to(F64) * ulp)
    R = (2 * torch.rand(n, n, generator=g, dtype=F64) - 1) * 10.0 ** (4 * torch.rand(n, n, generator=g, dtype=F64) - 2)
    P = R @ R.T + 1e-2 * torch.eye(n, dtype=F64)
    P = 0.5 * (P + P.T)
    return P, LinBounds.cells(hx, rad), _affine_in_s(Gy, hy)


@pytest.mark.parametrize(("kind", "n"), [("H", 1), ("H", 2), ("balanced", 1), ("balanced", 2)])
def test_quad_diff_upper_covers_rounding_when_every_term_cancels(kind, n):
    # The exact maximum is a few ulps of the terms' magnitude (positive or negative), the float64 H,
    # lin and c0 are as large as their own rounding errors: only the a-priori margins (eH for H; eH,
    # e_lin and e_c0 together in the balanced case) keep the bound above it. Killed: a margin with a
    # wrong sign (mutmut quad_diff_upper 73, 133, 134; tests/MUTANTS.md).
    P, xb, yb = _cancelling_case(kind, n, 60, 70 + 2 * n + (kind == "H"))
    _check(P, xb, yb, tight=False)
    # the inputs are adversarial: on some cells the plain float64 quadratic part, rounded one ulp up,
    # is still below the exact one
    Gy, Gx = yb.C[:, :n].permute(2, 0, 1), xb.C[:, :n].permute(2, 0, 1)
    H = Gy.transpose(1, 2) @ P @ Gy - Gx.transpose(1, 2) @ P @ Gx
    below = 0
    for m in range(xb.M):
        Q, _, _ = _difference_form(P, xb, yb, m)
        h00 = float(torch.nextafter(H[m, 0, 0], torch.tensor(float("inf"), dtype=F64)))
        below += Fr(h00) < Q[0][0]
    assert below > 0


def _mixed_batch(seed: int, n: int = 2):
    """Cells of very different scales, with deviations on both sides, and cells with ``h = 0``.

    On the ``h = 0`` cells ``c0 = lin = 0``: the tangent point stays at ``s0 = 0`` and the bound is the
    ``at_zero`` branch plus the deviation and rounding terms, all tiny next to the other cells' values.
    """
    g = torch.Generator().manual_seed(seed)
    M = 24
    scale = 10.0 ** torch.randint(-3, 5, (M, 1, 1), generator=g).to(F64)
    G = [(2 * torch.rand(M, n, n, generator=g, dtype=F64) - 1) * scale * 0.1 for _ in range(2)]
    h = [(2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * scale[:, :, 0] for _ in range(2)]
    for hh in h:
        hh[::4] = 0.0
    out = []
    for Gi, hi in zip(G, h, strict=True):
        b = _affine_in_s(Gi, hi)
        D = torch.zeros_like(b.C)
        D[:, n] = (torch.rand(M, n, generator=g, dtype=F64) * 1e-2 * scale[:, :, 0]).T
        D[:, :n] = (torch.rand(M, n, n, generator=g, dtype=F64) * 1e-3 * scale).permute(1, 2, 0)
        D[:, :, 1::3] = 0.0  # some cells without deviation
        out.append(LinBounds(b.C, D))
    R = torch.rand(n, n, generator=g, dtype=F64)
    return R @ R.T + 0.3 * torch.eye(n, dtype=F64), out[0], out[1]


def _cells_of(b: LinBounds, m: int) -> LinBounds:
    return LinBounds(b.C[:, :, m:m + 1].clone(), b.D[:, :, m:m + 1].clone())


@pytest.mark.parametrize("seed", [0, 1])
def test_quad_diff_upper_of_a_cell_does_not_depend_on_the_other_cells_of_the_batch(seed):
    # A reduction over the whole batch where one over a cell's own terms was meant (a deviation, a
    # |lin| sum, a product norm) changes a small cell's bound by orders of magnitude when it shares
    # the batch with large ones (mutmut quad_diff_upper 17, 127, 242, 255; tests/MUTANTS.md).
    P, xb, yb = _mixed_batch(seed)
    batch = quad_diff_upper(P, xb, yb)
    alone = torch.cat([quad_diff_upper(P, _cells_of(xb, m), _cells_of(yb, m)) for m in range(xb.M)])
    assert torch.allclose(batch, alone, rtol=1e-9, atol=0.0), (batch - alone).abs().max()
    assert bool((batch[::4].abs() < 1e-6 * batch.abs().max()).any())  # the batch does mix scales


def test_quad_diff_upper_covers_the_deviation_of_x():
    # x = hx + delta, |delta_i| <= dx_i (no s-dependence), y = 0: the maximum of -x' P x is at least
    # its value at delta = 0 and at the box's vertices; a deviation term of x that is subtracted
    # instead of added (mutmut quad_diff_upper 147) puts the bound below those values.
    n, M = 2, 30
    g = torch.Generator().manual_seed(7)
    C = torch.zeros(n, n + 1, M, dtype=F64)
    C[:, n] = (2 * torch.rand(n, M, generator=g, dtype=F64) - 1) * 3
    D = torch.zeros_like(C)
    D[:, n] = torch.rand(n, M, generator=g, dtype=F64) * 0.5
    xb = LinBounds(C, D)
    yb = LinBounds(torch.zeros_like(C), torch.zeros_like(C))
    P = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=F64)
    ub = quad_diff_upper(P, xb, yb)
    Pf = _fr(P)
    for m in range(M):
        h, d = _fr(C[:, n, m]), _fr(D[:, n, m])
        for signs in itertools.product((-1, 0, 1), repeat=n):
            x = [h[i] + signs[i] * d[i] for i in range(n)]
            val = -sum(x[i] * Pf[i][j] * x[j] for i in range(n) for j in range(n))
            assert Fr(float(ub[m])) >= val, (m, signs)
