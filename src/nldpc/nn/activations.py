"""Activation functions by name, shared by the policy and the Lyapunov networks."""

from __future__ import annotations

import torch

__all__ = ["activation", "SmoothReLU", "ACTIVATIONS"]


class SmoothReLU(torch.nn.Module):
    """Rectified Huber unit of Kolter & Manek (2019): ``C^1``, convex, non-decreasing.

    ``0`` for ``z <= 0``, ``z^2 / (2d)`` for ``0 < z < d``, ``z - d/2`` for ``z >= d``.

    Parameters
    ----------
    d : float
        Width of the quadratic piece.
    """

    def __init__(self, d: float = 0.1) -> None:
        super().__init__()
        if not d > 0:
            raise ValueError(f"SmoothReLU: d must be > 0, got {d}")
        self.d = float(d)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        zc = z.clamp(min=0.0, max=self.d)
        return torch.where(z >= self.d, z - self.d / 2, zc * zc / (2 * self.d))

    def extra_repr(self) -> str:
        return f"d={self.d}"


ACTIVATIONS = {
    "relu": torch.nn.ReLU,
    "smooth_relu": SmoothReLU,
    "tanh": torch.nn.Tanh,
    "elu": torch.nn.ELU,
    "gelu": torch.nn.GELU,
    "softplus": torch.nn.Softplus,
    "leaky_relu": torch.nn.LeakyReLU,
}

# Convex and non-decreasing: the only activations an ICNN may use.
CONVEX_MONOTONE = ("relu", "smooth_relu", "softplus", "leaky_relu")


def activation(name: str) -> torch.nn.Module:
    """A fresh activation module by name (see ``ACTIVATIONS``)."""
    try:
        return ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; expected one of {', '.join(sorted(ACTIVATIONS))}"
        ) from None
