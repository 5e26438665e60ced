"""Training checkpoints and the per-epoch log of a run folder, for resuming interrupted runs.

``checkpoint.safetensors`` (pickle-free) holds everything an uninterrupted run would have in
memory at the end of an epoch: the current weights (``policy.*``, ``lyapunov.*``), the best
dev weights so far (``best.policy.*``, ``best.lyapunov.*``), the AdamW moments and step
counts (``optimizer.<param>.<name>``), the states the joint phase mined so far (``added.<i>``,
``training.mine_states``), and in its metadata the epoch, the best epoch and dev
loss, the learning rates, and the SHA-256 of the config and splits it belongs to. Together
with the fast-forwarded shuffling generator in :func:`nldpc.train` this makes a resumed run
reproduce the uninterrupted one.

The optional second phase, ``V`` alone on the frozen policy (:func:`nldpc.refine_lyapunov`),
is checkpointed the same way into the same file, with ``phase = "lyapunov"`` in the metadata:
``epoch`` and the best epoch then count epochs of that phase, ``policy.*`` is the frozen
policy (the joint phase's result), the optimizer state is that of ``V``'s parameters, and
``joint`` (JSON) keeps the joint phase's best epoch, dev loss and training seconds. A
checkpoint without ``phase`` (written before there was one) is of the joint phase.

``train_log.jsonl`` gets one line per epoch of the joint phase, ``lyapunov_log.jsonl`` one per
epoch of the ``V`` phase (with ``"phase": "lyapunov"``), each appended in a single ``write``
call; a line cut by a crash is dropped when a log is read back, and on resume the logs are
cut back to the checkpoint's epoch so that no epoch appears twice.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from ..training.loop import BestSoFar, EpochRecord
from .folder import model_tensors, split_tensors
from .storage import CorruptFileError, append_line, atomic_write_bytes, load_tensors, save_tensors

__all__ = ["Checkpoint", "RunLog", "load_checkpoint", "read_log", "truncate_log", "optimizer_state_dict",
           "CHECKPOINT", "LOG", "LYAPUNOV_LOG", "PHASES"]

CHECKPOINT = "checkpoint.safetensors"
LOG = "train_log.jsonl"
LYAPUNOV_LOG = "lyapunov_log.jsonl"
PHASES = ("joint", "lyapunov")
_FORMAT = "nldpc-checkpoint-1"


@dataclass(frozen=True)
class Checkpoint:
    """The state of a run at the end of epoch ``epoch``.

    Attributes
    ----------
    epoch : int
        Epochs completed (of ``phase``).
    policy, lyapunov : dict of str to Tensor
        Current weights (state dicts); in the ``"lyapunov"`` phase ``policy`` is the frozen policy.
    best : BestSoFar
        Best dev epoch so far (of ``phase``) and its weights; in the ``"lyapunov"`` phase
        ``dev_loss`` is the dev decrease penalty.
    optimizer : dict
        ``{"state": {param_index: {name: tensor}}, "lr": [lr of each param group]}``, of both
        networks' parameters (joint phase) or of ``V``'s (``"lyapunov"`` phase).
    train_seconds : float
        Training time spent up to this epoch, over all sessions and both phases.
    config_sha256, splits_sha256 : str
        Hashes of the ``config.toml`` and ``splits.safetensors`` the run started from.
    phase : {"joint", "lyapunov"}
        The training phase (:func:`nldpc.train` or :func:`nldpc.refine_lyapunov`).
    joint : dict or None
        In the ``"lyapunov"`` phase, the completed joint phase's ``best_epoch``,
        ``best_dev_loss`` and ``train_seconds``; ``None`` in the joint phase.
    added : tuple of (int, Tensor)
        States the joint phase mined after the given epochs (``training.mine_states``,
        :mod:`nldpc.training.mining`), stored as ``added.<i>`` with their epochs in the metadata.
    """

    epoch: int
    policy: dict
    lyapunov: dict
    best: BestSoFar
    optimizer: dict
    train_seconds: float
    config_sha256: str
    splits_sha256: str
    phase: str = "joint"
    joint: dict | None = None
    added: tuple = ()


def save_checkpoint(path: Path, state: dict, *, seconds: float, config_sha256: str, splits_sha256: str,
                    phase: str = "joint", joint: dict | None = None) -> None:
    """Write the checkpoint of ``state`` atomically.

    ``state`` is the ``on_epoch`` state of :func:`nldpc.train` (``phase = "joint"``) or of
    :func:`nldpc.refine_lyapunov` (``phase = "lyapunov"``, with ``joint`` the joint phase's
    summary, see :class:`Checkpoint`); a best without policy weights gets the current policy's.
    """
    if phase not in PHASES:
        raise ValueError(f"phase: expected one of {PHASES}, got {phase!r}")
    tensors = model_tensors(state["policy"], state["lyapunov"])
    best = state["best"]
    best_policy = best.get("policy")
    if best_policy is None:
        best_policy = state["policy"].state_dict()
    tensors.update({f"best.policy.{k}": v for k, v in best_policy.items()})
    tensors.update({f"best.lyapunov.{k}": v for k, v in best["lyapunov"].items()})
    opt = state["optimizer"].state_dict()
    for pid, entries in opt["state"].items():
        for name, value in entries.items():
            t = value if isinstance(value, torch.Tensor) else torch.tensor(float(value), dtype=torch.float64)
            tensors[f"optimizer.{pid}.{name}"] = t
    meta = {"format": _FORMAT, "epoch": str(state["epoch"]), "best_epoch": str(state["best_epoch"]),
            "best_dev_loss": repr(float(state["best_dev_loss"])), "train_seconds": repr(float(seconds)),
            "lr": json.dumps([g["lr"] for g in opt["param_groups"]]),
            "config_sha256": config_sha256, "splits_sha256": splits_sha256, "phase": phase}
    added = state.get("added") or ()
    if added:
        meta["added_epochs"] = json.dumps([int(e) for e, _ in added])
        tensors.update({f"added.{i}": a.detach().cpu().contiguous() for i, (_, a) in enumerate(added)})
    if phase == "lyapunov":
        meta["joint"] = json.dumps({"best_epoch": int(joint["best_epoch"]),
                                    "best_dev_loss": float(joint["best_dev_loss"]),
                                    "train_seconds": float(joint["train_seconds"])})
    save_tensors(path, tensors, meta)


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint written during training.

    Raises
    ------
    CorruptFileError
        If the file is missing, truncated, damaged, or not an nldpc checkpoint.
    """
    tensors, meta = load_tensors(path)
    if meta.get("format") != _FORMAT:
        raise CorruptFileError(f"{path}: not an nldpc training checkpoint (format {meta.get('format')!r})")
    try:
        epoch, best_epoch = int(meta["epoch"]), int(meta["best_epoch"])
        best_dev, seconds = float(meta["best_dev_loss"]), float(meta["train_seconds"])
        lrs = [float(v) for v in json.loads(meta["lr"])]
        config_sha, splits_sha = meta["config_sha256"], meta["splits_sha256"]
        phase = meta.get("phase", "joint")  # checkpoints written before the V phase had any are joint
        joint = None
        if phase == "lyapunov":
            raw = json.loads(meta["joint"])
            joint = {"best_epoch": int(raw["best_epoch"]), "best_dev_loss": float(raw["best_dev_loss"]),
                     "train_seconds": float(raw["train_seconds"])}
        added_epochs = [int(e) for e in json.loads(meta.get("added_epochs", "[]"))]
        added = tuple((e, tensors[f"added.{i}"]) for i, e in enumerate(added_epochs))
    except (KeyError, ValueError, TypeError) as exc:
        raise CorruptFileError(f"{path}: corrupted checkpoint metadata ({exc})") from None
    if phase not in PHASES:
        raise CorruptFileError(f"{path}: corrupted checkpoint metadata (unknown phase {phase!r})")
    if joint is not None and (joint["best_epoch"] < 0 or math.isnan(joint["best_dev_loss"])):
        raise CorruptFileError(f"{path}: corrupted checkpoint metadata (joint phase {joint})")
    if any(not (1 <= e <= epoch) for e, _ in added) or any(a.ndim != 2 for _, a in added):
        raise CorruptFileError(f"{path}: corrupted checkpoint (mined states at epochs {added_epochs})")
    if not (0 <= best_epoch <= epoch) or math.isnan(best_dev) or not lrs:
        raise CorruptFileError(f"{path}: corrupted checkpoint metadata (epochs {epoch}, {best_epoch})")
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            try:
                _, pid, name = key.split(".", 2)
                state.setdefault(int(pid), {})[name] = value
            except ValueError:
                raise CorruptFileError(f"{path}: corrupted optimizer entry {key!r}") from None
    policy, lyapunov = split_tensors(tensors)
    best_policy, best_lyapunov = split_tensors(tensors, "best.")
    if not policy or not lyapunov or not best_policy or not best_lyapunov:
        raise CorruptFileError(f"{path}: corrupted checkpoint: weights are missing")
    return Checkpoint(epoch, policy, lyapunov, BestSoFar(best_epoch, best_dev, {"policy": best_policy,
                      "lyapunov": best_lyapunov}), {"state": state, "lr": lrs}, seconds, config_sha, splits_sha,
                      phase, joint, added)


def optimizer_state_dict(template: torch.optim.Optimizer, saved: dict, where: Path) -> dict:
    """A full ``state_dict`` for ``template`` (a fresh optimizer of the same parameters) from ``saved``.

    Raises
    ------
    CorruptFileError
        If the saved state does not fit the parameters (count, shapes) or is not finite.
    """
    sd = template.state_dict()
    params = [p for g in template.param_groups for p in g["params"]]
    if len(saved["lr"]) != len(sd["param_groups"]):
        raise CorruptFileError(f"{where}: the optimizer state does not fit the networks of the config")
    for pid, entries in saved["state"].items():
        if not 0 <= pid < len(params):
            raise CorruptFileError(f"{where}: the optimizer state does not fit the networks of the config")
        for name, value in entries.items():
            if not torch.isfinite(value).all():
                raise CorruptFileError(f"{where}: non-finite optimizer state {name!r} of parameter {pid}")
            if value.ndim and value.shape != params[pid].shape:
                raise CorruptFileError(f"{where}: optimizer state {name!r} of parameter {pid} has shape "
                                       f"{tuple(value.shape)}, the parameter {tuple(params[pid].shape)}")
    for group, lr in zip(sd["param_groups"], saved["lr"], strict=True):
        group["lr"] = lr
    sd["state"] = saved["state"]
    return sd


def read_log(path: Path, *, upto: int | None = None) -> list[dict]:
    """The records of ``train_log.jsonl``, checked: epochs ``1, 2, ...`` in order.

    A last line without its newline (a write cut by a crash) is dropped.

    Parameters
    ----------
    path : Path
    upto : int, optional
        Keep epochs ``<= upto`` only; the log must reach ``upto``.

    Raises
    ------
    CorruptFileError
        Naming the file and the line.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        if not upto:
            return []
        raise CorruptFileError(f"{path}: file is missing") from None
    lines = data.split(b"\n")
    lines = lines[:-1]  # the text after the last newline is empty, or a line cut by a crash
    records: list[dict] = []
    for i, raw in enumerate(lines, start=1):
        if upto is not None and len(records) >= upto:
            break
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise CorruptFileError(f"{path}: line {i} is not valid JSON (corrupted log)") from None
        if not isinstance(rec, dict) or rec.get("epoch") != len(records) + 1:
            raise CorruptFileError(f"{path}: line {i}: expected the record of epoch {len(records) + 1}")
        records.append(rec)
    if upto is not None and len(records) < upto:
        raise CorruptFileError(f"{path}: truncated: the log ends at epoch {len(records)} but the checkpoint "
                               f"is at epoch {upto}")
    return records


def truncate_log(path: Path, epoch: int) -> None:
    """Cut ``train_log.jsonl`` back to epochs ``1..epoch`` (atomically)."""
    records = read_log(path, upto=epoch)
    atomic_write_bytes(path, b"".join((json.dumps(r) + "\n").encode("utf-8") for r in records))


class RunLog:
    """The ``on_epoch`` hook of a training phase: a log line per epoch, checkpoints every ``every`` epochs.

    A checkpoint is also written at the last epoch and at the end of the epoch in which
    ``stop_requested()`` first returns true; :attr:`stopped` then tells :func:`nldpc.train`
    to stop. :attr:`best` follows the best dev weights of completed epochs.

    Parameters
    ----------
    run_dir : Path
    every, total : int
        Checkpoint interval and number of epochs.
    config_sha256, splits_sha256 : str
        Recorded in each checkpoint.
    seconds_before : float
        Training seconds of earlier sessions (resuming).
    stop_requested : callable, optional
    append : bool
        Continue an existing log (resuming) instead of starting a new one.
    phase : {"joint", "lyapunov"}
        The phase logged: ``"lyapunov"`` writes ``lyapunov_log.jsonl``, lines marked
        ``"phase": "lyapunov"``, and checkpoints of that phase (see :class:`Checkpoint`).
    joint : dict, optional
        The joint phase's summary, recorded in the checkpoints of the ``"lyapunov"`` phase.
    """

    def __init__(self, run_dir: Path, *, every: int, total: int, config_sha256: str, splits_sha256: str,
                 seconds_before: float = 0.0, stop_requested: Callable[[], bool] | None = None,
                 append: bool = False, phase: str = "joint", joint: dict | None = None) -> None:
        if phase not in PHASES:
            raise ValueError(f"phase: expected one of {PHASES}, got {phase!r}")
        if phase == "lyapunov" and joint is None:
            raise ValueError("RunLog: the 'lyapunov' phase needs the joint phase's summary (joint=...)")
        self.run_dir, self.every, self.total = run_dir, every, total
        self.phase, self.joint = phase, joint
        self.hashes = (config_sha256, splits_sha256)
        self.seconds_before, self.t0 = seconds_before, time.perf_counter()
        self.stop_requested = stop_requested
        self.stopped = False
        self.best: BestSoFar | None = None
        self.epoch = 0
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (0 if append else os.O_TRUNC)
        self.fd = os.open(run_dir / (LOG if phase == "joint" else LYAPUNOV_LOG), flags, 0o644)

    def __call__(self, record: EpochRecord, state: dict) -> None:
        line = {"epoch": record.epoch, "train": record.train, "dev": record.dev, "seconds": record.seconds,
                "lr": record.lr}
        if self.phase != "joint":
            line["phase"] = self.phase
        append_line(self.fd, json.dumps(line))
        self.epoch = record.epoch
        self.best = BestSoFar(state["best_epoch"], state["best_dev_loss"], state["best"])
        stop = self.stop_requested is not None and self.stop_requested()
        if record.epoch % self.every == 0 or record.epoch == self.total or stop:
            os.fsync(self.fd)  # the log reaches at least the checkpoint's epoch
            save_checkpoint(self.run_dir / CHECKPOINT, state,
                            seconds=self.seconds_before + time.perf_counter() - self.t0,
                            config_sha256=self.hashes[0], splits_sha256=self.hashes[1],
                            phase=self.phase, joint=self.joint)
        self.stopped = stop

    def close(self) -> None:
        """Close the log (idempotent)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
