"""A folded policy graph as a small torch module, and as a frozen TorchScript file.

The training-time :class:`~nldpc.MLPPolicy` evaluates the whole ``N``-step sequence, ``pi(0)``
in the same batch, the LQR base law and the saturation as separate tensor operations; for one
state per call the per-operation overhead of eager torch dominates. :func:`policy_module`
rebuilds the deployed controller from the folded :class:`~nldpc.export.PolicyGraph` (first
input only, constants folded, weights pre-transposed): ``L + 2`` matrix products and the
activations. :func:`scripted` freezes it with TorchScript, which removes Python from the call
and can be loaded from C++ (``torch::jit::load``) without nldpc.
"""

from __future__ import annotations

import numpy as np
import torch

from .graph import UnsupportedActivationError

__all__ = ["FoldedPolicy", "policy_module", "scripted"]

_ACTS = ("relu", "tanh", "elu", "gelu", "gelu_tanh", "softplus", "leaky_relu")


class _Dense(torch.nn.Module):
    def __init__(self, W: np.ndarray, b: np.ndarray, dtype: torch.dtype) -> None:
        super().__init__()
        self.register_buffer("WT", torch.as_tensor(np.ascontiguousarray(W.T), dtype=dtype))
        self.register_buffer("b", torch.as_tensor(b, dtype=dtype))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.b, h, self.WT)


class FoldedPolicy(torch.nn.Module):
    """``u = u_e + sat(W_L s(... s(W_1 (x - x_e) + b_1) ...) + b_L + G (x - x_e))[0]``.

    Parameters
    ----------
    graph : PolicyGraph
    dtype : torch.dtype, keyword-only

    Notes
    -----
    ``forward(x)`` takes ``x`` of shape ``(batch, nx)`` and returns ``u``, ``(batch, nu)``,
    the first input of the sequence only.
    """

    def __init__(self, graph, *, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        act = graph.activation
        if act.name not in _ACTS:
            raise UnsupportedActivationError(
                f"TorchScript export: activation {act.name!r} not supported; supported: {', '.join(_ACTS)}")
        params = dict(act.params)
        self.act = act.name
        self.slope = float(params.get("slope", 0.01))
        self.alpha = float(params.get("alpha", 1.0))
        self.beta = float(params.get("beta", 1.0))
        self.threshold = float(params.get("threshold", 20.0))
        nu = graph.nu
        self.hidden = torch.nn.ModuleList(
            [_Dense(W, b, dtype) for W, b in zip(graph.weights[:-1], graph.biases[:-1], strict=True)])
        self.out = _Dense(graph.weights[-1][:nu], graph.biases[-1][:nu], dtype)
        gain = np.zeros((nu, graph.nx)) if graph.gain is None else graph.gain[:nu]
        self.register_buffer("GT", torch.as_tensor(np.ascontiguousarray(gain.T), dtype=dtype))
        self.register_buffer("x_e", torch.as_tensor(graph.x_e, dtype=dtype))
        self.register_buffer("u_e", torch.as_tensor(graph.u_e, dtype=dtype))
        # Zero shifts are skipped: every dispatched op costs ~1.5 us at one state per call.
        self.shift_in = bool(np.any(graph.x_e != 0))
        self.shift_out = bool(np.any(graph.u_e != 0))
        self.saturation = graph.saturation
        lo = graph.u_lower if graph.u_lower is not None else np.full(nu, -np.inf)
        hi = graph.u_upper if graph.u_upper is not None else np.full(nu, np.inf)
        self.register_buffer("lo", torch.as_tensor(lo, dtype=dtype))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=dtype))

    def _act(self, z: torch.Tensor) -> torch.Tensor:
        if self.act == "relu":
            return torch.relu(z)
        if self.act == "tanh":
            return torch.tanh(z)
        if self.act == "softplus":
            return torch.nn.functional.softplus(z, self.beta, self.threshold)
        if self.act == "leaky_relu":
            return torch.nn.functional.leaky_relu(z, self.slope)
        if self.act == "elu":
            return torch.nn.functional.elu(z, self.alpha)
        if self.act == "gelu":
            return torch.nn.functional.gelu(z)
        return torch.nn.functional.gelu(z, approximate="tanh")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x - self.x_e if self.shift_in else x
        h = y
        for layer in self.hidden:
            h = self._act(layer(h))
        v = torch.addmm(self.out(h), y, self.GT)
        if self.saturation == "clamp":
            v = torch.clamp(v, self.lo, self.hi)
        elif self.saturation == "tanh":
            v = torch.where(v >= 0, self.hi * torch.tanh(v / self.hi), self.lo * torch.tanh(v / self.lo))
        return v + self.u_e if self.shift_out else v


def policy_module(graph, *, dtype: torch.dtype = torch.float32) -> FoldedPolicy:
    """The deployed controller of a folded graph as an eager torch module (see :class:`FoldedPolicy`)."""
    return FoldedPolicy(graph, dtype=dtype).eval()


def scripted(module: FoldedPolicy) -> torch.jit.ScriptModule:
    """Frozen TorchScript of :func:`policy_module` (weights folded into the graph as constants)."""
    return torch.jit.freeze(torch.jit.script(module.eval()))
