"""Penalty weights that adapt during training: multiplicative dual ascent on dev violations.

The NLDPC loss prices constraint and decrease violations with fixed weights ``Q_h``, ``Q_g``
and ``Q_V``. Too small and held-out states overshoot the box; too large and the cost (and
the conditioning of the loss) suffers. :class:`DualAscent` replaces the hand-picked values
by multipliers that follow the dev split, one per penalised term ``k``::

    after every epoch:  w_k <- w_k * exp(+rate)        if dev_k > tol_k   (violated on dev)
                        w_k <- w_k * exp(-rate / 4)    otherwise          (relax, slowly)
                        clipped to [w_k^0, max_factor * w_k^0]

where ``dev_k`` is the unweighted dev term of the epoch (mean state / input violation, mean
relative decrease excess) and ``w_k^0`` the configured (or derived) weight. The update is
multiplicative so that it needs no knowledge of the scale of the terms (dual ascent on
``log w``); it grows four times faster than it relaxes, so a weight settles just above the
smallest value that keeps the dev split feasible. ``tol`` defaults to 0 for the constraint
terms (any violation on dev counts) and to ``1e-2`` for the mean relative decrease excess
(the joint phase's ``V`` is fitted again in the ``V``-only phase; a strict target there made
``Q_V`` dominate the cost on the double integrator).

Because the weights change from epoch to epoch, model selection cannot compare dev totals
of different epochs; :meth:`DualAscent.score` prices every epoch's dev terms with the same
weights, the ceiling ``max_factor * w_k^0``, so that a feasible epoch beats any infeasible
one of similar cost.

The weights are part of the state of a run: :meth:`DualAscent.log_items` returns them under
``"w_" + name`` keys for the epoch's log record, and :meth:`DualAscent.restore` reads them
back from the last record when a run resumes, so a resumed run continues with the same
weights as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

from ..problem import ControlProblem

__all__ = ["DualAscent", "TERMS"]

# Loss term -> the ControlProblem weight that prices it.
TERMS = {"state": "Q_h", "input": "Q_g", "lyapunov": "Q_V"}
_DEFAULT_TOL = {"state": 0.0, "input": 0.0, "lyapunov": 1e-2}


class DualAscent:
    """Multiplicative dual ascent on the penalty weights of a :class:`ControlProblem`.

    Parameters
    ----------
    problem : ControlProblem
        Its ``Q_h``, ``Q_g``, ``Q_V`` are the starting weights and floors ``w^0``.
    rate : float, keyword-only
        Log-step of a violated epoch (``> 0``).
    max_factor : float, keyword-only
        Ceiling of every weight, as a multiple of its starting value (``>= 1``).
    tol : mapping, optional, keyword-only
        Dev level below which a term counts as satisfied, by term name.
    terms : sequence of str, optional, keyword-only
        The terms whose weights adapt (default all of :data:`TERMS`); the others keep their
        configured weight (model selection still prices them at the ceiling).
    """

    def __init__(self, problem: ControlProblem, *, rate: float = 0.05, max_factor: float = 1000.0,
                 tol: Mapping[str, float] | None = None, terms: Sequence[str] | None = None) -> None:
        if not (rate > 0 and math.isfinite(rate)):
            raise ValueError(f"training.multiplier_rate: expected a finite number > 0, got {rate!r}")
        if not (max_factor >= 1 and math.isfinite(max_factor)):
            raise ValueError(f"training.multiplier_max: expected a finite number >= 1, got {max_factor!r}")
        self.base_problem = problem
        self.rate, self.max_factor = float(rate), float(max_factor)
        self.tol = {**_DEFAULT_TOL, **(tol or {})}
        self.base = {t: float(getattr(problem, w)) for t, w in TERMS.items()}
        self.weights = dict(self.base)
        self.terms = tuple(TERMS) if terms is None else tuple(terms)
        unknown = [t for t in self.terms if t not in TERMS]
        if unknown:
            raise ValueError(f"DualAscent terms: expected a subset of {sorted(TERMS)}, got {unknown!r}")

    def problem(self) -> ControlProblem:
        """The problem with the current weights."""
        return dataclasses.replace(self.base_problem, **{TERMS[t]: w for t, w in self.weights.items()})

    def update(self, dev: Mapping[str, float]) -> ControlProblem:
        """One ascent step from an epoch's unweighted dev terms; the problem for the next epoch."""
        for t, w0 in self.base.items():
            if w0 == 0 or t not in self.terms:  # a term switched off stays off; a fixed one fixed
                continue
            step = self.rate if dev.get(t, 0.0) > self.tol[t] else -self.rate / 4
            self.weights[t] = min(max(self.weights[t] * math.exp(step), w0), self.max_factor * w0)
        return self.problem()

    def score(self, dev: Mapping[str, float]) -> float:
        """Dev loss of an epoch priced with the fixed ceiling weights (model selection)."""
        total = dev["objective"] + float(self.base_problem.Q_terminal) * dev.get("terminal", 0.0)
        total = total + float(self.base_problem.Q_tangent) * dev.get("tangent", 0.0)
        return total + sum(self.max_factor * w0 * dev.get(t, 0.0) for t, w0 in self.base.items())

    def log_items(self) -> dict[str, float]:
        """The current weights, keyed ``"w_Q_h"`` ..., for the epoch's log record."""
        return {f"w_{TERMS[t]}": w for t, w in self.weights.items()}

    def restore(self, record: Mapping[str, float]) -> ControlProblem:
        """Set the weights from a log record written by :meth:`log_items` (resuming)."""
        for t in self.base:
            key = f"w_{TERMS[t]}"
            if key in record:
                self.weights[t] = float(record[key])
        return self.problem()
