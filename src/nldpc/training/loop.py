"""Algorithm 1 of the paper: joint training of the policy and the Lyapunov function.

One entry function, :func:`train`, with keyword options. The batch is processed as whole
tensors (one Python loop over rollout steps, none over samples). The dev split selects the
returned weights; a non-finite loss or parameter stops training with
:class:`TrainingDiverged` after the last good weights have been restored.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

import torch

from ..problem import ControlProblem
from .loss import ROLLOUTS, LossTerms, nldpc_loss
from .progress import Callbacks, TrainingCallback

__all__ = ["train", "TrainingResult", "TrainingDiverged", "EpochRecord", "BestSoFar"]


class TrainingDiverged(RuntimeError):
    """Raised when the loss or the parameters become non-finite.

    Attributes
    ----------
    epoch : int
        Epoch at which it happened.
    term : str
        Loss term (or ``"parameters"``) that went non-finite.
    """

    def __init__(self, epoch: int, term: str) -> None:
        self.epoch, self.term = epoch, term
        super().__init__(
            f"training diverged at epoch {epoch}: the {term!r} term became non-finite (NaN or inf); "
            "the last good weights were kept. Lower training.lr, or check the plant and the weights"
        )


@dataclass(frozen=True)
class EpochRecord:
    """Losses of one epoch on the training and dev sets, by term."""

    epoch: int
    train: dict[str, float]
    dev: dict[str, float]
    seconds: float
    lr: float


@dataclass(frozen=True)
class BestSoFar:
    """The best dev epoch of a run so far, to resume a run where it stopped.

    Attributes
    ----------
    epoch : int
    dev_loss : float
        ``inf`` before the first epoch.
    weights : dict
        ``{"policy": state_dict, "lyapunov": state_dict}``.
    """

    epoch: int
    dev_loss: float
    weights: dict = field(repr=False)


@dataclass(frozen=True)
class TrainingResult:
    """Outcome of :func:`train`.

    Attributes
    ----------
    best_epoch : int
        Epoch whose weights were restored (lowest dev loss).
    best_dev_loss : float
    history : list of EpochRecord
    seconds : float
        Wall time of the training loop.
    stopped_at : int or None
        Last epoch done when ``stop()`` ended training early; ``None`` if all epochs ran.
    """

    best_epoch: int
    best_dev_loss: float
    history: list[EpochRecord] = field(repr=False)
    seconds: float
    stopped_at: int | None = None


def _state(policy: torch.nn.Module, lyapunov: torch.nn.Module) -> dict:
    # Tensor clones, not copy.deepcopy: this runs every epoch and deepcopy's overhead showed in profiles.
    return {"policy": {k: v.detach().clone() for k, v in policy.state_dict().items()},
            "lyapunov": {k: v.detach().clone() for k, v in lyapunov.state_dict().items()}}


def adamw(params, *, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW, with the single-kernel (``fused``) update where this torch has it for the device.

    The fused update is the same algorithm in one pass over all parameters; on the paper's
    double integrator it takes 0.13 ms a step against 0.8 ms for the per-tensor loop.
    """
    params = list(params)
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):  # older torch: no fused kernel for this device
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def _finite(*modules: torch.nn.Module) -> bool:
    return all(torch.isfinite(p).all() for m in modules for p in m.parameters())


def _project(policy: torch.nn.Module) -> None:
    """The policy's own weight constraints after a step (:meth:`nldpc.MLPPolicy.project_`), if it has any."""
    project = getattr(policy, "project_", None)
    if callable(project):
        project()


def train(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov: torch.nn.Module,
    train_states: torch.Tensor,
    dev_states: torch.Tensor,
    *,
    epochs: int = 300,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    batch_size: int | None = None,
    rollout: str = "open_loop",
    rollout_steps: int | None = None,
    lr_schedule: str = "constant",
    grad_clip: float | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
    progress: bool = True,
    progress_stream=None,
    on_epoch: Callable[[EpochRecord, dict], None] | None = None,
    start_epoch: int = 0,
    optimizer_state: dict | None = None,
    best: BestSoFar | None = None,
    stop: Callable[[], bool] | None = None,
    callbacks: Sequence[TrainingCallback] = (),
    multipliers=None,
    group=None,
    augment: Callable[[int, torch.nn.Module], torch.Tensor | None] | None = None,
    added: Sequence[tuple[int, torch.Tensor]] = (),
) -> TrainingResult:
    """Train policy and Lyapunov function jointly with AdamW (paper Algorithm 1).

    Parameters
    ----------
    problem : ControlProblem
    policy, lyapunov : torch.nn.Module
        Trained in place; on return they hold the weights of the best dev epoch.
    train_states, dev_states : Tensor, shape (m, nx)
        Initial states of the training and dev (model-selection) splits.
    epochs : int, keyword-only
    lr, weight_decay : float, keyword-only
        AdamW step size and decoupled weight decay.
    batch_size : int, optional, keyword-only
        Mini-batch size; ``None`` (default) is full batch.
    rollout : {"open_loop", "closed_loop"}, keyword-only
        Paper's open-loop prediction graph, or the receding-horizon closed loop.
    rollout_steps : int, optional, keyword-only
        Length of closed-loop rollouts (default: the horizon).
    lr_schedule : {"constant", "cosine"}, keyword-only
    grad_clip : float, optional, keyword-only
        Clip the gradient norm of all parameters together.
    seed : int, keyword-only
        Seeds mini-batch shuffling.
    device : str or torch.device, keyword-only
    progress : bool, keyword-only
        Show the progress of the phase on ``progress_stream`` (default stderr) with every loss
        term (:class:`~nldpc.training.progress.TrainingProgress`).
    on_epoch : callable, optional, keyword-only
        ``on_epoch(record, state)`` after every epoch, where ``state`` holds
        ``epoch, policy, lyapunov, optimizer, best_epoch, best_dev_loss, best`` (used to
        write logs and checkpoints).
    start_epoch : int, keyword-only
        Epochs already done (resuming); training runs from ``start_epoch + 1`` to ``epochs``.
    optimizer_state : dict, optional, keyword-only
        AdamW state to resume from.
    best : BestSoFar, optional, keyword-only
        Best dev epoch of the epochs already done (resuming), so that model selection
        continues as in an uninterrupted run.
    stop : callable, optional, keyword-only
        Checked after every epoch (after ``on_epoch``); when it returns true, training ends
        there with the best weights restored and ``stopped_at`` set (clean interruption).
    callbacks : sequence of TrainingCallback, keyword-only
        Started with ``phase="joint"``, called after every epoch (after ``on_epoch``), never
        closed here (e.g. :class:`~nldpc.training.tensorboard.TensorBoardLogger`).
    multipliers : DualAscent, optional, keyword-only
        Adaptive penalty weights (:mod:`nldpc.training.multipliers`): the epochs train on
        ``multipliers.problem()``, updated from every epoch's dev terms; model selection uses
        ``multipliers.score``, and the weights go into the dev record as ``"w_Q_h"`` ...
    group : ProcessGroup, optional, keyword-only
        Train data-parallel over this ``torch.distributed`` group (:mod:`nldpc.training.distributed`):
        every rank passes the same arguments, takes its share of every batch and of the dev
        split, and ends with the same weights (rank ``0``'s initial weights are broadcast
        first). ``stop`` and ``on_epoch`` must then agree across ranks (a collective ``stop``:
        :func:`~nldpc.training.distributed.agreed_stop`). ``None``: one process.
    augment : callable, optional, keyword-only
        ``augment(epoch, policy)`` after every epoch's dev pass: initial states ``(k, nx)`` rolled
        out with every batch from the next epoch on, whose rows count in the constraint penalties'
        means beside the batch's (not in the objective, not in the decrease); or ``None`` (e.g. a
        :class:`~nldpc.training.mining.Miner`). Not with ``group``.
    added : sequence of (int, Tensor), keyword-only
        States ``augment`` returned after the given epochs in earlier sessions (resuming), in
        order, all of epochs ``<= start_epoch``. The ``on_epoch`` state carries the list so far
        as ``"added"``.

    Returns
    -------
    TrainingResult

    Raises
    ------
    TrainingDiverged
        If a loss term or a parameter becomes non-finite.
    """
    _check_options(rollout=rollout, lr_schedule=lr_schedule, epochs=epochs, lr=lr, start_epoch=start_epoch)
    if group is not None and (augment is not None or added):
        raise ValueError("train: augment / added (states added during training) are not supported with group")
    device = torch.device(device)
    policy.to(device)
    lyapunov.to(device)
    problem.plant.to(device)
    X = train_states.to(device)
    Xdev = dev_states.to(device)
    params = list(policy.parameters()) + list(lyapunov.parameters())
    opt = adamw(params, lr=lr, weight_decay=weight_decay)
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    if group is not None:  # DDP semantics: every rank starts from rank 0's weights
        from .distributed import broadcast_modules

        # After the optimizer: its construction imports torch._dynamo (seconds, varying by rank), and
        # this collective is then the last point where the ranks wait for each other before the epochs.
        broadcast_modules(group, policy, lyapunov)
    added = [(int(e), a) for e, a in added]
    if any(e > start_epoch for e, _ in added):
        raise ValueError(f"train: added states after epoch {max(e for e, _ in added)} > start_epoch {start_epoch}")
    gen = torch.Generator().manual_seed(int(seed))
    for _ in range(start_epoch):  # keep the shuffling sequence of an uninterrupted run
        torch.randperm(X.shape[0], generator=gen)
    step = _EpochStep(problem, policy, lyapunov, opt, params, grad_clip=grad_clip,
                      batch_size=X.shape[0] if not batch_size else min(int(batch_size), X.shape[0]),
                      loss_kw={"rollout": rollout, "steps": rollout_steps}, group=group)
    if added:
        step.mined = torch.cat([a.to(X) for _, a in added])
    if multipliers is not None:
        step.problem = multipliers.problem()
    select = _Selection.start(policy, lyapunov, start_epoch, best)
    bar = Callbacks(callbacks, progress=progress, stream=progress_stream, phase="joint", total=epochs,
                    start_epoch=start_epoch)
    stopped_at = None
    history: list[EpochRecord] = []
    t0 = time.perf_counter()
    for epoch in range(start_epoch + 1, epochs + 1):
        te = time.perf_counter()
        _schedule(opt, lr, lr_schedule, epoch, epochs)
        good = _state(policy, lyapunov)  # the divergence guard restores these
        perm = torch.randperm(X.shape[0], generator=gen).to(device)
        sums = step.run(X, perm, epoch, good)
        dev_items = step.dev(Xdev, epoch, good)
        if multipliers is None:
            select.update(dev_items["total"], epoch, policy, lyapunov)
        else:  # weights change between epochs: select on a fixed pricing, then adapt them
            select.update(multipliers.score(dev_items), epoch, policy, lyapunov)
            step.problem = multipliers.update(dev_items)
            dev_items = {**dev_items, **multipliers.log_items()}
        new = augment(epoch, policy) if augment is not None and epoch < epochs else None
        if new is not None and new.shape[0]:
            new = new.detach().to(X)
            added.append((epoch, new.cpu()))
            step.mined = new if step.mined is None else torch.cat([step.mined, new])
            dev_items = {**dev_items, "added_states": float(new.shape[0])}
        record = EpochRecord(epoch, sums, dev_items, time.perf_counter() - te, opt.param_groups[0]["lr"])
        history.append(record)
        if on_epoch is not None:
            on_epoch(record, {"epoch": epoch, "policy": policy, "lyapunov": lyapunov, "optimizer": opt,
                              "best_epoch": select.epoch, "best_dev_loss": select.dev_loss, "best": select.weights,
                              "added": tuple(added)})
        bar.epoch(record)
        if stop is not None and epoch < epochs and stop():
            stopped_at = epoch
            break
    bar.close()
    seconds = time.perf_counter() - t0
    _restore(policy, lyapunov, select.weights)
    return TrainingResult(select.epoch, select.dev_loss, history, seconds, stopped_at)


def _check_options(*, rollout: str, lr_schedule: str, epochs, lr, start_epoch) -> None:
    if rollout not in ROLLOUTS:
        raise ValueError(f"training.rollout: expected one of {ROLLOUTS}, got {rollout!r}")
    if lr_schedule not in ("constant", "cosine"):
        raise ValueError(f"training.lr_schedule: expected 'constant' or 'cosine', got {lr_schedule!r}")
    if not (isinstance(epochs, int) and epochs >= 1):
        raise ValueError(f"training.epochs: expected an integer >= 1, got {epochs!r}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"training.lr: expected a finite number > 0, got {lr!r}")
    if not (isinstance(start_epoch, int) and 0 <= start_epoch <= epochs):
        raise ValueError(f"start_epoch: expected an integer in [0, epochs = {epochs}], got {start_epoch!r}")


def _schedule(opt: torch.optim.Optimizer, lr: float, schedule: str, epoch: int, epochs: int) -> None:
    """The learning rate of ``epoch`` (cosine decay from ``lr``; constant leaves it)."""
    if schedule == "cosine":
        for group in opt.param_groups:
            group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * (epoch - 1) / epochs))


def _restore(policy: torch.nn.Module, lyapunov: torch.nn.Module, weights: dict) -> None:
    policy.load_state_dict(weights["policy"])
    lyapunov.load_state_dict(weights["lyapunov"])


@dataclass(eq=False)
class _EpochStep:
    """One epoch of mini-batch AdamW on the NLDPC loss, and the dev loss, each with the divergence guard.

    The guard restores the weights at the start of the epoch (``good``) and raises
    :class:`TrainingDiverged` naming the first non-finite loss term, or ``"parameters"``.
    """

    problem: ControlProblem
    policy: torch.nn.Module
    lyapunov: torch.nn.Module
    opt: torch.optim.Optimizer
    params: list
    grad_clip: float | None
    batch_size: int
    loss_kw: dict
    group: object = None
    mined: torch.Tensor | None = None  # states whose rollouts enter the constraint penalties only

    def _diverged(self, good: dict, epoch: int, term: str) -> TrainingDiverged:
        _restore(self.policy, self.lyapunov, good)
        return TrainingDiverged(epoch, term)

    def run(self, X: torch.Tensor, perm: torch.Tensor, epoch: int, good: dict) -> dict[str, float]:
        """Train on ``X`` in the order ``perm``; the epoch's loss terms, weighted by batch size."""
        if self.group is not None:
            return self._run_sharded(X, perm, epoch, good)
        bs, sums = self.batch_size, {}
        for start in range(0, X.shape[0], bs):
            batch = X[perm[start:start + bs]] if bs < X.shape[0] else X
            rows = batch.shape[0]
            if self.mined is not None:
                # The mined states ride along in one rollout, for the constraints only: they are the
                # region's hardest corners, and in the objective's mean they would trade cost for
                # them (PVTOL: 1.014 -> 1.053 of the optimum when they were training states).
                batch = torch.cat([batch, self.mined])
            terms, _ = nldpc_loss(self.problem, self.policy, self.lyapunov, batch, cost_rows=rows, **self.loss_kw)
            bad = terms.first_nonfinite()
            if bad is not None:
                raise self._diverged(good, epoch, bad)
            self.opt.zero_grad(set_to_none=True)
            terms.total.backward()
            if self.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)
            self.opt.step()
            _project(self.policy)
            if not _finite(self.policy, self.lyapunov):
                raise self._diverged(good, epoch, "parameters")
            w = rows / X.shape[0]
            for k, v in terms.items().items():
                sums[k] = sums.get(k, 0.0) + w * v
        return sums

    def _run_sharded(self, X: torch.Tensor, perm: torch.Tensor, epoch: int, good: dict) -> dict[str, float]:
        """:meth:`run` over the ranks of ``group``: each its share of every batch, one reduction a step."""
        from .distributed import reduce_step

        bs, sums = self.batch_size, {}
        for start in range(0, X.shape[0], bs):
            idx = perm[start:start + bs] if bs < X.shape[0] else None
            n = X.shape[0] if idx is None else idx.shape[0]
            self.opt.zero_grad(set_to_none=True)
            local = self._local_terms(X, idx, n, grad=True)
            items = dict(zip(_TERM_NAMES, reduce_step(self.params, local, self.group).tolist(), strict=True))
            bad = _first_nonfinite(items)
            if bad is not None:
                raise self._diverged(good, epoch, bad)
            if self.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)
            self.opt.step()
            _project(self.policy)
            if not _finite(self.policy, self.lyapunov):
                raise self._diverged(good, epoch, "parameters")
            w = n / X.shape[0]
            for k, v in items.items():
                sums[k] = sums.get(k, 0.0) + w * v
        return sums

    def _local_terms(self, X: torch.Tensor, idx: torch.Tensor | None, n: int, *, grad: bool) -> torch.Tensor:
        """This rank's loss terms on its share of the batch ``X[idx]`` (``X`` if ``idx`` is ``None``), weighted.

        The weight is the share's fraction of the ``n`` states of the batch, so that the sum over
        ranks is the loss of the whole batch; with ``grad``, ``weight * total`` is back-propagated.
        """
        from .distributed import share, world

        rank, size = world(self.group)
        lo, hi = share(n, rank, size)
        if hi == lo:  # fewer states than ranks: this one adds nothing
            return torch.zeros(len(_TERM_NAMES), dtype=torch.float64)
        batch = X[lo:hi] if idx is None else X[idx[lo:hi]]
        w = (hi - lo) / n
        with torch.set_grad_enabled(grad):
            terms, _ = nldpc_loss(self.problem, self.policy, self.lyapunov, batch, **self.loss_kw)
            if grad:
                (terms.total * w).backward()
        return torch.stack([getattr(terms, k).detach().double() for k in _TERM_NAMES]).cpu() * w

    def dev(self, Xdev: torch.Tensor, epoch: int, good: dict) -> dict[str, float]:
        """Every loss term on the dev split (no gradient)."""
        if self.group is not None:
            from .distributed import reduce_values

            local = self._local_terms(Xdev, None, Xdev.shape[0], grad=False)
            items = dict(zip(_TERM_NAMES, reduce_values(local, self.group).tolist(), strict=True))
            if not math.isfinite(items["total"]):
                raise self._diverged(good, epoch, f"dev {_first_nonfinite(items)}")
            return items
        with torch.no_grad():
            dev = nldpc_loss(self.problem, self.policy, self.lyapunov, Xdev, **self.loss_kw)[0]
        items = dev.items()
        if not math.isfinite(items["total"]):
            raise self._diverged(good, epoch, f"dev {dev.first_nonfinite()}")
        return items


_TERM_NAMES = tuple(f.name for f in fields(LossTerms))  # derived: a new loss term is logged and reduced everywhere


def _first_nonfinite(items: dict[str, float]) -> str | None:
    """As :meth:`LossTerms.first_nonfinite`, on reduced plain floats (components before ``total``)."""
    for k in (*_TERM_NAMES[1:], _TERM_NAMES[0]):
        if not math.isfinite(items[k]):
            return k
    return None


@dataclass(eq=False)
class _Selection:
    """Model selection: the weights of the epoch with the lowest dev loss so far."""

    dev_loss: float
    epoch: int
    weights: dict

    @classmethod
    def start(cls, policy, lyapunov, start_epoch: int, best: BestSoFar | None) -> _Selection:
        if best is None:
            return cls(float("inf"), start_epoch, _state(policy, lyapunov))
        return cls(best.dev_loss, best.epoch, copy.deepcopy(best.weights))

    def update(self, dev_total: float, epoch: int, policy, lyapunov) -> None:
        if dev_total < self.dev_loss:
            self.dev_loss, self.epoch = dev_total, epoch
            self.weights = _state(policy, lyapunov)
