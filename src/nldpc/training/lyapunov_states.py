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

__all__ = ["converging_states", "near_origin_states"]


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
    return _converging(problem, policy, x0, steps, tol)


def _converging(problem: ControlProblem, policy: torch.nn.Module, x0: torch.Tensor, steps: int,
                tol: float) -> torch.Tensor:
    """The rows of ``x0`` (float64) whose closed loop stays in the state box and ends within ``tol``."""
    x0, ok = converging_mask(problem, policy, x0, steps=steps, tol=tol)
    return x0[ok]


def converging_mask(problem: ControlProblem, policy: torch.nn.Module, x0: torch.Tensor, *, steps: int,
                    tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``x0`` in the policy's dtype and which rows' closed loop stays in the state box and ends within ``tol``.

    Returns
    -------
    (Tensor, Tensor)
        Shapes ``(m, nx)`` (on the CPU) and ``(m,)`` (bool).
    """
    like = next(iter(policy.parameters()), x0.float())  # a float64 policy (trained in float64) gets float64 states
    x0, device = x0.to(like.dtype), like.device
    with torch.no_grad():
        traj = closed_loop(problem.plant, policy, x0.to(device), steps)
        ok = problem.state_set.contains(traj.x, tol=0.0).all(1) & (traj.x[:, -1].norm(dim=-1) < tol)
    return x0, ok.cpu()


#: Distances of :func:`near_origin_states` from the origin, as fractions of the scale: 10^-2.5 .. 1.
NEAR_ORIGIN_DECADES = 2.5


def near_origin_states(
    problem: ControlProblem,
    policy: torch.nn.Module,
    *,
    scale: torch.Tensor,
    count: int,
    steps: int,
    seed: int,
    tol: float = 0.01,
) -> torch.Tensor:
    """States in every direction at log-uniform distances from the origin whose closed loop converges.

    Trajectories from a region approach the origin along the closed loop's slow directions
    only, so a ``V`` fitted on them is never asked to decrease from the other directions near
    the origin. There a ReLU ICNN's learned part can grow where ``F(x)`` leaves the linear piece
    around 0 that ``x`` lies in, and its increase, linear in the distance, beats the quadratic
    part's decrease: the verifier refuted the suite's 4-state ``V`` at ``V ~ 1e-5``
    (``benchmarks/RESULTS.md``, "The learned quadratic term"). These states show it those
    directions: ``x = r d * scale``, ``d`` uniform on the unit sphere, ``log10 r`` uniform in
    ``[-2.5, 0]``.

    Parameters
    ----------
    problem : ControlProblem
    policy : torch.nn.Module
        The trained (frozen) policy.
    scale : Tensor, shape (nx,), keyword-only
        Per-state size of the region (e.g. its half-widths).
    count : int, keyword-only
        States drawn (before filtering).
    steps, seed, tol
        As in :func:`converging_states` (own generator).

    Returns
    -------
    Tensor, shape (kept, nx)
        In the dtype of the policy's parameters.
    """
    nx = problem.nx
    scale = torch.as_tensor(scale, dtype=torch.float64).reshape(-1)
    if scale.numel() != nx or not bool((torch.isfinite(scale) & (scale > 0)).all()) or count < 1 or steps < 1:
        raise ValueError(f"near_origin_states: need {nx} finite positive scales, count >= 1, steps >= 1; got "
                         f"scale={scale.tolist()}, count={count!r}, steps={steps!r}")
    gen = torch.Generator().manual_seed(int(seed))
    d = torch.randn(count, nx, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True).clamp(min=1e-300)
    r = 10.0 ** (NEAR_ORIGIN_DECADES * (torch.rand(count, 1, generator=gen, dtype=torch.float64) - 1.0))
    return _converging(problem, policy, d * r * scale, steps, tol)
