"""Policies and Lyapunov functions as plain float64 layers with every constant folded in.

The common description that the ONNX, C and TorchScript emitters write from: the input scaling
goes into the first layer, ``pi(0)`` (``zero_at_origin``) into the last bias, ``g(0)`` and the
tangent plane of the ICNN into its output layer.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Activation", "PolicyGraph", "LyapunovGraph", "UnsupportedActivationError", "SUPPORTED_ACTIVATIONS",
           "policy_graph", "lyapunov_graph"]

SUPPORTED_ACTIVATIONS = ("relu", "tanh", "elu", "gelu", "gelu_tanh", "softplus", "leaky_relu", "smooth_relu")


class UnsupportedActivationError(ValueError):
    """A network uses an activation that the C and ONNX emitters cannot write."""


@dataclass(frozen=True)
class Activation:
    """An elementwise activation by name with its numeric parameters.

    Attributes
    ----------
    name : str
        One of :data:`SUPPORTED_ACTIVATIONS`.
    params : tuple of (str, float)
        E.g. ``(("alpha", 1.0),)`` for ELU.
    """

    name: str
    params: tuple[tuple[str, float], ...] = ()

    def __getitem__(self, key: str) -> float:
        return dict(self.params)[key]


def _activation(module: torch.nn.Module, *, label: str | None, where: str) -> Activation:
    from ..nn.activations import SmoothReLU

    # Exact types: a subclass may compute something else under the same name.
    kind = type(module)
    if kind is torch.nn.ReLU:
        return Activation("relu")
    if kind is torch.nn.Tanh:
        return Activation("tanh")
    if kind is torch.nn.ELU:
        return Activation("elu", (("alpha", float(module.alpha)),))
    if kind is torch.nn.GELU:
        return Activation("gelu" if module.approximate == "none" else "gelu_tanh")
    if kind is torch.nn.Softplus:
        return Activation("softplus", (("beta", float(module.beta)), ("threshold", float(module.threshold))))
    if kind is torch.nn.LeakyReLU:
        return Activation("leaky_relu", (("slope", float(module.negative_slope)),))
    if kind is SmoothReLU:
        return Activation("smooth_relu", (("d", float(module.d)),))
    name = label or kind.__name__
    raise UnsupportedActivationError(
        f"cannot export the {where}: its activation {name!r} ({kind.__module__}.{kind.__qualname__}) is not "
        f"supported by the C and ONNX emitters; supported: {', '.join(SUPPORTED_ACTIVATIONS)}"
    )


def _np(t: torch.Tensor | None, shape: tuple[int, ...]) -> np.ndarray:
    return np.zeros(shape) if t is None else t.detach().to(torch.float64).cpu().numpy().copy()


def _vector(value, n: int, what: str) -> np.ndarray:
    arr = np.zeros(n) if value is None else np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1 and n != 1:
        arr = np.full(n, arr.item())
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise ValueError(f"{what}: expected {n} finite numbers, got {np.asarray(value).tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class PolicyGraph:
    """A policy as float64 arrays, constants folded (see the module docstring).

    Attributes
    ----------
    nx, nu, horizon : int
    weights : tuple of ndarray, each (n_out, n_in)
        Dense layers; the last has ``N * nu`` rows, input ``k`` at rows ``k*nu .. (k+1)*nu``.
    biases : tuple of ndarray, each (n_out,)
    activation : Activation
        Applied after every layer but the last.
    gain : ndarray, shape (N * nu, nx), or None
        Linear law added to the last layer (``base_gains``).
    saturation : {"none", "clamp", "tanh"}
    u_lower, u_upper : ndarray, shape (nu,), or None
    x_e : ndarray, shape (nx,)
        Subtracted from the input.
    u_e : ndarray, shape (nu,)
        Added to the output (after the saturation).
    """

    nx: int
    nu: int
    horizon: int
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: Activation
    gain: np.ndarray | None
    saturation: str
    u_lower: np.ndarray | None
    u_upper: np.ndarray | None
    x_e: np.ndarray
    u_e: np.ndarray

    @property
    def sizes(self) -> list[int]:
        """Layer widths from input to output, e.g. ``[2, 20, 20, 10]``."""
        return [self.nx] + [w.shape[0] for w in self.weights]


@dataclass(frozen=True, eq=False)
class LyapunovGraph:
    """A Lyapunov function as float64 arrays.

    ``kind = "icnn"``: ``z_1 = s(W_0 x + b_0)``, ``z_{i+1} = s(U_i z_i + W_i x + b_i)``, the last
    layer without ``s``, already centred (``g(0)`` and, for ``offset = "tangent"``, the tangent
    plane folded in); ``V = s_out(g) + eps ||x||^2``. ``kind = "quadratic"``: ``V = x' P x``.
    ``x`` is ``x_phys - x_e`` in both.

    Attributes
    ----------
    kind : {"icnn", "quadratic"}
    nx : int
    weights, biases : tuple of ndarray
        ``W_i`` (n_out, nx) and ``b_i`` (n_out,) of each ICNN layer.
    U : tuple of (ndarray or None)
        ``U_i`` (n_out, n_prev), ``None`` for the first layer.
    activation, out_activation : Activation or None
        ``s`` and ``s_out``.
    eps : float
    P : ndarray, shape (nx, nx), or None
    x_e : ndarray, shape (nx,)
    """

    kind: str
    nx: int
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    U: tuple[np.ndarray | None, ...]
    activation: Activation | None
    out_activation: Activation | None
    eps: float
    P: np.ndarray | None
    x_e: np.ndarray


def policy_graph(policy: torch.nn.Module, *, x_e=None, u_e=None) -> PolicyGraph:
    """Fold an :class:`~nldpc.MLPPolicy` into a :class:`PolicyGraph`.

    Parameters
    ----------
    policy : MLPPolicy
    x_e : array_like, shape (nx,), optional, keyword-only
        Equilibrium state subtracted from the input (default zeros).
    u_e : array_like, shape (nu,), optional, keyword-only
        Equilibrium input added to the output (default zeros).

    Raises
    ------
    UnsupportedActivationError
        Naming the activation, if the emitters cannot write it.
    """
    mods = list(policy.net)
    linears, acts = mods[0::2], mods[1::2]
    if not all(type(m) is torch.nn.Linear for m in linears) or len(linears) != len(acts) + 1:
        raise ValueError("policy.net: expected alternating Linear and activation layers ending in Linear")
    label = getattr(policy, "activation_name", None)
    found = [_activation(a, label=label, where="policy") for a in acts]
    if any(a != found[0] for a in found):
        raise ValueError(f"policy.net: every hidden layer must use the same activation, got {found}")
    act = found[0] if found else Activation("relu")
    nx, nu, N = policy.nx, policy.nu, policy.horizon
    W = [_np(m.weight, ()) for m in linears]
    b = [_np(m.bias, (m.out_features,)) for m in linears]
    W[0] = W[0] / _np(policy.input_scale, ())[None, :]
    if policy.zero_at_origin:
        with torch.no_grad():
            net0 = copy.deepcopy(policy.net).to(torch.float64)(torch.zeros(1, nx, dtype=torch.float64))
        b[-1] = b[-1] - net0[0].numpy()
    gain = None if policy.base_gains is None else _np(policy.base_gains, ()).reshape(N * nu, nx)
    sat = policy.saturation
    lo, hi = (None, None) if sat == "none" else (_np(policy.u_lower, ()), _np(policy.u_upper, ()))
    return PolicyGraph(
        nx=nx, nu=nu, horizon=N, weights=tuple(W), biases=tuple(b), activation=act, gain=gain, saturation=sat,
        u_lower=lo, u_upper=hi, x_e=_vector(x_e, nx, "x_e"), u_e=_vector(u_e, nu, "u_e"),
    )


def lyapunov_graph(lyapunov: torch.nn.Module, *, x_e=None) -> LyapunovGraph:
    """Fold an :class:`~nldpc.ICNNLyapunov` or :class:`~nldpc.QuadraticLyapunov` into a graph.

    The offset ``g(0)`` (and the gradient ``grad g(0)`` for ``offset = "tangent"``) is computed
    once, in float64, and folded into the output layer.
    """
    from ..nn.lyapunov import ICNNLyapunov, QuadraticLyapunov

    nx = lyapunov.nx
    shift = _vector(x_e, nx, "x_e")
    if isinstance(lyapunov, QuadraticLyapunov):
        with torch.no_grad():  # P = L L' + eps I formed in float64
            P = _np(copy.deepcopy(lyapunov).to(torch.float64).P, ())
        return LyapunovGraph("quadratic", nx, (), (), (), None, None, 0.0, P, shift)
    if not isinstance(lyapunov, ICNNLyapunov):
        raise TypeError(f"cannot export a Lyapunov function of type {type(lyapunov).__name__}")
    m = copy.deepcopy(lyapunov).to(torch.float64)
    act = _activation(m.act, label=m.activation_name, where="Lyapunov function")
    # s_out: ReLU or ReHU in current models; older ones applied ``act`` outside as well.
    act_out = _activation(getattr(m, "act_out", m.act), label=None, where="Lyapunov function (outer)")
    W = [_np(lin.weight, ()) for lin in m.W]
    b = [_np(lin.bias, ()) for lin in m.W]
    with torch.no_grad():
        U = [None] + [_np(m.U(i), ()) for i in range(len(m.W) - 1)]
    zero = torch.zeros(1, nx, dtype=torch.float64, requires_grad=True)
    with torch.enable_grad():
        g0 = m.g(zero)
        (grad0,) = torch.autograd.grad(g0.sum(), zero)
    b[-1] = b[-1] - g0.detach().numpy()
    if m.offset == "tangent":
        W[-1] = W[-1] - grad0.numpy()
    return LyapunovGraph("icnn", nx, tuple(W), tuple(b), tuple(U), act, act_out, float(m.eps), None, shift)
