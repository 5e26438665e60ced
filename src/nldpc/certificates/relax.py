"""Sound linear relaxations of the scalar functions met in policies, plants and ICNNs.

Every function here is non-decreasing with slope at most ``lipschitz``. For an input range
``[lo, hi]`` (per entry, shape ``(k, M)``) :func:`relax` returns lines
``kl z + ml <= f(z) <= ku z + mu`` valid on all of ``[lo, hi]`` in exact arithmetic:

* convex on ``[lo, hi]``: the chord above (moved up until it clears both endpoint enclosures,
  which suffices for a convex function), a tangent at the midpoint below;
* concave: the mirror image;
* neither (``tanh`` or a clamp across both of its corners): a constant, or the line of
  slope ``lipschitz`` through an endpoint, whichever is tighter at the midpoint.

Enclosures ``enclose(z) -> (lo, hi)`` bound the exact value of ``f`` at a float ``z``:
exact for piecewise-linear functions, a stated relative margin for the others.
"""

from __future__ import annotations

import torch

from .bounds import ROUND, down, gamma, up

# The smallest positive float64 (subnormal). ``up``/``down`` keep zeros, so a product that
# underflows to zero although its exact value is not zero needs this absolute step.
_TINY = 2.0**-1074

__all__ = ["Monotone", "ReLU", "LeakyReLU", "SmoothReLU", "Tanh", "Clamp", "TanhSaturation", "relax",
           "square_lines", "scalar_function"]


class Monotone:
    """A non-decreasing scalar function, applied entrywise to ``(k, M)`` tensors."""

    lipschitz = 1.0

    def enclose(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def tangent(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Slope ``k``, intercept ``m`` and an error ``e`` per unit of ``|z| + |p| + 1``.

        The supporting line of ``f`` at ``p`` lies within ``e (|z| + |p| + 1)`` of ``k z + m``.
        """
        raise NotImplementedError

    def convex(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def concave(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class ReLU(Monotone):

    def enclose(self, z):
        f = z.clamp(min=0.0)
        return f, f

    def tangent(self, p):
        k = (p > 0).to(p.dtype)
        return k, torch.zeros_like(p), torch.zeros_like(p)

    def convex(self, lo, hi):
        return torch.ones_like(lo, dtype=torch.bool)

    def concave(self, lo, hi):
        return (hi <= 0) | (lo >= 0)


class LeakyReLU(Monotone):

    def __init__(self, slope: float = 0.01) -> None:
        if not 0 <= slope <= 1:
            raise ValueError(f"leaky_relu: the verifier needs a slope in [0, 1], got {slope}")
        self.a = float(slope)

    def enclose(self, z):
        f = torch.where(z >= 0, z, self.a * z)
        neg = z < 0
        lo = torch.where(neg, down(f), f)
        if self.a > 0:  # a * z underflows to -0 for tiny z < 0, whose exact value is below zero
            lo = torch.where(neg & (f == 0), torch.full_like(f, -_TINY), lo)
        return lo, torch.where(neg, up(f), f)

    def tangent(self, p):
        k = torch.where(p > 0, torch.ones_like(p), torch.full_like(p, self.a))
        return k, torch.zeros_like(p), torch.zeros_like(p)

    def convex(self, lo, hi):
        return torch.ones_like(lo, dtype=torch.bool)

    def concave(self, lo, hi):
        return (hi <= 0) | (lo >= 0)


class SmoothReLU(Monotone):
    """Kolter-Manek ReHU: ``0``, ``z^2 / (2d)`` on ``(0, d)``, ``z - d/2`` above ``d``."""

    def __init__(self, d: float) -> None:
        self.d = float(d)

    def _f(self, z):
        zc = z.clamp(min=0.0, max=self.d)
        return torch.where(z >= self.d, z - self.d / 2, zc * zc / (2 * self.d))

    def enclose(self, z):
        f = self._f(z)
        err = torch.where(z > 0, 8 * ROUND * (f.abs() + z.abs() + self.d), torch.zeros_like(z))
        return down(f - err).clamp(min=0.0), up(f + err)

    def tangent(self, p):
        k = p.clamp(min=0.0, max=self.d) / self.d
        f = self._f(p)
        m = f - k * p
        e = 16 * ROUND * (1.0 + f.abs() + (k * p).abs() + self.d)
        return k, m, e

    def convex(self, lo, hi):
        return torch.ones_like(lo, dtype=torch.bool)

    def concave(self, lo, hi):
        return (hi <= 0) | (lo >= self.d)


class Tanh(Monotone):
    def enclose(self, z):
        t = torch.tanh(z)
        err = 8 * ROUND * t.abs()
        return down(t - err), up(t + err)

    def tangent(self, p):
        t = torch.tanh(p)
        k = (1.0 - t * t).clamp(min=0.0)
        m = t - k * p
        return k, m, torch.full_like(p, 32 * ROUND) + 16 * ROUND * (t.abs() + (k * p).abs())

    def convex(self, lo, hi):
        return hi <= 0

    def concave(self, lo, hi):
        return lo >= 0


class Clamp(Monotone):
    """``min(max(z, lo), hi)`` with per-row bounds ``lo, hi`` of shape ``(k,)``."""


    def __init__(self, lo: torch.Tensor, hi: torch.Tensor) -> None:
        self.lo, self.hi = lo.to(torch.float64)[:, None], hi.to(torch.float64)[:, None]

    def enclose(self, z):
        f = torch.maximum(torch.minimum(z, self.hi), self.lo)
        return f, f

    def tangent(self, p):
        inside = (p > self.lo) & (p < self.hi)
        k = inside.to(p.dtype)
        m = torch.where(inside, torch.zeros_like(p), torch.where(p >= self.hi, self.hi, self.lo).expand_as(p))
        return k, m, torch.zeros_like(p)

    def convex(self, lo, hi):
        return hi <= self.hi

    def concave(self, lo, hi):
        return lo >= self.lo


class TanhSaturation(Monotone):
    """``hi tanh(v / hi)`` for ``v >= 0``, ``lo tanh(v / lo)`` below (rows ``lo < 0 < hi``)."""

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor) -> None:
        self.lo, self.hi = lo.to(torch.float64)[:, None], hi.to(torch.float64)[:, None]

    def _scale(self, z):
        return torch.where(z >= 0, self.hi, self.lo).expand_as(z)

    def enclose(self, z):
        s = self._scale(z)
        f = s * torch.tanh(z / s)
        # For subnormal z the relative term underflows; z / s and s * t then err by up to
        # (3 |s| + 1) / 2 units of 2^-1074 (f may even be 0), hence the absolute term 2 (1 + |s|).
        err = 16 * ROUND * (f.abs() + z.abs()) + torch.where(z == 0, 0.0, 2 * _TINY * (1.0 + s.abs()))
        return down(f - err), up(f + err)

    def tangent(self, p):
        s = self._scale(p)
        t = torch.tanh(p / s)
        k = (1.0 - t * t).clamp(min=0.0)
        f = s * t
        m = f - k * p
        return k, m, torch.full_like(p, 32 * ROUND) + 32 * ROUND * (f.abs() + (k * p).abs() + p.abs())

    def convex(self, lo, hi):
        return hi <= 0

    def concave(self, lo, hi):
        return lo >= 0


def _chord(fn_l: torch.Tensor, fn_u: torch.Tensor, lo, hi, *, above: bool, kmax: float | None):
    """Line through two endpoint values, shifted to clear both (above or below) in exact arithmetic."""
    width = hi - lo
    safe = torch.where(width > 0, width, torch.ones_like(width))
    k = torch.where(width > 0, (fn_u - fn_l) / safe, torch.zeros_like(width))
    if kmax is not None:
        k = k.clamp(min=0.0, max=kmax)
    m = fn_l - k * lo
    e = gamma(4) * (k.abs() * torch.maximum(lo.abs(), hi.abs()) + m.abs() + torch.maximum(fn_l.abs(), fn_u.abs()))
    if above:
        fix = torch.maximum(fn_l - (k * lo + m), fn_u - (k * hi + m)).clamp(min=0.0)
        return k, up(m + fix + e)
    fix = torch.maximum((k * lo + m) - fn_l, (k * hi + m) - fn_u).clamp(min=0.0)
    return k, down(m - fix - e)


def _relax_relu(lo: torch.Tensor, hi: torch.Tensor):
    """ReLU: identity, zero, or (crossing) the chord above and ``0`` or ``z`` below."""
    cross = (lo < 0) & (hi > 0)
    width = torch.where(cross, hi - lo, torch.ones_like(hi))
    chord = torch.where(cross, hi / width, (lo >= 0).to(lo.dtype))
    # Exactly, chord * (hi - lo) = hi; the rounding of the slope and intercept is covered by the pad.
    mu = torch.where(cross, up(-chord * lo + 8 * ROUND * (hi - chord * lo)), torch.zeros_like(hi))
    kl = torch.where(cross, (hi > -lo).to(lo.dtype), chord)
    return chord, mu, kl, torch.zeros_like(hi)


def relax(fn: Monotone, lo: torch.Tensor, hi: torch.Tensor):
    """Lines ``(ku, mu, kl, ml)`` bounding ``fn`` on ``[lo, hi]`` (see the module docstring)."""
    if type(fn) is ReLU:
        return _relax_relu(lo, hi)
    fl_lo, fl_hi = fn.enclose(lo)
    fu_lo, fu_hi = fn.enclose(hi)
    L = fn.lipschitz
    cvx, ccv = fn.convex(lo, hi), fn.concave(lo, hi)
    p = 0.5 * (lo + hi)
    kt, mt, et = fn.tangent(p)
    zscale = torch.maximum(lo.abs(), hi.abs()) + p.abs() + 1.0
    tslack = up(et * zscale)
    # Convex: chord above, tangent below. Concave: tangent above, chord below.
    kc_up, mc_up = _chord(fl_hi, fu_hi, lo, hi, above=True, kmax=L)
    kc_lo, mc_lo = _chord(fl_lo, fu_lo, lo, hi, above=False, kmax=L)
    # Neither: constants, or the slope-L lines through an endpoint.
    kL_u, mL_u = torch.full_like(lo, L), up(fl_hi - L * lo + gamma(3) * (fl_hi.abs() + L * lo.abs()))
    kL_l, mL_l = torch.full_like(lo, L), down(fu_lo - L * hi - gamma(3) * (fu_lo.abs() + L * hi.abs()))
    use_line_u = (fl_hi + L * (p - lo)) < fu_hi
    use_line_l = (fu_lo - L * (hi - p)) > fl_lo
    zero = torch.zeros_like(lo)
    ku_mix = torch.where(use_line_u, kL_u, zero)
    mu_mix = torch.where(use_line_u, mL_u, fu_hi)
    kl_mix = torch.where(use_line_l, kL_l, zero)
    ml_mix = torch.where(use_line_l, mL_l, fl_lo)
    ku = torch.where(cvx, kc_up, torch.where(ccv, kt, ku_mix))
    mu = torch.where(cvx, mc_up, torch.where(ccv, up(mt + tslack), mu_mix))
    kl = torch.where(cvx, kt, torch.where(ccv, kc_lo, kl_mix))
    ml = torch.where(cvx, down(mt - tslack), torch.where(ccv, mc_lo, ml_mix))
    # Degenerate ranges: constants (f is non-decreasing).
    flat = ~(hi > lo)
    ku = torch.where(flat, zero, ku)
    kl = torch.where(flat, zero, kl)
    mu = torch.where(flat, fu_hi, mu)
    ml = torch.where(flat, fl_lo, ml)
    return ku, mu, kl, ml


def square_lines(lo: torch.Tensor, hi: torch.Tensor):
    """Lines bounding ``z^2`` on ``[lo, hi]``: the chord above, the tangent at the midpoint below."""
    # z * z underflows to 0 for |z| < 2^-537; its exact value is then below one unit of 2^-1074.
    sl_hi = torch.where((lo * lo == 0) & (lo != 0), _TINY, up(lo * lo))
    su_hi = torch.where((hi * hi == 0) & (hi != 0), _TINY, up(hi * hi))
    ku, mu = _chord(sl_hi, su_hi, lo, hi, above=True, kmax=None)
    p = 0.5 * (lo + hi)
    kl = 2.0 * p
    ml = torch.where((p * p == 0) & (p != 0), -_TINY, down(-(p * p)))  # p * p may underflow to 0
    flat = ~(hi > lo)
    zero = torch.zeros_like(lo)
    hi = torch.maximum(sl_hi, su_hi)
    ku = torch.where(flat, zero, ku)
    mu = torch.where(flat, hi, mu)
    # For a flat range the tangent at p = lo = hi is exact up to the rounding of p * p.
    return ku, mu, kl, ml


def scalar_function(name: str, *, smooth_d: float = 0.1, leaky_slope: float = 0.01) -> Monotone:
    """The relaxation of an activation by its :mod:`nldpc.nn.activations` name.

    Raises
    ------
    ValueError
        For activations the verifier cannot bound soundly (named in the message).
    """
    if name == "relu":
        return ReLU()
    if name == "leaky_relu":
        return LeakyReLU(leaky_slope)
    if name == "smooth_relu":
        return SmoothReLU(smooth_d)
    if name == "tanh":
        return Tanh()
    raise ValueError(
        f"the verifier does not support the activation {name!r}; supported: relu, leaky_relu, smooth_relu, tanh "
        "(softplus is excluded because torch's threshold makes it not exactly convex)"
    )
