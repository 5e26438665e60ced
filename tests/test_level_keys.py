"""The S-procedure on cells across a level set: ``V(F(x)) - t V(x)`` bounds and the search's level keys.

A cell whose decrease fails only on its part above a level ``c`` is keyed by the largest level for
which ``V(F(x)) - V(x) <= S_M + lam V(x) <= S_M + lam c < -margin`` (search._level_bounds). Every such
bound must contain the sampled values, and every key must be a level below which the cell's states
decrease.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from nldpc.certificates import search as search_mod
from nldpc.certificates.bounds import LinBounds, quad_diff_upper
from nldpc.certificates.networks import QuadraticModel, closed_loop_model
from nldpc.certificates.search import bound_cells, search_level
from test_verifier_soundness import DI_A, DI_B, _cells, linear_policy, lqr, problem, residual_loop

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")


def _affine_cells(n=3, k=2, count=40, seed=0):
    """Random affine maps of random cells: ``(xb, yb, sampled x, sampled y)``."""
    g = torch.Generator().manual_seed(seed)
    c, r, pts = _cells(n=n, count=count, seed=seed)
    xb = LinBounds.cells(c, r)
    W = torch.randn(k, n, generator=g, dtype=F64)
    yb = xb.affine(W, torch.randn(k, generator=g, dtype=F64))
    return xb, yb, pts, pts @ W.T + (yb.C[:, -1, :].T - c @ W.T)[:, None, :]


def test_scaled_bounds_contain_the_scaled_values():
    xb, yb, _, ys = _affine_cells()
    t = torch.rand(xb.M, generator=torch.Generator().manual_seed(3), dtype=F64) * 5
    lo, hi = yb.scale(t).concretize()
    ylo, yhi = yb.concretize()
    assert torch.all(lo <= torch.minimum(t * ylo, t * yhi)) and torch.all(hi >= torch.maximum(t * ylo, t * yhi))
    v = t[:, None, None] * ys  # (M, S, k)
    assert torch.all(v.amin(1) >= lo.T - 1e-12) and torch.all(v.amax(1) <= hi.T + 1e-12)


@pytest.mark.parametrize("t", [0.0, 0.5, 1.0, 1.25, 4.0])
def test_quadratic_difference_with_a_factor_contains_sampled_values(t):
    n = 3
    xb, _, xs, _ = _affine_cells(n=n, k=n)
    g = torch.Generator().manual_seed(5)
    A = torch.randn(n, n, generator=g, dtype=F64) * 0.6
    yb = xb.affine(A)
    ys = xs @ A.T
    L = torch.randn(n, n, generator=g, dtype=F64)
    P = L @ L.T + 0.1 * torch.eye(n, dtype=F64)
    tt = torch.full((xb.M,), t, dtype=F64)
    bound = quad_diff_upper(P, xb, yb, tt)
    val = torch.einsum("msi,ij,msj->ms", ys, P, ys) - t * torch.einsum("msi,ij,msj->ms", xs, P, xs)
    assert torch.all(val.max(1).values <= bound + 1e-9)
    if t == 1.0:  # the factor's extra rounding slack only: the bound of t = None within a few ulps
        assert torch.allclose(bound, quad_diff_upper(P, xb, yb), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["quadratic", "icnn"])
def test_cell_excess_bounds_contain_sampled_values(kind):
    """``S_M`` of :func:`bound_cells` (at the input's vertices for this linear loop) bounds the sampled
    ``V(F(x)) - (1 + S_lam) V(x)`` on each cell, for every multiplier tried."""
    plant, pol, cl, V, m = residual_loop(kind)
    c, r, pts = _cells(seed=8)
    for margin in (None, 0.0):
        ev = bound_cells(cl, m, c - r, c + r, margin=margin)
        flat = pts.reshape(-1, 2)
        with torch.no_grad():
            vf = V(plant.step(flat, pol.first_action(flat))).reshape(pts.shape[:2])
            v = V(flat).reshape(pts.shape[:2])
        done = torch.isfinite(ev["S_M"])
        assert bool(done.any()) and ev["S_M"].shape == (c.shape[0], len(search_mod.LEVEL_STEPS))
        for k in range(ev["S_M"].shape[1]):
            lam = ev["S_lam"][:, k]
            sup = (vf - (1 + lam[:, None]) * v).max(1).values
            assert torch.all(sup[done[:, k]] <= ev["S_M"][done[:, k], k] + 1e-9)
        # only cells that do not decrease on the whole cell carry one
        assert torch.all(ev["dV_hi"][done.any(1)] >= -(margin or 0.0))
    # The plain bound (no vertices: a nonlinear loop's path), on a subset of the cells, any factors.
    xb = LinBounds.cells(c, r)
    _, _, fb = cl.step(xb)
    _, _, dhi, excess = m.pair_excess(xb, fb)
    rows = torch.arange(0, c.shape[0], 2)
    ts = torch.rand(3, rows.numel(), generator=torch.Generator().manual_seed(1), dtype=F64) * 3
    bound = excess(ts, rows)
    for k in range(3):
        sup = (vf[rows] - ts[k, :, None] * v[rows]).max(1).values
        assert torch.all(sup <= bound[k] + 1e-9)
    assert torch.equal(excess(torch.ones(1, c.shape[0], dtype=F64))[0] >= dhi - 1e-12,
                       torch.ones(c.shape[0], dtype=torch.bool))


def _saturated_lqr():
    """The double integrator under ``clamp(K x)`` with the LQR's own ``P``, box ``|x_i| <= 10``:
    ``(prob, pol, cl, Vm, P, lo, hi)``."""
    K, P = lqr()
    prob = problem(DI_A, DI_B, xbox=10.0)
    pol = linear_policy(DI_A, DI_B, K)
    cl = closed_loop_model(prob.plant, pol)
    P = torch.as_tensor(P, dtype=F64)
    lo, hi = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
    return prob, pol, cl, QuadraticModel.from_matrix(P), P, lo, hi


def _search_state(margin):
    prob, pol, cl, Vm, P, lo, hi = _saturated_lqr()
    S = search_mod._Search(cl, Vm, lo, hi, exempt=0.1, margin=margin, input_box=None, state_box=(lo, hi))
    return S, prob, copy.deepcopy(pol).double(), P


@pytest.mark.parametrize("margin", [0.0, 1e-3])
def test_a_level_key_is_a_level_below_which_the_cell_decreases(margin):
    """Cells keyed above their ``V_lo`` by the S-procedure: every sampled state of the cell with
    ``V(x) < key`` decreases by more than the margin, and some of those cells fail outside the level."""
    S, prob, pol, P = _search_state(margin)
    g = torch.Generator().manual_seed(11)
    c = (torch.rand(6000, 2, generator=g, dtype=F64) * 2 - 1) * 6
    w = torch.rand(6000, 2, generator=g, dtype=F64) * 0.8
    lo, hi = c - w, c + w
    ev = S.evaluate(lo, hi)
    key, _ = S.keys(lo, hi, ev)
    lifted = torch.isfinite(key) & (key > ev["V_lo"])
    assert int(lifted.sum()) >= 20
    s = torch.rand(int(lifted.sum()), 2000, 2, generator=g, dtype=F64)
    x = lo[lifted][:, None, :] + (hi - lo)[lifted][:, None, :] * s
    flat = x.reshape(-1, 2)
    with torch.no_grad():
        xn = prob.plant.double().step(flat, pol.first_action(flat))
    V = lambda z: torch.einsum("mi,ij,mj->m", z, P, z)  # noqa: E731
    v, d = V(flat).reshape(x.shape[:2]), (V(xn) - V(flat)).reshape(x.shape[:2])
    below = v < key[lifted][:, None]
    assert bool(below.any())
    assert torch.all(d[below] < -margin)
    assert bool((d[~below] >= -margin).any())  # the states above the level that the key lets fail
    assert len(S.level_cells) == 1 and S.level_cells[0][0].numel() == int(lifted.sum())


def test_level_keys_converge_with_fewer_cells_to_the_same_level():
    """The saturated LQR loop of the double integrator with its own ``P``: the level is set where
    ``{V = c}`` meets the states whose decrease vanishes. With the level keys the search converges
    to the same level with fewer cells; the claimed decrease holds on samples of the set."""
    prob, pol, cl, Vm, Pt, lo, hi = _saturated_lqr()
    kw = dict(exempt=0.1, margin=0.0, state_box=(lo, hi), time_limit=None, rtol=1e-4, probes=256)
    on = search_level(cl, Vm, lo, hi, **kw)
    off = search_level(cl, Vm, lo, hi, level_keys=False, **kw)
    assert on.status == off.status == "converged"
    assert on.cells < 0.8 * off.cells
    assert on.bound == pytest.approx(off.bound, rel=2e-4)
    assert any(c.kind == "decrease" for c in on.counterexamples)
    g = torch.Generator().manual_seed(2)
    x = (torch.rand(200_000, 2, generator=g, dtype=F64) * 2 - 1) * 10
    v = torch.einsum("mi,ij,mj->m", x, Pt, x)
    keep = (v <= on.bound) & (x.abs().amax(1) > 0.1)
    x, v = x[keep], v[keep]
    with torch.no_grad():
        xn = prob.plant.double().step(x, copy.deepcopy(pol).double().first_action(x))
    d = torch.einsum("mi,ij,mj->m", xn, Pt, xn) - v
    assert x.shape[0] > 1000
    assert torch.all(d <= on.worst_decrease + 1e-9) and on.worst_decrease < 0
    assert float(np.max(d.numpy())) < 0
