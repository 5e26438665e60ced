"""A run folder trained by several processes (``torch.distributed``): rank 0 alone touches the folder.

Rank 0 (the lead) does everything a one-process run does: checks and writes the folder, logs,
checkpoints, saves the model. The other ranks (followers) receive the session (configs,
splits, checkpoint) from the lead with one broadcast, train their share of every batch
(:mod:`nldpc.training.distributed`), and write nothing; the folder therefore needs to be
reachable by rank 0 only (user plant code excepted: every rank imports it from where the
config names it). A failure of the lead while it prepares the folder (a configuration error,
a folder that is not empty) is sent to the followers, which raise it too instead of waiting.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ..training.distributed import agreed_stop, broadcast_object, reduce_values, world
from ..training.loop import BestSoFar, EpochRecord

__all__ = ["Session", "is_lead", "send_session", "send_failure", "receive_session", "ask_for_splits",
           "all_ready", "FollowerLog", "to_cpu", "agreed_stop", "broadcast_object"]


def is_lead(group) -> bool:
    """Whether this process writes the run folder (one process, or rank 0 of ``group``)."""
    return group is None or world(group)[0] == 0


@dataclass(frozen=True, eq=False)
class Session:
    """What a follower needs to train a session of the lead's run.

    Attributes
    ----------
    build_config : ExperimentConfig
        The config the lead built the problem and networks from.
    config : ExperimentConfig
        The config of the run folder (:func:`nldpc.run.experiment` ``_session``'s ``cfg``).
    splits : Splits
    checkpoint : Checkpoint or None
        Resuming from it.
    finished : TrainedRun or None
        The run was complete already: nothing to train, this is the result.
    """

    build_config: object
    config: object
    splits: object
    checkpoint: object = None
    finished: object = None


def send_session(session: Session, group) -> None:
    """The lead's half of :func:`receive_session` (no-op in one process)."""
    if group is not None:
        broadcast_object(("session", session), group)


def send_failure(exc: BaseException, group) -> None:
    """Tell the followers that preparing the session failed with ``exc`` (no-op in one process)."""
    if group is not None:
        try:
            broadcast_object(("error", exc), group)
        except Exception:  # noqa: BLE001 - an exception that does not pickle: its text is enough
            broadcast_object(("error", RuntimeError(f"rank 0: {type(exc).__name__}: {exc}")), group)


def receive_session(group, *, on_splits: Callable[[object], None] | None = None) -> Session:
    """The session rank 0 prepared; re-raises rank 0's error if preparing failed.

    Before it, rank 0 may ask for help with the splits (:func:`ask_for_splits`): then
    ``on_splits(build_config)`` takes this rank's part in :func:`~nldpc.run.build.make_splits`
    (it must not raise: rank 0 sends its error next).
    """
    kind, payload = broadcast_object(None, group)
    while kind == "splits":
        if on_splits is None:
            raise RuntimeError("rank 0 asked for help with the splits, but this session cannot give it")
        on_splits(payload)
        kind, payload = broadcast_object(None, group)
    if kind == "error":
        raise payload
    return payload


def ask_for_splits(build_config, group) -> None:
    """The lead's request to every follower to share out the splits' QPs of ``build_config`` (see above)."""
    broadcast_object(("splits", build_config), group)


def all_ready(ok: bool, group) -> bool:
    """Whether ``ok`` is true on every rank (a collective call)."""
    return float(reduce_values(torch.tensor([0.0 if ok else 1.0]), group)[0]) == 0.0


class FollowerLog:
    """The ``on_epoch`` hook of a follower: :class:`~nldpc.run.checkpoint.RunLog`'s bookkeeping, no file.

    ``stop_requested`` (a collective, :func:`~nldpc.training.distributed.agreed_stop`) is called
    once per epoch, as the lead's run log calls it, so that every rank stops at the same epoch.
    """

    def __init__(self, stop_requested: Callable[[], bool]) -> None:
        self.stop_requested = stop_requested
        self.stopped = False
        self.best: BestSoFar | None = None
        self.epoch = 0

    def __call__(self, record: EpochRecord, state: dict) -> None:
        self.epoch = record.epoch
        self.best = BestSoFar(state["best_epoch"], state["best_dev_loss"], state["best"])
        self.stopped = self.stop_requested()

    def close(self) -> None:
        """Nothing to close (the lead's log has a file)."""


def to_cpu(*modules: torch.nn.Module) -> None:
    """Where :func:`nldpc.run.folder.save_model` leaves the lead's modules."""
    for m in modules:
        m.cpu()
        if hasattr(m, "eval"):
            m.eval()
