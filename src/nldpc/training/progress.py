"""Progress of the training phases and of the verifier's searches, as callback objects.

:func:`nldpc.train` and :func:`nldpc.refine_lyapunov` call their ``callbacks``
(:class:`TrainingCallback`) at the start of a phase, after every epoch and at the end. Two
are provided: :class:`TrainingProgress` (progress on a stream) and
:class:`~nldpc.training.tensorboard.TensorBoardLogger` (event files).

On a terminal the progress is a ``tqdm`` bar (rate and ETA, every loss term by its full name);
when the stream is not a terminal (CI, ``make run > log``) it is plain lines, one every
``1 / lines`` of the phase plus the first and the last epoch, never carriage returns. tqdm is
an extra (``pip install 'nldpc[progress]'``, part of ``all``): without it a terminal gets the same
plain lines, so no hand-written bar stands in for it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable

__all__ = ["TrainingCallback", "TrainingProgress", "SearchProgress", "Callbacks", "format_terms"]


class TrainingCallback:
    """What a training phase calls; every method is a no-op here, subclasses override what they need.

    ``record`` is the phase's :class:`~nldpc.training.loop.EpochRecord` (``epoch``, ``train`` and
    ``dev`` loss terms by name, ``seconds``, ``lr``). ``phase`` is ``"joint"``
    (:func:`nldpc.train`) or ``"lyapunov"`` (:func:`nldpc.refine_lyapunov`).
    """

    def start(self, *, phase: str, total: int, start_epoch: int) -> None:
        """A phase of ``total`` epochs starts after ``start_epoch`` epochs already done (resuming)."""

    def epoch(self, record, *, phase: str) -> None:
        """Epoch ``record.epoch`` of ``phase`` is done."""

    def close(self) -> None:
        """No more epochs from this callback's owner (idempotent)."""


def format_terms(terms: dict[str, float]) -> str:
    """``"total 1.23 objective 0.456 ..."``: every term by its full name, 3 significant digits."""
    return " ".join(f"{k} {v:.3g}" for k, v in terms.items())


def _tqdm():
    """The ``tqdm`` class, or ``None`` where the optional package is not installed (plain lines then)."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm


def _interval(seconds: float) -> str:
    """``"mm:ss"`` or ``"h:mm:ss"``."""
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class TrainingProgress(TrainingCallback):
    """Progress of training phases on ``stream`` (default ``sys.stderr`` at the time of each phase).

    Parameters
    ----------
    stream : file-like, optional, keyword-only
    lines : int, keyword-only
        Plain lines per phase when ``stream`` is not a terminal (besides the first and last epoch).
    tty : bool, optional, keyword-only
        Force the terminal (tqdm) or the plain-line form; default: ``stream.isatty()``. Without
        the ``tqdm`` package the plain lines are used either way.
    """

    def __init__(self, *, stream=None, lines: int = 20, tty: bool | None = None) -> None:
        if not (isinstance(lines, int) and lines >= 1):
            raise ValueError(f"lines: expected an integer >= 1, got {lines!r}")
        self._stream, self.lines, self._tty = stream, lines, tty
        self._bar = None
        self._phase, self._total, self._start, self._every, self._t0 = "", 0, 0, 1, 0.0

    def start(self, *, phase: str, total: int, start_epoch: int) -> None:
        self.close()
        stream = self._stream or sys.stderr
        self._out = stream
        self._phase, self._total, self._start = phase, total, start_epoch
        self._every = max(1, math.ceil(total / self.lines))
        self._t0 = time.perf_counter()
        tty = _is_tty(stream) if self._tty is None else self._tty
        bar = _tqdm() if tty else None
        if bar is not None:
            self._bar = bar(total=total, initial=start_epoch, desc=phase, unit="epoch", file=stream,
                             dynamic_ncols=True, mininterval=0.25, leave=True)

    def epoch(self, record, *, phase: str) -> None:
        dev = record.dev.get("total", next(iter(record.dev.values()), math.nan))  # V phase: its one term
        text = f"{format_terms(record.train)} | dev {dev:.4g}"
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)
            self._bar.update(1)
            return
        e = record.epoch
        if e % self._every and e != self._total and e != self._start + 1:
            return
        done = e - self._start
        elapsed = time.perf_counter() - self._t0
        rate = done / elapsed if elapsed > 0 else math.inf
        eta = _interval((self._total - e) / rate) if math.isfinite(rate) and rate > 0 else "?"
        self._out.write(f"{phase} epoch {e}/{self._total} ({100 * e // self._total}%) {text} | "
                        f"lr {record.lr:.3g} | {rate:.3g} epochs/s, eta {eta}\n")
        self._out.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class SearchProgress:
    """Progress of the verifier's branch and bound (cells done, level proven so far) on ``stream``.

    Called by :func:`nldpc.certificates.search.search_level` as
    ``progress(seconds, proven, refuted, open_cells, cells)`` every :attr:`every` seconds:
    every half second on a terminal (a tqdm counter of cells with the levels beside it), every
    10 s otherwise (a plain line). Call :meth:`start` before each search and :meth:`close` after.
    """

    def __init__(self, *, stream=None, tty: bool | None = None) -> None:
        self._stream, self._tty = stream, tty
        self._bar = None
        self.every = 10.0
        self._desc = "search"

    def start(self, name: str, *, time_limit: float | None) -> None:
        """A search of ``V = name`` with ``time_limit`` seconds (``None``: no limit) starts."""
        self.close()
        self._out = self._stream or sys.stderr
        tty = _is_tty(self._out) if self._tty is None else self._tty
        self._desc = f"{name} (no time limit)" if time_limit is None else f"{name} (limit {time_limit:g} s)"
        bar = _tqdm() if tty else None
        self.every = 0.5 if bar is not None else 10.0
        if bar is not None:
            self._bar = bar(total=None, desc=self._desc, unit="cell", file=self._out, dynamic_ncols=True,
                             mininterval=0.25, leave=True)

    def __call__(self, seconds: float, proven: float, refuted: float, open_cells: int, cells: int) -> None:
        text = f"proven level {proven:.6g}, refuted above {refuted:.6g}, {open_cells} open cells"
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)
            self._bar.update(cells - self._bar.n)
            return
        self._out.write(f"  {seconds:6.0f} s: {text}, {cells} cells evaluated\n")
        self._out.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class Callbacks:
    """The callbacks of one training phase, called in order; the loop's own progress display included.

    Only the display made here (``progress=True``) is closed by :meth:`close`; the caller's
    callbacks stay open (one object may follow several phases).
    """

    def __init__(self, callbacks: Iterable[TrainingCallback], *, progress: bool, stream, phase: str,
                 total: int, start_epoch: int) -> None:
        self.own = [TrainingProgress(stream=stream)] if progress else []
        self.all = [*callbacks, *self.own]
        self.phase = phase
        for cb in self.all:
            cb.start(phase=phase, total=total, start_epoch=start_epoch)

    def epoch(self, record) -> None:
        for cb in self.all:
            cb.epoch(record, phase=self.phase)

    def close(self) -> None:
        for cb in self.own:
            cb.close()
