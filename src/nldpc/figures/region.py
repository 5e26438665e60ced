"""The formally verified region of attraction of a run, drawn from its ``certificate.json``.

Linear and nonlinear runs alike: every verified sublevel set ``{V <= c}`` of the certificate (the
learned ``V``, and each quadratic comparison whose matrix the certificate records) over the state
plane, for ``nx = 2`` the set itself, for ``nx > 2`` 2-D slices through the origin (the other
coordinates at 0), as the paper's PVTOL figures. The exempt ball ``|x|_inf <= r`` is outlined and
the legend says whether it was closed (convergence to the origin itself). A verified basin
(``nldpc certify --basin``: cells proven to enter the learned ``V``'s set, or the quadratic set that
anchored it) is shaded on the state box (on each slice, its cells that meet the plane). The figure names the
weights it was made from (the certificate is read only when it was made from this run's
weights and config: :func:`~nldpc.figures.read_certificate`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..run.folder import made_from
from ._common import COLORS, Plot, _pretty, batched, new_figure, read_certificate, require_matplotlib, state_labels
from .plane import PlaneSlice, default_dims, default_plane

__all__ = ["verified_sets", "verified_region", "slice_planes", "verified_basin", "basin_entry"]

_PALETTE = (COLORS["omega"], "#1b9e77", "#d95f02", "#e7298a")


def verified_sets(run, cert: dict | None = None) -> list[dict]:
    """The verified sets of a certificate: ``name``, ``level``, ``V`` (callable), ``ball``, ``closed``.

    The learned ``V`` is the run's own module; a quadratic comparison is drawn from the matrix
    the certificate records (older certificates without it are skipped). A verified local region
    of attraction ``{x' P x <= beta}`` (nonlinear plants, ``formal.local_roa``: the largest one) is
    drawn too, named as such (its own ``V = x' P x``, ball closed), with ``ball`` 0 (none exempt); a set
    whose ball lies inside it counts as closed (``formal.balls_closed_by_local_roa``).
    """
    cert = read_certificate(run) if cert is None else cert
    formal = (cert or {}).get("formal") or {}
    if not formal.get("available", True):
        return []
    out = []
    closed_by_roa = list(formal.get("balls_closed_by_local_roa") or [])  # their ball lies in the local ROA
    entries = [(formal.get("learned"), run.lyapunov)] + [(c, None) for c in formal.get("comparison") or []]
    for d, module in entries:
        if not isinstance(d, dict) or not d.get("verified") or not (float(d.get("level") or 0) > 0):
            continue
        if module is None:
            if not d.get("matrix"):
                continue
            P = torch.as_tensor(np.asarray(d["matrix"], dtype=float), dtype=torch.get_default_dtype())

            def module(x, P=P):
                return ((x @ P) * x).sum(-1)
        out.append({"name": str(d.get("lyapunov", "V")), "level": float(d["level"]), "V": module,
                    "ball": float(d.get("ball") or 0.0),
                    "closed": bool(d.get("asymptotically_stable")) or d.get("lyapunov") in closed_by_roa})
    loc = next((d for d in formal.get("local_roa") or [] if isinstance(d, dict) and d.get("verified")
                and float(d.get("beta") or 0) > 0 and d.get("P")), None)
    if loc is not None:
        P = torch.as_tensor(np.asarray(loc["P"], dtype=float), dtype=torch.get_default_dtype())
        out.append({"name": f"local ROA, x' P x with P: {loc.get('name', '?')}", "level": float(loc["beta"]),
                    "V": lambda x, P=P: ((x @ P) * x).sum(-1), "ball": 0.0, "closed": True})
    return out


def basin_entry(cert: dict | None) -> tuple[dict, dict] | None:
    """``(the verified set's entry, its basin's entry)`` in a certificate's data: the learned ``V``'s,
    else the quadratic set that anchored the basin (``formal.basin_anchor``), else ``None``."""
    formal = (cert or {}).get("formal")
    if not isinstance(formal, dict) or not formal.get("available", True):
        return None
    for key in ("learned", "basin_anchor"):
        region = formal.get(key)
        d = region.get("basin") if isinstance(region, dict) else None
        if isinstance(d, dict) and d.get("verified") and region.get("asymptotically_stable"):
            return region, d
    return None


def verified_basin(cert: dict | None):
    """The verified basin in a certificate as a :class:`~nldpc.certificates.basin.BasinCertificate`
    (see :func:`basin_entry`), or ``None``."""
    from ..certificates.basin import BasinCertificate

    found = basin_entry(cert)
    return None if found is None else BasinCertificate.from_dict(found[1])


def slice_planes(run, *, count: int = 3) -> list[PlaneSlice]:
    """The state box with a margin on ``(0, 1)`` for ``nx = 2``; for ``nx > 2`` up to ``count`` slices
    through the origin: the default plane, then ``(0, 1)`` and consecutive pairs."""
    nx = run.problem.nx
    pairs = [default_dims(run)] if nx > 2 else [(0, 1)]
    for k in range(0, nx - 1, 2) if nx > 2 else ():
        pairs.append((k, k + 1))
    if nx > 2 and nx % 2:
        pairs.append((nx - 2, nx - 1))
    seen: list[tuple[int, int]] = []
    for p in pairs:
        if p not in seen:
            seen.append(p)
    return [default_plane(run, dims=p, which="box") for p in seen[:count]]


def _fit(plane: PlaneSlice, sets: list[dict], *, rays: int = 72) -> PlaneSlice:
    """The plane zoomed to the verified sets (1.3 times their extent along rays from the origin, found by
    bisection on ``V <= c``), never beyond the given extent; the plane itself when there are none."""
    if not sets:
        return plane
    ang = np.linspace(0.0, 2 * np.pi, rays, endpoint=False)
    d = np.stack([np.cos(ang) * max(abs(v) for v in plane.xlim), np.sin(ang) * max(abs(v) for v in plane.ylim)], 1)
    ext = np.zeros(2)
    for s in sets:
        lo, hi = np.zeros(rays), np.ones(rays)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            inside = batched(s["V"], plane.lift(d * mid[:, None])) <= s["level"]
            lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
        ext = np.maximum(ext, np.abs(d * hi[:, None]).max(0))
    if not np.all(ext > 0):
        return plane
    hx = min(1.3 * ext[0], max(abs(v) for v in plane.xlim))
    hy = min(1.3 * ext[1], max(abs(v) for v in plane.ylim))
    i, j = plane.dims
    c = plane.center
    return PlaneSlice(plane.dims, c, (c[i] - hx, c[i] + hx), (c[j] - hy, c[j] + hy))


def verified_region(run, *, ax=None, planes: list[PlaneSlice] | None = None, resolution: int = 201) -> Plot:
    """Draw the verified sets of the run's certificate on 2-D planes (slices through 0 for ``nx > 2``).

    Parameters
    ----------
    run : TrainedRun
    ax : Axes or sequence of Axes, optional, keyword-only
        One per plane; a new figure when omitted.
    planes : list of PlaneSlice, optional, keyword-only
        Default :func:`slice_planes`, each zoomed to the verified sets.
    resolution : int, keyword-only
        Grid points per axis on which each ``V`` is evaluated.

    Returns
    -------
    Plot
        ``artists``: ``"sets"`` (name -> list of ContourSet, one per plane), ``"ball"``, ``"legend"``,
        ``"stamp"`` (the text naming the weights); ``notes`` say what was not drawn.
    """
    mpl = require_matplotlib()
    Line2D, Patch = mpl.lines.Line2D, mpl.patches.Patch
    cert = read_certificate(run)
    sets = verified_sets(run, cert)
    basin = verified_basin(cert)
    planes = planes or [p if basin is not None else _fit(p, sets) for p in slice_planes(run)]
    fig, axes, owned = new_figure(ax, count=len(planes), figsize=(max(5.2 * len(planes), 7.0), 5.8))
    names, _, labels = state_labels(run)
    notes: list[str] = []
    if not sets:
        notes.append("no verified set: the run has no current certificate.json with a verified level "
                     "(run nldpc certify)")
    box = run.problem.state_set
    lo, hi = np.asarray(box.lower, float), np.asarray(box.upper, float)
    art: dict = {"sets": {s["name"]: [] for s in sets}, "ball": []}
    for plane, a in zip(planes, axes, strict=True):
        i, j = plane.dims
        XX, YY, X = plane.grid(resolution)
        if basin is not None:  # drawn where Omega is not (the shades would mix)
            inside = basin.in_cells(X).reshape(XX.shape)
            if sets and sets[0]["name"].startswith("learned"):
                inside &= batched(sets[0]["V"], X).reshape(XX.shape) > sets[0]["level"]
            inside = inside.astype(float)
            if inside.any():
                art.setdefault("basin", []).append(
                    a.contourf(XX, YY, inside, levels=[0.5, 1.5], colors=[COLORS["basin"]], alpha=0.3))
        for k, s in enumerate(sets):
            V = batched(s["V"], X).reshape(XX.shape)
            col = _PALETTE[k % len(_PALETTE)]
            if V.min() < s["level"]:
                a.contourf(XX, YY, V, levels=[-np.inf, s["level"]], colors=[col], alpha=0.18 if k else 0.3)
                art["sets"][s["name"]].append(a.contour(XX, YY, V, levels=[s["level"]], colors=[col],
                                                        linewidths=2.0))
        r = next((s["ball"] for s in sets if s["ball"] > 0), 0.0)
        if r > 0:
            art["ball"].append(a.add_patch(mpl.patches.Rectangle((-r, -r), 2 * r, 2 * r, fill=False,
                                                                 ec="k", ls="--", lw=1.0)))
        if np.isfinite([lo[i], hi[i], lo[j], hi[j]]).all():
            a.add_patch(mpl.patches.Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False,
                                              ec=COLORS["box"], lw=1.4))
        a.plot(0.0, 0.0, "k+", ms=9, mew=1.4)
        a.set_xlim(plane.xlim)
        a.set_ylim(plane.ylim)
        a.set_xlabel(labels[i])
        a.set_ylabel(labels[j])
        sub = plane.description([_pretty(n) for n in names])
        a.set_title(sub.replace("; ", "\n") if sub else "state plane", fontsize="small")
    handles = []
    for k, s in enumerate(sets):
        how = "ball closed: converges to 0" if s["closed"] else "ball not closed"
        handles.append(Patch(fc=_PALETTE[k % len(_PALETTE)], alpha=0.5,
                             label=f"{s['name']}: $V \\leq$ {s['level']:.4g} ({how})"))
    if basin is not None:
        handles.append(Patch(fc=COLORS["basin"], alpha=0.5,
                             label=f"basin: cells proven to enter $V \\leq$ {basin.level:.4g} within "
                                   f"{basin.steps} steps"))
    r = next((s["ball"] for s in sets if s["ball"] > 0), 0.0)
    if r > 0:
        handles.append(Line2D([], [], color="k", ls="--", lw=1.0, label=f"ball $|x|_\\infty \\leq$ {r:.3g}"))
    handles.append(Line2D([], [], color=COLORS["box"], lw=1.4, label="state box"))
    art["legend"] = (fig.legend if owned else axes[0].legend)(handles=handles, loc="outside lower center" if owned
                                                              else "best", ncol=1 if len(planes) == 1 else 2,
                                                              fontsize="small", frameon=False)
    stamp = made_from(run.info)
    text = (f"made from model.safetensors sha256 {str(stamp['model_sha256'])[:16]}, config.toml sha256 "
            f"{str(stamp['config_sha256'])[:16]}")
    if owned:
        fig.suptitle("Formally verified region of attraction (sound bounds, not sampled)"
                     + ("" if sets else ": none verified"), fontsize="medium")
        art["stamp"] = fig.text(0.995, 0.005, text, ha="right", va="bottom", fontsize=6, color="#555555")
    else:
        art["stamp"] = axes[0].text(0.0, -0.25, text, transform=axes[0].transAxes, fontsize=6, color="#555555")
    if any(p.is_slice for p in planes):
        notes.append("slices through the origin (the other coordinates at 0)")
    return Plot(fig, tuple(axes), art, tuple(notes))
