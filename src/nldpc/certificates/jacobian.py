"""Interval enclosure of the Jacobian of a traced plant step over a box (forward-mode interval arithmetic).

For a box ``X x U`` of states and inputs, :func:`step_jacobian` propagates through the same
torch.fx graph as :mod:`~nldpc.certificates.traced` a *dual* per value: an interval enclosure
of every entry and of its partial derivatives with respect to ``(x, u)``. The result encloses
``d step / d(x, u)`` at every point of the box, in exact real arithmetic, with the rounding of
this float64 arithmetic covered outward (``nextafter`` after every operation, exact zeros kept
only where they are exact). The value part, evaluated at a point, decides ``step(0, 0) = 0``
exactly when the graph keeps zeros structurally (``sin(0) = 0``, ``0 * c = 0``, ...).

The enclosure is valid only where the step is continuously differentiable: a kink inside the
box (``abs``, ``relu`` or ``clamp`` of a range reaching the kink), ``sqrt`` of a range reaching
0, a division by a range containing 0, or an overflow raise :class:`NotDifferentiable`. With
``kinks=True`` a kink inside the box is allowed instead: its slope is enclosed by the interval
of its one-sided slopes (``relu``, ``clamp``: ``[0, 1]``; ``abs``: ``[-1, 1]``). The result then
encloses, at every point ``y`` of the box and for every direction ``d``, a matrix ``J`` with
``step'(y; d) = J d`` (the directional derivative; chain rule of directionally differentiable
functions, one slope per kink and direction), which is what the mean-value argument for a
Lipschitz, piecewise-smooth map needs. Ops
the bound propagation does not model raise :class:`~nldpc.certificates.UnsupportedModelError`
as there. Constants are propagated by the bound propagation's own rules.
"""

from __future__ import annotations

import builtins
import math
import operator
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .bounds import LinBounds, down, imatmul, to_centre_radius, up
from .networks import UnsupportedModelError
from .oprules import unary
from .traced import _FUNCTIONS, _METHODS, TracedStep, _Eval, source_line
from .traced_structure import (
    Const,
    Sym,
    _apply_rule,
    _norm_dim,
    _Refuse,
    rule_getattr,
    rule_getitem,
    rule_identity,
    rule_reshape,
    rule_squeeze,
    rule_sum,
    rule_unsqueeze,
)

__all__ = ["NotDifferentiable", "StepJacobian", "step_jacobian"]

F64 = torch.float64
_INF = float("inf")


class NotDifferentiable(Exception):
    """The step is not continuously differentiable on the box (or an enclosure overflowed)."""


def _dn(t: torch.Tensor, exact: torch.Tensor | None = None) -> torch.Tensor:
    out = torch.nextafter(t, torch.full_like(t, -_INF))
    return out if exact is None else torch.where(exact, t, out)


def _up(t: torch.Tensor, exact: torch.Tensor | None = None) -> torch.Tensor:
    out = torch.nextafter(t, torch.full_like(t, _INF))
    return out if exact is None else torch.where(exact, t, out)


def imul(al, ah, bl, bh):
    """Elementwise interval product, outward; an exact zero only where an operand is exactly 0."""
    ps = []
    for a in (al, ah):
        for b in (bl, bh):
            ps.append((a * b, (a == 0) | (b == 0)))
    lo = torch.stack([_dn(p, z) for p, z in ps]).min(0).values
    hi = torch.stack([_up(p, z) for p, z in ps]).max(0).values
    return lo, hi


def iadd(al, ah, bl, bh):
    """Interval sum (a floating-point sum is 0 only when exact: zeros stay exact)."""
    return down(al + bl), up(ah + bh)


def imm(Al, Ah, Bl, Bh):
    """Interval matrix product ``[A] @ [B]``, outward, as ``(lo, hi)``; exactly 0 where every term
    of the sum has a factor that is exactly 0 (so that ``x @ W`` keeps ``F(0) = 0`` exact)."""
    Ac, Ar = to_centre_radius(Al, Ah)
    Bc, Br = to_centre_radius(Bl, Bh)
    C, R = imatmul(Ac, Ar, Bc, Br)
    nzA = ((Al != 0) | (Ah != 0)).to(F64)
    nzB = ((Bl != 0) | (Bh != 0)).to(F64)
    zero = (nzA @ nzB) == 0
    return _dn(C - R, zero), _up(C + R, zero)


@dataclass(frozen=True, eq=False)
class _Dual:
    """Entries ``v in [vl, vh]`` (``(k,)``) and derivatives in ``[jl, jh]`` (``(k, q)``)."""

    vl: torch.Tensor
    vh: torch.Tensor
    jl: torch.Tensor
    jh: torch.Tensor

    @property
    def k(self) -> int:
        return int(self.vl.shape[0])

    def rows(self, index) -> _Dual:
        return _Dual(self.vl[index], self.vh[index], self.jl[index], self.jh[index])

    def affine(self, W: torch.Tensor, *args, nonneg: bool = False, **kwargs) -> _Dual:  # rule_sum's 0/1 sums
        vl, vh = imm(W, W, self.vl[:, None], self.vh[:, None])
        jl, jh = imm(W, W, self.jl, self.jh)
        return _Dual(vl[:, 0], vh[:, 0], jl, jh)


def _scale(d: _Dual, cl, ch) -> _Dual:
    """``c d`` for an entrywise interval ``c`` of shape ``(k,)``."""
    vl, vh = imul(d.vl, d.vh, cl, ch)
    jl, jh = imul(d.jl, d.jh, cl[:, None], ch[:, None])
    return _Dual(vl, vh, jl, jh)


def _chain(d: _Dual, fl, fh, gl, gh) -> _Dual:
    """``f(d)`` with value in ``[fl, fh]`` and derivative ``f'`` in ``[gl, gh]`` over ``d``'s range."""
    jl, jh = imul(d.jl, d.jh, gl[:, None], gh[:, None])
    return _Dual(fl, fh, jl, jh)


def _range(name: str, lo: torch.Tensor, hi: torch.Tensor):
    """Sound range of ``name`` over ``[lo, hi]`` by the bound propagation's own rule."""
    c, r = to_centre_radius(lo, hi)
    lb, bad = unary(name, LinBounds(c.reshape(-1, 1, 1), r.reshape(-1, 1, 1)))
    flo, fhi = lb.concretize()
    if bad is not None and bool(bad.any()):
        raise NotDifferentiable(f"{name} is undefined on part of the range")
    flo, fhi = flo[:, 0], fhi[:, 0]
    at0 = (lo == 0) & (hi == 0)  # exact values at an exact 0
    if name in ("sin", "tanh", "relu", "abs", "sqrt"):
        flo, fhi = torch.where(at0, 0.0, flo), torch.where(at0, 0.0, fhi)
    elif name in ("cos", "exp"):
        flo, fhi = torch.where(at0, 1.0, flo), torch.where(at0, 1.0, fhi)
    return flo, fhi


def _unary(name: str, d: _Dual, kinks: bool = False) -> _Dual:
    lo, hi = d.vl, d.vh
    fl, fh = _range(name, lo, hi)
    one = torch.ones_like(lo)
    if name == "sin":
        gl, gh = _range("cos", lo, hi)
    elif name == "cos":
        sl, sh = _range("sin", lo, hi)
        gl, gh = -sh, -sl
    elif name == "exp":
        gl, gh = fl, fh
    elif name == "tanh":  # 1 - tanh^2
        sl, sh = imul(fl, fh, fl, fh)
        gl, gh = down(1.0 - sh.clamp(min=0.0)), up(1.0 - sl.clamp(min=0.0))
    elif name == "sqrt":  # 1 / (2 sqrt)
        if not bool((lo > 0).all()):
            raise NotDifferentiable("sqrt of a range reaching 0")
        rl, rh = _range("reciprocal", fl, fh)
        gl, gh = _dn(0.5 * rl), _up(0.5 * rh)
    elif name == "reciprocal":  # -1 / z^2
        sl, sh = imul(fl, fh, fl, fh)
        gl, gh = -sh, -sl.clamp(min=0.0)
    elif name in ("abs", "relu"):
        g_neg = -one if name == "abs" else 0 * one
        if kinks:  # a range reaching the kink: every one-sided slope, in [g_neg, 1]
            gl, gh = torch.where(lo > 0, one, g_neg), torch.where(hi < 0, g_neg, one)
        else:
            pos, neg = lo >= 0, hi <= 0
            if not bool((pos | neg).all()):
                raise NotDifferentiable(f"{name} of a range containing its kink at 0")
            gl = gh = torch.where(pos, one, g_neg)
    else:
        raise AssertionError(name)
    return _chain(d, fl, fh, gl, gh)


def _has_dual(obj) -> bool:
    if isinstance(obj, Sym):
        return isinstance(obj.lb, _Dual)
    if isinstance(obj, tuple | list):
        return any(_has_dual(o) for o in obj)
    if isinstance(obj, dict):
        return any(_has_dual(o) for o in obj.values())
    return False


class _JEval(_Eval):
    """Shapes and broadcasting as in the bound propagation; constants become duals with zero derivative."""

    def __init__(self, q: int, kinks: bool = False) -> None:
        super().__init__(0, 1)
        self.q = q
        self.kinks = kinks

    def const_sym(self, lo: torch.Tensor, hi: torch.Tensor, shape: tuple[int, ...]) -> Sym:
        z = torch.zeros(lo.numel(), self.q, dtype=F64)
        return Sym(_Dual(lo, hi, z, z), shape)

    def both(self, a, b):
        shape, _ = self.shape_of(a, b)
        return self.sym_of(a, shape), self.sym_of(b, shape), shape


def _add(ev, a, b, alpha=1):
    if alpha != 1:
        b = _mul(ev, b, alpha)
    x, y, shape = ev.both(a, b)
    p, r = x.lb, y.lb
    return Sym(_Dual(*iadd(p.vl, p.vh, r.vl, r.vh), *iadd(p.jl, p.jh, r.jl, r.jh)), shape)


def _neg(ev, a):
    d = a.lb
    return Sym(_Dual(-d.vh, -d.vl, -d.jh, -d.jl), a.shape)


def _sub(ev, a, b, alpha=1):
    if alpha != 1:
        b = _mul(ev, b, alpha)
    return _add(ev, a, _neg(ev, b) if isinstance(b, Sym) else _neg_const(ev, b))


def _neg_const(ev, c):
    c = ev.const(c)
    return Const(-c.hi, -c.lo)


def _mul(ev, a, b):
    if a is b and isinstance(a, Sym):
        return _square(ev, a)
    x, y, shape = ev.both(a, b)
    p, r = x.lb, y.lb
    vl, vh = imul(p.vl, p.vh, r.vl, r.vh)
    j1 = imul(p.jl, p.jh, r.vl[:, None], r.vh[:, None])
    j2 = imul(r.jl, r.jh, p.vl[:, None], p.vh[:, None])
    return Sym(_Dual(vl, vh, *iadd(*j1, *j2)), shape)


def _square(ev, a):
    d = a.lb
    vl, vh = imul(d.vl, d.vh, d.vl, d.vh)
    vl = torch.where((d.vl > 0) | (d.vh < 0) | ((d.vl == 0) & (d.vh == 0)), vl, torch.zeros_like(vl)).clamp(min=0.0)
    return Sym(_chain(d, vl, vh, _dn(2.0 * d.vl), _up(2.0 * d.vh)), a.shape)


def _div(ev, a, b, rounding_mode=None):
    if rounding_mode is not None:
        raise _Refuse(f"division with rounding_mode={rounding_mode!r}")
    if isinstance(b, Sym):
        return _mul(ev, a, Sym(_unary("reciprocal", b.lb), b.shape))
    c = ev.const(b)
    if not bool(((c.lo > 0) | (c.hi < 0)).all()):
        raise _Refuse("division by a constant that may be 0")
    return _mul(ev, a, Const(_dn(1.0 / c.hi), _up(1.0 / c.lo)))


def _pow(ev, a, e):
    if isinstance(e, float) and e.is_integer():
        e = int(e)
    if isinstance(e, bool) or not isinstance(e, int) or e < 0:
        raise _Refuse(f"pow with exponent {e!r}: only non-negative integer exponents are modelled")
    if e == 0:
        return ev.sym_of(Const.exact(1.0), a.shape)
    if e == 1:
        return a
    sq = _square(ev, _pow(ev, a, e // 2))
    return sq if e % 2 == 0 else _mul(ev, sq, a)


def _fn(name):
    return lambda ev, a: Sym(_unary(name, a.lb, getattr(ev, "kinks", False)), a.shape)


def _clamp(ev, a, min=None, max=None):  # noqa: A002 - torch's names
    d = a.lb
    lo = -math.inf if min is None else float(ev.const(min).lo.reshape(()))
    hi = math.inf if max is None else float(ev.const(max).hi.reshape(()))
    kinks = getattr(ev, "kinks", False)
    if kinks:  # a range reaching a clamp bound counts as across it (one-sided slopes 0 and 1)
        inside, below, above = (d.vl > lo) & (d.vh < hi), d.vh < lo, d.vl > hi
    else:
        inside, below, above = (d.vl >= lo) & (d.vh <= hi), d.vh <= lo, d.vl >= hi
    across = ~(inside | below | above)
    if bool(across.any()) and not kinks:
        raise NotDifferentiable("clamp of a range containing a clamp bound")
    vl = torch.where(inside | across, d.vl.clamp(min=lo, max=hi), torch.where(below, lo, hi))
    vh = torch.where(inside | across, d.vh.clamp(min=lo, max=hi), torch.where(below, lo, hi))
    gl, gh = inside.to(F64), (inside | across).to(F64)  # across a bound: one-sided slopes 0 and 1
    return Sym(_chain(d, vl, vh, gl, gh), a.shape)


def _linear_dual(a: Sym, Wl, Wh, bias: Const | None, out_shape) -> Sym:
    d = a.lb
    vl, vh = imm(Wl, Wh, d.vl[:, None], d.vh[:, None])
    vl, vh = vl[:, 0], vh[:, 0]
    if bias is not None:
        vl, vh = iadd(vl, vh, bias.lo.reshape(-1), bias.hi.reshape(-1))
    return Sym(_Dual(vl, vh, *imm(Wl, Wh, d.jl, d.jh)), out_shape)


def _matmul(ev, a, W):
    if not (isinstance(a, Sym) and isinstance(W, Const)) or len(a.shape) != 1 or W.lo.ndim not in (1, 2) \
            or W.lo.shape[0] != a.shape[0]:
        raise _Refuse("matmul: only a state-dependent vector times a constant matrix is modelled")
    lo, hi = (W.lo, W.hi) if W.lo.ndim == 2 else (W.lo[:, None], W.hi[:, None])
    return _linear_dual(a, lo.T, hi.T, None, () if W.lo.ndim == 1 else (int(lo.shape[1]),))


def _linear(ev, a, weight, bias=None):
    if not isinstance(a, Sym) or not isinstance(weight, Const) or len(a.shape) != 1:
        raise _Refuse("linear with a state-dependent weight or a non-vector input")
    return _linear_dual(a, weight.lo, weight.hi, None if bias is None else ev.const(bias),
                        (int(weight.lo.shape[0]),))


def _join(ev, tensors, dim, op, what):
    syms = [t for t in tensors if isinstance(t, Sym)]
    parts = [t if isinstance(t, Sym) else ev.sym_of(t, syms[0].shape) for t in tensors]
    d = _norm_dim(dim, 1 + len(parts[0].shape) + (1 if op is torch.stack else 0), what)
    off, maps = 0, []
    for p in parts:
        maps.append(torch.arange(p.lb.k).reshape(p.shape) + off)
        off += p.lb.k
    try:
        imap = op(maps, dim=d)
    except RuntimeError as exc:
        raise _Refuse(f"{what}: {exc}") from None
    cat = _Dual(*(torch.cat([getattr(p.lb, f) for p in parts]) for f in ("vl", "vh", "jl", "jh")))
    return Sym(cat.rows(imap.reshape(-1)), tuple(imap.shape))


def _like(value: float):
    return lambda ev, a, *args, **kwargs: ev.sym_of(Const.exact(value), a.shape)


_UNARY = ("sin", "cos", "tanh", "exp", "sqrt", "abs", "relu")
_DFUNCTIONS = {
    operator.add: _add, torch.add: _add, operator.sub: _sub, torch.sub: _sub, operator.mul: _mul, torch.mul: _mul,
    operator.truediv: _div, torch.div: _div, torch.true_divide: _div, operator.neg: _neg, torch.neg: _neg,
    operator.pos: rule_identity, operator.pow: _pow, torch.pow: _pow, torch.square: lambda ev, a: _pow(ev, a, 2),
    torch.clamp: _clamp, torch.clip: _clamp, F.relu: _fn("relu"), operator.matmul: _matmul,
    torch.matmul: _matmul, F.linear: _linear, operator.getitem: rule_getitem,
    torch.stack: lambda ev, t, dim=0: _join(ev, t, dim, torch.stack, "stack"),
    torch.cat: lambda ev, t, dim=0: _join(ev, t, dim, torch.cat, "cat"),
    torch.concat: lambda ev, t, dim=0: _join(ev, t, dim, torch.cat, "cat"),
    torch.reshape: rule_reshape, torch.unsqueeze: rule_unsqueeze, torch.squeeze: rule_squeeze, torch.sum: rule_sum,
    torch.zeros_like: _like(0.0), torch.ones_like: _like(1.0), builtins.getattr: rule_getattr,
    operator.abs: _fn("abs"), **{getattr(torch, n): _fn(n) for n in _UNARY},
}
_DMETHODS = {
    "add": _add, "sub": _sub, "mul": _mul, "div": _div, "neg": _neg, "pow": _pow,
    "square": lambda ev, a: _pow(ev, a, 2), "clamp": _clamp, "clip": _clamp, "matmul": _matmul,
    "reshape": rule_reshape, "view": rule_reshape, "unsqueeze": rule_unsqueeze, "squeeze": rule_squeeze,
    "sum": rule_sum, "__getitem__": rule_getitem,
    **{n: rule_identity for n in ("to", "double", "float", "type_as", "contiguous", "clone", "detach")},
    **{n: _fn(n) for n in _UNARY},
}


@dataclass(frozen=True)
class StepJacobian:
    """Enclosures over the box: ``step`` in ``[value_lo, value_hi]`` (``(nx,)``), ``d step / dx`` in
    ``[Jx_lo, Jx_hi]`` (``(nx, nx)``) and ``d step / du`` in ``[Ju_lo, Ju_hi]`` (``(nx, nu)``)."""

    value_lo: torch.Tensor
    value_hi: torch.Tensor
    Jx_lo: torch.Tensor
    Jx_hi: torch.Tensor
    Ju_lo: torch.Tensor
    Ju_hi: torch.Tensor


def step_jacobian(traced: TracedStep, x_lo, x_hi, u_lo, u_hi, *, kinks: bool = False) -> StepJacobian:
    """Enclose ``step`` and its Jacobian over the box ``[x_lo, x_hi] x [u_lo, u_hi]`` (1-D tensors).

    ``kinks``: allow ``relu``, ``abs`` and ``clamp`` kinks inside the box (a generalized Jacobian, see
    the module docstring) instead of raising :class:`NotDifferentiable`.

    Raises
    ------
    NotDifferentiable
        Where the step is not continuously differentiable on the box (see the module docstring).
    UnsupportedModelError
        For an op the verifier does not model (as the bound propagation).
    """
    nx, nu = traced.nx, traced.nu
    q = nx + nu
    eye = torch.eye(q, dtype=F64)
    ev = _JEval(q, kinks)
    xs = Sym(_Dual(x_lo.to(F64), x_hi.to(F64), eye[:nx], eye[:nx]), (nx,))
    us = Sym(_Dual(u_lo.to(F64), u_hi.to(F64), eye[nx:], eye[nx:]), (nu,))

    def run(node, env):
        try:
            return _run(traced, ev, node, env)
        except NotDifferentiable as exc:
            raise NotDifferentiable(f"{exc} (at {source_line(node)})") from None

    out = traced.walk([xs, us], run, what="the Jacobian enclosure does not model")
    if not isinstance(out, Sym) or not isinstance(out.lb, _Dual) or out.shape != (nx,):
        raise UnsupportedModelError(f"plant {traced.plant_name}.step: expected a state-dependent (batch, {nx}) output")
    d = out.lb
    if not all(bool(torch.isfinite(t).all()) for t in (d.vl, d.vh, d.jl, d.jh)):
        raise NotDifferentiable("the enclosure overflowed")
    return StepJacobian(d.vl, d.vh, d.jl[:, :nx], d.jh[:, :nx], d.jl[:, nx:], d.jh[:, nx:])


def _run(traced: TracedStep, ev: _JEval, node, env):
    import torch.fx as fx

    args = fx.node.map_arg(node.args, env.__getitem__)
    kwargs = dict(fx.node.map_arg(node.kwargs, env.__getitem__))
    if node.op == "get_attr" or not (_has_dual(args) or _has_dual(kwargs)):
        return traced._run(_Eval(0, 1), node, env)  # constants: the bound propagation's own rules
    rule = (_DFUNCTIONS if node.op == "call_function" else _DMETHODS).get(node.target) \
        if node.op in ("call_function", "call_method") else None
    if rule is None or (node.op == "call_function" and node.target not in _FUNCTIONS) \
            or (node.op == "call_method" and node.target not in _METHODS):
        raise _Refuse("no rule for this operation")
    return _apply_rule(rule, ev, args, kwargs)
