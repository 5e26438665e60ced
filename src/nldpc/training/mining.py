"""Initial states whose closed loop breaks the constraints, mined during the joint phase.

A thousand training states cover a 6-D region thinly: on the suite's PVTOL the policy the
default recipe trained kept every training and dev trajectory inside the state box, yet 3 of
1000 held-out states broke it, all at the region's edge (``|theta_0| > 0.95``) and all at the
first step, states between the samples where the first action is too strong. With
``training.mine_states = n`` the joint phase draws, at four points (after epochs ``E k / 5``),
a pool of ``n`` initial states from the region of initial states (the train split's own
distribution), simulates the current policy's closed loop from all of them at once (no
gradient) over the rollout's length, and keeps the ones whose trajectory leaves the training
problem's state or input box, at most ``max(1, n_train / 40)`` a round and only those the
linearization's QP brings to the origin within the boxes (the filter the splits use, so no
unavoidable violation is chased), worst first. The QPs go in chunks of ``2 per_round``, the
breaking states in a random (seeded) order, until the round is full (ten chunks at most): in
worst-first order they would be spent on states nothing can save (on the double integrator all
of the worst 500 of 1353 breaking states), in mildest-first order they would miss the states
that break the box most (on PVTOL a held-out state 0.13 beyond the box stayed after such rounds).

From then on the kept states ride along in every batch's rollout **for the constraint penalties
only** (``nldpc_loss(..., cost_rows=...)``), at the training problem's current weights (the
multipliers' ``Q_h``, ``Q_g``): they are the region's hardest corners, and as ordinary training
states they also weighed on the objective's mean (PVTOL, seed 0: 1.053 of the optimum, against
1.014 without mining; as constraint-only rows 1.060, one run each, and 1.037 with a second
rollout per batch for them).

Not derived by the default recipe: on PVTOL's seed 1 the mined states, at the multipliers'
``Q_h`` of 100 x its start, made the policy so cautious that it reached the origin from 24 % of
the held-out states (82 % with the price capped at 10 x the start; ``benchmarks/RESULTS.md``,
"Mining the states that break the box").

This is training data, like the ``V`` phase's adversarial states
(:mod:`nldpc.training.adversarial`): nothing is claimed from it; the held-out evaluation and
the certificate decide. The pool's generator is seeded by the run's seed and the round, so a
run is reproduced bit for bit, and the added states are stored in the checkpoint, so a
resumed run continues with them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..problem import ControlProblem

__all__ = ["MINING_ROUNDS", "mining_epochs", "breaking_states", "Miner"]

#: Rounds of mining in a joint phase of ``E`` epochs: after epochs ``E k / 5``, ``k = 1..4``.
MINING_ROUNDS = 4


def mining_epochs(epochs: int) -> tuple[int, ...]:
    """The epochs after which a joint phase of ``epochs`` epochs mines (distinct, ``>= 1``)."""
    return tuple(sorted({max(1, (epochs * k) // (MINING_ROUNDS + 1)) for k in range(1, MINING_ROUNDS + 1)}))


@torch.no_grad()
def breaking_states(problem: ControlProblem, policy: torch.nn.Module, pool: torch.Tensor, *,
                    steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows of ``pool`` whose closed loop breaks a constraint of ``problem``, worst first.

    Parameters
    ----------
    problem : ControlProblem
        Its plant, state and input sets (the training problem: boxes less the margin).
    policy : torch.nn.Module
        Read only.
    pool : Tensor, shape (m, nx)
    steps : int
        Closed-loop steps simulated.

    Returns
    -------
    states : Tensor, shape (k, nx)
    worst : Tensor, shape (k,)
        The largest constraint residual ``h > 0`` along each of their trajectories (states or
        inputs, in the sets' own units), decreasing.
    """
    x = pool
    worst = torch.zeros(pool.shape[0], dtype=pool.dtype)
    for _ in range(int(steps)):
        u = policy.first_action(x)
        worst = torch.maximum(worst, problem.input_set.residual(u).amax(-1))
        x = problem.plant.step(x, u)
        worst = torch.maximum(worst, problem.state_set.residual(x).amax(-1))
    # A trajectory that blew up (inf or nan) breaks the box too: rank it first.
    worst = torch.where(torch.isfinite(worst), worst, torch.full_like(worst, torch.finfo(worst.dtype).max))
    order = torch.argsort(worst, descending=True, stable=True)
    order = order[worst[order] > 0]
    return pool[order], worst[order]


class Miner:
    """The joint phase's mining rounds (module docstring), :func:`nldpc.train`'s ``augment``.

    Parameters
    ----------
    problem : ControlProblem
        The training problem (the one the epochs train on).
    pool : int
        Candidate initial states drawn per round.
    per_round : int
        Most states added per round.
    epochs : int
        Epochs of the joint phase (the rounds are :func:`mining_epochs` of it).
    steps : int
        Closed-loop steps simulated from each candidate.
    seed : int
    keep : callable, optional
        ``keep(states) -> bool mask``: the stabilizability filter; ``None`` keeps all.
    """

    def __init__(self, problem: ControlProblem, *, pool: int, per_round: int, epochs: int, steps: int,
                 seed: int, keep: Callable[[torch.Tensor], torch.Tensor] | None = None) -> None:
        self.problem, self.pool, self.per_round, self.steps = problem, int(pool), int(per_round), int(steps)
        self.seed, self.keep = int(seed), keep
        self.rounds = mining_epochs(epochs)
        self.log: list[dict] = []

    def __call__(self, epoch: int, policy: torch.nn.Module) -> torch.Tensor | None:
        """States mined after ``epoch``, ``(k, nx)`` (``None`` when it is not a round's epoch)."""
        if epoch not in self.rounds:
            return None
        k = self.rounds.index(epoch)
        gen = torch.Generator().manual_seed(self.seed * 7919 + 104729 + k)
        pool = self.problem.initial_states.sample(self.pool, generator=gen)
        device = next(policy.parameters()).device
        cand, worst = breaking_states(self.problem, policy, pool.to(device), steps=self.steps)
        cand, worst = cand.cpu(), worst.cpu()
        found = cand.shape[0]
        if self.keep is not None:  # QPs in chunks, in a random order, until the round is full (10 chunks at most)
            order = torch.randperm(found, generator=gen)
            cand, worst = cand[order], worst[order]
            size, kept = 2 * self.per_round, []
            for start in range(0, min(found, 10 * size), size):
                chunk = slice(start, start + size)
                ok = self.keep(cand[chunk])
                kept.append(torch.nonzero(ok)[:, 0] + start)
                if sum(c.numel() for c in kept) >= self.per_round:
                    break
            idx = torch.cat(kept) if kept else torch.zeros(0, dtype=torch.long)
            cand, worst = cand[idx], worst[idx]
            back = torch.argsort(worst, descending=True, stable=True)  # worst first again
            cand, worst = cand[back], worst[back]
        cand, worst = cand[: self.per_round], worst[: self.per_round]
        self.log.append({"epoch": epoch, "pool": self.pool, "breaking": found, "added": int(cand.shape[0]),
                         "worst": float(worst.max()) if worst.numel() else 0.0})
        return cand.to(device)
