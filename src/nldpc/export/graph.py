"""Policies and Lyapunov functions as plain float64 layers with every constant folded in.

The common description that the ONNX, C and TorchScript emitters write from: the input scaling
goes into the first layer, ``pi(0)`` (``zero_at_origin``) into the last bias, ``g(0)`` and the
tangent plane of the ICNN into its output layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..nn.describe import ACTIVATION_NAMES, Activation, UndescribableModuleError

__all__ = ["Activation", "PolicyGraph", "LyapunovGraph", "UnsupportedActivationError", "SUPPORTED_ACTIVATIONS",
           "policy_graph", "lyapunov_graph"]

#: Every activation the emitters write (all that a network description can name).
SUPPORTED_ACTIVATIONS = ACTIVATION_NAMES


class UnsupportedActivationError(ValueError):
    """A network the emitters cannot write exactly (its description refused: an unknown or subclassed
    activation or layer, a hook, an overridden forward method)."""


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
        Linear law added to the last layer (``base_gains``, less the network's tangent at the origin
        with ``base_tangent``).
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
    plane folded in); ``V = s_out(g) + eps ||x||^2 [+ ||R x||^2]``. ``kind = "quadratic"``: ``V = x' P x``.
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
    R : ndarray, shape (r, nx), or None
        The ICNN's learned quadratic term (``quadratic_rank``).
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
    R: np.ndarray | None = None


def _refused(exc: UndescribableModuleError, where: str) -> UnsupportedActivationError:
    return UnsupportedActivationError(f"cannot export the {where}: {exc}")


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
        Naming the part, if the policy's description (:func:`~nldpc.nn.policy.describe_policy`) refuses it.
    """
    from ..nn.policy import describe_policy

    try:
        d = describe_policy(policy)
    except UndescribableModuleError as exc:
        raise _refused(exc, "policy") from None
    act = d.activation or Activation("relu")
    nx, nu, N = d.nx, d.nu, d.horizon
    W = [_np(lin.weight, ()) for lin in d.layers]
    b = [_np(lin.bias, (lin.out_features,)) for lin in d.layers]
    W[0] = W[0] / _np(d.input_scale, ())[None, :]
    if d.zero_at_origin:
        with torch.no_grad():  # net(0) of the description, in float64
            net0 = d.network(torch.zeros(1, nx, dtype=torch.float64))
        b[-1] = b[-1] - net0[0].numpy()
    gain = None if d.base_gains is None else _np(d.base_gains, ()).reshape(N * nu, nx)
    if d.base_tangent:  # J_net(0) / s of the description, in float64, joins the linear law
        from ..nn.policy import origin_tangent

        with torch.no_grad():
            tangent = origin_tangent(d.layers, d.activation, torch.float64).numpy() / _np(d.input_scale, ())[None, :]
        gain = -tangent if gain is None else gain - tangent
    sat = d.saturation
    lo, hi = (None, None) if sat == "none" else (_np(d.u_lower, ()), _np(d.u_upper, ()))
    return PolicyGraph(
        nx=nx, nu=nu, horizon=N, weights=tuple(W), biases=tuple(b), activation=act, gain=gain, saturation=sat,
        u_lower=lo, u_upper=hi, x_e=_vector(x_e, nx, "x_e"), u_e=_vector(u_e, nu, "u_e"),
    )


def lyapunov_graph(lyapunov: torch.nn.Module, *, x_e=None) -> LyapunovGraph:
    """Fold an :class:`~nldpc.ICNNLyapunov` or :class:`~nldpc.QuadraticLyapunov` into a graph.

    The offset ``g(0)`` (and the gradient ``grad g(0)`` for ``offset = "tangent"``) is computed
    once, in float64, from the description (:func:`~nldpc.nn.lyapunov.describe_lyapunov`), and
    folded into the output layer.
    """
    from ..nn.lyapunov import QuadraticDescription, describe_lyapunov

    try:
        d = describe_lyapunov(lyapunov)
    except UndescribableModuleError as exc:
        raise _refused(exc, "Lyapunov function") from None
    nx = d.nx
    shift = _vector(x_e, nx, "x_e")
    if isinstance(d, QuadraticDescription):
        with torch.no_grad():  # P = L L' + eps I formed in float64
            P = _np(d.P(torch.float64), ())
        return LyapunovGraph("quadratic", nx, (), (), (), None, None, 0.0, P, shift)
    W = [_np(lin.weight, ()) for lin in d.W]
    b = [_np(lin.bias, (lin.out_features,)) for lin in d.W]
    with torch.no_grad():
        U = [None] + [_np(d.U(i, torch.float64), ()) for i in range(len(d.W) - 1)]
    zero = torch.zeros(1, nx, dtype=torch.float64, requires_grad=True)
    with torch.enable_grad():
        g0 = d.g(zero)
        (grad0,) = torch.autograd.grad(g0.sum(), zero)
    b[-1] = b[-1] - g0.detach().numpy()
    if d.offset == "tangent":
        W[-1] = W[-1] - grad0.numpy()
    R = None if d.R is None else _np(d.R, ())
    return LyapunovGraph("icnn", nx, tuple(W), tuple(b), tuple(U), d.activation, d.out_activation, d.eps, None,
                         shift, R)
