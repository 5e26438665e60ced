"""Exact finite-horizon optimal costs of a constrained linear plant.

For every initial state the optimal control problem with a terminal
constraint ``x_steps = 0`` is a convex QP; it is solved with Clarabel, an
interior-point solver that certifies infeasibility reliably, so the same call
also answers whether a state can be brought to the origin inside the state
box within ``steps`` steps.

The sparse QP is built once and only its right-hand side changes from one
initial state to the next. The builders here are shared with
:mod:`nldpc.baselines.mpc`.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["OptimalCosts", "optimal_costs"]

_EXTRA_HINT = "install it with: pip install 'nldpc[baselines]'"


def _require(module: str, what: str) -> Any:
    """Import an optional dependency (e.g. ``"scipy.sparse"``) or say how to install it.

    Raises
    ------
    ImportError
        Naming the distribution (the top-level package) and the ``baselines`` extra.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        dist = module.split(".", 1)[0]
        raise ImportError(f"{what} requires the optional dependency '{dist}'; {_EXTRA_HINT}") from exc


def _vector(value: Any, n: int, name: str) -> np.ndarray:
    """A bound given as a scalar or a 1-D array, as a float array of shape ``(n,)``."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != n):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {arr.shape}")
    return np.broadcast_to(arr, (n,)).copy()


def _plant(A: Any, B: Any, Q_x: Any, Q_u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check the shapes of ``A (nx,nx)``, ``B (nx,nu)``, ``Q_x (nx,nx)``, ``Q_u (nu,nu)``."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B[:, None]
    nx, nu = B.shape
    Q_x = np.atleast_2d(np.asarray(Q_x, dtype=float))
    Q_u = np.atleast_2d(np.asarray(Q_u, dtype=float))
    if A.shape != (nx, nx):
        raise ValueError(f"A must have shape ({nx}, {nx}) to match B {B.shape}, got {A.shape}")
    if Q_x.shape != (nx, nx):
        raise ValueError(f"Q_x must have shape ({nx}, {nx}), got {Q_x.shape}")
    if Q_u.shape != (nu, nu):
        raise ValueError(f"Q_u must have shape ({nu}, {nu}), got {Q_u.shape}")
    return A, B, Q_x, Q_u


@dataclass(frozen=True, eq=False)
class _HorizonQP:
    """Sparse QP over ``z = [u_0, ..., u_{N-1}, x_1, ..., x_N]`` of size ``nz = N (nu + nx)``.

    Objective ``0.5 z' P z`` (``P`` upper triangular CSC). Equalities
    ``A_eq z = b_eq(x0)`` hold the dynamics (and ``x_N = 0`` when the terminal
    state is pinned); the box ``lb <= z[:n_box] <= ub`` covers all inputs and the
    states that carry a box (entries may be infinite).
    """

    A: np.ndarray
    nx: int
    nu: int
    steps: int
    P: Any
    A_eq: Any
    lb: np.ndarray
    ub: np.ndarray

    @property
    def nz(self) -> int:
        return self.steps * (self.nu + self.nx)

    @property
    def n_eq(self) -> int:
        return self.A_eq.shape[0]

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inputs ``(N, nu)`` and states ``x_1..x_N`` ``(N, nx)`` of a solution vector."""
        n_u = self.steps * self.nu
        return z[:n_u].reshape(self.steps, self.nu), z[n_u:].reshape(self.steps, self.nx)


def _build_horizon_qp(
    A: np.ndarray,
    B: np.ndarray,
    *,
    steps: int,
    Q_x: np.ndarray,
    Q_u: np.ndarray,
    Q_N: np.ndarray | None,
    x_lb: np.ndarray,
    x_ub: np.ndarray,
    u_lb: np.ndarray,
    u_ub: np.ndarray,
) -> _HorizonQP:
    """Assemble the horizon QP.

    ``Q_N is None`` pins the terminal state, ``x_N = 0`` (its box is then
    dropped, as the origin lies in it); otherwise ``x_N' Q_N x_N`` is added to
    the cost and ``x_N`` keeps its box.
    """
    sp = _require("scipy.sparse", "building the baseline QPs")

    nx, nu = B.shape
    N = int(steps)
    if N < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    n_u = N * nu
    pinned = Q_N is None
    blocks = [Q_u] * N + [Q_x] * (N - 1) + [np.zeros((nx, nx)) if pinned else Q_N]
    P = sp.triu(sp.block_diag([2.0 * (0.5 * (Q + Q.T)) for Q in blocks], format="csc"), format="csc")

    # Dynamics x_{k+1} - A x_k - B u_k = (A x0 if k == 0 else 0), k = 0..N-1.
    eye_N = sp.identity(N, format="csc")
    shift = sp.eye(N, k=-1, format="csc")
    dyn_x = sp.kron(eye_N, sp.identity(nx)) - sp.kron(shift, sp.csc_matrix(A))
    dyn_u = -sp.kron(eye_N, sp.csc_matrix(B))
    A_eq = sp.hstack([dyn_u, dyn_x], format="csc")
    if pinned:
        term = sp.hstack([sp.csc_matrix((nx, n_u + (N - 1) * nx)), sp.identity(nx)], format="csc")
        A_eq = sp.vstack([A_eq, term], format="csc")

    n_xbox = N - 1 if pinned else N
    lb = np.concatenate([np.tile(u_lb, N), np.tile(x_lb, n_xbox)])
    ub = np.concatenate([np.tile(u_ub, N), np.tile(x_ub, n_xbox)])
    return _HorizonQP(A=A, nx=nx, nu=nu, steps=N, P=P, A_eq=A_eq, lb=lb, ub=ub)


class _ClarabelHorizonQP:
    """A Clarabel solver for a :class:`_HorizonQP`, set up once; each solve only changes ``b``.

    Clarabel's form is ``A z + s = b`` with ``s`` in a product of cones: the
    zero cone for the equalities and the nonnegative cone for the finite box
    bounds (``z_i + s = ub_i`` and ``-z_i + s = -lb_i``).
    """

    SOLVED = ("Solved", "AlmostSolved")
    INFEASIBLE = ("PrimalInfeasible", "AlmostPrimalInfeasible")

    def __init__(self, qp: _HorizonQP, *, tol: float = 1e-8, max_iter: int = 200) -> None:
        clarabel = _require("clarabel", "this baseline")
        sp = _require("scipy.sparse", "this baseline")

        self.qp = qp
        up = np.flatnonzero(np.isfinite(qp.ub))
        lo = np.flatnonzero(np.isfinite(qp.lb))
        sel = sp.identity(qp.nz, format="csr")
        rows = [qp.A_eq, sel[up], -sel[lo]]
        A_cl = sp.vstack(rows, format="csc")
        self._b = np.concatenate([np.zeros(qp.n_eq), qp.ub[up], -qp.lb[lo]])
        cones = [clarabel.ZeroConeT(qp.n_eq)]
        if up.size + lo.size:
            cones.append(clarabel.NonnegativeConeT(int(up.size + lo.size)))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # keeps the row layout fixed so that b can be updated
        settings.max_iter = int(max_iter)
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = float(tol)
        self._solver = clarabel.DefaultSolver(qp.P, np.zeros(qp.nz), A_cl, self._b.copy(), cones, settings)

    def solve(self, x0: np.ndarray) -> tuple[str, np.ndarray]:
        """Solve for the initial state ``x0 (nx,)``.

        Returns
        -------
        status : str
            Clarabel's status name, e.g. ``"Solved"`` or ``"PrimalInfeasible"``.
        z : ndarray, shape (nz,)
            The primal iterate (meaningful only when solved).
        """
        self._b[: self.qp.nx] = self.qp.A @ x0
        self._solver.update(b=self._b)
        sol = self._solver.solve()
        return str(sol.status).rsplit(".", 1)[-1], np.asarray(sol.x, dtype=float)


_KKT_MAX = 4000  # above this many KKT rows the dense solve below is not worth it: every state goes to Clarabel


def _unconstrained(qp: _HorizonQP, x0: np.ndarray, *, margin: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """The QP's optimum without its bounds, for every row of ``x0 (m, nx)``, and where it keeps them.

    Without the box the QP is ``min 0.5 z' P z`` subject to ``A_eq z = E x0`` (``E``: ``A`` in the
    first ``nx`` rows, the dynamics' only dependence on ``x0``), whose KKT system is solved once
    for all states: ``z = S x0``. Where that ``z`` keeps every bound with ``margin`` to spare (an
    interior point: the inequality multipliers are 0 and it satisfies the full QP's KKT
    conditions), it is the constrained optimum itself, unique as ``Q_u`` is positive definite,
    and no solver is needed. On the double integrator's and PVTOL's regions most states are
    such states; the rest (bounds active, or infeasible) go to Clarabel.

    Returns
    -------
    Z : ndarray, shape (m, nz)
    inside : ndarray of bool, shape (m,)
        Rows whose ``Z`` keeps every bound; all ``False`` when the KKT system is too large
        or singular.
    """
    m, nz, n_eq = x0.shape[0], qp.nz, qp.n_eq
    none = (np.zeros((m, nz)), np.zeros(m, dtype=bool))
    if m == 0 or nz + n_eq > _KKT_MAX:
        return none
    P = qp.P.toarray()
    H = P + np.triu(P, 1).T  # P holds the upper triangle
    A_eq = qp.A_eq.toarray()
    K = np.block([[H, A_eq.T], [A_eq, np.zeros((n_eq, n_eq))]])
    rhs = np.zeros((nz + n_eq, qp.nx))
    rhs[nz:nz + qp.nx] = qp.A
    try:
        S = np.linalg.solve(K, rhs)[:nz]
    except np.linalg.LinAlgError:
        return none
    Z = x0 @ S.T
    if not np.all(np.isfinite(Z)):
        return none
    n_box = qp.lb.shape[0]
    zb = Z[:, :n_box]
    pad = margin * np.maximum(1.0, np.abs(np.where(np.isfinite(qp.ub), qp.ub, 0.0)))
    pad_lo = margin * np.maximum(1.0, np.abs(np.where(np.isfinite(qp.lb), qp.lb, 0.0)))
    inside = ((zb <= qp.ub - pad) & (zb >= qp.lb + pad_lo)).all(1)
    # The equalities, checked on each row (a badly conditioned KKT solve fails here, not silently).
    res = np.abs(Z @ A_eq.T - x0 @ rhs[nz:].T).max(1)  # m >= 1 here (returned above otherwise)
    return Z, inside & (res <= margin)


@dataclass(frozen=True, eq=False)
class OptimalCosts:
    """Result of :func:`optimal_costs` for ``m`` initial states.

    Attributes
    ----------
    feasible : ndarray of bool, shape (m,)
        Whether the state can be brought to the origin in ``steps`` steps while
        respecting both boxes.
    cost : ndarray of float, shape (m,)
        Optimal ``sum_{k=0}^{steps-1} x_k' Q_x x_k + u_k' Q_u u_k``, including the
        ``x_0' Q_x x_0`` term; ``nan`` where infeasible.
    first_input : ndarray of float, shape (m, nu)
        The optimal ``u_0``; rows of ``nan`` where infeasible.
    steps : int
        The horizon used.
    solve_time_s : float
        Wall time spent in setting up and solving all the QPs, in seconds.
    """

    feasible: np.ndarray
    cost: np.ndarray
    first_input: np.ndarray
    steps: int
    solve_time_s: float

    @property
    def fraction_feasible(self) -> float:
        """Fraction of the initial states that are stabilizable (``0.0`` for no states)."""
        return float(np.mean(self.feasible)) if self.feasible.size else 0.0


def optimal_costs(
    A: np.ndarray,
    B: np.ndarray,
    x0: np.ndarray,
    *,
    Q_x: np.ndarray,
    Q_u: np.ndarray,
    x_lb: np.ndarray,
    x_ub: np.ndarray,
    u_lb: np.ndarray,
    u_ub: np.ndarray,
    steps: int = 50,
    tol: float = 1e-7,
) -> OptimalCosts:
    """Optimal constrained cost of driving each initial state to the origin in ``steps`` steps.

    For each row of ``x0`` solves, over ``u_0..u_{steps-1}`` and ``x_1..x_steps``::

        minimize    sum_{k=0}^{steps-1} x_k' Q_x x_k + u_k' Q_u u_k
        subject to  x_{k+1} = A x_k + B u_k,
                    x_lb <= x_k <= x_ub   (k = 1..steps; x_0 is given and not constrained),
                    u_lb <= u_k <= u_ub,
                    x_steps = 0,

    with Clarabel. An infeasible QP means the state is not stabilizable within
    ``steps`` steps inside the state box.

    Parameters
    ----------
    A : ndarray, shape (nx, nx)
    B : ndarray, shape (nx, nu)
    x0 : ndarray, shape (m, nx) or (nx,)
        Initial states; a single state is treated as ``m = 1``.
    Q_x : ndarray, shape (nx, nx), keyword-only
        State weight, symmetric positive semidefinite.
    Q_u : ndarray, shape (nu, nu), keyword-only
        Input weight, symmetric positive definite.
    x_lb, x_ub : ndarray, shape (nx,), keyword-only
        State box (scalars broadcast; infinite entries mean no bound). Must contain the origin.
    u_lb, u_ub : ndarray, shape (nu,), keyword-only
        Input box.
    steps : int, keyword-only
        Horizon length.
    tol : float, keyword-only
        Clarabel's feasibility and duality-gap tolerances.

    Returns
    -------
    OptimalCosts

    Raises
    ------
    ImportError
        If ``clarabel`` or ``scipy`` is not installed.
    RuntimeError
        If Clarabel ends with a status other than solved or (almost) primal
        infeasible; the message names the state index and the status.
    """
    A, B, Q_x, Q_u = _plant(A, B, Q_x, Q_u)
    nx, nu = B.shape
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim == 1:
        x0 = x0[None, :]
    if x0.ndim != 2 or x0.shape[1] != nx:
        raise ValueError(f"x0 must have shape (m, {nx}), got {x0.shape}")
    x_lb, x_ub = _vector(x_lb, nx, "x_lb"), _vector(x_ub, nx, "x_ub")
    u_lb, u_ub = _vector(u_lb, nu, "u_lb"), _vector(u_ub, nu, "u_ub")
    if np.any(x_lb > 0) or np.any(x_ub < 0):
        raise ValueError("the state box must contain the origin (the terminal state is pinned to 0)")
    if np.any(u_lb > u_ub):
        raise ValueError("u_lb must be <= u_ub")

    start = time.perf_counter()
    qp = _build_horizon_qp(
        A, B, steps=steps, Q_x=Q_x, Q_u=Q_u, Q_N=None, x_lb=x_lb, x_ub=x_ub, u_lb=u_lb, u_ub=u_ub
    )
    m = x0.shape[0]
    feasible = np.zeros(m, dtype=bool)
    cost = np.full(m, np.nan)
    first_input = np.full((m, nu), np.nan)
    Z, inside = _unconstrained(qp, x0)
    solver = _ClarabelHorizonQP(qp, tol=tol) if not inside.all() else None
    for i in range(m):
        if inside[i]:  # the equality-constrained optimum keeps every bound: it is the QP's solution
            status, z = "Solved", Z[i]
        else:
            status, z = solver.solve(x0[i])
        if status in _ClarabelHorizonQP.SOLVED:
            U, X = qp.split(z)
            Xs = np.vstack([x0[i][None, :], X[:-1]])
            feasible[i] = True
            cost[i] = float(np.einsum("ki,ij,kj->", Xs, Q_x, Xs) + np.einsum("ki,ij,kj->", U, Q_u, U))
            first_input[i] = U[0]
        elif status not in _ClarabelHorizonQP.INFEASIBLE:
            raise RuntimeError(
                f"Clarabel could not decide the QP for initial state {i} ({x0[i].tolist()}): status {status}"
            )
    return OptimalCosts(
        feasible=feasible,
        cost=cost,
        first_input=first_input,
        steps=int(steps),
        solve_time_s=time.perf_counter() - start,
    )
