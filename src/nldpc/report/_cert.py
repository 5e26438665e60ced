"""The certificate in the report: one summary line, a small table (what, value, holds on), the statements.

Everything is read from ``certificate.json`` (as :func:`nldpc.certify_run` writes it) except
the share of the stabilizable set, which is estimated here by sampling (one QP per sampled state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["StabilizableShare", "stabilizable_share", "summary_line", "certificate_rows", "statements"]


@dataclass(frozen=True)
class StabilizableShare:
    """Sampled share of the stabilizable set in ``Omega_c``; ``share`` is ``None`` (see ``note``) if not computed."""

    share: float | None
    stderr: float = math.nan
    stabilizable: int = 0
    samples: int = 0
    note: str = ""
    with_basin: float | None = None


def stabilizable_share(run, level: float | None, *, samples: int = 500, seed: int = 0,
                       cert: dict | None = None) -> StabilizableShare:
    """Share of the stabilizable states (uniform in the state box) that lie in ``Omega_c = {V <= level}``.

    A state is stabilizable when the constrained optimal-control QP over ``evaluation.steps``
    steps reaching the origin is feasible (:func:`nldpc.figures.maps.stabilizable_mask`); only
    linear plants with a finite state box qualify. With a verified basin in ``cert`` (the
    certificate's data), ``with_basin`` is the share in that basin or the set it enters.
    """
    from ..figures.maps import stabilizable_mask

    if level is None:
        return StabilizableShare(None, note="no verified level")
    box = run.problem.state_set
    lo, hi = np.asarray(box.lower, float), np.asarray(box.upper, float)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return StabilizableShare(None, note="the state box is not finite")
    rng = np.random.default_rng(seed)
    X = lo + (hi - lo) * rng.random((samples, lo.size))
    mask, note = stabilizable_mask(run, X)
    if mask is None:
        return StabilizableShare(None, note=note.replace("stabilizable set: not drawn", "not computed"))
    n = int(mask.sum())
    if n == 0:
        return StabilizableShare(None, samples=samples, note=f"no stabilizable state among {samples} samples")
    with torch.no_grad():
        v = run.lyapunov(torch.as_tensor(X[mask], dtype=torch.float64).to(next(run.lyapunov.parameters()).dtype))
    inside = (v.double().reshape(-1) <= level).numpy()
    p = float(inside.mean())
    return StabilizableShare(p, math.sqrt(p * (1 - p) / n), n, samples, with_basin=_basin_share(run, cert, X[mask]))


def _basin_share(run, cert: dict | None, X: np.ndarray) -> float | None:
    """Share of the states ``X`` in the certificate's verified basin or the set it enters (``None``: no basin)."""
    from ..figures.region import verified_basin

    basin = verified_basin(cert)
    if basin is None:
        return None
    region = _basin(cert)[0]
    if region.get("matrix"):
        P = np.asarray(region["matrix"], dtype=float)
        v = np.einsum("ki,ij,kj->k", X, P, X)
    else:
        with torch.no_grad():
            v = run.lyapunov(torch.as_tensor(X, dtype=next(run.lyapunov.parameters()).dtype)).double().numpy()
    return float(((v.reshape(-1) <= region["level"]) | basin.in_cells(X)).mean())


def _basin(cert: dict) -> tuple[dict, dict] | None:
    from ..figures.region import basin_entry

    return basin_entry(cert)


_LEARNED_KEYS = ("lyapunov", "level", "verified")
_STAT_KEYS = ("m", "delta", "steps", "distribution", "successes", "clopper_pearson_lower", "hoeffding_lower")


def _formal(cert: dict) -> dict | None:
    """The learned V's part, if in the format of :func:`nldpc.certify_run` (else the report falls back)."""
    formal = cert.get("formal")
    learned = formal.get("learned") if isinstance(formal, dict) and formal.get("available") else None
    return learned if isinstance(learned, dict) and all(k in learned for k in _LEARNED_KEYS) else None


def _statistical(cert: dict) -> dict | None:
    stat = cert.get("statistical")
    return stat if isinstance(stat, dict) and all(k in stat for k in _STAT_KEYS) else None


def _pct(p: float | None, se: float | None = None) -> str:
    if p is None or not math.isfinite(p):
        return "-"
    return f"{100 * p:.1f} %" + (f" (± {100 * se:.1f} %)" if se is not None and math.isfinite(se) and se > 0 else "")


def _ball(learned: dict) -> str:
    local = learned.get("local")
    if learned.get("asymptotically_stable"):
        return "ball closed (Omega_c lies in the region of attraction of the origin)"
    if isinstance(local, dict):
        return f"ball not closed ({local.get('reason', 'local stability not proven')})"
    return "ball not closed (not attempted)"


def summary_line(cert: dict, share: StabilizableShare | None = None, level: float | None = None) -> str:
    """The certificate's result in one line for the report's summary (``level``: fallback for other formats)."""
    parts = []
    learned = _formal(cert)
    formal = cert.get("formal")
    if learned is not None:
        if learned.get("verified"):
            s = (f"VERIFIED Omega_c = {{V <= {learned['level']:.4g}}}: {_pct(learned.get('volume_fraction'))} of "
                 "the state box")
            if share is not None and share.share is not None:
                s += f", {_pct(share.share)} of the stabilizable set (sampled)"
            parts.append(f"{s}; {_ball(learned)}")
        else:
            parts.append(f"formal: NOT VERIFIED (status {learned.get('status')}; largest level proven "
                         f"{learned.get('proven_level', 0):.4g})")
    elif isinstance(formal, dict) and formal.get("available") is False:
        parts.append("formal: not available")
    found = _basin(cert)
    if found is not None:
        region, b = found
        s = (f"basin VERIFIED (cells proven to enter {{V <= {region['level']:.4g}}} of {region['lyapunov']}): "
             f"{_pct(b.get('cell_fraction'))} of the state box")
        if share is not None and share.with_basin is not None:
            s += f", with that set {_pct(share.with_basin)} of the stabilizable set (sampled)"
        parts.append(s)
    best = next((r for r in _local_roas(cert) if r.get("verified")), None)
    if best is not None:
        parts.append(f"local ROA VERIFIED ({best['name']}: {{x' P x <= {best.get('beta', math.nan):.4g}}}, "
                     f"contains |x_i| <= {best.get('box', math.nan):.4g}, converges to the origin)")
    stat = _statistical(cert)
    if stat is not None:
        parts.append(f"statistical: success probability >= {stat['clopper_pearson_lower']:.4g} with confidence "
                     f"1 - {stat['delta']:g} (m = {stat['m']}, sampled, not a proof)")
    if not parts:
        return (f"verified level c = {level:.4g} (a certificate.json of another format; details below)"
                if level is not None else "no result nldpc can read in certificate.json (details below)")
    return "; ".join(parts)


def certificate_rows(cert: dict, share: StabilizableShare | None = None) -> list[list[str]]:
    """Rows ``[what, value, holds on]`` of the report's certificate table."""
    rows: list[list[str]] = []
    learned = _formal(cert)
    formal = cert.get("formal")
    if learned is not None:
        box = ", ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(learned.get("state_lower", []),
                                                               learned.get("state_upper", []), strict=True))
        if learned.get("verified"):
            rows.append([f"formal: verified level c of {learned['lyapunov']}", f"{learned['level']:.6g}"
                         + (" (a lower bound)" if learned.get("is_lower_bound") else ""),
                         "Omega_c = {V <= c}: invariant, constraints met, enters the ball (proof, float64)"])
            rows.append(["share of the state box", _pct(learned.get("volume_fraction"), learned.get("volume_stderr")),
                         f"the state box {box} (sampled volume of the proven Omega_c)"])
            if share is not None:
                value = _pct(share.share, share.stderr) if share.share is not None else f"not computed ({share.note})"
                where = (f"{share.stabilizable} of {share.samples} sampled states stabilizable (QP)"
                         if share.share is not None else "the stabilizable set")
                rows.append(["share of the stabilizable set", value, where])
            rows.append(["ball closed", "yes" if learned.get("asymptotically_stable") else "no",
                         f"|x|_inf <= {learned.get('ball', math.nan):.4g}: "
                         + ("convergence to the origin proven" if learned.get("asymptotically_stable")
                            else "trajectories reach the ball; convergence to the origin itself not claimed")])
        else:
            rows.append([f"formal: {learned['lyapunov']}", f"not verified (status {learned.get('status')})",
                         f"largest level proven {learned.get('proven_level', 0):.4g}, refuted above "
                         f"{learned.get('refuted_level', math.inf):.4g}"])
        for c in (x for x in (formal.get("comparison") or []) if isinstance(x, dict) and "level" in x):
            rows.append([f"comparison: {c.get('lyapunov', '?')}", f"c = {c['level']:.4g}" if c.get("verified")
                         else f"not verified ({c.get('status')})",
                         f"{_pct(c.get('volume_fraction'))} of the state box" if c.get("verified") else "-"])
    elif isinstance(formal, dict) and formal.get("available") is False:
        rows.append(["formal", "not available", str(formal.get("reason", ""))])
    found = _basin(cert)
    if found is not None:
        region, b = found
        rows.append([f"formal: verified basin of {region['lyapunov']}'s set", f"{_pct(b.get('cell_fraction'))} of "
                     "the state box", f"{b.get('proven_cells')} cells: constraints met, enter {{V <= "
                     f"{region['level']:.4g}}} within {b.get('steps')} steps (proof, float64)"])
        if share is not None and share.with_basin is not None:
            rows.append(["share of the stabilizable set, with the basin", _pct(share.with_basin),
                         f"{share.stabilizable} of {share.samples} sampled states stabilizable (QP)"])
    rows += local_roa_rows(cert)
    stat = _statistical(cert)
    if stat is not None:
        rows.append(["statistical: success probability (Clopper-Pearson)", f">= {stat['clopper_pearson_lower']:.4g}",
                     f"{stat['distribution']}; confidence 1 - {stat['delta']:g}; m = {stat['m']}, "
                     f"{stat['steps']} steps"])
        rows.append(["statistical: success probability (Hoeffding, paper)", f">= {stat['hoeffding_lower']:.4g}",
                     "the same samples"])
        rows.append(["statistical: successes", f"{stat['successes']} of {stat['m']}", "sampled, not a proof"])
    return rows


def _local_roas(cert: dict) -> list[dict]:
    formal = cert.get("formal")
    found = formal.get("local_roa") if isinstance(formal, dict) and formal.get("available") else None
    return [r for r in found if isinstance(r, dict) and "verified" in r and "name" in r] if isinstance(found, list) \
        else []


def local_roa_rows(cert: dict) -> list[list[str]]:
    """Rows of the stand-alone local regions of attraction ``{x' P x <= beta}`` (nonlinear plants)."""
    rows = []
    for r in _local_roas(cert):
        if r.get("verified"):
            rows.append([f"local ROA: {r['name']}", f"beta = {r.get('beta', math.nan):.4g}",
                         f"{{x' P x <= beta}} contains |x_i| <= {r.get('box', math.nan):.4g}: invariant, constraints "
                         "met, converges to the origin (proof, float64)"])
        else:
            rows.append([f"local ROA: {r['name']}", "not verified", str(r.get("reason", ""))])
    return rows


def statements(cert: dict) -> list[str]:
    """The plain-language statements, each once.

    The top-level ``statement`` is the formal and the statistical statement joined; the same
    sentences are stored again beside each part, so they are taken from one place only.
    """
    from ..figures._common import certificate_statements

    top = cert.get("statement")
    found = [s.strip() for s in top.split("\n\n") if s.strip()] if isinstance(top, str) and top.strip() \
        else certificate_statements(cert)
    return list(dict.fromkeys(found))
