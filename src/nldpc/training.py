"""Algorithm 1 of the paper: joint training of the policy and the Lyapunov function.

One entry function, :func:`train`, with keyword options. The batch is processed as whole
tensors (one Python loop over rollout steps, none over samples). The dev split selects the
returned weights; a non-finite loss or parameter stops training with
:class:`TrainingDiverged` after the last good weights have been restored.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .loss import ROLLOUTS, LossTerms, nldpc_loss
from .problem import ControlProblem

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


class _Progress:
    """One self-overwriting status line on a stream (no dependency on tqdm)."""

    def __init__(self, total: int, stream) -> None:
        self.total, self.stream, self.t0, self.last = total, stream, time.perf_counter(), 0.0

    def update(self, epoch: int, terms: dict[str, float], dev: float, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last < 0.25:
            return
        self.last = now
        done = int(20 * epoch / self.total)
        parts = " ".join(f"{k[:4]} {v:.3g}" for k, v in terms.items())
        self.stream.write(
            f"\r[{'#' * done}{'.' * (20 - done)}] {epoch}/{self.total} {parts} | dev {dev:.4g} "
            f"[{now - self.t0:.0f}s]\x1b[K"
        )
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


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
        Show a progress line with every loss term.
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

    Returns
    -------
    TrainingResult

    Raises
    ------
    TrainingDiverged
        If a loss term or a parameter becomes non-finite.
    """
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
    gen = torch.Generator().manual_seed(int(seed))
    for _ in range(start_epoch):  # keep the shuffling sequence of an uninterrupted run
        torch.randperm(X.shape[0], generator=gen)
    bs = X.shape[0] if not batch_size else min(int(batch_size), X.shape[0])
    loss_kw = {"rollout": rollout, "steps": rollout_steps}
    bar = _Progress(epochs, progress_stream or sys.stderr) if progress else None

    def dev_loss() -> LossTerms:
        with torch.no_grad():
            return nldpc_loss(problem, policy, lyapunov, Xdev, **loss_kw)[0]

    if best is None:
        best_dev, best_epoch, best_weights = float("inf"), start_epoch, _state(policy, lyapunov)
    else:
        best_dev, best_epoch, best_weights = best.dev_loss, best.epoch, copy.deepcopy(best.weights)
    stopped_at = None
    history: list[EpochRecord] = []
    t0 = time.perf_counter()
    for epoch in range(start_epoch + 1, epochs + 1):
        te = time.perf_counter()
        if lr_schedule == "cosine":
            for group in opt.param_groups:
                group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * (epoch - 1) / epochs))
        good = _state(policy, lyapunov)
        perm = torch.randperm(X.shape[0], generator=gen).to(device)
        sums: dict[str, float] = {}
        for start in range(0, X.shape[0], bs):
            batch = X[perm[start:start + bs]] if bs < X.shape[0] else X
            terms, _ = nldpc_loss(problem, policy, lyapunov, batch, **loss_kw)
            bad = terms.first_nonfinite()
            if bad is not None:
                policy.load_state_dict(good["policy"])
                lyapunov.load_state_dict(good["lyapunov"])
                raise TrainingDiverged(epoch, bad)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            opt.step()
            if not _finite(policy, lyapunov):
                policy.load_state_dict(good["policy"])
                lyapunov.load_state_dict(good["lyapunov"])
                raise TrainingDiverged(epoch, "parameters")
            w = batch.shape[0] / X.shape[0]
            for k, v in terms.items().items():
                sums[k] = sums.get(k, 0.0) + w * v
        dev = dev_loss()
        dev_items = dev.items()
        if not math.isfinite(dev_items["total"]):
            policy.load_state_dict(good["policy"])
            lyapunov.load_state_dict(good["lyapunov"])
            raise TrainingDiverged(epoch, f"dev {dev.first_nonfinite()}")
        if dev_items["total"] < best_dev:
            best_dev, best_epoch = dev_items["total"], epoch
            best_weights = _state(policy, lyapunov)
        record = EpochRecord(epoch, sums, dev_items, time.perf_counter() - te, opt.param_groups[0]["lr"])
        history.append(record)
        if on_epoch is not None:
            on_epoch(record, {"epoch": epoch, "policy": policy, "lyapunov": lyapunov, "optimizer": opt,
                              "best_epoch": best_epoch, "best_dev_loss": best_dev, "best": best_weights})
        if bar is not None:
            bar.update(epoch, sums, dev_items["total"], force=epoch == epochs)
        if stop is not None and epoch < epochs and stop():
            stopped_at = epoch
            break
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    policy.load_state_dict(best_weights["policy"])
    lyapunov.load_state_dict(best_weights["lyapunov"])
    return TrainingResult(best_epoch, best_dev, history, seconds, stopped_at)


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
) -> TrainingResult:
    """Train ``V`` alone on the closed loop of a fixed policy (a second phase after :func:`train`).

    The closed-loop trajectories of the frozen policy are rolled out once; ``V`` is then
    fitted to decrease along them with the problem's decrease penalty. The policy, and
    so the control performance, is untouched; the dev split selects the returned ``V``.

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
        As in :func:`train`.
    on_epoch : callable, optional, keyword-only
        ``on_epoch(record, state)`` after every epoch, as in :func:`train`; ``state`` holds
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
        As in :func:`train`: checked after every epoch but the last (after ``on_epoch``).

    Returns
    -------
    TrainingResult
        ``history`` holds the decrease penalty under ``"lyapunov"``.
    """
    from .loss import decrease_penalty
    from .rollout import closed_loop

    if not (isinstance(start_epoch, int) and 0 <= start_epoch <= epochs):
        raise ValueError(f"start_epoch: expected an integer in [0, epochs = {epochs}], got {start_epoch!r}")
    device = torch.device(device)
    policy.to(device)
    lyapunov.to(device)
    problem.plant.to(device)
    with torch.no_grad():
        trajs = [closed_loop(problem.plant, policy, X.to(device), steps).x for X in (train_states, dev_states)]
    nx = problem.nx

    def penalty(x: torch.Tensor) -> torch.Tensor:
        v = lyapunov(x.reshape(-1, nx)).reshape(x.shape[:2])
        return decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1])

    opt = adamw(lyapunov.parameters(), lr=lr, weight_decay=0.0)
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    bar = _Progress(epochs, progress_stream or sys.stderr) if progress else None
    if best is None:
        best_weights = copy.deepcopy(lyapunov.state_dict())
        with torch.no_grad():
            best_dev = float(penalty(trajs[1]))
        best_epoch = start_epoch
    else:
        best_epoch, best_dev, best_weights = best.epoch, best.dev_loss, copy.deepcopy(best.weights["lyapunov"])
    stopped_at, history, t0 = None, [], time.perf_counter()
    for epoch in range(start_epoch + 1, epochs + 1):
        te = time.perf_counter()
        loss = penalty(trajs[0])
        if not torch.isfinite(loss):
            lyapunov.load_state_dict(best_weights)
            raise TrainingDiverged(epoch, "lyapunov")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            dev = float(penalty(trajs[1]))
        if dev < best_dev:
            best_dev, best_epoch, best_weights = dev, epoch, copy.deepcopy(lyapunov.state_dict())
        record = EpochRecord(epoch, {"lyapunov": float(loss.detach())}, {"lyapunov": dev},
                             time.perf_counter() - te, opt.param_groups[0]["lr"])
        history.append(record)
        if on_epoch is not None:
            on_epoch(record, {"epoch": epoch, "policy": policy, "lyapunov": lyapunov, "optimizer": opt,
                              "best_epoch": best_epoch, "best_dev_loss": best_dev,
                              "best": {"lyapunov": best_weights}})
        if bar is not None:
            bar.update(epoch, record.train, dev, force=epoch == epochs)
        if stop is not None and epoch < epochs and stop():
            stopped_at = epoch
            break
    if bar is not None:
        bar.close()
    lyapunov.load_state_dict(best_weights)
    return TrainingResult(best_epoch, best_dev, history, time.perf_counter() - t0, stopped_at)

