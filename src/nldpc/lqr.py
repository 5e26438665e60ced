"""Discrete-time LQR: the algebraic Riccati equation, the optimal linear gain, the Lyapunov equation.

Written in numpy so that the core needs no scipy; the tests check it against
``scipy.linalg.solve_discrete_are``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["solve_dare", "lqr_gain", "discrete_lyapunov"]


def solve_dare(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    *,
    tol: float = 1e-12,
    max_iter: int = 200,
) -> np.ndarray:
    """Stabilizing solution ``P`` of ``P = Q + A'PA - A'PB (R + B'PB)^{-1} B'PA``.

    Uses the structure-preserving doubling algorithm, which converges
    quadratically for stabilizable ``(A, B)`` and detectable ``(A, Q^{1/2})``.

    Parameters
    ----------
    A : ndarray, shape (nx, nx)
    B : ndarray, shape (nx, nu)
    Q : ndarray, shape (nx, nx), symmetric positive semidefinite
    R : ndarray, shape (nu, nu), symmetric positive definite
    tol : float, keyword-only
        Relative change of ``P`` at which the iteration stops.
    max_iter : int, keyword-only

    Returns
    -------
    P : ndarray, shape (nx, nx)

    Raises
    ------
    ValueError
        If the iteration does not converge (e.g. ``(A, B)`` not stabilizable).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    nx = A.shape[0]
    eye = np.eye(nx)
    Ak = A.copy()
    Gk = B @ np.linalg.solve(R, B.T)
    Hk = Q.copy()
    for _ in range(max_iter):
        W = eye + Gk @ Hk
        Wi_A = np.linalg.solve(W, Ak)
        Wi_G = np.linalg.solve(W, Gk)
        H_next = Hk + Ak.T @ Hk @ Wi_A
        G_next = Gk + Ak @ Wi_G @ Ak.T
        A_next = Ak @ Wi_A
        if not (np.all(np.isfinite(H_next)) and np.all(np.isfinite(G_next)) and np.all(np.isfinite(A_next))):
            break
        if np.linalg.norm(H_next) > 1e100:  # diverging: (A, B) is not stabilizable
            break
        done = np.linalg.norm(H_next - Hk) <= tol * max(1.0, np.linalg.norm(H_next))
        Ak, Gk, Hk = A_next, G_next, H_next
        if done:
            P = 0.5 * (Hk + Hk.T)
            return P
    raise ValueError(
        "the discrete algebraic Riccati equation did not converge: "
        "check that (A, B) is stabilizable and Q_x, Q_u are positive (semi)definite"
    )


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Optimal infinite-horizon gain ``K`` for ``u = K x`` and the cost-to-go matrix ``P``.

    Parameters
    ----------
    A, B, Q, R : ndarray
        As in :func:`solve_dare`.

    Returns
    -------
    K : ndarray, shape (nu, nx)
        Feedback gain; the closed loop is ``A + B K``.
    P : ndarray, shape (nx, nx)
        Cost-to-go ``x' P x`` of the unconstrained problem.
    """
    P = solve_dare(A, B, Q, R)
    B = np.asarray(B, dtype=float)
    K = -np.linalg.solve(np.asarray(R, dtype=float) + B.T @ P @ B, B.T @ P @ np.asarray(A, dtype=float))
    return K, P


def discrete_lyapunov(M: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``P`` with ``M' P M - P = -Q`` (``M`` Schur), symmetrised; shape ``(nx, nx)``."""
    n = M.shape[0]
    P = np.linalg.solve(np.eye(n * n) - np.kron(M.T, M.T), Q.reshape(-1)).reshape(n, n)
    return 0.5 * (P + P.T)
