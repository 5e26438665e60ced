"""Closing the ball for a nonlinear plant: a mean-value matrix enclosure of the closed loop near 0.

On a box ``N = {|x|_inf <= rho}`` where the closed loop ``F(x) = f(x, pi(x))`` is continuously
differentiable (the policy's hidden units keep their sign or are smooth, its clamp stays
inactive, the plant's step has no kink or singularity on ``N x pi(N)``) and ``F(0) = 0`` is
proven exactly, the mean-value theorem gives ``F(x) = M_x x`` with ``M_x`` the average of the
Jacobian of ``F`` along the segment ``[0, x]``. Every such Jacobian lies in the interval matrix
``[J_x] + [J_u] [J_pi]`` (plant Jacobian enclosed over ``N x U`` with ``U`` enclosing ``pi(N)``,
:func:`~nldpc.certificates.jacobian.step_jacobian`; policy Jacobian enclosed over ``N``), and so
does ``M_x`` (an interval matrix is convex). From there the proof is the linear one
(:func:`~nldpc.certificates.local.close_with_matrix`): ``M' P M - P <= -mu I`` for every ``M``
of the enclosure makes ``x' P x`` decrease on ``N \\ {0}``, and branch and bound proves it on
the rest of ``S = {x' P x <= beta}``, which contains the main certificate's ball.
``rho`` starts at the ball's half-width and is halved until the enclosure is tight enough.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..lqr import discrete_lyapunov
from .bounds import ROUND, LinBounds, down, to_centre_radius, up
from .jacobian import NotDifferentiable, iadd, imm, imul, step_jacobian
from .local import LocalStability, _robust_decrease, close_own_with_matrix, close_with_matrix, own_decrease
from .networks import PolicyModel, UnsupportedModelError, _activate
from .relax import Clamp, LeakyReLU, ReLU, Tanh, TanhSaturation

__all__ = ["nonlinear_close_with_own_quadratic", "nonlinear_local_stability", "policy_jacobian"]

F64 = torch.float64


def _slopes(act, lo: torch.Tensor, hi: torch.Tensor, kinks: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Enclosure of ``act'`` over ``[lo, hi]`` (entrywise), where ``act`` is C^1 there; ``kinks``: a
    ReLU range reaching 0 gets every one-sided slope (``[a, 1]``) instead of a refusal."""
    pos, neg = lo >= 0, hi <= 0
    if isinstance(act, ReLU | LeakyReLU) and kinks:
        a = act.a if isinstance(act, LeakyReLU) else 0.0
        return (torch.where(lo > 0, torch.ones_like(lo), torch.full_like(lo, a)),
                torch.where(hi < 0, torch.full_like(lo, a), torch.ones_like(lo)))
    if isinstance(act, ReLU | LeakyReLU):
        if not bool((pos | neg).all()):
            raise NotDifferentiable("a hidden unit of the policy changes sign on the box (a ReLU kink)")
        a = act.a if isinstance(act, LeakyReLU) else 0.0
        g = torch.where(pos, torch.ones_like(lo), torch.full_like(lo, a))
        return g, g
    if isinstance(act, Tanh):
        return _tanh_slope(torch.maximum(lo.abs(), hi.abs()), torch.where(pos | neg, torch.minimum(lo.abs(), hi.abs()),
                                                                             torch.zeros_like(lo)))
    raise NotDifferentiable(f"the policy's activation {type(act).__name__} is not modelled for the closure")


def _tanh_slope(big: torch.Tensor, small: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``1 - tanh(t)^2`` for ``small <= |t| <= big``: in ``[1 - tanh(big)^2, 1 - tanh(small)^2]``."""
    tb, ts = torch.tanh(big), torch.tanh(small)
    tb_hi = up(tb + 8 * ROUND * tb).clamp(max=1.0)
    ts_lo = down(ts - 8 * ROUND * ts).clamp(min=0.0)
    return down(1.0 - up(tb_hi * tb_hi)).clamp(min=0.0), up(1.0 - down(ts_lo * ts_lo)).clamp(max=1.0)


def _half_widths(rho, n: int) -> torch.Tensor:
    """``rho`` (a float: the cube ``|x|_inf <= rho``; or ``(n,)`` half-widths of a box) as ``(n,)`` float64."""
    h = torch.as_tensor(rho, dtype=F64).reshape(-1)
    return h.expand(n).clone() if h.numel() == 1 else h


def policy_jacobian(pol: PolicyModel, rho, *, kinks: bool = False):
    """Enclosures over ``|x|_inf <= rho`` of ``d pi / dx`` (``(nu, nx)`` lo, hi) and of ``pi`` (``(nu,)`` lo, hi).

    ``rho`` may also be a ``(nx,)`` tensor of half-widths: the box ``|x_i| <= rho_i``. ``kinks``: ReLU
    units changing sign and a clamp reaching its bound get the interval of their one-sided slopes
    (a generalized Jacobian: ``pi'(x; d) = J d`` for some ``J`` in the enclosure, at every ``x`` and
    direction ``d``) instead of a refusal.

    Raises
    ------
    NotDifferentiable
        Where ``pi`` is not C^1 on the box (a ReLU unit or the clamp changing regime).
    """
    n = pol.nx
    xb = LinBounds.cells(torch.zeros(1, n, dtype=F64), _half_widths(rho, n)[None])
    z, Jl, Jh = xb, None, None
    last = len(pol.layers) - 1
    for i, (W, b) in enumerate(pol.layers):
        z = z.affine(W, b, b, W_rad=pol.first_rad if i == 0 else None)
        if i == 0:
            rad = pol.first_rad if pol.first_rad is not None else torch.zeros_like(W)
            Jl, Jh = down(W - rad), up(W + rad)
        else:
            Jl, Jh = imm(W, W, Jl, Jh)
        if i < last:
            lo, hi = z.concretize()
            gl, gh = _slopes(pol.act, lo[:, 0], hi[:, 0], kinks)
            Jl, Jh = imul(Jl, Jh, gl[:, None], gh[:, None])
            z = _activate(z, pol.act)
    if pol.K is not None:
        if pol.K_rad is None:
            Jl, Jh = iadd(Jl, Jh, pol.K, pol.K)
        else:  # base_tangent: K is an interval
            Jl, Jh = iadd(Jl, Jh, down(pol.K - pol.K_rad), up(pol.K + pol.K_rad))
    raw, u = pol.bounds(xb)
    rlo, rhi = (t[:, 0] for t in raw.concretize())
    sat = pol.saturation
    if isinstance(sat, Clamp):
        s_lo, s_hi = pol.sat_box
        inside = (rlo > s_lo) & (rhi < s_hi)
        if kinks and not bool(inside.all()):
            outside = (rhi < s_lo) | (rlo > s_hi)  # saturated on the whole box: slope 0
            gl, gh = inside.to(F64), (~outside).to(F64)
            Jl, Jh = imul(Jl, Jh, gl[:, None], gh[:, None])
        elif not bool(inside.all()):
            raise NotDifferentiable("the policy's clamp saturation is active on the box")
    elif isinstance(sat, TanhSaturation):
        s_lo, s_hi = (t.to(F64) for t in pol.sat_box)
        big = torch.maximum(up(rhi.clamp(min=0.0) / s_hi), up(rlo.clamp(max=0.0) / s_lo))
        small = torch.where(rlo > 0, down(rlo / s_hi), torch.where(rhi < 0, down(rhi / s_lo), torch.zeros_like(rlo)))
        gl, gh = _tanh_slope(big, small)
        Jl, Jh = imul(Jl, Jh, gl[:, None], gh[:, None])
    elif sat is not None:
        raise NotDifferentiable(f"the policy's saturation {type(sat).__name__} is not modelled for the closure")
    ulo, uhi = u.concretize()
    return Jl, Jh, ulo[:, 0], uhi[:, 0]


def closed_loop_jacobian_enclosure(cl, rho, *, with_inputs: bool = False, kinks: bool = False):
    """``(centre, radius)`` of ``[J_x] + [J_u][J_pi]`` over ``|x|_inf <= rho`` (see the module docstring).

    ``rho``: a float or ``(nx,)`` half-widths of a box. ``with_inputs``: also return the
    enclosure ``(lo, hi)`` of the applied input ``pi(x)`` over the box, ``(nu,)`` each. ``kinks``: the
    generalized Jacobian of a Lipschitz, piecewise-smooth loop (see :func:`policy_jacobian`).
    """
    Jpl, Jph, ulo, uhi = policy_jacobian(cl.policy, rho, kinks=kinks)
    r = _half_widths(rho, cl.nx)
    sj = step_jacobian(cl.traced, -r, r, ulo, uhi, kinks=kinks)
    Ml, Mh = iadd(sj.Jx_lo, sj.Jx_hi, *imm(sj.Ju_lo, sj.Ju_hi, Jpl, Jph))
    Mc, Mr = to_centre_radius(Ml, Mh)
    return (Mc, Mr, ulo, uhi) if with_inputs else (Mc, Mr)


def _refuse(reason: str, t0: float, kind: str = "jacobian") -> LocalStability:
    return LocalStability(False, reason, seconds=time.perf_counter() - t0, kind=kind)


def _origin_fixed(cl, t0: float, kind: str) -> LocalStability | None:
    """``None`` when ``pi(0) = 0`` is guaranteed and ``F(0) = 0`` is proven exactly, else the refusal."""
    pol = cl.policy
    if pol.offset is None and any(float(b.abs().max()) > 0 for _, b in pol.layers):
        return _refuse("pi(0) = 0 is not guaranteed: the policy has biases but no zero_at_origin", t0, kind)
    zx, zu = torch.zeros(cl.nx, dtype=F64), torch.zeros(pol.nu, dtype=F64)
    try:
        at0 = step_jacobian(cl.traced, zx, zx, zu, zu)
    except (NotDifferentiable, UnsupportedModelError) as exc:
        return _refuse(f"the plant's step at the origin: {exc}", t0, kind)
    if not bool(((at0.value_lo == 0) & (at0.value_hi == 0)).all()):
        return _refuse("F(0) = 0 is not proven exactly (an operating point with a round-off residual, or a step "
                       f"whose value at 0 is only enclosed in [{float(at0.value_lo.min()):.3g}, "
                       f"{float(at0.value_hi.max()):.3g}]): convergence to the origin itself is not claimed", t0,
                       kind)
    return None


def nonlinear_close_with_own_quadratic(cl, V, *, ball: float, time_limit: float | None = 30.0, seed: int = 0,
                                       halvings: int = 30, max_cells: int = 20_000_000) -> LocalStability:
    """Close the ball of a nonlinear loop with the certificate's own quadratic ``V(x) = x' P x``.

    As :func:`~nldpc.certificates.local.close_with_own_quadratic`, with the box ``N = {|x|_inf <= rho}``
    of the mean-value argument of :func:`nonlinear_local_stability`: ``F(0) = 0`` proven exactly and
    ``F(x) = M_x x`` on ``N`` with ``M_x`` in the enclosure of the closed loop's (generalized) Jacobian
    over ``N`` (for ``x`` in ``N`` the segment ``[0, x]`` lies in ``N``; the average of the directional
    derivatives along it lies in the convex interval matrix). ``M' P M - P <= -mu I`` is proven for
    every member and ``V``'s exact ``P``; the branch and bound over the ball ``B_r`` outside ``N``
    then proves ``V(F(x)) < V(x)``. ``rho`` starts at ``ball`` and is halved (at most ``halvings``
    times) until ``mu > 0``; at each ``rho`` the classical Jacobian is used, or where the loop has a
    kink on ``N`` the generalized one (ReLU units changing sign get the slopes ``[0, 1]``).

    Parameters
    ----------
    cl : NonlinearClosedLoopModel
    V : QuadraticModel
    ball : float, keyword-only
        Half-width ``r`` of the main certificate's ball.
    time_limit : float or None, keyword-only
        Seconds for the branch and bound on ``B_r \\ N``.
    max_cells : int, keyword-only
    """
    t0 = time.perf_counter()
    refused = _origin_fixed(cl, t0, "own_jacobian")
    if refused is not None:
        return refused
    rho, best, why = float(ball), None, "no box around the origin with a finite Jacobian enclosure"
    for _ in range(halvings + 1):
        try:
            Mc, Mr = closed_loop_jacobian_enclosure(cl, rho)
        except NotDifferentiable as exc:  # a kink on N: the generalized Jacobian (which contains the other)
            why = str(exc)
            try:
                Mc, Mr = closed_loop_jacobian_enclosure(cl, rho, kinks=True)
            except NotDifferentiable as exc2:  # undefined on N (sqrt reaching 0, overflow): a smaller box
                why = str(exc2)
                rho *= 0.5
                continue
        if bool(torch.isfinite(Mc).all() & torch.isfinite(Mr).all()):
            mu = own_decrease(Mc, Mr, V)
            if best is None or mu > best[0]:
                best = (mu, Mc, Mr, rho)
            if mu > 0:
                break
        rho *= 0.5
    if best is None:
        return _refuse(f"no box around the origin on which the closed loop's Jacobian is enclosed ({why})", t0,
                       "own_jacobian")
    _, Mc, Mr, rho = best  # mu <= 0 here is refused by close_own_with_matrix, with the tightest box found
    return close_own_with_matrix(cl, V, Mc, Mr, rho=rho, ball=ball, t0=t0, time_limit=time_limit, seed=seed,
                                 max_cells=max_cells, kind="own_jacobian")


def nonlinear_local_stability(cl, *, ball: float, time_limit: float | None = 30.0, rtol: float = 1e-3, seed: int = 0,
                              halvings: int = 30, max_cells: int = 20_000_000) -> LocalStability:
    """Prove that every trajectory entering ``{|x|_inf <= ball}`` converges to the origin (nonlinear loop).

    Parameters
    ----------
    cl : NonlinearClosedLoopModel
    ball : float
        Half-width ``r`` of the main certificate's ball ``B_r``.
    time_limit : float or None, keyword-only
        Seconds for the branch and bound on ``S \\ N``; ``None``: no wall-clock limit.
    halvings : int, keyword-only
        How often ``rho`` may be halved, starting from ``ball``.
    max_cells : int, keyword-only
        Cells of that branch and bound at most (a deterministic work limit).
    """
    t0 = time.perf_counter()
    refused = _origin_fixed(cl, t0, "jacobian")
    if refused is not None:
        return refused
    rho, why, enc = float(ball), "", None
    for _ in range(halvings + 1):
        try:
            Mc, Mr = closed_loop_jacobian_enclosure(cl, rho)
        except NotDifferentiable as exc:
            why = str(exc)
        else:
            enc = (Mc, Mr, rho)
            Mn = Mc.numpy()
            if not np.all(np.isfinite(Mn)):
                why = "the Jacobian enclosure is not finite"
            elif float(np.abs(np.linalg.eigvals(Mn)).max()) < 1:
                P = torch.as_tensor(discrete_lyapunov(Mn, np.eye(cl.nx)), dtype=F64)
                if _robust_decrease(Mc, Mr, P) > 0:
                    break
                why = "the Jacobian enclosure is too wide for a robust decrease (mu <= 0)"
            else:
                why = "the centre of the Jacobian enclosure is not Schur"
                if float(torch.linalg.norm(Mr)) < 1e-3 * float(torch.linalg.norm(Mc)):
                    break  # already tight: a smaller box only narrows it further (refused below)
        rho *= 0.5
    else:
        if enc is None:
            return _refuse(f"no box around the origin on which the closed loop is C^1 ({why})", t0)
        Mc, Mr, rho = enc  # report the tightest enclosure found, refused below
    return close_with_matrix(cl, Mc, Mr, rho=rho, ball=ball, t0=t0, time_limit=time_limit, rtol=rtol, seed=seed,
                             max_cells=max_cells, kind="jacobian")
