"""Float64 rounding primitives of the verifier: Higham's constants and one-ulp outward steps."""

from __future__ import annotations

import torch

__all__ = ["ROUND", "gamma", "up", "down"]

ROUND = 2.0**-53
_INF = float("inf")


def gamma(n: int) -> float:
    """Twice Higham's ``gamma_n``: a bound on the relative rounding error of an ``n``-term sum."""
    nu = n * ROUND
    return 2.0 * nu / (1.0 - nu)


def up(t: torch.Tensor) -> torch.Tensor:
    """The next float above every non-zero entry (covers the rounding of the last operation).

    Exact zeros stay zero: every call site rounds an expression that includes its own
    rounding slack, which is zero only when all its terms are (then the result is exact).
    This keeps subnormal numbers, and their slow arithmetic, out of the computation.
    """
    return torch.where(t == 0, t, torch.nextafter(t, torch.full_like(t, _INF)))


def down(t: torch.Tensor) -> torch.Tensor:
    """The next float below every non-zero entry (see :func:`up`)."""
    return torch.where(t == 0, t, torch.nextafter(t, torch.full_like(t, -_INF)))
