"""Constraint sets ``{z : h(z) <= 0}``: boxes and general inequality functions.

``violation`` returns the paper's ReLU penalty ``||ReLU(h(z))||_2`` per sample,
``contains`` the exact membership test used in evaluation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = ["Box", "InequalitySet", "ConstraintSet"]


class ConstraintSet:
    """A set ``{z : h(z) <= 0}`` given by a batched constraint function ``h``."""

    dim: int

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        """Constraint values ``h(z)``, shape ``(..., n_h)``; feasible where all ``<= 0``."""
        raise NotImplementedError

    def violation(self, z: torch.Tensor) -> torch.Tensor:
        """ReLU penalty ``||ReLU(h(z))||_2``.

        Parameters
        ----------
        z : Tensor, shape (..., dim)

        Returns
        -------
        Tensor, shape (...)
        """
        r = torch.relu(self.residual(z))
        # sqrt(sum r^2) has an undefined gradient at 0: the tiny floor keeps it finite
        # while changing the value by at most 1e-12.
        return torch.sqrt((r * r).sum(-1) + 1e-24) - 1e-12

    def contains(self, z: torch.Tensor, *, tol: float = 0.0) -> torch.Tensor:
        """Boolean membership ``all(h(z) <= tol)``, shape ``(...)``."""
        return (self.residual(z) <= tol).all(-1)


@dataclass(frozen=True, eq=False)
class Box(ConstraintSet):
    """Axis-aligned box ``lower <= z <= upper``.

    Parameters
    ----------
    lower, upper : Tensor, shape (dim,)
        Bounds; ``-inf`` / ``+inf`` entries leave a coordinate unbounded on that side.
    """

    lower: torch.Tensor
    upper: torch.Tensor

    def __post_init__(self) -> None:
        lo = torch.as_tensor(self.lower, dtype=torch.get_default_dtype()).reshape(-1)
        hi = torch.as_tensor(self.upper, dtype=torch.get_default_dtype()).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"Box: lower has {lo.numel()} entries but upper has {hi.numel()}")
        if torch.isnan(lo).any() or torch.isnan(hi).any():
            raise ValueError("Box: bounds must not be NaN")
        bad = torch.nonzero(lo > hi).flatten().tolist()
        if bad:
            i = bad[0]
            raise ValueError(
                f"Box: lower bound above upper bound at index {i}: {lo[i].item()} > {hi[i].item()}"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:  # type: ignore[override]
        return int(self.lower.numel())

    @classmethod
    def symmetric(cls, bound: float | list[float], dim: int | None = None) -> Box:
        """Box ``-bound <= z <= bound``; a scalar bound needs ``dim``."""
        b = torch.as_tensor(bound, dtype=torch.get_default_dtype()).reshape(-1)
        if b.numel() == 1 and dim is not None:
            b = b.expand(dim).clone()
        return cls(-b, b)

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        lo = self.lower.to(z)
        hi = self.upper.to(z)
        # Infinite bounds give -inf residuals, which relu maps to 0: no penalty.
        return torch.cat([lo - z, z - hi], dim=-1)

    def contains(self, z: torch.Tensor, *, tol: float = 0.0) -> torch.Tensor:
        return ((z >= self.lower.to(z) - tol) & (z <= self.upper.to(z) + tol)).all(-1)

    def clamp(self, z: torch.Tensor) -> torch.Tensor:
        """Project onto the box, shape preserved."""
        return torch.maximum(torch.minimum(z, self.upper.to(z)), self.lower.to(z))

    def to(self, *args, **kwargs) -> Box:
        return Box(self.lower.to(*args, **kwargs), self.upper.to(*args, **kwargs))


@dataclass(frozen=True, eq=False)
class InequalitySet(ConstraintSet):
    """General set ``{z : h(z) <= 0}`` from a batched differentiable function.

    Parameters
    ----------
    h : callable
        Maps ``(..., dim)`` to ``(..., n_h)``.
    dim : int
        Dimension of ``z``.
    """

    h: Callable[[torch.Tensor], torch.Tensor]
    dim: int

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        out = self.h(z)
        if out.shape[:-1] != z.shape[:-1]:
            raise ValueError(
                f"InequalitySet: h must map shape (..., {self.dim}) to (..., n_h); "
                f"got {tuple(out.shape)} from input {tuple(z.shape)}"
            )
        return out
