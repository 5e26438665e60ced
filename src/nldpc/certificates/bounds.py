"""Outward-safe linear bounds in float64: the arithmetic under the formal verifier.

A :class:`LinBounds` holds, for a batch of ``M`` input cells and a vector quantity ``z`` of
``k`` entries, two affine functions of the cell variable ``s in [-1, 1]^n``
(``x = centre + radius * s``) in centre/deviation form::

    C(s) - D(s)  <=  z(x)  <=  C(s) + D(s)      for every s in the cell,
    C(s) = C[:, :n, m] @ s + C[:, n, m],        D likewise (the last column is the intercept).

The inequalities hold in **exact real arithmetic** for the coefficients as stored. Every
operation bounds its own floating-point rounding a priori (Higham's ``gamma_n = n u / (1 - n u)``
with ``u = 2^-53``, doubled to cover the rounding of the margin itself) and adds it to the
deviation's intercept, rounded one ulp further up with ``nextafter``. Concrete bounds
(:meth:`LinBounds.concretize`) are rounded outward the same way.

Shapes: ``C, D: (k, n + 1, M)``. A zero radius turns the bounds into rigorous point
enclosures, which is how counterexamples are checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

from .eigen import lambda_max_upper
from .rounding import ROUND, down, gamma, up

__all__ = ["LinBounds", "gamma", "up", "down", "ROUND", "imatmul", "interval_mul", "to_centre_radius"]

def _mm(W: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """``W (k', k)`` times ``A (k, ...)`` over the first axis."""
    return (W @ A.reshape(A.shape[0], -1)).reshape((W.shape[0],) + A.shape[1:])


@dataclass(frozen=True, eq=False)
class LinBounds:
    """Affine lower and upper bounds of a vector quantity over a batch of cells (see module doc)."""

    C: torch.Tensor
    D: torch.Tensor

    @property
    def k(self) -> int:
        return int(self.C.shape[0])

    @property
    def n(self) -> int:
        return int(self.C.shape[1]) - 1

    @property
    def M(self) -> int:
        return int(self.C.shape[2])

    @staticmethod
    def cells(centre: torch.Tensor, radius: torch.Tensor) -> LinBounds:
        """The identity ``z = x`` on the cells ``|x - centre| <= radius``, both of shape ``(M, n)``."""
        M, n = centre.shape
        C = torch.zeros(n, n + 1, M, dtype=torch.float64)
        idx = torch.arange(n)
        C[idx, idx, :] = radius.T.to(torch.float64)
        C[:, n, :] = centre.T.to(torch.float64)
        return LinBounds(C, torch.zeros_like(C))

    @cached_property
    def mass(self) -> torch.Tensor:
        """``sum_j |C_ij| + |D_ij|`` (intercepts included), shape ``(k, M)``: scale of rounding errors."""
        return self.C.abs().sum(1) + self.D.abs().sum(1)

    @staticmethod
    def _fresh(C: torch.Tensor, D: torch.Tensor, slack: torch.Tensor) -> LinBounds:
        """Bounds ``(C, D)`` with ``slack`` added to ``D``'s intercept in place (``D`` must be new)."""
        D[:, -1] = up(D[:, -1] + slack)
        return LinBounds(C, D)

    def _pad(self, slack: torch.Tensor) -> LinBounds:
        """Add ``slack >= 0`` of shape ``(k, M)`` to the deviation's intercept, rounded up."""
        return LinBounds._fresh(self.C, self.D.clone(), slack)

    def concretize(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Sound interval ``[lo, hi]`` of ``z`` over each cell, each of shape ``(k, M)``."""
        U = self.C + self.D
        L = self.C - self.D
        su = U[:, :-1].abs().sum(1)
        sl = L[:, :-1].abs().sum(1)
        e = gamma(self.n + 4) * self.mass
        hi = up(U[:, -1] + su + e)
        lo = down(L[:, -1] - sl - e)
        return lo, hi

    def rows(self, index) -> LinBounds:
        """The entries ``z[index]`` (exact)."""
        return LinBounds(self.C[index], self.D[index])

    def cols(self, index: torch.Tensor) -> LinBounds:
        """The cells ``index`` (exact)."""
        return LinBounds(self.C[:, :, index], self.D[:, :, index])

    def neg(self) -> LinBounds:
        """``-z`` (exact)."""
        return LinBounds(-self.C, self.D)

    def add(self, other: LinBounds) -> LinBounds:
        """``z + w`` for two quantities of the same shape."""
        slack = gamma(4) * (self.mass + other.mass)
        return LinBounds._fresh(self.C + other.C, self.D + other.D, slack)

    def sub(self, other: LinBounds) -> LinBounds:
        """``z - w``."""
        return self.add(other.neg())

    def scale(self, t: torch.Tensor) -> LinBounds:
        """``t z`` for a factor ``t >= 0`` per cell, shape ``(M,)``."""
        t = t.to(torch.float64)
        return LinBounds._fresh(self.C * t, self.D * t, gamma(2) * self.mass * t)

    def widen(self, t: torch.Tensor) -> LinBounds:
        """Bounds moved outward by ``t >= 0`` (shape ``(k, M)`` or broadcastable)."""
        return self._pad(torch.as_tensor(t, dtype=torch.float64).expand(self.k, self.M))

    def shift(self, c_lo: torch.Tensor, c_hi: torch.Tensor) -> LinBounds:
        """``z + c`` for a constant ``c`` in ``[c_lo, c_hi]`` of shape ``(k,)``."""
        cc = 0.5 * (c_lo + c_hi)
        cr = torch.maximum(c_hi - cc, cc - c_lo)
        C = self.C.clone()
        C[:, -1] = C[:, -1] + cc[:, None]
        slack = cr[:, None] + gamma(4) * (cc.abs()[:, None] + self.C[:, -1].abs() + cr[:, None])
        return LinBounds(C, self.D)._pad(slack)

    def affine(
        self,
        W: torch.Tensor,
        c_lo: torch.Tensor | None = None,
        c_hi: torch.Tensor | None = None,
        *,
        W_rad: torch.Tensor | None = None,
        nonneg: bool = False,
    ) -> LinBounds:
        """``W z + c`` for every ``W`` within ``W_rad`` of the given one and ``c`` in ``[c_lo, c_hi]``.

        Parameters
        ----------
        W : Tensor, shape (k', k)
        c_lo, c_hi : Tensor, shape (k',), optional
            Interval of the constant term (a point when ``c_hi`` is omitted).
        W_rad : Tensor, shape (k', k), optional
            Elementwise radius of the uncertainty of ``W`` (e.g. its own rounding).
        nonneg : bool
            ``W >= 0`` elementwise (``|W| = W``).
        """
        Wa = W if nonneg else W.abs()
        C = _mm(W, self.C)
        D = _mm(Wa, self.D)
        slack = gamma(self.k + 2) * (Wa @ self.mass)
        if W_rad is not None:
            lo, hi = self.concretize()
            zmax = torch.maximum(lo.abs(), hi.abs())
            slack = slack + (1.0 + gamma(self.k + 2)) * (W_rad @ zmax)
        out = LinBounds._fresh(C, D, slack)
        if c_lo is not None:
            out = out.shift(c_lo, c_lo if c_hi is None else c_hi)
        return out

    def lines(self, ku: torch.Tensor, mu: torch.Tensor, kl: torch.Tensor, ml: torch.Tensor) -> LinBounds:
        """``f(z)`` from per-entry lines ``kl z + ml <= f(z) <= ku z + mu`` valid on the concrete range.

        Slopes may have any sign; all four arrays have shape ``(k, M)``. With ``U = C + D`` and
        ``L = C - D`` the upper bound is ``ku U + mu`` where ``ku >= 0`` (``ku L + mu`` otherwise),
        and likewise below, which in centre/deviation form reads as below.
        """
        a = 0.5 * (ku + kl)
        b = 0.5 * (ku.abs() - kl.abs())
        c = 0.5 * (ku - kl)
        d = 0.5 * (ku.abs() + kl.abs())
        C = a[:, None] * self.C + b[:, None] * self.D
        D = c[:, None] * self.C + d[:, None] * self.D
        C[:, -1] += 0.5 * (mu + ml)
        D[:, -1] += 0.5 * (mu - ml)
        slack = gamma(8) * (d * self.mass + mu.abs() + ml.abs())
        return LinBounds._fresh(C, D, slack)



def imatmul(
    Ac: torch.Tensor, Ar: torch.Tensor, Bc: torch.Tensor, Br: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre-radius interval product: every ``A B`` with ``|A - Ac| <= Ar``, ``|B - Bc| <= Br``.

    Shapes ``(p, q) @ (q, r)`` (or ``(q,)`` vectors); returns ``(centre, radius)`` of the product.
    """
    C = Ac @ Bc
    q = Ac.shape[-1]
    R = Ac.abs() @ Br + Ar @ (Bc.abs() + Br) + gamma(q + 2) * (Ac.abs() @ Bc.abs())
    return C, up(R * (1.0 + gamma(q + 4)))


def interval_mul(al: torch.Tensor, ah: torch.Tensor, bl: torch.Tensor, bh: torch.Tensor):
    """Elementwise ``[al, ah] * [bl, bh]`` rounded outward; returns ``(lo, hi)``."""
    p = torch.stack([al * bl, al * bh, ah * bl, ah * bh])
    return down(p.min(0).values), up(p.max(0).values)


def to_centre_radius(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An interval ``[lo, hi]`` as a float centre and a radius that covers it."""
    c = 0.5 * (lo + hi)
    return c, up(torch.maximum(hi - c, c - lo))


def _left(P: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """``P @ G[m]`` for every ``m``: ``P (k, k)``, ``G (M, k, n)``, as one matrix product."""
    M, k, n = G.shape
    return (P @ G.transpose(0, 1).reshape(k, M * n)).reshape(k, M, n).transpose(0, 1)


def _gram(G: torch.Tensor, PG: torch.Tensor) -> torch.Tensor:
    """``G[m]' PG[m]`` for every ``m``, ``(M, n, n)``."""
    return G.transpose(1, 2) @ PG


def quad_diff_upper(P: torch.Tensor, xb: LinBounds, yb: LinBounds, t: torch.Tensor | None = None) -> torch.Tensor:
    """Upper bound of ``y' P y - t x' P x`` over each cell, shape ``(M,)``, with ``P`` symmetric and
    ``t >= 0`` a factor per cell (shape ``(M,)``; ``None``: 1).

    Both quantities are affine in the cell variable ``s`` up to their deviations
    (``x = Gx s + hx + dx``, ``|dx| <= D_x``), so the difference is an exact quadratic form in
    ``s`` plus bounded deviation terms. Its quadratic part ``s' H s`` is bounded by
    ``n max(lambda_max(H), 0)`` over the box: where the closed loop is linear on the cell,
    ``H`` is negative semidefinite and the bound keeps the cancellation between the two terms.
    """
    n = xb.n
    Pa = P.abs()

    def parts(b: LinBounds):
        G = b.C[:, :n].permute(2, 0, 1)  # (M, k, n)
        h = b.C[:, n].T  # (M, k)
        d = (b.D[:, :n].abs().sum(1) + b.D[:, n]).T.clamp(min=0.0)  # (M, k) bound of the deviation
        return G, h, d

    Gy, hy, dy = parts(yb)
    Gx, hx, dx = parts(xb)
    # The x part's factor: one more rounding per product with t (a relative u, inside gamma(2n + 8)).
    one = t is None
    tt = torch.ones(Gx.shape[0], dtype=Gx.dtype) if one else t.to(Gx.dtype)
    # Products with the one matrix P as a single matrix product each (broadcast against a batch, torch
    # copies P per cell); matrix-vector products per cell as broadcast sums. Rounding bounds hold for
    # any summation order.
    PGy, PGx = _left(P, Gy), _left(P, Gx)
    Hx = _gram(Gx, PGx)
    H = _gram(Gy, PGy) - (Hx if one else tt[:, None, None] * Hx)
    H = 0.5 * (H + H.transpose(1, 2))
    lx = (hx[:, :, None] * PGx).sum(1)
    lin = 2.0 * ((hy[:, :, None] * PGy).sum(1) - (lx if one else tt[:, None] * lx))
    Phy, Phx = hy @ P, hx @ P
    cx = (Phx * hx).sum(1)
    c0 = (Phy * hy).sum(1) - (cx if one else tt * cx)
    g = gamma(2 * n + 6) if one else gamma(2 * n + 8)
    aGy, aGx, ahy, ahx = Gy.abs(), Gx.abs(), hy.abs(), hx.abs()
    eH = g * (_gram(aGy, _left(Pa, aGy)) + tt[:, None, None] * _gram(aGx, _left(Pa, aGx)))
    lam_up = lambda_max_upper(H)  # proven, not the eigensolver's word
    lam_p = lam_up.clamp(min=0.0)
    e_lin = g * 2.0 * (((ahy @ Pa)[:, :, None] * aGy).sum(1)
                       + tt[:, None] * ((ahx @ Pa)[:, :, None] * aGx).sum(1)).sum(1)
    e_c0 = g * (((ahy @ Pa) * ahy).sum(1) + tt * ((ahx @ Pa) * ahx).sum(1))

    def dev(G, h, d):
        # |2 d' P (G s + h) + d' P d| over the box, for any deviation |d_i| <= d_i.
        z = _left(P, G).abs().sum(2) + (h @ P).abs()
        return 2.0 * (d * z).sum(1) + ((d @ Pa) * d).sum(1)

    extra = dev(Gy, hy, dy) + tt * dev(Gx, hx, dx) + n * torch.linalg.matrix_norm(eH) + e_lin + e_c0 + n * lam_p
    # q(s) = s' (H - lam_p I) s + lin' s + c0 is concave: below its tangent plane at any s0. The plane
    # at s0 = 0 gives c0 + sum |lin|; a few projected gradient steps move s0 towards the maximiser.
    Hm = H - lam_p[:, None, None] * torch.eye(n, dtype=H.dtype)
    step = 0.5 / torch.linalg.matrix_norm(Hm).clamp(min=1e-300)
    s0 = torch.zeros_like(lin)
    for _ in range(12):
        grad = 2.0 * (Hm @ s0[:, :, None])[:, :, 0] + lin
        s0 = (s0 + step[:, None] * grad).clamp(-1.0, 1.0)
    Hs = (Hm @ s0[:, :, None])[:, :, 0]
    grad = 2.0 * Hs + lin
    q0 = (s0 * Hs).sum(1) + (lin * s0).sum(1) + c0
    plane = q0 + torch.maximum(grad * (1.0 - s0), grad * (-1.0 - s0)).sum(1)
    # Rounding of q0, of the gradient (|grad_i error| <= gamma (2 sum_j |Hm_ij| + |lin_i|), times |1 -+ s0_i| <= 2)
    # and of Hm = H - lam_p I itself: all below gamma * mag.
    mag = 6.0 * Hm.abs().sum((1, 2)) + 3.0 * lin.abs().sum(1) + c0.abs() + grad.abs().sum(1)
    at_zero = c0 + lin.abs().sum(1)
    best = torch.minimum(at_zero + gamma(n + 4) * (c0.abs() + lin.abs().sum(1)), plane + gamma(2 * n + 8) * mag)
    total = best + extra
    return up(total + gamma(n + 8) * (total.abs() + extra))
