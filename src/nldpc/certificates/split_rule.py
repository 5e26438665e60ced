"""Which side of a branch-and-bound cell to halve: the split heuristic of :mod:`.search`.

Any choice keeps the partition (and so the proof) sound; the rule only decides how fast the bounds
tighten. ``"smear"`` halves the side that widens the crossing first-layer kinks of the policy (or of
an ICNN ``V``) most, weighted by each unit's influence on the output; ``"widest"`` the widest side.
"""

from __future__ import annotations

import torch

__all__ = ["SPLIT_RULES", "SLIVER", "kink_maps", "smear"]

F64 = torch.float64

SPLIT_RULES = ("smear", "widest")
SLIVER = 2.0  # the smear's side is used only while it is at least 1/SLIVER of the widest (relative)


def _influence(mats) -> torch.Tensor | None:
    """``1' |M_L| ... |M_1|``: how strongly each first-layer unit can move the output (``None`` if the
    shapes do not chain)."""
    v = None
    for M in reversed(mats):
        M = M.to(F64).abs()
        v = M.sum(0) if v is None else (v @ M if v.numel() == M.shape[0] else None)
        if v is None:
            return None
    return v


def kink_maps(cl, V) -> tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor], ...]:
    """The first affine maps ``z = W x + b`` of the policy and of an ICNN ``V`` whose sign changes
    are kinks of the bounded functions, with each unit's influence on the output (``(W, b, w)``;
    the split heuristic's view; empty for other models). A unit of influence 0 (e.g. behind a zero
    output layer) is no kink at all."""
    maps = []
    layers = getattr(getattr(cl, "policy", None), "layers", None)
    if layers:
        maps.append((*layers[0], _influence([W for W, _ in layers[1:]])))
    vw, vu = getattr(V, "W", None), getattr(V, "U", None)
    if vw:
        maps.append((*vw[0], _influence([U for U, _ in vu]) if vu else None))
    out = []
    for W, b, w in maps:
        w = torch.ones(W.shape[0], dtype=F64) if w is None or w.numel() != W.shape[0] else w
        out.append((W.to(F64), b.to(F64), w))
    return tuple(out)


def smear(kinks, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``(M, n)``: how much each side of each cell widens the first-layer pre-activations that
    cross their kink there, weighted by each unit's influence ``w_j`` on the output:
    ``sum_j [unit j crosses] w_j |W_ji| (hi_i - lo_i)`` (0 where none crosses).

    ``kinks``: the maps of :func:`kink_maps`; ``lo, hi``: ``(M, n)`` cells."""
    centre, width = 0.5 * (lo + hi), hi - lo
    out = torch.zeros_like(lo)
    for W, b, w in kinks:
        zc = centre @ W.T + b
        zr = (0.5 * width) @ W.abs().T
        out += (((zc.abs() < zr).to(F64) * w) @ W.abs()) * width
    return out
