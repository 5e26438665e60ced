"""The planar vertical take-off and landing (PVTOL) aircraft, Astrom & Murray, *Feedback Systems*, Ex. 3.12.

States ``(x, y, theta, xdot, ydot, thetadot)`` (m, m, rad, m/s, m/s, rad/s), inputs the
thruster forces ``(F1, F2)`` (N): ``F1`` sideways in the body frame at distance ``r``
below the centre of mass, ``F2`` along the body's vertical axis::

    m xddot     = F1 cos(theta) - F2 sin(theta) - c xdot
    m yddot     = F1 sin(theta) + F2 cos(theta) - m g - c ydot
    J thetaddot = r F1

The operating point is hover: ``theta = 0``, zero velocities, ``F1 = 0``, ``F2 = m g``
(the position is arbitrary). The learning problem's inputs are the deviations from hover
thrust, ``u = (F1, F2 - m g)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .continuous import ContinuousLinearPlant, ContinuousPlant
from .operating_point import OperatingPoint
from .pvtol_rk4 import HoverRK4, rk4_transposed

__all__ = [
    "PVTOLParameters", "pvtol_dynamics", "pvtol_linearization", "pvtol_operating_point",
    "pvtol_linear_plant", "pvtol_nonlinear_plant", "PVTOL_STATE_NAMES", "PVTOL_STATE_UNITS",
    "PVTOL_INPUT_NAMES", "PVTOL_INPUT_UNITS", "HoverPVTOLPlant",
]

PVTOL_STATE_NAMES = ("x", "y", "theta", "xdot", "ydot", "thetadot")
PVTOL_STATE_UNITS = ("m", "m", "rad", "m/s", "m/s", "rad/s")
PVTOL_INPUT_NAMES = ("F1", "F2")
PVTOL_INPUT_UNITS = ("N", "N")


@dataclass(frozen=True)
class PVTOLParameters:
    """Physical constants of the aircraft (defaults: Astrom & Murray, Example 3.12).

    Attributes
    ----------
    m : float
        Mass, kg.
    J : float
        Moment of inertia about the pitch axis, kg m^2.
    r : float
        Distance from the centre of mass to the point where the forces act, m.
    g : float
        Gravitational acceleration, m/s^2.
    c : float
        Viscous damping coefficient, N s/m.
    """

    m: float = 4.0
    J: float = 0.0475
    r: float = 0.25
    g: float = 9.8
    c: float = 0.05

    def __post_init__(self) -> None:
        for name in ("m", "J", "r", "g"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"plant.kwargs.{name}: expected a finite number > 0, got {v!r}")
        if not (isinstance(self.c, int | float) and math.isfinite(self.c) and self.c >= 0):
            raise ValueError(f"plant.kwargs.c: expected a finite number >= 0, got {self.c!r}")

    @property
    def hover_thrust(self) -> float:
        """``m g``, the thrust ``F2`` that holds the aircraft level, N."""
        return self.m * self.g


def pvtol_dynamics(X: torch.Tensor, U: torch.Tensor, params: PVTOLParameters = PVTOLParameters()) -> torch.Tensor:
    """Physical-coordinate dynamics ``dX/dt = f_c(X, U)``.

    Parameters
    ----------
    X : Tensor, shape (batch, 6)
        ``(x, y, theta, xdot, ydot, thetadot)``.
    U : Tensor, shape (batch, 2)
        Thrusts ``(F1, F2)`` in newtons.
    params : PVTOLParameters

    Returns
    -------
    Tensor, shape (batch, 6)
    """
    p = params
    th, xd, yd, thd = X[:, 2], X[:, 3], X[:, 4], X[:, 5]
    F1, F2 = U[:, 0], U[:, 1]
    s, co = torch.sin(th), torch.cos(th)
    xdd = (F1 * co - F2 * s - p.c * xd) / p.m
    ydd = (F1 * s + F2 * co - p.m * p.g - p.c * yd) / p.m
    thdd = p.r * F1 / p.J
    return torch.stack([xd, yd, thd, xdd, ydd, thdd], dim=-1)


def _hover_deviation_dynamics(params: PVTOLParameters):
    """``dx/dt`` in deviations from hover, with ``u = (F1, F2 - m g)``, free of the ``m g`` cancellation.

    With ``s = sin(theta)`` and ``q = sin^2(theta / 2)`` (so ``cos(theta) = 1 - 2 q``, exact near
    hover), every term is a constant times one of ``x, u, u s, u q, s, q``, and the derivative is the
    one product ``[x, u, u s, u q, s, q] @ M``: 9 tensor operations instead of the 29 of the
    term-by-term form of the same function. A training rollout's operations act on tiny batches
    and cost their dispatch and autograd node, not their arithmetic, so the count is the cost
    (``benchmarks/plant_step.py``).
    """
    p = params
    A, B = pvtol_linearization(p)
    M = np.zeros((14, 6))
    M[:6], M[6:8] = A.T, B.T
    M[2, 3] = 0.0  # the linear -g theta of xddot is the -g sin(theta) below
    M[8, 4], M[9, 3] = 1.0 / p.m, -1.0 / p.m  # u s: (u1 sin, -u2 sin) / m into (ydd, xdd)
    M[10, 3] = M[11, 4] = -2.0 / p.m  # u q: the thrusts' (cos(theta) - 1) u / m
    M[12, 3] = -p.g  # s: gravity along x
    M[13, 4] = -2.0 * p.g  # q: g (cos(theta) - 1) along y
    W = torch.as_tensor(M, dtype=torch.float64)

    def f(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th = x[:, 2:3]
        s = torch.sin(th)
        half = torch.sin(0.5 * th)
        q = half * half
        return torch.cat([x, u, u * s, u * q, s, q], 1) @ W.to(x)

    f.W = W  # the matrix, for the transposed RK4 interval (nldpc.plants.pvtol_rk4)
    return f


class HoverPVTOLPlant(ContinuousPlant):
    """The nonlinear PVTOL in deviations from hover: a :class:`ContinuousPlant` of
    :func:`_hover_deviation_dynamics` whose RK4 step, on plain 2-D tensors, runs
    :func:`~nldpc.plants.pvtol_rk4.rk4_transposed` (the same function in the ``(6, batch)`` layout,
    equal to rounding: the interval 2.4 x faster), and where gradients are recorded
    :class:`~nldpc.plants.pvtol_rk4.HoverRK4` (those values, a hand-written reverse pass). Euler, and a
    traced or symbolic call such as the verifier's, run the formula
    (``benchmarks/plant_step.py`` times them)."""

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        # Plain tensors only: the verifier's fx trace passes proxies, and must record the formula.
        if (self.method == "rk4" and type(x) is torch.Tensor and type(u) is torch.Tensor
                and x.dim() == 2 and u.dim() == 2 and x.dtype == u.dtype):
            if torch.is_grad_enabled() and (x.requires_grad or u.requires_grad):
                return HoverRK4.apply(x, u, self.f, self.dt, self.substeps)
            return rk4_transposed(x, u, self.f.W, self.dt, self.substeps)
        return super().step(x, u)


def pvtol_linearization(params: PVTOLParameters = PVTOLParameters()) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(A_c, B_c)`` of :func:`pvtol_dynamics` at hover.

    Returns
    -------
    A_c : ndarray, shape (6, 6)
    B_c : ndarray, shape (6, 2)
    """
    p = params
    A = np.zeros((6, 6))
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, 2] = -p.g
    A[3, 3] = A[4, 4] = -p.c / p.m
    B = np.zeros((6, 2))
    B[3, 0] = B[4, 1] = 1.0 / p.m
    B[5, 0] = p.r / p.J
    return A, B


def pvtol_operating_point(params: PVTOLParameters = PVTOLParameters(), *, x_e=None, u_e=None) -> OperatingPoint:
    """Hover (or the given ``x_e``, ``u_e``) with the aircraft's state and input names and units."""
    return OperatingPoint.create(
        6, 2, x_e=x_e, u_e=(0.0, params.hover_thrust) if u_e is None else u_e,
        state_names=PVTOL_STATE_NAMES, state_units=PVTOL_STATE_UNITS,
        input_names=PVTOL_INPUT_NAMES, input_units=PVTOL_INPUT_UNITS,
    )


def pvtol_linear_plant(*, dt: float = 0.2, discretization: str = "zoh", x_e=None,
                       params: PVTOLParameters = PVTOLParameters()) -> ContinuousLinearPlant:
    """The linearization at hover, sampled every ``dt`` seconds.

    Parameters
    ----------
    dt : float, keyword-only
        Sampling time, s (the paper's 0.2).
    discretization : {"zoh", "euler"}, keyword-only
        Exact zero-order hold (default) or forward Euler (what the paper's authors' code used).
    x_e : array_like, shape (6,), optional, keyword-only
        Hover point in physical units (position only; angle and velocities must be 0).
    params : PVTOLParameters, keyword-only

    Returns
    -------
    ContinuousLinearPlant
        In deviations from hover; ``plant.u_e = (0, m g)``.
    """
    op = pvtol_operating_point(params, x_e=x_e)
    _require_hover_state(op.x_e)
    A_c, B_c = pvtol_linearization(params)
    return ContinuousLinearPlant(A_c, B_c, dt=dt, method=discretization, operating_point=op)


def pvtol_nonlinear_plant(*, dt: float = 0.2, substeps: int = 4, discretization: str = "rk4", x_e=None, u_e=None,
                          params: PVTOLParameters = PVTOLParameters()) -> ContinuousPlant:
    """The full nonlinear model, integrated with RK4 over each interval of ``dt`` seconds.

    Parameters
    ----------
    dt : float, keyword-only
    substeps : int, keyword-only
        RK4 steps per control interval.
    discretization : {"rk4", "euler"}, keyword-only
    x_e, u_e : array_like, optional, keyword-only
        Operating point in physical units (default hover at the origin, ``u_e = (0, m g)``);
        a point that is not an equilibrium is rejected.
    params : PVTOLParameters, keyword-only

    Returns
    -------
    ContinuousPlant
        In deviations from the operating point.
    """
    op = pvtol_operating_point(params, x_e=x_e, u_e=u_e)
    hover = np.allclose(op.x_e[2:], 0.0) and np.allclose(op.u_e, (0.0, params.hover_thrust), rtol=0, atol=1e-9)
    if hover:
        return HoverPVTOLPlant(_hover_deviation_dynamics(params), nx=6, nu=2, dt=dt, substeps=substeps,
                               method=discretization, operating_point=op, coordinates="deviation")

    def f(X: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
        return pvtol_dynamics(X, U, params)

    return ContinuousPlant(f, nx=6, nu=2, dt=dt, substeps=substeps, method=discretization,
                           operating_point=op, coordinates="physical")


def _require_hover_state(x_e: np.ndarray) -> None:
    if not np.allclose(x_e[2:], 0.0):
        raise ValueError(
            f"plant.x_e: the PVTOL linearization is at hover, with theta and the velocities 0; got x_e = "
            f"{x_e.tolist()} (only the position x, y may be non-zero)"
        )
