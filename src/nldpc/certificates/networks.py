"""The trained modules as float64 functions with sound bound propagation.

The verifier reasons about the **real-arithmetic function defined by the stored weights**
(float32 weights are exact in float64): the policy's first action, the linear plant
(within a stated relative radius, by default the float32 rounding of its matrices), and
the Lyapunov function. Constants the modules compute at run time (``net(0)`` for a policy
with ``zero_at_origin``, its tangent ``J_net(0)`` with ``base_tangent``, ``g(0)`` and ``grad g(0)``
of an ICNN, ``softplus(U_raw)``) are enclosed in intervals, so the bounds hold whatever their
exact values. Rounding of the policy's own float32 evaluation on a device is not covered.

The modules are read only through their exact descriptions (:func:`~nldpc.nn.policy.describe_policy`,
:func:`~nldpc.nn.lyapunov.describe_lyapunov`), the same ones the exporters and the fused training
kernels read; whatever a description refuses is refused here with :class:`UnsupportedModelError`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..nn.describe import MODULE_CALL, Activation, UndescribableModuleError, check_hook_free, check_stock_methods
from ..nn.lyapunov import ICNNDescription, ICNNLyapunov, QuadraticDescription, QuadraticLyapunov, describe_lyapunov
from ..nn.policy import MLPPolicy, describe_policy
from ..plants.base import LinearPlant, Plant
from .bounds import ROUND, LinBounds, down, gamma, imatmul, interval_mul, quad_diff_upper, to_centre_radius, up
from .relax import Clamp, LeakyReLU, Monotone, ReLU, SmoothReLU, TanhSaturation, relax, scalar_function, square_lines
from .vertex import vertex_steps

__all__ = ["PolicyModel", "ICNNModel", "QuadraticModel", "ClosedLoopModel", "lyapunov_model",
           "closed_loop_model", "UnsupportedModelError", "check_linear_plant", "cross_check",
           "probe_states"]

F64 = torch.float64


class UnsupportedModelError(ValueError):
    """The policy, plant or Lyapunov function lacks the structure the verifier needs."""


def _point(x: torch.Tensor) -> LinBounds:
    """Zero-radius cells at the rows of ``x (M, n)``: bounds become rigorous enclosures."""
    x = x.to(F64)
    return LinBounds.cells(x, torch.zeros_like(x))


def box_vertices(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """The ``2^n`` vertices of the box ``lo <= x <= hi`` (shape ``(n,)`` each), ``(2^n, n)`` float64, exact."""
    n = lo.numel()
    bits = torch.tensor(np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T, dtype=F64)
    return torch.where(bits > 0, hi.to(F64), lo.to(F64))


def vertex_upper(V, lo: torch.Tensor, hi: torch.Tensor) -> float:
    """A rigorous upper bound of ``V`` (a verifier model) at every vertex of the box ``lo <= x <= hi``:
    for a convex ``V`` an upper bound of ``V`` on the whole box."""
    _, vhi = V.bounds(_point(box_vertices(lo, hi))).concretize()
    return float(vhi.max())


def _absmax(b: LinBounds) -> torch.Tensor:
    """``max |y_i|`` over each cell, ``(n, M)``."""
    lo, hi = b.concretize()
    return torch.maximum(lo.abs(), hi.abs())


def _sqmin(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``min y^2`` over ``[lo, hi]``, elementwise."""
    return torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(lo * lo, hi * hi))


def _activate(z: LinBounds, fn: Monotone) -> LinBounds:
    lo, hi = z.concretize()
    return z.lines(*relax(fn, lo, hi))


def _refused(exc: UndescribableModuleError) -> UnsupportedModelError:
    return UnsupportedModelError(str(exc))


def _described_lyapunov(V: torch.nn.Module, kind: type, name: str):
    """``describe_lyapunov(V)``, refused unless it is a ``kind`` (the description of an ``nldpc.NAME``)."""
    try:
        d = describe_lyapunov(V)
    except UndescribableModuleError as exc:
        raise _refused(exc) from None
    if not isinstance(d, kind):
        raise UnsupportedModelError(f"lyapunov: expected an nldpc.{name}, got {type(V).__name__}")
    return d


def _hook_free(module: torch.nn.Module, what: str) -> None:
    """:func:`~nldpc.nn.describe.check_hook_free`, refusing with :class:`UnsupportedModelError`."""
    try:
        check_hook_free(module, what)
    except UndescribableModuleError as exc:
        raise _refused(exc) from None


def _stock_methods(obj: object, base: type, methods: tuple[str, ...], what: str) -> None:
    """:func:`~nldpc.nn.describe.check_stock_methods`, refusing with :class:`UnsupportedModelError`."""
    try:
        check_stock_methods(obj, base, methods, what)
    except UndescribableModuleError as exc:
        raise _refused(exc) from None


# The methods that take part in computing the closed loop's step.
_PLANT_METHODS = (*MODULE_CALL, "step", "forward")

_VERIFIED_ACTIVATIONS = {"relu": "torch.nn.ReLU", "leaky_relu": "torch.nn.LeakyReLU", "smooth_relu": "nldpc SmoothReLU",
                         "tanh": "torch.nn.Tanh"}


def _monotone(act: Activation, what: str, *, allowed: tuple[str, ...]) -> Monotone:
    """The relaxation of a described activation, every parameter taken from the description."""
    if act.name not in allowed:
        extra = " (torch's softplus has a threshold that breaks exact convexity)" if act.name == "softplus" else ""
        raise UnsupportedModelError(
            f"{what}: the verifier does not model the activation {act.name!r}{extra}; expected exactly one of "
            f"{', '.join(_VERIFIED_ACTIVATIONS[a] for a in allowed)}")
    if act.name == "relu":
        return ReLU()
    if act.name == "smooth_relu":
        return SmoothReLU(act["d"])
    try:
        return scalar_function(act.name, leaky_slope=act["slope"]) if act.name == "leaky_relu" else (
            scalar_function(act.name))
    except ValueError as exc:
        raise UnsupportedModelError(f"{what}: {exc}") from None


@dataclass(frozen=True, eq=False)
class PolicyModel:
    """First action ``u0(x) = sat(net(x / s) - net(0) + K x)`` of an :class:`~nldpc.MLPPolicy`.

    With ``base_tangent`` the network's tangent at the origin is part of the linear term:
    ``K = K_base - J_net(0) / s`` is then an interval matrix, centre ``K`` and radius ``K_rad``
    (:func:`origin_tangent_enclosure`); ``K_rad`` is ``None`` when ``K`` is exact.
    """

    layers: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    first_rad: torch.Tensor | None
    act: Monotone
    offset: tuple[torch.Tensor, torch.Tensor] | None
    K: torch.Tensor | None
    saturation: Monotone | None
    sat_box: tuple[torch.Tensor, torch.Tensor] | None
    nx: int
    nu: int
    K_rad: torch.Tensor | None = None

    @classmethod
    def from_module(cls, policy: MLPPolicy) -> PolicyModel:
        try:
            d = describe_policy(policy)
        except UndescribableModuleError as exc:
            raise _refused(exc) from None
        act = ReLU() if d.activation is None else _monotone(
            d.activation, "policy.net", allowed=("relu", "leaky_relu", "smooth_relu", "tanh"))
        nu = d.nu
        layers = []
        for i, lin in enumerate(d.layers):
            W = lin.weight.detach().to(F64)
            b = lin.bias.detach().to(F64) if lin.bias is not None else torch.zeros(W.shape[0], dtype=F64)
            if i == len(d.layers) - 1:  # only the first action matters: rows 0..nu-1 of the (N, nu) output
                W, b = W[:nu], b[:nu]
            layers.append((W, b))
        scale = d.input_scale.detach().to(F64)
        first_rad = None
        if not torch.all(scale == 1.0):
            W0 = layers[0][0] / scale[None, :]
            layers[0] = (W0, layers[0][1])
            first_rad = up(2 * ROUND * W0.abs())
        sat, box = None, None
        if d.saturation != "none":
            lo, hi = d.u_lower.detach().to(F64), d.u_upper.detach().to(F64)
            sat = Clamp(lo, hi) if d.saturation == "clamp" else TanhSaturation(lo, hi)
            box = (lo, hi)
        K = d.base_gains[0].detach().to(F64) if d.base_gains is not None else None
        K_rad = None
        if d.base_tangent:
            Jc, Jr = origin_tangent_enclosure(tuple(layers), first_rad, act, d.nx)
            if K is None:
                K, K_rad = -Jc, Jr
            else:
                K, K_rad = K - Jc, up(Jr + gamma(1) * (K.abs() + Jc.abs()))
        model = cls(tuple(layers), first_rad, act, None, K, sat, box, d.nx, nu, K_rad)
        if d.zero_at_origin:
            lo, hi = model.net_bounds(_point(torch.zeros(1, d.nx))).concretize()
            model = cls(tuple(layers), first_rad, act, (lo[:, 0], hi[:, 0]), K, sat, box, d.nx, nu, K_rad)
        return model

    def net_bounds(self, xb: LinBounds) -> LinBounds:
        """``net(x / s)`` restricted to the first action, without offset, base law or saturation."""
        z = xb
        for i, (W, b) in enumerate(self.layers):
            z = z.affine(W, b, b, W_rad=self.first_rad if i == 0 else None)
            if i < len(self.layers) - 1:
                z = _activate(z, self.act)
        return z

    def raw_bounds(self, xb: LinBounds) -> LinBounds:
        """Unsaturated first action, ``(nu, M)``."""
        v = self.net_bounds(xb)
        if self.offset is not None:
            v = v.shift(-self.offset[1], -self.offset[0])
        if self.K is not None:
            v = v.add(xb.affine(self.K, W_rad=self.K_rad))
        return v

    def bounds(self, xb: LinBounds) -> tuple[LinBounds, LinBounds]:
        """``(raw, u)``: unsaturated and applied first action, each ``(nu, M)``."""
        raw = self.raw_bounds(xb)
        return raw, (raw if self.saturation is None else _activate(raw, self.saturation))


# Relative distance from its kink within which a unit's pre-activation at 0 gets both slopes: far
# above float32's rounding of a layer (about width * 2^-24 relative to |W| |a| + |b|).
_TANGENT_SLACK = 2.0**-12


def origin_tangent_enclosure(layers: tuple[tuple[torch.Tensor, torch.Tensor], ...], first_rad: torch.Tensor | None,
                             act: Monotone, nx: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(centre, radius)`` of ``d net(x / s) / dx`` at ``x = 0``, shape ``(rows, nx)``.

    ``layers`` as :class:`PolicyModel` holds them (``1 / s`` folded into the first, within ``first_rad``).
    Each hidden unit's slope is enclosed over its pre-activation's interval at 0: ``1`` or the
    negative slope where the interval has one sign, both (the interval ``[a, 1]``) where it comes
    within ``_TANGENT_SLACK`` of its magnitude of 0. Why the slack: the slope is a step function of the
    pre-activation, so the float32 evaluation that runs (whose pre-activations are off by its
    rounding) could pick the other slope of a unit that the exact ones put just beside its kink, and
    the policy would differ by a linear map, not by a rounding error. With both slopes the enclosure
    holds whichever one :func:`~nldpc.nn.policy.origin_tangent` takes, in any float format at least
    as fine as float32 (the first layer's pre-activations at 0 are its biases, exact in any format).
    """
    if not isinstance(act, ReLU | LeakyReLU):
        raise UnsupportedModelError(f"policy.base_tangent: the verifier models it for ReLU and leaky-ReLU units, "
                                    f"not {type(act).__name__}")
    neg = act.a if isinstance(act, LeakyReLU) else 0.0
    z = _point(torch.zeros(1, nx))
    Jc = Jr = amax = None
    last = len(layers) - 1
    for i, (W, b) in enumerate(layers):
        z = z.affine(W, b, b, W_rad=first_rad if i == 0 else None)
        if i == 0:
            Jc, Jr = W, (first_rad if first_rad is not None else torch.zeros_like(W))
        else:
            Jc, Jr = imatmul(W, torch.zeros_like(W), Jc, Jr)
        if i < last:
            lo, hi = (t[:, 0] for t in z.concretize())
            if i > 0:  # (a float evaluation's pre-activations at 0 are off by its rounding, see above)
                size = up(W.abs() @ amax + b.abs())
                lo, hi = down(lo - _TANGENT_SLACK * size), up(hi + _TANGENT_SLACK * size)
            sl = torch.where(lo > 0, torch.ones_like(lo), torch.full_like(lo, neg))
            sh = torch.where(hi < 0, torch.full_like(hi, neg), torch.ones_like(hi))
            rl, rh = interval_mul(down(Jc - Jr), up(Jc + Jr), sl[:, None], sh[:, None])
            Jc, Jr = to_centre_radius(rl, rh)
            z = _activate(z, act)
            alo, ahi = (t[:, 0] for t in z.concretize())
            amax = torch.maximum(alo.abs(), ahi.abs())
    return Jc, Jr


@dataclass(frozen=True, eq=False)
class ICNNModel:
    """``V(y) = s(g(y) - g(0) [- grad g(0)' y]) + eps ||y||^2 [+ ||R y||^2]`` of an :class:`~nldpc.ICNNLyapunov`.

    ``R`` (float64, exact: the stored weights) is the learned quadratic term, if any.
    """

    W: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    U: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    act: Monotone
    act_out: Monotone
    eps: float
    g0: tuple[torch.Tensor, torch.Tensor]
    grad0: tuple[torch.Tensor, torch.Tensor] | None
    nx: int
    R: torch.Tensor | None = None
    pattern0: tuple[torch.Tensor, ...] | None = None
    convex = True

    @classmethod
    def from_module(cls, V: ICNNLyapunov) -> ICNNModel:
        d = _described_lyapunov(V, ICNNDescription, "ICNNLyapunov")
        act = _monotone(d.activation, "lyapunov.act", allowed=("relu", "smooth_relu", "leaky_relu"))
        act_out = _monotone(d.out_activation, "lyapunov.act_out (the outer s_out, >= 0 with s_out(0) = 0)",
                            allowed=("relu", "smooth_relu"))
        Ws = tuple((lin.weight.detach().to(F64), lin.bias.detach().to(F64) if lin.bias is not None else
                    torch.zeros(lin.out_features, dtype=F64)) for lin in d.W)
        Us = []
        for raw in d.U_raw:
            U = F.softplus(raw.detach().to(F64))
            Us.append((U, up(8 * ROUND * U)))
        R = None if d.R is None else d.R.detach().to(F64).clone()
        model = cls(Ws, tuple(Us), act, act_out, d.eps, (torch.zeros(1), torch.zeros(1)), None, d.nx, R)
        lo, hi = model.g_bounds(_point(torch.zeros(1, d.nx))).concretize()
        g0 = (lo[0], hi[0])
        grad0 = model._grad_at_zero() if d.offset == "tangent" else None
        pattern0 = model._pattern_at_zero() if grad0 is not None else None
        return cls(Ws, tuple(Us), act, act_out, d.eps, g0, grad0, d.nx, R, pattern0)

    def g_bounds(self, yb: LinBounds, pres: list | None = None) -> LinBounds:
        """The convex network ``g(y)``, ``(1, M)``; the hidden pre-activations' intervals are appended
        to ``pres`` when it is given."""
        last = len(self.W) - 1
        z = None
        for i in range(len(self.W)):
            Wi, bi = self.W[i]
            pre = yb.affine(Wi, bi, bi)
            if i > 0:
                Ui, Ur = self.U[i - 1]
                pre = pre.add(z.affine(Ui, W_rad=Ur, nonneg=True))
            if i == last:
                return pre
            lo, hi = pre.concretize()
            if pres is not None:
                pres.append((lo, hi))
            z = pre.lines(*relax(self.act, lo, hi))
        raise AssertionError("unreachable")  # pragma: no cover

    def _pattern_at_zero(self) -> tuple[torch.Tensor, ...] | None:
        """Each hidden unit's side of its kink at ``y = 0`` (``+1`` / ``-1``), for piecewise-linear units
        with none exactly at its kink there; ``None`` otherwise."""
        if not isinstance(self.act, ReLU | LeakyReLU):
            return None
        pres: list = []
        self.g_bounds(_point(torch.zeros(1, self.nx)), pres)
        signs = []
        for lo, hi in pres:
            if not bool(((lo > 0) | (hi < 0)).all()):
                return None
            signs.append(torch.where(lo[:, 0] > 0, 1.0, -1.0).to(F64))
        return tuple(signs)

    def zero_piece(self, yb: LinBounds) -> tuple[LinBounds, torch.Tensor | None]:
        """``g(y)`` and, with the tangent offset, the cells where every hidden unit stays on the side of
        its kink it has at 0, shape ``(M,)`` (``None``: no such test for this ``V``).

        On such a cell ``g`` is the affine piece of the origin, ``g(0) + grad g(0)' y`` exactly (a
        network of piecewise-linear units is affine on each activation pattern), so the learned part
        ``g(y) - g(0) - grad g(0)' y`` is exactly 0 there in real arithmetic. Propagating the cell's
        deviations through ``g`` and through ``grad g(0)' y`` separately would not see them cancel.
        """
        if self.pattern0 is None:
            return self.g_bounds(yb), None
        pres: list = []
        g = self.g_bounds(yb, pres)
        same = torch.ones(yb.M, dtype=torch.bool)
        for (lo, hi), sign in zip(pres, self.pattern0, strict=True):
            same &= torch.where(sign[:, None] > 0, lo >= 0, hi <= 0).all(0)
        return g, same

    def _grad_at_zero(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Interval of ``grad g(0)``, shape ``(nx,)`` each (the activation pattern at 0, enclosed)."""
        zero = _point(torch.zeros(1, self.nx))
        pres = []
        z = None
        for i, (Wi, bi) in enumerate(self.W):
            pre = zero.affine(Wi, bi, bi)
            if i > 0:
                pre = pre.add(z.affine(self.U[i - 1][0], W_rad=self.U[i - 1][1], nonneg=True))
            lo, hi = pre.concretize()
            pres.append((lo[:, 0], hi[:, 0]))
            if i < len(self.W) - 1:
                z = _activate(pre, self.act)
        # Reverse mode: delta = dg/dpre_i, grad = sum_i W_i' delta_i.
        dc, dr = torch.ones(1, dtype=F64), torch.zeros(1, dtype=F64)
        gc, gr = torch.zeros(self.nx, dtype=F64), torch.zeros(self.nx, dtype=F64)
        for i in range(len(self.W) - 1, -1, -1):
            if i < len(self.W) - 1:
                sl, sh = self._slope_interval(*pres[i])
                lo, hi = interval_mul(sl, sh, down(dc - dr), up(dc + dr))
                dc, dr = to_centre_radius(lo, hi)
            Wt = self.W[i][0].T
            c, r = imatmul(Wt, torch.zeros_like(Wt), dc, dr)
            gc, gr = gc + c, up(gr + r + gamma(2) * (gc.abs() + c.abs()))
            if i > 0:
                Ut, Urt = self.U[i - 1][0].T, self.U[i - 1][1].T
                dc, dr = imatmul(Ut, Urt, dc, dr)
        return gc, gr

    def _slope_interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Interval of the activation's derivative over ``[lo, hi]`` (it is non-decreasing)."""
        if isinstance(self.act, SmoothReLU):
            d = self.act.d
            a, b = lo.clamp(0.0, d) / d, hi.clamp(0.0, d) / d
            return (a * (1 - 2 * ROUND)).clamp(min=0.0), up(b * (1 + 2 * ROUND)).clamp(max=1.0)
        neg = torch.full_like(lo, getattr(self.act, "a", 0.0))
        one = torch.ones_like(lo)
        return torch.where(lo > 0, one, neg), torch.where(hi < 0, neg, one)

    def learned(self, yb: LinBounds) -> LinBounds:
        """The convex part ``s_out(g(y) - g(0) [- grad g(0)' y])``, ``(1, M)``; exactly 0 on the cells
        of the origin's affine piece (:meth:`zero_piece`)."""
        h, zero = self.zero_piece(yb)
        if self.grad0 is None:
            h = h.shift(-self.g0[1], -self.g0[0])
        else:
            dc, dr = self.grad0
            lin = yb.affine(-dc[None, :], -self.g0[1], -self.g0[0], W_rad=dr[None, :])
            h = h.add(lin)
        out = _activate(h, self.act_out)
        if zero is not None and bool(zero.any()):
            keep = (~zero).to(F64)
            out = LinBounds(out.C * keep, out.D * keep)  # s_out(0) = 0
        return out

    def quadratic(self, yb: LinBounds) -> LinBounds:
        """``eps ||y||^2 [+ ||R y||^2]``, ``(1, M)``."""
        lo, hi = yb.concretize()
        sq = yb.lines(*square_lines(lo, hi))
        out = sq.affine(torch.full((1, self.nx), self.eps, dtype=F64), nonneg=True)
        if self.R is not None:
            w = yb.affine(self.R)
            wlo, whi = w.concretize()
            out = out.add(w.lines(*square_lines(wlo, whi)).affine(torch.ones(1, self.R.shape[0], dtype=F64),
                                                                 nonneg=True))
        return out

    def bounds(self, yb: LinBounds) -> LinBounds:
        """``V(y)``, ``(1, M)``."""
        return self.learned(yb).add(self.quadratic(yb))

    def lower(self, yb: LinBounds, vb: LinBounds) -> torch.Tensor:
        """``inf V`` over each cell, ``(M,)``: the better of the linear bound ``vb`` and
        ``eps sum_i min y_i^2 [+ sum_k min (R y)_k^2]`` (the learned part is ``>= 0``)."""
        floor = down(self.eps * _sqmin(*yb.concretize()).sum(0) * (1 - gamma(self.nx + 4)))
        if self.R is not None:
            floor = down(floor + _sqmin(*yb.affine(self.R).concretize()).sum(0) * (1 - gamma(self.R.shape[0] + 4)))
        return torch.maximum(vb.concretize()[0][0], floor)

    def pair(self, xb: LinBounds, fb: LinBounds) -> tuple[LinBounds, LinBounds, torch.Tensor]:
        """``(V(x), V(F(x)), sup (V(F(x)) - V(x)))`` over each cell; the last of shape ``(M,)``."""
        return self.pair_excess(xb, fb)[:3]

    def pair_excess(self, xb: LinBounds, fb: LinBounds) -> tuple[LinBounds, LinBounds, torch.Tensor, Callable]:
        """:meth:`pair` and ``excess(ts, rows)``: for factors ``ts >= 0`` of shape ``(K, m)`` the bounds of
        ``sup (V(F(x)) - t V(x))`` over the ``m`` cells ``rows`` (default all), ``(K, m)``."""
        lx, lf = self.learned(xb), self.learned(fb)
        qx, qf = self.quadratic(xb), self.quadratic(fb)
        vx, vf = lx.add(qx), lf.add(qf)
        P, err = self.quadratic_matrix()
        ax, af = (None, None) if err is None else (_absmax(xb), _absmax(fb))

        def bound(t, xb, fb, vx, vf, lx, lf, ax, af):
            diff = vf.sub(vx if t is None else vx.scale(t))
            qd = quad_diff_upper(P, xb, fb, t)
            if err is not None:  # x' P x is the float64 P within err entrywise: both forms move by <= |x|' err |x|
                ex, ey = ((err @ ax) * ax).sum(0), ((err @ af) * af).sum(0)
                qd = (up(qd + (ex + ey) * (1 + gamma(2 * self.nx))) if t is None
                      else up(qd + (ey + t * ex) * (1 + gamma(2 * self.nx + 2))))
            split = up((lf.sub(lx if t is None else lx.scale(t))).concretize()[1][0] + qd)
            # The learned parts bounded apart: sup lf - inf lx with inf lx >= 0 (s_out >= 0). Tighter where
            # lx's lower line dips below 0 (a kink in the cell) and lf is small, as next to the origin.
            lxlo = lx.concretize()[0][0].clamp(min=0.0)
            apart = up(up(lf.concretize()[1][0] - (lxlo if t is None else down(t * lxlo))) + qd)
            return torch.minimum(diff.concretize()[1][0], torch.minimum(split, apart))

        def excess(ts, rows=None):
            parts = (xb, fb, vx, vf, lx, lf)
            absm = (ax, af)
            if rows is not None:
                parts = tuple(b.cols(rows) for b in parts)
                absm = tuple(None if a is None else a[:, rows] for a in absm)
            return torch.stack([bound(t, *parts, *absm) for t in ts])

        return vx, vf, bound(None, xb, fb, vx, vf, lx, lf, ax, af), excess

    def quadratic_matrix(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``P = eps I + R'R`` formed in float64 and an entrywise bound of its rounding (``None``: exact)."""
        P = torch.eye(self.nx, dtype=F64) * self.eps
        if self.R is None:
            return P, None
        Ra = self.R.abs()
        P = P + self.R.T @ self.R
        err = up(gamma(self.R.shape[0] + 3) * (Ra.T @ Ra + torch.eye(self.nx, dtype=F64) * self.eps))
        return P, err


@dataclass(frozen=True, eq=False)
class QuadraticModel:
    """``V(y) = y' P y`` as ``sum_k lam_k (q_k' y)^2`` plus a bounded remainder ``y' E y``."""

    Q: torch.Tensor
    lam: torch.Tensor
    err: float
    P: torch.Tensor
    nx: int
    convex = True

    @classmethod
    def from_matrix(cls, P, *, radius: float = 0.0) -> QuadraticModel:
        """From a symmetric positive-definite ``P (nx, nx)`` known within ``radius`` (entrywise)."""
        P = torch.as_tensor(P, dtype=F64)
        P = 0.5 * (P + P.T)
        lam, Q = torch.linalg.eigh(P)
        if not torch.all(lam > 0):
            raise UnsupportedModelError(f"quadratic V: P must be positive definite, eigenvalues {lam.tolist()}")
        n = P.shape[0]
        recon = (Q * lam) @ Q.T
        err = torch.linalg.norm(P - recon) + gamma(2 * n + 4) * torch.linalg.norm((Q.abs() * lam) @ Q.abs().T)
        err = float(up(err + n * radius + 4 * ROUND * torch.linalg.norm(P)))
        return cls(Q, lam, err, P, n)

    @classmethod
    def from_module(cls, V: QuadraticLyapunov) -> QuadraticModel:
        d = _described_lyapunov(V, QuadraticDescription, "QuadraticLyapunov")
        if d.P_fixed is not None:
            return cls.from_matrix(d.P_fixed.detach().to(F64))
        L = d.L.detach().to(F64)
        P = L @ L.T + d.eps * torch.eye(d.nx, dtype=F64)
        rad = float(gamma(d.nx + 2) * ((L.abs() @ L.abs().T).max() + d.eps))
        return cls.from_matrix(P, radius=rad)

    def bounds(self, yb: LinBounds) -> LinBounds:
        w = yb.affine(self.Q.T.contiguous())
        lo, hi = w.concretize()
        sq = w.lines(*square_lines(lo, hi))
        v = sq.affine(self.lam[None, :], nonneg=True)
        ylo, yhi = yb.concretize()
        r2 = torch.maximum(ylo * ylo, yhi * yhi).sum(0, keepdim=True)
        return v.widen(up(self.err * r2 * (1 + gamma(self.nx + 2))))

    def lower(self, yb: LinBounds, vb: LinBounds) -> torch.Tensor:
        """``inf V`` over each cell, ``(M,)``: the better of the linear bound ``vb`` and the
        interval bound ``sum_k lam_k min (q_k' y)^2`` minus the remainder."""
        w = yb.affine(self.Q.T.contiguous())
        lo, hi = w.concretize()
        sqmin = _sqmin(lo, hi)
        ylo, yhi = yb.concretize()
        r2 = torch.maximum(ylo * ylo, yhi * yhi).sum(0)
        floor = down((self.lam @ sqmin) * (1 - gamma(self.nx + 4)) - up(self.err * r2 * (1 + gamma(self.nx + 2))))
        return torch.maximum(vb.concretize()[0][0], floor)

    def pair(self, xb: LinBounds, fb: LinBounds) -> tuple[LinBounds, LinBounds, torch.Tensor]:
        """``(V(x), V(F(x)), sup (V(F(x)) - V(x)))`` over each cell; the last of shape ``(M,)``."""
        return self.pair_excess(xb, fb)[:3]

    def pair_excess(self, xb: LinBounds, fb: LinBounds) -> tuple[LinBounds, LinBounds, torch.Tensor, Callable]:
        """:meth:`pair` and ``excess(t, rows)`` (see :meth:`ICNNModel.pair_excess`)."""
        vx, vf = self.bounds(xb), self.bounds(fb)

        def bound(t, xb, fb, vx, vf):
            diff = vf.sub(vx if t is None else vx.scale(t))
            return torch.minimum(diff.concretize()[1][0], quad_diff_upper(self.P, xb, fb, t))

        def excess(ts, rows=None):
            parts = (xb, fb, vx, vf) if rows is None else tuple(b.cols(rows) for b in (xb, fb, vx, vf))
            return torch.stack([bound(t, *parts) for t in ts])

        return vx, vf, bound(None, xb, fb, vx, vf), excess


def lyapunov_model(V: torch.nn.Module) -> ICNNModel | QuadraticModel:
    """The verifier's view of a Lyapunov module (ICNN or quadratic)."""
    if isinstance(V, ICNNLyapunov):
        return ICNNModel.from_module(V)
    if isinstance(V, QuadraticLyapunov):
        return QuadraticModel.from_module(V)
    if isinstance(V, ICNNModel | QuadraticModel):
        return V
    raise UnsupportedModelError(
        f"the verifier needs an nldpc.ICNNLyapunov or nldpc.QuadraticLyapunov (convex, with a known structure), "
        f"got {type(V).__name__}")


@dataclass(frozen=True, eq=False)
class ClosedLoopModel:
    """``F(x) = A x + B u0(x)`` for all ``A, B`` within ``A_rad, B_rad`` of the stored matrices."""

    A: torch.Tensor
    B: torch.Tensor
    A_rad: torch.Tensor
    B_rad: torch.Tensor
    policy: PolicyModel

    @property
    def nx(self) -> int:
        return int(self.A.shape[0])

    def step(self, xb: LinBounds) -> tuple[LinBounds, LinBounds, LinBounds]:
        """``(raw, u, F)``: bounds of the unsaturated and applied input and of the next state."""
        raw, u = self.policy.bounds(xb)
        nxt = xb.affine(self.A, W_rad=self.A_rad).add(u.affine(self.B, W_rad=self.B_rad))
        return raw, u, nxt

    def vertex_steps(self, xb: LinBounds, u: LinBounds) -> LinBounds | None:
        """The next state at each vertex of ``u``'s bounds (:func:`~nldpc.certificates.vertex.vertex_steps`)."""
        return vertex_steps(self, xb, u)


def closed_loop_model(plant: Plant, policy: MLPPolicy, *, plant_rtol: float | None = None) -> ClosedLoopModel:
    """The verifier's view of ``x+ = A x + B [pi(x)]_0`` for a stock linear plant.

    :func:`nldpc.certificates.closed_loop_model` (in :mod:`~nldpc.certificates.nonlinear`) calls
    this for a stock :class:`~nldpc.LinearPlant` and traces the step of any other plant.

    Parameters
    ----------
    plant : LinearPlant
    policy : MLPPolicy
    plant_rtol : float, optional, keyword-only
        Relative radius of the plant matrices. Default: the rounding of the stored dtype
        (``2^-24`` for float32), so a plant given in decimals and stored in float32 is covered.
    """
    check_linear_plant(plant)
    A32, B32 = plant.A.detach(), plant.B.detach()
    if plant_rtol is None:
        plant_rtol = float(torch.finfo(A32.dtype).eps)  # = 2 u of that dtype, i.e. one ulp
    A, B = A32.to(F64), B32.to(F64)
    return ClosedLoopModel(A, B, up(plant_rtol * A.abs()), up(plant_rtol * B.abs()), PolicyModel.from_module(policy))


def check_linear_plant(plant: Plant) -> None:
    """Refuse a plant unless the step the closed loop runs is the stock ``A x + B u``.

    The class alone proves nothing: a :class:`~nldpc.LinearPlant` subclass (or instance) with
    its own ``step`` may add any term. Accepted: a ``LinearPlant`` (or a subclass such as
    :class:`~nldpc.plants.continuous.ContinuousLinearPlant`) whose ``step``/``forward`` are the stock ones,
    with plain tensors ``A`` and ``B`` and no forward hooks.
    """
    if not isinstance(plant, LinearPlant):
        raise UnsupportedModelError(
            f"the formal verifier supports linear plants only (nldpc.LinearPlant); got {type(plant).__name__}. "
            "nldpc.certificates.closed_loop_model bounds any other plant through its traced step")
    cls = type(plant)
    try:
        _stock_methods(plant, LinearPlant, _PLANT_METHODS, "plant")
    except UnsupportedModelError as exc:
        raise UnsupportedModelError(
            f"plant: the step of {cls.__module__}.{cls.__qualname__} is not the stock linear step "
            f"x+ = A x + B u of nldpc.LinearPlant ({exc}); nldpc.certificates.closed_loop_model bounds it through "
            "its traced step instead") from None
    _hook_free(plant, "plant")
    for name in ("A", "B"):
        M = getattr(plant, name, None)
        if type(M) not in (torch.Tensor, torch.nn.Parameter):
            raise UnsupportedModelError(
                f"plant.{name}: expected a plain torch.Tensor, found {type(M).__qualname__} in "
                f"{cls.__qualname__}; the verifier reads the matrices of x+ = A x + B u from it")


# ----------------------------------------------------------------------------- cross-check by direct evaluation

#: Tolerance of the cross-check, relative to ``1 + |value|``, in units of the module dtype's machine
#: epsilon. A forward pass of these small networks rounds each output by at most a few hundred units
#: of roundoff times the magnitude of the terms it sums (depth x width products of float32 numbers of
#: order one); 1000 eps (1.2e-4 for float32, 2.2e-13 for float64) leaves room for that while any
#: modelling error that matters for a proof (a wrong slope, a factor, a missing term) is far larger.
CROSS_CHECK_EPS = 1000.0


def _dtype_device(module: torch.nn.Module) -> tuple[torch.dtype, torch.device]:
    for t in (*module.parameters(), *module.buffers()):
        if t.is_floating_point():
            return t.dtype, t.device
    return torch.get_default_dtype(), torch.device("cpu")


def probe_states(lower: torch.Tensor, upper: torch.Tensor, *, count: int = 32, seed: int = 0) -> torch.Tensor:
    """Probe states for :func:`cross_check`, ``(M, nx)`` float64 with float32-representable entries:
    the origin, ``count`` uniform states of the box and ``count / 2`` states at 1e-3, 1e-2 and 1e-1
    of the origin's distance to the box boundary."""
    lower, upper = lower.to(F64), upper.to(F64)
    n = lower.numel()
    g = torch.Generator().manual_seed(int(seed) + 7919)
    box = lower + (upper - lower) * torch.rand(count, n, generator=g, dtype=F64)
    h = torch.minimum(-lower, upper).clamp(min=0.0)
    h = torch.where(h > 0, h, 0.5 * (upper - lower))
    k = max(count // 2, 3)
    scales = torch.tensor([1e-3, 1e-2, 1e-1], dtype=F64).repeat(k // 3 + 1)[:k, None]
    near = (2 * torch.rand(k, n, generator=g, dtype=F64) - 1) * h * scales
    x = torch.cat([torch.zeros(1, n, dtype=F64), near, box])
    return x.to(torch.float32).to(F64)


def _inside(what: str, quantity: str, x: torch.Tensor, real: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
            dtype: torch.dtype) -> None:
    """Raise unless ``lo - tol <= real <= hi + tol`` (all ``(M, k)`` float64)."""
    rel = CROSS_CHECK_EPS * float(torch.finfo(dtype).eps)
    tol = rel * (1 + real.abs())
    bad = ~torch.isfinite(real) | (real < lo - tol) | (real > hi + tol)
    if bool(bad.any()):
        i, j = (int(v) for v in torch.nonzero(bad)[0])
        raise UnsupportedModelError(
            f"the verifier's model of {what} disagrees with {what} itself at x = {x[i].tolist()}: {quantity}[{j}] "
            f"= {float(real[i, j]):.9g} by direct evaluation of the module ({dtype}), while the verifier's model "
            f"gives [{float(lo[i, j]):.9g}, {float(hi[i, j]):.9g}] (tolerance {float(tol[i, j]):.3g} for "
            f"{dtype} rounding); refusing to verify a function it does not model")


def cross_check(cl: ClosedLoopModel | None, Vm, *, plant: Plant | None = None, policy: torch.nn.Module | None = None,
                lyapunov: torch.nn.Module | None = None, states: torch.Tensor) -> int:
    """Defence in depth: the real modules must lie in the verifier's own enclosures at ``states``.

    At every probe state (zero-radius cells, so the enclosures are tight) the policy's first
    action ``policy.first_action(x)``, the plant's ``plant.step(x, u)`` and ``V(x)``, evaluated by
    the modules themselves in their own dtype, must lie in the verifier's enclosure widened by
    ``CROSS_CHECK_EPS`` machine epsilons of that dtype times ``1 + |value|``. The policy is
    evaluated on the whole batch and on single states (the two code paths a rollout takes).

    Returns the number of probe states; raises :class:`UnsupportedModelError` naming the module,
    the state and both values on a mismatch.
    """
    x = states.to(F64)
    checked = 0
    with torch.no_grad():
        if cl is not None and policy is not None:
            dtype, dev = _dtype_device(policy)
            _, ub = cl.policy.bounds(_point(x))
            lo, hi = (t.T for t in ub.concretize())
            u_real = policy.first_action(x.to(dtype=dtype, device=dev)).to(F64).cpu()
            _inside("the policy", "first action u", x, u_real, lo, hi, dtype)
            for i in range(min(4, x.shape[0])):
                one = policy.first_action(x[i:i + 1].to(dtype=dtype, device=dev)).to(F64).cpu()
                _inside("the policy", "first action u", x[i:i + 1], one, lo[i:i + 1], hi[i:i + 1], dtype)
            if plant is not None and hasattr(cl, "plant_enclosure"):  # a traced step: enclosed at (x, u)
                pdtype, pdev = _dtype_device(plant)
                u_p = u_real.to(dtype=pdtype)
                xn = plant.step(x.to(dtype=pdtype, device=pdev), u_p.to(device=pdev)).to(F64).cpu()
                lo, hi = cl.plant_enclosure(x.to(pdtype).to(F64), u_p.to(F64))
                _inside("the plant", "next state x+", x, xn, lo, hi, pdtype)
            elif plant is not None:
                pdtype, pdev = _dtype_device(plant)
                xn = plant.step(x.to(dtype=pdtype, device=pdev), u_real.to(dtype=pdtype, device=pdev))
                xn = xn.to(F64).cpu()
                mid = x @ cl.A.T + u_real @ cl.B.T
                mag = x.abs() @ cl.A.abs().T + u_real.abs() @ cl.B.abs().T
                rad = up(x.abs() @ cl.A_rad.T + u_real.abs() @ cl.B_rad.T + gamma(cl.nx + cl.policy.nu + 2) * mag)
                _inside("the plant", "next state x+", x, xn, down(mid - rad), up(mid + rad), pdtype)
            checked = x.shape[0]
        if Vm is not None and lyapunov is not None:
            dtype, dev = _dtype_device(lyapunov)
            lo, hi = (t.T for t in Vm.bounds(_point(x)).concretize())
            v = lyapunov(x.to(dtype=dtype, device=dev)).to(F64).cpu().reshape(-1, 1)
            _inside("the Lyapunov function", "V", x, v, lo, hi, dtype)
            checked = x.shape[0]
    return checked
