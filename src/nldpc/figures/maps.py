"""State-space figures over a plane: phase portrait, Lyapunov surface, stability regions.

Paper figures DI_phase / vtol_phase, DI_lyapunov / vtol_lyapunov and DI_Vdiff / vtol_Vdiff.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rollout import closed_loop
from ._common import (
    COLORS,
    Plot,
    _pretty,
    batched,
    certificate_level,
    closed_loop_map,
    new_figure,
    read_certificate,
    require_matplotlib,
    state_labels,
    v_cmap,
)
from .plane import PlaneSlice, default_plane

__all__ = ["phase_portrait", "lyapunov_surface", "stability_regions", "stabilizable_mask", "dare_matrix"]


def _title(ax, text: str, plane: PlaneSlice, names: list[str]) -> None:
    sub = plane.description([_pretty(n) for n in names])
    ax.set_title(text + (f"\n{sub}" if sub else ""), fontsize="medium" if not sub else "small")


def _level(run, omega_level: float | None) -> float | None:
    if omega_level is not None:
        return float(omega_level)
    return certificate_level(read_certificate(run))


def _closed_levels(V: np.ndarray, count: int) -> np.ndarray:
    """Levels of ``V (n, n)`` strictly below its minimum on the border: closed curves in view."""
    border = np.concatenate([V[0], V[-1], V[:, 0], V[:, -1]])
    lo, hi = float(V.min()), float(border.min())
    frac = np.linspace(1.0 / count, 1.0, count) ** 2 * 0.97
    return np.unique(lo + (hi - lo) * frac)


def phase_portrait(run, *, ax=None, plane: PlaneSlice | None = None, starts: int = 7, steps: int | None = None,
                   levels: int = 8, resolution: int = 121, omega_level: float | None = None,
                   field: bool = True) -> Plot:
    """Closed-loop trajectories from a grid of initial states, over level sets of the learned ``V``.

    Parameters
    ----------
    run : TrainedRun
    ax : Axes, optional, keyword-only
        Drawn into a new figure when omitted.
    plane : PlaneSlice, optional, keyword-only
        Default :func:`~nldpc.figures.default_plane` (the largest evaluation box).
    starts : int, keyword-only
        ``starts x starts`` initial states on a grid over 90 % of the plane.
    steps : int, keyword-only
        Rollout length (default ``evaluation.steps``).
    levels : int, keyword-only
        Number of level sets of ``V``, all closed inside the view.
    resolution : int, keyword-only
        Grid points per axis on which ``V`` is evaluated.
    omega_level : float, keyword-only
        Level ``c`` of the verified region ``{V <= c}``; read from ``certificate.json`` when omitted.
    field : bool, keyword-only
        Draw the direction of the closed-loop step ``F(x) - x`` in the background.

    Returns
    -------
    Plot
        ``artists``: ``"trajectories"`` (list of Line2D), ``"levels"`` (ContourSet), ``"legend"``,
        ``"colorbar"``, and ``"omega"``/``"field"`` when drawn.
    """
    mpl = require_matplotlib()
    Line2D = mpl.lines.Line2D
    plane = plane or default_plane(run)
    steps = int(steps or run.config.evaluation.steps)
    fig, (ax_,), owned = new_figure(ax, figsize=(6.4, 5.6))
    names, _, labels = state_labels(run)
    i, j = plane.dims
    art: dict = {}
    XX, YY, X = plane.grid(resolution)
    V = batched(run.lyapunov, X).reshape(XX.shape)
    lv = _closed_levels(V, levels)
    art["levels"] = ax_.contour(XX, YY, V, levels=lv, cmap=v_cmap(), linewidths=1.0, zorder=1)
    art["colorbar"] = fig.colorbar(art["levels"], ax=ax_, label="level of $V(x)$ [-]", shrink=0.85, format="%.3g")
    if field:
        FX, FY, Xf = plane.grid(17)
        D = batched(closed_loop_map(run), Xf) - Xf
        d = D[:, [i, j]]
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        art["field"] = ax_.quiver(FX, FY, d[:, 0].reshape(FX.shape), d[:, 1].reshape(FX.shape),
                                  color=COLORS["field"], alpha=0.55, angles="xy", pivot="mid", width=0.003,
                                  headwidth=4, zorder=0)
    _, _, X0 = plane.grid(starts, shrink=0.9)
    with torch.no_grad():
        traj = closed_loop(run.problem.plant, run.policy, torch.as_tensor(X0, dtype=torch.get_default_dtype()), steps)
    xs = traj.x.double().numpy()
    tol = float(getattr(run.config.evaluation, "reach_tol", 0.01))
    reached = np.linalg.norm(xs[:, -1], axis=1) < tol
    lines = []
    for k in range(xs.shape[0]):
        color = COLORS["policy"] if reached[k] else COLORS["diverged"]
        (ln,) = ax_.plot(xs[k, :, i], xs[k, :, j], "-", color=color, lw=1.1, alpha=0.9, zorder=3)
        ax_.plot(xs[k, 0, i], xs[k, 0, j], "o", ms=4, mfc="white", mec=color, zorder=4)
        lines.append(ln)
    art["trajectories"] = lines
    ax_.plot(0.0, 0.0, "k+", ms=10, mew=1.5, zorder=5)
    handles = [Line2D([], [], color=COLORS["policy"], label=f"reaches $\\|x_T\\| < {tol:g}$ ({reached.sum()})"),
               Line2D([], [], color=COLORS["diverged"], label=f"does not ({(~reached).sum()})"),
               Line2D([], [], ls="", marker="o", mfc="white", mec="k", label="initial state"),
               Line2D([], [], ls="", marker="+", color="k", ms=8, label="origin")]
    c = _level(run, omega_level)
    if c is not None and V.min() < c < V.max():
        art["omega"] = ax_.contour(XX, YY, V, levels=[c], colors=COLORS["omega"], linewidths=2.2, zorder=2)
        handles.append(Line2D([], [], color=COLORS["omega"], lw=2.2, label=f"verified $\\Omega_c$, c = {c:.3g}"))
    if field:
        handles.append(Line2D([], [], ls="", marker=r"$\rightarrow$", color=COLORS["field"], ms=10,
                              label="direction of $F(x) - x$"))
    ax_.set_xlim(plane.xlim)
    ax_.set_ylim(plane.ylim)
    ax_.set_xlabel(labels[i])
    ax_.set_ylabel(labels[j])
    _title(ax_, f"Closed-loop phase portrait, {steps} steps, with level sets of $V$", plane, names)
    art["legend"] = ax_.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=3,
                               fontsize="small", frameon=False)
    notes = ("trajectories are projected onto the plane",) if plane.is_slice else ()
    return Plot(fig, (ax_,), art, notes)


def lyapunov_surface(run, *, ax=None, plane: PlaneSlice | None = None, resolution: int = 61) -> Plot:
    """Surface of the learned ``V`` over the plane, with its contours underneath.

    Parameters
    ----------
    run : TrainedRun
    ax : Axes3D, optional, keyword-only
        A 3-D axes (``projection="3d"``); a new figure when omitted.
    plane : PlaneSlice, optional, keyword-only
    resolution : int, keyword-only
        Grid points per axis.

    Returns
    -------
    Plot
        ``artists``: ``"surface"``, ``"contours"``, ``"colorbar"``.
    """
    mpl = require_matplotlib()
    plane = plane or default_plane(run)
    fig, (ax_,), owned = new_figure(ax, figsize=(6.4, 5.2), projection="3d")
    if not hasattr(ax_, "plot_surface"):
        raise ValueError("lyapunov_surface needs a 3-D axes: fig.add_subplot(projection='3d')")
    names, _, labels = state_labels(run)
    i, j = plane.dims
    XX, YY, X = plane.grid(resolution)
    V = batched(run.lyapunov, X).reshape(XX.shape)
    art: dict = {}
    art["surface"] = ax_.plot_surface(XX, YY, V, cmap=v_cmap(), linewidth=0, antialiased=True, rcount=resolution,
                                      ccount=resolution, alpha=0.95)
    floor = float(V.min()) - 0.12 * float(np.ptp(V) or 1.0)
    art["contours"] = ax_.contour(XX, YY, V, levels=_closed_levels(V, 8), zdir="z", offset=floor, cmap=v_cmap(),
                                  linewidths=0.8)
    ax_.set_zlim(floor, float(V.max()))
    ax_.set_xlabel(labels[i], labelpad=6)
    ax_.set_ylabel(labels[j], labelpad=6)
    ax_.zaxis.set_rotate_label(False)
    ax_.set_zlabel("$V(x)$ [-]", labelpad=10, rotation=90)
    for axis in (ax_.xaxis, ax_.yaxis, ax_.zaxis):
        axis.set_major_locator(mpl.ticker.MaxNLocator(5))
    ax_.view_init(elev=28, azim=-128)
    ax_.set_box_aspect(None, zoom=0.88)
    art["colorbar"] = fig.colorbar(art["surface"], ax=ax_, label="$V(x)$ [-]", shrink=0.6, pad=0.02)
    _title(ax_, "Learned Lyapunov function $V$", plane, names)
    return Plot(fig, (ax_,), art, ())


def dare_matrix(run) -> np.ndarray | None:
    """The DARE cost-to-go ``P`` of the plant linearized at the origin, or ``None`` if it fails."""
    from ..lqr import lqr_gain

    try:
        A, B = run.problem.plant.linearization()
        _, P = lqr_gain(A, B, run.problem.Q_x.double().numpy(), run.problem.Q_u.double().numpy())
    except (ValueError, RuntimeError, np.linalg.LinAlgError):
        return None
    return P


def stabilizable_mask(run, X: np.ndarray, *, steps: int | None = None) -> tuple[np.ndarray | None, str]:
    """Which states ``X (m, nx)`` can be brought to the origin inside the boxes (QP per state).

    Returns
    -------
    mask : ndarray of bool, shape (m,), or None
        ``None`` where it cannot be computed (nonlinear plant, no box, solvers missing).
    note : str
        Why it is missing (empty when computed).
    """
    from ..plants.base import LinearPlant

    if not isinstance(run.problem.plant, LinearPlant):
        return None, "stabilizable set: not drawn (the plant is not linear)"
    try:
        data = run.problem.linear_box_data()
    except ValueError as exc:
        return None, f"stabilizable set: not drawn ({exc})"
    try:
        from ..baselines import optimal_costs

        res = optimal_costs(data["A"], data["B"], X, steps=int(steps or run.config.evaluation.steps),
                            **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})
    except ImportError as exc:
        return None, f"stabilizable set: not drawn ({exc})"
    return res.feasible, ""


def stability_regions(run, *, ax=None, plane: PlaneSlice | None = None, resolution: int = 61,
                      omega_level: float | None = None, stabilizable: bool = True,
                      stabilizable_resolution: int | None = None) -> Plot:
    """Sign of ``V(F(x)) - V(x)`` over the plane for the learned ``V``, ``x'x`` and the DARE ``x'Px``.

    Parameters
    ----------
    run : TrainedRun
    ax : sequence of 3 Axes, optional, keyword-only
        One per candidate (learned, identity, DARE); a new figure when omitted.
    plane : PlaneSlice, optional, keyword-only
        Default: the state box with a margin.
    resolution : int, keyword-only
        Grid points per axis (the stabilizable set costs one QP per point).
    omega_level : float, keyword-only
        Level ``c`` of the verified ``Omega_c``; read from ``certificate.json`` when omitted.
    stabilizable : bool, keyword-only
        Draw the boundary of the stabilizable set (linear plants with box constraints).
    stabilizable_resolution : int, keyword-only
        Grid points per axis of the stabilizable set, one QP each (default ``resolution``,
        at most 41 for ``nx > 2`` where each QP is larger).

    Returns
    -------
    Plot
        ``artists``: ``"maps"`` (list of QuadMesh), ``"box"``, ``"stabilizable"``, ``"omega"`` where drawn,
        ``"legend"``; ``"fractions"``: fraction of the grid inside the state box where ``V`` decreases.
    """
    mpl = require_matplotlib()
    Patch, Line2D = mpl.patches.Patch, mpl.lines.Line2D
    plane = plane or default_plane(run, which="box")
    fig, axes, owned = new_figure(ax, count=3, figsize=(12.0, 5.5 if plane.is_slice else 5.0), sharex=True,
                                  sharey=True)
    names, _, labels = state_labels(run)
    i, j = plane.dims
    XX, YY, X = plane.grid(resolution)
    FX = batched(closed_loop_map(run), X)
    cands = [("learned $V$ (" + type(run.lyapunov).__name__.replace("Lyapunov", "") + ")", run.lyapunov)]
    cands.append(("quadratic $V = x^\\top x$", lambda x: (x * x).sum(-1)))
    P = dare_matrix(run)
    notes: list[str] = []
    if P is not None:
        Pt = torch.as_tensor(P, dtype=torch.get_default_dtype())
        cands.append(("DARE $V = x^\\top P x$", lambda x: ((x @ Pt) * x).sum(-1)))
    else:
        notes.append("DARE quadratic: not available (the Riccati equation of the linearization failed)")
    box = run.problem.state_set
    lo, hi = np.asarray(box.lower, float), np.asarray(box.upper, float)
    inside = np.logical_and(np.greater_equal(X, lo - 1e-9), np.less_equal(X, hi + 1e-9)).all(1).reshape(XX.shape)
    feas = None
    if stabilizable:
        ns = stabilizable_resolution or (resolution if run.problem.nx <= 2 else min(resolution, 41))
        SX, SY, Xs = plane.grid(ns)
        feas, note = stabilizable_mask(run, Xs)
        FXs = batched(closed_loop_map(run), Xs)
        if note:
            notes.append(note)
    c = _level(run, omega_level)
    cmap = mpl.colors.ListedColormap([COLORS["increase"], COLORS["decrease"]])
    art: dict = {"maps": [], "fractions": {}}
    for k, a in enumerate(axes):
        if k >= len(cands):
            a.set_axis_off()
            a.text(0.5, 0.5, "DARE quadratic:\nnot available", ha="center", va="center", transform=a.transAxes)
            continue
        title, Vf = cands[k]
        dV = (batched(Vf, FX) - batched(Vf, X)).reshape(XX.shape)
        dec = dV < 0
        art["maps"].append(a.pcolormesh(XX, YY, dec.astype(float), cmap=cmap, vmin=0, vmax=1, shading="nearest",
                                        rasterized=True))
        frac = float(dec[inside].mean()) if inside.any() else float("nan")
        art["fractions"][title] = frac
        detail = f"decreases on {100 * frac:.0f} % of the state box"
        if feas is not None and feas.any():
            dec_s = (batched(Vf, FXs) - batched(Vf, Xs))[feas] < 0
            detail += f",\n{100 * float(dec_s.mean()):.0f} % of the stabilizable set"
        if np.isfinite([lo[i], hi[i], lo[j], hi[j]]).all():
            art.setdefault("box", []).append(a.add_patch(mpl.patches.Rectangle(
                (lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ec=COLORS["box"], lw=1.6)))
        if feas is not None and feas.any() and not feas.all():
            art.setdefault("stabilizable", []).append(a.contour(
                SX, SY, feas.reshape(SX.shape).astype(float), levels=[0.5], colors=COLORS["stabilizable"],
                linestyles="--", linewidths=1.4))
        if k == 0 and c is not None:
            OX, OY, Xo = plane.grid(max(resolution, 201))  # V is cheap: a fine grid for a smooth boundary
            Vo = batched(run.lyapunov, Xo).reshape(OX.shape)
            if Vo.min() < c < Vo.max():
                art["omega"] = a.contour(OX, OY, Vo, levels=[c], colors=COLORS["omega"], linewidths=2.2)
        a.set_title(f"{title}\n{detail}", fontsize="medium")
        a.set_box_aspect(1)
        a.set_xlabel(labels[i])
        a.set_xlim(plane.xlim)
        a.set_ylim(plane.ylim)
    axes[0].set_ylabel(labels[j])
    handles = [Patch(fc=COLORS["decrease"], label="$V(F(x)) - V(x) < 0$"),
               Patch(fc=COLORS["increase"], label="$V(F(x)) - V(x) \\geq 0$"),
               Line2D([], [], color=COLORS["box"], lw=1.6, label="state box")]
    if "stabilizable" in art:
        handles.append(Line2D([], [], color=COLORS["stabilizable"], ls="--", lw=1.4,
                              label=f"stabilizable set ({run.config.evaluation.steps} steps)"))
    if "omega" in art:
        handles.append(Line2D([], [], color=COLORS["omega"], lw=2.2, label=f"verified $\\Omega_c$ (c = {c:.3g})"))
    elif c is None:
        notes.append("verified Omega_c: not drawn (no certificate level found)")
    else:
        notes.append(f"verified Omega_c (c = {c:.3g}): not drawn, its boundary is outside the view or the grid")
    ncol = len(handles) if len(handles) <= 4 else 3
    if owned:
        art["legend"] = fig.legend(handles=handles, loc="outside lower center", ncol=ncol, fontsize="small",
                                   frameon=False)
    else:
        art["legend"] = axes[1].legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13),
                                       ncol=2, fontsize="small", frameon=False)
    sub = plane.description([_pretty(n) for n in names])
    if owned:
        fig.suptitle("Stability regions: where $V$ decreases along the closed loop $F(x) = f(x, \\pi(x))$"
                     + (f"\n{sub}" if sub else ""), fontsize="medium")
    return Plot(fig, tuple(axes), art, tuple(notes))
