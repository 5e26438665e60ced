"""The closed loop's linearization at the origin, and a quadratic ``V`` that decreases on it.

A sampled decrease penalty only sees the directions trajectories visit; near the origin the
closed loop of a ReLU policy with ``pi(0) = 0`` is the linear map ``M = A + B d[pi]_0/dx (0)``
and a quadratic ``V = x' P x`` decreases there in every direction iff ``M' P M - P < 0``.
:func:`repair_local_decrease` restores that condition, when a trained ``P`` misses it, by
adding the smallest multiple of the closed-loop Lyapunov matrix ``P_cl`` (``M' P_cl M - P_cl =
-I``) that makes ``M' P M - (1 - rate) P`` negative definite: a conic combination of two
Lyapunov candidates, decreasing wherever both do and locally because of ``P_cl``.
"""

from __future__ import annotations

import numpy as np
import torch

from ..lqr import discrete_lyapunov
from ..nn.lyapunov import QuadraticLyapunov
from ..rollout import closed_loop_jacobian

__all__ = ["repair_local_decrease"]


def _worst(M: np.ndarray, P: np.ndarray, rate: float) -> float:
    """``max_x (x'M'PMx - (1 - rate) x'Px) / x'Px``: < 0 iff the local decrease holds."""
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    S = Li @ (M.T @ P @ M - (1 - rate) * P) @ Li.T
    return float(np.linalg.eigvalsh(0.5 * (S + S.T)).max())


def repair_local_decrease(problem, policy: torch.nn.Module, lyapunov: QuadraticLyapunov, *,
                          rate: float = 0.0, tol: float = 1e-3) -> float:
    """Make a learned quadratic ``V`` decrease on the linearized closed loop; return the ``mu`` used.

    Parameters
    ----------
    problem : ControlProblem
        Its plant must offer ``linearization()``.
    policy : MLPPolicy
        The (frozen) policy; its linearization must be Schur, or nothing can be repaired.
    lyapunov : QuadraticLyapunov
        With a learned ``P = L L' + eps I``; modified in place (``L`` is replaced).
    rate, tol : float, keyword-only
        The repaired ``P`` satisfies ``x'M'PMx <= (1 - rate - tol) x'Px`` for every ``x``.

    Returns
    -------
    float
        ``mu >= 0`` with ``P <- P + mu * (tr P / tr P_cl) * P_cl`` (0: already held).

    Raises
    ------
    ValueError
        If ``V`` is not a learned quadratic, or the linearization is not Schur.
    """
    if not isinstance(lyapunov, QuadraticLyapunov) or lyapunov.L is None:
        raise ValueError("repair_local_decrease needs a learned QuadraticLyapunov (lyapunov.type = 'quadratic')")
    M = closed_loop_jacobian(problem, policy)
    rho = float(np.abs(np.linalg.eigvals(M)).max())
    if not rho < 1:
        raise ValueError(f"the closed loop's linearization at the origin is not Schur (spectral radius {rho:.4g}): "
                         "no quadratic V decreases near the origin")
    with torch.no_grad():
        P = lyapunov.P.double().numpy()
    if _worst(M, P, rate + tol) < 0:
        return 0.0
    Pc = discrete_lyapunov(M, np.eye(M.shape[0]))
    Pc = Pc * (np.trace(P) / np.trace(Pc))
    mu = 1e-3
    while _worst(M, P + mu * Pc, rate + tol) >= 0:
        mu *= 1.5
        if mu > 1e6:  # pragma: no cover - P_cl alone decreases by at least its own margin
            raise ValueError("repair_local_decrease: no multiple of P_cl restores the local decrease")
    Pn = P + mu * Pc - lyapunov.eps * np.eye(M.shape[0])
    with torch.no_grad():
        lyapunov.L.copy_(torch.as_tensor(np.linalg.cholesky(Pn), dtype=lyapunov.L.dtype))
    return float(mu)
