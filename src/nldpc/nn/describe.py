"""One exact description of each network, read from the module itself.

The verifier, the exporters and the fused training kernels all need to know what a network
computes: its dense layers, its activations with their parameters, its offsets and saturation.
They read it here, and only here. A reader of this module either returns a description that
is exactly the function the module computes, or raises :class:`UndescribableModuleError`
naming the part it cannot describe:

* layers and activations are accepted by **exact type** (a subclass of ``torch.nn.ReLU`` may
  compute ``3 * relu(x)``), with every numeric parameter read from the module instance;
* a forward hook or pre-hook anywhere (on a submodule or global) is refused: it changes what
  the module computes without changing its type;
* weights must be plain tensors (a tensor subclass may override arithmetic).

The description holds the module's own tensors (parameters, not copies), so the fused
training path can differentiate through it; consumers that need constants detach and convert.
The per-network readers are :func:`nldpc.nn.policy.describe_policy` and
:func:`nldpc.nn.lyapunov.describe_lyapunov`; they also refuse a subclass that overrides a method
taking part in the forward computation.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import torch

from .activations import SmoothReLU

__all__ = ["UndescribableModuleError", "Activation", "Dense", "ACTIVATION_NAMES", "describe_activation",
           "describe_dense", "describe_layers", "check_hook_free", "check_stock_methods", "MODULE_CALL",
           "apply_activation", "dense"]

#: Every activation a description can name (what each consumer supports is its own subset).
ACTIVATION_NAMES = ("relu", "tanh", "elu", "gelu", "gelu_tanh", "softplus", "leaky_relu", "smooth_relu")

#: The methods of ``torch.nn.Module`` that take part in computing ``module(x)``.
MODULE_CALL = ("__call__", "_call_impl", "_wrapped_call_impl", "__getattr__")


class UndescribableModuleError(ValueError):
    """A module's computation cannot be described exactly (an unknown or subclassed layer, a hook, ...)."""


@dataclass(frozen=True)
class Activation:
    """An elementwise activation by name with its numeric parameters.

    Attributes
    ----------
    name : str
        One of :data:`ACTIVATION_NAMES`.
    params : tuple of (str, float)
        E.g. ``(("alpha", 1.0),)`` for ELU, ``(("beta", 1.0), ("threshold", 20.0))`` for softplus.
    """

    name: str
    params: tuple[tuple[str, float], ...] = ()

    def __getitem__(self, key: str) -> float:
        return dict(self.params)[key]


_KNOWN = (torch.nn.ReLU, torch.nn.Tanh, torch.nn.ELU, torch.nn.GELU, torch.nn.Softplus, torch.nn.LeakyReLU, SmoothReLU)


@dataclass(frozen=True, eq=False)
class Dense:
    """``y = W x + b`` with the module's own tensors (``bias`` is ``None`` for a layer without one).

    Attributes
    ----------
    weight : Tensor, shape (out, in)
    bias : Tensor, shape (out,), or None
    """

    weight: torch.Tensor
    bias: torch.Tensor | None

    @property
    def out_features(self) -> int:
        return int(self.weight.shape[0])


def _plain_tensor(t: object, what: str) -> None:
    if type(t) not in (torch.Tensor, torch.nn.Parameter):
        raise UndescribableModuleError(f"{what}: expected a plain tensor, found {type(t).__qualname__}")


def _own_hooks(module: torch.nn.Module, what: str) -> None:
    """Refuse a forward hook or pre-hook registered on ``module`` itself (not its submodules)."""
    d = module.__dict__
    for attr in ("_forward_hooks", "_forward_pre_hooks"):
        if d.get(attr):
            raise UndescribableModuleError(
                f"{what} ({type(module).__name__}) has a registered {attr.strip('_').replace('_', ' ')}; hooks "
                "change what the module computes, and the description is of the module without them")


def _global_hooks(what: str) -> None:
    from torch.nn.modules import module as _m

    for attr in ("_global_forward_hooks", "_global_forward_pre_hooks"):
        if getattr(_m, attr, None):
            raise UndescribableModuleError(
                f"{what}: a global forward hook is registered (torch.nn.modules.module.{attr}); hooks change what "
                "a module computes, and the description is of the modules without them")


def describe_activation(module: torch.nn.Module, what: str) -> Activation:
    """The :class:`Activation` an activation module computes, by exact type (its own hooks refused).

    Parameters that do not change the function (``inplace``) are ignored.
    """
    t = type(module)
    if t in _KNOWN:
        _own_hooks(module, what)
    if t is torch.nn.ReLU:
        return Activation("relu")
    if t is torch.nn.Tanh:
        return Activation("tanh")
    if t is torch.nn.ELU:
        return Activation("elu", (("alpha", float(module.alpha)),))
    if t is torch.nn.GELU:
        if module.approximate not in ("none", "tanh"):
            raise UndescribableModuleError(f"{what}: GELU approximate={module.approximate!r} is not known")
        return Activation("gelu" if module.approximate == "none" else "gelu_tanh")
    if t is torch.nn.Softplus:
        return Activation("softplus", (("beta", float(module.beta)), ("threshold", float(module.threshold))))
    if t is torch.nn.LeakyReLU:
        return Activation("leaky_relu", (("slope", float(module.negative_slope)),))
    if t is SmoothReLU:
        return Activation("smooth_relu", (("d", float(module.d)),))
    raise UndescribableModuleError(
        f"{what}: the activation {t.__name__.lower()!r} ({t.__module__}.{t.__qualname__}) is not one of the known "
        "activations "
        f"(exactly torch.nn.ReLU, Tanh, ELU, GELU, Softplus, LeakyReLU or nldpc SmoothReLU; subclasses are "
        "refused: they may compute anything)")


def describe_dense(module: torch.nn.Module, what: str) -> Dense:
    """The :class:`Dense` layer of exactly a ``torch.nn.Linear`` (its own hooks refused)."""
    if type(module) is not torch.nn.Linear:
        raise UndescribableModuleError(f"{what}: expected exactly a torch.nn.Linear, found {type(module).__qualname__}")
    _own_hooks(module, what)
    weight, bias = module.weight, module.bias  # read as forward reads them
    _plain_tensor(weight, f"{what}.weight")
    if bias is not None:
        _plain_tensor(bias, f"{what}.bias")
    return Dense(weight, bias)


def describe_layers(seq: torch.nn.Module, what: str) -> tuple[tuple[Dense, ...], Activation | None]:
    """``Linear, act, Linear, ..., act, Linear`` with one hidden activation: its layers and activation.

    Parameters
    ----------
    seq : torch.nn.Sequential
    what : str
        Name of ``seq`` in error messages, e.g. ``"policy.net"``.

    Returns
    -------
    layers : tuple of Dense
    activation : Activation or None
        ``None`` when there is no hidden layer.
    """
    if type(seq) is not torch.nn.Sequential:
        raise UndescribableModuleError(
            f"{what}: expected exactly a torch.nn.Sequential, found {type(seq).__qualname__}")
    _global_hooks(what)
    _own_hooks(seq, what)  # the layers check their own
    mods = list(seq)
    if len(mods) % 2 != 1:
        raise UndescribableModuleError(
            f"{what}: expected Linear, activation, ..., Linear (an odd number of modules), found "
            f"{[type(m).__name__ for m in mods]}")
    layers = tuple(describe_dense(m, f"{what}[{2 * i}]") for i, m in enumerate(mods[::2]))
    acts = [describe_activation(m, f"{what}[{2 * i + 1}]") for i, m in enumerate(mods[1::2])]
    if len(set(acts)) > 1:
        raise UndescribableModuleError(f"{what}: mixed hidden activations {acts} (one activation is described)")
    for i in range(len(layers) - 1):
        n_in, n_out = layers[i + 1].weight.shape[1], layers[i].weight.shape[0]
        if n_in != n_out:
            raise UndescribableModuleError(
                f"{what}[{2 * i + 2}]: expects {n_in} inputs, the layer before gives {n_out}")
    return layers, (acts[0] if acts else None)


def check_hook_free(module: torch.nn.Module, what: str) -> None:
    """Refuse ``module`` if a forward hook or pre-hook (its own, a submodule's or a global one)
    could change what ``module(x)`` computes."""
    _global_hooks(what)
    for name, sub in module.named_modules():
        for attr in ("_forward_hooks", "_forward_pre_hooks"):
            if getattr(sub, attr, None):
                where = f"{what}.{name}" if name else what
                raise UndescribableModuleError(
                    f"{where} ({type(sub).__name__}) has a registered {attr.strip('_').replace('_', ' ')}; hooks "
                    "change what the module computes, and the description is of the module without them")


def check_stock_methods(obj: object, base: type, methods: tuple[str, ...], what: str) -> None:
    """Refuse ``obj`` unless it is a ``base`` whose methods in ``methods`` are ``base``'s own,
    neither overridden by a subclass nor replaced on the instance."""
    cls = type(obj)
    if not isinstance(obj, base):
        raise UndescribableModuleError(f"{what}: expected an nldpc.{base.__name__}, got {cls.__name__}")
    for name in methods:
        if inspect.getattr_static(cls, name, None) is not inspect.getattr_static(base, name, None):
            raise UndescribableModuleError(
                f"{what}: {cls.__name__} overrides {base.__name__}.{name}, which takes part in the forward "
                f"computation; only the stock nldpc.{base.__name__} is described (expected {name} of "
                f"{base.__name__}, found {cls.__name__}'s)")
        if name in vars(obj):
            raise UndescribableModuleError(
                f"{what}: the instance attribute {name!r} replaces {base.__name__}.{name}, which takes part in the "
                f"forward computation; only the stock nldpc.{base.__name__} is described")


def apply_activation(act: Activation, z: torch.Tensor) -> torch.Tensor:
    """``act(z)`` computed from the description alone (the reference the consumers are checked against)."""
    import torch.nn.functional as F

    name = act.name
    if name == "relu":
        return torch.relu(z)
    if name == "tanh":
        return torch.tanh(z)
    if name == "elu":
        return F.elu(z, alpha=act["alpha"])
    if name in ("gelu", "gelu_tanh"):
        return F.gelu(z, approximate="none" if name == "gelu" else "tanh")
    if name == "softplus":
        return F.softplus(z, beta=act["beta"], threshold=act["threshold"])
    if name == "leaky_relu":
        return F.leaky_relu(z, negative_slope=act["slope"])
    if name == "smooth_relu":
        d = act["d"]
        zc = z.clamp(min=0.0, max=d)
        return torch.where(z >= d, z - d / 2, zc * zc / (2 * d))
    raise UndescribableModuleError(f"unknown activation {name!r}; expected one of {', '.join(ACTIVATION_NAMES)}")


def dense(layer: Dense, z: torch.Tensor) -> torch.Tensor:
    """``z W' + b`` for ``z: (batch, in)`` in ``z``'s dtype; shape ``(batch, out)``."""
    W = layer.weight.to(z.dtype)
    out = z @ W.T
    return out if layer.bias is None else out + layer.bias.to(z.dtype)
