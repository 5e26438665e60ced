"""Exact-arithmetic oracles for every relaxation in ``certificates/relax.py``, with zero slack.

Inputs are float64; each one is converted exactly to a :class:`fractions.Fraction` (the
piecewise-linear functions, ReHU and ``z^2``) or to a 200-bit ``mpmath`` number (``tanh`` and
the tanh saturation, whose own error is ~1e-60), and every lower bound must be ``<=`` and every
upper bound ``>=`` the true value, exactly. The lines of :func:`relax` are checked at the
endpoints, at seven interior points (the midpoint among them), at every kink of ``f`` inside the
range and at the point where ``f'`` equals the line's slope: for the piecewise-linear functions
and ``z^2`` these points contain the extrema of ``line - f``, so the check is complete there.

Besides soundness the tests pin what the module docstring promises about tightness: the slopes
lie in ``[0, lipschitz]``, the gap to the ideal relaxation (chord / tangent at the midpoint, or
the better of a constant and the slope-``L`` line) at the midpoint is rounding-sized, degenerate
ranges get constants, ReLU is exact where it is linear, and each error term is rounding-sized.
A relaxation that is only looser than documented therefore fails too.

Ranges are rounding-adversarial: widths down to one ulp, ranges straddling 0 and starting or
ending exactly on a kink, magnitudes from 1e-9 to 1e15, decimal ends such as 0.1 and 1/3.
"""

from __future__ import annotations

import math
from fractions import Fraction as Fr

import mpmath
import pytest
import torch

from nldpc.certificates.bounds import ROUND, gamma
from nldpc.certificates.relax import (
    Clamp,
    LeakyReLU,
    Monotone,
    ReLU,
    SmoothReLU,
    Tanh,
    TanhSaturation,
    _chord,
    relax,
    scalar_function,
    square_lines,
)

F64 = torch.float64
mpmath.mp.prec = 200
pytestmark = pytest.mark.usefixtures("one_thread")


class GenericReLU(ReLU):
    """A ReLU that :func:`relax` sends through the generic path (its methods, not ``_relax_relu``)."""


def _mp(x) -> mpmath.mpf:
    if isinstance(x, Fr):
        return mpmath.mpf(x.numerator) / x.denominator  # 200 bits: exact for the values used here
    return mpmath.mpf(float(x))  # exact: a double has 53 bits


# ---------------------------------------------------------------------------------------------
# The functions, written independently of relax.py: exact value, one-sided slopes, kinks,
# the point where f' = k, and the mathematical convexity of f on [lo, hi].


class Spec:
    """Exact model of one :class:`Monotone` (row ``r`` selects per-row parameters)."""

    exact = "fr"  # "fr": Fraction arithmetic; "mp": 200-bit mpmath

    def __init__(self, fn: Monotone, rows: int = 1) -> None:
        self.fn, self.rows = fn, rows

    def num(self, x):
        return Fr(float(x)) if self.exact == "fr" else _mp(x)

    def crit(self, r, k):  # points where f' = k (extrema of f - line on a smooth piece)
        return []


class LeakySpec(Spec):
    """``max(z, a z)``; a ReLU (``a = 0``) for the modules without ``a``."""

    def __init__(self, fn, rows=1):
        super().__init__(fn, rows)
        self.a = Fr(getattr(fn, "a", 0.0))

    def f(self, z, r):
        return z if z >= 0 else self.a * z

    def slopes(self, z, r):
        return (self.a, 1) if z == 0 else ((1, 1) if z > 0 else (self.a, self.a))

    def kinks(self, r):
        return [Fr(0)]

    def shape(self, lo, hi, r):
        return True, hi <= 0 or lo >= 0


class ReHUSpec(Spec):
    def __init__(self, fn, rows=1):
        super().__init__(fn, rows)
        self.d = Fr(fn.d)

    def f(self, z, r):
        if z <= 0:
            return Fr(0)
        return z * z / (2 * self.d) if z < self.d else z - self.d / 2

    def slopes(self, z, r):
        s = min(max(z / self.d, Fr(0)), Fr(1))
        return s, s

    def kinks(self, r):
        return [Fr(0), self.d]

    def crit(self, r, k):
        return [Fr(float(k)) * self.d]

    def shape(self, lo, hi, r):
        return True, hi <= 0 or lo >= self.d


class ClampSpec(Spec):
    def __init__(self, fn, rows):
        super().__init__(fn, rows)
        self.lo_b = [Fr(float(v)) for v in fn.lo[:, 0]]
        self.hi_b = [Fr(float(v)) for v in fn.hi[:, 0]]

    def f(self, z, r):
        return min(max(z, self.lo_b[r]), self.hi_b[r])

    def slopes(self, z, r):
        a, b = self.lo_b[r], self.hi_b[r]
        if z in (a, b):
            return 0, 1
        return (1, 1) if a < z < b else (0, 0)

    def kinks(self, r):
        return [self.lo_b[r], self.hi_b[r]]

    def shape(self, lo, hi, r):
        return hi <= self.hi_b[r], lo >= self.lo_b[r]


class TanhSpec(Spec):
    exact = "mp"

    def f(self, z, r):
        return mpmath.tanh(z)

    def slopes(self, z, r):
        s = 1 - mpmath.tanh(z) ** 2
        return s, s

    def kinks(self, r):
        return [mpmath.mpf(0)]

    def crit(self, r, k):
        if not 0 < k < 1:
            return []
        c = mpmath.atanh(mpmath.sqrt(1 - _mp(k)))
        return [c, -c]

    def shape(self, lo, hi, r):
        return hi <= 0, lo >= 0


class TanhSatSpec(Spec):
    exact = "mp"

    def __init__(self, fn, rows):
        super().__init__(fn, rows)
        self.lo_b = [_mp(v) for v in fn.lo[:, 0]]
        self.hi_b = [_mp(v) for v in fn.hi[:, 0]]

    def _s(self, z, r):
        return self.hi_b[r] if z >= 0 else self.lo_b[r]

    def f(self, z, r):
        s = self._s(z, r)
        return s * mpmath.tanh(z / s)

    def slopes(self, z, r):
        s = 1 - mpmath.tanh(z / self._s(z, r)) ** 2
        return s, s

    def kinks(self, r):
        return [mpmath.mpf(0)]

    def crit(self, r, k):
        if not 0 < k < 1:
            return []
        c = mpmath.atanh(mpmath.sqrt(1 - _mp(k)))
        return [self.hi_b[r] * c, self.lo_b[r] * c]

    def shape(self, lo, hi, r):
        return hi <= 0, lo >= 0


def _two(a, b):
    return torch.tensor(a, dtype=F64), torch.tensor(b, dtype=F64)


SPECS = {
    "relu": lambda: LeakySpec(ReLU()),
    "relu_generic": lambda: LeakySpec(GenericReLU()),
    "leaky": lambda: LeakySpec(LeakyReLU(0.05)),
    "leaky_decimal": lambda: LeakySpec(LeakyReLU(0.1)),
    "leaky_zero": lambda: LeakySpec(LeakyReLU(0.0)),
    "rehu": lambda: ReHUSpec(SmoothReLU(0.3)),
    "rehu_third": lambda: ReHUSpec(SmoothReLU(1 / 3)),
    "rehu_wide": lambda: ReHUSpec(SmoothReLU(4.0)),
    "tanh": lambda: TanhSpec(Tanh()),
    "clamp": lambda: ClampSpec(Clamp(*_two([-1.0, -1 / 3], [2.0, 0.1])), 2),
    "tanhsat": lambda: TanhSatSpec(TanhSaturation(*_two([-1 / 3, -3.0], [0.1, 2.0])), 2),
}


def _nextafter(x: float, n: int = 1) -> float:
    for _ in range(n):
        x = math.nextafter(x, math.inf)
    return x


def _ranges(kinks: list[float], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo, hi)`` of shape ``(M,)``: random, tiny, straddling, huge, on kinks, flat, decimal."""
    g = torch.Generator().manual_seed(seed)
    pairs: list[tuple[float, float]] = []
    for scale in (1e-9, 1e-6, 1e-2, 0.3, 1.0, 4.0, 30.0, 1e3):
        c = torch.randn(14, generator=g, dtype=F64) * scale
        w = torch.rand(14, generator=g, dtype=F64) ** 3 * 4 * scale
        pairs += [(float(a - b), float(a + b)) for a, b in zip(c, w, strict=True)]
    for z in (torch.randn(12, generator=g, dtype=F64) * 2).tolist():  # widths of 1 and 3 ulps
        pairs += [(z, _nextafter(z)), (z, _nextafter(z, 3))]
    for a, b in (10.0 ** (torch.rand(16, 2, generator=g, dtype=F64) * 10 - 8)).tolist():
        pairs.append((-a, b))
    pairs += [(-a, a) for a in (1e-300, 1e-9, 0.1, 1 / 3, 1.0, 2.5, 7.0, 1e6)]
    for c in (1e8, 1e12, 1e15):
        pairs += [(c, c + 1.0), (-c - 1.0, -c), (c * (1 - 1e-3), c), (-c, c / 7)]
    for b in [0.0] + kinks:
        for w in (1e-9, 0.1, 1 / 3, 3.0):
            pairs += [(b, b + w), (b - w, b), (b - w, b + w), (b - w, b + w / 3)]
        pairs += [(b, b), (b, _nextafter(b))]
    pairs += [(z, z) for z in (torch.randn(8, generator=g, dtype=F64) * 3).tolist()]
    pairs += [(0.1, 0.3), (-1 / 3, 0.7), (1 / 3, 2.9), (-2.9, -0.1), (0.7, 1e16 + 2.0)]
    lo, hi = torch.tensor(pairs, dtype=F64).T
    return lo.contiguous(), hi.contiguous()


def _spec_ranges(spec: Spec):
    kinks = sorted({float(k) for r in range(spec.rows) for k in spec.kinks(r)})
    lo, hi = _ranges(kinks)
    return lo[None, :].expand(spec.rows, -1).contiguous(), hi[None, :].expand(spec.rows, -1).contiguous()


def _tol(lo, hi):
    """Allowed gap to the ideal relaxation at the midpoint (the slacks are ~1e-14 (1 + |z|)^2)."""
    return 2e-13 * (1 + max(abs(lo), abs(hi))) ** 2


# ---------------------------------------------------------------------------------------------
# relax(): sound lines, slopes in [0, L], tight at the midpoint, constants on flat ranges


@pytest.mark.parametrize("name", list(SPECS))
def test_relax_lines_contain_the_exact_function_and_are_tight(name):
    spec = SPECS[name]()
    fn, L = spec.fn, spec.fn.lipschitz
    lo, hi = _spec_ranges(spec)
    ku, mu, kl, ml = relax(fn, lo, hi)
    for t in (ku, mu, kl, ml):
        assert t.dtype == F64 and t.shape == lo.shape and bool(torch.isfinite(t).all())
    assert bool(((ku >= 0) & (ku <= L) & (kl >= 0) & (kl <= L)).all()), "slopes outside [0, lipschitz]"
    flat = lo == hi
    if type(fn) is not ReLU:  # (the ReLU fast path keeps its exact identity / zero lines)
        assert bool((ku[flat] == 0).all() and (kl[flat] == 0).all()), "a degenerate range needs constants"
    num = spec.num
    L_ = num(L)
    for r in range(spec.rows):
        for j in range(lo.shape[1]):
            a, b = num(lo[r, j]), num(hi[r, j])
            Ku, Mu, Kl, Ml = (num(x[r, j]) for x in (ku, mu, kl, ml))
            w = b - a
            pts = [a + w * Fr(i, 8) if spec.exact == "fr" else a + w * i / 8 for i in range(9)]
            pts += [x for x in spec.kinks(r) + spec.crit(r, ku[r, j]) + spec.crit(r, kl[r, j]) if a < x < b]
            for z in pts:
                v = spec.f(z, r)
                assert Kl * z + Ml <= v <= Ku * z + Mu, (name, r, j, float(a), float(b), float(z))
            # Tightness at the midpoint against the ideal relaxation of the documented shape.
            p = pts[4]
            fa, fb, fp = spec.f(a, r), spec.f(b, r), spec.f(p, r)
            cvx, ccv = spec.shape(a, b, r)
            chord = (fa + fb) / 2
            up_ideal = chord if cvx else (fp if ccv else min(fb, fa + L_ * w / 2))
            lo_ideal = fp if cvx else (chord if ccv else max(fa, fb - L_ * w / 2))
            tol = _tol(float(a), float(b)) + (1e-13 * (1 + abs(float(fb))) if w == 0 else 0)
            where = (name, r, j, float(a), float(b))
            assert Ku * p + Mu - up_ideal <= tol, ("upper line looser than documented", where)
            assert lo_ideal - (Kl * p + Ml) <= tol, ("lower line looser than documented", where)


def test_relu_relaxation_is_exact_where_relu_is_linear():
    lo, hi = _ranges([0.0])
    ku, mu, kl, ml = relax(ReLU(), lo[None], hi[None])
    pos, neg = lo >= 0, hi <= 0
    assert bool(pos.any() and neg.any() and (~pos & ~neg).any())
    for sel, slope in ((pos, 1.0), (neg & ~pos, 0.0)):  # the identity, zero: exact lines
        assert bool((ku[0][sel] == slope).all() and (kl[0][sel] == slope).all())
        assert bool((mu[0][sel] == 0).all() and (ml[0][sel] == 0).all())


class _Parabola(Monotone):
    """``z^2 / (4c)`` on ``[0, 2c]`` (convex; ``sign = -1``: ``-z^2 / (4c)`` on ``[-2c, 0]``, concave).

    Its enclosure is exact up to one ulp, and its ``tangent`` reports the line that the contract
    allows at its worst: shifted from the true tangent by ``0.9 e (|z| + |p| + 1)`` (``shift`` sets
    the direction), with ``e = 1e-6``. :func:`relax` must stay sound for any method meeting its
    contract, so its slack ``e (max(|lo|, |hi|) + |p| + 1)`` must absorb the whole shift.
    """

    E = 1e-6

    def __init__(self, c: float, sign: int, shift: int) -> None:
        self.c, self.sign, self.shift = Fr(c), sign, shift

    def exact(self, z: Fr) -> Fr:
        return self.sign * z * z / (4 * self.c)

    def enclose(self, z):
        v = [self.exact(Fr(x)) for x in z.flatten().tolist()]
        lo = [math.nextafter(float(x), -math.inf) for x in v]
        hi = [math.nextafter(float(x), math.inf) for x in v]
        return torch.tensor(lo, dtype=F64).reshape(z.shape), torch.tensor(hi, dtype=F64).reshape(z.shape)

    def tangent(self, p):
        ks, ms = [], []
        for x in p.flatten().tolist():
            x = Fr(x)
            k = self.sign * x / (2 * self.c)
            m = self.exact(x) - k * x
            ks.append(float(k + self.shift * Fr(0.9) * Fr(self.E)))
            ms.append(float(m + self.shift * Fr(0.9) * Fr(self.E) * (abs(x) + 1)))
        t = lambda v: torch.tensor(v, dtype=F64).reshape(p.shape)  # noqa: E731
        return t(ks), t(ms), torch.full_like(p, self.E)

    def convex(self, lo, hi):
        return torch.full_like(lo, self.sign > 0, dtype=torch.bool)

    def concave(self, lo, hi):
        return torch.full_like(lo, self.sign < 0, dtype=torch.bool)


@pytest.mark.parametrize("shift", [1, -1])
@pytest.mark.parametrize("sign", [1, -1])
def test_relax_absorbs_the_largest_tangent_error_the_contract_allows(sign, shift):
    c = 2.0**20
    g = torch.Generator().manual_seed(5)
    a = torch.rand(1, 60, generator=g, dtype=F64) * 2 * c
    b = a + torch.rand(1, 60, generator=g, dtype=F64) ** 2 * (2 * c - a)
    a[0, :5] = torch.tensor([0.0, 1.0, c, 2 * c - 1, 3.0])
    b[0, :5] = torch.tensor([2 * c, 1.5, c + 1, 2 * c, 3.0 + 2**-40])
    lo, hi = (a, b) if sign > 0 else (-b, -a)
    fn = _Parabola(c, sign, shift)
    ku, mu, kl, ml = relax(fn, lo, hi)
    for j in range(lo.shape[1]):
        x0, x1 = Fr(float(lo[0, j])), Fr(float(hi[0, j]))
        Ku, Mu, Kl, Ml = (Fr(float(t[0, j])) for t in (ku, mu, kl, ml))
        k_line = Kl if sign > 0 else Ku
        # f - tangent line is extreme at the endpoints and where f' equals the line's slope.
        zs = [x0, x1, (x0 + x1) / 2] + [z for z in [sign * 2 * fn.c * k_line] if x0 < z < x1]
        for z in zs:
            v = fn.exact(z)
            assert Kl * z + Ml <= v <= Ku * z + Mu, (j, float(x0), float(x1), float(z))


# ---------------------------------------------------------------------------------------------
# _chord: the line clears both endpoint values exactly and touches the binding one


def test_chord_clears_both_points_exactly_and_touches_them():
    g = torch.Generator().manual_seed(3)
    n = 400
    mag = 10.0 ** torch.randint(-6, 16, (n,), generator=g).to(F64)
    lo = torch.randn(n, generator=g, dtype=F64) * mag
    w = torch.rand(n, generator=g, dtype=F64) ** 2 * mag
    w[:40] = 0.0
    hi = lo + w
    hi[40:80] = torch.nextafter(lo[40:80], torch.full_like(lo[40:80], math.inf))
    w = hi - lo
    slope = torch.rand(n, generator=g, dtype=F64) * 2.4 - 0.7  # inside and outside [0, 1]
    fl_ = torch.randn(n, generator=g, dtype=F64) * 10.0 ** torch.randint(-3, 8, (n,), generator=g).to(F64)
    fu_ = fl_ + slope * (hi - lo) + torch.randn(n, generator=g, dtype=F64) * 1e-3 * (hi - lo)
    fu_[:20] = fl_[:20]
    fu_[20:40] = fl_[20:40] + fl_[20:40].abs() * 1e-3 * torch.randn(20, generator=g, dtype=F64)  # one point, two values
    naive_miss = 0
    for kmax in (None, 1.0):
        for above in (True, False):
            k, m = _chord(fl_[None], fu_[None], lo[None], hi[None], above=above, kmax=kmax)
            assert k.shape == (1, n) and m.shape == (1, n)
            if kmax is not None:
                assert bool(((k >= 0) & (k <= kmax)).all())
            for j in range(n):
                K, M = Fr(float(k[0, j])), Fr(float(m[0, j]))
                a, b, va, vb = (Fr(float(t[j])) for t in (lo, hi, fl_, fu_))
                ea, eb = K * a + M - va, K * b + M - vb
                if not above:
                    ea, eb = -ea, -eb
                assert ea >= 0 and eb >= 0, (kmax, above, j)
                scale = abs(K) * max(abs(a), abs(b)) + abs(M) + max(abs(va), abs(vb))
                tol = 4 * gamma(4) * scale + Fr(2.0**-1060)
                assert min(ea, eb) <= tol, ("the line touches neither point", kmax, above, j)
                s = (vb - va) / (b - a) if b > a else None
                if s is None:
                    assert K == 0, ("a single point gets a constant", kmax, above, j)
                free = s is not None and (kmax is None or 0 <= s <= kmax)
                if free:  # the chord slope itself: the line passes through both points
                    assert max(ea, eb) <= tol + abs(K - s) * (b - a), (kmax, above, j)
                    assert abs(K - s) <= 4 * ROUND * abs(s) + Fr(2.0**-1060), (kmax, above, j)
                elif s is not None:
                    assert (0 if s < 0 else kmax) == K
            # The inputs exercise rounding: the plain float line misses a point in some cases.
            kk = torch.where(w > 0, (fu_ - fl_) / torch.where(w > 0, w, 1.0), 0.0)
            mm = fl_ - kk * lo
            for j in range(n):
                K, M = Fr(float(kk[j])), Fr(float(mm[j]))
                ea = K * Fr(float(lo[j])) + M - Fr(float(fl_[j]))
                eb = K * Fr(float(hi[j])) + M - Fr(float(fu_[j]))
                naive_miss += (min(ea, eb) < 0) if above else (max(ea, eb) > 0)
    assert naive_miss > 20


# ---------------------------------------------------------------------------------------------
# enclose(): contains the exact value; exact where documented; width rounding-sized


def _enclose_points(spec: Spec) -> torch.Tensor:
    g = torch.Generator().manual_seed(9)
    z = torch.cat([torch.randn(60, generator=g, dtype=F64) * s for s in (1e-9, 1e-3, 0.2, 1.0, 3.0, 40.0)])
    extra = [0.0, -0.0, 1e-300, -1e-300, 0.1, -0.1, 1 / 3, -1 / 3, 2.9, -2.9, 1e8 + 0.3, -1e8 - 0.3, 1e15, -1e15]
    for r in range(spec.rows):
        for k in spec.kinks(r):
            k = float(k)
            extra += [k, math.nextafter(k, math.inf), math.nextafter(k, -math.inf)]
    return torch.cat([z, torch.tensor(extra, dtype=F64)])


def _width_bound(name: str, fn, z: float, f: float) -> float:
    """The documented width of the enclosure at ``z`` (0 where it is exact)."""
    tiny = 2.0**-1070
    if name.startswith("relu") or name == "clamp":
        return 0.0
    if name.startswith("leaky"):
        return 0.0 if z >= 0 or fn.a == 0 else 4 * 2.0**-52 * abs(f) + tiny
    if name.startswith("rehu"):
        return 0.0 if z <= 0 else 40 * ROUND * (abs(f) + abs(z) + fn.d) + tiny
    if name == "tanh":
        return 64 * ROUND * abs(f) + tiny
    return 80 * ROUND * (abs(f) + abs(z)) + 2.0**-1064  # tanhsat (subnormal z: an absolute term)


@pytest.mark.parametrize("name", list(SPECS))
def test_enclose_contains_the_exact_value_and_is_as_tight_as_documented(name):
    spec = SPECS[name]()
    z = _enclose_points(spec)
    Z = z[None, :].expand(spec.rows, -1).contiguous()
    lo, hi = spec.fn.enclose(Z)
    assert lo.dtype == F64 and hi.dtype == F64 and lo.shape == Z.shape and hi.shape == Z.shape
    below = above = 0
    for r in range(spec.rows):
        for j in range(Z.shape[1]):
            zz = spec.num(Z[r, j])
            v = spec.f(zz, r)
            a, b = spec.num(lo[r, j]), spec.num(hi[r, j])
            assert a <= v <= b, (name, r, float(Z[r, j]))
            assert b - a <= _width_bound(name, spec.fn, float(Z[r, j]), float(v)), (name, r, float(Z[r, j]))
            if Z[r, j] == 0:  # f(0) = 0 is a float: no margin there
                assert a == b == 0, (name, r)
            mid = spec.num(0.5 * (lo[r, j] + hi[r, j]))
            below += mid < v
            above += mid > v
    if name.startswith(("tanh", "rehu", "leaky_decimal")):
        assert below > 0 and above > 0  # not every value is a float: rounding is exercised


# ---------------------------------------------------------------------------------------------
# tangent(): within its stated error of a supporting line at p; the error rounding-sized


@pytest.mark.parametrize("name", list(SPECS))
def test_tangent_is_a_supporting_line_within_its_stated_error(name):
    spec = SPECS[name]()
    p = _enclose_points(spec)
    P = p[None, :].expand(spec.rows, -1).contiguous()
    k, m, e = spec.fn.tangent(P)
    for t in (k, m, e):
        assert t.dtype == F64 and t.shape == P.shape and bool(torch.isfinite(t).all())
    assert bool((e >= 0).all())
    pl = name.startswith(("relu", "leaky")) or name == "clamp"
    d = float(getattr(spec.fn, "d", 0.0))
    for r in range(spec.rows):
        for j in range(P.shape[1]):
            x = spec.num(P[r, j])
            K, M, E = spec.num(k[r, j]), spec.num(m[r, j]), spec.num(e[r, j])
            s_lo, s_hi = (v if isinstance(v, (Fr, mpmath.mpf)) else Fr(v) for v in spec.slopes(x, r))
            s = min(max(K, s_lo), s_hi)  # the supporting slope nearest to k
            fx = spec.f(x, r)
            # |(k z + m) - (s z + f(p) - s p)| <= e (|z| + |p| + 1) for all z  <=>  these two:
            assert abs(K - s) <= E, (name, r, float(P[r, j]))
            assert abs(M - (fx - s * x)) <= E * (abs(x) + 1), (name, r, float(P[r, j]))
            if pl:
                assert E == 0 and s == K and fx - K * x == M, (name, r, float(P[r, j]))
            else:
                assert float(E) <= 100 * ROUND * (1 + abs(float(fx)) + abs(float(x)) + d), (name, float(P[r, j]))


# ---------------------------------------------------------------------------------------------
# convex() / concave(): exactly the mathematical shape of f on [lo, hi]

SHAPES = {
    # name: [(lo, hi, convex, concave)]
    "relu": [(-2.0, 0.0, True, True), (0.0, 3.0, True, True), (-1.0, 0.5, True, False), (0.5, 1.0, True, True),
             (-2.0, -1.0, True, True), (-1e-300, 1e-300, True, False), (-1.0, 2.0, True, False)],
    "rehu": [(-1.0, 0.0, True, True), (0.3, 2.0, True, True), (0.2, 2.0, True, False), (-1.0, 0.5, True, False),
             (0.0, 0.1, True, False), (0.1, 0.9, True, False), (1.0, 1.5, True, True), (-1.0, 1e-300, True, False)],
    "tanh": [(-1.0, 0.0, True, False), (-1.0, 1e-300, False, False), (0.0, 1.0, False, True), (0.5, 2.0, False, True),
             (-1e-300, 1.0, False, False), (-3.0, -0.5, True, False), (1.0, 3.0, False, True), (0.0, 0.0, True, True)],
    "clamp": [(-5.0, 2.0, True, False), (-5.0, 2.0000001, False, False), (-1.0, 5.0, False, True),
              (-1.0000001, 5.0, False, False), (0.0, 1.0, True, True), (-1.0, 2.0, True, True),
              (-3.0, 1.0, True, False)],
}


@pytest.mark.parametrize("name", ["relu", "relu_generic", "leaky", "leaky_zero", "rehu", "tanh", "tanhsat", "clamp"])
def test_convex_and_concave_are_the_exact_shape(name):
    fn = SPECS[name]().fn
    table = SHAPES[{"relu_generic": "relu", "leaky": "relu", "leaky_zero": "relu", "tanhsat": "tanh"}.get(name, name)]
    if name == "tanhsat":
        fn = TanhSaturation(*_two([-1.0], [2.0]))
    if name == "clamp":
        fn = Clamp(*_two([-1.0], [2.0]))
    lo = torch.tensor([[t[0] for t in table]], dtype=F64)
    hi = torch.tensor([[t[1] for t in table]], dtype=F64)
    cvx, ccv = fn.convex(lo, hi), fn.concave(lo, hi)
    assert cvx.dtype == torch.bool and ccv.dtype == torch.bool and cvx.shape == lo.shape and ccv.shape == lo.shape
    assert cvx[0].tolist() == [t[2] for t in table]
    assert ccv[0].tolist() == [t[3] for t in table]


# ---------------------------------------------------------------------------------------------
# square_lines: z^2 on [lo, hi]


def test_square_lines_contain_the_exact_square_and_are_tight():
    lo, hi = _ranges([0.0], seed=4)
    # Squares that underflow on one side only (below 2^-537 the square of z is 0 in float64).
    tiny = torch.tensor([[-1e-300, 3e-162], [-3e-162, 1e-300], [0.0, 1e-300], [-1e-300, 0.0], [5e-324, 1e-170],
                         [-1e-170, -5e-324], [1e-300, 1e-300], [-2e-162, 2e-162]], dtype=F64)
    lo, hi = torch.cat([lo, tiny[:, 0]]), torch.cat([hi, tiny[:, 1]])
    ku, mu, kl, ml = square_lines(lo[None], hi[None])
    for t in (ku, mu, kl, ml):
        assert t.shape == (1, lo.shape[0]) and bool(torch.isfinite(t).all())
    for j in range(lo.shape[0]):
        a, b = Fr(float(lo[j])), Fr(float(hi[j]))
        Ku, Mu, Kl, Ml = (Fr(float(t[0, j])) for t in (ku, mu, kl, ml))
        p = (a + b) / 2
        # upper - z^2 is concave (extreme at the ends); z^2 - lower is convex (minimum at kl / 2).
        for z in [a, b, p] + ([Kl / 2] if a < Kl / 2 < b else []):
            assert Kl * z + Ml <= z * z <= Ku * z + Mu, (j, float(a), float(b), float(z))
        scale = 1 + max(a * a, b * b)
        assert Ku * p + Mu - (a * a + b * b) / 2 <= Fr(2e-14) * scale, ("chord looser than documented", j)
        assert p * p - (Kl * p + Ml) <= Fr(2e-14) * scale, ("tangent looser than documented", j)
        if a == b:
            assert Ku == 0 and Mu - a * a <= Fr(3 * 2.0**-52) * a * a + (Fr(2.0**-1072) if a else 0), j


# ---------------------------------------------------------------------------------------------
# scalar_function and the constructors


def test_scalar_function_names_and_defaults():
    assert type(scalar_function("relu")) is ReLU
    assert type(scalar_function("tanh")) is Tanh
    leaky, smooth = scalar_function("leaky_relu"), scalar_function("smooth_relu")
    assert type(leaky) is LeakyReLU and leaky.a == torch.nn.LeakyReLU().negative_slope == 0.01
    assert type(smooth) is SmoothReLU and smooth.d == 0.1  # nldpc.nn.activations.SmoothReLU's default
    from nldpc.nn.activations import SmoothReLU as NetSmoothReLU
    assert smooth.d == NetSmoothReLU().d
    assert scalar_function("leaky_relu", leaky_slope=0.2).a == 0.2
    assert scalar_function("smooth_relu", smooth_d=0.5).d == 0.5
    assert LeakyReLU().a == 0.01
    for bad in ("softplus", "RELU", "gelu"):
        with pytest.raises(ValueError) as info:
            scalar_function(bad)
        assert str(info.value) == (
            f"the verifier does not support the activation {bad!r}; supported: relu, leaky_relu, smooth_relu, tanh "
            "(softplus is excluded because torch's threshold makes it not exactly convex)")


def test_leaky_relu_accepts_exactly_the_slopes_in_0_1():
    assert LeakyReLU(0.0).a == 0.0 and LeakyReLU(1.0).a == 1.0 and LeakyReLU(0.5).a == 0.5
    for bad in (-0.01, 1.5, 2.0, 2.5):
        with pytest.raises(ValueError) as info:
            LeakyReLU(bad)
        assert str(info.value) == f"leaky_relu: the verifier needs a slope in [0, 1], got {bad}"
