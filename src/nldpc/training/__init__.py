"""Training: the NLDPC loss term by term, the training loop and the ``V``-only phase, and their helpers.

Works on plain objects (a :class:`~nldpc.ControlProblem`, a policy, a Lyapunov module, tensors of
initial states); knows nothing of configs or run folders.
"""

from __future__ import annotations

from .local_decrease import repair_local_decrease
from .local_lyapunov import LocalLyapunov, local_lyapunov_check, local_lyapunov_penalty
from .loop import BestSoFar, EpochRecord, TrainingDiverged, TrainingResult, train
from .loss import LossTerms, decrease_penalty, nldpc_loss
from .lyapunov_phase import refine_lyapunov
from .lyapunov_states import converging_states

__all__ = ["train", "refine_lyapunov", "TrainingResult", "TrainingDiverged", "EpochRecord", "BestSoFar",
           "LossTerms", "nldpc_loss", "decrease_penalty", "converging_states", "repair_local_decrease",
           "LocalLyapunov", "local_lyapunov_check", "local_lyapunov_penalty"]
