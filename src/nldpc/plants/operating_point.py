"""Operating points and physical units: the one place where plants keep that metadata.

The learning problem lives in *deviation* coordinates ``x = X - x_e``, ``u = U - u_e``
around an operating point ``(x_e, u_e)`` of a model given in *physical* coordinates
``(X, U)``, so that the origin is its equilibrium. An :class:`OperatingPoint` holds
``x_e``, ``u_e`` and the names and units of every state and input, converts states,
inputs, boxes and trajectories between the two coordinates, and is attached to a plant
with :func:`attach_operating_point`. Code that reports results (figures, export) reads
it back with :func:`operating_point_of`, or the plain attributes ``plant.x_e``,
``plant.u_e``, ``plant.state_names``, ``plant.state_units``, ``plant.input_names`` and
``plant.input_units`` (absent on a plant without metadata: use ``getattr``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..sets import Box
from .base import Plant

__all__ = [
    "OperatingPoint", "attach_operating_point", "operating_point_of", "ShiftedPlant",
    "equilibrium_tolerance",
]

_ATTRIBUTES = ("x_e", "u_e", "state_names", "state_units", "input_names", "input_units")


def _names(given: Sequence[str] | None, n: int, prefix: str, what: str) -> tuple[str, ...]:
    if given is None:
        return tuple(f"{prefix}{i + 1}" for i in range(n))
    out = tuple(str(s) for s in given)
    if len(out) != n:
        raise ValueError(f"plant.{what}: expected {n} entries (one per {prefix.rstrip('_')}), got {len(out)}")
    return out


def _point(given, n: int, what: str) -> np.ndarray:
    if given is None:
        return np.zeros(n)
    arr = np.asarray(given, dtype=float).reshape(-1)
    if arr.size == 1 and n != 1:
        arr = np.full(n, arr.item())
    if arr.size != n:
        raise ValueError(f"plant.{what}: expected {n} numbers to match the plant, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"plant.{what}: entries must be finite numbers, got {arr.tolist()}")
    return arr


def _add(z, offset: np.ndarray, sign: float):
    if isinstance(z, torch.Tensor):
        return z + sign * torch.as_tensor(offset, dtype=z.dtype, device=z.device)
    return np.asarray(z, dtype=float) + sign * offset


@dataclass(frozen=True, eq=False)
class OperatingPoint:
    """Operating point ``(x_e, u_e)`` and the names and units of states and inputs.

    Build it with :meth:`create`, which validates lengths and fills defaults.

    Attributes
    ----------
    x_e : ndarray, shape (nx,)
        Physical state at the operating point.
    u_e : ndarray, shape (nu,)
        Physical input that holds the plant at ``x_e`` (e.g. hover thrust).
    state_names, state_units : tuple of str, length nx
    input_names, input_units : tuple of str, length nu
    """

    x_e: np.ndarray
    u_e: np.ndarray
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]

    @classmethod
    def create(
        cls,
        nx: int,
        nu: int,
        *,
        x_e=None,
        u_e=None,
        state_names: Sequence[str] | None = None,
        state_units: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        input_units: Sequence[str] | None = None,
    ) -> OperatingPoint:
        """Validated operating point; missing entries default to zeros, ``x1..`` / ``u1..`` and ``""``.

        Raises
        ------
        ValueError
            If a length does not match ``nx`` or ``nu``, naming the field.
        """
        return cls(
            x_e=_point(x_e, nx, "x_e"),
            u_e=_point(u_e, nu, "u_e"),
            state_names=_names(state_names, nx, "x", "state_names"),
            state_units=("",) * nx if state_units is None else _names(state_units, nx, "x", "state_units"),
            input_names=_names(input_names, nu, "u", "input_names"),
            input_units=("",) * nu if input_units is None else _names(input_units, nu, "u", "input_units"),
        )

    @property
    def nx(self) -> int:
        return int(self.x_e.size)

    @property
    def nu(self) -> int:
        return int(self.u_e.size)

    def state_to_physical(self, x):
        """``X = x + x_e`` for ``x`` of shape ``(..., nx)`` (Tensor or array, type kept)."""
        return _add(x, self.x_e, 1.0)

    def state_to_deviation(self, X):
        """``x = X - x_e`` for ``X`` of shape ``(..., nx)``."""
        return _add(X, self.x_e, -1.0)

    def input_to_physical(self, u):
        """``U = u + u_e`` for ``u`` of shape ``(..., nu)``."""
        return _add(u, self.u_e, 1.0)

    def input_to_deviation(self, U):
        """``u = U - u_e`` for ``U`` of shape ``(..., nu)``."""
        return _add(U, self.u_e, -1.0)

    def trajectory_to_physical(self, traj):
        """A :class:`~nldpc.rollout.Trajectory` (``x: (m, T+1, nx)``, ``u: (m, T, nu)``) in physical units."""
        return dataclasses.replace(traj, x=self.state_to_physical(traj.x), u=self.input_to_physical(traj.u))

    def box_to_deviation(self, box: Box, *, kind: str) -> Box:
        """A box given in physical units (``kind`` ``"state"`` or ``"input"``) in deviation coordinates.

        Raises
        ------
        ValueError
            If the operating point lies outside the box (the origin of the learning problem
            must be admissible), naming the coordinate.
        """
        offset, names = (self.x_e, self.state_names) if kind == "state" else (self.u_e, self.input_names)
        sym = "x_e" if kind == "state" else "u_e"
        lo, hi = box.lower.double().numpy(), box.upper.double().numpy()
        for i in range(offset.size):
            if not lo[i] <= offset[i] <= hi[i]:
                raise ValueError(
                    f"constraints: the operating point {sym}[{i}] = {offset[i]:g} ({names[i]}) lies outside "
                    f"the physical {kind} bounds [{lo[i]:g}, {hi[i]:g}]; widen the bounds or fix plant.{sym}"
                )
        dt = torch.get_default_dtype()
        return Box(torch.as_tensor(lo - offset, dtype=dt), torch.as_tensor(hi - offset, dtype=dt))

    def to_dict(self) -> dict:
        """Plain lists and strings (for JSON sidecars)."""
        return {"x_e": self.x_e.tolist(), "u_e": self.u_e.tolist(), "state_names": list(self.state_names),
                "state_units": list(self.state_units), "input_names": list(self.input_names),
                "input_units": list(self.input_units)}


def attach_operating_point(plant: Plant, op: OperatingPoint) -> Plant:
    """Attach ``op`` to ``plant`` (in place) and return the plant.

    Sets ``plant.operating_point`` and the plain attributes ``x_e``, ``u_e`` (ndarrays),
    ``state_names``, ``state_units``, ``input_names``, ``input_units`` (tuples of str).

    Raises
    ------
    ValueError
        If the dimensions of ``op`` differ from the plant's.
    """
    if (op.nx, op.nu) != (plant.nx, plant.nu):
        raise ValueError(
            f"plant: the operating point has nx = {op.nx}, nu = {op.nu} but the plant has "
            f"nx = {plant.nx}, nu = {plant.nu}; give x_e, u_e, names and units of matching length"
        )
    object.__setattr__(plant, "operating_point", op)
    for name in _ATTRIBUTES:
        object.__setattr__(plant, name, getattr(op, name))
    return plant


def operating_point_of(plant: Plant) -> OperatingPoint:
    """The metadata attached to ``plant``, or the default (zero offset, ``x1..``, no units)."""
    op = getattr(plant, "operating_point", None)
    return op if isinstance(op, OperatingPoint) else OperatingPoint.create(plant.nx, plant.nu)


def equilibrium_tolerance(x_e: np.ndarray, u_e: np.ndarray) -> float:
    """Accepted size of ``f(x_e, u_e) - x_e`` (or ``f_c(x_e, u_e)``): round-off of the default dtype.

    ``1e-5 * (1 + max(|x_e|, |u_e|))``: above float32 round-off of a correct model, far below
    the residual of a wrong operating point (e.g. a hover thrust off by a fraction of a newton).
    """
    scale = max([1.0, *np.abs(x_e).tolist(), *np.abs(u_e).tolist()])
    return 1e-5 * scale


class ShiftedPlant(Plant):
    """A discrete-time plant given in physical coordinates, seen from its operating point.

    ``step(x, u) = F(x + x_e, u + u_e) - x_e - r`` with ``r = F(x_e, u_e) - x_e``, the
    round-off residual, removed so that ``step(0, 0) = 0`` holds exactly.

    Parameters
    ----------
    physical : Plant
        ``F(X: (batch, nx), U: (batch, nu)) -> (batch, nx)`` in physical coordinates.
    operating_point : OperatingPoint
        With ``F(x_e, u_e) = x_e``.

    Raises
    ------
    ValueError
        If ``(x_e, u_e)`` is not an equilibrium of ``F``, with the residual and the fix.
    """

    def __init__(self, physical: Plant, operating_point: OperatingPoint) -> None:
        super().__init__()
        self.physical = physical
        self.nx, self.nu = physical.nx, physical.nu
        dt = torch.get_default_dtype()
        self.register_buffer("xe", torch.as_tensor(operating_point.x_e, dtype=dt))
        self.register_buffer("ue", torch.as_tensor(operating_point.u_e, dtype=dt))
        with torch.no_grad():
            res = physical.step(self.xe[None], self.ue[None])[0] - self.xe
        tol = equilibrium_tolerance(operating_point.x_e, operating_point.u_e)
        if not torch.isfinite(res).all() or res.abs().max().item() > tol:
            raise ValueError(
                f"plant: (x_e, u_e) is not an equilibrium of the physical model: f(x_e, u_e) - x_e = "
                f"{[round(v, 6) for v in res.tolist()]} (should be 0 within {tol:.1e}); set plant.u_e to "
                "the input that holds the plant at plant.x_e (for an aircraft the hover thrust m g), "
                "or x_e to a point the plant rests at under u_e"
            )
        self.register_buffer("residual", res.detach())
        attach_operating_point(self, operating_point)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        xe, ue = self.xe.to(x), self.ue.to(u)
        return self.physical.step(x + xe, u + ue) - xe - self.residual.to(x)
