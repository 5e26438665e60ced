"""The plane the state-space figures are drawn on: two coordinates, the others held fixed.

For ``nx = 2`` the plane is the whole state space. For ``nx > 2`` it is a 2-D slice
through two chosen coordinates with every other coordinate fixed (at the origin by
default), and the figures say so in their titles.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ._common import state_labels

__all__ = ["PlaneSlice", "default_plane", "default_dims"]


@dataclass(frozen=True, eq=False)
class PlaneSlice:
    """A rectangle in the plane of coordinates ``dims``, the others fixed at ``center``.

    Attributes
    ----------
    dims : (int, int)
        0-based indices of the horizontal and vertical coordinates.
    center : ndarray, shape (nx,)
        The state whose other coordinates are held fixed (its ``dims`` entries are ignored).
    xlim, ylim : (float, float)
        Extent of the rectangle in the two coordinates.
    """

    dims: tuple[int, int]
    center: np.ndarray
    xlim: tuple[float, float]
    ylim: tuple[float, float]

    def __post_init__(self) -> None:
        i, j = self.dims
        n = np.asarray(self.center).shape[0]
        if i == j or not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"plane dims must be two different indices in 0..{n - 1}, got {self.dims}")
        for lim in (self.xlim, self.ylim):
            if not (np.isfinite(lim).all() and lim[0] < lim[1]):
                raise ValueError(f"plane limits must be finite and increasing, got {lim}")

    @property
    def nx(self) -> int:
        return int(np.asarray(self.center).shape[0])

    @property
    def is_slice(self) -> bool:
        """Whether coordinates outside the plane exist (``nx > 2``)."""
        return self.nx > 2

    def lift(self, pts: np.ndarray) -> np.ndarray:
        """Plane points ``(m, 2)`` to states ``(m, nx)`` with the other coordinates at ``center``."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        X = np.tile(np.asarray(self.center, dtype=float), (pts.shape[0], 1))
        X[:, self.dims[0]] = pts[:, 0]
        X[:, self.dims[1]] = pts[:, 1]
        return X

    def grid(self, n: int, *, shrink: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A regular ``n x n`` grid over the rectangle (shrunk about its centre by ``shrink``).

        Returns
        -------
        XX, YY : ndarray, shape (n, n)
            Plane coordinates, ``XX[r, c]`` varies with ``c``.
        X : ndarray, shape (n * n, nx)
            The lifted states, row ``r * n + c``.
        """
        (a, b), (c, d) = self.xlim, self.ylim
        mx, my = (a + b) / 2, (c + d) / 2
        hx, hy = shrink * (b - a) / 2, shrink * (d - c) / 2
        XX, YY = np.meshgrid(np.linspace(mx - hx, mx + hx, n), np.linspace(my - hy, my + hy, n))
        return XX, YY, self.lift(np.stack([XX.ravel(), YY.ravel()], 1))

    def description(self, names: list[str]) -> str:
        """E.g. ``"slice through (xdot, ydot); x = 0, y = 0, ... fixed"`` (empty for ``nx = 2``)."""
        if not self.is_slice:
            return ""
        i, j = self.dims
        fixed = ", ".join(f"{names[k]} = {self.center[k]:g}" for k in range(self.nx) if k not in (i, j))
        return f"2-D slice through ({names[i]}, {names[j]}); fixed: {fixed}"


_VELOCITY = (re.compile(r"^(x|y)_?dot$|^d(x|y)$|^v_?(x|y)$|^(x|y)_?vel", re.I),)


def default_dims(run) -> tuple[int, int]:
    """The coordinates a figure shows by default.

    ``(0, 1)`` for ``nx = 2``. For ``nx > 2``: the plant's or config's ``plot_dims`` if
    set, else the horizontal and vertical velocities when the state names mark them
    (``xdot``/``ydot``, ``vx``/``vy``: the PVTOL slice of the paper), else ``(0, 1)``.
    """
    nx = run.problem.nx
    for src in (run.problem.plant, getattr(run.config, "plant", None), run.config):
        dims = getattr(src, "plot_dims", None)
        if dims is not None and len(dims) == 2:
            return int(dims[0]), int(dims[1])
    if nx > 2:
        names, _, _ = state_labels(run)
        vel = [k for k, n in enumerate(names) if _VELOCITY[0].search(n.strip())]
        if len(vel) >= 2:
            return vel[0], vel[1]
    return 0, 1


def _region(run) -> np.ndarray:
    """Half-widths ``(nx,)`` of the region the metrics are reported on, inside the state box."""
    nx = run.problem.nx
    ec = run.config.evaluation
    if getattr(ec, "regions", None) is not None:  # per-state bounds (or files of states)
        from ..run.regions import region_half_widths

        half = region_half_widths(ec, nx)
    else:
        half = np.full(nx, float(max(getattr(ec, "boxes", None) or (1.0,))))
    box = getattr(run.problem, "state_set", None)
    lo, hi = getattr(box, "lower", None), getattr(box, "upper", None)
    if lo is not None and hi is not None:
        lim = np.minimum(np.abs(np.asarray(lo, float)), np.abs(np.asarray(hi, float)))
        half = np.minimum(half, np.where(np.isfinite(lim) & (lim > 0), lim, np.inf))
    return half


def default_plane(run, *, dims: tuple[int, int] | None = None, center: np.ndarray | None = None,
                  extent: float | tuple[float, float] | None = None, which: str = "region") -> PlaneSlice:
    """The default plane of a run's state-space figures.

    Parameters
    ----------
    run : TrainedRun
    dims : (int, int), keyword-only
        0-based coordinates; default :func:`default_dims`.
    center : ndarray, shape (nx,), keyword-only
        Values of the fixed coordinates; default the origin.
    extent : float or (float, float), keyword-only
        Half-widths of the rectangle in the two coordinates (centred on ``center``).
    which : {"region", "box"}, keyword-only
        Default extent: the largest evaluation box (``"region"``, clipped to the state
        box), or the state box with a 6 % margin (``"box"``; falls back to the region
        where the box is unbounded).

    Returns
    -------
    PlaneSlice
    """
    nx = run.problem.nx
    dims = tuple(int(d) for d in (dims or default_dims(run)))
    c = np.zeros(nx) if center is None else np.asarray(center, dtype=float).reshape(nx)
    if extent is not None:
        hx, hy = (float(extent), float(extent)) if np.isscalar(extent) else tuple(map(float, extent))
        return PlaneSlice(dims, c, (c[dims[0]] - hx, c[dims[0]] + hx), (c[dims[1]] - hy, c[dims[1]] + hy))
    half = _region(run)
    lims = [(c[d] - half[d], c[d] + half[d]) for d in dims]
    if which == "box":
        box = run.problem.state_set
        lo, hi = np.asarray(box.lower, float), np.asarray(box.upper, float)
        for k, d in enumerate(dims):
            if np.isfinite(lo[d]) and np.isfinite(hi[d]):
                m = 0.06 * (hi[d] - lo[d])
                lims[k] = (lo[d] - m, hi[d] + m)
    elif which != "region":
        raise ValueError(f"which: expected 'region' or 'box', got {which!r}")
    return PlaneSlice(dims, c, lims[0], lims[1])
