"""The decrease bounded at the vertices of the input's bounds: no relaxation deviation in ``V(F(x))``.

For a linear plant ``F(x) = A x + B u`` and a convex ``V``, ``V(A x + B u)`` is convex in ``u``.
The policy's bounds give, on a cell (``x = centre + radius * s``), affine lower and upper functions
``L_j(s) <= u_j(x) <= U_j(s)`` of every input. At each ``s`` the maximum of a convex function over the
box ``prod_j [L_j(s), U_j(s)]`` lies at one of its ``2^nu`` vertices, so

    V(F(x))  <=  max_v V(A x + B u_v(s)),      u_v(s) = (U_j(s) if v_j else L_j(s))_j,

and every ``F_v = A x + B u_v(s)`` is affine in ``s`` exactly: the bound of ``V(F_v(x)) - V(x)`` is that
of a quadratic form in ``s`` (for a quadratic ``V``, see :func:`~nldpc.certificates.bounds.quad_diff_upper`),
without the deviation term that propagating ``u``'s whole interval through ``V`` adds. On PVTOL's
cells of width 0.2 that term is two thirds of the bound's excess over the sampled maximum
(README, "The decrease at the input's vertices").

The plant's matrix uncertainty (``A_rad``, ``B_rad``) is covered for each vertex, which is enough: for
every fixed ``A, B`` in it the vertex argument holds, and each vertex bound holds for all of them.
Nonlinear (traced) plants are not convex in ``u`` in general and get no vertex bound.
"""

from __future__ import annotations

import itertools

import torch

from .bounds import LinBounds, gamma

__all__ = ["VERTEX_INPUTS", "vertex_steps", "repeat_cells"]

#: The largest input dimension bounded at its vertices (``2^nu`` next states per cell).
VERTEX_INPUTS = 4


def vertex_steps(cl, xb: LinBounds, u: LinBounds, *, max_inputs: int = VERTEX_INPUTS) -> LinBounds | None:
    """Bounds of ``F_v(x) = A x + B u_v(s)`` at the ``2^nu`` vertices ``v`` of ``u``'s bounds, stacked.

    Parameters
    ----------
    cl : ClosedLoopModel
        A linear closed loop (``A, B, A_rad, B_rad``).
    xb : LinBounds
        The cells, ``(nx, M)``.
    u : LinBounds
        Bounds of the applied input on them, ``(nu, M)``.
    max_inputs : int, keyword-only
        ``None`` when ``nu`` is larger (``2^nu`` bounds of ``V`` per cell would cost more than they gain).

    Returns
    -------
    LinBounds or None
        ``(nx, 2^nu M)``: columns ``v M .. (v + 1) M - 1`` are vertex ``v`` (input ``j`` at its upper
        function where bit ``nu - 1 - j`` of ``v`` is set) of the ``M`` cells. Each encloses the exact
        affine function ``A x + B u_v(s)`` for every ``A, B`` within the plant's radii.
    """
    if u.k > max_inputs:
        return None
    nv, M = 2 ** u.k, u.M
    take = torch.tensor(list(itertools.product((False, True), repeat=u.k)))[:, :, None, None]  # (nv, nu, 1, 1)
    C = torch.where(take, (u.C + u.D)[None], (u.C - u.D)[None])  # (nv, nu, n + 1, M)
    C = C.permute(1, 2, 0, 3).reshape(u.k, u.n + 1, nv * M)
    # fl(C +- D) is within one rounding (u |C| + u |D| per coefficient) of the exact sum; over the
    # cell, |s_i| <= 1, that is at most u * mass in all.
    slack = (gamma(2) * u.mass).repeat(1, nv)
    uv = LinBounds(C, torch.zeros_like(C))._pad(slack)
    ax = xb.affine(cl.A, W_rad=cl.A_rad)
    return repeat_cells(ax, nv).add(uv.affine(cl.B, W_rad=cl.B_rad))


def repeat_cells(b: LinBounds, times: int) -> LinBounds:
    """``b`` for ``times`` copies of its cells, stacked as :func:`vertex_steps` stacks the vertices."""
    return LinBounds(b.C.repeat(1, 1, times), b.D.repeat(1, 1, times))
