"""Implicit linear MPC with box constraints, solved online with OSQP (Clarabel as fallback).

At every step the controller solves, for the measured state ``x``::

    minimize    sum_{k=0}^{N-1} (x_k' Q_x x_k + u_k' Q_u u_k) + x_N' P x_N
    subject to  x_0 = x,  x_{k+1} = A x_k + B u_k,
                x_lb <= x_k <= x_ub  (k = 1..N),   u_lb <= u_k <= u_ub,

where ``P`` is the DARE solution (the unconstrained LQR cost-to-go), and
applies ``u_0``. The state constraints are hard. When the QP has no solution
(the state lies outside the region from which the box can be respected for
``N`` steps) the controller does not fail: it applies the clipped LQR input
``clip(K x, u_lb, u_ub)`` instead and counts the step in ``infeasible_steps``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .lqr import ClippedLQR
from .optimal import _build_horizon_qp, _ClarabelHorizonQP, _plant, _require, _vector

__all__ = ["LinearMPC"]


class LinearMPC:
    """Receding-horizon controller for ``x+ = A x + B u`` with box constraints.

    Parameters
    ----------
    A : ndarray, shape (nx, nx)
    B : ndarray, shape (nx, nu)
    horizon : int, keyword-only
        Prediction horizon ``N``.
    Q_x : ndarray, shape (nx, nx), keyword-only
    Q_u : ndarray, shape (nu, nu), keyword-only
    x_lb, x_ub : ndarray, shape (nx,), keyword-only
        State box imposed on ``x_1..x_N`` (infinite entries mean no bound).
    u_lb, u_ub : ndarray, shape (nu,), keyword-only
        Input box.
    eps_abs, eps_rel : float, keyword-only
        OSQP's absolute and relative tolerances.
    max_iter : int, keyword-only
        OSQP's iteration limit; when OSQP does not report ``solved`` the step
        is re-solved with Clarabel.

    Attributes
    ----------
    step_times : list of float
        Wall time of every :meth:`step` call, in seconds (``time.perf_counter``).
    clarabel_fallbacks : int
        Steps on which OSQP did not report ``solved`` and Clarabel was called.
    infeasible_steps : int
        Steps on which both solvers found the QP infeasible, so the clipped
        LQR input was applied.
    failed_steps : int
        Steps on which Clarabel ended with neither a solution nor an
        infeasibility certificate; the clipped LQR input was applied.
    lqr : ClippedLQR
        The fallback policy; ``lqr.P`` is the terminal weight.

    Raises
    ------
    ImportError
        If ``osqp``, ``scipy`` (or, on the first fallback, ``clarabel``) is missing.

    Notes
    -----
    Each step changes only the bounds of the first dynamics block (``A x``)
    and warm-starts OSQP from the previous solution shifted by one step (primal
    and dual; the new last input is the clipped LQR input at the predicted
    ``x_N``). The returned input is clipped to the box, which only removes
    violations of the solver's tolerance.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        *,
        horizon: int,
        Q_x: np.ndarray,
        Q_u: np.ndarray,
        x_lb: np.ndarray,
        x_ub: np.ndarray,
        u_lb: np.ndarray,
        u_ub: np.ndarray,
        eps_abs: float = 1e-6,
        eps_rel: float = 1e-6,
        max_iter: int = 4000,
    ) -> None:
        osqp = _require("osqp", "LinearMPC")
        sp = _require("scipy.sparse", "LinearMPC")
        A, B, Q_x, Q_u = _plant(A, B, Q_x, Q_u)
        self.A, self.B, self.Q_x, self.Q_u = A, B, Q_x, Q_u
        self.nx, self.nu = B.shape
        self.horizon = int(horizon)
        self.x_lb, self.x_ub = _vector(x_lb, self.nx, "x_lb"), _vector(x_ub, self.nx, "x_ub")
        self.u_lb, self.u_ub = _vector(u_lb, self.nu, "u_lb"), _vector(u_ub, self.nu, "u_ub")
        self.lqr = ClippedLQR.from_plant(A, B, Q_x=Q_x, Q_u=Q_u, u_lb=self.u_lb, u_ub=self.u_ub)
        self._qp = _build_horizon_qp(
            A,
            B,
            steps=self.horizon,
            Q_x=Q_x,
            Q_u=Q_u,
            Q_N=self.lqr.P,
            x_lb=self.x_lb,
            x_ub=self.x_ub,
            u_lb=self.u_lb,
            u_ub=self.u_ub,
        )
        qp = self._qp
        # Rows: dynamics (N blocks of nx), then the box on all of z (N blocks of nu, N blocks of nx).
        A_os = sp.vstack([qp.A_eq, sp.identity(qp.nz, format="csc")], format="csc")
        self._l = np.concatenate([np.zeros(qp.n_eq), qp.lb])
        self._u = np.concatenate([np.zeros(qp.n_eq), qp.ub])
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            qp.P,
            np.zeros(qp.nz),
            A_os,
            self._l,
            self._u,
            eps_abs=float(eps_abs),
            eps_rel=float(eps_rel),
            max_iter=int(max_iter),
            polishing=True,
            warm_starting=True,
            verbose=False,
        )
        status_enum = getattr(osqp, "SolverStatus", None)
        self._osqp_solved = int(
            status_enum.OSQP_SOLVED if status_enum is not None else osqp.constant("OSQP_SOLVED")
        )
        self._rho0 = float(self._osqp.settings.rho)
        self._cold = True
        self._clarabel: _ClarabelHorizonQP | None = None
        self._warm: tuple[np.ndarray, np.ndarray] | None = None
        self.step_times: list[float] = []
        self.clarabel_fallbacks = 0
        self.infeasible_steps = 0
        self.failed_steps = 0

    def reset(self) -> None:
        """Forget the warm start (the counters and ``step_times`` are kept).

        The next solve starts OSQP from zero with its initial ``rho``, so that a
        rollout after ``reset`` does not depend on what was solved before.
        """
        self._warm = None
        self._cold = True

    def _shift(self, z: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The solution ``(z, y)`` of the last step moved one step ahead, for warm-starting."""
        nx, nu, N = self.nx, self.nu, self.horizon
        U, X = self._qp.split(z)
        u_new = self.lqr(X[-1])
        x_new = self.A @ X[-1] + self.B @ u_new
        z_s = np.concatenate([U[1:].ravel(), u_new, X[1:].ravel(), x_new])
        n_eq, n_u = N * nx, N * nu
        parts = (y[:n_eq], y[n_eq : n_eq + n_u], y[n_eq + n_u :])
        y_s = np.concatenate([np.concatenate([p[p.size // N :], np.zeros(p.size // N)]) for p in parts])
        return z_s, y_s

    def _solve(self, x: np.ndarray) -> np.ndarray | None:
        """Optimal ``z`` for the state ``x``, or ``None`` when no solver produced one."""
        b = self._qp.A @ x
        self._l[: self.nx] = b
        self._u[: self.nx] = b
        self._osqp.update(l=self._l, u=self._u)
        if self._warm is not None:
            self._osqp.warm_start(x=self._warm[0], y=self._warm[1])
        elif self._cold:
            self._osqp.update_settings(rho=self._rho0)
            self._osqp.warm_start(x=np.zeros(self._qp.nz), y=np.zeros(self._l.size))
            self._cold = False
        res = self._osqp.solve(raise_error=False)
        if res.info.status_val == self._osqp_solved:
            z = np.asarray(res.x, dtype=float)
            self._warm = self._shift(z, np.asarray(res.y, dtype=float))
            return z

        self.clarabel_fallbacks += 1
        if self._clarabel is None:
            self._clarabel = _ClarabelHorizonQP(self._qp)
        status, z = self._clarabel.solve(x)
        if status in _ClarabelHorizonQP.SOLVED:
            # Clarabel's duals follow another sign convention: warm-start OSQP's primal only.
            self._warm = self._shift(z, np.zeros(self._l.size))
            return z
        if status in _ClarabelHorizonQP.INFEASIBLE:
            self.infeasible_steps += 1
        else:
            self.failed_steps += 1
        self._warm = None
        self._cold = True  # OSQP's iterates after a failed solve are no good starting point
        return None

    def step(self, x: np.ndarray) -> np.ndarray:
        """MPC input for the state ``x``.

        Parameters
        ----------
        x : ndarray, shape (nx,)

        Returns
        -------
        u : ndarray, shape (nu,)
            The first optimal input, or the clipped LQR input where the QP is
            infeasible (see the class notes).
        """
        start = time.perf_counter()
        x = np.asarray(x, dtype=float).reshape(self.nx)
        z = self._solve(x)
        u = self.lqr(x) if z is None else np.clip(z[: self.nu], self.u_lb, self.u_ub)
        self.step_times.append(time.perf_counter() - start)
        return u

    def rollout(self, x0: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closed-loop simulation from ``x0`` on the nominal plant, after :meth:`reset`.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
        steps : int

        Returns
        -------
        X : ndarray, shape (steps + 1, nx)
            States ``x_0..x_steps``.
        U : ndarray, shape (steps, nu)
            Applied inputs.
        times : ndarray, shape (steps,)
            Wall time of each :meth:`step`, in seconds.
        """
        self.reset()
        X = np.empty((steps + 1, self.nx))
        U = np.empty((steps, self.nu))
        X[0] = np.asarray(x0, dtype=float).reshape(self.nx)
        first = len(self.step_times)
        for k in range(steps):
            U[k] = self.step(X[k])
            X[k + 1] = self.A @ X[k] + self.B @ U[k]
        return X, U, np.asarray(self.step_times[first:], dtype=float)

    def __repr__(self) -> str:
        info: dict[str, Any] = {"nx": self.nx, "nu": self.nu, "horizon": self.horizon}
        return f"LinearMPC({', '.join(f'{k}={v}' for k, v in info.items())})"
