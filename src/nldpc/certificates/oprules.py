"""Sound bounds of the elementwise operations met in a plant's ``step``, on :class:`LinBounds`.

Every rule takes the bounds of its operands over a batch of cells and returns bounds of the
result that hold in exact real arithmetic for every state of each cell, with the rounding of
the rule's own float64 arithmetic covered (as in :mod:`~nldpc.certificates.bounds`).

* ``x * y`` of two bounded quantities: with ``[a_c - a_r, a_c + a_r]`` and ``[b_c - b_r, b_c + b_r]``
  their ranges, the identity ``x y = a_c y + b_c x - a_c b_c + (x - a_c)(y - b_c)`` with
  ``|(x - a_c)(y - b_c)| <= a_r b_r``: the mean of McCormick's two lower (and two upper)
  planes, linear in both operands and as wide as McCormick's envelope at the centre.
* ``z^2``: the chord above, the tangent at the midpoint below (:func:`~.relax.square_lines`).
* smooth ``f`` (``sin``, ``cos``, ``exp``, ``1/z``): the tangent at the midpoint ``p`` with the
  Taylor remainder ``f''(xi) (z - p)^2 / 2`` bounded by an enclosure of ``f''`` on the range;
  where that enclosure has one sign the function is convex (concave) on the range and the chord
  replaces the upper (lower) line. For ``sin``/``cos`` the range is enclosed exactly (extrema at
  the multiples of ``pi/2`` the interval contains, decided with a safety margin that only ever
  adds an extremum), and a constant line is used where it is tighter on average over the range
  (at the midpoint; keeping the line elsewhere keeps the result's dependence on the state).
* ``tanh``, ``relu``, ``clamp``: the monotone relaxations of :mod:`~nldpc.certificates.relax`;
  ``sqrt`` (concave): the tangent above, the chord below; ``abs``: the chord above, ``+-z`` below.

Torch's float64 ``sin``, ``cos``, ``exp`` are trusted to within :data:`LIBM_ULPS` units in the
last place (relative; SLEEF and glibc document at most 1 ulp), ``sqrt`` and division are
correctly rounded (IEEE 754). Where an operation is undefined on part of a cell (``sqrt`` of a
negative number, division by a range containing 0, ``exp`` overflowing) the rule returns a
mask of those cells; the caller makes their bounds unbounded so that they are never proven.
"""

from __future__ import annotations

import math

import torch

from .bounds import ROUND, LinBounds, down, gamma, to_centre_radius, up
from .relax import Clamp, ReLU, Tanh, _chord, relax, square_lines

__all__ = ["LIBM_ULPS", "scale", "mul", "square", "unary", "clamp_lines", "UNARY"]

F64 = torch.float64
#: Relative error accepted for torch's float64 transcendental functions, in units of ``2^-53``.
LIBM_ULPS = 8.0
_REL = LIBM_ULPS * ROUND
_TINY = 2.0**-1000  # an absolute floor for the relative margins (covers results near 0)
_TWO_PI_LO = 2 * math.pi * (1 - 4 * ROUND)


def _enc(v: torch.Tensor, rel: float = _REL) -> torch.Tensor:
    """Error bound of a libm value ``v``: ``rel |v|`` plus a tiny absolute floor."""
    return up(rel * v.abs() + _TINY)


def scale(z: LinBounds, c_lo: torch.Tensor, c_hi: torch.Tensor) -> LinBounds:
    """``c z`` entrywise for every constant ``c`` in ``[c_lo, c_hi]`` (shape ``(k,)``)."""
    cc, cr = to_centre_radius(c_lo, c_hi)
    C = cc[:, None, None] * z.C
    D = cc.abs()[:, None, None] * z.D
    slack = gamma(3) * cc.abs()[:, None] * z.mass
    if bool((cr > 0).any()):
        lo, hi = z.concretize()
        slack = slack + (1 + gamma(3)) * cr[:, None] * torch.maximum(lo.abs(), hi.abs())
    return LinBounds._fresh(C, D.clone(), slack)


def _scale_rows(z: LinBounds, c: torch.Tensor) -> LinBounds:
    """``c z`` for a per-cell float factor ``c`` of shape ``(k, M)`` (exactly that float)."""
    C = c[:, None, :] * z.C
    D = c.abs()[:, None, :] * z.D
    return LinBounds._fresh(C, D, gamma(3) * c.abs() * z.mass)


def mul(a: LinBounds, b: LinBounds) -> LinBounds:
    """``a b`` entrywise for two bounded quantities (see the module docstring)."""
    alo, ahi = a.concretize()
    blo, bhi = b.concretize()
    ac, ar = to_centre_radius(alo, ahi)
    bc, br = to_centre_radius(blo, bhi)
    lin = _scale_rows(b, ac).add(_scale_rows(a, bc))
    p = ac * bc
    rem = up(ar * br * (1 + gamma(2)))
    # lin - ac bc +- rem: the constant product rounded outward, the remainder as a deviation.
    C = lin.C.clone()
    C[:, -1] = C[:, -1] - p
    slack = rem + gamma(3) * (p.abs() + lin.C[:, -1].abs())
    return LinBounds._fresh(C, lin.D.clone(), slack)


def square(z: LinBounds) -> LinBounds:
    """``z^2`` entrywise."""
    lo, hi = z.concretize()
    return z.lines(*square_lines(lo, hi))


def _taylor(lo, hi, fp, efp, k, ek, m2lo, m2hi):
    """Lines valid on ``[lo, hi]`` from ``f(p)`` (within ``efp``), a slope ``k`` within ``ek`` of
    ``f'(p)`` and an enclosure ``[m2lo, m2hi]`` of ``f''`` on the range, ``p`` the midpoint."""
    p = 0.5 * (lo + hi)
    r = up(torch.maximum(hi - p, p - lo))
    m0 = fp - k * p
    e = efp + ek * r + gamma(3) * (fp.abs() + (k * p).abs())
    half_r2 = 0.5 * r * r * (1 + gamma(3))
    rhi = up(m2hi.clamp(min=0.0) * half_r2)
    rlo = up((-m2lo).clamp(min=0.0) * half_r2)
    pad = gamma(4) * (m0.abs() + e + rhi + rlo)
    mu = up(m0 + e + rhi + pad)
    ml = down(m0 - e - rlo - pad)
    return k, mu, k, ml


def _finish(lo, hi, lines, f_lo_enc, f_hi_enc, m2lo, m2hi, rng=None):
    """Replace the Taylor lines by chords where ``f`` is convex/concave on the range, and by the
    constants of the range enclosure ``rng = (flo, fhi)`` where those are tighter."""
    ku, mu, kl, ml = lines
    (a_lo, a_hi), (b_lo, b_hi) = f_lo_enc, f_hi_enc
    kc, mc = _chord(a_hi, b_hi, lo, hi, above=True, kmax=None)
    cvx = m2lo >= 0
    ku, mu = torch.where(cvx, kc, ku), torch.where(cvx, mc, mu)
    kc, mc = _chord(a_lo, b_lo, lo, hi, above=False, kmax=None)
    ccv = m2hi <= 0
    kl, ml = torch.where(ccv, kc, kl), torch.where(ccv, mc, ml)
    if rng is not None:
        flo, fhi = rng
        # A constant replaces a line where it is tighter on average over the range, i.e. at the
        # midpoint (a line's mean over [lo, hi]): not where it only beats the line's extreme value,
        # which holds on almost every monotone range and would discard the dependence on the state.
        p = 0.5 * (lo + hi)
        zero = torch.zeros_like(lo)
        use_u, use_l = fhi <= mu + ku * p, flo >= ml + kl * p
        ku, mu = torch.where(use_u, zero, ku), torch.where(use_u, fhi, mu)
        kl, ml = torch.where(use_l, zero, kl), torch.where(use_l, flo, ml)
    return ku, mu, kl, ml


def _contains(lo, hi, c: float) -> torch.Tensor:
    """Whether ``[lo, hi]`` may contain ``c + 2 pi j`` for an integer ``j`` (never a false 'no')."""
    t_lo = (lo - c) / (2 * math.pi)
    t_hi = (hi - c) / (2 * math.pi)
    slack = 1e-9 * (1.0 + t_lo.abs() + t_hi.abs())
    return (torch.floor(t_hi + slack) >= torch.ceil(t_lo - slack)) | ((hi - lo) >= _TWO_PI_LO)


def _trig(lo, hi, name: str):
    fn, dfn = (torch.sin, torch.cos) if name == "sin" else (torch.cos, lambda t: -torch.sin(t))
    top, bottom = (0.5 * math.pi, -0.5 * math.pi) if name == "sin" else (0.0, math.pi)
    vlo, vhi = fn(lo), fn(hi)
    elo, ehi = _enc(vlo), _enc(vhi)
    flo = torch.minimum(down(vlo - elo), down(vhi - ehi))
    fhi = torch.maximum(up(vlo + elo), up(vhi + ehi))
    one = torch.ones_like(lo)
    fhi = torch.where(_contains(lo, hi, top), one, fhi).clamp(max=1.0)
    flo = torch.where(_contains(lo, hi, bottom), -one, flo).clamp(min=-1.0)
    p = 0.5 * (lo + hi)
    fp, k = fn(p), dfn(p)
    # f'' = -f for both: its enclosure on the range is -[flo, fhi].
    m2lo, m2hi = -fhi, -flo
    lines = _taylor(lo, hi, fp, _enc(fp), k, _enc(k), m2lo, m2hi)
    enc_lo = (down(vlo - elo), up(vlo + elo))
    enc_hi = (down(vhi - ehi), up(vhi + ehi))
    return _finish(lo, hi, lines, enc_lo, enc_hi, m2lo, m2hi, (flo, fhi)), None


_EXP_MAX = 700.0


def _exp(lo, hi):
    bad = hi > _EXP_MAX
    lo, hi = lo.clamp(max=_EXP_MAX), hi.clamp(max=_EXP_MAX)
    vlo, vhi = torch.exp(lo), torch.exp(hi)
    enc_lo = (down(vlo - _enc(vlo)).clamp(min=0.0), up(vlo + _enc(vlo)))
    enc_hi = (down(vhi - _enc(vhi)).clamp(min=0.0), up(vhi + _enc(vhi)))
    p = 0.5 * (lo + hi)
    fp = torch.exp(p)
    m2lo, m2hi = enc_lo[0], enc_hi[1]
    lines = _taylor(lo, hi, fp, _enc(fp), fp, _enc(fp), m2lo, m2hi)
    return _finish(lo, hi, lines, enc_lo, enc_hi, m2lo, m2hi, (enc_lo[0], enc_hi[1])), bad


def _sqrt(lo, hi):
    bad = lo < 0
    lo, hi = lo.clamp(min=0.0), hi.clamp(min=0.0)
    vlo, vhi = torch.sqrt(lo), torch.sqrt(hi)  # correctly rounded: one ulp
    enc_lo, enc_hi = (down(vlo), up(vlo)), (down(vhi), up(vhi))
    p = 0.5 * (lo + hi)
    sp = torch.sqrt(p)
    pos = p > 0
    # Concave: the tangent at p > 0 lies above on all of [0, inf): f(p) + (z - p) / (2 f(p)).
    k = torch.where(pos, 0.5 / torch.where(pos, sp, torch.ones_like(sp)), torch.zeros_like(sp))
    ek = up(4 * ROUND * k)
    inf_m2 = torch.zeros_like(lo)
    ku, mu, _, _ = _taylor(lo, hi, sp, up(2 * ROUND * sp), k, ek, inf_m2, inf_m2)
    # p = 0 (a zero-width range at 0): the constant 0 above.
    ku, mu = torch.where(pos, ku, torch.zeros_like(ku)), torch.where(pos, mu, torch.zeros_like(mu))
    kl, ml = _chord(enc_lo[0], enc_hi[0], lo, hi, above=False, kmax=None)
    return (ku, mu, kl, ml), bad


_RECIP_MIN = 2.0**-300


def _reciprocal(lo, hi):
    """``1 / z`` on a range of one sign (``1/z = -1/(-z)`` below 0)."""
    neg = hi < 0
    a = torch.where(neg, -hi, lo)
    # Ranges reaching 0 are undefined; ranges within 2^-300 of it are refused too (1/a^3 would overflow).
    bad = ~(a >= _RECIP_MIN)
    a = a.clamp(min=_RECIP_MIN)
    b = torch.where(neg, -lo, hi).clamp(min=_RECIP_MIN)
    b = torch.maximum(a, b)
    va, vb = 1.0 / a, 1.0 / b
    enc_a, enc_b = (down(va), up(va)), (down(vb), up(vb))
    p = 0.5 * (a + b)
    fp = 1.0 / p
    k = -(fp * fp)
    m2lo = down(2.0 * vb * vb * vb * (1 - gamma(4)))
    m2hi = up(2.0 * va * va * va * (1 + gamma(4)))
    lines = _taylor(a, b, fp, up(ROUND * fp), k, up(4 * ROUND * fp * fp), m2lo, m2hi)
    ku, mu, kl, ml = _finish(a, b, lines, enc_a, enc_b, m2lo, m2hi, (enc_b[0], enc_a[1]))
    # Mirror for negative ranges: g(z) = -f(-z), so the upper line of g is -(lower line of f at -z).
    ku, kl, mu, ml = (torch.where(neg, kl, ku), torch.where(neg, ku, kl),
                      torch.where(neg, -ml, mu), torch.where(neg, -mu, ml))
    return (ku, mu, kl, ml), bad


def _abs(lo, hi):
    one, zero = torch.ones_like(lo), torch.zeros_like(lo)
    kc, mc = _chord(lo.abs(), hi.abs(), lo, hi, above=True, kmax=None)
    pos, neg = lo >= 0, hi <= 0
    ku = torch.where(pos, one, torch.where(neg, -one, kc))
    mu = torch.where(pos | neg, zero, mc)
    kl = torch.where(pos, one, torch.where(neg, -one, torch.where(hi >= -lo, one, -one)))
    return (ku, mu, kl, zero), None


def _monotone(fn):
    return lambda lo, hi: (relax(fn, lo, hi), None)


#: ``name -> rule(lo, hi) -> ((ku, mu, kl, ml), bad_mask or None)``.
UNARY = {"sin": lambda lo, hi: _trig(lo, hi, "sin"), "cos": lambda lo, hi: _trig(lo, hi, "cos"),
         "exp": _exp, "sqrt": _sqrt, "reciprocal": _reciprocal, "abs": _abs,
         "tanh": _monotone(Tanh()), "relu": _monotone(ReLU())}


def unary(name: str, z: LinBounds) -> tuple[LinBounds, torch.Tensor | None]:
    """``f(z)`` entrywise for ``f = UNARY[name]``; also the mask ``(k, M)`` of undefined entries."""
    lo, hi = z.concretize()
    lines, bad = UNARY[name](lo, hi)
    return z.lines(*lines), bad


def clamp_lines(z: LinBounds, a: float | None, b: float | None) -> LinBounds:
    """``min(max(z, a), b)`` for constants ``a <= b`` (either may be omitted)."""
    lo, hi = z.concretize()
    k = z.k
    full = torch.full((k,), -math.inf if a is None else float(a), dtype=F64)
    top = torch.full((k,), math.inf if b is None else float(b), dtype=F64)
    if a is not None and b is not None:
        return z.lines(*relax(Clamp(full, top), lo, hi))
    if a is not None:  # max(z, a) = relu(z - a) + a
        s = z.shift(-full, -full)
        s = s.lines(*relax(ReLU(), *s.concretize()))
        return s.shift(full, full)
    s = z.neg().shift(top, top)  # min(z, b) = b - relu(b - z)
    s = s.lines(*relax(ReLU(), *s.concretize()))
    return s.neg().shift(top, top)
