"""A folded policy (and ``V``) as a ``casadi.Function``, serialized with ``Function.save``.

Built from the :class:`~nldpc.export.PolicyGraph` / :class:`~nldpc.export.LyapunovGraph` only,
as SX expressions in float64, so the function can be called numerically (``DM``), inlined into
an SX or MX optimal control problem (do-mpc, acados, rockit, ``casadi.Opti``) and differentiated.
Every activation is written with torch's exact formula, branches included (softplus returns
``z`` above its threshold, as torch does); one the emitter has no formula for, or one with a
parameter it does not know, is refused with :class:`~nldpc.export.UnsupportedActivationError`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .graph import UnsupportedActivationError

if TYPE_CHECKING:
    from .graph import Activation, LyapunovGraph, PolicyGraph

__all__ = ["require_casadi", "policy_function", "lyapunov_function", "evaluate", "CASADI_ACTIVATIONS"]

# name -> the parameters its formula uses (any other parameter is refused, never ignored)
CASADI_ACTIVATIONS: dict[str, frozenset[str]] = {
    "relu": frozenset(), "tanh": frozenset(), "elu": frozenset({"alpha"}), "gelu": frozenset(),
    "gelu_tanh": frozenset(), "softplus": frozenset({"beta", "threshold"}), "leaky_relu": frozenset({"slope"}),
    "smooth_relu": frozenset({"d"}),
}


def require_casadi():
    """The ``casadi`` module, or an ImportError that says how to install it."""
    try:
        import casadi
    except ImportError as exc:
        raise ImportError(
            "CasADi export needs the optional dependency 'casadi': pip install 'nldpc[casadi]'") from exc
    return casadi


def _activation(ca, act: Activation, z):
    """``s(z)`` elementwise on an SX column, the formula torch evaluates."""
    name, params = act.name, dict(act.params)
    if name not in CASADI_ACTIVATIONS or set(params) != CASADI_ACTIVATIONS[name]:
        raise UnsupportedActivationError(
            f"CasADi export: activation {name!r} with parameters {sorted(params)} has no exact CasADi formula; "
            f"supported: " + ", ".join(f"{k}({', '.join(sorted(v))})" for k, v in CASADI_ACTIVATIONS.items()))
    if name == "relu":
        return ca.fmax(z, 0.0)
    if name == "tanh":
        return ca.tanh(z)
    if name == "elu":
        return ca.if_else(z > 0, z, params["alpha"] * ca.expm1(z))
    if name == "leaky_relu":
        return ca.if_else(z > 0, z, params["slope"] * z)
    if name == "softplus":  # torch: beta * z > threshold -> z, else log1p(exp(beta z)) / beta
        beta, thr = params["beta"], params["threshold"]
        return ca.if_else(beta * z > thr, z, ca.log1p(ca.exp(beta * z)) / beta)
    if name == "gelu":
        return 0.5 * z * (1.0 + ca.erf(z * math.sqrt(0.5)))
    if name == "gelu_tanh":
        return 0.5 * z * (1.0 + ca.tanh(math.sqrt(2.0 / math.pi) * (z + 0.044715 * z * z * z)))
    d = params["d"]  # smooth_relu, as nldpc.nn.activations.SmoothReLU
    zc = ca.fmin(ca.fmax(z, 0.0), d)
    return ca.if_else(z >= d, z - d / 2, zc * zc / (2 * d))


def _dm(ca, a: np.ndarray):
    arr = np.asarray(a, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError("cannot write non-finite weights into a CasADi function (diverged weights?)")
    return ca.DM(arr)


def policy_function(graph: PolicyGraph, *, name: str = "policy"):
    """``casadi.Function`` ``name: x (nx, 1) -> u (nu, 1)``, the first input of the sequence.

    ``u = u_e + sat(W_L s(... s(W_1 (x - x_e) + b_1) ...) + b_L + G (x - x_e))[:nu]``.
    A batch of states as columns: ``f.map(n)(X)`` with ``X`` of shape (nx, n).

    Raises
    ------
    ImportError
        If ``casadi`` is not installed.
    UnsupportedActivationError
    """
    ca = require_casadi()
    nu = graph.nu
    x = ca.SX.sym("x", graph.nx)
    y = x - _dm(ca, graph.x_e) if np.any(graph.x_e) else x
    h = y
    for W, b in zip(graph.weights[:-1], graph.biases[:-1], strict=True):
        h = _activation(ca, graph.activation, ca.mtimes(_dm(ca, W), h) + _dm(ca, b))
    v = ca.mtimes(_dm(ca, graph.weights[-1][:nu]), h) + _dm(ca, graph.biases[-1][:nu])
    if graph.gain is not None:
        v = v + ca.mtimes(_dm(ca, graph.gain[:nu]), y)
    if graph.saturation == "clamp":
        v = ca.fmin(ca.fmax(v, _dm(ca, graph.u_lower)), _dm(ca, graph.u_upper))
    elif graph.saturation == "tanh":  # scaled separately on each side: sat(0) = 0, sat'(0) = 1
        hi, lo = _dm(ca, graph.u_upper), _dm(ca, graph.u_lower)
        v = ca.if_else(v >= 0, hi * ca.tanh(v / hi), lo * ca.tanh(v / lo))
    elif graph.saturation != "none":
        raise ValueError(f"CasADi export: unknown saturation {graph.saturation!r}")
    u = v + _dm(ca, graph.u_e) if np.any(graph.u_e) else v
    return ca.Function(name, [x], [u], ["x"], ["u"])


def lyapunov_function(graph: LyapunovGraph, *, name: str = "lyapunov"):
    """``casadi.Function`` ``name: x (nx, 1) -> V (1, 1)`` of an ICNN or quadratic Lyapunov graph.

    Raises
    ------
    ImportError
    UnsupportedActivationError
    """
    ca = require_casadi()
    x = ca.SX.sym("x", graph.nx)
    y = x - _dm(ca, graph.x_e) if np.any(graph.x_e) else x
    if graph.kind == "quadratic":
        V = ca.mtimes([y.T, _dm(ca, graph.P), y])
    elif graph.kind == "icnn":
        z = None
        last = len(graph.weights) - 1
        for k, (W, b, U) in enumerate(zip(graph.weights, graph.biases, graph.U, strict=True)):
            pre = ca.mtimes(_dm(ca, W), y) + _dm(ca, b)
            if U is not None:
                pre = pre + ca.mtimes(_dm(ca, U), z)
            z = pre if k == last else _activation(ca, graph.activation, pre)
        V = _activation(ca, graph.out_activation, z[0]) + graph.eps * ca.dot(y, y)
        if graph.R is not None:
            Ry = ca.mtimes(_dm(ca, graph.R), y)
            V = V + ca.dot(Ry, Ry)
    else:
        raise ValueError(f"CasADi export: unknown Lyapunov graph kind {graph.kind!r}")
    return ca.Function(name, [x], [V], ["x"], ["V"])


def evaluate(function, x: np.ndarray) -> np.ndarray:
    """Evaluate a one-state CasADi function on a batch: ``x`` (n, nx) -> (n, n_out), float64."""
    X = np.ascontiguousarray(np.asarray(x, dtype=np.float64).T)
    return np.asarray(function.map(X.shape[1])(X)).T
