"""Implicit nonlinear MPC by sequential quadratic programming on the linearizations (OSQP).

At every step the controller solves, for the measured state ``x``, the problem of
:class:`~nldpc.baselines.LinearMPC` with the plant's own nonlinear step ``f``::

    minimize    sum_{k=0}^{N-1} (x_k' Q_x x_k + u_k' Q_u u_k) + x_N' P x_N
    subject to  x_0 = x,  x_{k+1} = f(x_k, u_k),
                x_lb <= x_k <= x_ub  (k = 1..N),   u_lb <= u_k <= u_ub,

with the same horizon, weights, terminal weight ``P`` (the DARE of the linearization at the
origin) and boxes. It is solved by sequential convex programming: ``f`` is linearized along the
current iterate ``(xb_k, ub_k)`` (``x_{k+1} ~ f(xb_k, ub_k) + A_k (x_k - xb_k) + B_k (u_k - ub_k)``,
``A_k, B_k`` by autograd of the torch step), the resulting time-varying QP (exact cost and
boxes, linearized dynamics) is solved with OSQP, and its inputs and predicted states become the next iterate (multiple
shooting: every stage is linearized at once, one batched call of the step), until neither moves
by more than ``tol`` or after ``sqp_iters`` iterations. The first iterate is the previous step's
solution shifted by one step (the new last input the clipped LQR at the predicted ``x_N``), or on
the first step of a rollout the clipped LQR's own rollout through ``f``.

Why this and not CasADi/IPOPT: the plant is user torch code (a ``type = "python"`` plant file);
IPOPT would need a symbolic copy of it, which a plant file does not provide. Jacobians of the
real torch step work for any plant, and the QP per iteration has the sparsity of the linear
MPC's, so OSQP (already the linear MPC's solver, extra ``baselines``) solves it, warm-started.

Honest reporting: a QP that OSQP finds infeasible on the first iteration (the linearized
problem has no admissible input sequence from ``x``) applies the clipped LQR input and counts
the step in ``infeasible_steps``; one that fails otherwise counts in ``failed_steps`` (clipped
LQR too); an infeasible or failed QP after the first iteration keeps the last solved iterate
and counts in ``failed_steps``; a step that used all ``sqp_iters`` iterations counts in
``unconverged_steps`` (its last iterate is applied).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from .lqr import ClippedLQR
from .optimal import _plant, _require, _vector

__all__ = ["NonlinearMPC"]

Step = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class NonlinearMPC:
    """Receding-horizon controller for ``x+ = f(x, u)`` with box constraints (SQP, OSQP).

    Parameters
    ----------
    step : callable
        ``f(x (batch, nx), u (batch, nu)) -> (batch, nx)``, a torch function whose rows are
        independent (a plant's ``step``); differentiated by autograd.
    A, B : ndarray, shapes (nx, nx), (nx, nu)
        Linearization at the origin: the terminal weight and the clipped LQR fallback.
    horizon : int, keyword-only
    Q_x, Q_u, x_lb, x_ub, u_lb, u_ub : keyword-only
        As in :class:`~nldpc.baselines.LinearMPC`.
    sqp_iters : int, keyword-only
        Iterations per control step at most.
    tol : float, keyword-only
        Stop when no input of the sequence moves by more than ``tol`` times (1 + its size).
    eps_abs, eps_rel, max_iter : keyword-only
        OSQP's tolerances and iteration limit.
    dtype : torch.dtype, keyword-only
        Dtype ``step`` is evaluated in (the plant's).

    Attributes
    ----------
    step_times : list of float
        Wall time of every single-state :meth:`step` call, in seconds.
    infeasible_steps, failed_steps, unconverged_steps : int
        See the module docstring.
    sqp_iterations : int
        QPs solved in all.
    lqr : ClippedLQR
    """

    def __init__(self, step: Step, A: np.ndarray, B: np.ndarray, *, horizon: int, Q_x: np.ndarray,
                 Q_u: np.ndarray, x_lb: np.ndarray, x_ub: np.ndarray, u_lb: np.ndarray, u_ub: np.ndarray,
                 sqp_iters: int = 10, tol: float = 1e-5, eps_abs: float = 1e-6, eps_rel: float = 1e-6,
                 max_iter: int = 4000, dtype: torch.dtype = torch.float64) -> None:
        osqp = _require("osqp", "NonlinearMPC")
        sp = _require("scipy.sparse", "NonlinearMPC")
        A, B, Q_x, Q_u = _plant(A, B, Q_x, Q_u)
        if int(horizon) < 1 or int(sqp_iters) < 1:
            raise ValueError(f"horizon and sqp_iters must be >= 1, got {horizon} and {sqp_iters}")
        self.f, self.dtype = step, dtype
        self.nx, self.nu = B.shape
        self.horizon, self.sqp_iters, self.tol = int(horizon), int(sqp_iters), float(tol)
        self.x_lb, self.x_ub = _vector(x_lb, self.nx, "x_lb"), _vector(x_ub, self.nx, "x_ub")
        self.u_lb, self.u_ub = _vector(u_lb, self.nu, "u_lb"), _vector(u_ub, self.nu, "u_ub")
        self.lqr = ClippedLQR.from_plant(A, B, Q_x=Q_x, Q_u=Q_u, u_lb=self.u_lb, u_ub=self.u_ub)
        nx, nu, N = self.nx, self.nu, self.horizon
        self._nz, self._n_eq = N * (nu + nx), N * nx
        # Cost 0.5 z' P z over z = (u_0..u_{N-1}, x_1..x_N), as in LinearMPC's QP.
        blocks = [Q_u] * N + [Q_x] * (N - 1) + [self.lqr.P]
        P = sp.triu(sp.block_diag([2.0 * (0.5 * (Q + Q.T)) for Q in blocks], format="csc"), format="csc")
        self._rows, self._cols = self._pattern()
        coo = sp.coo_matrix((np.arange(1, self._rows.size + 1, dtype=float), (self._rows, self._cols)),
                            shape=(self._n_eq + self._nz, self._nz))
        csc = coo.tocsc()
        self._perm = csc.data.astype(np.int64) - 1  # CSC order of the values listed in pattern order
        A0 = np.stack([A] * N)
        B0 = np.stack([B] * N)
        csc.data = self._values(A0, B0)[self._perm]
        self._l = np.concatenate([np.zeros(self._n_eq), np.tile(self.u_lb, N), np.tile(self.x_lb, N)])
        self._u = np.concatenate([np.zeros(self._n_eq), np.tile(self.u_ub, N), np.tile(self.x_ub, N)])
        self._osqp = osqp.OSQP()
        self._osqp.setup(P, np.zeros(self._nz), csc, self._l, self._u, eps_abs=float(eps_abs),
                         eps_rel=float(eps_rel), max_iter=int(max_iter), polishing=True, warm_starting=True,
                         verbose=False)
        self._rho0 = float(self._osqp.settings.rho)
        status_enum = getattr(osqp, "SolverStatus", None)
        self._solved = int(status_enum.OSQP_SOLVED if status_enum is not None else osqp.constant("OSQP_SOLVED"))
        infeasible = ("OSQP_PRIMAL_INFEASIBLE", "OSQP_PRIMAL_INFEASIBLE_INACCURATE")
        self._infeasible = {int(getattr(status_enum, n)) if status_enum is not None else int(osqp.constant(n))
                            for n in infeasible}
        self._warm: tuple[np.ndarray, np.ndarray] | None = None  # the single-state step's shifted iterate
        self.step_times: list[float] = []
        self.infeasible_steps = self.failed_steps = self.unconverged_steps = self.sqp_iterations = 0

    # --- the time-varying QP -------------------------------------------------------------------
    def _pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the constraint matrix's entries, in the order of :meth:`_values`."""
        nx, nu, N = self.nx, self.nu, self.horizon
        n_u = N * nu
        rows, cols = [], []
        r_x, c_x = np.meshgrid(np.arange(nx), np.arange(nx), indexing="ij")
        r_u, c_u = np.meshgrid(np.arange(nx), np.arange(nu), indexing="ij")
        for k in range(N):  # block row k: x_{k+1} - A_k x_k - B_k u_k
            rows += [k * nx + r_u.ravel(), k * nx + np.arange(nx)]
            cols += [k * nu + c_u.ravel(), n_u + k * nx + np.arange(nx)]
            if k:
                rows.append(k * nx + r_x.ravel())
                cols.append(n_u + (k - 1) * nx + c_x.ravel())
        rows.append(self._n_eq + np.arange(self._nz))  # the boxes on all of z
        cols.append(np.arange(self._nz))
        return np.concatenate(rows), np.concatenate(cols)

    def _values(self, As: np.ndarray, Bs: np.ndarray) -> np.ndarray:
        """Entries of the constraint matrix for ``A_k (N, nx, nx)``, ``B_k (N, nx, nu)``, pattern order."""
        parts = []
        for k in range(self.horizon):
            parts += [-Bs[k].ravel(), np.ones(self.nx)]
            if k:
                parts.append(-As[k].ravel())
        parts.append(np.ones(self._nz))
        return np.concatenate(parts)

    def _linearize(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``f``, ``A_k``, ``B_k`` at every point of ``X (M, nx)``, ``U (M, nu)``: one batched call of
        the step and one backward pass per state coordinate (no vmap, so any torch step works)."""
        x = torch.as_tensor(X, dtype=self.dtype).requires_grad_(True)
        u = torch.as_tensor(U, dtype=self.dtype).requires_grad_(True)
        with torch.enable_grad():
            y = self.f(x, u)
            if not y.requires_grad:
                raise ValueError("NonlinearMPC: the plant's step is not differentiable by torch autograd (its "
                                 "output does not depend on x and u through torch operations), so it cannot be "
                                 "linearized; write the step with torch operations")
            rows = [torch.autograd.grad(y[:, i].sum(), (x, u), retain_graph=i + 1 < self.nx, allow_unused=True)
                    for i in range(self.nx)]
        Ja = np.stack([(g[0] if g[0] is not None else torch.zeros_like(x)).double().numpy() for g in rows], 1)
        Jb = np.stack([(g[1] if g[1] is not None else torch.zeros_like(u)).double().numpy() for g in rows], 1)
        return y.detach().double().numpy(), Ja, Jb

    def _f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.f(torch.as_tensor(x, dtype=self.dtype), torch.as_tensor(u, dtype=self.dtype)).double().numpy()

    def initial_guess(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The clipped LQR's rollout through ``f`` from ``x (m, nx)``: inputs ``(m, N, nu)``, states
        ``x_1..x_N`` ``(m, N, nx)``."""
        m = x.shape[0]
        U = np.empty((m, self.horizon, self.nu))
        X = np.empty((m, self.horizon, self.nx))
        xk = x
        for k in range(self.horizon):
            U[:, k] = self.lqr(xk)
            X[:, k] = xk = self._f(xk, U[:, k])
        return U, X

    def shift(self, U: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A solved iterate (inputs ``U (m, N, nu)``, states ``X (m, N, nx)``) moved one step ahead: the
        clipped LQR input at the predicted ``x_N`` is appended, and the state it leads to through ``f``."""
        u_new = self.lqr(X[:, -1])
        x_new = self._f(X[:, -1], u_new)
        return (np.concatenate([U[:, 1:], u_new[:, None]], axis=1),
                np.concatenate([X[:, 1:], x_new[:, None]], axis=1))

    def solve(self, x: np.ndarray, guess: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], np.ndarray]:
        """SQP for every row of ``x``, all states linearized together, one QP per state and iteration.

        The iterate is the pair (inputs, predicted states), linearized at every stage at once
        (multiple shooting: one batched call of ``f`` per iteration, not a sequential rollout); at
        convergence the predicted states are ``f``'s own trajectory under the inputs.

        Parameters
        ----------
        x : ndarray, shape (m, nx)
        guess : (ndarray (m, N, nu), ndarray (m, N, nx)), optional
            First iterate, inputs and states ``x_1..x_N`` (default: :meth:`initial_guess`).

        Returns
        -------
        u : ndarray, shape (m, nu)
            The inputs to apply (clipped to the box; the clipped LQR where no QP was solved).
        iterate : (ndarray (m, N, nu), ndarray (m, N, nx))
            The last solved iterate (the first one where none was solved).
        ok : ndarray of bool, shape (m,)
            Whether a QP was solved for the state.
        """
        x = np.asarray(x, dtype=float).reshape(-1, self.nx)
        m, N, nx, nu = x.shape[0], self.horizon, self.nx, self.nu
        U, X = self.initial_guess(x) if guess is None else (np.array(g, dtype=float) for g in guess)
        ok = np.zeros(m, bool)
        active = np.arange(m)
        n_u = N * nu
        for _ in range(self.sqp_iters):
            if active.size == 0:
                break
            Px = np.concatenate([x[active, None], X[active, :-1]], axis=1)  # x_0..x_{N-1}
            y, Ja, Jb = self._linearize(Px.reshape(-1, nx), U[active].reshape(-1, nu))
            y, Ja, Jb = y.reshape(-1, N, nx), Ja.reshape(-1, N, nx, nx), Jb.reshape(-1, N, nx, nu)
            # x_{k+1} = A_k x_k + B_k u_k + c_k with c_k = f(xb_k, ub_k) - A_k xb_k - B_k ub_k; the
            # first block row also holds A_0 x (x_0 is no variable).
            c = y - np.einsum("mkij,mkj->mki", Ja, Px) - np.einsum("mkij,mkj->mki", Jb, U[active])
            c[:, 0] += np.einsum("mij,mj->mi", Ja[:, 0], x[active])
            keep = np.ones(active.size, bool)
            for j, i in enumerate(active):
                self.sqp_iterations += 1
                self._l[: self._n_eq] = self._u[: self._n_eq] = c[j].ravel()
                self._osqp.update(Ax=self._values(Ja[j], Jb[j])[self._perm], l=self._l, u=self._u)
                # Same start for every state and iteration (rho, zero duals): results do not depend on
                # which states were solved before.
                self._osqp.update_settings(rho=self._rho0)
                self._osqp.warm_start(x=np.concatenate([U[i].ravel(), X[i].ravel()]), y=np.zeros(self._l.size))
                res = self._osqp.solve(raise_error=False)
                status = int(res.info.status_val)
                if status != self._solved:
                    keep[j] = False
                    if not ok[i] and status in self._infeasible:
                        self.infeasible_steps += 1  # the linearized problem has no admissible sequence
                    else:
                        self.failed_steps += 1
                    continue
                z = np.asarray(res.x, float)
                U_new, X_new = z[:n_u].reshape(N, nu), z[n_u:].reshape(N, nx)
                done = (np.abs(U_new - U[i]).max() <= self.tol * (1.0 + np.abs(U_new).max())
                        and np.abs(X_new - X[i]).max() <= self.tol * (1.0 + np.abs(X_new).max()))
                U[i], X[i], ok[i] = U_new, X_new, True
                if done:
                    keep[j] = False
            active = active[keep]
        self.unconverged_steps += int(active.size)
        u = np.where(ok[:, None], np.clip(U[:, 0], self.u_lb, self.u_ub), self.lqr(x))
        return u, (U, X), ok

    def reset(self) -> None:
        """Forget the single-state warm start (counters and ``step_times`` are kept)."""
        self._warm = None

    def step(self, x: np.ndarray) -> np.ndarray:
        """MPC input for one state ``x (nx,)``, warm-started from the previous call; timed."""
        start = time.perf_counter()
        x = np.asarray(x, dtype=float).reshape(1, self.nx)
        u, it, ok = self.solve(x, self._warm)
        self._warm = self.shift(*it) if ok[0] else None
        self.step_times.append(time.perf_counter() - start)
        return u[0]

    def closed_loop(self, x0: np.ndarray, steps: int, plant_step: Callable[[np.ndarray, np.ndarray], np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Closed loops from every row of ``x0`` in lockstep (vectorized over the states).

        Parameters
        ----------
        x0 : ndarray, shape (m, nx)
        steps : int
        plant_step : callable
            ``(x (m, nx), u (m, nu)) -> (m, nx)`` on numpy arrays: the simulated plant.

        Returns
        -------
        X : ndarray, shape (m, steps + 1, nx)
        U : ndarray, shape (m, steps, nu)
        """
        x0 = np.asarray(x0, dtype=float).reshape(-1, self.nx)
        m = x0.shape[0]
        X = np.empty((m, steps + 1, self.nx))
        Uc = np.empty((m, steps, self.nu))
        X[:, 0] = x0
        guess = None
        for k in range(steps):
            u, it, ok = self.solve(X[:, k], guess)
            Uc[:, k] = u
            X[:, k + 1] = plant_step(X[:, k], u)
            guess = self.shift(*it)
            if not ok.all():  # a state without a solved QP starts its next step afresh
                fresh = self.initial_guess(X[~ok, k + 1])
                guess[0][~ok], guess[1][~ok] = fresh
        return X, Uc

    def __repr__(self) -> str:
        return f"NonlinearMPC(nx={self.nx}, nu={self.nu}, horizon={self.horizon}, sqp_iters={self.sqp_iters})"
