"""Soundness of the bound propagation through a plant's traced step (property-based).

Every rule of :mod:`nldpc.certificates.oprules` and every op of :mod:`nldpc.certificates.traced`
must contain the true value at every sampled point of random input boxes, including the corner
cases: ranges containing multiples of pi/2, zero-width boxes, sign changes in products, ranges
touching 0 for sqrt. Points are sampled in the cell variable ``s`` and inside the input's own
deviation, and the bounds are evaluated as the affine functions they are.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nldpc
from nldpc.certificates import UnsupportedModelError
from nldpc.certificates.bounds import LinBounds
from nldpc.certificates.nonlinear import step_enclosure
from nldpc.certificates.oprules import clamp_lines, mul, square, unary
from nldpc.certificates.traced import trace_step

F64 = torch.float64
TOL = 1e-13
SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


def _centre():
    special = st.builds(lambda k, e: k * math.pi / 2 + e, st.integers(-6, 6),
                        st.sampled_from([0.0, 1e-12, -1e-12, 1e-6, -1e-3]))
    return st.one_of(st.floats(-8.0, 8.0), special)


def _radius():
    return st.one_of(st.just(0.0), st.just(1e-9), st.floats(0.0, 4.0))


def _input(centres, radii, seed):
    """A quantity ``z`` of ``k`` entries over ``M = 1`` cells of dimension 2: a random affine
    function of ``s`` with the given centre and total slope ``radius``."""
    g = torch.Generator().manual_seed(seed)
    k = len(centres)
    w = torch.rand(k, 2, generator=g, dtype=F64)
    w = w / w.sum(1, keepdim=True) * torch.tensor(radii, dtype=F64)[:, None]
    C = torch.zeros(k, 3, 1, dtype=F64)
    C[:, :2, 0] = w
    C[:, 2, 0] = torch.tensor(centres, dtype=F64)
    return LinBounds(C, torch.zeros_like(C))


def _samples(seed, m=400):
    g = torch.Generator().manual_seed(seed + 1)
    s = 2 * torch.rand(m, 2, generator=g, dtype=F64) - 1
    s[:4] = torch.tensor([[-1, -1], [-1, 1], [1, -1], [1, 1]], dtype=F64)  # the corners
    return s


def _at(b: LinBounds, s):
    """``(lower, upper)`` of ``b`` at the cell points ``s (m, 2)`` (M = 1), each ``(m, k)``."""
    U, L = b.C + b.D, b.C - b.D
    return s @ L[:, :2, 0].T + L[:, 2, 0], s @ U[:, :2, 0].T + U[:, 2, 0]


def _contains(out: LinBounds, value, s):
    lo, hi = _at(out, s)
    tol = TOL * (1 + value.abs())
    ok = torch.isnan(value) | ((value >= lo - tol) & (value <= hi + tol))
    assert bool(ok.all()), (value[~ok][:3], lo[~ok][:3], hi[~ok][:3])
    # And the concretized interval contains every sampled value.
    clo, chi = out.concretize()
    assert bool(((value >= clo[:, 0] - tol) & (value <= chi[:, 0] + tol) | torch.isnan(value)).all())


FUNCS = {"sin": torch.sin, "cos": torch.cos, "tanh": torch.tanh, "exp": torch.exp, "abs": torch.abs,
         "relu": torch.relu, "sqrt": torch.sqrt, "reciprocal": torch.reciprocal}


@SETTINGS
@given(name=st.sampled_from(sorted(FUNCS)), c=st.lists(_centre(), min_size=1, max_size=3),
       r=st.lists(_radius(), min_size=3, max_size=3), seed=st.integers(0, 1000))
def test_every_unary_rule_contains_the_function(name, c, r, seed):
    r = r[:len(c)]
    if name == "sqrt":  # positive ranges (and ranges touching 0)
        c = [abs(x) + rr for x, rr in zip(c, r, strict=True)]
    if name == "exp":
        c = [min(x, 5.0) for x in c]
    z = _input(c, r, seed)
    s = _samples(seed)
    out, bad = unary(name, z)
    zs = _at(z, s)[0]
    value = FUNCS[name](zs)
    if bad is not None:  # undefined entries are flagged, never bounded
        lo, hi = z.concretize()
        if name == "reciprocal":
            assert bool((bad[:, 0] >= ((lo[:, 0] <= 0) & (hi[:, 0] >= 0))).all())
        value = torch.where(bad[:, 0], torch.full_like(value, math.nan), value)
    _contains(out, value, s)


@SETTINGS
@given(c=st.lists(_centre(), min_size=2, max_size=2), r=st.lists(_radius(), min_size=2, max_size=2),
       seed=st.integers(0, 1000))
def test_products_squares_and_clamps_contain_the_values(c, r, seed):
    a, b = _input(c[:1], r[:1], seed), _input(c[1:], r[1:], seed + 7)
    s = _samples(seed)
    za, zb = _at(a, s)[0], _at(b, s)[0]
    _contains(mul(a, b), za * zb, s)
    _contains(square(a), za * za, s)
    _contains(clamp_lines(a, -1.0, 0.5), za.clamp(-1.0, 0.5), s)
    _contains(clamp_lines(a, 0.25, None), za.clamp(min=0.25), s)
    _contains(clamp_lines(a, None, -0.5), za.clamp(max=-0.5), s)


def test_sign_changes_and_zero_width_in_products():
    s = _samples(3)
    for ca, ra, cb, rb in [(0.0, 1.0, 0.0, 1.0), (0.5, 1.0, -0.5, 1.0), (2.0, 0.0, -3.0, 0.0), (1e-300, 0.0, 3.0, 2.0)]:
        a, b = _input([ca], [ra], 1), _input([cb], [rb], 2)
        _contains(mul(a, b), _at(a, s)[0] * _at(b, s)[0], s)


_A = torch.tensor([[0.5, -1.0], [2.0, 0.25]], dtype=F64)


def _plant_fn(x, u):
    """Every modelled op at least once, with the batch as the first dimension."""
    A = _A.to(x)
    th, om = x[:, 0], x[..., 1]
    v = torch.stack([torch.sin(th) * om, torch.cos(2.0 * th) - om ** 3], dim=-1)
    w = (x @ A.T + torch.tanh(u)).reshape(-1, 2, 1)
    w = torch.cat([w, w.clamp(-0.5, 0.5)], dim=2).sum(dim=2)
    q = torch.exp(-0.5 * torch.abs(om)) + torch.sqrt(1.0 + th * th) / (2.0 + torch.cos(om))
    r = torch.relu(v[:, 1:2] - 0.1).squeeze(1) - torch.square(u[:, 0]) / 3.0
    return w + v + torch.stack([q, r], 1) - (u.unsqueeze(2)[:, :, 0] * x[:, 1:2]).clamp(min=-1.0)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(c=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3), r=st.lists(_radius(), min_size=3, max_size=3),
       seed=st.integers(0, 1000))
def test_traced_step_contains_the_real_step(c, r, seed):
    plant = nldpc.FunctionPlant(_plant_fn, nx=2, nu=1)
    ts = trace_step(plant)
    r = [min(v, 1.0) for v in r]
    xc = torch.tensor([c[:2]], dtype=F64)
    xr = torch.tensor([r[:2]], dtype=F64)
    xb = LinBounds.cells(xc, xr)
    Cu = torch.zeros(1, 3, 1, dtype=F64)  # u depends on the same cell variable
    Cu[0, 0, 0], Cu[0, 2, 0] = r[2], c[2]
    ub = LinBounds(Cu, torch.zeros_like(Cu))
    out = ts.bounds(xb, ub)
    s = _samples(seed)
    x = xc + xr * s
    u = c[2] + r[2] * s[:, :1]
    _contains(out, _plant_fn(x, u), s)


def test_pvtol_rk4_step_is_enclosed_at_points_and_on_cells():
    from nldpc.plants.pvtol import pvtol_nonlinear_plant

    plant = pvtol_nonlinear_plant().double()
    ts = trace_step(plant)
    g = torch.Generator().manual_seed(0)
    x = 2 * torch.rand(64, 6, generator=g, dtype=F64) - 1
    u = 4 * torch.rand(64, 2, generator=g, dtype=F64) - 2

    class _CL:
        traced = ts
    lo, hi = step_enclosure(_CL, x, u)
    with torch.no_grad():
        y = plant.step(x, u)
    assert bool(((y >= lo - 1e-12) & (y <= hi + 1e-12)).all())
    assert float((hi - lo).max()) < 1e-9  # point enclosures are tight
    xb = LinBounds.cells(x, torch.full_like(x, 0.02))
    Cu = torch.zeros(2, 7, 64, dtype=F64)
    Cu[:, 6] = u.T
    out = ts.bounds(xb, LinBounds(Cu, torch.zeros_like(Cu)))
    s = 2 * torch.rand(200, 64, 6, generator=g, dtype=F64) - 1
    with torch.no_grad():
        ys = plant.step((x + 0.02 * s).reshape(-1, 6), u.repeat(200, 1)).reshape(200, 64, 6)
    clo, chi = out.concretize()
    assert bool(((ys >= clo.T) & (ys <= chi.T)).all())


def test_unsupported_op_is_refused_with_its_name_and_line():
    def f(x, u):
        return torch.stack([x[:, 0] + torch.atan(x[:, 1]), x[:, 1] + u[:, 0]], dim=-1)

    plant = nldpc.FunctionPlant(f, nx=2, nu=1)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2)
    with pytest.raises(UnsupportedModelError, match=r"torch\.atan.*test_traced_bounds\.py:\d+ \(return torch\.stack"):
        nldpc.certificates.closed_loop_model(plant, pol)


def test_control_flow_on_the_state_is_refused():
    def f(x, u):
        if float(x.sum()) > 0:
            return x + u
        return x - u

    plant = nldpc.FunctionPlant(lambda x, u: x + u, nx=1, nu=1)
    plant.f = f
    with pytest.raises(UnsupportedModelError, match="could not trace"):
        trace_step(plant)


def test_undefined_cells_are_never_bounded():
    """sqrt of a range reaching below 0: the output is unbounded on that cell only."""
    plant = nldpc.FunctionPlant(lambda x, u: torch.sqrt(x + 1.0) - 1.0 + u, nx=1, nu=1)
    ts = trace_step(plant)
    xb = LinBounds.cells(torch.tensor([[0.0], [-1.5]], dtype=F64), torch.tensor([[0.5], [0.1]], dtype=F64))
    lo, hi = ts.bounds(xb, LinBounds(torch.zeros(1, 2, 2, dtype=F64), torch.zeros(1, 2, 2, dtype=F64))).concretize()
    assert float(hi[0, 0]) < 1 and float(hi[0, 1]) >= 1e99 and float(lo[0, 1]) <= -1e99


def test_linear_plants_keep_the_exact_path():
    plant = nldpc.LinearPlant(np.eye(2), np.ones((2, 1)))
    cl = nldpc.certificates.closed_loop_model(plant, nldpc.MLPPolicy(2, 1, 1, layers=1, width=2))
    assert type(cl).__name__ == "ClosedLoopModel"


@pytest.mark.parametrize("name", sorted(FUNCS))
def test_unary_rules_on_a_dense_grid_of_ranges(name):
    """Thousands of ranges at once: centres on a grid through the multiples of pi/2, radii from 0 to 3."""
    centres = torch.linspace(-7.0, 7.0, 57, dtype=F64)
    centres = torch.cat([centres, torch.arange(-4, 5, dtype=F64) * math.pi / 2])
    radii = torch.tensor([0.0, 1e-7, 0.01, 0.1, 0.3, 0.7, 1.0, 1.6, 2.2, 3.0], dtype=F64)
    c, r = torch.cartesian_prod(centres, radii).T
    if name == "sqrt":
        c = c.abs() + r
    if name == "exp":
        c = c.clamp(max=5.0)
    z = _input(c.tolist(), r.tolist(), 0)
    s = _samples(0, m=64)
    out, bad = unary(name, z)
    value = FUNCS[name](_at(z, s)[0])
    if bad is not None:
        value = torch.where(bad[:, 0], torch.full_like(value, math.nan), value)
    _contains(out, value, s)


def test_operating_point_shift_is_part_of_the_traced_step():
    """A physical-coordinate model around ``x_e = (pi, 0)``: the traced step includes the shift by
    the stored ``x_e``, ``u_e`` and the subtraction of the stored residual, exactly as training runs it."""
    from nldpc.certificates.networks import cross_check, probe_states
    from nldpc.plants.operating_point import OperatingPoint

    def f(X, U):
        return torch.stack([X[:, 1], -9.81 * torch.sin(X[:, 0]) - 0.5 * X[:, 1] + U[:, 0]], dim=-1)

    op = OperatingPoint.create(2, 1, x_e=(math.pi, 0.0), u_e=(0.0,))
    plant = nldpc.ContinuousPlant(f, nx=2, nu=1, dt=0.05, operating_point=op, coordinates="physical")
    assert plant.shifted and float(plant.residual.abs().max()) > 0
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4).eval()
    cl = nldpc.certificates.closed_loop_model(plant, pol)
    names = {str(n.target) for n in cl.traced.graph.nodes if n.op == "get_attr"}
    assert {"plant.xe", "plant.ue", "plant.residual"} <= names
    x = probe_states(torch.full((2,), -2.0), torch.full((2,), 2.0))
    assert cross_check(cl, None, plant=plant, policy=pol, states=x) == x.shape[0]
    u = torch.zeros(x.shape[0], 1, dtype=F64)
    lo, hi = step_enclosure(cl, x, u)
    with torch.no_grad():
        real = copy.deepcopy(plant).double().step(x, u)
    assert bool(((real >= lo - 1e-12) & (real <= hi + 1e-12)).all())


@pytest.mark.parametrize(("fn", "centre", "limit"), [
    (lambda x: torch.sin(x) - x, 0.05, 1e-4),      # sin on a monotone range: x - x^3/6
    (lambda x: torch.cos(x) + math.sin(0.4) * x, 0.4, 1e-4),  # cos: its slope at 0.4 cancels
    (lambda x: torch.exp(x) - x, 0.0, 1e-3),       # exp: convex, d/dx (exp(x) - x) = 0 at 0
    (lambda x: 1.0 / (2.0 + x) + x / 4.0, 0.0, 1e-3),  # 1 / (2 + x): slope -1/4 at 0
])
def test_smooth_rules_keep_the_dependence_on_the_state(fn, centre, limit):
    """A regression test: a monotone range once got the constant interval of its range instead of
    the line (the constant 'won' by comparing extreme values), so ``sin(x) - x`` over a cell of half-width
    0.01 was bounded as wide as the cell itself. The lines track the state: only the curvature is left."""
    r = 0.01
    z = _input([centre], [r], 0)
    ts = trace_step(nldpc.FunctionPlant(lambda x, u: fn(x) + 0.0 * u, nx=1, nu=1))
    zero_u = LinBounds(torch.zeros(1, 3, 1, dtype=F64), torch.zeros(1, 3, 1, dtype=F64))
    lo, hi = ts.bounds(z, zero_u).concretize()
    s = _samples(0)
    x = _at(z, s)[0]
    v = fn(x)
    assert float(lo) <= float(v.min()) and float(v.max()) <= float(hi)  # sound
    assert float(hi - lo) < limit, (float(lo), float(hi))
