"""Discrete-time plants ``x_{k+1} = f(x_k, u_k)``: batched and differentiable.

A plant maps ``x: (batch, nx)`` and ``u: (batch, nu)`` to ``(batch, nx)`` with torch
operations only, so gradients flow through rollouts. The learning problem has its
equilibrium at the origin: ``f(0, 0) = 0`` is checked on construction of a problem.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

__all__ = ["Plant", "LinearPlant", "FunctionPlant", "plant_dtype", "probe_step"]

_NUMPY_HINTS = ("numpy", "requires grad", "item()", "detach")


class Plant(torch.nn.Module):
    """Base class of discrete-time plants; subclasses define :meth:`step`."""

    nx: int
    nu: int

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Next state.

        Parameters
        ----------
        x : Tensor, shape (batch, nx)
        u : Tensor, shape (batch, nu)

        Returns
        -------
        Tensor, shape (batch, nx)
        """
        raise NotImplementedError

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.step(x, u)

    def linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians ``(A, B)`` of ``f`` at the origin, by automatic differentiation.

        Evaluated in float64 where the plant supports it, else in its own dtype.
        """
        dtype = plant_dtype(self)
        try:
            self.to(torch.float64)
            A, B = _jacobians(self, torch.float64)
        except RuntimeError:
            self.to(dtype)
            A, B = _jacobians(self, dtype)
        finally:
            self.to(dtype)
        return A, B


def plant_dtype(plant: torch.nn.Module) -> torch.dtype:
    """Floating dtype of a plant's tensors (the default dtype if it has none)."""
    for t in (*plant.parameters(), *plant.buffers()):
        if t.is_floating_point():
            return t.dtype
    return torch.get_default_dtype()


def _jacobians(plant: Plant, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
    x0 = torch.zeros(1, plant.nx, dtype=dtype)
    u0 = torch.zeros(1, plant.nu, dtype=dtype)
    A, B = torch.autograd.functional.jacobian(lambda x, u: plant.step(x, u), (x0, u0))
    return A[0, :, 0, :].double().numpy(), B[0, :, 0, :].double().numpy()


class LinearPlant(Plant):
    """Linear plant ``x+ = A x + B u``.

    Parameters
    ----------
    A : array_like, shape (nx, nx)
    B : array_like, shape (nx, nu)
    """

    def __init__(self, A, B) -> None:
        super().__init__()
        A_t = torch.as_tensor(np.asarray(A, dtype=float), dtype=torch.get_default_dtype())
        B_t = torch.as_tensor(np.asarray(B, dtype=float), dtype=torch.get_default_dtype())
        if B_t.ndim == 1:
            B_t = B_t[:, None]
        if A_t.ndim != 2 or A_t.shape[0] != A_t.shape[1]:
            raise ValueError(f"plant.A: expected a square matrix (nx, nx), got shape {tuple(A_t.shape)}")
        if B_t.ndim != 2 or B_t.shape[0] != A_t.shape[0]:
            raise ValueError(
                f"plant.B: expected shape ({A_t.shape[0]}, nu) to match A, got {tuple(B_t.shape)}"
            )
        for name, M in (("A", A_t), ("B", B_t)):
            if not torch.isfinite(M).all():
                raise ValueError(f"plant.{name}: entries must be finite numbers")
        self.register_buffer("A", A_t)
        self.register_buffer("B", B_t)
        self.nx = int(A_t.shape[0])
        self.nu = int(B_t.shape[1])

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ self.A.T + u @ self.B.T

    def linearization(self) -> tuple[np.ndarray, np.ndarray]:
        return self.A.double().numpy().copy(), self.B.double().numpy().copy()


class FunctionPlant(Plant):
    """Plant from a user-supplied batched torch function ``f(x, u) -> x_next``.

    Parameters
    ----------
    f : callable
        ``f(x: (batch, nx), u: (batch, nu)) -> (batch, nx)``, differentiable torch code.
    nx, nu : int
        State and input dimensions.
    """

    def __init__(self, f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], *, nx: int, nu: int) -> None:
        super().__init__()
        if not callable(f):
            raise TypeError(f"FunctionPlant: f must be callable, got {type(f).__name__}")
        self.f = f
        self.nx = int(nx)
        self.nu = int(nu)
        self._probe()

    def _probe(self) -> None:
        """Check on a small batch that ``f`` is batched and differentiable."""
        x = torch.zeros(3, self.nx, requires_grad=True)
        u = torch.zeros(3, self.nu, requires_grad=True)
        with torch.enable_grad():
            try:
                y = self.f(x + 0.01, u + 0.01)
            except Exception as exc:  # noqa: BLE001 - re-raised with context
                raise ValueError(
                    f"plant function failed on a probe batch x: (3, {self.nx}), u: (3, {self.nu}): {exc}"
                ) from exc
            if not isinstance(y, torch.Tensor) or tuple(y.shape) != (3, self.nx):
                shape = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
                raise ValueError(
                    f"plant function must be batched: for x of shape (3, {self.nx}) and u of shape "
                    f"(3, {self.nu}) it must return a tensor of shape (3, {self.nx}); got {shape}"
                )
            if not y.requires_grad:
                raise ValueError(
                    "plant function is not differentiable: its output carries no gradient "
                    "(use torch operations, not numpy or .item())"
                )

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.f(x, u)


def probe_step(fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], nx: int, nu: int, *,
               what: str = "the plant's step(x, u)", x_offset=None, u_offset=None) -> None:
    """Check on a probe batch that ``fn(x, u)`` is batched, differentiable and row-wise.

    Parameters
    ----------
    fn : callable
        ``fn(x: (batch, nx), u: (batch, nu)) -> (batch, nx)``.
    nx, nu : int
    what : str, keyword-only
        How to name ``fn`` in messages.
    x_offset, u_offset : array_like, optional, keyword-only
        Centre of the probe batch (the operating point for physical-coordinate models).

    Raises
    ------
    ValueError
        Naming what failed (exception, output shape, no gradient to ``x`` or ``u``,
        rows that depend on other rows, non-finite values) and how to fix it.
    """
    gen = torch.Generator().manual_seed(1234)
    dtype = torch.get_default_dtype()
    x0 = 0.05 * torch.randn(3, nx, generator=gen, dtype=dtype)
    u0 = 0.05 * torch.randn(3, nu, generator=gen, dtype=dtype)
    if x_offset is not None:
        x0 = x0 + torch.as_tensor(np.asarray(x_offset, float), dtype=dtype)
    if u_offset is not None:
        u0 = u0 + torch.as_tensor(np.asarray(u_offset, float), dtype=dtype)
    x, u = x0.clone().requires_grad_(True), u0.clone().requires_grad_(True)
    fix = "write it with torch operations on whole batches (no numpy, .item(), .detach() or Python loops over rows)"
    with torch.enable_grad():
        try:
            y = fn(x, u)
        except Exception as exc:  # noqa: BLE001 - re-raised with context
            hint = ("; it looks non-differentiable: " + fix) if any(h in str(exc) for h in _NUMPY_HINTS) else (
                f"; it must accept x of shape (batch, {nx}) and u of shape (batch, {nu})")
            raise ValueError(
                f"{what} failed on a probe batch x: (3, {nx}), u: (3, {nu}): {type(exc).__name__}: {exc}{hint}"
            ) from exc
        if not isinstance(y, torch.Tensor) or tuple(y.shape) != (3, nx):
            got = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
            raise ValueError(
                f"{what} is not batched: for x of shape (3, {nx}) and u of shape (3, {nu}) it must return a "
                f"tensor of shape (3, {nx}), got {got}; {fix}"
            )
        if not torch.isfinite(y).all():
            raise ValueError(f"{what} returned non-finite values on a probe batch near the operating point")
        if not y.requires_grad:
            raise ValueError(f"{what} is not differentiable: its output carries no gradient; {fix}")
        gx, gu = torch.autograd.grad(y.sum(), (x, u), allow_unused=True)
    for name, g in (("x", gx), ("u", gu)):
        if g is None:
            raise ValueError(
                f"{what} is not differentiable in {name}: no gradient flows from its output to {name} "
                f"(a plant must depend on {name} through torch operations); {fix}"
            )
    with torch.no_grad():
        rows = torch.cat([fn(x0[i:i + 1], u0[i:i + 1]) for i in range(3)])
    if not torch.allclose(rows, y.detach(), rtol=1e-4, atol=1e-5):
        raise ValueError(
            f"{what} mixes samples of a batch: row i of its output must depend only on row i of x and u, "
            f"but a batch of 3 and the 3 rows one at a time give different results; {fix}"
        )
