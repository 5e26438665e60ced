"""Shared pieces of the figures: lazy matplotlib, the returned handles, labels, colours, certificates.

Nothing here touches pyplot: every figure is a :class:`matplotlib.figure.Figure` object,
so the library never changes global plotting state and never opens a window.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "Plot", "COLORS", "v_cmap", "require_matplotlib", "new_figure", "state_labels", "input_labels",
    "sample_time", "time_label", "operating_point", "batched", "closed_loop_map", "read_certificate",
    "certificate_level", "certificate_statements",
]

_MISSING = "figures require the optional dependency 'matplotlib'; install it with: pip install 'nldpc[plot]'"

#: One colour per meaning, shared by every figure.
COLORS: dict[str, str] = {
    "policy": "#1f77b4",        # the learned policy, converged trajectories, train curves
    "dev": "#ff7f0e",           # dev-set curves
    "diverged": "#d62728",      # trajectories that did not reach the origin
    "mpc": "#222222",           # implicit MPC
    "bound": "#d62728",         # constraint bounds
    "decrease": "#a6d96a",      # V(F(x)) - V(x) < 0
    "increase": "#fdae61",      # V(F(x)) - V(x) >= 0
    "omega": "#7b3294",         # verified sublevel set Omega_c
    "basin": "#4dac26",         # cells proven to enter Omega_c (the verified basin)
    "stabilizable": "#000000",  # boundary of the stabilizable set
    "box": "#000000",           # state box
    "field": "#9a9a9a",         # closed-loop step directions
    "best": "#7f7f7f",          # best dev epoch
}


def v_cmap():
    """Colour map of ``V`` in every figure: dark brown (low) to light orange (high).

    Warm colours keep the level sets apart from the blue and red trajectories.
    """
    mpl = require_matplotlib()
    return mpl.colors.ListedColormap(mpl.colormaps["YlOrBr"](np.linspace(0.98, 0.3, 256)), name="nldpc_V")


def require_matplotlib():
    """Import matplotlib, or raise an :class:`ImportError` naming the ``plot`` extra."""
    try:
        import matplotlib
        import matplotlib.figure  # noqa: F401 - imported for the attribute
    except ImportError as exc:
        raise ImportError(_MISSING) from exc
    return matplotlib


@dataclass(frozen=True, eq=False)
class Plot:
    """Handles of a drawn figure.

    Attributes
    ----------
    figure : matplotlib.figure.Figure
    axes : tuple of Axes
        The axes drawn into, in reading order.
    artists : dict of str to Any
        Named artists (lines, contour sets, meshes, legend) for further styling.
    notes : tuple of str
        What was left out and why (e.g. "MPC: not available: ...").
    """

    figure: Figure
    axes: tuple[Axes, ...]
    artists: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def save(self, stem: str | Path, *, formats: Sequence[str] = ("png",), dpi: int = 150) -> list[Path]:
        """Write the figure as ``stem.<format>`` for each format (``"png"``, ``"svg"``, ``"pdf"``).

        Returns
        -------
        list of Path
            The files written, in the order of ``formats``.
        """
        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        out = []
        for fmt in formats:
            path = stem.parent / f"{stem.name}.{fmt}"
            self.figure.savefig(path, format=fmt, dpi=dpi, facecolor="white")
            out.append(path)
        return out


def new_figure(ax, *, count: int = 1, figsize: tuple[float, float], ncols: int | None = None,
               projection: str | None = None, sharex: bool = False, sharey: bool = False):
    """The figure and ``count`` axes to draw into: the caller's ``ax`` or a new figure.

    Parameters
    ----------
    ax : Axes, sequence of Axes or None
        Given axes are used as they are (their number must be ``count``).
    count : int, keyword-only
    figsize : (float, float), keyword-only
        Size of a new figure in inches.
    ncols : int, keyword-only
        Columns of a new grid (default: all in one row).
    projection : str, keyword-only
        E.g. ``"3d"``.
    sharex, sharey : bool, keyword-only

    Returns
    -------
    fig : Figure
    axes : list of Axes, length ``count``
    owned : bool
        Whether the figure was created here.
    """
    if ax is not None:
        axes = [ax] if not isinstance(ax, Sequence | np.ndarray) else list(np.ravel(ax))
        if len(axes) != count:
            raise ValueError(f"expected {count} axes, got {len(axes)}")
        return axes[0].figure, axes, False
    mpl = require_matplotlib()
    fig = mpl.figure.Figure(figsize=figsize, layout="constrained")
    ncols = ncols or count
    nrows = -(-count // ncols)
    axes = []
    for i in range(count):
        kw: dict[str, Any] = {"projection": projection} if projection else {}
        if axes and sharex:
            kw["sharex"] = axes[0]
        if axes and sharey:
            kw["sharey"] = axes[0]
        axes.append(fig.add_subplot(nrows, ncols, i + 1, **kw))
    return fig, axes, True


# ----------------------------------------------------------------------------- labels and units

def _meta(run, *names: str):
    """First attribute among ``names`` on the plant, the plant config or the config (defensive)."""
    sources = [run.problem.plant, getattr(run.config, "plant", None), run.config]
    for src in sources:
        for n in names:
            v = getattr(src, n, None)
            if v is not None:
                return v
    kwargs = getattr(getattr(run.config, "plant", None), "kwargs", None) or {}
    for n in names:
        if kwargs.get(n) is not None:
            return kwargs[n]
    return None


_GREEK = {"theta", "phi", "psi", "omega", "alpha", "beta", "gamma", "delta"}


def _pretty(name: str) -> str:
    """``"xdot"`` -> ``$\\dot{x}$``, ``"theta"`` -> ``$\\theta$``, ``"x_1"`` -> ``$x_1$``."""
    m = re.fullmatch(r"([A-Za-z]+)_?dot", name)
    if m:
        base = m.group(1)
        base = f"\\{base}" if base in _GREEK else base
        return f"$\\dot{{{base}}}$"
    if name in _GREEK:
        return f"$\\{name}$"
    m = re.fullmatch(r"([A-Za-z])_?(\d+)", name)
    if m:
        return f"${m.group(1)}_{{{m.group(2)}}}$"
    if re.fullmatch(r"[A-Za-z]", name):
        return f"${name}$"
    return name


def _labels(run, n: int, prefix: str, names_attr: tuple[str, ...], units_attr: tuple[str, ...]):
    names = _meta(run, *names_attr)
    units = _meta(run, *units_attr)
    names = list(names) if names is not None and len(names) == n else [f"{prefix}_{i + 1}" for i in range(n)]
    units = list(units) if units is not None and len(units) == n else ["-"] * n
    return [str(x) for x in names], [str(u) if u else "-" for u in units]


def operating_point(run) -> tuple[np.ndarray, np.ndarray]:
    """``x_e (nx,)`` and ``u_e (nu,)`` of the plant (zeros where it carries none).

    The learning problem is in deviations ``x = X - x_e``, ``u = U - u_e``.
    """
    out = []
    for name, n in (("x_e", run.problem.nx), ("u_e", run.problem.nu)):
        v = getattr(run.problem.plant, name, None)
        try:
            arr = np.zeros(n) if v is None else np.asarray(v, dtype=float).reshape(n)
        except (TypeError, ValueError):
            arr = np.zeros(n)
        out.append(np.where(np.isfinite(arr), arr, 0.0))
    return out[0], out[1]


def _axis_labels(names, units, offset: np.ndarray | None) -> list[str]:
    out = []
    for k, (a, u) in enumerate(zip(names, units, strict=True)):
        shift = "" if offset is None or offset[k] == 0 else f" $-$ {offset[k]:g}"
        out.append(f"{_pretty(a)}{shift} [{u}]")
    return out


def state_labels(run, *, physical: bool = False) -> tuple[list[str], list[str], list[str]]:
    """State names, units and axis labels ``"name [unit]"``, each of length ``nx``.

    Names and units come from the plant (``state_names``, ``state_units``) or the config
    where they exist, else ``x_1 .. x_n`` without units (``[-]``). Unless ``physical``,
    the labels of coordinates with a nonzero operating point read ``"name - x_e [unit]"``,
    as the figures show deviations.
    """
    names, units = _labels(run, run.problem.nx, "x", ("state_names", "states"), ("state_units",))
    return names, units, _axis_labels(names, units, None if physical else operating_point(run)[0])


def input_labels(run, *, physical: bool = False) -> tuple[list[str], list[str], list[str]]:
    """Input names, units and axis labels, each of length ``nu`` (as :func:`state_labels`)."""
    names, units = _labels(run, run.problem.nu, "u", ("input_names", "inputs"), ("input_units",))
    return names, units, _axis_labels(names, units, None if physical else operating_point(run)[1])


def sample_time(run) -> float | None:
    """Sampling time in seconds where the plant or config states one, else ``None``."""
    dt = _meta(run, "dt", "sample_time", "sampling_time", "ts", "Ts")
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        return None
    return dt if np.isfinite(dt) and dt > 0 else None


def time_label(dt: float | None) -> str:
    return "time [s]" if dt else "step k [-]"


# ----------------------------------------------------------------------------- numerics

def batched(fn: Callable[[torch.Tensor], torch.Tensor], X: np.ndarray, *, batch: int = 8192) -> np.ndarray:
    """Apply a torch function to the rows of ``X (m, nx)`` without gradients; numpy result."""
    dtype = torch.get_default_dtype()
    out = []
    with torch.no_grad():
        for i in range(0, X.shape[0], batch):
            out.append(fn(torch.as_tensor(X[i:i + batch], dtype=dtype)).double().numpy())
    return np.concatenate(out) if out else np.zeros((0,))


def closed_loop_map(run) -> Callable[[torch.Tensor], torch.Tensor]:
    """``F(x) = f(x, [pi(x)]_0)`` of a run, ``(batch, nx) -> (batch, nx)``."""
    plant, policy = run.problem.plant, run.policy
    return lambda x: plant.step(x, policy.first_action(x))


# ----------------------------------------------------------------------------- certificates

def read_certificate(run) -> dict | None:
    """The run's ``certificate.json`` as a dict, or ``None`` when absent, corrupt or stale.

    Parameters
    ----------
    run : TrainedRun
        Only a certificate made from this run's weights and config is returned
        (:func:`nldpc.run.folder.read_derived`); a stale one is never drawn as the run's.
    """
    from ..run.folder import TrainedRun, read_derived

    if not isinstance(run, TrainedRun):
        raise TypeError(f"read_certificate: expected a TrainedRun (nldpc.load(run_dir)), got {type(run).__name__}")
    return read_derived(run, "certificate.json").data


_LEVEL_KEYS = ("verified_level", "level_c", "level", "c")
_FAILED = {"failed", "falsified", "counterexample", "unverified", "not verified", "error"}


def _rejected(d: dict) -> bool:
    if d.get("verified") is False:
        return True
    status = d.get("status")
    return isinstance(status, str) and status.lower() in _FAILED


def certificate_level(cert: dict | None) -> float | None:
    """The verified level ``c`` of ``Omega_c = {V <= c}`` in a certificate, if one is found.

    The certificate format is read defensively: the first positive number under a key
    ``verified_level``, ``level_c``, ``level`` or ``c`` (searched breadth-first, tables
    whose path names ``formal``, ``verif`` or ``region`` first), skipping tables marked
    ``verified = false`` or with a failed ``status``.
    """
    if not isinstance(cert, dict):
        return None
    queue: list[tuple[str, dict]] = [("", cert)]
    found: list[tuple[int, int, float]] = []
    order = 0
    while queue:
        path, d = queue.pop(0)
        if _rejected(d):
            continue
        for key in _LEVEL_KEYS:
            v = d.get(key)
            if isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) and v > 0:
                preferred = any(w in path.lower() for w in ("formal", "verif", "region", "roa", "omega"))
                found.append((0 if preferred else 1, order, float(v)))
                order += 1
                break
        queue.extend((f"{path}.{k}", v) for k, v in d.items() if isinstance(v, dict))
    return min(found)[2] if found else None


def certificate_statements(cert: dict | None) -> list[str]:
    """Plain-language sentences of a certificate (string values of ``statement``-like keys)."""
    if not isinstance(cert, dict):
        return []
    keys = {"statement", "statements", "summary", "plain_language", "claim", "message"}
    out: list[str] = []

    def walk(d) -> None:
        if isinstance(d, dict):
            for k, v in d.items():
                if k in keys and isinstance(v, str) and v.strip():
                    out.append(v.strip())
                elif k in keys and isinstance(v, list):
                    out.extend(s.strip() for s in v if isinstance(s, str) and s.strip())
                else:
                    walk(v)
        elif isinstance(d, list):
            for v in d:
                walk(v)

    walk(cert)
    return out
