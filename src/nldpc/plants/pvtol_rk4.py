"""The nonlinear PVTOL's RK4 interval in a transposed layout, with a hand-written reverse pass.

The hover-deviation dynamics (:func:`nldpc.plants.pvtol._hover_deviation_dynamics`) is
``f(x, u) = [x, u, u s, u q, s, q] @ W`` with ``s = sin(theta)``, ``q = sin^2(theta / 2)``. A
training rollout differentiates 47 RK4 intervals of 4 substeps, 16 evaluations of ``f`` each,
on a batch of about a thousand states: every operation costs its dispatch and an autograd
node, not its arithmetic. Two things make the interval cheaper on real tensors:

* :func:`rk4_transposed` integrates in the ``(6, batch)`` layout, ``f`` as ``W' F`` with the
  features ``F`` stacked as rows (a row per state component, contiguous): the ``(6, 14) @ (14, batch)``
  product is about five times faster here than the formula's ``(batch, 14) @ (14, 6)``, and the
  interval 2.4 x (``benchmarks/plant_step.py``). The same function as the formula; the products
  sum in another order, so the values agree to rounding (float32: a few ulps), not bit for bit.
* :class:`HoverRK4` runs that forward pass without recording and computes the vector-Jacobian
  product of the whole interval by hand:

  - ``f``'s Jacobians are ``df/dx = Wx' + e_theta (cos(theta) a + sin(theta) / 2 b)'`` and
    ``df/du = Wu' + s Ws' + q Wq'``, with ``a = u Ws + w_s`` and ``b = u Wq + w_q`` constant over
    the interval (``u`` is held);
  - the RK4 stages are reversed in order (``k4`` to ``k1``), and the input's cotangent is summed
    over all stages before three matrix products.

:meth:`nldpc.plants.pvtol.HoverPVTOLPlant.step` runs them on plain 2-D tensors (training, the dev
pass, mining, evaluation: all the same values); a traced or symbolic call (the verifier's fx trace)
records the formula. ``tests/test_pvtol_rk4.py`` checks values and gradients against autograd
through the formula.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from .continuous import integrate

__all__ = ["HoverRK4", "rk4_transposed"]


def rk4_transposed(x: torch.Tensor, u: torch.Tensor, W: torch.Tensor, dt: float, substeps: int,
                   stages: list | None = None) -> torch.Tensor:
    """``x(t + dt)`` by ``substeps`` RK4 steps of ``f(x, u) = [x, u, u s, u q, s, q] @ W``, ``u`` held.

    Parameters
    ----------
    x : Tensor, shape (batch, 6)
    u : Tensor, shape (batch, 2)
    W : Tensor, shape (14, 6)
        The dynamics' matrix (``f.W``), any dtype (cast to ``x``'s).
    dt : float
    substeps : int
    stages : list, optional
        Appended with every stage's ``(theta, s, q)``, rows of shape (batch,), in stage order.

    Returns
    -------
    Tensor, shape (batch, 6)
        :func:`~nldpc.plants.continuous.integrate` itself, on the states and inputs transposed to the
        ``(6, batch)`` and ``(2, batch)`` layout with ``f`` written for it (equal to the formula's
        step to rounding).
    """
    WT = W.to(x).T.contiguous()  # (6, 14)

    def f(yT: torch.Tensor, vT: torch.Tensor) -> torch.Tensor:
        th = yT[2]
        s = torch.sin(th)
        half = torch.sin(0.5 * th)
        q = half * half
        if stages is not None:
            stages.append((th, s, q))
        return WT @ torch.cat([yT, vT, vT * s, vT * q, s[None], q[None]], 0)

    # integrate() only adds and scales its states elementwise: it runs unchanged on the transposed ones.
    xT = integrate(f, x.T.contiguous(), u.T.contiguous(), dt, substeps=substeps, method="rk4")
    return xT.T.contiguous()


class HoverRK4(torch.autograd.Function):
    """``x(t + dt)`` by ``substeps`` RK4 steps of the hover dynamics, ``u`` held; differentiable once.

    ``apply(x, u, f, dt, substeps)``: ``x`` (batch, 6), ``u`` (batch, 2), ``f`` the dynamics of
    :func:`~nldpc.plants.pvtol._hover_deviation_dynamics` (its ``f.W`` the (14, 6) matrix). Returns
    (batch, 6), computed by :func:`rk4_transposed`.
    """

    @staticmethod
    def forward(ctx, x, u, f, dt: float, substeps: int):  # noqa: D102 - see the class
        stages: list = []
        with torch.no_grad():
            x = rk4_transposed(x, u, f.W, dt, substeps, stages)
        thT = torch.stack([t for t, _, _ in stages])  # (4 x substeps stages, batch): one cos in the reverse pass
        sT = torch.stack([v for _, v, _ in stages])
        qT = torch.stack([v for _, _, v in stages])
        ctx.save_for_backward(u, f.W.to(x), thT, sT, qT)
        ctx.h = float(dt) / int(substeps)
        return x

    @staticmethod
    @once_differentiable
    def backward(ctx, g):  # noqa: D102 - see the class
        u, W, thT, sT, qT = ctx.saved_tensors
        h = ctx.h
        # Transposed, (6, batch): a row per state, so theta's is contiguous and W @ v^T is the fast
        # product (for (batch, 6) @ (6, 6) the kernel is about twice as slow here).
        Wx = W[:6].contiguous()
        uT = u.T
        aT = torch.addmm(W[12][:, None], W[8:10].T, uT)  # d f / d s per state, (6, batch)
        bT = torch.addmm(W[13][:, None], W[10:12].T, uT)  # d f / d q
        # d f / d theta at every stage: cos(theta) a + sin(theta) / 2 b, (stages, 6, batch)
        DT = torch.addcmul(torch.cos(thT)[:, None, :] * aT[None], (0.5 * sT)[:, None, :], bT[None])
        vs: list[torch.Tensor] = []  # every stage's cotangent: the input's gradient at the end

        def vjp(i: int, v: torch.Tensor) -> torch.Tensor:
            """``(v' df/dx)'`` at stage ``i``, ``v`` of shape (6, batch)."""
            vs.append(v)
            t = Wx @ v
            t[2] += (v * DT[i]).sum(0)
            return t

        gT = g.T.contiguous()
        for k in reversed(range(thT.shape[0] // 4)):
            i = 4 * k
            g6 = gT * (h / 6.0)
            g3 = g6 * 2.0
            t4 = vjp(i + 3, g6)
            t3 = vjp(i + 2, torch.add(g3, t4, alpha=h))
            t2 = vjp(i + 1, torch.add(g3, t3, alpha=0.5 * h))
            t1 = vjp(i, torch.add(g6, t2, alpha=0.5 * h))
            gT = gT + ((t4 + t3) + (t2 + t1))
        V = torch.stack(vs[::-1])  # (stages, 6, batch), in the order of th, s, q
        guT = W[6:8] @ V.sum(0)
        guT = torch.addmm(guT, W[8:10], (V * sT[:, None, :]).sum(0))
        guT = torch.addmm(guT, W[10:12], (V * qT[:, None, :]).sum(0))
        return gT.T, guT.T, None, None, None
