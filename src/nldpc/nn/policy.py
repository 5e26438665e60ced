"""Explicit neural predictive policy ``pi(x0) -> (N, nu)`` (paper eq. dnn).

Options beyond the paper, each off by default in the paper configs:

* ``zero_at_origin`` subtracts the network's value at the origin, so ``pi(0) = 0`` and the
  origin is an equilibrium of the closed loop by construction;
* ``base_gain`` adds a linear predictive law ``u_k = K (A + B K)^k x0`` (e.g. LQR), so the
  network learns a residual on it;
* ``base_tangent`` (with ``zero_at_origin``) subtracts the network's tangent at the origin too, so
  the policy's Jacobian at the origin is exactly the base law's (the LQR gain): next to the
  equilibrium no constraint is active and the constrained optimum is that law;
* ``dead_zone`` keeps the first layer's ReLU biases at most ``-dead_zone`` (a constraint on the
  weights that training keeps), so the network is constant near the origin and the policy is its
  base law there;
* ``saturation`` maps the output into the input box (``"clamp"`` or a zero-preserving
  ``"tanh"``), so box input constraints hold by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .activations import activation
from .describe import (
    MODULE_CALL,
    Activation,
    Dense,
    UndescribableModuleError,
    apply_activation,
    check_hook_free,
    check_stock_methods,
    dense,
    describe_layers,
)
from .fused_relu import MIN_BATCH, relu_network, stack_layers

__all__ = ["MLPPolicy", "SATURATIONS", "PolicyDescription", "describe_policy", "origin_tangent"]

SATURATIONS = ("none", "clamp", "tanh")
# Activations whose derivative is a step (a unit's side of its kink), for ``base_tangent``.
TANGENT_ACTIVATIONS = ("relu", "leaky_relu")


def origin_tangent(layers: tuple[Dense, ...], act: Activation | None, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``d net(z) / dz`` at ``z = 0`` of ``net = L_k o act o ... o act o L_0``, shape ``(out, in)``.

    ``act`` must be piecewise linear (:data:`TANGENT_ACTIVATIONS`): ``W_k D_{k-1} W_{k-1} ... D_0 W_0``
    with ``D_i`` the slopes of the units at the origin's pre-activations; a unit exactly at its kink
    takes the slope left of it, as autograd does. Differentiable in the weights (the slopes are
    constants of the weights' side of each kink). ``dtype``: computed in it (default: the weights').
    """
    if act is not None and act.name not in TANGENT_ACTIVATIONS:
        raise ValueError(f"policy.base_tangent: needs a piecewise-linear activation {TANGENT_ACTIVATIONS}, "
                         f"got {act.name!r}")
    a = J = None
    for i, layer in enumerate(layers):
        W = layer.weight if dtype is None else layer.weight.to(dtype)
        pre = W.new_zeros(W.shape[0]) if a is None else W @ a
        if layer.bias is not None:
            pre = pre + layer.bias.to(W.dtype)
        J = W if J is None else W @ J
        if i < len(layers) - 1:
            low = 0.0 if act.name == "relu" else act["slope"]
            slope = torch.where(pre > 0, torch.ones_like(pre), torch.full_like(pre, low))
            a = apply_activation(act, pre)
            J = slope[:, None] * J
    return J


class MLPPolicy(torch.nn.Module):
    """Multilayer perceptron from the state to an ``N``-step input sequence.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    horizon : int
        Number ``N`` of predicted inputs.
    layers : int, keyword-only
        Number of hidden layers.
    width : int, keyword-only
        Units per hidden layer.
    activation_name : str, keyword-only
        Hidden activation (see :mod:`nldpc.nn.activations`).
    bias : bool, keyword-only
    saturation : {"none", "clamp", "tanh"}, keyword-only
    u_lower, u_upper : array_like, shape (nu,), keyword-only
        Input box used by ``saturation``; must contain 0 for ``"tanh"``.
    zero_at_origin : bool, keyword-only
    base_gains : array_like, shape (N, nu, nx), optional, keyword-only
        Linear predictive law added to the network output.
    base_tangent : bool, keyword-only
        Subtract the network's tangent at the origin, ``J_net(0) x / s``, too (needs ``zero_at_origin``
        and a piecewise-linear activation): the policy's Jacobian at 0 is the base law's (0 without one).
    dead_zone : float, keyword-only
        ``> 0``: the first layer's biases are kept at most ``-dead_zone`` (:meth:`project_`, after
        every optimizer step of training), so every first-layer ReLU unit is off where
        ``w_i' x / s < dead_zone``, a neighbourhood of the origin on which the network is constant:
        with ``zero_at_origin`` the policy is its base law there, value and Jacobian. A constraint
        on the weights, not a different function: the verifier and the exporters read the network
        as it is.
    input_scale : array_like, shape (nx,), optional, keyword-only
        The network sees ``x / input_scale``.
    """

    def __init__(
        self,
        nx: int,
        nu: int,
        horizon: int,
        *,
        layers: int = 4,
        width: int = 20,
        activation_name: str = "relu",
        bias: bool = True,
        saturation: str = "none",
        u_lower=None,
        u_upper=None,
        zero_at_origin: bool = False,
        base_gains=None,
        input_scale=None,
        base_tangent: bool = False,
        dead_zone: float = 0.0,
    ) -> None:
        super().__init__()
        if saturation not in SATURATIONS:
            raise ValueError(f"policy.saturation: expected one of {SATURATIONS}, got {saturation!r}")
        if base_tangent and not zero_at_origin:
            raise ValueError("policy.base_tangent: needs zero_at_origin = true (the network's value at the origin "
                             "goes with its tangent)")
        if base_tangent and activation_name not in TANGENT_ACTIVATIONS:
            raise ValueError(f"policy.base_tangent: needs a piecewise-linear activation {TANGENT_ACTIVATIONS}, "
                             f"got {activation_name!r}")
        dead_zone = float(dead_zone)
        if not (dead_zone >= 0 and np.isfinite(dead_zone)):
            raise ValueError(f"policy.dead_zone: expected a finite number >= 0, got {dead_zone!r}")
        if dead_zone > 0 and (activation_name != "relu" or not bias or int(layers) < 1):
            raise ValueError("policy.dead_zone: needs a ReLU network with biases and a hidden layer, got "
                             f"activation {activation_name!r}, bias = {bias}, layers = {layers}")
        self.dead_zone = dead_zone
        self.nx, self.nu, self.horizon = int(nx), int(nu), int(horizon)
        self.saturation = saturation
        self.zero_at_origin = bool(zero_at_origin)
        self.base_tangent = bool(base_tangent)
        self.activation_name = activation_name
        dims = [self.nx] + [int(width)] * int(layers)
        mods: list[torch.nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            mods += [torch.nn.Linear(a, b, bias=bias), activation(activation_name)]
        mods.append(torch.nn.Linear(dims[-1], self.horizon * self.nu, bias=bias))
        self.net = torch.nn.Sequential(*mods)
        dtype = torch.get_default_dtype()
        if saturation != "none":
            lo = torch.as_tensor(np.asarray(u_lower, dtype=float), dtype=dtype).reshape(self.nu)
            hi = torch.as_tensor(np.asarray(u_upper, dtype=float), dtype=dtype).reshape(self.nu)
            if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
                raise ValueError("policy.saturation needs finite input bounds u_min, u_max")
            if saturation == "tanh" and not ((lo < 0).all() and (hi > 0).all()):
                raise ValueError("policy.saturation = 'tanh' needs u_min < 0 < u_max in every input")
            self.register_buffer("u_lower", lo)
            self.register_buffer("u_upper", hi)
        else:
            self.u_lower = None
            self.u_upper = None
        if base_gains is not None:
            G = torch.as_tensor(np.asarray(base_gains, dtype=float), dtype=dtype)
            if tuple(G.shape) != (self.horizon, self.nu, self.nx):
                raise ValueError(
                    f"policy.base_gains: expected shape {(self.horizon, self.nu, self.nx)}, got {tuple(G.shape)}"
                )
            self.register_buffer("base_gains", G)
        else:
            self.base_gains = None
        scale = torch.ones(self.nx) if input_scale is None else torch.as_tensor(np.asarray(input_scale, float))
        if tuple(scale.shape) != (self.nx,) or not (scale > 0).all():
            raise ValueError(f"policy.input_scale: expected {self.nx} positive numbers, got {scale.tolist()}")
        self.register_buffer("input_scale", scale.to(dtype))
        self.project_()

    def project_(self) -> None:
        """Put the weights back into the set the options ask for (``dead_zone``: the first layer's
        biases at most ``-dead_zone``); training calls it after every optimizer step."""
        if self.dead_zone > 0:
            with torch.no_grad():
                self.net[0].bias.clamp_(max=-self.dead_zone)

    @staticmethod
    def predictive_gains(A: np.ndarray, B: np.ndarray, K: np.ndarray, horizon: int) -> np.ndarray:
        """Gains ``K (A + B K)^k`` for ``k = 0..N-1``, shape ``(N, nu, nx)``."""
        Acl = A + B @ K
        out, M = [], np.eye(A.shape[0])
        for _ in range(horizon):
            out.append(K @ M)
            M = Acl @ M
        return np.stack(out)

    def raw(self, x: torch.Tensor, *, gain: torch.Tensor | None = None, first: bool = False) -> torch.Tensor:
        """Unsaturated output, shape ``(batch, N, nu)``, or ``(batch, 1, nu)`` with ``first`` (the first
        input alone, the same function); ``gain``: :meth:`linear_gain`, when the caller already has it
        for these weights (:meth:`step_function`)."""
        rows = self.nu if first else None
        z = x / self.input_scale
        if self.zero_at_origin:
            # net(0) rides along in the same batch: one pass through the network, not two.
            both = self.network(torch.cat([z, torch.zeros_like(z[:1])]), rows=rows)
            v = both[:-1] - both[-1]
        else:
            v = self.network(z, rows=rows)
        G = self.linear_gain() if gain is None else gain
        if G is not None:
            v = v + x @ (G if rows is None else G[:rows]).T
        return v.reshape(x.shape[0], 1 if first else self.horizon, self.nu)

    def linear_gain(self) -> torch.Tensor | None:
        """The linear law added to the network's output, shape ``(N * nu, nx)``: the base gains, less
        ``J_net(0) / s`` with ``base_tangent`` (one product per step, not two); ``None`` without either."""
        K = None if self.base_gains is None else self.base_gains.reshape(-1, self.nx)
        if not self.base_tangent:
            return K
        T = self.tangent_at_origin() / self.input_scale
        return -T if K is None else K - T

    def tangent_at_origin(self) -> torch.Tensor:
        """``d net(z) / dz`` at ``z = 0`` (:func:`origin_tangent`), shape ``(N * nu, nx)``."""
        layers, act = describe_layers(self.net, "policy.net")
        return origin_tangent(layers, act)

    def network(self, z: torch.Tensor, *, rows: int | None = None) -> torch.Tensor:
        """``net(z)`` for ``z: (batch, nx)``; shape ``(batch, N * nu)``, or its first ``rows`` outputs.

        A ReLU network (as :func:`~nldpc.nn.describe.describe_layers` reads it: exact
        ``torch.nn.Linear`` and ``torch.nn.ReLU`` modules, no hooks) on a batch of at least
        ``MIN_BATCH`` states runs as one fused product per layer (:mod:`nldpc.nn.fused_relu`), the
        same function and gradients as ``self.net``; anything else runs ``self.net`` itself. With
        ``rows`` the fused path computes only those rows of the output layer: a closed-loop rollout
        needs the first input of the ``N``, and the other ``(N - 1) nu`` outputs, their bias, gain,
        saturation and zero gradients were 28-35 % of a PVTOL training rollout's time
        (``benchmarks/first_action.py``).
        """
        if z.shape[0] < MIN_BATCH:
            return self.net(z)[:, :rows]
        try:  # the same reader as the verifier and the exporter: fused only what it describes exactly
            layers, act = describe_layers(self.net, "policy.net")
        except UndescribableModuleError:
            return self.net(z)[:, :rows]
        if act is None or act.name != "relu":
            return self.net(z)[:, :rows]
        A = stack_layers([d.weight for d in layers], [d.bias for d in layers])
        if rows is not None:
            A[-1] = A[-1][:rows]
        return relu_network(z, A)

    def saturate(self, v: torch.Tensor) -> torch.Tensor:
        """Map raw inputs into the input box (identity for ``saturation='none'``)."""
        if self.saturation == "clamp":
            return torch.maximum(torch.minimum(v, self.u_upper), self.u_lower)
        if self.saturation == "tanh":
            # Scaled separately on each side, so sat(0) = 0 and sat'(0) = 1 for asymmetric boxes.
            return torch.where(
                v >= 0, self.u_upper * torch.tanh(v / self.u_upper), self.u_lower * torch.tanh(v / self.u_lower)
            )
        return v

    def forward(self, x: torch.Tensor, *, gain: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted input sequence.

        Parameters
        ----------
        x : Tensor, shape (batch, nx)
        gain : Tensor, shape (N * nu, nx), optional, keyword-only
            :meth:`linear_gain` of these weights, if the caller has it.

        Returns
        -------
        Tensor, shape (batch, N, nu)
        """
        return self.saturate(self.raw(x, gain=gain))

    def first_action(self, x: torch.Tensor, *, gain: torch.Tensor | None = None) -> torch.Tensor:
        """Closed-loop input ``[pi(x)]_0``, shape ``(batch, nu)``: ``forward(x)[:, 0]``, computed alone."""
        return self.saturate(self.raw(x, gain=gain, first=True))[:, 0]

    def step_function(self):
        """``first_action`` for a rollout under fixed weights: the same values, with :meth:`linear_gain`
        (with ``base_tangent``: the network's tangent at the origin) computed once here instead of at every
        step, and in the autograd graph as it would be per step."""
        if not self.base_tangent:
            return self.first_action
        gain = self.linear_gain()
        return lambda x: self.first_action(x, gain=gain)


# The methods that take part in computing ``policy(x)``.
_POLICY_METHODS = (*MODULE_CALL, "forward", "raw", "network", "saturate", "first_action", "tangent_at_origin",
                   "linear_gain", "step_function")


@dataclass(frozen=True, eq=False)
class PolicyDescription:
    """What an :class:`MLPPolicy` computes, exactly (see :mod:`nldpc.nn.describe`)::

        pi(x) = sat( net(x / s) - [net(0)] + (K - [J_net(0) / s]) x ),   net = L_k o act o ... o act o L_0

    Attributes
    ----------
    nx, nu, horizon : int
    layers : tuple of Dense
        ``L_0 .. L_k``; the last has ``N * nu`` outputs, input ``j`` at rows ``j*nu .. (j+1)*nu``.
    activation : Activation or None
        The hidden activation (``None`` without hidden layers).
    input_scale : Tensor, shape (nx,)
        ``s``.
    zero_at_origin : bool
        ``net(0)`` is subtracted.
    base_tangent : bool
        ``J_net(0) x / s`` is subtracted (:func:`origin_tangent` of the layers).
    base_gains : Tensor, shape (N, nu, nx), or None
        ``K`` (the ``N`` predicted gains stacked).
    saturation : {"none", "clamp", "tanh"}
    u_lower, u_upper : Tensor, shape (nu,), or None
    """

    nx: int
    nu: int
    horizon: int
    layers: tuple[Dense, ...]
    activation: Activation | None
    input_scale: torch.Tensor
    zero_at_origin: bool
    base_gains: torch.Tensor | None
    saturation: str
    u_lower: torch.Tensor | None
    u_upper: torch.Tensor | None
    base_tangent: bool = False

    def network(self, z: torch.Tensor) -> torch.Tensor:
        """``net(z)`` from the description, in ``z``'s dtype, shape ``(batch, N * nu)``."""
        for i, layer in enumerate(self.layers):
            z = dense(layer, z)
            if i < len(self.layers) - 1:
                z = apply_activation(self.activation, z)
        return z

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``pi(x)`` from the description, in ``x``'s dtype, shape ``(batch, N, nu)``."""
        dt = x.dtype
        v = self.network(x / self.input_scale.to(dt))
        if self.zero_at_origin:
            v = v - self.network(x.new_zeros(1, self.nx))
        G = None if self.base_gains is None else self.base_gains.to(dt).reshape(-1, self.nx)
        if self.base_tangent:
            T = origin_tangent(self.layers, self.activation, dt) / self.input_scale.to(dt)
            G = -T if G is None else G - T
        if G is not None:
            v = v + x @ G.T
        v = v.reshape(x.shape[0], self.horizon, self.nu)
        if self.saturation == "clamp":
            return torch.maximum(torch.minimum(v, self.u_upper.to(dt)), self.u_lower.to(dt))
        if self.saturation == "tanh":
            hi, lo = self.u_upper.to(dt), self.u_lower.to(dt)
            return torch.where(v >= 0, hi * torch.tanh(v / hi), lo * torch.tanh(v / lo))
        return v


def describe_policy(policy: torch.nn.Module) -> PolicyDescription:
    """The exact :class:`PolicyDescription` of a stock :class:`MLPPolicy`.

    Raises
    ------
    UndescribableModuleError
        For anything else: another class, a subclass overriding a method of the forward pass, a
        hook, a layer or activation not known by exact type, tensors of a tensor subclass.
    """
    check_stock_methods(policy, MLPPolicy, _POLICY_METHODS, "policy")
    check_hook_free(policy, "policy")
    layers, act = describe_layers(policy.net, "policy.net")
    if policy.saturation not in SATURATIONS:
        raise UndescribableModuleError(f"policy.saturation: expected one of {SATURATIONS}, found {policy.saturation!r}")
    nx, nu, N = int(policy.nx), int(policy.nu), int(policy.horizon)
    if layers[0].weight.shape[1] != nx or layers[-1].out_features != N * nu:
        raise UndescribableModuleError(
            f"policy.net: maps {layers[0].weight.shape[1]} inputs to {layers[-1].out_features} outputs, expected "
            f"nx = {nx} to N * nu = {N * nu}")
    tensors = {"input_scale": policy.input_scale, "base_gains": policy.base_gains}
    if policy.saturation != "none":
        tensors.update(u_lower=policy.u_lower, u_upper=policy.u_upper)
    for name, t in tensors.items():
        if t is not None and type(t) not in (torch.Tensor, torch.nn.Parameter):
            raise UndescribableModuleError(f"policy.{name}: expected a plain tensor, found {type(t).__qualname__}")
    sat = policy.saturation
    return PolicyDescription(
        nx=nx, nu=nu, horizon=N, layers=layers, activation=act, input_scale=policy.input_scale,
        zero_at_origin=bool(policy.zero_at_origin), base_gains=policy.base_gains, saturation=sat,
        u_lower=None if sat == "none" else policy.u_lower, u_upper=None if sat == "none" else policy.u_upper,
        base_tangent=bool(policy.base_tangent))
