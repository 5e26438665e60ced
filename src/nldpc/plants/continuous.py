"""Continuous-time models and their discretization, batched and differentiable in torch.

* Linear ``dx/dt = A_c x + B_c u``: exact zero-order hold (ZOH, the input held over each
  interval) by one matrix exponential, ``expm([[A_c, B_c], [0, 0]] dt)``; forward Euler
  ``A = I + dt A_c``, ``B = dt B_c`` as an option (:func:`discretize_linear`,
  :class:`ContinuousLinearPlant`).
* Nonlinear ``dx/dt = f_c(x, u)``: fixed-step classical Runge-Kutta (RK4) or forward
  Euler with ``substeps`` steps per control interval, the input held constant
  (:func:`integrate`, :class:`ContinuousPlant`).

Everything is torch code: gradients flow to states, inputs and (for the linear case) to
``A_c``, ``B_c`` and ``dt``; leading batch dimensions are kept.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from .base import LinearPlant, Plant
from .operating_point import OperatingPoint, attach_operating_point, equilibrium_tolerance

__all__ = [
    "discretize_linear", "integrate", "ContinuousLinearPlant", "ContinuousPlant",
    "LINEAR_METHODS", "NONLINEAR_METHODS",
]

LINEAR_METHODS = ("zoh", "euler")
NONLINEAR_METHODS = ("rk4", "euler")

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _check_dt(dt) -> None:
    v = float(dt.detach().max()) if isinstance(dt, torch.Tensor) else float(dt)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"plant.dt: the sampling time must be a finite number > 0 seconds, got {dt!r}")


def discretize_linear(A_c, B_c, dt, *, method: str = "zoh") -> tuple[torch.Tensor, torch.Tensor]:
    """Discrete ``(A, B)`` of ``dx/dt = A_c x + B_c u`` sampled every ``dt`` seconds.

    Parameters
    ----------
    A_c : array_like or Tensor, shape (..., nx, nx)
    B_c : array_like or Tensor, shape (..., nx, nu)
    dt : float or Tensor, shape (...) or ()
        Sampling time in seconds.
    method : {"zoh", "euler"}, keyword-only
        Exact zero-order hold, or forward Euler ``(I + dt A_c, dt B_c)``.

    Returns
    -------
    A : Tensor, shape (..., nx, nx)
    B : Tensor, shape (..., nx, nu)
        In the dtype of the inputs (float64 for numpy inputs); differentiable in
        ``A_c``, ``B_c`` and ``dt``.

    Examples
    --------
    >>> A, B = discretize_linear([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], 0.1)
    >>> [round(v, 6) for v in B[:, 0].tolist()]
    [0.005, 0.1]
    """
    if method not in LINEAR_METHODS:
        raise ValueError(f"plant.discretization: expected one of {LINEAR_METHODS} for a linear model, got {method!r}")
    A_c = A_c if isinstance(A_c, torch.Tensor) else torch.as_tensor(np.asarray(A_c, dtype=float))
    B_c = B_c if isinstance(B_c, torch.Tensor) else torch.as_tensor(np.asarray(B_c, dtype=float))
    if B_c.ndim == 1:
        B_c = B_c[:, None]
    nx, nu = A_c.shape[-1], B_c.shape[-1]
    if A_c.shape[-2] != nx or B_c.shape[-2] != nx:
        raise ValueError(
            f"plant: A_c must be square (nx, nx) and B_c (nx, nu) with the same nx; "
            f"got A_c {tuple(A_c.shape)}, B_c {tuple(B_c.shape)}"
        )
    _check_dt(dt)
    dt_t = torch.as_tensor(dt, dtype=A_c.dtype, device=A_c.device)
    dt_m = dt_t[..., None, None]
    if method == "euler":
        eye = torch.eye(nx, dtype=A_c.dtype, device=A_c.device)
        return eye + dt_m * A_c, dt_m * B_c
    batch = torch.broadcast_shapes(A_c.shape[:-2], B_c.shape[:-2], dt_t.shape)
    top = torch.cat([A_c.expand(*batch, nx, nx), B_c.expand(*batch, nx, nu)], dim=-1)
    M = torch.cat([top, torch.zeros(*batch, nu, nx + nu, dtype=A_c.dtype, device=A_c.device)], dim=-2)
    E = torch.linalg.matrix_exp(M * dt_m)
    return E[..., :nx, :nx], E[..., :nx, nx:]


def integrate(f: Dynamics, x: torch.Tensor, u: torch.Tensor, dt: float, *, substeps: int = 1,
              method: str = "rk4") -> torch.Tensor:
    """State after ``dt`` seconds of ``dx/dt = f(x, u)`` with ``u`` held constant.

    Parameters
    ----------
    f : callable
        ``f(x: (batch, nx), u: (batch, nu)) -> (batch, nx)``, batched torch code.
    x : Tensor, shape (batch, nx)
    u : Tensor, shape (batch, nu)
    dt : float
        Length of the interval in seconds.
    substeps : int, keyword-only
        Fixed steps of length ``dt / substeps``.
    method : {"rk4", "euler"}, keyword-only
        Classical fourth-order Runge-Kutta or forward Euler.

    Returns
    -------
    Tensor, shape (batch, nx)
    """
    h = float(dt) / int(substeps)
    # torch.add(a, b, alpha=c) is a + c b in one operation: in a training rollout every
    # operation on the small batch costs its dispatch and an autograd node (7 per RK4 step, not 13).
    for _ in range(int(substeps)):
        k1 = f(x, u)
        if method == "euler":
            x = torch.add(x, k1, alpha=h)
            continue
        k2 = f(torch.add(x, k1, alpha=0.5 * h), u)
        k3 = f(torch.add(x, k2, alpha=0.5 * h), u)
        k4 = f(torch.add(x, k3, alpha=h), u)
        x = torch.add(x, torch.add(torch.add(k1, k2, alpha=2.0), torch.add(k4, k3, alpha=2.0)), alpha=h / 6.0)
    return x


class ContinuousLinearPlant(LinearPlant):
    """Linear plant from ``dx/dt = A_c x + B_c u`` sampled every ``dt`` seconds.

    A :class:`~nldpc.LinearPlant` (so LQR and the QP baselines apply) that also keeps its
    continuous-time model. The matrices are in deviation coordinates: for a model
    linearized at an operating point, ``operating_point`` only records ``(x_e, u_e)``,
    names and units for reporting and for constraints given in physical units.

    Parameters
    ----------
    A_c : array_like, shape (nx, nx)
    B_c : array_like, shape (nx, nu)
    dt : float, keyword-only
        Sampling time in seconds.
    method : {"zoh", "euler"}, keyword-only
    operating_point : OperatingPoint, optional, keyword-only

    Attributes
    ----------
    A_c, B_c : ndarray
    dt : float
    method : str
    """

    def __init__(self, A_c, B_c, *, dt: float, method: str = "zoh",
                 operating_point: OperatingPoint | None = None) -> None:
        A, B = discretize_linear(A_c, B_c, dt, method=method)
        super().__init__(A.numpy(), B.numpy())
        self.A_c = np.asarray(A_c, dtype=float)
        self.B_c = np.asarray(B_c, dtype=float).reshape(self.nx, self.nu)
        self.dt, self.method = float(dt), method
        if operating_point is not None:
            attach_operating_point(self, operating_point)


class ContinuousPlant(Plant):
    """Nonlinear plant ``dx/dt = f_c(x, u)`` integrated over each control interval.

    Parameters
    ----------
    f : callable
        ``f(x: (batch, nx), u: (batch, nu)) -> dx/dt: (batch, nx)``, batched and
        differentiable torch code, in the coordinates named by ``coordinates``.
    nx, nu : int, keyword-only
    dt : float, keyword-only
        Control interval in seconds (the input is held over it).
    substeps : int, keyword-only
        Integration steps per interval.
    method : {"rk4", "euler"}, keyword-only
    operating_point : OperatingPoint, optional, keyword-only
    coordinates : {"physical", "deviation"}, keyword-only
        ``"physical"``: ``f`` takes physical ``(X, U)`` and the plant integrates
        ``f(x + x_e, u + u_e) - f(x_e, u_e)`` (the last term is round-off, checked to be
        below :func:`~nldpc.plants.operating_point.equilibrium_tolerance`). ``"deviation"``: ``f``
        already has its equilibrium at the origin; the operating point is metadata only.

    Raises
    ------
    ValueError
        If ``(x_e, u_e)`` is not an equilibrium, or ``f`` is not batched and differentiable.
    """

    def __init__(self, f: Dynamics, *, nx: int, nu: int, dt: float, substeps: int = 1, method: str = "rk4",
                 operating_point: OperatingPoint | None = None, coordinates: str = "physical") -> None:
        super().__init__()
        from .base import probe_step

        if not callable(f):
            raise TypeError(f"ContinuousPlant: f must be callable, got {type(f).__name__}")
        if method not in NONLINEAR_METHODS:
            raise ValueError(f"plant.discretization: expected one of {NONLINEAR_METHODS} for a nonlinear model, "
                             f"got {method!r}")
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"plant.substeps: expected an integer >= 1, got {substeps!r}")
        if coordinates not in ("physical", "deviation"):
            raise ValueError(f"coordinates: expected 'physical' or 'deviation', got {coordinates!r}")
        _check_dt(dt)
        self.f, self.nx, self.nu = f, int(nx), int(nu)
        self.dt, self.substeps, self.method = float(dt), int(substeps), method
        op = operating_point or OperatingPoint.create(self.nx, self.nu)
        self.shifted = coordinates == "physical" and bool(np.any(op.x_e) or np.any(op.u_e))
        dtype = torch.get_default_dtype()
        self.register_buffer("xe", torch.as_tensor(op.x_e, dtype=dtype))
        self.register_buffer("ue", torch.as_tensor(op.u_e, dtype=dtype))
        self.register_buffer("residual", torch.zeros(self.nx, dtype=dtype))
        probe_step(f, self.nx, self.nu, what="the continuous-time dynamics f_c(x, u)",
                   x_offset=op.x_e if self.shifted else None, u_offset=op.u_e if self.shifted else None)
        with torch.no_grad():
            res = f(self.xe[None], self.ue[None])[0] if self.shifted else f(
                torch.zeros(1, self.nx, dtype=dtype), torch.zeros(1, self.nu, dtype=dtype))[0]
        tol = equilibrium_tolerance(op.x_e, op.u_e)
        if not torch.isfinite(res).all() or res.abs().max().item() > tol:
            where = "f_c(x_e, u_e)" if self.shifted else "f_c(0, 0)"
            raise ValueError(
                f"plant: the operating point is not an equilibrium: {where} = "
                f"{[round(v, 6) for v in res.tolist()]} (should be 0 within {tol:.1e}); give plant.x_e and "
                "plant.u_e such that the model rests there (for an aircraft: level attitude and the hover "
                "thrust m g), and the library shifts the model to the origin"
            )
        if self.shifted:
            self.residual = res.detach().clone()
        if operating_point is not None:
            attach_operating_point(self, op)

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``dx/dt`` in deviation coordinates, shape ``(batch, nx)``."""
        if not self.shifted:
            return self.f(x, u)
        return self.f(x + self.xe.to(x), u + self.ue.to(u)) - self.residual.to(x)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return integrate(self.derivative, x, u, self.dt, substeps=self.substeps, method=self.method)
