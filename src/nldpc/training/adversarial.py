"""States where ``V`` fails to decrease, found by gradient ascent during the ``V`` phase.

The ``V`` phase fits the decrease on the trajectories it was given; the verifier then finds the
states in between where it fails (on the double integrator: states with a saturated first step
along which ``V`` is nearly level). ``training.lyapunov_adversarial = n`` runs, at four points of
the phase, ``n`` restarts of signed-gradient ascent on the training condition's relative excess

    g(x) = (V(F(x)) - (1 - decrease_rate) V(x)) / V(x),    ||x|| >= decrease_ball,

started at visited states, and adds the closed-loop trajectories of the states it ends at with
``g > 0`` whose loop converges (half to the train, half to the dev trajectories). This is training
data, not a certificate: the verifier still decides (Yang et al., ICML 2024, train on such
projected-gradient counterexamples; the library's falsifier, :mod:`nldpc.certificates.falsify`,
searches the certificate's own conditions in float64).
"""

from __future__ import annotations

import torch

from ..problem import ControlProblem

__all__ = ["decrease_adversaries", "adversarial_trajectories", "ADVERSARIAL_ROUNDS"]

#: Rounds of the search in a ``V`` phase of ``E`` epochs: after epochs ``E k / 5``, ``k = 1..4``.
ADVERSARIAL_ROUNDS = 4


def decrease_adversaries(problem: ControlProblem, policy: torch.nn.Module, lyapunov: torch.nn.Module,
                         starts: torch.Tensor, *, scale: torch.Tensor, steps: int = 20,
                         step: float = 0.01) -> torch.Tensor:
    """Signed-gradient ascent on ``g`` (module docstring) from ``starts``; the end states with ``g > 0``.

    Parameters
    ----------
    problem : ControlProblem
        Its plant, ``decrease_rate``, ``decrease_ball`` and (a box) state set, onto which the
        iterates are clamped.
    policy, lyapunov : torch.nn.Module
        Frozen here (only the states move).
    starts : Tensor, shape (m, nx)
    scale : Tensor, shape (nx,), keyword-only
        Per-state step unit (e.g. the region's half-widths).
    steps : int, keyword-only
    step : float, keyword-only
        First step as a fraction of ``scale``; it decays linearly to a tenth of that.

    Returns
    -------
    Tensor, shape (k, nx)
        Detached, in the dtype of ``starts``.
    """
    box = problem.state_set
    scale = scale.to(starts)
    rate, ball = problem.decrease_rate, problem.decrease_ball

    def excess(x: torch.Tensor) -> torch.Tensor:
        v = lyapunov(x)
        vf = lyapunov(problem.plant.step(x, policy.first_action(x)))
        return (vf - (1.0 - rate) * v) / v.clamp_min(torch.finfo(v.dtype).tiny)

    x = starts.detach().clone()
    for k in range(steps):
        x.requires_grad_(True)
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(excess(x).sum(), x)
        size = step * (1.0 - 0.9 * k / max(steps - 1, 1))
        x = box.clamp(x.detach() + size * scale * grad.sign())
    with torch.no_grad():
        ok = (excess(x) > 0) & (x.norm(dim=-1) >= ball)
    return x[ok].detach()


def adversarial_trajectories(problem: ControlProblem, policy: torch.nn.Module, lyapunov: torch.nn.Module,
                             visited: torch.Tensor, *, count: int, steps: int, seed: int, reach_tol: float,
                             scale: torch.Tensor) -> torch.Tensor:
    """One round of the search: ``count`` restarts from visited states, the converging ends' rollouts.

    Parameters
    ----------
    problem, policy, lyapunov
        As in :func:`decrease_adversaries`.
    visited : Tensor, shape (m, T + 1, nx)
        The phase's train trajectories; the restarts start at their states outside the ball,
        jittered by 1 % of ``scale`` (seeded).
    count : int, keyword-only
    steps : int, keyword-only
        Rollout length of the trajectories returned (the phase's).
    seed : int, keyword-only
    reach_tol : float, keyword-only
        A found state is kept when its rollout stays in the state box and ends within ``reach_tol``.
    scale : Tensor, shape (nx,), keyword-only

    Returns
    -------
    Tensor, shape (k, steps + 1, nx)
        ``k <= count``, in the dtype and on the device of ``visited``.
    """
    from ..rollout import closed_loop
    from .lyapunov_states import converging_mask

    nx = visited.shape[-1]
    pool = visited[:, :-1].reshape(-1, nx)
    pool = pool[pool.norm(dim=-1) >= problem.decrease_ball]
    if pool.shape[0] == 0:
        return visited[:0]
    gen = torch.Generator().manual_seed(int(seed))
    idx = torch.randint(pool.shape[0], (count,), generator=gen)
    jitter = 0.01 * scale.to(pool) * torch.randn(count, nx, generator=gen).to(pool)
    starts = problem.state_set.clamp(pool[idx] + jitter)
    found = decrease_adversaries(problem, policy, lyapunov, starts, scale=scale)
    if found.shape[0] == 0:
        return visited[:0]
    x0, ok = converging_mask(problem, policy, found.cpu().double(), steps=steps, tol=reach_tol)
    with torch.no_grad():
        return closed_loop(problem.plant, policy, x0[ok].to(visited), steps).x
