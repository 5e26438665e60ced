"""The decrease bounded at the vertices of the input's bounds (``nldpc.certificates.vertex``).

Sampled containment of ``V(F(x)) - V(x)`` and ``V(F(x))`` in the search's cell bounds with two
inputs, saturation and kinks inside the cells; each vertex's next state against the exact affine
function it stands for; the vertex bound tighter than the interval one; a wrong vertex rule caught;
nonlinear loops and many inputs left to the interval bound.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

import nldpc
from nldpc.certificates import closed_loop_model
from nldpc.certificates.bounds import LinBounds
from nldpc.certificates.networks import lyapunov_model
from nldpc.certificates.search import bound_cells
from nldpc.certificates.vertex import vertex_steps

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")

# An unstable 3-state plant with two inputs (a discretized chain), bounds active on the cells below.
A = np.array([[1.1, 0.2, 0.0], [0.0, 1.0, 0.3], [0.1, 0.0, 0.95]])
B = np.array([[0.5, 0.0], [0.1, 0.4], [0.0, 0.3]])


def _loop(seed: int = 0, sat: str = "clamp"):
    torch.manual_seed(seed)
    K = -np.linalg.lstsq(B, A - 0.5 * np.eye(3), rcond=None)[0]
    pol = nldpc.MLPPolicy(3, 2, 1, layers=2, width=12, saturation=sat, u_lower=[-1.0, -1.0], u_upper=[1.0, 1.0],
                          zero_at_origin=True, base_gains=K[None]).double().eval()
    plant = nldpc.LinearPlant(A, B).double()
    return plant, pol, closed_loop_model(plant, pol)


def _lyapunov(kind: str):
    torch.manual_seed(11)
    if kind == "quadratic":
        M = np.random.default_rng(3).normal(size=(3, 3))
        return nldpc.QuadraticLyapunov(3, P=M @ M.T + np.eye(3)).double().eval()
    return nldpc.ICNNLyapunov(3, layers=2, width=10, offset="tangent", eps=0.05).double().eval()


def _cells(count=300, seed=1, scale=1.5, width=0.8):
    g = torch.Generator().manual_seed(seed)
    c = (torch.rand(count, 3, generator=g, dtype=F64) * 2 - 1) * scale
    r = torch.rand(count, 3, generator=g, dtype=F64) * width / 2
    s = torch.rand(count, 300, 3, generator=g, dtype=F64) * 2 - 1
    s = torch.cat([s, torch.sign(s[:, :20])], 1)  # cell corners too: where the extremes of a quadratic lie
    return c, r, s


def _sampled(plant, pol, V, c, r, s):
    x = (c[:, None, :] + r[:, None, :] * s).reshape(-1, 3)
    with torch.no_grad():
        fx = plant.step(x, pol.first_action(x))
        vx, vf = V(x), V(fx)
    return (vf - vx).reshape(s.shape[:2]), vf.reshape(s.shape[:2])


@pytest.mark.parametrize("kind", ["quadratic", "icnn"])
@pytest.mark.parametrize("sat", ["clamp", "tanh"])
def test_cell_bounds_contain_sampled_decrease_and_next_value(kind, sat):
    plant, pol, cl = _loop(sat=sat)
    V = _lyapunov(kind)
    m = lyapunov_model(V)
    c, r, s = _cells()
    b = bound_cells(cl, m, c - r, c + r)
    d, vf = _sampled(plant, pol, V, c, r, s)
    assert torch.all(d.max(1).values <= b["dV_hi"] + 1e-10)
    assert torch.all(vf.max(1).values <= b["VF_hi"] + 1e-10)
    # The cells are a real test: saturation and kinks inside, and the decrease bound is not trivial.
    _, u, _ = cl.step(LinBounds.cells(c, r))
    ulo, uhi = u.concretize()
    assert bool(((ulo < -1) | (uhi > 1)).any()) if sat == "clamp" else True
    assert float((b["dV_hi"] < 0).double().mean()) > 0.1


def test_each_vertex_encloses_its_exact_affine_next_state():
    """``F_v`` encloses ``A x + B u_v(s)`` with ``u_v`` the exact upper / lower functions of ``u``'s bounds."""
    _, _, cl = _loop()
    c, r, s = _cells(count=50)
    xb = LinBounds.cells(c, r)
    _, u, _ = cl.step(xb)
    stacked = vertex_steps(cl, xb, u)
    M = c.shape[0]
    assert stacked.M == 4 * M
    steps = [LinBounds(stacked.C[:, :, v * M:(v + 1) * M], stacked.D[:, :, v * M:(v + 1) * M]) for v in range(4)]
    n = 3
    S = s[:, :40]  # (M, k, n)

    def affine(C, S):  # C (k, n + 1, M) at the points S (M, p, n) -> (M, p, k)
        return torch.einsum("jim,mpi->mpj", C[:, :n], S) + C[:, n].T[:, None, :]

    x = c[:, None, :] + r[:, None, :] * S
    for bits, fb in zip(itertools.product((False, True), repeat=2), steps, strict=True):
        take = torch.tensor(bits)[:, None, None]
        uv = affine(torch.where(take, u.C + u.D, u.C - u.D), S)
        y = x @ torch.as_tensor(A).T + uv @ torch.as_tensor(B).T
        lo, hi = fb.concretize()
        assert torch.all(y >= lo.T[:, None, :] - 1e-12) and torch.all(y <= hi.T[:, None, :] + 1e-12)
        assert float((hi - lo).max()) < 1e-9 + float((2 * r.max(1).values).max()) * 10  # affine, not an interval
        # No relaxation deviation left: only rounding slack in D.
        assert float(fb.D[:, :n].abs().max()) < 1e-12


@pytest.mark.parametrize("kind", ["quadratic", "icnn"])
def test_vertex_bound_is_tighter_than_the_interval_bound(kind, monkeypatch):
    plant, pol, cl = _loop()
    m = lyapunov_model(_lyapunov(kind))
    c, r, s = _cells(width=0.8)
    with_v = bound_cells(cl, m, c - r, c + r)
    monkeypatch.setattr(type(cl), "vertex_steps", lambda self, xb, u: None)
    without = bound_cells(cl, m, c - r, c + r)
    d, _ = _sampled(plant, pol, _lyapunov(kind), c, r, s)
    true = d.max(1).values
    assert torch.all(with_v["dV_hi"] <= without["dV_hi"])
    gap_with = (with_v["dV_hi"] - true).median()
    gap_without = (without["dV_hi"] - true).median()
    assert gap_with < 0.6 * gap_without  # measured: 0.21 (quadratic), 0.34 (ICNN)
    assert int((with_v["dV_hi"] < 0).sum()) > int((without["dV_hi"] < 0).sum())


def test_containment_catches_a_vertex_rule_that_skips_the_lower_bounds(monkeypatch):
    """A wrong rule (every input at its upper function) loses the maximum: the sampled test sees it."""
    plant, pol, cl = _loop()
    V = _lyapunov("quadratic")
    m = lyapunov_model(V)

    def upper_only(self, xb, u):
        up = LinBounds(u.C + u.D, torch.zeros_like(u.C))
        return xb.affine(self.A, W_rad=self.A_rad).add(up.affine(self.B, W_rad=self.B_rad))

    monkeypatch.setattr(type(cl), "vertex_steps", upper_only)
    c, r, s = _cells()
    b = bound_cells(cl, m, c - r, c + r)
    d, _ = _sampled(plant, pol, V, c, r, s)
    assert bool((d.max(1).values > b["dV_hi"] + 1e-10).any())


def test_no_vertex_bound_for_many_inputs_or_points(monkeypatch):
    _, _, cl = _loop()
    c, r, _ = _cells(count=5)
    xb = LinBounds.cells(c, r)
    _, u, _ = cl.step(xb)
    assert vertex_steps(cl, xb, u, max_inputs=1) is None
    calls = []
    monkeypatch.setattr(type(cl), "vertex_steps", lambda self, xb, u: calls.append(1))
    bound_cells(cl, lyapunov_model(_lyapunov("quadratic")), c, c, points=True)
    assert calls == []  # point enclosures are exact already


def test_a_nonlinear_loop_has_no_vertex_bound():
    """``V(step(x, u))`` is not convex in ``u`` for a nonlinear plant: the traced model offers none."""
    plant = nldpc.pvtol_nonlinear_plant().double()
    pol = nldpc.MLPPolicy(6, 2, 1, layers=1, width=4).double().eval()
    cl = closed_loop_model(plant, pol)
    assert not hasattr(cl, "vertex_steps")


def _synthetic(nu: int, seed: int = 4, rad: float = 0.0):
    """Cells in 3-D, input bounds with ``nu`` rows (random affine functions and deviations), a plant."""
    from types import SimpleNamespace

    g = torch.Generator().manual_seed(seed)
    M, n = 20, 3
    c = (2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * 2
    r = torch.rand(M, n, generator=g, dtype=F64) * 0.3 + 0.05
    xb = LinBounds.cells(c, r)
    u = LinBounds((2 * torch.rand(nu, n + 1, M, generator=g, dtype=F64) - 1),
                  torch.rand(nu, n + 1, M, generator=g, dtype=F64) * 0.2)
    An = torch.as_tensor(A)
    Bn = (2 * torch.rand(n, nu, generator=g, dtype=F64) - 1)
    cl = SimpleNamespace(A=An, B=Bn, A_rad=rad * An.abs() + rad if rad else None,
                         B_rad=rad * Bn.abs() + rad if rad else None)
    return cl, xb, u, c, r


def _vertex_values(cl, u, c, r, S, bits, A_, B_):
    """``A_ x + B_ u_v(s)`` at the points ``S (M, p, n)`` of every cell, ``(M, p, nx)``."""
    n = S.shape[-1]
    take = torch.tensor(bits)[:, None, None]
    C = torch.where(take, u.C + u.D, u.C - u.D)
    uv = torch.einsum("jim,mpi->mpj", C[:, :n], S) + C[:, n].T[:, None, :]
    x = c[:, None, :] + r[:, None, :] * S
    return x @ A_.T + uv @ B_.T


def _inside(fb: LinBounds, S, y, tol=1e-12):
    """Is ``y (M, p, k)`` within the band of ``fb`` at the points ``S``: centre +- (deviation over the cell)."""
    n = S.shape[-1]
    centre = torch.einsum("jim,mpi->mpj", fb.C[:, :n], S) + fb.C[:, n].T[:, None, :]
    dev = (fb.D[:, :n].abs().sum(1) + fb.D[:, n]).T[:, None, :]
    return bool(torch.all((y - centre).abs() <= dev + tol))


@pytest.mark.parametrize("nu", [1, 3])
def test_vertex_steps_enumerate_every_vertex_for_any_input_count(nu):
    # 2^nu vertices (2 nu agrees with it for nu = 1, 2 only: mutmut vertex_steps 3), each the exact
    # affine next state of its corner, ordered as documented; nu = max_inputs still gets the bound
    # (mutmut vertex_steps 1).
    cl, xb, u, c, r = _synthetic(nu)
    stacked = vertex_steps(cl, xb, u, max_inputs=nu)
    M = xb.M
    assert stacked is not None
    assert stacked.C.shape[2] == 2 ** nu * M
    assert vertex_steps(cl, xb, u, max_inputs=nu - 1) is None
    S = torch.rand(M, 30, 3, generator=torch.Generator().manual_seed(9), dtype=F64) * 2 - 1
    for v, bits in enumerate(itertools.product((False, True), repeat=nu)):
        fb = LinBounds(stacked.C[:, :, v * M:(v + 1) * M], stacked.D[:, :, v * M:(v + 1) * M])
        assert _inside(fb, S, _vertex_values(cl, u, c, r, S, bits, cl.A, cl.B))
        flipped = tuple(not b for b in bits)  # another vertex is not inside (the order is the documented one)
        assert not _inside(fb, S, _vertex_values(cl, u, c, r, S, flipped, cl.A, cl.B))


def test_vertex_steps_cover_every_plant_matrix_within_the_radii():
    # The plant's matrices are known up to A_rad, B_rad (a decimal plant's rounding, plant_rtol):
    # every vertex bound must hold for each A, B in those boxes, checked at their extreme points
    # (mutmut vertex_steps 63, 65, 72, 74 drop one radius).
    cl, xb, u, c, r = _synthetic(2, rad=1e-3)
    stacked = vertex_steps(cl, xb, u)
    M = xb.M
    g = torch.Generator().manual_seed(12)
    S = torch.rand(M, 30, 3, generator=g, dtype=F64) * 2 - 1
    for v, bits in enumerate(itertools.product((False, True), repeat=2)):
        fb = LinBounds(stacked.C[:, :, v * M:(v + 1) * M], stacked.D[:, :, v * M:(v + 1) * M])
        for which in ("A", "B", "both"):
            for _ in range(4):
                sa = torch.randint(0, 2, cl.A.shape, generator=g).to(F64) * 2 - 1
                sb = torch.randint(0, 2, cl.B.shape, generator=g).to(F64) * 2 - 1
                A_ = cl.A + (sa * cl.A_rad if which != "B" else 0.0)
                B_ = cl.B + (sb * cl.B_rad if which != "A" else 0.0)
                assert _inside(fb, S, _vertex_values(cl, u, c, r, S, bits, A_, B_)), (v, which)
