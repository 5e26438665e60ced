"""Regions of states as users state them: cubes, per-state bounds, files of states.

A region (``evaluation.regions``, ``training.lyapunov_region``; the region of initial states
is ``initial_states.low`` / ``high``) is written in TOML as

* a number ``b``: the cube ``|x_i| <= b``, as before;
* a table of per-state bounds, ``{ lower = [-0.5, -1.0], upper = [0.5, 1.0] }`` (a number for
  ``lower`` or ``upper`` broadcasts to every state);
* for evaluation only, a file of states, ``{ file = "held_out.npy" }``: a ``.npy`` array or a
  ``.csv`` table (comma separated, ``#`` comments, an optional header line) of shape
  ``(k, nx)``, used as the ``k`` initial states themselves. A relative path is taken from the
  working directory (like a plant file).

All states are deviations from the operating point (the coordinates the state box is in
after the shift of ``constraints_in = "physical"``). The config loader checks the form of
each region (:func:`nldpc.run.config.load_config`); the functions here check it against the
plant's dimension and draw or read the states. Drawing is vectorized and seeded: ``count``
states uniform in the box from their own generator.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from ..evaluation import uniform_box_states
from ..sets import Box
from .build import _vec
from .config import ConfigError, EvaluationConfig

__all__ = ["evaluation_regions", "region_box", "region_label", "region_states", "load_states_file",
           "check_regions", "region_half_widths"]


def evaluation_regions(ec: EvaluationConfig) -> tuple:
    """The regions evaluated: ``ec.regions`` when given, else the cubes of ``ec.boxes``."""
    return tuple(ec.regions) if ec.regions is not None else tuple(float(b) for b in ec.boxes)


def _bounds(value, nx: int, where: str) -> torch.Tensor:
    return _vec(value, nx, where, what=" (one per state of the plant)", finite=True)


def region_box(spec, nx: int, *, where: str = "region") -> Box:
    """The box of a region given as a number (cube) or as ``{lower, upper}``.

    Raises
    ------
    ConfigError
        If the bounds are not one per state (or one for all), not finite, or ``lower > upper``;
        or ``spec`` is a file of states (it has no box).
    """
    if isinstance(spec, dict):
        if "file" in spec:
            raise ConfigError(f"{where}: a file of states has no box; give lower and upper here")
        lo = _bounds(spec["lower"], nx, f"{where}.lower")
        hi = _bounds(spec["upper"], nx, f"{where}.upper")
        bad = torch.nonzero(lo > hi).flatten().tolist()
        if bad:
            i = bad[0]
            raise ConfigError(f"{where}: lower[{i}] = {lo[i].item()} is above upper[{i}] = {hi[i].item()}")
        return Box(lo, hi)
    if isinstance(spec, bool) or not isinstance(spec, int | float | np.floating | np.integer):
        raise ConfigError(f"{where}: expected a number (the cube |x_i| <= b) or a table of bounds, got {spec!r}")
    b = float(spec)
    if not (np.isfinite(b) and b > 0):
        raise ConfigError(f"{where}: expected a half-width > 0, got {spec!r}")
    return Box.symmetric(b, nx)


def region_label(spec) -> str:
    """A short label: ``"|x_i| <= 4"``, ``"x in [-1, 1] x [-2, 2]"`` or ``"file held_out.npy"``."""
    if isinstance(spec, dict):
        if "file" in spec:
            return f"file {spec['file']}"
        lo = np.atleast_1d(np.asarray(spec["lower"], float))
        hi = np.atleast_1d(np.asarray(spec["upper"], float))
        lo, hi = np.broadcast_arrays(lo, hi)
        return "x in " + " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo, hi, strict=True))
    return f"|x_i| <= {float(spec):g}"


def load_states_file(path: str | Path, nx: int, *, where: str = "file") -> torch.Tensor:
    """Read a ``.npy`` or ``.csv`` file of initial states, checked: shape ``(k, nx)``, ``k >= 1``, finite.

    ``.npy`` files are read with ``allow_pickle=False`` (plain arrays only, nothing unpickled).

    Returns
    -------
    Tensor, shape (k, nx)
        In the default dtype.

    Raises
    ------
    ConfigError
        Naming ``where`` and the file: missing, unreadable, not numeric, of the wrong shape, or
        with a non-finite entry (its row and column).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{where}: no such file of states: {p}")
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif suffix == ".csv":
            arr = _read_csv(p)
        else:
            raise ConfigError(f"{where}: expected a .npy or .csv file, got {p}")
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{where}: cannot read {p} as a {suffix} array of numbers: {exc}") from None
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ConfigError(f"{where}: {p} holds {arr.dtype} values; expected real numbers")
    if arr.ndim != 2 or arr.shape[1] != nx or arr.shape[0] < 1:
        raise ConfigError(f"{where}: {p} has shape {tuple(arr.shape)}; expected (k, {nx}): k >= 1 states "
                          f"(rows) of the plant's {nx} state coordinates (columns)")
    arr = arr.astype(float)
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        r, c = bad[0]
        raise ConfigError(f"{where}: {p} row {r}, column {c} is {arr[r, c]}; every state must be finite")
    return torch.as_tensor(arr, dtype=torch.get_default_dtype())


def _read_csv(p: Path) -> np.ndarray:
    """Comma-separated numbers; ``#`` comments; the first line may be a header of names."""
    try:
        return np.loadtxt(p, delimiter=",", comments="#", ndmin=2)
    except ValueError:
        return np.loadtxt(p, delimiter=",", comments="#", ndmin=2, skiprows=1)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file of states, recorded beside the metrics made from it."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def region_states(spec, nx: int, *, count: int, seed: int, where: str = "region") -> torch.Tensor:
    """The initial states of a region: ``count`` uniform in its box (seeded), or the file's states.

    Returns
    -------
    Tensor, shape (count, nx) or (k, nx)
    """
    if isinstance(spec, dict) and "file" in spec:
        return load_states_file(spec["file"], nx, where=f"{where}.file")
    return uniform_box_states(region_box(spec, nx, where=where), count, seed=seed)


def check_regions(cfg, nx: int, *, files: bool = True) -> None:
    """Check every region of ``cfg`` against the plant's ``nx`` (with ``files``, files are read too).

    Raises
    ------
    ConfigError
        Naming the field, e.g. ``evaluation.regions[1].upper``.
    """
    for i, spec in enumerate(evaluation_regions(cfg.evaluation)):
        field = "evaluation.regions" if cfg.evaluation.regions is not None else "evaluation.boxes"
        where = f"{field}[{i}]"
        if isinstance(spec, dict) and "file" in spec:
            if files:
                load_states_file(spec["file"], nx, where=f"{where}.file")
        else:
            region_box(spec, nx, where=where)
    lr = cfg.training.lyapunov_region
    if isinstance(lr, dict):
        region_box(lr, nx, where="training.lyapunov_region")


def region_half_widths(ec: EvaluationConfig, nx: int) -> np.ndarray:
    """``(nx,)`` largest ``|x_i|`` over the evaluation regions given by bounds (files read only without any)."""
    half = np.zeros(nx)
    specs = evaluation_regions(ec)
    bounded = [s for s in specs if not (isinstance(s, dict) and "file" in s)]
    for s in bounded:
        box = region_box(s, nx)
        half = np.maximum(half, np.maximum(box.lower.abs().double().numpy(), box.upper.abs().double().numpy()))
    if not bounded:
        for s in specs:
            half = np.maximum(half, load_states_file(s["file"], nx).abs().max(0).values.double().numpy())
    return half
