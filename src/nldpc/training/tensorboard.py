"""TensorBoard event files of the training phases (extra ``tensorboard``).

One run per phase under the log directory, ``DIR/joint`` and ``DIR/lyapunov``, with the step
the epoch: ``train/<term>`` for every loss term of the epoch, ``dev/<term>`` for every term
on the dev split and ``lr``; the ``V``-only phase logs its one term, ``train/lyapunov`` and
``dev/lyapunov`` (the decrease penalty), and its ``lr``. The values are those of
``train_log.jsonl`` and ``lyapunov_log.jsonl`` (as float32, TensorBoard's scalar type).

Watch with ``tensorboard --logdir DIR``.
"""

from __future__ import annotations

from pathlib import Path

from .progress import TrainingCallback

__all__ = ["TensorBoardLogger", "require_tensorboard"]


def require_tensorboard():
    """``torch.utils.tensorboard.SummaryWriter``, or an ImportError that names the extra."""
    try:
        import tensorboard  # noqa: F401 - torch.utils.tensorboard needs it and says so less clearly
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise ImportError("TensorBoard logging needs the tensorboard package: pip install 'nldpc[tensorboard]' "
                          f"({exc})") from None
    return SummaryWriter


class TensorBoardLogger(TrainingCallback):
    """Write every loss term, the dev loss terms and the learning rate of each epoch as event files.

    Parameters
    ----------
    log_dir : str or Path
        Created if missing; each phase writes its own run, ``log_dir/<phase>``.

    Notes
    -----
    A phase that starts after ``start_epoch > 0`` epochs (a resumed run) asks TensorBoard to
    drop the events of that phase from epoch ``start_epoch + 1`` on that an earlier, interrupted
    session had written beyond its last checkpoint (``purge_step``), so each epoch shows once.
    """

    def __init__(self, log_dir: str | Path) -> None:
        self._writer_cls = require_tensorboard()
        self.log_dir = Path(log_dir)
        self._writer = None

    def start(self, *, phase: str, total: int, start_epoch: int) -> None:
        self.close()
        self._writer = self._writer_cls(log_dir=str(self.log_dir / phase),
                                        purge_step=start_epoch + 1 if start_epoch else None)

    def epoch(self, record, *, phase: str) -> None:
        w = self._writer
        for k, v in record.train.items():
            w.add_scalar(f"train/{k}", v, record.epoch)
        for k, v in record.dev.items():
            w.add_scalar(f"dev/{k}", v, record.epoch)
        w.add_scalar("lr", record.lr, record.epoch)

    def close(self) -> None:
        """Flush and close the current phase's event file (idempotent)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
