"""The parametric optimal control problem (paper eq. POCP / DPC) as one object.

A :class:`ControlProblem` holds the plant, horizon, weights, constraint sets and the
distribution of initial states. Everything is validated on construction, before any
training starts, with errors that name the offending field.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from .plants.base import Plant, plant_dtype
from .sets import Box, ConstraintSet

__all__ = ["ControlProblem", "NormalStates", "UniformStates", "SampledStates", "InitialStates"]


class InitialStates:
    """Distribution of initial states ``x0 ~ D``."""

    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        """Draw ``n`` states, shape ``(n, nx)``."""
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class NormalStates(InitialStates):
    """``x0 ~ N(mean, diag(scale^2))``; ``scale`` and ``mean`` of shape ``(nx,)``."""

    scale: torch.Tensor
    mean: torch.Tensor | None = None

    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        s = torch.as_tensor(self.scale, dtype=torch.get_default_dtype())
        x = torch.randn(n, s.numel(), generator=generator) * s
        return x if self.mean is None else x + torch.as_tensor(self.mean, dtype=x.dtype)


@dataclass(frozen=True, eq=False)
class UniformStates(InitialStates):
    """``x0`` uniform in the box ``low <= x0 <= high``; bounds of shape ``(nx,)``."""

    low: torch.Tensor
    high: torch.Tensor

    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        lo = torch.as_tensor(self.low, dtype=torch.get_default_dtype())
        hi = torch.as_tensor(self.high, dtype=torch.get_default_dtype())
        return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=generator)


@dataclass(frozen=True, eq=False)
class SampledStates(InitialStates):
    """Resample (with replacement) from user-supplied states of shape ``(m, nx)``."""

    samples: torch.Tensor

    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        idx = torch.randint(self.samples.shape[0], (n,), generator=generator)
        return torch.as_tensor(self.samples, dtype=torch.get_default_dtype())[idx]


def _as_weight(name: str, Q, n: int) -> torch.Tensor:
    """Scalar, diagonal vector or full matrix -> symmetric PSD matrix ``(n, n)``."""
    arr = np.asarray(Q, dtype=float)
    if arr.ndim == 0:
        M = arr * np.eye(n)
    elif arr.ndim == 1 and arr.shape[0] == n:
        M = np.diag(arr)
    elif arr.shape == (n, n):
        M = arr
    else:
        raise ValueError(
            f"{name}: expected a scalar, {n} diagonal entries or a ({n}, {n}) matrix, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: entries must be finite numbers")
    if not np.allclose(M, M.T):
        raise ValueError(f"{name}: matrix must be symmetric")
    if np.linalg.eigvalsh(M).min() < -1e-12:
        raise ValueError(f"{name}: must be positive semidefinite (non-negative weights), got {Q!r}")
    return torch.as_tensor(M, dtype=torch.get_default_dtype())


@dataclass(frozen=True, eq=False)
class ControlProblem:
    """Plant, horizon, weights, constraints and initial-state distribution.

    Parameters
    ----------
    plant : Plant
        Discrete-time model with ``f(0, 0) = 0``.
    horizon : int
        Prediction horizon ``N`` (length of the policy's input sequence).
    Q_x, Q_u : float, array or Tensor
        Stage cost ``||x||^2_{Q_x} + ||u||^2_{Q_u}``: scalar, diagonal or full PSD matrix.
    Q_V, Q_h, Q_g, Q_terminal : float
        Penalty weights of the Lyapunov decrease, state, input and terminal-set constraints.
    state_set, input_set : ConstraintSet
    terminal_set : ConstraintSet, optional
    terminal_cost : array, shape (nx, nx), optional
        ``x_N' P x_N`` added to the objective (e.g. the DARE solution).
    decrease_rate : float
        ``alpha`` in the decrease penalty ``ReLU(V(F(x)) - (1 - alpha) V(x))``; ``0`` is the paper's.
    decrease_penalty : {"absolute", "relative"}
        ``"absolute"`` is the paper's penalty; ``"relative"`` divides it by ``V(x)``.
    decrease_ball : float
        With ``"relative"``, states with ``||x|| < decrease_ball`` are not penalised.
    Q_local : float
        Weight of the local Lyapunov term ``ReLU(e(M, P) + local_margin)`` at the equilibrium
        (:mod:`nldpc.training.local_lyapunov`); ``0`` (default here) leaves it out.
    local_margin : float
        ``M' P M <= (1 - local_margin) P`` is asked of the linearized closed loop; in ``[0, 1)``.
    Q_tangent : float
        Weight of ``||J - K||_F^2 / ||K||_F^2``, the policy's Jacobian at the equilibrium against
        its LQR base gain (:func:`~nldpc.training.local_lyapunov.tangent_penalty`); ``0`` leaves it out.
    initial_states : InitialStates
    """

    plant: Plant
    horizon: int
    Q_x: torch.Tensor
    Q_u: torch.Tensor
    state_set: ConstraintSet
    input_set: ConstraintSet
    initial_states: InitialStates
    Q_V: float = 1.0
    Q_h: float = 1.0
    Q_g: float = 1.0
    Q_terminal: float = 0.0
    terminal_set: ConstraintSet | None = None
    terminal_cost: torch.Tensor | None = None
    decrease_rate: float = 0.0
    decrease_penalty: str = "absolute"
    decrease_ball: float = 0.0
    Q_local: float = 0.0
    local_margin: float = 0.05
    Q_tangent: float = 0.0

    def __post_init__(self) -> None:
        nx, nu = self.plant.nx, self.plant.nu
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"objective.horizon: expected an integer >= 1, got {self.horizon!r}")
        object.__setattr__(self, "Q_x", _as_weight("objective.Q_x", self.Q_x, nx))
        object.__setattr__(self, "Q_u", _as_weight("objective.Q_u", self.Q_u, nu))
        if self.terminal_cost is not None:
            object.__setattr__(self, "terminal_cost", _as_weight("objective.terminal_cost", self.terminal_cost, nx))
        for name in ("Q_V", "Q_h", "Q_g", "Q_terminal", "decrease_rate", "Q_local", "local_margin", "Q_tangent"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
                raise ValueError(f"objective.{name}: expected a finite number >= 0, got {v!r}")
        if self.decrease_penalty not in ("absolute", "relative"):
            raise ValueError(
                f"objective.decrease_penalty: expected 'absolute' or 'relative', got {self.decrease_penalty!r}"
            )
        if not (isinstance(self.decrease_ball, int | float) and self.decrease_ball >= 0):
            raise ValueError(f"objective.decrease_ball: expected a number >= 0, got {self.decrease_ball!r}")
        if self.decrease_rate >= 1:
            raise ValueError(f"objective.decrease_rate: expected a number in [0, 1), got {self.decrease_rate}")
        if self.local_margin >= 1:
            raise ValueError(f"objective.local_margin: expected a number in [0, 1), got {self.local_margin}")
        for name, s, n in (("state", self.state_set, nx), ("input", self.input_set, nu),
                           ("terminal", self.terminal_set, nx)):
            if s is not None and s.dim != n:
                raise ValueError(f"constraints: the {name} set has dimension {s.dim}, the plant has {n}")
        dtype = plant_dtype(self.plant)
        with torch.no_grad():
            f00 = self.plant.step(torch.zeros(1, nx, dtype=dtype), torch.zeros(1, nu, dtype=dtype))
        if not torch.allclose(f00, torch.zeros_like(f00), atol=1e-6):
            raise ValueError(
                f"plant: f(0, 0) must be 0 (the origin must be an equilibrium), got {f00[0].tolist()}; "
                "shift the model to its operating point"
            )
        for name, s, n in (("state", self.state_set, nx), ("input", self.input_set, nu)):
            if not bool(s.contains(torch.zeros(1, n, dtype=dtype))[0]):
                raise ValueError(f"constraints: the {name} set must contain the origin")

    @functools.cached_property
    def local_linearization(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``plant.linearization()`` as float64 tensors ``(A, B)``, computed once (the local term's)."""
        A, B = self.plant.linearization()
        return torch.as_tensor(A, dtype=torch.float64), torch.as_tensor(B, dtype=torch.float64)

    @property
    def nx(self) -> int:
        return self.plant.nx

    @property
    def nu(self) -> int:
        return self.plant.nu

    def stage_cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x' Q_x x + u' Q_u u`` for ``x: (..., nx)``, ``u: (..., nu)``; shape ``(...)``."""
        Qx, Qu = self.Q_x.to(x), self.Q_u.to(u)
        return ((x @ Qx) * x).sum(-1) + ((u @ Qu) * u).sum(-1)

    def linear_box_data(self) -> dict[str, np.ndarray]:
        """``A, B`` and box bounds as numpy arrays, for QP-based baselines.

        Raises
        ------
        ValueError
            If the state or input set is not a box.
        """
        if not isinstance(self.state_set, Box) or not isinstance(self.input_set, Box):
            raise ValueError("this operation needs box state and input constraints")
        A, B = self.plant.linearization()
        return {
            "A": A, "B": B, "Q_x": self.Q_x.double().numpy(), "Q_u": self.Q_u.double().numpy(),
            "x_lb": self.state_set.lower.double().numpy(), "x_ub": self.state_set.upper.double().numpy(),
            "u_lb": self.input_set.lower.double().numpy(), "u_ub": self.input_set.upper.double().numpy(),
        }
