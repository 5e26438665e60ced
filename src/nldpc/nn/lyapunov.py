"""Lyapunov function candidates ``V: (batch, nx) -> (batch,)``.

:class:`ICNNLyapunov` is the positive-definite input-convex construction of Kolter &
Manek (2019) used by the paper (eq. ICNN)::

    z_1 = s(W_0 x + b_0),  z_{i+1} = s(U_i z_i + W_i x + b_i),  g(x) = U_k z_k + W_k x + b_k
    V(x) = s_out(g(x) - g(0)) + eps ||x||^2,   U_i >= 0 elementwise

With ``s`` convex and non-decreasing, ``g`` is convex; ``V(0) = 0``, ``V(x) >= eps ||x||^2 > 0``
for ``x != 0`` and ``V`` is convex. :class:`QuadraticLyapunov` is ``x' P x``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .activations import CONVEX_MONOTONE, SmoothReLU, activation
from .fused_relu import relu_network, stack_layers

__all__ = ["ICNNLyapunov", "QuadraticLyapunov"]


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    return y + torch.log(-torch.expm1(-y))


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
    ) -> None:
        super().__init__()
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

    def U(self, i: int) -> torch.Tensor:
        """Non-negative weight ``U_{i+1}`` from hidden layer ``i`` to ``i+1``."""
        return F.softplus(self.U_raw[i])

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Convex scalar function ``g(x)``, shape ``(batch,)``."""
        if type(self.act) is torch.nn.ReLU:
            # The training hot path: one fused product per layer (same function and gradients). Decided
            # by the module, not the name: a replaced ``self.act`` runs layer by layer, as the verifier reads it.
            W = [lin.weight for lin in self.W]
            b = [lin.bias for lin in self.W]
            U = [self.U(i) for i in range(len(self.U_raw))]
            flat = x.reshape(-1, self.nx)
            return relu_network(flat, stack_layers(W, b, U), input_convex=True)[:, 0].reshape(x.shape[:-1])
        return self.g_layers(x)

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
        return self.act_out(self.centered(x)) + self.eps * (x * x).sum(-1)

    def centered(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x) - g(0)`` (or minus the tangent plane too), shape ``(batch,)``."""
        zero = torch.zeros_like(x[:1])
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
