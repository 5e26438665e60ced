"""Figures of a trained run (paper Figs. DI_phase, DI_lyapunov, DI_Vdiff, DI_time-series, vtol_*).

Needs the optional ``plot`` extra (``pip install 'nldpc[plot]'``): matplotlib is imported
only when a figure is drawn. Every function takes a :class:`~nldpc.TrainedRun`, draws into
the given ``ax`` (or a new :class:`matplotlib.figure.Figure`, never pyplot) and returns a
:class:`Plot` with the figure, its axes and the named artists.

Examples
--------
>>> import nldpc
>>> from nldpc import figures
>>> run = nldpc.load("runs/double_integrator")                      # doctest: +SKIP
>>> figures.phase_portrait(run).save("phase", formats=("png", "svg"))  # doctest: +SKIP
>>> figures.render_figures(run, "runs/double_integrator/figures")    # doctest: +SKIP
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ._common import COLORS, Plot, certificate_level, certificate_statements, read_certificate, require_matplotlib
from .maps import dare_matrix, lyapunov_surface, phase_portrait, stability_regions, stabilizable_mask
from .plane import PlaneSlice, default_dims, default_plane
from .region import slice_planes, verified_region, verified_sets
from .series import default_initial_state, mpc_rollout, read_train_log, time_series, training_curves

__all__ = [
    "Plot", "PlaneSlice", "COLORS", "FIGURES", "RenderedFigure",
    "phase_portrait", "lyapunov_surface", "stability_regions", "time_series", "training_curves",
    "verified_region", "verified_sets", "slice_planes", "render_figures", "default_plane", "default_dims",
    "default_initial_state",
    "stabilizable_mask", "dare_matrix", "mpc_rollout", "read_train_log",
    "read_certificate", "certificate_level", "certificate_statements", "require_matplotlib",
]

#: File stem and title of every figure of a run, in report order.
FIGURES: dict[str, str] = {
    "phase_portrait": "Closed-loop phase portrait with level sets of the learned V",
    "lyapunov_surface": "Learned Lyapunov function V",
    "stability_regions": "Stability regions: sign of V(F(x)) - V(x) for learned, x'x and DARE V",
    "verified_region": "Formally verified region of attraction (slices through the origin for nx > 2)",
    "time_series": "Closed-loop states and inputs against implicit MPC",
    "training_curves": "Training curves of every loss term",
}


@dataclass(frozen=True)
class RenderedFigure:
    """One figure written by :func:`render_figures`.

    Attributes
    ----------
    name : str
        Key of :data:`FIGURES`, also the file stem.
    title : str
    files : list of Path
        One per format; empty if drawing failed.
    notes : tuple of str
        What the figure leaves out and why.
    error : str
        Why the figure could not be drawn (empty on success).
    """

    name: str
    title: str
    files: list[Path] = field(default_factory=list)
    notes: tuple[str, ...] = ()
    error: str = ""


def render_figures(run, out_dir: str | Path, *, formats: Sequence[str] = ("png",), dims: tuple[int, int] | None = None,
                   resolution: int = 61, dpi: int = 150, progress: Callable[[str], None] | None = None,
                   strict: bool = False) -> dict[str, RenderedFigure]:
    """Draw all six figures of a run and save them under ``out_dir``.

    Parameters
    ----------
    run : TrainedRun
    out_dir : str or Path
        Created if missing; files are ``out_dir/<name>.<format>`` for ``name`` in :data:`FIGURES`.
    formats : sequence of str, keyword-only
        E.g. ``("png", "svg")``.
    dims : (int, int), keyword-only
        0-based coordinates of the state-space plane (default :func:`default_dims`).
    resolution : int, keyword-only
        Grid points per axis of the stability-region map (one QP each for the stabilizable set).
    dpi : int, keyword-only
    progress : callable, keyword-only
        Called with a short message before each figure.
    strict : bool, keyword-only
        Re-raise a figure's error instead of recording it and going on.

    Returns
    -------
    dict of str to RenderedFigure
        In the order of :data:`FIGURES`.
    """
    require_matplotlib()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    region = default_plane(run, dims=dims)
    box = default_plane(run, dims=dims, which="box")
    makers: dict[str, Callable[[], Plot]] = {
        "phase_portrait": lambda: phase_portrait(run, plane=region),
        "lyapunov_surface": lambda: lyapunov_surface(run, plane=region),
        "stability_regions": lambda: stability_regions(run, plane=box, resolution=resolution),
        "verified_region": lambda: verified_region(run),
        "time_series": lambda: time_series(run),
        "training_curves": lambda: training_curves(run),
    }
    out: dict[str, RenderedFigure] = {}
    for k, (name, make) in enumerate(makers.items(), 1):
        if progress is not None:
            progress(f"figure {k}/{len(makers)}: {FIGURES[name]}")
        try:
            plot = make()
            files = plot.save(out_dir / name, formats=formats, dpi=dpi)
            out[name] = RenderedFigure(name, FIGURES[name], files, plot.notes)
        except Exception as exc:  # noqa: BLE001 - one broken figure must not lose the report
            if strict:
                raise
            print(f"warning: figure {name} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            out[name] = RenderedFigure(name, FIGURES[name], [], (), f"{type(exc).__name__}: {exc}")
    return out
