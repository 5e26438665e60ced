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

When the main certificate's ``V`` is itself quadratic, :func:`close_with_own_quadratic` tries first
to close the ball with that ``V``: ``M' P M - P <= -mu I`` for ``V``'s ``P`` on ``N``, and a branch
and bound over the ball ``B_r`` itself (not an ellipsoid around it) proves the strict decrease on
``B_r \\ N``; with the main certificate ``V`` then decreases on all of ``Omega_c`` minus the origin.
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
from .networks import ClosedLoopModel, QuadraticModel, vertex_upper
from .relax import Clamp, LeakyReLU, ReLU, relax
from .search import search_level

__all__ = ["LocalStability", "local_stability", "close_with_own_quadratic", "close_own_with_matrix", "own_decrease"]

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
        smooth there with ``F(0) = 0`` proven and its Jacobian enclosed (nonlinear plants); ``"own"``:
        the main certificate's quadratic ``V`` itself decreases on the ball minus the origin
        (:func:`close_with_own_quadratic`; ``P`` is ``V``'s, ``beta`` its maximum on the ball);
        ``"own_jacobian"``: the same for a nonlinear loop, with the Jacobian enclosure of ``"jacobian"``
        on the box (:func:`~nldpc.certificates.local_nonlinear.nonlinear_close_with_own_quadratic`).
    counterexample : tuple of float
        A state of the ball where the decrease fails (confirmed with rigorous point enclosures),
        when that is why the ball was not closed; else empty.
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
    counterexample: tuple = ()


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
        Kr = 0.0 if pol.K_rad is None else pol.K_rad  # (base_tangent: K is an interval)
        Jc, Jr = Jc + pol.K, up(Jr + Kr + gamma(2) * (Jc.abs() + pol.K.abs()))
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


def _pwl_check(cl: ClosedLoopModel) -> str | None:
    """Why the closed loop is not piecewise linear with ``pi(0) = 0`` guaranteed, or ``None``."""
    pol = cl.policy
    if not isinstance(pol.act, ReLU | LeakyReLU) or not (pol.saturation is None or isinstance(pol.saturation, Clamp)):
        return ("the closed loop is not piecewise linear (needs relu/leaky_relu hidden units and clamp or no "
                "saturation)")
    if pol.offset is None and any(float(b.abs().max()) > 0 for _, b in pol.layers):
        return "pi(0) = 0 is not guaranteed: the policy has biases but no zero_at_origin"
    return None


def _linear_piece(cl: ClosedLoopModel, ball: float) -> tuple[float, list[torch.Tensor]] | None:
    """The largest ``rho = ball / 2^k`` whose box ``|x|_inf <= rho`` has a fixed activation pattern
    and no saturated input, with that pattern; ``None`` when none down to ``ball / 2^59``."""
    rho = float(ball)
    for _ in range(60):
        ok, masks = _linear_box(cl, rho)
        if ok:
            return rho, masks
        rho *= 0.5
    return None


def _ball_upper(V, ball: float, n: int) -> float:
    """Slightly above ``max V`` on ``|x|_inf <= ball`` (``V`` convex: the maximum is at a vertex)."""
    r = torch.full((n,), float(ball), dtype=F64)
    return float(up(torch.tensor(vertex_upper(V, -r, r) * (1 + 1e-9), dtype=F64)))


_NO_PIECE = "no box around the origin with a fixed activation pattern (a unit is exactly at its kink at x = 0?)"


def _piece_matrix(cl: ClosedLoopModel, ball: float) -> tuple[float, torch.Tensor, torch.Tensor] | str:
    """``(rho, Mc, Mr)``: the linear box of :func:`_linear_piece` and the enclosure of its matrix, or
    the reason (a string) why the loop has none."""
    why = _pwl_check(cl)
    if why is not None:
        return why
    piece = _linear_piece(cl, ball)
    if piece is None:
        return _NO_PIECE
    rho, masks = piece
    return (rho, *_closed_loop_matrix(cl, masks))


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
    piece = _piece_matrix(cl, ball)
    if isinstance(piece, str):
        return LocalStability(False, piece, seconds=time.perf_counter() - t0)
    rho, Mc, Mr = piece
    return close_with_matrix(cl, Mc, Mr, rho=rho, ball=ball, t0=t0, time_limit=time_limit, rtol=rtol, seed=seed,
                             max_cells=max_cells)


def close_with_own_quadratic(cl: ClosedLoopModel, V: QuadraticModel, *, ball: float,
                             time_limit: float | None = 30.0, seed: int = 0,
                             max_cells: int = 20_000_000) -> LocalStability:
    """Close the ball with the certificate's own quadratic ``V(x) = x' P x``: prove that ``V``
    decreases strictly on all of ``B_r \\ {0}``, ``B_r = {|x|_inf <= ball}``.

    On the linear box ``N = {|x|_inf <= rho}`` (:func:`local_stability`'s) ``F(x) = M x`` with ``M``
    in an interval enclosure, and ``M' P M - P <= -mu I`` is proven for every such ``M`` and the
    exact ``P`` of the stored weights (``V``'s float ``P`` is within ``V.err`` of it in spectral norm,
    which costs ``err (1 + |M|^2)`` of ``mu``); on ``B_r \\ N`` a branch and bound whose search box
    is ``B_r`` itself and whose faces cap nothing proves ``sup (V(F(x)) - V(x)) < 0`` cell by cell.

    This is a closure **of a main certificate for the same V** (not a certificate of its own): with
    conditions (a)-(d) for ``Omega_c = {V <= c}`` (decrease on ``Omega_c`` outside ``B_r``, ``F(B_r)``
    inside ``Omega_c``) ``V`` then strictly decreases on ``Omega_c \\ {0}``, which is compact and
    forward invariant, and ``V`` and ``F`` are continuous, so every trajectory from ``Omega_c`` (and
    every one entering ``B_r``) converges to the origin; ``V`` positive definite makes it stable.

    Parameters
    ----------
    cl : ClosedLoopModel
    V : QuadraticModel
        The main certificate's ``V``.
    ball : float, keyword-only
        Half-width ``r`` of the main certificate's ball.
    time_limit : float or None, keyword-only
        Seconds for the branch and bound on ``B_r \\ N`` (``None``: only ``max_cells``).
    max_cells : int, keyword-only

    Returns
    -------
    LocalStability
        ``kind = "own"``, ``P`` = ``V``'s, ``beta`` = ``max V`` on ``B_r`` (an upper bound).
    """
    t0 = time.perf_counter()
    piece = _piece_matrix(cl, ball)
    if isinstance(piece, str):
        return LocalStability(False, piece, seconds=time.perf_counter() - t0, kind="own")
    rho, Mc, Mr = piece
    return close_own_with_matrix(cl, V, Mc, Mr, rho=rho, ball=ball, t0=t0, time_limit=time_limit, seed=seed,
                                 max_cells=max_cells)


def own_decrease(Mc: torch.Tensor, Mr: torch.Tensor, V: QuadraticModel) -> float:
    """A lower bound on ``mu`` with ``M' P M - P <= -mu I`` for every ``M`` in ``Mc +- Mr`` and the
    exact ``P`` of ``V``'s stored weights (``V.P`` is within ``V.err`` of it in spectral norm)."""
    # |M|_2 <= |Mc|_F + |Mr|_F for every M in the enclosure (the factor covers the norms' rounding);
    # x' (M' E M - E) x <= err (|M|_2^2 + 1) |x|^2 for the exact P = V.P + E, |E|_2 <= V.err.
    mnorm = (float(torch.linalg.norm(Mc)) + float(torch.linalg.norm(Mr))) * (1 + 1e-10)
    mu = _robust_decrease(Mc, Mr, V.P.to(F64)) - V.err * (1.0 + mnorm * mnorm) * (1 + 1e-10)
    return mu - 1e-12 * abs(mu)  # the subtraction's rounding


def close_own_with_matrix(cl, V: QuadraticModel, Mc: torch.Tensor, Mr: torch.Tensor, *, rho: float, ball: float,
                          t0: float, time_limit: float | None, seed: int, max_cells: int = 20_000_000,
                          kind: str = "own") -> LocalStability:
    """The rest of :func:`close_with_own_quadratic`, given an enclosure ``Mc +- Mr`` of every matrix
    ``M`` with ``F(x) = M x`` on ``N = {|x|_inf <= rho}`` (the exact matrix of a piecewise-linear
    loop, or a mean-value matrix of a nonlinear loop's Jacobian enclosure, ``kind = "own_jacobian"``)."""
    Mn = Mc.numpy()
    P = V.P.to(F64)
    n = cl.nx
    beta = _ball_upper(V, ball, n)
    base = {"rho": rho, "M": tuple(map(tuple, Mn.tolist())), "M_radius": float(torch.linalg.norm(Mr)),
            "spectral_radius": float(np.abs(np.linalg.eigvals(Mn)).max()), "kind": kind,
            "P": tuple(map(tuple, P.tolist())), "beta": beta}
    mu = own_decrease(Mc, Mr, V)
    base["mu"] = mu
    if not mu > 0:
        return LocalStability(False, f"V's own P: M' P M - P <= -mu I could not be proven on the box "
                              f"|x|_inf <= {rho:.6g} (mu = {mu:.6g} <= 0)", seconds=time.perf_counter() - t0, **base)
    if rho >= ball:
        return LocalStability(True, "F(x) = M x on the whole ball and V's P decreases for every such M",
                              seconds=time.perf_counter() - t0, **base)
    lo = torch.full((n,), -float(ball), dtype=F64)
    # target above max V on B_r: every cell outside N must be proven decreasing (faces cap nothing).
    res = search_level(cl, V, lo, -lo, exempt=rho, margin=0.0, target=2.0 * beta + 1.0, rtol=1e-3,
                       time_limit=time_limit, max_cells=max_cells, check_inner=False, seed=seed, faces=False)
    if res.status == "target_verified":
        return LocalStability(True, f"V itself decreases strictly on the ball outside |x|_inf <= {rho:.6g} "
                              f"({res.cells} cells) and on that box by M' P M - P <= -{mu:.6g} I",
                              seconds=time.perf_counter() - t0, **base)
    if res.status == "target_refuted" and res.counterexamples:
        c = res.counterexamples[0]
        base["counterexample"] = c.x
        why = f"V does not decrease everywhere on the ball: {c.message} at x = {list(c.x)}"
    else:
        why = {"time_limit": "time limit reached before the ball was covered",
               "cell_limit": "cell limit reached before the ball was covered"}.get(res.status, res.status)
    return LocalStability(False, f"with V itself: {why}", seconds=time.perf_counter() - t0, **base)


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
    beta = _ball_upper(Vloc, ball, n)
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
