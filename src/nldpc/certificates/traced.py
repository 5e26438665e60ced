"""Sound bounds through a plant's ``step`` as the user wrote it: trace to an op graph, then propagate.

Tracing
-------
``plant.step(x, u)`` is traced with :mod:`torch.fx` symbolic tracing (every submodule traced
through, no leaf modules). fx rather than ``torch.export``: it runs the user's Python once with
proxies and records exactly the torch calls made (Python control flow on constants, loops such
as the RK4 substeps and closures are unrolled as they run), keeps the calls at the level the
user wrote them (``torch.sin``, ``x[:, 2]``, ``@``) so that a refusal can name the op and the
user's source line (fx records the stack of every node), needs no compiler and takes
milliseconds. ``torch.export`` would lower to ATen decompositions, lose the user-level names and
take seconds per plant. Control flow on traced values (``if x[0] > 0``) cannot be traced and
is refused, as is any call the verifier does not model.

Propagation
-----------
Each value of the graph is one of: a *bounded* quantity, :class:`LinBounds` over the cells for
the entries of one batch row (its feature shape without the batch dimension); a *constant*
enclosed by an interval ``[lo, hi]`` (buffers, parameters and Python numbers are exact in
float64; arithmetic on constants alone is enclosed outward); or a plain Python object (indices,
dims, dtypes). Constants and Python numbers are exactly the values the traced code uses.

The proof concerns the **real-arithmetic** function the graph describes: dtype conversions
(``.to(x)``, ``.double()``) are the identity, and the rounding of the plant's own float32 or
float64 evaluation is not covered (as for the linear plant's ``A x + B u``).

Supported calls (as functions, methods or operators): ``+ - * /`` (division by a constant or by
a quantity of one sign), unary ``-``, ``**`` with a non-negative integer exponent, ``square``,
``sin``, ``cos``, ``tanh``, ``exp``, ``sqrt``, ``abs``, ``relu``, ``clamp``/``clip`` with
constant bounds, ``@`` / ``matmul`` / ``F.linear`` with constant matrices, indexing and slicing
of the non-batch dimensions, ``stack``, ``cat``, ``reshape``/``view`` (batch first, ``-1``),
``unsqueeze``, ``squeeze``, ``sum`` over a non-batch dimension, ``zeros_like``/``ones_like``,
``.T`` of constants, and the dtype conversions above (structural ops: :mod:`.traced_structure`;
numeric rules: :mod:`.oprules`).
"""

from __future__ import annotations

import builtins
import operator
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from .bounds import LinBounds, down, interval_mul, up
from .networks import UnsupportedModelError
from .oprules import clamp_lines, mul, scale, square, unary
from .traced_structure import (
    Const,
    Sym,
    _apply_rule,
    _Refuse,
    rule_cat,
    rule_getattr,
    rule_getitem,
    rule_identity,
    rule_like,
    rule_reshape,
    rule_squeeze,
    rule_stack,
    rule_sum,
    rule_unsqueeze,
)

if TYPE_CHECKING:
    import torch.fx as fx

__all__ = ["TracedStep", "trace_step", "Sym", "Const"]

F64 = torch.float64
#: Deviation given to the outputs of cells where an operation is undefined (never proven).
UNBOUNDED = 1e100


class _Step(torch.nn.Module):
    def __init__(self, plant) -> None:
        super().__init__()
        self.plant = plant

    def forward(self, x, u):
        return self.plant.step(x, u)


_FRAME = re.compile(r'File "([^"]+)", line (\d+), in ([^\n]+)\n\s*([^\n]*)')


def source_line(node: fx.Node) -> str:
    """``file:line (code)`` of the user's code that made ``node`` (the innermost non-torch frame)."""
    frames = [f for f in _FRAME.findall(node.stack_trace or "") if "/torch/" not in f[0]]
    if not frames:
        return "source line unknown"
    file, line, _, code = frames[-1]
    return f"{file}:{line} ({code.strip()})"


def _name(node: fx.Node) -> str:
    t = node.target
    if isinstance(t, str):
        return f"{node.op} {t!r}" if node.op != "call_method" else f"Tensor.{t}"
    short = getattr(t, "__name__", None)
    for ns, prefix in ((torch, "torch"), (F, "torch.nn.functional"), (operator, "operator")):
        if short and getattr(ns, short, None) is t:
            return f"{prefix}.{short}"
    mod = getattr(t, "__module__", None) or ""
    qual = getattr(t, "__qualname__", None) or getattr(t, "__name__", repr(t))
    return f"{mod}.{qual}" if mod and mod != "builtins" else qual


def trace_step(plant: torch.nn.Module) -> TracedStep:
    """Trace ``plant.step`` (see the module docstring).

    Raises
    ------
    UnsupportedModelError
        When the step cannot be traced (e.g. Python control flow on the state).
    """
    import torch.fx as fx  # lazily: only a traced plant needs it

    class _Tracer(fx.Tracer):
        record_stack_traces = True

        def is_leaf_module(self, m, qualname) -> bool:  # trace through every module
            return False

    root = _Step(plant)
    try:
        graph = _Tracer().trace(root)
    except Exception as exc:  # noqa: BLE001 - any tracing failure is a refusal, with the reason
        raise UnsupportedModelError(
            f"plant: the formal verifier could not trace {type(plant).__name__}.step with torch.fx "
            f"({type(exc).__name__}: {exc}); the step must be straight-line torch code on x and u (no Python "
            "control flow on their values, no .item(), numpy or in-place writes)") from None
    graph._tracer_cls = None  # a local class: the graph would not pickle for the verifier's worker processes
    return TracedStep(graph, _attributes(graph, root), int(plant.nx), int(plant.nu), type(plant).__name__,
                      _common_subexpressions(graph))


def _attributes(graph: fx.Graph, root: torch.nn.Module) -> dict[str, object]:
    """The objects the graph's ``get_attr`` nodes read (the plant's tensors), resolved once: the
    traced step then needs no reference to the plant's module (which need not pickle)."""
    out: dict[str, object] = {}
    for node in graph.nodes:
        if node.op == "get_attr":
            obj = root
            for part in str(node.target).split("."):
                obj = getattr(obj, part)
            out[str(node.target)] = obj if isinstance(obj, torch.Tensor) else _NotTensor(type(obj).__name__)
    return out


@dataclass(frozen=True)
class _NotTensor:
    """Stands for a ``get_attr`` object that is not a tensor (refused when the graph is evaluated)."""

    type_name: str


def _common_subexpressions(graph: fx.Graph) -> dict[fx.Node, fx.Node]:
    """``node -> earlier node computing the same thing`` (every modelled op is pure): the RK4
    stages repeat ``x[:, i]`` and friends; sharing them saves work and keeps ``a * a`` a square."""
    import torch.fx as fx

    canon: dict[fx.Node, fx.Node] = {}
    seen: dict[str, fx.Node] = {}
    for node in graph.nodes:
        if node.op in ("placeholder", "output"):
            continue
        args = fx.node.map_arg((node.args, node.kwargs), lambda n: f"%{canon.get(n, n).name}")
        key = repr((node.op, node.target, args))
        if key in seen:
            canon[node] = seen[key]
        else:
            seen[key] = node
    return canon


class _Eval:
    """One propagation through the graph for a batch of ``M`` cells of dimension ``n``."""

    def __init__(self, n: int, M: int) -> None:
        self.n, self.M = n, M
        self.bad = torch.zeros(M, dtype=torch.bool)

    # --- conversions ---------------------------------------------------------------------------
    def sym_of(self, v, shape: tuple[int, ...]) -> Sym:
        """``v`` (Sym or Const or number) broadcast to the feature ``shape``."""
        if isinstance(v, Sym):
            if v.shape == shape:
                return v
            idx = torch.arange(v.lb.k).reshape(v.shape).expand(shape).reshape(-1)
            return Sym(v.lb.rows(idx), shape)
        c = self.const(v)
        lo, hi = c.lo, c.hi
        if lo.ndim > len(shape):
            if lo.ndim == len(shape) + 1 and lo.shape[0] == 1:
                lo, hi = lo[0], hi[0]
            else:
                raise _Refuse(f"a constant of shape {tuple(c.lo.shape)} would broadcast over the batch dimension")
        lo, hi = lo.expand(shape).reshape(-1), hi.expand(shape).reshape(-1)
        return self.const_sym(lo, hi, shape)

    def const_sym(self, lo: torch.Tensor, hi: torch.Tensor, shape: tuple[int, ...]) -> Sym:
        """The constant interval ``[lo, hi]`` (flattened features) as a symbolic value of ``shape``."""
        k = lo.numel()
        cc = 0.5 * (lo + hi)
        cr = up(torch.maximum(hi - cc, cc - lo))
        C = torch.zeros(k, self.n + 1, self.M, dtype=F64)
        D = torch.zeros_like(C)
        C[:, -1] = cc[:, None]
        D[:, -1] = cr[:, None]
        return Sym(LinBounds(C, D), shape)

    @staticmethod
    def const(v) -> Const:
        if isinstance(v, Const):
            return v
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _Refuse(f"an argument of type {type(v).__name__} is not modelled here")
        return Const.exact(float(v))

    def shape_of(self, *vals) -> tuple[tuple[int, ...], bool]:
        """Broadcast feature shape of the operands; ``True`` if all are constants."""
        syms = [v for v in vals if isinstance(v, Sym)]
        if syms and all(isinstance(v, int | float) or (isinstance(v, Sym) and v.shape == syms[0].shape)
                        for v in vals):  # the common case, without torch.broadcast_shapes
            return syms[0].shape, False
        if not syms:
            shapes = [tuple(self.const(v).lo.shape) for v in vals]
            return tuple(torch.broadcast_shapes(*shapes)), True
        if len({len(s.shape) for s in syms}) > 1:
            raise _Refuse("operands of different rank would broadcast across the batch dimension")
        shapes = [s.shape for s in syms]
        for v in vals:
            if not isinstance(v, Sym):
                t = tuple(self.const(v).lo.shape)
                shapes.append(t[1:] if len(t) == len(syms[0].shape) + 1 and t[0] == 1 else t)
        try:
            return tuple(torch.broadcast_shapes(*shapes)), False
        except RuntimeError as exc:
            raise _Refuse(f"operand shapes do not broadcast: {exc}") from None

    # --- arithmetic ----------------------------------------------------------------------------
    def on_consts(self, fn, *vals):
        """Apply a Sym rule to constants only: as bounded quantities with no cell variable."""
        shape, _ = self.shape_of(*vals)
        sub = _Eval(0, 1)
        r = fn(sub, *[sub.sym_of(v, shape) for v in vals])
        if bool(sub.bad.any()):
            raise _Refuse("undefined on the constant operands (e.g. division by zero)")
        lo, hi = r.lb.concretize()
        return Const(lo[:, 0].reshape(r.shape), hi[:, 0].reshape(r.shape))

    def elementwise(self, fn, *vals):
        shape, consts = self.shape_of(*vals)
        if consts:
            return self.on_consts(fn, *vals)
        return fn(self, *[self.sym_of(v, shape) for v in vals])

    def mark(self, bad) -> None:
        if bad is not None:
            self.bad |= bad.any(0)

    @staticmethod
    def _add(ev, a: Sym, b: Sym) -> Sym:
        return Sym(a.lb.add(b.lb), a.shape)

    @staticmethod
    def _sub(ev, a: Sym, b: Sym) -> Sym:
        return Sym(a.lb.sub(b.lb), a.shape)

    @staticmethod
    def _mul(ev, a: Sym, b: Sym) -> Sym:
        return Sym(mul(a.lb, b.lb), a.shape)

    @staticmethod
    def _recip(ev, a: Sym) -> Sym:
        lb, bad = unary("reciprocal", a.lb)
        ev.mark(bad)
        return Sym(lb, a.shape)


def _binary(name):
    def rule(ev: _Eval, a, b):
        if name == "add":
            return ev.elementwise(_Eval._add, a, b)
        if name == "sub":
            return ev.elementwise(_Eval._sub, a, b)
        if name == "mul":
            if a is b and isinstance(a, Sym):
                return Sym(square(a.lb), a.shape)
            if isinstance(b, Const | int | float) and not isinstance(a, Const | int | float):
                return _mul_const(ev, a, b)
            if isinstance(a, Const | int | float) and not isinstance(b, Const | int | float):
                return _mul_const(ev, b, a)
            return ev.elementwise(_Eval._mul, a, b)
        if name == "div":
            if isinstance(b, Const | int | float):
                c = ev.const(b)
                if not bool(((c.lo > 0) | (c.hi < 0)).all()):
                    raise _Refuse("division by a constant that may be 0")
                inv = Const(*_interval_recip(c.lo, c.hi))
                return rule_mul(ev, a, inv)
            inv = ev.elementwise(_Eval._recip, b)
            return rule_mul(ev, a, inv)
        raise AssertionError(name)
    return rule


def _interval_recip(lo, hi):
    return down(1.0 / hi), up(1.0 / lo)


def _mul_const(ev: _Eval, a, c):
    shape, consts = ev.shape_of(a, c)
    if consts:
        ca, cc = ev.const(a), ev.const(c)
        lo, hi = interval_mul(ca.lo, ca.hi, cc.lo, cc.hi)
        return Const(lo, hi)
    s = ev.sym_of(a, shape)
    cst = ev.const(c)
    lo, hi = cst.lo, cst.hi
    if lo.ndim > len(shape):
        lo, hi = lo[0], hi[0]
    lo, hi = lo.expand(shape).reshape(-1), hi.expand(shape).reshape(-1)
    return Sym(scale(s.lb, lo, hi), shape)


rule_add, rule_sub, rule_mul, rule_div = (_binary(n) for n in ("add", "sub", "mul", "div"))


def rule_neg(ev, a):
    if isinstance(a, Sym):
        return Sym(a.lb.neg(), a.shape)
    c = ev.const(a)
    return Const(-c.hi, -c.lo)


def _unary(name):
    def fn(ev, a: Sym) -> Sym:
        lb, bad = unary(name, a.lb)
        ev.mark(bad)
        return Sym(lb, a.shape)

    return lambda ev, a: ev.elementwise(fn, a)


def rule_pow(ev, a, e):
    if isinstance(e, float) and e.is_integer():
        e = int(e)
    if isinstance(e, bool) or not isinstance(e, int) or e < 0:
        raise _Refuse(f"pow with exponent {e!r}: only non-negative integer exponents are modelled")
    if e == 0:
        return rule_like(1.0)(ev, a)
    if e == 1:
        return a
    half = rule_pow(ev, a, e // 2)
    sq = ev.elementwise(lambda ev_, s: Sym(square(s.lb), s.shape), half)
    return sq if e % 2 == 0 else rule_mul(ev, sq, a)


def rule_clamp(ev, a, min=None, max=None):  # noqa: A002 - torch's names
    lo = None if min is None else _scalar(min, "clamp min")
    hi = None if max is None else _scalar(max, "clamp max")
    if lo is None and hi is None:
        return a
    if lo is not None and hi is not None and lo > hi:
        raise _Refuse("clamp with min > max")
    return ev.elementwise(lambda ev_, s: Sym(clamp_lines(s.lb, lo, hi), s.shape), a)


def _scalar(v, what: str) -> float:
    if isinstance(v, Const):
        if v.lo.numel() != 1 or not bool((v.lo == v.hi).all()):
            raise _Refuse(f"{what}: expected one exact number")
        return float(v.lo.reshape(()))
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _Refuse(f"{what}: expected a number, got {type(v).__name__}")
    return float(v)


def rule_matmul(ev, a, W):
    if isinstance(a, Sym) and isinstance(W, Const):
        if len(a.shape) != 1 or W.lo.ndim not in (1, 2) or W.lo.shape[0] != a.shape[0]:
            raise _Refuse(f"matmul of a state-dependent {a.shape} row by a constant {tuple(W.lo.shape)}")
        lo, hi = (W.lo, W.hi) if W.lo.ndim == 2 else (W.lo[:, None], W.hi[:, None])
        return _linear(a, lo.T, hi.T, None, squeeze=W.lo.ndim == 1)
    if isinstance(a, Const) and isinstance(W, Const):
        raise _Refuse("matmul of two constants")
    raise _Refuse("matmul with a state-dependent right factor (only x @ W with a constant W is modelled)")


def _linear(a: Sym, lo, hi, bias: Const | None, *, squeeze: bool = False) -> Sym:
    Wc = 0.5 * (lo + hi)
    Wr = up(torch.maximum(hi - Wc, Wc - lo))
    args = (None, None) if bias is None else (bias.lo.reshape(-1), bias.hi.reshape(-1))
    out = a.lb.affine(Wc.contiguous(), *args, W_rad=Wr if bool((Wr > 0).any()) else None)
    return Sym(out, () if squeeze else (int(Wc.shape[0]),))


def rule_linear(ev, a, weight, bias=None):
    if not isinstance(a, Sym) or not isinstance(weight, Const) or len(a.shape) != 1:
        raise _Refuse("linear with a state-dependent weight or a non-vector input")
    b = None if bias is None else ev.const(bias)
    return _linear(a, weight.lo, weight.hi, b)


def _div_rule(ev, a, b, rounding_mode=None):
    if rounding_mode is not None:
        raise _Refuse(f"division with rounding_mode={rounding_mode!r}")
    return rule_div(ev, a, b)


def _add_rule(ev, a, b, alpha=1):
    return rule_add(ev, a, b if alpha == 1 else rule_mul(ev, b, alpha))


def _sub_rule(ev, a, b, alpha=1):
    return rule_sub(ev, a, b if alpha == 1 else rule_mul(ev, b, alpha))


_UNARY_NAMES = ("sin", "cos", "tanh", "exp", "sqrt", "abs", "relu")
_FUNCTIONS = {
    operator.add: _add_rule, torch.add: _add_rule, operator.sub: _sub_rule, torch.sub: _sub_rule,
    operator.mul: rule_mul, torch.mul: rule_mul, operator.truediv: _div_rule, torch.div: _div_rule,
    torch.true_divide: _div_rule, operator.neg: rule_neg, torch.neg: rule_neg, operator.pos: rule_identity,
    operator.pow: rule_pow, torch.pow: rule_pow, torch.square: lambda ev, a: rule_pow(ev, a, 2),
    torch.clamp: rule_clamp, torch.clip: rule_clamp, F.relu: _unary("relu"),
    operator.matmul: rule_matmul, torch.matmul: rule_matmul, F.linear: rule_linear,
    operator.getitem: rule_getitem, torch.stack: rule_stack, torch.cat: rule_cat, torch.concat: rule_cat,
    torch.reshape: rule_reshape, torch.unsqueeze: rule_unsqueeze, torch.squeeze: rule_squeeze,
    torch.sum: rule_sum, torch.zeros_like: rule_like(0.0), torch.ones_like: rule_like(1.0),
    builtins.getattr: rule_getattr, operator.abs: _unary("abs"),
    **{getattr(torch, n): _unary(n) for n in _UNARY_NAMES},
}
_METHODS = {
    "add": _add_rule, "sub": _sub_rule, "mul": rule_mul, "div": _div_rule, "neg": rule_neg, "pow": rule_pow,
    "square": lambda ev, a: rule_pow(ev, a, 2), "clamp": rule_clamp, "clip": rule_clamp,
    "matmul": rule_matmul, "reshape": rule_reshape, "view": rule_reshape, "unsqueeze": rule_unsqueeze,
    "squeeze": rule_squeeze, "sum": rule_sum, "__getitem__": rule_getitem,
    **{n: rule_identity for n in ("to", "double", "float", "type_as", "contiguous", "clone", "detach")},
    **{n: _unary(n) for n in _UNARY_NAMES},
}


@dataclass(frozen=True, eq=False)
class TracedStep:
    """The traced ``step(x, u)`` and its bound propagation."""

    graph: fx.Graph
    attributes: dict
    nx: int
    nu: int
    plant_name: str
    alias: dict

    def bounds(self, xb: LinBounds, ub: LinBounds) -> LinBounds:
        """Bounds of ``step(x, u)``, ``(nx, M)``, for ``x`` and ``u`` given over the same cells.

        Cells where an operation is undefined get unbounded outputs (deviation ``1e100``).
        """
        ev = _Eval(xb.n, xb.M)
        out = self.walk([Sym(xb, (self.nx,)), Sym(ub, (self.nu,))], lambda node, env: self._run(ev, node, env),
                        what="the formal verifier does not model", hint="; supported: see nldpc.certificates.traced")
        if not isinstance(out, Sym | Const) or isinstance(out, Const) or out.shape != (self.nx,):
            got = out.shape if isinstance(out, Sym) else type(out).__name__
            raise UnsupportedModelError(
                f"plant {self.plant_name}.step: expected a state-dependent (batch, {self.nx}) output, got {got}")
        lb = out.lb
        if bool(ev.bad.any()):
            C, D = lb.C.clone(), lb.D.clone()
            C[:, :, ev.bad] = 0.0
            D[:, :, ev.bad] = 0.0
            D[:, -1, ev.bad] = UNBOUNDED
            lb = LinBounds(C, D)
        return lb

    def walk(self, inputs: list, run, *, what: str, hint: str = ""):
        """Interpret the graph: ``inputs`` for the placeholders, ``run(node, env)`` for every other node.

        Returns the value of the output node. A node that ``run`` refuses (``_Refuse``) raises
        :class:`UnsupportedModelError` naming the op, ``what`` the caller cannot do with it, and the
        user's source line.
        """
        import torch.fx as fx

        env: dict[fx.Node, object] = {}
        feed = iter(inputs)
        for node in self.graph.nodes:
            if node.op == "placeholder":
                env[node] = next(feed)
            elif node.op == "output":
                return fx.node.map_arg(node.args[0], env.__getitem__)
            elif node in self.alias:
                env[node] = env[self.alias[node]]
            else:
                try:
                    env[node] = run(node, env)
                except _Refuse as exc:
                    raise UnsupportedModelError(
                        f"plant {self.plant_name}.step: {what} {_name(node)} here: {exc} "
                        f"(at {source_line(node)}){hint}") from None
        return None

    def _run(self, ev: _Eval, node: fx.Node, env):
        import torch.fx as fx

        args = fx.node.map_arg(node.args, env.__getitem__)
        kwargs = dict(fx.node.map_arg(node.kwargs, env.__getitem__))
        if node.op == "get_attr":
            obj = self.attributes[str(node.target)]
            if not isinstance(obj, torch.Tensor):
                raise _Refuse(f"attribute of type {obj.type_name}")
            return Const.exact(obj)
        if node.op == "call_function":
            rule = _FUNCTIONS.get(node.target)
        elif node.op == "call_method":
            rule = _METHODS.get(node.target)
        else:
            rule = None
        if rule is None:
            raise _Refuse("no bound propagation rule for this operation")
        return _apply_rule(rule, ev, args, kwargs)
