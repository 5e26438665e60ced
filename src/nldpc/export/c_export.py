"""C99 source for a policy graph: one header, one source file, ``<math.h>`` only.

The generated code has no dynamic allocation and no state: weights are ``static const``
arrays, activations live on the stack (two buffers of the widest layer). Only the rows of
the last layer that give the first action are emitted, so the cost of a call does not grow
with the horizon. It compiles warning-free with ``gcc -std=c99 -Wall -Wextra -Wpedantic``
(and ``-Wdouble-promotion -Wconversion`` for float32).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .graph import Activation, LyapunovGraph, PolicyGraph

__all__ = ["CSources", "c_sources", "comment_lines", "C_TYPES"]

# dtype -> (C type, literal suffix, math-function suffix)
C_TYPES = {"float32": ("float", "f", "f"), "float64": ("double", "", "")}


@dataclass(frozen=True)
class CSources:
    """Generated C: ``header`` is the text of ``header_name``, ``source`` of ``source_name``."""

    header_name: str
    header: str
    source_name: str
    source: str


class _Emitter:
    """Literal and array formatting for one C type."""

    def __init__(self, dtype: str, prefix: str) -> None:
        if dtype not in C_TYPES:
            raise ValueError(f"C export dtype: expected one of {tuple(C_TYPES)}, got {dtype!r}")
        self.T, self.suffix, self.fsuffix = C_TYPES[dtype]
        self.dtype, self.prefix = dtype, prefix
        self.arrays: list[str] = []

    def lit(self, v: float) -> str:
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"cannot write the non-finite number {v} into C (diverged weights?)")
        # Shortest decimal that reads back to the same float32 / float64.
        s = str(np.float32(v)) if self.dtype == "float32" else repr(v)
        if not any(c in s for c in ".e"):
            s += ".0"
        return s + self.suffix

    def fn(self, name: str) -> str:
        return name + self.fsuffix

    def array(self, name: str, values: np.ndarray, doc: str) -> str:
        """Declare ``static const T prefix_name[]`` and return its C name."""
        cname = f"{self.prefix}_{name}"
        flat = [self.lit(v) for v in np.asarray(values, dtype=float).reshape(-1)]
        lines, line = [], "   "
        for item in flat:
            if len(line) + len(item) + 2 > 100:
                lines.append(line.rstrip())
                line = "   "
            line += f" {item},"
        lines.append(line.rstrip().rstrip(","))
        dims = " * ".join(str(d) for d in np.shape(values)) or "1"
        self.arrays.append(f"/* {doc} */\nstatic const {self.T} {cname}[{dims}] = {{\n" + "\n".join(lines) + "\n};\n")
        return cname


def _act_body(e: _Emitter, act: Activation) -> str:
    """Statement(s) returning ``s(z)`` for a scalar ``z``, matching torch."""
    zero, one, half = e.lit(0.0), e.lit(1.0), e.lit(0.5)
    name = act.name
    if name == "relu":
        return f"return z > {zero} ? z : {zero};"
    if name == "tanh":
        return f"return {e.fn('tanh')}(z);"
    if name == "elu":
        return f"return z > {zero} ? z : {e.lit(act['alpha'])} * {e.fn('expm1')}(z);"
    if name == "leaky_relu":
        return f"return z > {zero} ? z : {e.lit(act['slope'])} * z;"
    if name == "softplus":
        beta, thr = act["beta"], act["threshold"]
        if beta == 1.0:
            return f"return z > {e.lit(thr)} ? z : {e.fn('log1p')}({e.fn('exp')}(z));"
        zb = f"{e.lit(beta)} * z"
        return f"return {zb} > {e.lit(thr)} ? z : {e.fn('log1p')}({e.fn('exp')}({zb})) / {e.lit(beta)};"
    if name == "gelu":
        return f"return {half} * z * ({one} + {e.fn('erf')}(z * {e.lit(math.sqrt(0.5))}));"
    if name == "gelu_tanh":
        inner = f"{e.lit(math.sqrt(2.0 / math.pi))} * (z + {e.lit(0.044715)} * z * z * z)"
        return f"return {half} * z * ({one} + {e.fn('tanh')}({inner}));"
    if name == "smooth_relu":
        d = act["d"]
        return (f"if (z >= {e.lit(d)}) return z - {e.lit(d / 2)};\n"
                f"    if (z <= {zero}) return {zero};\n"
                f"    return z * z / {e.lit(2 * d)};")
    raise ValueError(f"the C emitter has no code for activation {name!r}")


def _helpers(e: _Emitter, acts: dict[str, Activation], body: str) -> str:
    """The static helpers that ``body`` calls, and only those (no unused-function warnings)."""
    T, p = e.T, e.prefix
    loop = (f"{{\n    int i, j;\n    for (i = 0; i < n_out; ++i) {{\n        {T} s = %s;\n"
            f"        for (j = 0; j < n_in; ++j) s += W[i * n_in + j] * in[j];\n        out[i] = s;\n    }}\n}}\n")
    out = []
    if f"{p}_affine(" in body:
        out.append(f"/* out = W in + b, W row-major (n_out x n_in) */\n"
                   f"static void {p}_affine(int n_out, int n_in, const {T} *W, const {T} *b, const {T} *in, {T} *out)\n"
                   + loop % "b[i]")
    if f"{p}_accumulate(" in body:
        out.append(f"/* out += W in, W row-major (n_out x n_in) */\n"
                   f"static void {p}_accumulate(int n_out, int n_in, const {T} *W, const {T} *in, {T} *out)\n"
                   + loop % "out[i]")
    for tag, act in acts.items():
        if f"{p}_{tag}(" not in body and f"{p}_{tag}_all(" not in body:
            continue
        params = ", ".join(f"{k} = {v:g}" for k, v in act.params)
        out.append(f"/* activation: {act.name}{' (' + params + ')' if params else ''} */\n"
                   f"static {T} {p}_{tag}({T} z)\n{{\n    {_act_body(e, act)}\n}}\n")
        if f"{p}_{tag}_all(" in body:
            out.append(f"static void {p}_{tag}_all(int n, {T} *z)\n{{\n    int i;\n"
                       f"    for (i = 0; i < n; ++i) z[i] = {p}_{tag}(z[i]);\n}}\n")
    return "\n".join(out)


def _shift_in(e: _Emitter, x_e: np.ndarray, nx_macro: str, tag: str) -> tuple[str, str]:
    """Declarations and statements making ``xs`` the input in deviation coordinates."""
    if not np.any(x_e):
        return f"    const {e.T} *xs = x;\n", ""
    arr = e.array(f"{tag}x_e", x_e, "equilibrium state x_e, subtracted from x")
    return (f"    {e.T} xs[{nx_macro}];\n",
            f"    for (i = 0; i < {nx_macro}; ++i) xs[i] = x[i] - {arr}[i];\n")


def _policy_body(e: _Emitter, g: PolicyGraph, NX: str, NU: str, act: str) -> str:
    p, T, nu = e.prefix, e.T, g.nu
    decl, shift = _shift_in(e, g.x_e, NX, "")
    lines = [f"void {p}_policy(const {T} x[{NX}], {T} u[{NU}])\n{{", decl.rstrip("\n")]
    if len(g.weights) > 1:
        lines.append(f"    {T} h[2][{max(w.shape[0] for w in g.weights[:-1])}];")
    lines.append("    int i;")
    lines += [shift.rstrip("\n")] if shift else []
    src, n_in = "xs", g.nx
    for k, (W, b) in enumerate(zip(g.weights, g.biases, strict=True)):
        last = k == len(g.weights) - 1
        if last:  # first action only: rows 0..nu-1 of the N*nu outputs
            W, b = W[:nu], b[:nu]
        Wn = e.array(f"W{k}", W, f"layer {k}: weight ({W.shape[0]} x {W.shape[1]})"
                     + (", rows of the first action" if last else ""))
        bn = e.array(f"b{k}", b, f"layer {k}: bias ({b.shape[0]})" + (", pi(0) folded in" if last else ""))
        dst = "u" if last else f"h[{k % 2}]"
        lines.append(f"    {p}_affine({W.shape[0]}, {n_in}, {Wn}, {bn}, {src}, {dst});")
        if not last:
            lines.append(f"    {p}_{act}_all({W.shape[0]}, {dst});")
        src, n_in = dst, W.shape[0]
    if g.gain is not None:
        Gn = e.array("G", g.gain[:nu], f"linear base law of the first action ({nu} x {g.nx})")
        lines.append(f"    {p}_accumulate({NU}, {NX}, {Gn}, xs, u);")
    if g.saturation != "none":
        lo = e.array("u_lower", g.u_lower, "saturation: lower input bound")
        hi = e.array("u_upper", g.u_upper, "saturation: upper input bound")
        if g.saturation == "clamp":
            body = f"u[i] = u[i] > {hi}[i] ? {hi}[i] : (u[i] < {lo}[i] ? {lo}[i] : u[i]);"
        else:  # scaled separately on each side: sat(0) = 0, sat'(0) = 1
            tanh = e.fn("tanh")
            body = (f"{{\n        if (u[i] >= {e.lit(0.0)}) u[i] = {hi}[i] * {tanh}(u[i] / {hi}[i]);\n"
                    f"        else u[i] = {lo}[i] * {tanh}(u[i] / {lo}[i]);\n    }}")
        lines.append(f"    for (i = 0; i < {NU}; ++i) {body}")
    if np.any(g.u_e):
        ue = e.array("u_e", g.u_e, "equilibrium input u_e, added to the output")
        lines.append(f"    for (i = 0; i < {NU}; ++i) u[i] += {ue}[i];")
    if not any("[i]" in ln for ln in lines):
        lines.remove("    int i;")
    return "\n".join(lines) + "\n}\n"


def _lyapunov_body(e: _Emitter, v: LyapunovGraph, NX: str, act: str, act_out: str) -> str:
    p, T = e.prefix, e.T
    decl, shift = _shift_in(e, v.x_e, NX, "V_")
    lines = [f"{T} {p}_lyapunov(const {T} x[{NX}])\n{{", decl.rstrip("\n")]
    if v.kind == "quadratic":
        Pn = e.array("V_P", v.P, f"V(x) = x' P x, P ({v.nx} x {v.nx})")
        lines += [f"    {T} s = {e.lit(0.0)};", "    int i, j;", shift.rstrip("\n"),
                  f"    for (i = 0; i < {NX}; ++i) {{", f"        {T} t = {e.lit(0.0)};",
                  f"        for (j = 0; j < {NX}; ++j) t += xs[j] * {Pn}[j * {NX} + i];",
                  "        s += t * xs[i];", "    }", "    return s;"]
        return "\n".join(ln for ln in lines if ln) + "\n}\n"
    width = max(w.shape[0] for w in v.weights)
    lines += [f"    {T} h[2][{width}];", f"    {T} r = {e.lit(0.0)};", "    int i;", shift.rstrip("\n")]
    prev = ""
    for k, (W, b, U) in enumerate(zip(v.weights, v.biases, v.U, strict=True)):
        last = k == len(v.weights) - 1
        Wn = e.array(f"V_W{k}", W, f"ICNN layer {k}: passthrough weight ({W.shape[0]} x {v.nx})"
                     + (", tangent plane folded in" if last else ""))
        bn = e.array(f"V_b{k}", b, f"ICNN layer {k}: bias" + (", g(0) folded in" if last else ""))
        dst = f"h[{k % 2}]"
        lines.append(f"    {p}_affine({W.shape[0]}, {NX}, {Wn}, {bn}, xs, {dst});")
        if U is not None:
            Un = e.array(f"V_U{k}", U, f"ICNN layer {k}: non-negative weight ({U.shape[0]} x {U.shape[1]})")
            lines.append(f"    {p}_accumulate({U.shape[0]}, {U.shape[1]}, {Un}, {prev}, {dst});")
        if not last:
            lines.append(f"    {p}_{act}_all({W.shape[0]}, {dst});")
        prev = dst
    lines += [f"    for (i = 0; i < {NX}; ++i) r += xs[i] * xs[i];"]
    q = ""
    if v.R is not None:
        Rn = e.array("V_R", v.R, f"learned quadratic term ||R x||^2, R ({v.R.shape[0]} x {v.nx})")
        lines += [f"    {T} q = {e.lit(0.0)};", f"    for (i = 0; i < {v.R.shape[0]}; ++i) {{",
                  f"        {T} t = {e.lit(0.0)};", "        int j;",
                  f"        for (j = 0; j < {NX}; ++j) t += {Rn}[i * {NX} + j] * xs[j];",
                  "        q += t * t;", "    }"]
        q = " + q"
    lines += [f"    return {p}_{act_out}({prev}[0]) + {e.lit(v.eps)} * r{q};"]
    return "\n".join(ln for ln in lines if ln) + "\n}\n"


def comment_lines(meta: dict) -> list[str]:
    """Human-readable header comment of an export, from its metadata."""
    def vec(values) -> str:
        return "[" + ", ".join("inf" if v == math.inf else "-inf" if v == -math.inf else f"{v:g}" for v in values) + "]"

    run, st, inp, pol = meta["run"], meta["state"], meta["input"], meta["policy"]
    lines = [
        f"Explicit predictive control policy exported by nldpc {meta['versions']['nldpc']} "
        f"(export format {meta['format_version']}). Generated file: do not edit.",
        f"run: {run['name']} (seed {run['seed']}), {run['run_dir'] or 'not saved'}",
        f"weights sha256: {run['model_sha256'] or 'unknown'}",
        f"arithmetic: {meta['dtype']}; coordinates: {meta['coordinates']}",
        f"state x: NX = {meta['nx']}, names [{', '.join(st['names'])}], units [{', '.join(st['units'])}]",
        f"  box: lower {vec(st['lower'])}, upper {vec(st['upper'])}; equilibrium x_e {vec(st['equilibrium'])}",
        f"input u: NU = {meta['nu']}, names [{', '.join(inp['names'])}], units [{', '.join(inp['units'])}]",
        f"  box: lower {vec(inp['lower'])}, upper {vec(inp['upper'])}; equilibrium u_e {vec(inp['equilibrium'])}",
        f"policy: MLP {' -> '.join(map(str, pol['layers']))} ({pol['activation']}), horizon N = {meta['horizon']} "
        f"(first action returned), saturation {pol['saturation']}, base gain {'yes' if pol['base_gain'] else 'no'}",
    ]
    if meta.get("lyapunov"):
        lines.append(f"Lyapunov function: {meta['lyapunov']['type']} (offset {meta['lyapunov']['offset']})")
    lines += ["functions:"] + [f"  {f};" for f in meta.get("functions", [])]
    return lines


def c_sources(graph: PolicyGraph, *, name: str, dtype: str = "float32", lyapunov: LyapunovGraph | None = None,
              comment: list[str] | None = None) -> CSources:
    """C99 header and source computing the first action (and ``V``) of a policy graph.

    Parameters
    ----------
    graph : PolicyGraph
    name : str, keyword-only
        A C identifier: prefix of the files (``NAME_policy.h/.c``), functions and macros.
    dtype : {"float32", "float64"}, keyword-only
    lyapunov : LyapunovGraph, optional, keyword-only
        Also define ``T NAME_lyapunov(const T x[NAME_NX])``.
    comment : list of str, optional, keyword-only
        Lines of the comment at the top of both files.

    Returns
    -------
    CSources
    """
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"C export name must be a C identifier, got {name!r}")
    e = _Emitter(dtype, name)
    M = name.upper()
    NX, NU = f"{M}_NX", f"{M}_NU"
    tags: dict[Activation, str] = {graph.activation: "act0"}
    if lyapunov is not None and lyapunov.kind == "icnn":
        for a in (lyapunov.activation, lyapunov.out_activation):
            tags.setdefault(a, f"act{len(tags)}")
    pol = _policy_body(e, graph, NX, NU, tags[graph.activation])
    lyap = "" if lyapunov is None else "\n" + _lyapunov_body(
        e, lyapunov, NX, tags.get(lyapunov.activation, ""), tags.get(lyapunov.out_activation, ""))
    acts = {tag: a for a, tag in tags.items()}
    text = "\n".join(comment or [f"{name}: policy exported by nldpc"])
    top = "/*\n" + "\n".join(f" * {ln}".rstrip() for ln in text.replace("*/", "* /").splitlines()) + "\n */\n"
    h_name, c_name = f"{name}_policy.h", f"{name}_policy.c"
    guard = f"{M}_POLICY_H"
    decls = [f"/* First input of the predicted sequence, u = pi(x): x[{NX}] -> u[{NU}]. */",
             f"void {name}_policy(const {e.T} x[{NX}], {e.T} u[{NU}]);"]
    if lyapunov is not None:
        decls += [f"/* Lyapunov function V(x) ({lyapunov.kind}). */", f"{e.T} {name}_lyapunov(const {e.T} x[{NX}]);"]
    header = (f"{top}#ifndef {guard}\n#define {guard}\n\n#define {NX} {graph.nx}\n#define {NU} {graph.nu}\n"
              f"#define {M}_HORIZON {graph.horizon}\n\n#ifdef __cplusplus\nextern \"C\" {{\n#endif\n\n"
              + "\n".join(decls) + "\n\n#ifdef __cplusplus\n}\n#endif\n\n#endif /* " + guard + " */\n")
    source = (f"{top}#include <math.h>\n\n#include \"{h_name}\"\n\n" + "\n".join(e.arrays) + "\n"
              + _helpers(e, acts, pol + lyap) + "\n" + pol + lyap)
    return CSources(h_name, header, c_name, source)
