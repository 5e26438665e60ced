"""Soundness of the formal verifier: bounds contain the truth, analytic levels, refutations, sampling.

The sampling tests check the verifier; they are not proofs. Networks are small so the file
runs in well under a minute.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import conftest
import nldpc
from nldpc.certificates import UnsupportedModelError, verify_level, verify_region
from nldpc.certificates.bounds import LinBounds
from nldpc.certificates.networks import QuadraticModel, closed_loop_model, lyapunov_model
from nldpc.certificates.relax import Clamp, LeakyReLU, ReLU, SmoothReLU, Tanh, TanhSaturation, relax, square_lines

F64 = torch.float64


DI_A, DI_B = np.array(conftest.DI_A), np.array(conftest.DI_B)
pytestmark = pytest.mark.usefixtures("one_thread")


def problem(A, B, *, xbox=10.0, ubox=1.0) -> nldpc.ControlProblem:
    A, B = np.atleast_2d(A), np.asarray(B, float).reshape(np.atleast_2d(A).shape[0], -1)
    nx, nu = B.shape
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=1.0, Q_u=1.0,
        state_set=nldpc.Box.symmetric(xbox, nx), input_set=nldpc.Box.symmetric(ubox, nu),
        initial_states=nldpc.UniformStates(torch.full((nx,), -1.0), torch.full((nx,), 1.0)))


def linear_policy(A, B, K, *, saturation="clamp", ubox=1.0, layers=1, width=4, residual=0.0, seed=0, act="relu"):
    """A policy ``sat(K x + residual * net(x))`` (``residual = 0``: exactly ``sat(K x)``)."""
    torch.manual_seed(seed)
    nx, nu = np.asarray(B).reshape(len(A), -1).shape
    gains = None if K is None else np.asarray(K, float).reshape(1, nu, nx)
    pol = nldpc.MLPPolicy(nx, nu, 1, layers=layers, width=width, activation_name=act, saturation=saturation,
                          u_lower=[-ubox] * nu, u_upper=[ubox] * nu, zero_at_origin=True, base_gains=gains)
    with torch.no_grad():
        pol.net[-1].weight.mul_(residual)
        pol.net[-1].bias.mul_(residual)
    return pol.eval()


def lqr(A=DI_A, B=DI_B):
    return nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))


# ----------------------------------------------------------------------------- relaxations

FUNCTIONS = [
    ("relu", ReLU(), lambda z: np.maximum(z, 0)),
    ("leaky", LeakyReLU(0.05), lambda z: np.where(z >= 0, z, 0.05 * z)),
    ("rehu", SmoothReLU(0.3), lambda z: np.where(z >= 0.3, z - 0.15, np.clip(z, 0, 0.3) ** 2 / 0.6)),
    ("tanh", Tanh(), np.tanh),
    ("clamp", Clamp(torch.tensor([-1.0]), torch.tensor([2.0])), lambda z: np.clip(z, -1, 2)),
    ("tanhsat", TanhSaturation(torch.tensor([-1.0]), torch.tensor([2.0])),
     lambda z: np.where(z >= 0, 2 * np.tanh(z / 2), -np.tanh(-z))),
]


@pytest.mark.parametrize(("name", "fn", "ref"), FUNCTIONS, ids=[f[0] for f in FUNCTIONS])
def test_relaxation_lines_bound_the_function(name, fn, ref):
    g = torch.Generator().manual_seed(1)
    a = torch.randn(1, 4000, generator=g, dtype=F64) * 3
    b = a + torch.rand(1, 4000, generator=g, dtype=F64) ** 3 * 6
    b[0, :50] = a[0, :50]  # degenerate ranges
    ku, mu, kl, ml = relax(fn, a, b)
    t = torch.linspace(0, 1, 101, dtype=F64)[:, None]
    z = (a + t * (b - a)).numpy()
    f = ref(z)
    scale = 1e-12 * (1 + np.abs(z))
    assert np.all(ku.numpy() * z + mu.numpy() >= f - scale)
    assert np.all(kl.numpy() * z + ml.numpy() <= f + scale)
    assert torch.all(ku >= 0) and torch.all(kl >= 0)


def test_square_lines_bound_the_square():
    g = torch.Generator().manual_seed(2)
    a = torch.randn(1, 2000, generator=g, dtype=F64) * 5
    b = a + torch.rand(1, 2000, generator=g, dtype=F64) * 4
    ku, mu, kl, ml = square_lines(a, b)
    z = (a + torch.linspace(0, 1, 51, dtype=F64)[:, None] * (b - a)).numpy()
    assert np.all(ku.numpy() * z + mu.numpy() >= z * z - 1e-12 * (1 + z * z))
    assert np.all(kl.numpy() * z + ml.numpy() <= z * z + 1e-12 * (1 + z * z))


# ----------------------------------------------------------------------------- network bounds

def _cells(n=2, count=60, seed=0, scale=3.0):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(count, n, generator=g, dtype=F64) * scale
    r = torch.rand(count, n, generator=g, dtype=F64) * 0.6
    s = torch.rand(count, 400, n, generator=g, dtype=F64) * 2 - 1
    return c, r, c[:, None, :] + r[:, None, :] * s


@pytest.mark.parametrize(("act", "offset"), [("relu", "value"), ("relu", "tangent"), ("smooth_relu", "tangent"),
                                             ("leaky_relu", "value")])
def test_icnn_bounds_contain_sampled_values_and_points_are_tight(act, offset):
    torch.manual_seed(3)
    V = nldpc.ICNNLyapunov(2, layers=3, width=10, activation_name=act, offset=offset).double().eval()
    m = lyapunov_model(V)
    c, r, pts = _cells()
    lo, hi = m.bounds(LinBounds.cells(c, r)).concretize()
    with torch.no_grad():
        v = V(pts.reshape(-1, 2)).reshape(pts.shape[:2])
    assert torch.all(v >= lo[0][:, None] - 1e-12) and torch.all(v <= hi[0][:, None] + 1e-12)
    plo, phi = m.bounds(LinBounds.cells(c, torch.zeros_like(c))).concretize()
    with torch.no_grad():
        vc = V(c)
    assert torch.all(plo[0] <= vc + 1e-13) and torch.all(vc <= phi[0] + 1e-13)
    assert float((phi - plo).max()) < 1e-9
    if offset == "tangent":
        zero = torch.zeros(1, 2, dtype=F64, requires_grad=True)
        (grad,) = torch.autograd.grad(V.g(zero).sum(), zero)
        gc, gr = m.grad0
        assert torch.all((grad[0] - gc).abs() <= gr + 1e-15)


@pytest.mark.parametrize("sat", ["clamp", "tanh", "none"])
@pytest.mark.parametrize("act", ["relu", "tanh", "leaky_relu"])
def test_closed_loop_bounds_contain_sampled_values(sat, act):
    K, _ = lqr()
    pol = linear_policy(DI_A, DI_B, K, saturation=sat, layers=2, width=8, residual=1.0, act=act).double()
    plant = nldpc.LinearPlant(DI_A, DI_B).double()
    cl = closed_loop_model(plant, pol)
    c, r, pts = _cells(seed=4)
    _, u, F = cl.step(LinBounds.cells(c, r))
    flat = pts.reshape(-1, 2)
    with torch.no_grad():
        uu = pol.first_action(flat)
        ff = plant.step(flat, uu)
    ulo, uhi = u.concretize()
    flo, fhi = F.concretize()
    assert torch.all(uu.reshape(60, 400) >= ulo[0][:, None] - 1e-12)
    assert torch.all(uu.reshape(60, 400) <= uhi[0][:, None] + 1e-12)
    assert torch.all(ff.reshape(60, 400, 2) >= flo.T[:, None, :] - 1e-10)
    assert torch.all(ff.reshape(60, 400, 2) <= fhi.T[:, None, :] + 1e-10)


def test_quadratic_bounds_contain_sampled_values():
    P = np.array([[3.0, 1.0], [1.0, 2.0]])
    m = QuadraticModel.from_matrix(P)
    c, r, pts = _cells(seed=5)
    lo, hi = m.bounds(LinBounds.cells(c, r)).concretize()
    v = torch.einsum("mki,ij,mkj->mk", pts, torch.as_tensor(P), pts)
    assert torch.all(v >= lo[0][:, None] - 1e-12) and torch.all(v <= hi[0][:, None] + 1e-12)


# ----------------------------------------------------------------------------- analytic levels

def test_stable_linear_system_level_is_the_analytic_box_limit():
    """u = 0, x+ = A x stable, V = x'Px with A'PA - P = -I: only the box limits the level."""
    A = np.array([[0.5, 0.3], [-0.1, 0.6]])
    P = np.linalg.solve(np.eye(4) - np.kron(A.T, A.T), np.eye(2).reshape(-1)).reshape(2, 2)
    P = 0.5 * (P + P.T)
    prob = problem(A, [[1.0], [0.0]], xbox=3.0)
    pol = linear_policy(A, [[1.0], [0.0]], None, residual=0.0)
    cert = verify_region(prob, pol, P, name="analytic", margin=1e-9, time_limit=None, rtol=1e-4, volume_samples=0)
    exact = min(9.0 / np.linalg.inv(P)[i, i] for i in range(2))
    assert cert.verified and cert.status == "converged"
    assert exact * (1 - 2e-4) <= cert.level <= exact
    assert cert.refuted_level >= exact * (1 - 1e-9)
    assert all(c.kind == "state_box" for c in cert.counterexamples)
    assert cert.local is not None and cert.local.verified
    assert cert.volume_method.startswith("exact")
    assert cert.volume_fraction == pytest.approx(math.pi * cert.level / math.sqrt(np.linalg.det(P)) / 36, rel=1e-9)


def test_statement_with_no_uniform_decrease_says_strict_decrease():
    """gamma = margin = 0 (every cell's bound strict, no uniform margin): "< 0", not "<= -0 < 0"."""
    import dataclasses

    prob = problem([[1.2]], [[1.0]], xbox=10.0)
    pol = linear_policy([[1.2]], [[1.0]], [[-1.0]], residual=0.0)
    cert = verify_region(prob, pol, np.eye(1), margin=0.0, time_limit=None, rtol=1e-3, volume_samples=0)
    assert cert.verified
    text = dataclasses.replace(cert, proven_decrease=0.0).statement()
    assert "(c) V(F(x)) - V(x) < 0 for every x" in text and "<= -0 < 0" not in text
    assert "in finitely many steps" in text


def test_one_dimensional_saturated_loop_level_is_analytic():
    """x+ = 1.2 x + clamp(-x): V = x^2 decreases exactly while 0.44 x^2 - 2.4 |x| + 1 < -margin."""
    margin = 1e-6
    prob = problem([[1.2]], [[1.0]], xbox=10.0)
    pol = linear_policy([[1.2]], [[1.0]], [[-1.0]], residual=0.0)
    cert = verify_region(prob, pol, np.eye(1), margin=margin, time_limit=None, rtol=1e-5, volume_samples=0)
    root = (2.4 + math.sqrt(2.4**2 - 4 * 0.44 * (1 + margin))) / (2 * 0.44)
    exact = root**2
    assert cert.verified
    assert exact * (1 - 2e-5) <= cert.level <= exact
    assert cert.refuted_level >= exact * (1 - 1e-9)
    cex = cert.counterexamples[0]
    assert cex.kind == "decrease"
    x = cex.x[0]
    xn = 1.2 * x - np.clip(x, -1, 1)
    assert xn * xn - x * x >= -margin  # truly violates
    assert cert.local is not None and cert.local.verified
    assert "converges to the origin" in cert.statement()


def test_wrong_policy_is_refuted_with_a_true_counterexample():
    """An unstable gain cannot make x'x decrease: the level is refuted by a real violating state."""
    prob = problem(DI_A, DI_B)
    pol = linear_policy(DI_A, DI_B, [[0.3, 0.3]], residual=0.0)
    cert = verify_level(prob, pol, np.eye(2), 5.0, time_limit=None, volume_samples=0, close_ball=False)
    assert not cert.verified and cert.status == "target_refuted"
    c = next(c for c in cert.counterexamples if c.kind == "decrease")
    x = np.array(c.x)
    xn = DI_A @ x + DI_B[:, 0] * np.clip(0.3 * x.sum(), -1, 1)
    assert x @ x <= 5.0 and xn @ xn - x @ x >= -cert.margin
    assert "direct float64 evaluation" in c.message
    assert "NOT VERIFIED" in cert.statement()


def test_wrong_lyapunov_function_is_refuted_above_its_true_level():
    """x'x is not a Lyapunov function of clipped LQR beyond about 2.42: asking for 10 is refuted."""
    K, _ = lqr()
    prob = problem(DI_A, DI_B)
    pol = linear_policy(DI_A, DI_B, K, residual=0.0)
    cert = verify_level(prob, pol, np.eye(2), 10.0, time_limit=None, volume_samples=0, close_ball=False)
    assert cert.status == "target_refuted" and not cert.verified
    x = np.array(cert.counterexamples[0].x)
    xn = DI_A @ x + DI_B[:, 0] * np.clip(K @ x, -1, 1)
    assert x @ x <= 10.0 and xn @ xn - x @ x >= -cert.margin


def test_time_limit_never_reports_verified(monkeypatch):
    import itertools
    import types

    from nldpc.certificates import search

    # The search reads a clock that advances one second per reading, however fast the machine is:
    # with a limit of 2.5 s it stops after two refinement rounds, short of the target.
    ticks = itertools.count()
    monkeypatch.setattr(search, "time", types.SimpleNamespace(perf_counter=lambda: float(next(ticks))))
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K, residual=0.0)
    cert = verify_level(problem(DI_A, DI_B), pol, P, 13.0, time_limit=2.5, volume_samples=0, close_ball=False)
    assert cert.status == "time_limit" and not cert.verified
    assert cert.proven_level < 13.0 and len(cert.open_boxes) > 0
    assert "time limit" in cert.statement()


def test_cell_limit_never_reports_verified():
    """The deterministic work limit: 100 cells are far short of the 437 that prove level 13, on any machine."""
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K, residual=0.0)
    kw = dict(volume_samples=0, close_ball=False, time_limit=None)
    cert = verify_level(problem(DI_A, DI_B), pol, P, 13.0, max_cells=100, **kw)
    assert cert.status == "cell_limit" and not cert.verified and cert.cells < 437
    assert cert.proven_level < 13.0 and len(cert.open_boxes) > 0
    assert "the cell limit was reached" in cert.statement()
    full = verify_level(problem(DI_A, DI_B), pol, P, 13.0, max_cells=10_000, **kw)  # the same search, converged
    assert full.status == "target_verified" and full.verified


def test_unsupported_structures_are_named():
    K, _ = lqr()
    pol = linear_policy(DI_A, DI_B, K)
    with pytest.raises(UnsupportedModelError, match="ICNNLyapunov or nldpc.QuadraticLyapunov"):
        verify_region(problem(DI_A, DI_B), pol, torch.nn.Linear(2, 1))
    gelu = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4, activation_name="gelu")
    with pytest.raises(UnsupportedModelError, match="gelu"):
        verify_region(problem(DI_A, DI_B), gelu, np.eye(2))
    soft = nldpc.ICNNLyapunov(2, layers=1, width=4, activation_name="softplus")
    with pytest.raises(UnsupportedModelError, match="softplus"):
        verify_region(problem(DI_A, DI_B), pol, soft)
    plant = nldpc.FunctionPlant(lambda x, u: 0.5 * torch.atan(x) + u, nx=2, nu=1)
    with pytest.raises(UnsupportedModelError, match="does not model torch.atan"):
        nldpc.certificates.closed_loop_model(plant, pol)  # traced: the op without a rule is named
    with pytest.raises(UnsupportedModelError, match="linear plants only"):  # the exact linear model alone
        closed_loop_model(nldpc.FunctionPlant(lambda x, u: 0.5 * x + u, nx=2, nu=1), pol)


# ----------------------------------------------------------------------------- random networks, sampled

RANDOM_CASES = [(0, "relu", "relu", "clamp"), (1, "relu", "smooth_relu", "clamp"), (2, "tanh", "relu", "tanh"),
                (3, "relu", "relu", "none")]


@pytest.mark.parametrize(("seed", "act", "vact", "sat"), RANDOM_CASES)
def test_verified_regions_of_random_networks_show_no_violation_among_1e5_samples(seed, act, vact, sat):
    K, _ = lqr()
    prob = problem(DI_A, DI_B)
    pol = linear_policy(DI_A, DI_B, K, saturation=sat, layers=2, width=8, residual=0.05, seed=seed, act=act)
    torch.manual_seed(seed)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, activation_name=vact, offset="tangent", eps=0.05).eval()
    with torch.no_grad():  # a small convex bump on 0.05 |x|^2, so that some level verifies
        V.U_raw[-1].fill_(-4.0)
        V.W[-1].weight.mul_(0.1)
    cert = verify_region(prob, pol, V, time_limit=None, rtol=1e-2, volume_samples=0, close_ball=False, seed=seed,
                         probes=256)
    assert cert.verified, cert.statement()
    c, r = cert.level, cert.ball
    g = torch.Generator().manual_seed(100 + seed)
    x = (torch.rand(100_000, 2, generator=g, dtype=F64) * 2 - 1) * 10
    Vd, pold, plant = V.double(), pol.double(), prob.plant.double()
    with torch.no_grad():
        v = Vd(x)
        inside = v <= c
        u = pold.first_action(x)
        vn = Vd(plant.step(x, u))
    outside_ball = x.abs().amax(1) >= r
    assert int(inside.sum()) > 0
    assert torch.all(vn[inside & outside_ball] - v[inside & outside_ball] < -cert.margin + 1e-9)
    assert torch.all(u[inside].abs() <= 1.0 + 1e-12)
    ball = (x.abs().amax(1) <= r) & inside
    assert torch.all(vn[ball] <= c)
    # (a): the boundary of the state box is outside Omega_c
    edge = torch.cat([torch.stack([torch.full((2000,), s), torch.linspace(-10, 10, 2000)], 1) for s in (-10, 10)]
                     + [torch.stack([torch.linspace(-10, 10, 2000), torch.full((2000,), s)], 1) for s in (-10, 10)])
    with torch.no_grad():
        assert torch.all(Vd(edge.to(F64)) > c)


def test_ball_closure_reports_why_it_cannot_close():
    from nldpc.certificates import local_stability

    K, _ = lqr()
    plant = nldpc.LinearPlant(DI_A, DI_B)
    smooth = linear_policy(DI_A, DI_B, K, layers=1, width=4, residual=1.0, act="tanh")
    assert "not piecewise linear" in local_stability(closed_loop_model(plant, smooth), ball=0.1).reason
    unstable = linear_policy(DI_A, DI_B, [[0.3, 0.3]], residual=0.0)
    res = local_stability(closed_loop_model(plant, unstable), ball=0.1)
    assert not res.verified and "not Schur" in res.reason and res.spectral_radius > 1
    lqr_loop = closed_loop_model(plant, linear_policy(DI_A, DI_B, K, residual=0.0))
    good = local_stability(lqr_loop, ball=0.1, time_limit=None, max_cells=100_000)  # about 700 cells needed
    assert good.verified and good.mu > 0 and good.spectral_radius < 1
    short = local_stability(lqr_loop, ball=0.1, time_limit=None, max_cells=10)
    assert not short.verified and short.reason == "cell limit reached before S was covered"
    M = np.array(good.M)
    np.testing.assert_allclose(M, DI_A + DI_B @ np.asarray(K), atol=1e-6)


def residual_loop(kind: str):
    """The double integrator under a saturated LQR law plus a network, float64, with a quadratic (the
    LQR's ``P``) or a random ICNN ``V``: ``(plant, policy, closed-loop model, V, V's model)``."""
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K, saturation="clamp", layers=2, width=8, residual=1.0).double()
    plant = nldpc.LinearPlant(DI_A, DI_B).double()
    cl = closed_loop_model(plant, pol)
    torch.manual_seed(7)
    if kind == "quadratic":
        V = nldpc.QuadraticLyapunov(2, P=P).double()
    else:
        V = nldpc.ICNNLyapunov(2, layers=2, width=8, offset="tangent", eps=0.05).double().eval()
    return plant, pol, cl, V, lyapunov_model(V)


@pytest.mark.parametrize("kind", ["quadratic", "icnn"])
def test_decrease_bounds_contain_sampled_differences(kind):
    plant, pol, cl, V, m = residual_loop(kind)
    c, r, pts = _cells(seed=8)
    xb = LinBounds.cells(c, r)
    _, _, fb = cl.step(xb)
    vx, vf, dhi = m.pair(xb, fb)
    flat = pts.reshape(-1, 2)
    with torch.no_grad():
        d = (V(plant.step(flat, pol.first_action(flat))) - V(flat)).reshape(pts.shape[:2])
        v = V(flat).reshape(pts.shape[:2])
    assert torch.all(d.max(1).values <= dhi + 1e-10)
    assert torch.all(v.min(1).values >= m.lower(xb, vx) - 1e-10)


def test_tightened_ball_image_bound_is_sound_and_tighter():
    """The bound of V(F(x)) on the ball (condition (d)) after refining the ball's cells still contains
    every sampled V(F(x)) there, and is no looser than the unrefined one."""
    from nldpc.certificates.search import search_level

    K, _ = lqr()
    prob, pol = problem(DI_A, DI_B), linear_policy(DI_A, DI_B, K)
    cl = closed_loop_model(prob.plant, pol)
    Vm = QuadraticModel.from_matrix(torch.eye(2, dtype=F64))
    lo, hi = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
    kw = dict(exempt=1.0, margin=0.0, state_box=(lo, hi), time_limit=None, probes=256)
    coarse = search_level(cl, Vm, lo, hi, inner_time=0.0, **kw)
    fine = search_level(cl, Vm, lo, hi, **kw)  # no time limit: tightened until done
    assert fine.bound == coarse.bound
    assert fine.inner_level <= coarse.inner_level
    x = torch.rand(200_000, 2, generator=torch.Generator().manual_seed(0), dtype=F64) * 2 - 1  # the ball
    with torch.no_grad():
        u = pol.double().first_action(x)  # the stored weights, evaluated in float64
        fx = x @ torch.as_tensor(DI_A).T + u @ torch.as_tensor(DI_B).T
    inside = (x * x).sum(1) < fine.bound
    sampled = float((fx * fx).sum(1)[inside].max())
    assert sampled <= fine.inner_level * (1 + 1e-6)
    # Refined until the ball's image fits the proven level (where the tightening stops), which the
    # coarse bound did not; how far below the level it ends depends on the cells' bounds.
    assert sampled <= fine.inner_level <= fine.bound < coarse.inner_level
