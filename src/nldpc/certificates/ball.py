"""Choosing the exempt ball ``B_r`` before the proof (a sampled heuristic, stated as such).

A learned ``V`` often fails to decrease very close to the origin (with the ``tangent`` offset
the learned part vanishes there and ``V = eps |x|^2``; with the ``value`` offset it vanishes on
a half-space). The verifier exempts the box ``|x|_inf <= r``; a larger ``r`` lets larger levels
through but weakens the statement inside the ball. :func:`suggest_ball` samples the closed
loop and returns the smallest candidate ``r`` whose estimated largest level is within 5 % of the
best candidate's. Only the choice is sampled: the certificate is then proven for that ``r``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from ..sets import Box

__all__ = ["BallChoice", "suggest_ball", "BALL_FRACTIONS"]

BALL_FRACTIONS = (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.1)
F64 = torch.float64


@dataclass(frozen=True)
class BallChoice:
    """The chosen ``r`` and, per candidate, the sampled estimate of the largest level."""

    ball: float
    candidates: tuple[float, ...]
    estimates: tuple[float, ...]
    samples: int


def suggest_ball(problem, policy, lyapunov, *, samples: int = 100_000, seed: int = 0, margin: float = 0.0,
                 fractions: tuple[float, ...] = BALL_FRACTIONS) -> BallChoice:
    """Pick ``r`` for :func:`~nldpc.certificates.verify_region` by sampling (not a proof).

    Parameters
    ----------
    problem : ControlProblem
        With a finite box state set; candidates are ``fractions`` of its smallest half-width.
    policy, lyapunov : torch.nn.Module
        ``lyapunov`` may also be a matrix ``P`` (``V = x' P x``).
    samples : int, keyword-only
        Half uniform in the state box, half at log-uniform distances from the origin.
    margin : float, keyword-only
        The decrease the certificate will require, ``V(F(x)) - V(x) < -margin``.
    """
    box = problem.state_set
    if not isinstance(box, Box):
        raise ValueError("suggest_ball needs a box state set")
    lo, hi = box.lower.to(F64), box.upper.to(F64)
    hw = float((0.5 * (hi - lo)).min())
    pol = copy.deepcopy(policy).double().eval()
    plant = copy.deepcopy(problem.plant).double()
    if isinstance(lyapunov, torch.nn.Module):
        mod = copy.deepcopy(lyapunov).double().eval()

        def V(x):
            return mod(x)
    else:
        P = torch.as_tensor(lyapunov, dtype=F64)

        def V(x):
            return ((x @ P) * x).sum(-1)

    g = torch.Generator().manual_seed(seed + 11)
    n = lo.numel()
    half = samples // 2
    uni = lo + (hi - lo) * torch.rand(half, n, generator=g, dtype=F64)
    d = torch.rand(samples - half, n, generator=g, dtype=F64) * 2 - 1
    d = d / d.abs().amax(1, keepdim=True).clamp(min=1e-300)
    rad = hw * 10 ** (torch.rand(samples - half, 1, generator=g, dtype=F64) * 3.5 - 3.5)
    x = torch.cat([uni, torch.maximum(torch.minimum(d * rad, hi), lo)])
    face = lo + (hi - lo) * torch.rand(4096, n, generator=g, dtype=F64)
    which = torch.randint(n, (4096,), generator=g)
    face[torch.arange(4096), which] = torch.where(torch.rand(4096, generator=g) < 0.5, lo[which], hi[which])
    with torch.no_grad():
        v = V(x)
        dv = V(plant.step(x, pol.first_action(x))) - v
        box_level = float(V(face).min())
    r_inf = x.abs().amax(1)
    bad = dv >= -margin
    cands, ests = [], []
    for f in fractions:
        r = f * hw
        m = bad & (r_inf >= r)
        est = min(box_level, float(v[m].min()) if bool(m.any()) else float("inf"))
        inner = r_inf <= r
        with torch.no_grad():
            img = float(V(plant.step(x[inner], pol.first_action(x[inner]))).max()) if bool(inner.any()) else 0.0
        cands.append(r)
        ests.append(est if img < est else 0.0)
    best = max(ests)
    choice = next(r for r, e in zip(cands, ests, strict=True) if e >= 0.95 * best) if best > 0 else cands[1]
    return BallChoice(choice, tuple(cands), tuple(ests), samples)
