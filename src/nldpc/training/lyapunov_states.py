"""Initial states for the ``V``-only phase drawn beyond the training distribution.

A certificate can only cover states from which the trained policy actually converges. The
``V``-only phase (:func:`nldpc.refine_lyapunov`) may therefore fit ``V`` on the closed loop from
a wider region than the policy was trained on, keeping only the states whose rollout stays
inside the state constraints and ends near the origin: the policy's empirical region of
attraction. The policy itself, and so the control performance, is unchanged.
"""

from __future__ import annotations

import torch

from ..problem import ControlProblem
from ..rollout import closed_loop
from ..sets import Box

__all__ = ["converging_states"]


def converging_states(
    problem: ControlProblem,
    policy: torch.nn.Module,
    *,
    region: float | Box,
    count: int,
    steps: int,
    seed: int,
    tol: float = 0.01,
) -> torch.Tensor:
    """States uniform in ``region`` (within the state box) whose closed loop converges.

    Parameters
    ----------
    problem : ControlProblem
    policy : torch.nn.Module
        The trained (frozen) policy.
    region : float or Box, keyword-only
        The sampling box: a half-width ``b`` (the cube ``|x_i| <= b``) or per-state bounds; it
        is intersected with the state box when that is a box.
    count : int, keyword-only
        States drawn (before filtering).
    steps : int, keyword-only
        Rollout length of the check.
    seed : int, keyword-only
        Seed of the draw (its own generator).
    tol : float, keyword-only
        A state is kept when ``||x_steps|| < tol`` and every state of its rollout satisfies
        the state constraints.

    Returns
    -------
    Tensor, shape (kept, nx)
        ``kept <= count``; drawn in float64 and rounded to the dtype of the policy's parameters
        (float32 by default).
    """
    nx = problem.nx
    if isinstance(region, Box):
        if region.dim != nx:
            raise ValueError(f"converging_states: region has {region.dim} states, the problem {nx}")
        lo, hi = region.lower.double().cpu(), region.upper.double().cpu()
        ok_region = bool(torch.isfinite(lo).all() and torch.isfinite(hi).all() and (lo <= hi).all())
    else:
        ok_region = region > 0
        lo = torch.full((nx,), -float(region), dtype=torch.float64)
        hi = -lo
    if not (ok_region and count >= 1 and steps >= 1):
        raise ValueError(f"converging_states: need region > 0 (or a finite box), count >= 1, steps >= 1; "
                         f"got region={region!r}, count={count!r}, steps={steps!r}")
    box = problem.state_set
    if isinstance(box, Box):
        lo = torch.maximum(lo, box.lower.double().cpu())
        hi = torch.minimum(hi, box.upper.double().cpu())
    gen = torch.Generator().manual_seed(int(seed))
    x0 = lo + (hi - lo) * torch.rand(count, nx, generator=gen, dtype=torch.float64)
    like = next(iter(policy.parameters()), x0.float())  # a float64 policy (trained in float64) gets float64 states
    x0, device = x0.to(like.dtype), like.device
    with torch.no_grad():
        traj = closed_loop(problem.plant, policy, x0.to(device), steps)
        ok = problem.state_set.contains(traj.x, tol=0.0).all(1) & (traj.x[:, -1].norm(dim=-1) < tol)
    return x0[ok.cpu()]
