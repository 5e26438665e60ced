"""Time-domain figures: closed-loop time series against MPC, and the training curves.

Paper figures DI_time-series / vtol_time-series; the training curves show every loss term
of ``train_log.jsonl`` on the train and dev splits.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..rollout import closed_loop
from ..sets import Box
from ._common import (
    COLORS,
    Plot,
    input_labels,
    new_figure,
    operating_point,
    require_matplotlib,
    sample_time,
    state_labels,
    time_label,
)

__all__ = ["time_series", "training_curves", "default_initial_state", "mpc_rollout", "read_train_log"]


def default_initial_state(run) -> np.ndarray:
    """A reproducible, stabilizable initial state ``(nx,)`` for the time series.

    The first of the held-out evaluation states (uniform in the largest evaluation box,
    seeded by ``evaluation.seed``) with a norm of at least half the box that the QP
    baseline finds stabilizable; without a QP baseline, the first with that norm.
    """
    from ..evaluation import uniform_box_states
    from .maps import stabilizable_mask

    ec = run.config.evaluation
    nx = run.problem.nx
    if ec.regions is not None:  # the box spanned by the regions' largest |x_i| per state
        from ..run.regions import region_half_widths

        half = region_half_widths(ec, nx)
        X = uniform_box_states(Box(torch.as_tensor(-half), torch.as_tensor(half)), 64, seed=ec.seed).double().numpy()
        big = X[(np.abs(X) / np.where(half > 0, half, 1.0)).max(1) >= 0.5]
    else:
        b = float(max(ec.boxes))
        X = uniform_box_states(Box.symmetric(b, nx), 64, seed=ec.seed).double().numpy()
        big = X[np.abs(X).max(1) >= 0.5 * b]
    cand = big if big.shape[0] else X
    mask, _ = stabilizable_mask(run, cand[:16])
    if mask is not None and mask.any():
        return cand[int(np.argmax(mask))]
    return cand[0]


def mpc_rollout(run, x0: np.ndarray, steps: int) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """Implicit linear MPC with the problem's horizon from ``x0 (nx,)``.

    Returns
    -------
    X : ndarray, shape (steps + 1, nx), or None
    U : ndarray, shape (steps, nu), or None
    note : str
        Why MPC is missing (empty when it ran).
    """
    from ..plants.base import LinearPlant

    if not isinstance(run.problem.plant, LinearPlant):
        return None, None, "MPC: not shown (the plant is not linear)"
    try:
        data = run.problem.linear_box_data()
        from ..baselines import LinearMPC

        mpc = LinearMPC(data["A"], data["B"], horizon=run.problem.horizon,
                        **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})
    except (ValueError, ImportError) as exc:
        return None, None, f"MPC: not shown ({exc})"
    X, U, _ = mpc.rollout(np.asarray(x0, float), steps)
    return X, U, ""


def _bounds(box, k: int, offset: float) -> list[float]:
    if not isinstance(box, Box):
        return []
    return [float(v) + offset for v in (box.lower[k], box.upper[k]) if np.isfinite(float(v))]


def time_series(run, *, ax=None, x0: np.ndarray | None = None, steps: int | None = None, mpc: bool = True) -> Plot:
    """Every state and input of the closed loop against time, with bounds, beside MPC.

    Parameters
    ----------
    run : TrainedRun
    ax : sequence of ``nx + nu`` Axes, optional, keyword-only
        States first, then inputs; a new figure when omitted.
    x0 : ndarray, shape (nx,), keyword-only
        Initial state in the problem's (deviation) coordinates; default :func:`default_initial_state`.
    steps : int, keyword-only
        Default ``evaluation.steps``.
    mpc : bool, keyword-only
        Also simulate implicit MPC from ``x0`` (linear plants with box constraints).

    Returns
    -------
    Plot
        ``artists``: ``"policy"``, ``"mpc"`` (lists of Line2D, one per panel), ``"bounds"``, ``"legend"``;
        ``"x"`` ``(steps + 1, nx)`` and ``"u"`` ``(steps, nu)`` of the policy's closed loop, as drawn:
        in physical coordinates ``x + x_e``, ``u + u_e`` (the same where the plant's operating point is 0).
    """
    mpl = require_matplotlib()
    Line2D = mpl.lines.Line2D
    nx, nu = run.problem.nx, run.problem.nu
    n = nx + nu
    steps = int(steps or run.config.evaluation.steps)
    x0 = default_initial_state(run) if x0 is None else np.asarray(x0, float).reshape(nx)
    ncols = 1 if n <= 4 else 2
    rows = -(-n // ncols)
    fig, axes, owned = new_figure(ax, count=n, ncols=ncols, figsize=(6.4 * ncols ** 0.8, 1.55 * rows + 1.1),
                                  sharex=True)
    with torch.no_grad():
        traj = closed_loop(run.problem.plant, run.policy, torch.as_tensor(x0[None], dtype=torch.get_default_dtype()),
                           steps)
    X, U = traj.x[0].double().numpy(), traj.u[0].double().numpy()
    notes: list[str] = []
    Xm = Um = None
    if mpc:
        Xm, Um, note = mpc_rollout(run, x0, steps)
        if note:
            notes.append(note)
    # Shown in physical coordinates X = x + x_e, U = u + u_e (identical where the operating point is 0).
    x_e, u_e = operating_point(run)
    X, U = X + x_e, U + u_e
    Xm, Um = (None if Xm is None else Xm + x_e), (None if Um is None else Um + u_e)
    dt = sample_time(run)
    t = np.arange(steps + 1) * (dt or 1.0)
    _, _, xl = state_labels(run, physical=True)
    _, _, ul = input_labels(run, physical=True)
    art: dict = {"policy": [], "mpc": [], "bounds": [], "x": X, "u": U}
    off_scale: list[str] = []
    for k, a in enumerate(axes):
        is_u = k >= nx
        q = k - nx if is_u else k
        y, ym = (U[:, q], None if Um is None else Um[:, q]) if is_u else (X[:, q], None if Xm is None else Xm[:, q])
        tt = t[:-1] if is_u else t
        kw = {"drawstyle": "steps-post"} if is_u else {"marker": ".", "ms": 3}
        art["policy"].append(a.plot(tt, y, color=COLORS["policy"], lw=1.6, zorder=3, **kw)[0])
        if ym is not None:
            mkw = {"drawstyle": "steps-post"} if is_u else {}
            art["mpc"].append(a.plot(tt, ym, color=COLORS["mpc"], lw=1.2, ls="--", zorder=2, **mkw)[0])
        offset = u_e[q] if is_u else x_e[q]
        bounds = _bounds(run.problem.input_set if is_u else run.problem.state_set, q, offset)
        for b in bounds:
            art["bounds"].append(a.axhline(b, color=COLORS["bound"], ls=":", lw=1.3))
        if len(bounds) == 2:
            # A diverging trajectory would squash the bounds and MPC flat: keep 1.5 box widths around the box.
            lo, hi = min(bounds), max(bounds)
            span = hi - lo
            seen = np.concatenate([y, [] if ym is None else ym])
            if seen.min() < lo - 1.5 * span or seen.max() > hi + 1.5 * span:
                pad = 0.05 * span
                a.set_ylim(min(lo, max(seen.min(), lo - 1.5 * span)) - pad,
                           max(hi, min(seen.max(), hi + 1.5 * span)) + pad)
                off_scale.append(ul[q] if is_u else xl[q])
        a.axhline(offset, color="0.8", lw=0.6, zorder=0)
        a.set_ylabel(ul[q] if is_u else xl[q])
        a.grid(alpha=0.25)
    for a in axes[-ncols:]:
        a.set_xlabel(time_label(dt))
    for a in axes[:-ncols]:
        a.tick_params(labelbottom=False)
    final = float(np.linalg.norm(X[-1] - x_e))
    handles = [Line2D([], [], color=COLORS["policy"], lw=1.5,
                      label=f"NLDPC policy (closed loop), $\\|x_T\\|$ = {final:.2g}")]
    if art["mpc"]:
        final_m = float(np.linalg.norm(Xm[-1] - x_e))
        handles.append(Line2D([], [], color=COLORS["mpc"], ls="--", lw=1.2,
                              label=f"implicit MPC, N = {run.problem.horizon}, $\\|x_T\\|$ = {final_m:.2g}"))
    if art["bounds"]:
        handles.append(Line2D([], [], color=COLORS["bound"], ls=":", lw=1.3, label="constraint bounds"))
    if off_scale:
        notes.append("the policy's trajectory leaves the plotted range of " + ", ".join(off_scale))
    start = ", ".join(f"{v:.3g}" for v in x0 + x_e)
    title = f"Closed-loop time series from $x_0$ = ({start})"
    if np.any(x_e != 0) or np.any(u_e != 0):
        title += " in physical units (grey line: operating point)"
    if notes:
        title += "\n" + "; ".join(notes)
    if owned:
        fig.suptitle(title, fontsize="medium")
        art["legend"] = fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), ncols + 1),
                                   fontsize="small", frameon=False)
    else:
        art["legend"] = axes[0].legend(handles=handles, fontsize="small", loc="best")
    return Plot(fig, tuple(axes), art, tuple(notes))


def read_train_log(path: str | Path) -> list[dict]:
    """The records of a ``train_log.jsonl`` (unreadable lines skipped); empty if missing."""
    p = Path(path)
    if p.is_dir():
        p = p / "train_log.jsonl"
    try:
        text = p.read_text()
    except OSError:
        return []
    out = []
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and "epoch" in rec:
            out.append(rec)
    return out


_TERMS = {
    "total": "total loss $\\mathcal{L}$",
    "objective": "objective $\\ell(x, u)$",
    "lyapunov": "Lyapunov decrease penalty $p_V$",
    "state": "state-constraint penalty $p_x$",
    "input": "input-constraint penalty $p_u$",
    "terminal": "terminal-set penalty $p_f$",
}
_WEIGHTS = {"lyapunov": "Q_V", "state": "Q_h", "input": "Q_g", "terminal": "Q_terminal"}


def training_curves(run, *, ax=None, log: list[dict] | None = None) -> Plot:
    """Each loss term per epoch on the train and dev splits, with the best dev epoch marked.

    Parameters
    ----------
    run : TrainedRun
        Its ``train_log.jsonl`` is read unless ``log`` is given.
    ax : sequence of Axes, optional, keyword-only
        One per loss term in the log (``total, objective, lyapunov, state, input, terminal``).
    log : list of dict, keyword-only
        Records ``{"epoch", "train": {term: value}, "dev": {term: value}}``.

    Returns
    -------
    Plot
        ``artists``: ``"train"``, ``"dev"`` (dicts term -> Line2D), ``"legend"``.
    """
    mpl = require_matplotlib()
    Line2D = mpl.lines.Line2D
    log = read_train_log(run.run_dir) if log is None else log
    if not log:
        raise ValueError("training_curves: the run has no train_log.jsonl records")
    terms = list(dict.fromkeys(k for rec in log for k in (rec.get("train") or {})))
    order = [t for t in _TERMS if t in terms] + [t for t in terms if t not in _TERMS]
    fig, axes, owned = new_figure(ax, count=len(order), ncols=min(3, len(order)),
                                  figsize=(12.0, 3.0 * -(-len(order) // 3) + 0.8), sharex=True)
    ep = np.array([rec["epoch"] for rec in log], float)
    summary = getattr(run, "training", None)
    best = None if summary is None else summary.best_epoch
    art: dict = {"train": {}, "dev": {}}
    for a, term in zip(axes, order, strict=True):
        for split, color, ls in (("train", COLORS["policy"], "-"), ("dev", COLORS["dev"], "--")):
            vals = [(rec.get(split) or {}).get(term) for rec in log]
            y = np.array([np.nan if v is None else float(v) for v in vals])
            art[split][term] = a.plot(ep, y, color=color, ls=ls, lw=1.3)[0]
        ys = np.concatenate([ln.get_ydata() for ln in (art["train"][term], art["dev"][term])])
        ys = ys[np.isfinite(ys)]
        if ys.size and (ys > 0).all() and ys.max() / ys.min() > 20:
            a.set_yscale("log")
        elif ys.size and np.all(ys == 0):
            a.text(0.5, 0.75, "zero at every epoch", ha="center", va="center", transform=a.transAxes, color="0.35")
        if best:
            a.axvline(best, color=COLORS["best"], ls=":", lw=1.2)
        w = _WEIGHTS.get(term)
        weight = getattr(run.problem, w, None) if w else None
        title = _TERMS.get(term, term)
        if term == "objective" and getattr(run.problem, "terminal_cost", None) is not None:
            title += " + $x_N^\\top P x_N$"
        if weight is not None:
            title += f"\nweight $Q_\\mathrm{{{w[2:]}}}$ = {weight:g}"
        a.set_title(title, fontsize="medium")
        a.set_ylabel("value [-]")
        a.grid(alpha=0.25)
    ncols = min(3, len(order))
    for a in axes[-ncols:]:
        a.set_xlabel("epoch [-]")
    handles = [Line2D([], [], color=COLORS["policy"], label="train"),
               Line2D([], [], color=COLORS["dev"], ls="--", label="dev")]
    if best:
        handles.append(Line2D([], [], color=COLORS["best"], ls=":", label=f"best dev epoch ({best})"))
    if owned:
        fig.suptitle(f"Training curves of every loss term ({len(log)} epochs)", fontsize="medium")
        art["legend"] = fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
    else:
        art["legend"] = axes[0].legend(handles=handles, fontsize="small")
    return Plot(fig, tuple(axes), art, ())
