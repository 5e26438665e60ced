"""Lyapunov function candidates ``V: (batch, nx) -> (batch,)``.

:class:`ICNNLyapunov` is the positive-definite input-convex construction of Kolter &
Manek (2019) used by the paper (eq. ICNN)::

    z_1 = s(W_0 x + b_0),  z_{i+1} = s(U_i z_i + W_i x + b_i),  g(x) = U_k z_k + W_k x + b_k
    V(x) = s_out(g(x) - g(0)) + eps ||x||^2 [+ ||R x||^2],   U_i >= 0 elementwise

With ``s`` convex and non-decreasing, ``g`` is convex; ``V(0) = 0``, ``V(x) >= eps ||x||^2 > 0``
for ``x != 0`` and ``V`` is convex. The optional learned quadratic ``||R x||^2`` (``quadratic_rank``)
makes the family ``x' (eps I + R'R) x + ICNN part`` of Yang et al. (ICML 2024).
:class:`QuadraticLyapunov` is ``x' P x``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .activations import CONVEX_MONOTONE, SmoothReLU, activation
from .describe import (
    MODULE_CALL,
    Activation,
    Dense,
    UndescribableModuleError,
    apply_activation,
    check_hook_free,
    check_stock_methods,
    dense,
    describe_activation,
    describe_dense,
)
from .fused_relu import relu_network, stack_layers

__all__ = ["ICNNLyapunov", "QuadraticLyapunov", "ICNNDescription", "QuadraticDescription", "describe_lyapunov"]


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))


def top_factor(P, nx: int, rank: int) -> torch.Tensor:
    """``sqrt(L_r) Q_r'`` of the ``rank`` largest eigenpairs of a symmetric PSD ``P (nx, nx)``."""
    P = np.asarray(P, dtype=float)
    if P.shape != (nx, nx) or not np.all(np.isfinite(P)) or not np.allclose(P, P.T, rtol=1e-9, atol=0.0):
        raise ValueError(f"lyapunov.quadratic_init: expected a finite symmetric ({nx}, {nx}) matrix, got shape "
                         f"{P.shape}")
    lam, Q = np.linalg.eigh(0.5 * (P + P.T))
    if lam.min() < -1e-12 * max(1.0, abs(lam).max()):
        raise ValueError(f"lyapunov.quadratic_init: expected a positive semidefinite matrix, eigenvalues "
                         f"{lam.tolist()}")
    top = np.argsort(lam)[::-1][:rank]
    return torch.as_tensor(np.sqrt(lam[top].clip(min=0.0))[:, None] * Q[:, top].T)


class ICNNLyapunov(torch.nn.Module):
    """Positive-definite convex Lyapunov candidate from an input-convex network.

    Parameters
    ----------
    nx : int
        State dimension.
    layers : int, keyword-only
        Number of hidden layers ``k``.
    width : int, keyword-only
        Units per hidden layer.
    activation_name : {"relu", "smooth_relu", "softplus", "leaky_relu"}, keyword-only
        Hidden activation ``s`` (convex, non-decreasing). The outer ``s_out`` is the smoothed
        ReLU for ``"smooth_relu"`` and ReLU otherwise (it must vanish at 0 and be >= 0).
    eps : float, keyword-only
        Weight of the quadratic term; ``> 0``.
    smooth_d : float, keyword-only
        Width ``d`` of the smoothed ReLU when ``activation_name='smooth_relu'``.
    offset : {"value", "tangent"}, keyword-only
        ``"value"`` is the paper's ``g(x) - g(0)``. ``"tangent"`` subtracts the tangent plane
        at the origin as well, ``g(x) - g(0) - grad g(0)' x``: still convex, and ``>= 0`` by
        convexity, so the origin is the minimum of the learned part too; without it, ``V``
        near the origin is ``eps ||x||^2`` on a half-space and the decrease fails there.
    init_scale : array_like, shape (nx,), optional, keyword-only
        Typical size of each state: the weights of ``x`` in every layer are drawn for inputs of
        that size (divided by it), so that the units' kinks start inside the region the states
        live in instead of at ``|x| ~ 1``. Initialisation only; the function class, and what
        the verifier and the exporters read, are unchanged. Without it, on a problem whose
        states are small (the maglev gap, ``|x_1| <= 0.003``, ``|x_2| <= 0.05``) 3 % of the
        first layer's kinks cross the region (72 % with it): the network is nearly one affine
        piece there, and the trained ``V`` was of the order of ``eps ||x||^2`` where its
        decrease failed (``benchmarks/RESULTS.md``, "Problem suite").
    quadratic_rank : int, keyword-only
        Rows ``r <= nx`` of a learned matrix ``R (r, nx)`` adding ``||R x||^2`` to ``V`` (0: none). With
        ReLU hidden units and the tangent offset the ICNN part vanishes on the linear piece
        around the origin, so ``V = eps ||x||^2`` there whatever its weights and decreases only
        where the closed loop contracts the Euclidean norm; ``R`` gives ``V`` a learned local
        form ``eps I + R'R`` that the local Lyapunov term (``objective.Q_local``) shapes into a
        Lyapunov matrix of the linearized loop. ``R`` starts at ``[I 0] / init_scale``
        (``||R x||^2 ~ 1`` at the region's edge, as the ICNN part), or from ``quadratic_init``.
    quadratic_init : array_like, shape (nx, nx), optional, keyword-only
        Symmetric positive semidefinite ``P``: ``R`` starts at ``sqrt(L_r) Q_r'`` of its ``r``
        largest eigenpairs (``R'R = P`` for ``r = nx``), e.g. the LQR's cost-to-go, which a policy
        near the LQR law decreases; with ``[I 0] / init_scale`` instead, the joint phase's
        decrease penalty pushed the PVTOL policy to contract a scaled Euclidean norm (cost 1.098 of
        the optimum, against 1.014). Initialisation only.

    Notes
    -----
    ``U_i`` are stored unconstrained and mapped through softplus, so they are positive
    for every parameter value (no projection step needed after optimizer updates).
    """

    def __init__(
        self,
        nx: int,
        *,
        layers: int = 8,
        width: int = 40,
        activation_name: str = "relu",
        eps: float = 1e-3,
        smooth_d: float = 0.1,
        offset: str = "value",
        init_scale: Sequence[float] | torch.Tensor | None = None,
        quadratic_rank: int = 0,
        quadratic_init: Sequence[Sequence[float]] | np.ndarray | torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if isinstance(quadratic_rank, bool) or not isinstance(quadratic_rank, int) or not 0 <= quadratic_rank <= nx:
            raise ValueError(f"lyapunov.quadratic_rank: expected an integer in [0, nx = {nx}], got {quadratic_rank!r}")
        if offset not in ("value", "tangent"):
            raise ValueError(f"lyapunov.offset: expected 'value' or 'tangent', got {offset!r}")
        self.offset = offset
        if activation_name not in CONVEX_MONOTONE:
            raise ValueError(
                f"lyapunov.activation: an ICNN needs a convex non-decreasing activation "
                f"({', '.join(CONVEX_MONOTONE)}), got {activation_name!r}"
            )
        if not eps > 0:
            raise ValueError(f"lyapunov.eps: expected a number > 0, got {eps}")
        if layers < 1 or width < 1:
            raise ValueError(f"lyapunov: layers and width must be >= 1, got {layers}, {width}")
        self.nx, self.eps, self.activation_name = int(nx), float(eps), activation_name
        self.act = SmoothReLU(smooth_d) if activation_name == "smooth_relu" else activation(activation_name)
        # The outer s_out must be >= 0 with s_out(0) = 0 (Kolter & Manek): ReHU or ReLU.
        self.act_out = SmoothReLU(smooth_d) if activation_name == "smooth_relu" else torch.nn.ReLU()
        sizes = [int(width)] * int(layers) + [1]
        # W_i x + b_i for every layer, including the output layer.
        self.W = torch.nn.ModuleList([torch.nn.Linear(self.nx, s) for s in sizes])
        # Raw parameters of U_i (i = 1..k), z_i -> z_{i+1}; U_i = softplus(raw) > 0.
        self.U_raw = torch.nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            # Mean of U_i about 1/a keeps activations of order one through depth.
            init = torch.rand(b, a) * (2.0 / a) + 1e-4
            self.U_raw.append(torch.nn.Parameter(_inverse_softplus(init)))
        for lin in self.W:
            bound = 1.0 / math.sqrt(self.nx)
            torch.nn.init.uniform_(lin.weight, -bound, bound)
            torch.nn.init.uniform_(lin.bias, -bound, bound)
        scale = torch.ones(self.nx)
        if init_scale is not None:  # initialisation only: the weights are what they are afterwards
            scale = torch.as_tensor(np.asarray(init_scale, float))
            if scale.shape != (self.nx,) or not bool(torch.isfinite(scale).all() and (scale > 0).all()):
                raise ValueError(f"lyapunov.init_scale: expected {self.nx} finite positive numbers, got "
                                 f"{np.asarray(init_scale).tolist()!r}")
            with torch.no_grad():
                for lin in self.W:
                    lin.weight.div_(scale.to(lin.weight)[None, :])
        self.register_parameter("R", None)
        if quadratic_rank > 0:
            # Not zero: R = 0 is a stationary point of ||R x||^2 (its gradient 2 R x x' vanishes).
            R0 = torch.eye(int(quadratic_rank), self.nx) / scale.to(torch.get_default_dtype())[None, :]
            if quadratic_init is not None:
                R0 = top_factor(quadratic_init, self.nx, int(quadratic_rank)).to(R0.dtype)
            self.R = torch.nn.Parameter(R0)
        elif quadratic_init is not None:
            raise ValueError("lyapunov.quadratic_init: needs quadratic_rank >= 1 (there is no R to start)")

    def U(self, i: int) -> torch.Tensor:
        """Non-negative weight ``U_{i+1}`` from hidden layer ``i`` to ``i+1``."""
        return F.softplus(self.U_raw[i])

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Convex scalar function ``g(x)``, shape ``(batch,)``."""
        try:  # the same reader as the verifier and the exporter: fused only what it describes exactly
            d = _describe_layers(self)
        except UndescribableModuleError:
            return self.g_layers(x)
        if d.activation.name != "relu":
            return self.g_layers(x)
        # The training hot path: one fused product per layer (same function and gradients).
        U = [d.U(i) for i in range(len(d.U_raw))]
        flat = x.reshape(-1, self.nx)
        A = stack_layers([w.weight for w in d.W], [w.bias for w in d.W], U)
        return relu_network(flat, A, input_convex=True)[:, 0].reshape(x.shape[:-1])

    def g_layers(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x)`` layer by layer with autograd ops, for any activation; shape ``(batch,)``."""
        z = self.act(self.W[0](x))
        for i in range(1, len(self.W)):
            pre = self.W[i](x) + z @ self.U(i - 1).T
            z = pre if i == len(self.W) - 1 else self.act(pre)
        return z[..., 0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``V(x)``.

        Parameters
        ----------
        x : Tensor, shape (batch, nx)

        Returns
        -------
        Tensor, shape (batch,)
        """
        v = self.act_out(self.centered(x)) + self.eps * (x * x).sum(-1)
        if self.R is not None:
            Rx = x @ self.R.T
            v = v + (Rx * Rx).sum(-1)
        return v

    def centered(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x) - g(0)`` (or minus the tangent plane too), shape ``(batch,)``."""
        zero = x.new_zeros((1, x.shape[-1]))  # (not x[:1]: an empty batch has no row)
        if self.offset == "value":
            # g(0) rides along in the same batch: one pass through the network, not two.
            both = self.g(torch.cat([x, zero]))
            return both[:-1] - both[-1]
        outer = torch.is_grad_enabled()
        with torch.enable_grad():
            zero.requires_grad_(True)
            g0 = self.g(zero)
            (grad0,) = torch.autograd.grad(g0.sum(), zero, create_graph=outer)
        if not outer:
            g0, grad0 = g0.detach(), grad0.detach()
        return self.g(x) - g0 - x @ grad0[0]


class QuadraticLyapunov(torch.nn.Module):
    """Quadratic candidate ``V(x) = x' P x``.

    Parameters
    ----------
    nx : int
    P : array_like, shape (nx, nx), optional, keyword-only
        Fixed positive-definite matrix (e.g. from the DARE). If omitted, ``P = L L' + eps I``
        is learned with ``L`` initialised to the identity.
    eps : float, keyword-only
        Floor on the eigenvalues of a learned ``P``.
    """

    def __init__(self, nx: int, *, P=None, eps: float = 1e-3) -> None:
        super().__init__()
        self.nx, self.eps = int(nx), float(eps)
        if P is not None:
            P_t = torch.as_tensor(np.asarray(P, dtype=float), dtype=torch.get_default_dtype())
            if tuple(P_t.shape) != (self.nx, self.nx):
                raise ValueError(f"lyapunov.P: expected shape ({nx}, {nx}), got {tuple(P_t.shape)}")
            P_t = 0.5 * (P_t + P_t.T)
            if torch.linalg.eigvalsh(P_t.double()).min() <= 0:
                raise ValueError("lyapunov.P: must be symmetric positive definite")
            self.register_buffer("P_fixed", P_t)
            self.L = None
        else:
            self.P_fixed = None
            self.L = torch.nn.Parameter(torch.eye(self.nx))

    @property
    def P(self) -> torch.Tensor:
        """The matrix ``P``, shape ``(nx, nx)``."""
        if self.P_fixed is not None:
            return self.P_fixed
        return self.L @ self.L.T + self.eps * torch.eye(self.nx, dtype=self.L.dtype, device=self.L.device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``V(x) = x' P x``, shape ``(batch,)`` for ``x`` of shape ``(batch, nx)``."""
        return ((x @ self.P) * x).sum(-1)


_ICNN_METHODS = (*MODULE_CALL, "forward", "g", "g_layers", "centered", "U")
_QUADRATIC_METHODS = (*MODULE_CALL, "forward", "P")


@dataclass(frozen=True, eq=False)
class ICNNDescription:
    """What an :class:`ICNNLyapunov` computes, exactly (see :mod:`nldpc.nn.describe`)::

        z_1 = act(W_0 x + b_0),  z_{i+1} = act(U_i z_i + W_i x + b_i),  g(x) = U_k z_k + W_k x + b_k
        V(x) = act_out(g(x) - g(0) [- grad g(0)' x]) + eps ||x||^2 [+ ||R x||^2],   U_i = softplus(U_raw_i)

    Attributes
    ----------
    nx : int
    W : tuple of Dense
        ``W_i, b_i``, each mapping ``nx`` inputs; the last has one output.
    U_raw : tuple of Tensor
        Unconstrained ``U_i`` before the softplus, shapes ``(w_{i+1}, w_i)``.
    activation, out_activation : Activation
        ``act`` and ``act_out``.
    eps : float
    offset : {"value", "tangent"}
        ``"tangent"`` subtracts ``grad g(0)' x`` too.
    R : Tensor, shape (r, nx), or None
        The learned quadratic term ``||R x||^2`` (``quadratic_rank``), if any.
    """

    nx: int
    W: tuple[Dense, ...]
    U_raw: tuple[torch.Tensor, ...]
    activation: Activation
    out_activation: Activation | None
    eps: float
    offset: str
    R: torch.Tensor | None = None

    def U(self, i: int, dtype: torch.dtype | None = None) -> torch.Tensor:
        """``U_{i+1} = softplus(U_raw_i)``, formed in ``dtype`` (default: the stored one, as the module does)."""
        raw = self.U_raw[i]
        return F.softplus(raw if dtype is None else raw.to(dtype))

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x)`` from the description, in ``x``'s dtype, shape ``(batch,)``."""
        z = apply_activation(self.activation, dense(self.W[0], x))
        for i in range(1, len(self.W)):
            pre = dense(self.W[i], x) + z @ self.U(i - 1, x.dtype).T
            z = pre if i == len(self.W) - 1 else apply_activation(self.activation, pre)
        return z[..., 0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``V(x)`` from the description, in ``x``'s dtype, shape ``(batch,)``."""
        with torch.enable_grad():
            zero = x.new_zeros(1, self.nx).requires_grad_(self.offset == "tangent")
            g0 = self.g(zero)
            h = self.g(x) - g0
            if self.offset == "tangent":
                (grad0,) = torch.autograd.grad(g0.sum(), zero, create_graph=torch.is_grad_enabled())
                h = h - x @ grad0[0]
        v = apply_activation(self.out_activation, h) + self.eps * (x * x).sum(-1)
        if self.R is not None:
            Rx = x @ self.R.to(x.dtype).T
            v = v + (Rx * Rx).sum(-1)
        return v


@dataclass(frozen=True, eq=False)
class QuadraticDescription:
    """What a :class:`QuadraticLyapunov` computes: ``x' P x`` with ``P`` fixed or ``L L' + eps I``.

    Attributes
    ----------
    nx : int
    P_fixed : Tensor, shape (nx, nx), or None
    L : Tensor, shape (nx, nx), or None
        Exactly one of ``P_fixed`` and ``L`` is set.
    eps : float
    """

    nx: int
    P_fixed: torch.Tensor | None
    L: torch.Tensor | None
    eps: float

    def P(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """``P`` formed in ``dtype``, shape ``(nx, nx)``."""
        if self.P_fixed is not None:
            return self.P_fixed.to(dtype)
        L = self.L.to(dtype)
        return L @ L.T + self.eps * torch.eye(self.nx, dtype=dtype, device=L.device)


def _describe_layers(V: ICNNLyapunov) -> ICNNDescription:
    """The layer structure of an ICNN (what :meth:`ICNNLyapunov.g` computes), by exact types."""
    if type(V.W) is not torch.nn.ModuleList or type(V.U_raw) is not torch.nn.ParameterList:
        raise UndescribableModuleError(
            f"lyapunov: expected W a torch.nn.ModuleList and U_raw a torch.nn.ParameterList, found "
            f"{type(V.W).__qualname__} and {type(V.U_raw).__qualname__}")
    check_hook_free(V.act, "lyapunov.act")  # global hooks too; each layer checks its own below
    W = tuple(describe_dense(lin, f"lyapunov.W[{i}]") for i, lin in enumerate(V.W))
    U_raw = tuple(V.U_raw)
    if len(U_raw) != len(W) - 1 or W[-1].weight.shape[0] != 1:
        raise UndescribableModuleError(
            f"lyapunov: expected {len(W) - 1} matrices U for {len(W)} layers W ending in one output, found "
            f"{len(U_raw)} and {W[-1].out_features} outputs")
    for i, u in enumerate(U_raw):
        if type(u) not in (torch.Tensor, torch.nn.Parameter):
            raise UndescribableModuleError(
                f"lyapunov.U_raw[{i}]: expected a plain tensor, found {type(u).__qualname__}")
        shape = (W[i + 1].weight.shape[0], W[i].weight.shape[0])
        if tuple(u.shape) != shape:
            raise UndescribableModuleError(f"lyapunov.U_raw[{i}]: expected shape {shape}, found {tuple(u.shape)}")
    act = describe_activation(V.act, "lyapunov.act")
    return ICNNDescription(int(V.nx), W, U_raw, act, None, float(V.eps), str(V.offset))


def describe_lyapunov(V: torch.nn.Module) -> ICNNDescription | QuadraticDescription:
    """The exact description of a stock :class:`ICNNLyapunov` or :class:`QuadraticLyapunov`.

    Raises
    ------
    UndescribableModuleError
        For anything else (see :func:`~nldpc.nn.policy.describe_policy`).
    """
    if isinstance(V, QuadraticLyapunov):
        check_stock_methods(V, QuadraticLyapunov, _QUADRATIC_METHODS, "lyapunov")
        check_hook_free(V, "lyapunov")
        P, L = V.P_fixed, V.L
        for name, t in (("P_fixed", P), ("L", L)):
            if t is not None and type(t) not in (torch.Tensor, torch.nn.Parameter):
                raise UndescribableModuleError(
                    f"lyapunov.{name}: expected a plain tensor, found {type(t).__qualname__}")
        if (P is None) == (L is None):
            raise UndescribableModuleError("lyapunov: a QuadraticLyapunov has exactly one of P_fixed and L")
        return QuadraticDescription(int(V.nx), P, L, float(V.eps))
    if not isinstance(V, ICNNLyapunov):
        raise UndescribableModuleError(
            f"lyapunov: expected an nldpc.ICNNLyapunov or nldpc.QuadraticLyapunov, got {type(V).__name__}")
    check_stock_methods(V, ICNNLyapunov, _ICNN_METHODS, "lyapunov")
    check_hook_free(V, "lyapunov")
    d = _describe_layers(V)
    if V.offset not in ("value", "tangent"):
        raise UndescribableModuleError(f"lyapunov.offset: expected 'value' or 'tangent', found {V.offset!r}")
    out = describe_activation(V.act_out, "lyapunov.act_out")
    R = V.R
    if R is not None and (type(R) not in (torch.Tensor, torch.nn.Parameter) or R.dim() != 2 or R.shape[1] != d.nx):
        raise UndescribableModuleError(
            f"lyapunov.R: expected a plain tensor of shape (r, {d.nx}), found {type(R).__qualname__} of shape "
            f"{tuple(getattr(R, 'shape', ()))}")
    return ICNNDescription(d.nx, d.W, d.U_raw, d.activation, out, d.eps, d.offset, R)
