"""ONNX graph of a policy graph, built node by node from the folded weights.

The graph is written with :mod:`onnx.helper` (no tracing, no ``torch.onnx``, so no
``onnxscript``), opset 17 and IR version 8, float32, with a dynamic batch dimension:
input ``x`` (batch, nx); outputs ``u`` (batch, nu), optionally ``u_sequence``
(batch, N, nu) and ``V`` (batch,). ``onnx`` is imported lazily: it is an optional extra.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from .graph import Activation, LyapunovGraph, PolicyGraph

__all__ = ["OPSET", "IR_VERSION", "require_onnx", "onnx_model", "save", "check_against_torch"]

OPSET = 17
IR_VERSION = 8
_MISSING = "ONNX export requires the optional dependency '{}'; install it with: pip install 'nldpc[export]'"


def require_onnx():
    """Import ``onnx``, or raise an :class:`ImportError` that says how to install it."""
    try:
        import onnx
    except ImportError as exc:
        raise ImportError(_MISSING.format("onnx")) from exc
    return onnx


class _Builder:
    """Accumulates nodes and float32 initializers with unique names."""

    def __init__(self, onnx) -> None:
        self.onnx, self.nodes, self.inits, self.count = onnx, [], [], 0
        self.scalars: dict[float, str] = {}

    def fresh(self, hint: str) -> str:
        self.count += 1
        return f"{hint}_{self.count}"

    def const(self, arr, hint: str, dtype=np.float32) -> str:
        name = self.fresh(hint)
        self.inits.append(self.onnx.numpy_helper.from_array(np.asarray(arr, dtype=dtype), name))
        return name

    def scalar(self, v: float) -> str:
        if v not in self.scalars:
            self.scalars[v] = self.const(np.float32(v), "c")
        return self.scalars[v]

    def op(self, op_type: str, *inputs: str, out: str | None = None, **attrs) -> str:
        name = out or self.fresh(op_type.lower())
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), [name], name=f"n_{name}", **attrs))
        return name

    def dense(self, x: str, W: np.ndarray, b: np.ndarray, hint: str) -> str:
        """``x W' + b`` as one Gemm."""
        return self.op("Gemm", x, self.const(W, f"{hint}_W"), self.const(b, f"{hint}_b"), transB=1)


def _act(g: _Builder, act: Activation, z: str) -> str:
    name, c = act.name, g.scalar
    if name == "relu":
        return g.op("Relu", z)
    if name == "tanh":
        return g.op("Tanh", z)
    if name == "elu":
        return g.op("Elu", z, alpha=act["alpha"])
    if name == "leaky_relu":
        return g.op("LeakyRelu", z, alpha=act["slope"])
    if name == "softplus":  # torch: x where beta x > threshold, else log1p(exp(beta x)) / beta
        beta, thr = act["beta"], act["threshold"]
        zb = z if beta == 1.0 else g.op("Mul", z, c(beta))
        soft = g.op("Softplus", zb)
        soft = soft if beta == 1.0 else g.op("Div", soft, c(beta))
        return g.op("Where", g.op("Greater", zb, c(thr)), z, soft)
    if name == "gelu":
        erf = g.op("Erf", g.op("Mul", z, c(math.sqrt(0.5))))
        return g.op("Mul", g.op("Mul", z, c(0.5)), g.op("Add", erf, c(1.0)))
    if name == "gelu_tanh":
        cube = g.op("Mul", g.op("Mul", g.op("Mul", z, z), z), c(0.044715))
        inner = g.op("Mul", g.op("Add", z, cube), c(math.sqrt(2.0 / math.pi)))
        return g.op("Mul", g.op("Mul", z, c(0.5)), g.op("Add", g.op("Tanh", inner), c(1.0)))
    if name == "smooth_relu":
        d = act["d"]
        zc = g.op("Clip", z, c(0.0), c(d))
        quad = g.op("Div", g.op("Mul", zc, zc), c(2 * d))
        return g.op("Where", g.op("GreaterOrEqual", z, c(d)), g.op("Sub", z, c(d / 2)), quad)
    raise ValueError(f"the ONNX emitter has no code for activation {name!r}")


def _shift(g: _Builder, x: str, x_e: np.ndarray) -> str:
    return g.op("Sub", x, g.const(x_e, "x_e")) if np.any(x_e) else x


def _policy(g: _Builder, pg: PolicyGraph, x: str, *, rows: int) -> str:
    """Saturated raw outputs of the first ``rows`` of the last layer, (batch, rows)."""
    xs = _shift(g, x, pg.x_e)
    h = xs
    for k, (W, b) in enumerate(zip(pg.weights, pg.biases, strict=True)):
        last = k == len(pg.weights) - 1
        h = g.dense(h, W[:rows] if last else W, b[:rows] if last else b, f"layer{k}")
        if not last:
            h = _act(g, pg.activation, h)
    if pg.gain is not None:
        h = g.op("Add", h, g.op("MatMul", xs, g.const(pg.gain[:rows].T, "gain")))
    reps = rows // pg.nu
    if pg.saturation == "clamp":
        lo, hi = g.const(np.tile(pg.u_lower, reps), "u_lower"), g.const(np.tile(pg.u_upper, reps), "u_upper")
        h = g.op("Max", g.op("Min", h, hi), lo)
    elif pg.saturation == "tanh":
        lo, hi = g.const(np.tile(pg.u_lower, reps), "u_lower"), g.const(np.tile(pg.u_upper, reps), "u_upper")
        up = g.op("Mul", hi, g.op("Tanh", g.op("Div", h, hi)))
        down = g.op("Mul", lo, g.op("Tanh", g.op("Div", h, lo)))
        h = g.op("Where", g.op("GreaterOrEqual", h, g.scalar(0.0)), up, down)
    if np.any(pg.u_e):
        h = g.op("Add", h, g.const(np.tile(pg.u_e, reps), "u_e"))
    return h


def _lyapunov(g: _Builder, v: LyapunovGraph, x: str) -> str:
    xs = _shift(g, x, v.x_e)
    if v.kind == "quadratic":
        quad = g.op("Mul", g.op("MatMul", xs, g.const(v.P, "P")), xs)
        return g.op("ReduceSum", quad, g.const(np.array([1]), "axis", np.int64), keepdims=0)
    z = None
    for k, (W, b, U) in enumerate(zip(v.weights, v.biases, v.U, strict=True)):
        pre = g.dense(xs, W, b, f"V{k}")
        if U is not None:
            pre = g.op("Add", pre, g.op("MatMul", z, g.const(U.T, f"V{k}_U")))
        z = pre if k == len(v.weights) - 1 else _act(g, v.activation, pre)
    g_out = g.op("Squeeze", z, g.const(np.array([1]), "axis", np.int64))
    sq = g.op("ReduceSum", g.op("Mul", xs, xs), g.const(np.array([1]), "axis", np.int64), keepdims=0)
    out = g.op("Add", _act(g, v.out_activation, g_out), g.op("Mul", sq, g.scalar(v.eps)))
    if v.R is not None:
        Rx = g.op("MatMul", xs, g.const(v.R.T, "V_R"))
        out = g.op("Add", out, g.op("ReduceSum", g.op("Mul", Rx, Rx), g.const(np.array([1]), "axis", np.int64),
                                    keepdims=0))
    return out


def onnx_model(graph: PolicyGraph, *, lyapunov: LyapunovGraph | None = None, sequence: bool = False,
               doc: str = ""):
    """The ONNX model of a policy graph.

    Parameters
    ----------
    graph : PolicyGraph
    lyapunov : LyapunovGraph, optional, keyword-only
        Adds output ``V`` (batch,).
    sequence : bool, keyword-only
        Adds output ``u_sequence`` (batch, N, nu).
    doc : str, keyword-only
        Graph doc string.

    Returns
    -------
    onnx.ModelProto
        Checked with :func:`onnx.checker.check_model` (with shape inference).
    """
    onnx = require_onnx()
    helper, F = onnx.helper, onnx.TensorProto.FLOAT
    g = _Builder(onnx)
    nu, N = graph.nu, graph.horizon
    outputs = [helper.make_tensor_value_info("u", F, ["batch", nu])]
    if sequence:
        flat = _policy(g, graph, "x", rows=N * nu)
        g.op("Reshape", flat, g.const(np.array([-1, N, nu]), "shape", np.int64), out="u_sequence")
        g.op("Slice", flat, *(g.const(np.array([v]), n, np.int64) for v, n in ((0, "s0"), (nu, "s1"), (1, "ax"))),
             out="u")
        outputs.append(helper.make_tensor_value_info("u_sequence", F, ["batch", N, nu]))
    else:
        g.op("Identity", _policy(g, graph, "x", rows=nu), out="u")
    if lyapunov is not None:
        g.op("Identity", _lyapunov(g, lyapunov, "x"), out="V")
        outputs.append(helper.make_tensor_value_info("V", F, ["batch"]))
    inputs = [helper.make_tensor_value_info("x", F, ["batch", graph.nx])]
    onnx_graph = helper.make_graph(g.nodes, "nldpc_policy", inputs, outputs, initializer=g.inits, doc_string=doc)
    from .. import __version__

    model = helper.make_model(onnx_graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION,
                              producer_name="nldpc", producer_version=__version__)
    onnx.checker.check_model(model, full_check=True)
    return model


def save(model, path: str | Path, *, metadata: dict | None = None) -> None:
    """Write a model, with ``metadata`` as JSON under the ``nldpc`` metadata key."""
    onnx = require_onnx()
    if metadata is not None:
        del model.metadata_props[:]
        onnx.helper.set_model_props(model, {"nldpc": json.dumps(metadata, default=float)})
    from ..run.storage import atomic_write_bytes

    atomic_write_bytes(path, model.SerializeToString())


def check_against_torch(model, run, graph: PolicyGraph, *, count: int = 1000, seed: int = 0) -> dict:
    """Largest difference of onnxruntime from the torch policy on states in the state box.

    States are uniform in the state box where it is finite, else drawn from the run's
    initial-state distribution. Returns ``{"states": 0, ...}`` when onnxruntime is missing.

    Raises
    ------
    RuntimeError
        If the difference exceeds ``1e-4`` relative: the export is wrong.
    """
    try:
        import onnxruntime as ort
    except ImportError:
        return {"states": 0, "max_abs_error": None, "note": _MISSING.format("onnxruntime")}
    gen = torch.Generator().manual_seed(seed)
    box = run.problem.state_set
    lo, hi = box.lower.double(), box.upper.double()
    if torch.isfinite(lo).all() and torch.isfinite(hi).all():
        x = lo + (hi - lo) * torch.rand(count, graph.nx, generator=gen, dtype=torch.float64)
    else:
        x = run.problem.initial_states.sample(count, generator=gen).double()
    dtype = next(run.policy.parameters()).dtype
    with torch.no_grad():
        ref = run.policy.first_action(x.to(dtype)).double().numpy() + graph.u_e
    x_in = (x.numpy() + graph.x_e).astype(np.float32)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run(["u"], {"x": x_in})[0].astype(np.float64)
    err = float(np.max(np.abs(got - ref)))
    scale = max(1.0, float(np.max(np.abs(ref))))
    if not err <= 1e-4 * scale:
        raise RuntimeError(f"ONNX export differs from the torch policy by {err:.3g} (scale {scale:.3g})")
    return {"states": count, "max_abs_error": err, "onnxruntime": ort.__version__}
