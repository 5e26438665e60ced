"""The values of a traced step and the structural ops on them (indexing, stacking, reshaping).

A value is a :class:`Sym` (bounds of a state-dependent tensor: one :class:`LinBounds` row per
entry of a batch row, ``shape`` without the batch dimension) or a :class:`Const` (an interval
enclosure of a constant tensor). Structural ops only move rows: they are exact. The batch
dimension is never indexed, reshaped or joined (refused with the reason).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .bounds import LinBounds

__all__ = ["Sym", "Const"]

F64 = torch.float64


@dataclass(frozen=True, eq=False)
class Sym:
    """A bounded quantity: ``lb`` of ``prod(shape)`` entries, ``shape`` without the batch dim."""

    lb: LinBounds
    shape: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class Const:
    """A constant known to lie in ``[lo, hi]`` (float64 tensors of the real shape)."""

    lo: torch.Tensor
    hi: torch.Tensor

    @staticmethod
    def exact(t) -> Const:
        # Python numbers straight to float64 (through the default dtype they would be rounded).
        t = t.detach().to("cpu", F64) if isinstance(t, torch.Tensor) else torch.tensor(t, dtype=F64)
        return Const(t, t)


class _Refuse(Exception):
    pass


def _apply_rule(rule, ev, args, kwargs: dict):
    """Call an op's rule as both graph interpreters do: ``out=`` (an in-place write) refused, and a
    call the rule's signature does not take refused with the arguments named."""
    if kwargs.pop("out", None) is not None:
        raise _Refuse("out= arguments (in-place writes)")
    try:
        return rule(ev, *args, **kwargs)
    except TypeError as exc:
        raise _Refuse(f"unexpected arguments ({exc})") from None


def _norm_dim(d: int, rank: int, what: str) -> int:
    d = int(d)
    if d < 0:
        d += rank
    if not 0 <= d < rank:
        raise _Refuse(f"{what}: dimension out of range")
    if d == 0:
        raise _Refuse(f"{what} along the batch dimension (dim 0) is not modelled")
    return d - 1


def _rows(a: Sym, imap: torch.Tensor) -> Sym:
    return Sym(a.lb.rows(imap.reshape(-1)), tuple(imap.shape))


def _imap(a: Sym) -> torch.Tensor:
    return torch.arange(a.lb.k).reshape(a.shape)


def rule_getitem(ev, a, idx):
    if isinstance(a, tuple | list):
        return a[idx]
    if isinstance(a, Const):
        return Const(a.lo[idx], a.hi[idx])
    idx = idx if isinstance(idx, tuple) else (idx,)
    idx = tuple(int(i.lo.reshape(())) if isinstance(i, Const) and i.lo.numel() == 1 else i for i in idx)
    if any(isinstance(i, Const | Sym) for i in idx):
        raise _Refuse("indexing with a tensor index")
    if Ellipsis in idx:
        j = idx.index(Ellipsis)
        used = sum(1 for i in idx if i is not None and i is not Ellipsis)
        idx = idx[:j] + (slice(None),) * (1 + len(a.shape) - used) + idx[j + 1:]
    if not idx or idx[0] != slice(None):
        raise _Refuse("indexing of the batch dimension (the first index must be ':')")
    return _rows(a, _imap(a)[idx[1:]])


def _syms(ev, tensors) -> list[Sym]:
    syms = [t for t in tensors if isinstance(t, Sym)]
    if not syms:
        raise _Refuse("stack/cat of constants only")
    return [ev.sym_of(t, syms[0].shape) if not isinstance(t, Sym) else t for t in tensors]


def _join(ev, tensors, dim, op, what):
    parts = _syms(ev, tensors)
    rank = 1 + len(parts[0].shape) + (1 if op is torch.stack else 0)
    d = _norm_dim(dim, rank, what)
    off, maps = 0, []
    for p in parts:
        maps.append(_imap(p) + off)
        off += p.lb.k
    try:
        imap = op(maps, dim=d)
    except RuntimeError as exc:
        raise _Refuse(f"{what}: {exc}") from None
    lb = LinBounds(torch.cat([p.lb.C for p in parts]), torch.cat([p.lb.D for p in parts]))
    return Sym(lb.rows(imap.reshape(-1)), tuple(imap.shape))


def rule_stack(ev, tensors, dim=0):
    return _join(ev, tensors, dim, torch.stack, "stack")


def rule_cat(ev, tensors, dim=0):
    return _join(ev, tensors, dim, torch.cat, "cat")


def rule_reshape(ev, a, *shape):
    shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], tuple | list) else shape
    if isinstance(a, Const):
        return Const(a.lo.reshape(shape), a.hi.reshape(shape))
    if not shape or shape[0] != -1 or any(s == -1 for s in shape[1:]):
        raise _Refuse(f"reshape to {shape}: the batch dimension must come first as -1, the others given")
    rest = tuple(int(s) for s in shape[1:])
    if math.prod(rest) != a.lb.k:
        raise _Refuse(f"reshape of {a.shape} rows to {rest} would mix batch rows")
    return Sym(a.lb, rest)


def rule_unsqueeze(ev, a, dim):
    if isinstance(a, Const):
        return Const(a.lo.unsqueeze(dim), a.hi.unsqueeze(dim))
    d = _norm_dim(dim, 2 + len(a.shape), "unsqueeze")
    return _rows(a, _imap(a).unsqueeze(d))


def rule_squeeze(ev, a, dim=None):
    if isinstance(a, Const):
        return Const(a.lo.squeeze(dim), a.hi.squeeze(dim)) if dim is not None else Const(a.lo.squeeze(),
                                                                                          a.hi.squeeze())
    if dim is None:
        raise _Refuse("squeeze without a dim (it would drop a batch of 1)")
    d = _norm_dim(dim, 1 + len(a.shape), "squeeze")
    return _rows(a, _imap(a).squeeze(d))


def rule_sum(ev, a, dim=None, keepdim=False):
    if not isinstance(a, Sym) or dim is None or isinstance(dim, tuple | list):
        raise _Refuse("sum: only a state-dependent tensor over one given non-batch dim is modelled")
    d = _norm_dim(dim, 1 + len(a.shape), "sum")
    imap = _imap(a)
    out = torch.arange(imap.numel()).reshape(imap.shape).sum(d, keepdim=keepdim)  # only for the shape
    groups = torch.movedim(imap, d, -1).reshape(-1, a.shape[d])
    W = torch.zeros(groups.shape[0], a.lb.k, dtype=F64)
    W.scatter_(1, groups, 1.0)
    return Sym(a.lb.affine(W, nonneg=True), tuple(out.shape))


def rule_like(value: float):
    def rule(ev, a, *args, **kwargs):
        if isinstance(a, Const):
            t = torch.full_like(a.lo, value)
            return Const(t, t)
        return ev.sym_of(Const.exact(value), a.shape)
    return rule


def rule_identity(ev, a, *args, **kwargs):
    return a


def rule_getattr(ev, a, name):
    if isinstance(a, Const) and name in ("T", "mT"):
        return Const(getattr(a.lo, name), getattr(a.hi, name))
    if name in ("dtype", "device"):  # only ever an argument of a conversion, which is the identity here
        return F64 if name == "dtype" else torch.device("cpu")
    raise _Refuse(f"attribute .{name} of {'a state-dependent tensor' if isinstance(a, Sym) else 'this value'}")
