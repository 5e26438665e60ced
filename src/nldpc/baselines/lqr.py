"""The unconstrained LQR gain with its input clipped to the box: the simplest baseline."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..lqr import lqr_gain
from .optimal import _plant, _vector

__all__ = ["ClippedLQR"]


@dataclass(frozen=True, eq=False)
class ClippedLQR:
    """The policy ``u = clip(K x, u_lb, u_ub)``.

    Attributes
    ----------
    K : ndarray, shape (nu, nx)
        LQR gain (closed loop ``A + B K``, the minus sign included).
    P : ndarray, shape (nx, nx)
        Unconstrained cost-to-go ``x' P x``.
    u_lb, u_ub : ndarray, shape (nu,)
        Input box.
    """

    K: np.ndarray
    P: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray

    @classmethod
    def from_plant(
        cls,
        A: np.ndarray,
        B: np.ndarray,
        *,
        Q_x: np.ndarray,
        Q_u: np.ndarray,
        u_lb: np.ndarray,
        u_ub: np.ndarray,
    ) -> ClippedLQR:
        """Build the policy from the plant ``x+ = A x + B u`` and the LQR weights.

        Parameters
        ----------
        A : ndarray, shape (nx, nx)
        B : ndarray, shape (nx, nu)
        Q_x : ndarray, shape (nx, nx), keyword-only
        Q_u : ndarray, shape (nu, nu), keyword-only
        u_lb, u_ub : ndarray, shape (nu,), keyword-only
            Input box (scalars broadcast).

        Returns
        -------
        ClippedLQR
        """
        A, B, Q_x, Q_u = _plant(A, B, Q_x, Q_u)
        nu = B.shape[1]
        u_lb, u_ub = _vector(u_lb, nu, "u_lb"), _vector(u_ub, nu, "u_ub")
        if np.any(u_lb > u_ub):
            raise ValueError("u_lb must be <= u_ub")
        K, P = lqr_gain(A, B, Q_x, Q_u)
        return cls(K=K, P=P, u_lb=u_lb, u_ub=u_ub)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Clipped LQR input.

        Parameters
        ----------
        x : ndarray, shape (batch, nx) or (nx,)

        Returns
        -------
        u : ndarray, shape (batch, nu) or (nu,)
        """
        x = np.asarray(x, dtype=float)
        u = x @ self.K.T
        return np.clip(u, self.u_lb, self.u_ub)
