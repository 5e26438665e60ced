"""The second training phase: ``V`` alone on the closed loop of the fixed, trained policy.

Split from :mod:`nldpc.training.loop` (the joint phase, Algorithm 1), whose result types,
optimizer and divergence error it shares.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence

import torch

from ..problem import ControlProblem
from .loop import BestSoFar, EpochRecord, TrainingDiverged, TrainingResult, _schedule, adamw
from .progress import Callbacks, TrainingCallback


def refine_lyapunov(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov: torch.nn.Module,
    train_states: torch.Tensor,
    dev_states: torch.Tensor,
    *,
    epochs: int,
    lr: float = 1e-3,
    steps: int = 50,
    device: str | torch.device = "cpu",
    progress: bool = True,
    progress_stream=None,
    on_epoch: Callable[[EpochRecord, dict], None] | None = None,
    start_epoch: int = 0,
    optimizer_state: dict | None = None,
    best: BestSoFar | None = None,
    stop: Callable[[], bool] | None = None,
    callbacks: Sequence[TrainingCallback] = (),
    group=None,
    batch_size: int | None = None,
    seed: int = 0,
    reach_tol: float = 0.01,
    lr_schedule: str = "constant",
    adversarial: int = 0,
    thin_after: int = 0,
    thin_every: int = 1,
    patience: int = 0,
) -> TrainingResult:
    """Train ``V`` alone on the closed loop of a fixed policy (a second phase after :func:`~nldpc.training.loop.train`).

    The closed-loop trajectories of the frozen policy are rolled out once; ``V`` is then
    fitted to decrease along them with the problem's decrease penalty. The policy, and
    so the control performance, is untouched; the dev split selects the returned ``V``.
    With ``problem.Q_local > 0`` the local Lyapunov term on the frozen policy's linearization
    (:mod:`nldpc.training.local_lyapunov`) is added to the penalty of both splits.

    Parameters
    ----------
    problem, policy, lyapunov
        ``lyapunov`` is trained in place.
    train_states, dev_states : Tensor, shape (m, nx)
    epochs : int, keyword-only
    lr : float, keyword-only
    steps : int, keyword-only
        Rollout length; every visited state contributes a decrease condition.
    device, progress, progress_stream
        As in :func:`~nldpc.training.loop.train`.
    on_epoch : callable, optional, keyword-only
        ``on_epoch(record, state)`` after every epoch, as in :func:`~nldpc.training.loop.train`; ``state`` holds
        ``epoch, policy, lyapunov, optimizer, best_epoch, best_dev_loss`` and ``best``
        (``{"lyapunov": state_dict}``: the policy is not trained here).
    start_epoch : int, keyword-only
        Epochs of this phase already done (resuming); ``lyapunov`` then holds the weights
        at the end of epoch ``start_epoch``. The rollouts depend only on the policy and the
        states, so a resumed phase reproduces the uninterrupted one.
    optimizer_state : dict, optional, keyword-only
        AdamW state (of ``lyapunov``'s parameters) to resume from.
    best : BestSoFar, optional, keyword-only
        Best dev epoch of the epochs already done (resuming), ``weights = {"lyapunov": ...}``;
        without it the weights ``lyapunov`` starts from are the best of epoch ``start_epoch``.
    stop : callable, optional, keyword-only
        As in :func:`~nldpc.training.loop.train`: checked after every epoch but the last (after ``on_epoch``).
    callbacks : sequence of TrainingCallback, keyword-only
        As in :func:`~nldpc.training.loop.train`, with ``phase="lyapunov"``.
    group : ProcessGroup, optional, keyword-only
        As in :func:`~nldpc.training.loop.train`: each rank rolls out its share of the train and dev states
        (with ``batch_size``, every train state, and takes its share of every batch).
    batch_size : int, optional, keyword-only
        Trajectories per AdamW step (``None``, or at least the train states: full batch, one step
        per epoch). Mini-batches give more steps for the same work: the phase's cost is the
        penalty's forward and backward over every visited state, whatever the batching.
    seed : int, keyword-only
        Seeds the mini-batches' shuffling (a resumed phase replays the earlier epochs' draws) and the
        searches of ``adversarial``.
    reach_tol : float, keyword-only
        A state found by ``adversarial`` is kept when its rollout stays in the state box and ends
        within ``reach_tol`` of the origin.
    adversarial : int, keyword-only
        Restarts of the search for states where ``V`` fails to decrease
        (:mod:`nldpc.training.adversarial`), in each of its four rounds; 0: off. Their converging
        trajectories join the train and dev trajectories; the best dev epoch is chosen anew after
        each round (on the larger dev set). Not with ``group`` and not resumable mid-phase.
    lr_schedule : {"constant", "cosine"}, keyword-only
        As in :func:`~nldpc.training.loop.train`: cosine decays ``lr`` to 0 over the ``epochs``
        (a resumed phase continues the schedule).
    thin_after, thin_every : int, keyword-only
        Both splits' penalty keeps the pairs from step ``thin_after`` on every ``thin_every``-th
        (:func:`~nldpc.training.loss.trajectory_decrease_penalty`); ``thin_every = 1``: every pair.
    patience : int, keyword-only
        Early stopping: the phase ends after ``patience`` epochs without a lower dev penalty than
        the best so far, or as soon as the dev penalty is 0 (no later epoch can beat it: the
        selection keeps the first best). Either way the returned ``V`` is the best epoch's, the
        same as a full run's whenever no later epoch would have improved on it; ``stopped_at``
        stays ``None`` (the phase is complete, not interrupted). With ``adversarial`` it starts
        counting after the last round. 0: every epoch runs.

    Returns
    -------
    TrainingResult
        ``history`` holds the decrease penalty (plus ``Q_local`` times the local term) under ``"lyapunov"``.
    """
    from ..rollout import closed_loop
    from .loss import trajectory_decrease_penalty

    if not (isinstance(start_epoch, int) and 0 <= start_epoch <= epochs):
        raise ValueError(f"start_epoch: expected an integer in [0, epochs = {epochs}], got {start_epoch!r}")
    device = torch.device(device)
    policy.to(device)
    lyapunov.to(device)
    problem.plant.to(device)
    opt = adamw(lyapunov.parameters(), lr=lr, weight_decay=0.0)  # before the broadcast, as in train()
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    if batch_size is not None and not (isinstance(batch_size, int) and batch_size >= 1):
        raise ValueError(f"training.lyapunov_batch_size: expected an integer >= 1, got {batch_size!r}")
    if not (isinstance(adversarial, int) and adversarial >= 0):
        raise ValueError(f"training.lyapunov_adversarial: expected an integer >= 0, got {adversarial!r}")
    if adversarial and (group is not None or start_epoch or best is not None):
        raise ValueError("training.lyapunov_adversarial: not with distributed training or a resumed V phase (the "
                         "states it adds depend on V at its rounds); set it to 0 or restart the phase")
    for name, v, least in (("lyapunov_thin_after", thin_after, 0), ("lyapunov_thin_every", thin_every, 1),
                           ("lyapunov_patience", patience, 0)):
        if not (isinstance(v, int) and v >= least):
            raise ValueError(f"training.{name}: expected an integer >= {least}, got {v!r}")
    if lr_schedule not in ("constant", "cosine"):
        raise ValueError(f"training.lyapunov_lr_schedule: expected 'constant' or 'cosine', got {lr_schedule!r}")
    m = int(train_states.shape[0])
    batch = batch_size if batch_size is not None and batch_size < m else None
    states, weights = (train_states, dev_states), (1.0, 1.0)
    if group is not None:  # each rank its share of both splits, its penalty weighted by that share
        from .distributed import broadcast_modules, share, world

        broadcast_modules(group, policy, lyapunov)
        rank, size = world(group)
        bounds = [share(X.shape[0], rank, size) for X in states]
        if batch:  # every rank rolls out every train state and takes its share of each batch
            bounds[0] = (0, m)
        weights = tuple((hi - lo) / X.shape[0] for (lo, hi), X in zip(bounds, states, strict=True))
        states = tuple(X[lo:hi] for (lo, hi), X in zip(bounds, states, strict=True))
    with torch.no_grad():
        trajs = [closed_loop(problem.plant, policy, X.to(device), steps).x for X in states]
    M = None
    fresh = start_epoch == 0 and best is None  # (a resumed phase has V mid-phase)
    R = getattr(lyapunov, "R", None)
    zero_R = isinstance(R, torch.Tensor) and not bool((R != 0).any())
    if problem.Q_local > 0 or (fresh and zero_R):  # the policy is frozen: its linearized closed loop once
        from .local_lyapunov import closed_loop_matrix, feasible_start, local_lyapunov_penalty, quadratic_start

        with torch.no_grad():
            M0 = closed_loop_matrix(problem, policy)
        if fresh and zero_R:
            quadratic_start(problem, lyapunov, M0, train_states)
        if problem.Q_local > 0:
            M = M0
            if fresh:
                feasible_start(problem, lyapunov, M)

    def penalty(x: torch.Tensor) -> torch.Tensor:
        out = trajectory_decrease_penalty(problem, lyapunov, x, thin_after=thin_after, thin_every=thin_every)
        if M is not None:
            out = out + problem.Q_local * local_lyapunov_penalty(problem, policy, lyapunov, M=M).to(out)
        return out

    if group is not None:
        from .distributed import reduce_step, reduce_values

        v_params = list(lyapunov.parameters())

        def local(i: int, idx: torch.Tensor | None = None) -> torch.Tensor:
            """This rank's weighted share of the penalty of split ``i`` (0 without states): its rollouts, or
            with ``idx`` (a mini-batch of the train split, held whole by every rank) its share of that batch."""
            x, w = trajs[i], weights[i]
            if idx is not None:
                lo, hi = share(idx.shape[0], rank, size)
                x, w = x[idx[lo:hi]], (hi - lo) / idx.shape[0]
            if x.shape[0] == 0:
                return torch.zeros((), dtype=torch.float64)
            return penalty(x) * w

        def dev_penalty() -> float:
            with torch.no_grad():
                return float(reduce_values(local(1).double().reshape(1), group)[0])

    bar = Callbacks(callbacks, progress=progress, stream=progress_stream, phase="lyapunov", total=epochs,
                    start_epoch=start_epoch)
    if best is None:
        best_weights = copy.deepcopy(lyapunov.state_dict())
        if group is not None:
            best_dev = dev_penalty()
        else:
            with torch.no_grad():
                best_dev = float(penalty(trajs[1]))
        best_epoch = start_epoch
    else:
        best_epoch, best_dev, best_weights = best.epoch, best.dev_loss, copy.deepcopy(best.weights["lyapunov"])
    gen = None
    if batch:  # the same permutations on every rank; a resumed phase replays the epochs done
        gen = torch.Generator().manual_seed(int(seed))
        for _ in range(start_epoch):
            torch.randperm(m, generator=gen)

    def train_epoch(epoch: int) -> float:
        """One epoch of AdamW steps on the train trajectories; the epoch's penalty (batch-weighted)."""
        m = int(trajs[0].shape[0])  # (grows with the adversarial rounds)
        batches: list[torch.Tensor | None] = [None]
        if batch:
            perm = torch.randperm(m, generator=gen).to(trajs[0].device)
            batches = [perm[k:k + batch] for k in range(0, m, batch)]
        total = 0.0
        for idx in batches:
            n = m if idx is None else int(idx.shape[0])
            opt.zero_grad(set_to_none=True)
            if group is None:
                loss = penalty(trajs[0] if idx is None else trajs[0][idx])
                value = float(loss.detach())
                if math.isfinite(value):
                    loss.backward()
            else:
                part = local(0, idx)
                if part.requires_grad:
                    part.backward()
                value = float(reduce_step(v_params, part.detach().double().reshape(1), group)[0])
            if not math.isfinite(value):
                lyapunov.load_state_dict(best_weights)
                raise TrainingDiverged(epoch, "lyapunov")
            opt.step()
            total += value * (n / m)
        return total

    rounds, added, scale = set(), 0, None
    if adversarial:
        from .adversarial import ADVERSARIAL_ROUNDS, adversarial_trajectories

        rounds = {k * epochs // (ADVERSARIAL_ROUNDS + 1) for k in range(1, ADVERSARIAL_ROUNDS + 1)} - {0}
        scale = train_states.abs().amax(0).clamp_min(torch.finfo(torch.float32).tiny)
    stopped_at, history, t0 = None, [], time.perf_counter()
    for epoch in range(start_epoch + 1, epochs + 1):
        te = time.perf_counter()
        _schedule(opt, lr, lr_schedule, epoch, epochs)
        loss = train_epoch(epoch)
        if epoch in rounds:
            found = adversarial_trajectories(problem, policy, lyapunov, trajs[0], count=adversarial, steps=steps,
                                             seed=seed + 11 * epoch, reach_tol=reach_tol, scale=scale)
            trajs[0], trajs[1] = torch.cat([trajs[0], found[0::2]]), torch.cat([trajs[1], found[1::2]])
            added += int(found.shape[0])
            best_dev = math.inf  # the dev set changed: this epoch's V is the first on it
        if group is not None:
            dev = dev_penalty()
        else:
            with torch.no_grad():
                dev = float(penalty(trajs[1]))
        if dev < best_dev:
            best_dev, best_epoch, best_weights = dev, epoch, copy.deepcopy(lyapunov.state_dict())
        record = EpochRecord(epoch, {"lyapunov": loss, **({"added_states": added} if adversarial else {})},
                             {"lyapunov": dev},
                             time.perf_counter() - te, opt.param_groups[0]["lr"])
        history.append(record)
        if on_epoch is not None:
            on_epoch(record, {"epoch": epoch, "policy": policy, "lyapunov": lyapunov, "optimizer": opt,
                              "best_epoch": best_epoch, "best_dev_loss": best_dev,
                              "best": {"lyapunov": best_weights}})
        bar.epoch(record)
        if stop is not None and epoch < epochs and stop():
            stopped_at = epoch
            break
        if patience and epoch >= max(rounds, default=0) and (best_dev == 0 or epoch - best_epoch >= patience):
            break  # early stop: the best epoch's V, the phase complete
    bar.close()
    lyapunov.load_state_dict(best_weights)
    return TrainingResult(best_epoch, best_dev, history, time.perf_counter() - t0, stopped_at)

