"""Closing the ball: local exponential stability of a piecewise-linear closed loop.

Near the origin a ReLU (or leaky-ReLU) policy with ``zero_at_origin`` and clamp saturation is
*exactly* linear on a box ``N = {|x|_inf <= rho}`` where no hidden unit changes sign and no
input saturates (checked with sound bounds). There ``F(x) = M x``; the exact ``M`` is enclosed
by interval matrix products. If every ``M`` in the enclosure satisfies ``M' P M - P <= -mu I``
(``mu > 0``, checked with explicit error bounds) for the ``P`` of the discrete Lyapunov
equation, then ``V_loc(x) = x' P x`` strictly decreases on ``N \\ {0}``. A branch-and-bound
run proves ``V_loc(F(x)) < V_loc(x)`` on ``S = {V_loc <= beta} \\ N`` as well, with ``beta`` at
least ``V_loc`` on the ball ``B_r`` of the main certificate. Then ``S`` is forward invariant,
every trajectory in it converges to the origin, and the origin is locally exponentially stable.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..lqr import discrete_lyapunov
from .bounds import ROUND, LinBounds, gamma, imatmul, up
from .eigen import lambda_max_upper
from .networks import ClosedLoopModel, QuadraticModel, _point
from .relax import Clamp, LeakyReLU, ReLU, relax
from .search import search_level

__all__ = ["LocalStability", "local_stability"]

F64 = torch.float64


@dataclass(frozen=True)
class LocalStability:
    """Outcome of :func:`local_stability`.

    Attributes
    ----------
    verified : bool
        ``S = {x' P x <= beta}`` is proven forward invariant with every trajectory converging to 0.
    reason : str
        Why not, when ``verified`` is false; a summary otherwise.
    rho : float
        Half-width of the box where the closed loop is exactly linear (0 if none found).
    M : list of list of float
        Centre of the enclosure of the local closed-loop matrix.
    M_radius : float
        Frobenius norm of its radius.
    spectral_radius : float
    P : list of list of float
        The local quadratic Lyapunov matrix.
    mu : float
        Proven decrease ``V_loc(Mx) - V_loc(x) <= -mu |x|^2`` on the linear box.
    beta : float
        Level of ``S``; ``S`` contains the main certificate's ball.
    seconds : float
    kind : str
        ``"linear"``: ``F`` is exactly linear on the box ``|x|_inf <= rho``; ``"jacobian"``: ``F`` is
        smooth there with ``F(0) = 0`` proven and its Jacobian enclosed (nonlinear plants).
    """

    verified: bool
    reason: str
    rho: float = 0.0
    M: tuple = ()
    M_radius: float = float("nan")
    spectral_radius: float = float("nan")
    P: tuple = ()
    mu: float = float("nan")
    beta: float = float("nan")
    seconds: float = 0.0
    kind: str = "linear"


def _linear_box(cl: ClosedLoopModel, rho: float) -> tuple[bool, list[torch.Tensor]]:
    """Whether the activation pattern is fixed and the saturation inactive on ``|x|_inf <= rho``."""
    pol = cl.policy
    n = cl.nx
    xb = LinBounds.cells(torch.zeros(1, n, dtype=F64), torch.full((1, n), rho, dtype=F64))
    z = xb
    masks = []
    for i, (W, b) in enumerate(pol.layers):
        z = z.affine(W, b, b, W_rad=pol.first_rad if i == 0 else None)
        if i < len(pol.layers) - 1:
            lo, hi = z.concretize()
            if not bool(((lo[:, 0] > 0) | (hi[:, 0] < 0)).all()):
                return False, []
            masks.append((lo[:, 0] > 0).to(F64))
            z = z.lines(*relax(pol.act, lo, hi))
    if pol.saturation is not None:
        raw, _ = pol.bounds(xb)
        lo, hi = raw.concretize()
        s_lo, s_hi = pol.sat_box
        if not bool(((lo[:, 0] > s_lo) & (hi[:, 0] < s_hi)).all()):
            return False, []
    return True, masks


def _closed_loop_matrix(cl: ClosedLoopModel, masks: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Enclosure ``(centre, radius)`` of ``A + B (W_L D ... D W_1 + K)`` for the fixed pattern."""
    pol = cl.policy
    neg = pol.act.a if isinstance(pol.act, LeakyReLU) else 0.0
    W0, _ = pol.layers[0]
    Jc, Jr = W0, pol.first_rad if pol.first_rad is not None else torch.zeros_like(W0)
    for (W, _), m in zip(pol.layers[1:], masks, strict=True):
        slope = torch.where(m > 0, torch.ones_like(m), torch.full_like(m, neg))
        Jc, Jr = Jc * slope[:, None], up(Jr * slope[:, None])
        Jc, Jr = imatmul(W, torch.zeros_like(W), Jc, Jr)
    if pol.K is not None:
        Jc, Jr = Jc + pol.K, up(Jr + gamma(2) * (Jc.abs() + pol.K.abs()))
    Mc, Mr = imatmul(cl.B, cl.B_rad, Jc, Jr)
    Mc, Mr = cl.A + Mc, up(Mr + cl.A_rad + gamma(2) * (cl.A.abs() + Mc.abs()))
    return Mc, Mr


def _robust_decrease(Mc: torch.Tensor, Mr: torch.Tensor, P: torch.Tensor) -> float:
    """A lower bound on ``mu`` with ``M' P M - P <= -mu I`` for every ``M`` in the enclosure.

    ``M = Mc + D`` with ``|D| <= Mr`` entrywise and ``S = Mc' P Mc - P`` give
    ``x' (M' P M - P) x = x' S x + w(x)``; three sound bounds, the best one is used:

    * norms: ``w <= (2 |P|_F |Mc|_F e + |P|_F e^2) |x|^2``, ``e = |Mr|_F``, plus ``lambda_max(S)``;
    * entrywise: ``w <= |x|' N |x|`` with the non-negative symmetric
      ``N = Mr' G + G' Mr + Mr' |P| Mr``, ``G >= |P Mc|``, and ``|x|' N |x| <= lambda_max(N) |x|^2 <=
      max_i (N v)_i / v_i |x|^2`` for any ``v > 0`` (Collatz-Wielandt), plus ``lambda_max(S)``;
    * signs (``n <= 10``): with ``|x| = D_s x`` for the sign pattern ``s`` of ``x``,
      ``x' S x + |x|' N |x| = x' (S + D_s N D_s) x <= lambda_max(S + D_s N D_s) |x|^2``, the largest
      over the ``2^(n-1)`` patterns (``s`` and ``-s`` give the same matrix).

    Every float step carries an a-priori rounding bound; the largest eigenvalues are proven
    (:func:`~nldpc.certificates.eigen.lambda_max_upper`), not taken from the eigensolver.
    """
    n = P.shape[0]
    S = Mc.T @ P @ Mc - P
    S = 0.5 * (S + S.T)
    s_err = float(gamma(2 * n + 4) * torch.linalg.norm(Mc.abs().T @ P.abs() @ Mc.abs() + P.abs()))
    lam_up = float(lambda_max_upper(S)) + s_err
    e = float(torch.linalg.norm(Mr))
    pn, mn = float(torch.linalg.norm(P)), float(torch.linalg.norm(Mc))
    worst = lam_up + 2 * pn * mn * e + pn * e * e
    N = _perturbation_matrix(Mc, Mr, P)
    if N is not None:
        worst = min(worst, lam_up + _perron_upper(N))
        if n <= 10:
            signs = torch.tensor(list(itertools.product([1.0, -1.0], repeat=n - 1)), dtype=F64).reshape(
                2 ** (n - 1), n - 1)
            signs = torch.cat([torch.ones(signs.shape[0], 1, dtype=F64), signs], 1)
            T = S + signs[:, :, None] * N * signs[:, None, :]  # (2^(n-1), n, n)
            t_err = s_err + float(gamma(2) * torch.linalg.norm(S.abs() + N))  # S's error, T's one rounding
            worst = min(worst, float(lambda_max_upper(T).max()) + t_err)
    worst = float(up(torch.tensor(worst, dtype=F64)))
    return -worst - 1e-9 * abs(worst)


def _inverse_diagonal_upper(P: torch.Tensor) -> torch.Tensor:
    """Rigorous upper bounds of ``(P^-1)_ii`` for a symmetric positive-definite ``P``.

    With ``X`` the computed inverse and ``E = I - P X`` (its rounding bounded a priori),
    ``P^-1 = X (I - E)^-1``, so ``|P^-1 - X|_2 <= |X|_F |E|_F / (1 - |E|_F)``.
    """
    n = P.shape[0]
    X = torch.linalg.inv(P)
    X = 0.5 * (X + X.T)
    E = torch.eye(n, dtype=F64) - P @ X
    e = float(up(torch.linalg.norm(E) + gamma(n + 2) * torch.linalg.norm(P.abs() @ X.abs()) + ROUND))
    if not e < 0.5:
        raise ValueError("P is too ill-conditioned for a rigorous inverse bound")
    delta = float(up(torch.tensor(float(torch.linalg.norm(X)) * e / (1 - e) * (1 + 8 * ROUND), dtype=F64)))
    return up(torch.diagonal(X) + delta)


def _perturbation_matrix(Mc: torch.Tensor, Mr: torch.Tensor, P: torch.Tensor) -> torch.Tensor | None:
    """An entrywise upper bound of ``Mr' G + G' Mr + Mr' |P| Mr``, ``G = |P Mc|``.

    Symmetric; ``None`` where it is not finite."""
    n = P.shape[0]
    R, Pa = Mr.abs(), P.abs()
    G = up((P @ Mc).abs() + gamma(n + 2) * (Pa @ Mc.abs()))
    N = up((R.T @ G + G.T @ R + R.T @ Pa @ R) * (1 + gamma(2 * n + 4)))
    N = torch.maximum(N, N.T)  # still an entrywise upper bound of the symmetric exact matrix
    return N if bool(torch.isfinite(N).all()) else None


def _perron_upper(N: torch.Tensor) -> float:
    """``lambda_max(N) <= max_i (N v)_i / v_i`` for a non-negative symmetric ``N`` and any ``v > 0``."""
    n = N.shape[0]
    if float(N.max()) == 0.0:
        return 0.0
    v = torch.linalg.eigh(N).eigenvectors[:, -1].abs()
    v = v + 1e-6 * float(v.max())  # strictly positive
    Nv = up((N @ v) * (1 + gamma(n + 2)))
    return float(up((Nv / v).max() * (1 + 4 * ROUND)))


def local_stability(cl: ClosedLoopModel, *, ball: float, time_limit: float | None = 30.0, rtol: float = 1e-3,
                    seed: int = 0, max_cells: int = 20_000_000) -> LocalStability:
    """Prove that every trajectory entering ``{|x|_inf <= ball}`` converges to the origin.

    Parameters
    ----------
    cl : ClosedLoopModel
    ball : float
        Half-width ``r`` of the main certificate's ball ``B_r``.
    time_limit : float or None, keyword-only
        Seconds for the branch and bound on ``S \\ N`` (``None``: no wall-clock limit).
    max_cells : int, keyword-only
        Cells that branch and bound may bound.
    """
    t0 = time.perf_counter()
    pol = cl.policy
    if not isinstance(pol.act, ReLU | LeakyReLU) or not (pol.saturation is None or isinstance(pol.saturation, Clamp)):
        return LocalStability(False, "the closed loop is not piecewise linear (needs relu/leaky_relu hidden units "
                              "and clamp or no saturation)", seconds=time.perf_counter() - t0)
    if pol.offset is None and any(float(b.abs().max()) > 0 for _, b in pol.layers):
        return LocalStability(False, "pi(0) = 0 is not guaranteed: the policy has biases but no zero_at_origin",
                              seconds=time.perf_counter() - t0)
    rho = float(ball)
    for _ in range(60):
        ok, masks = _linear_box(cl, rho)
        if ok:
            break
        rho *= 0.5
    else:
        return LocalStability(False, "no box around the origin with a fixed activation pattern (a unit is exactly "
                              "at its kink at x = 0?)", seconds=time.perf_counter() - t0)
    Mc, Mr = _closed_loop_matrix(cl, masks)
    return close_with_matrix(cl, Mc, Mr, rho=rho, ball=ball, t0=t0, time_limit=time_limit, rtol=rtol, seed=seed,
                             max_cells=max_cells)


def close_with_matrix(cl, Mc: torch.Tensor, Mr: torch.Tensor, *, rho: float, ball: float, t0: float,
                      time_limit: float | None, rtol: float, seed: int, max_cells: int = 20_000_000,
                      kind: str = "linear") -> LocalStability:
    """The rest of the closure, given an enclosure ``Mc +- Mr`` of every matrix ``M`` with
    ``F(x) = M x`` on ``N = {|x|_inf <= rho}`` (the exact matrix of a piecewise-linear loop, or
    a mean-value matrix of the Jacobian enclosure of a smooth one, ``kind = "jacobian"``).
    ``time_limit`` (seconds, ``None``: no clock) and ``max_cells`` bound the search on ``S \\ N``."""
    Mn = Mc.numpy()
    srad = float(np.abs(np.linalg.eigvals(Mn)).max())
    base = {"rho": rho, "M": tuple(map(tuple, Mn.tolist())), "M_radius": float(torch.linalg.norm(Mr)),
            "spectral_radius": srad, "kind": kind}
    if srad >= 1:
        return LocalStability(False, f"the local closed-loop matrix is not Schur (spectral radius {srad:.6g})",
                              seconds=time.perf_counter() - t0, **base)
    P = torch.as_tensor(discrete_lyapunov(Mn, np.eye(Mn.shape[0])), dtype=F64)
    mu = _robust_decrease(Mc, Mr, P)
    base.update(P=tuple(map(tuple, P.tolist())), mu=mu)
    if not mu > 0:
        return LocalStability(False, "the local decrease could not be proven robustly (mu <= 0)",
                              seconds=time.perf_counter() - t0, **base)
    Vloc = QuadraticModel.from_matrix(P)
    n = cl.nx
    corners = torch.tensor(np.array(np.meshgrid(*[[-ball, ball]] * n, indexing="ij")).reshape(n, -1).T, dtype=F64)
    _, vhi = Vloc.bounds(_point(corners)).concretize()
    beta = float(up(vhi.max() * (1 + 1e-9)))
    base["beta"] = beta
    # S lies in the box |x_i| <= sqrt(beta (P^-1)_ii) (proven bounds, not numpy's inverse); the search
    # gets 2 % more, so that it can prove V_loc > beta on the box's faces (S touches the proven box).
    try:
        half_t = up(torch.sqrt(up(beta * _inverse_diagonal_upper(P))) * 1.02)
    except ValueError as exc:
        return LocalStability(False, f"the box around S = {{V_loc <= beta}} is not proven: {exc}",
                              seconds=time.perf_counter() - t0, **base)
    half = half_t.numpy()
    if np.all(half <= rho):
        return LocalStability(True, "S lies inside the box |x|_inf <= rho", seconds=time.perf_counter() - t0, **base)
    lo = torch.as_tensor(-half, dtype=F64)
    res = search_level(cl, Vloc, lo, -lo, exempt=rho, margin=0.0, target=beta, rtol=rtol,
                       time_limit=time_limit, max_cells=max_cells, check_inner=False, seed=seed)
    if res.status == "target_verified":
        return LocalStability(True, f"V_loc decreases on S outside the box |x|_inf <= rho ({res.cells} cells)",
                              seconds=time.perf_counter() - t0, **base)
    why = {"target_refuted": "V_loc does not decrease on all of S (counterexample found)",
           "time_limit": "time limit reached before S was covered",
           "cell_limit": "cell limit reached before S was covered"}.get(res.status, res.status)
    return LocalStability(False, why, seconds=time.perf_counter() - t0, **base)
