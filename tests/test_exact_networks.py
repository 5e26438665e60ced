"""Exact-arithmetic checks of the verifier's network models (``certificates/networks.py``), issue 20.

Written against the survivors of the mutmut run on ``networks.py`` (tests/MUTANTS.md). The function
each model claims to bound is evaluated from the module's own stored weights in exact arithmetic
(``fractions.Fraction`` for the piecewise-linear and rational parts, 200-bit ``mpmath`` for
``softplus``); every bound band ``C(s) -+ D(s)`` must contain it at the box's vertices and at
random points of each cell with zero slack, and on zero-radius cells it must also be tight (a few
hundred ``u`` of the terms), so that a model made looser than rounding fails too.
"""

from __future__ import annotations

import itertools
from fractions import Fraction as Fr

import mpmath
import numpy as np
import pytest
import torch

import nldpc
from nldpc.certificates.bounds import LinBounds
from nldpc.certificates.networks import (
    ICNNModel,
    PolicyModel,
    QuadraticModel,
    UnsupportedModelError,
    _point,
    closed_loop_model,
    lyapunov_model,
)
from nldpc.nn.lyapunov import describe_lyapunov
from nldpc.nn.policy import describe_policy

F64 = torch.float64
mpmath.mp.prec = 200


def _fr(t) -> Fr:
    return Fr(float(t))


def _points(n: int, M: int, seed: int) -> list[list[Fr]]:
    """The vertices of ``[-1, 1]^n``, its centre and a few random (exact float) interior points."""
    g = torch.Generator().manual_seed(seed)
    pts = [[Fr(v) for v in p] for p in itertools.product((-1, 1), repeat=n)] + [[Fr(0)] * n]
    pts += [[_fr(v) for v in row] for row in (2 * torch.rand(4, n, generator=g, dtype=F64) - 1)]
    return pts


def _band(b: LinBounds, i: int, m: int, s) -> tuple:
    """Lower and upper end of the band of entry ``i`` on cell ``m`` at ``s``, exactly."""
    n = b.n
    c = sum(_fr(b.C[i, j, m]) * s[j] for j in range(n)) + _fr(b.C[i, n, m])
    d = sum(_fr(b.D[i, j, m]) * s[j] for j in range(n)) + _fr(b.D[i, n, m])
    return c - d, c + d


def _contains(b: LinBounds, i: int, m: int, s, value) -> None:
    lo, hi = _band(b, i, m, s)
    if isinstance(value, mpmath.mpf):
        lo, hi = (mpmath.mpf(v.numerator) / v.denominator for v in (lo, hi))
    assert lo <= value <= hi, (i, m, [float(v) for v in s], float(lo - value), float(hi - value))


# ---------------------------------------------------------------------------------------------
# the policy's first action


def _act_exact(name: str, params: dict, v):
    if name == "relu":
        return max(v, 0 * v)
    if name == "leaky_relu":
        a = type(v)(params["slope"]) if isinstance(v, Fr) else mpmath.mpf(params["slope"])
        return v if v >= 0 else a * v
    if name == "smooth_relu":
        d = Fr(params["d"]) if isinstance(v, Fr) else mpmath.mpf(params["d"])
        return 0 * v if v <= 0 else (v * v / (2 * d) if v < d else v - d / 2)
    if name == "tanh":
        return mpmath.tanh(v)
    raise AssertionError(name)


def _policy_exact(pol: nldpc.MLPPolicy, x: list) -> tuple:
    """``(net(x / s)[:nu], raw u0, sat(u0))`` of the module's stored weights, exactly (mpmath for tanh)."""
    d = describe_policy(pol)
    conv = _fr if d.activation is None or d.activation.name != "tanh" else (lambda t: mpmath.mpf(float(t)))
    params = dict(d.activation.params) if d.activation is not None else {}

    def net(z):
        for i, lin in enumerate(d.layers):
            W, b = lin.weight.detach(), lin.bias.detach() if lin.bias is not None else None
            z = [sum(conv(W[r, c]) * z[c] for c in range(len(z))) + (conv(b[r]) if b is not None else 0)
                 for r in range(W.shape[0])]
            if i < len(d.layers) - 1:
                z = [_act_exact(d.activation.name, params, v) for v in z]
        return z[: d.nu]

    s = [conv(v) for v in d.input_scale.detach()]
    out = net([x[j] / s[j] for j in range(d.nx)])
    raw = list(out)
    if d.zero_at_origin:
        raw = [a - b for a, b in zip(raw, net([conv(0)] * d.nx), strict=True)]
    if d.base_tangent:
        J = _tangent_exact(d, conv)
        raw = [raw[i] - sum(J[i][j] * x[j] / s[j] for j in range(d.nx)) for i in range(d.nu)]
    if d.base_gains is not None:
        K = d.base_gains[0].detach()
        raw = [raw[i] + sum(conv(K[i, j]) * x[j] for j in range(d.nx)) for i in range(d.nu)]
    if d.saturation == "clamp":
        lo, hi = [conv(v) for v in d.u_lower.detach()], [conv(v) for v in d.u_upper.detach()]
        u = [min(max(r, lo[i]), hi[i]) for i, r in enumerate(raw)]
    elif d.saturation == "tanh":
        lo, hi = [mpmath.mpf(float(v)) for v in d.u_lower.detach()], [mpmath.mpf(float(v)) for v in d.u_upper.detach()]
        u = [hi[i] * mpmath.tanh(r / hi[i]) if r >= 0 else lo[i] * mpmath.tanh(r / lo[i]) for i, r in enumerate(raw)]
    else:
        u = raw
    return out, raw, u


def _tangent_exact(d, conv) -> list[list]:
    """``d net(z) / dz`` at ``z = 0``, rows ``0 .. nu-1``, exactly; a unit exactly at its kink takes the
    slope left of it (as :func:`nldpc.nn.policy.origin_tangent` and autograd do)."""
    params = dict(d.activation.params)
    low = conv(params["slope"]) if d.activation.name == "leaky_relu" else conv(0)
    a, J = None, None
    for i, lin in enumerate(d.layers):
        W = [[conv(v) for v in row] for row in lin.weight.detach()]
        b = [conv(v) for v in lin.bias.detach()] if lin.bias is not None else [conv(0)] * len(W)
        pre = b if a is None else [sum(w * v for w, v in zip(row, a, strict=True)) + b[r] for r, row in enumerate(W)]
        J = W if J is None else [[sum(W[r][k] * J[k][c] for k in range(len(J))) for c in range(len(J[0]))]
                                 for r in range(len(W))]
        if i < len(d.layers) - 1:
            J = [[(1 if p > 0 else low) * v for v in row] for p, row in zip(pre, J, strict=True)]
            a = [_act_exact(d.activation.name, params, v) for v in pre]
    return J[: d.nu]


def _make_policy(act: str, sat: str, seed: int, *, base_tangent: bool = False) -> nldpc.MLPPolicy:
    torch.manual_seed(seed)
    pol = nldpc.MLPPolicy(2, 1, 2, layers=2, width=4, activation_name=act, saturation=sat, u_lower=[-0.6],
                          u_upper=[0.5], zero_at_origin=True, base_gains=np.array([[[0.3, -0.7]], [[0.1, 0.2]]]),
                          input_scale=[0.3, 3.0], base_tangent=base_tangent)
    with torch.no_grad():  # decimal-like float32 weights, biases that move the kinks into the cells
        for p in pol.net.parameters():
            p.mul_(3.0).add_(0.1)
    if act == "leaky_relu":  # a slope other than torch's default, so that the verifier must read it
        for i, mod in enumerate(pol.net):
            if isinstance(mod, torch.nn.LeakyReLU):
                pol.net[i] = torch.nn.LeakyReLU(0.2)
    return pol.eval()


CASES = [("relu", "clamp"), ("leaky_relu", "none"), ("smooth_relu", "clamp"), ("tanh", "tanh"), ("relu", "tanh"),
         ("relu", "clamp", True), ("leaky_relu", "none", True)]


@pytest.mark.parametrize("case", CASES)
def test_policy_bands_contain_the_exact_action_and_are_tight_at_points(case):
    act, sat, *tangent = case
    pol = _make_policy(act, sat, 5, base_tangent=bool(tangent))
    model = PolicyModel.from_module(pol)
    centre = torch.tensor([[0.0, 0.0], [0.4, -0.3], [-0.7, 0.9], [0.15, 0.05]], dtype=F64)
    radius = torch.tensor([[0.3, 0.2], [0.1, 0.4], [0.05, 0.05], [1e-3, 2e-3]], dtype=F64)
    xb = LinBounds.cells(centre, radius)
    net, (raw, u) = model.net_bounds(xb), model.bounds(xb)
    for m in range(xb.M):
        for s in _points(2, xb.M, m):
            x = [_fr(centre[m, j]) + _fr(radius[m, j]) * s[j] for j in range(2)]
            if act == "tanh" or sat == "tanh":
                x = [mpmath.mpf(v.numerator) / v.denominator for v in x]
            e_net, e_raw, e_u = _policy_exact(pol, x)
            _contains(net, 0, m, s, e_net[0])
            _contains(raw, 0, m, s, e_raw[0])
            _contains(u, 0, m, s, e_u[0])
    # zero-radius cells: rigorous enclosures, tight to rounding
    pts = torch.tensor([[0.0, 0.0], [0.1, -0.2], [1.3, 0.7], [-2.0, 0.4], [1e-3, -1e-3]], dtype=F64)
    pb = _point(pts)
    raw, u = model.bounds(pb)
    for m in range(pts.shape[0]):
        x = [_fr(v) for v in pts[m]]
        if act == "tanh" or sat == "tanh":
            x = [mpmath.mpf(float(v)) for v in pts[m]]
        _, e_raw, e_u = _policy_exact(pol, x)
        for b, e in ((raw, e_raw[0]), (u, e_u[0])):
            lo, hi = b.concretize()
            if isinstance(e, mpmath.mpf):
                assert mpmath.mpf(float(lo[0, m])) <= e <= mpmath.mpf(float(hi[0, m])), m
            else:
                assert _fr(lo[0, m]) <= e <= _fr(hi[0, m]), m
            assert float(hi[0, m] - lo[0, m]) <= 1e-12 * (1 + abs(float(e))), (m, float(hi[0, m] - lo[0, m]))


def test_policy_without_scale_offset_or_gains_is_exact_at_points():
    # no input scale (no first-layer radius), no zero_at_origin, no base law: the enclosure of a ReLU
    # net at a point is only the rounding of its affine layers
    torch.manual_seed(3)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=3).eval()
    model = PolicyModel.from_module(pol)
    assert model.first_rad is None and model.offset is None and model.K is None and model.saturation is None
    pts = torch.tensor([[0.3, -0.1], [2.0, 5.0]], dtype=F64)
    raw, u = model.bounds(_point(pts))
    assert u is raw
    for m in range(2):
        _, e, _ = _policy_exact(pol, [_fr(v) for v in pts[m]])
        lo, hi = raw.concretize()
        assert _fr(lo[0, m]) <= e[0] <= _fr(hi[0, m])
        assert float(hi[0, m] - lo[0, m]) <= 1e-13 * (1 + abs(float(e[0])))


# ---------------------------------------------------------------------------------------------
# Lyapunov models: quadratic and ICNN


def _quad_exact(P, y) -> Fr:
    n = len(y)
    return sum(y[i] * P[i][j] * y[j] for i in range(n) for j in range(n))


def _affine_cells(G: torch.Tensor, h: torch.Tensor) -> LinBounds:
    """``y = G[m] s + h[m]`` with no deviation, ``G (M, k, n)``, ``h (M, k)``."""
    C = torch.cat([G, h[:, :, None]], 2).permute(1, 2, 0).contiguous()
    return LinBounds(C, torch.zeros_like(C))


def _cells_and_image(seed: int, n: int = 2, M: int = 5):
    g = torch.Generator().manual_seed(seed)
    centre = (2 * torch.rand(M, n, generator=g, dtype=F64) - 1) * 2
    centre[0] = 0.0
    radius = torch.rand(M, n, generator=g, dtype=F64) * 0.3 + 1e-3
    radius[-1] = 0.0  # a point
    xb = LinBounds.cells(centre, radius)
    A = torch.tensor([[0.7, 0.2], [-0.3, 0.6]], dtype=F64)
    fb = _affine_cells(A @ torch.diag_embed(radius), centre @ A.T + 0.01)
    return xb, fb, centre, radius, A


def _x_at(centre, radius, m, s):
    return [_fr(centre[m, j]) + _fr(radius[m, j]) * s[j] for j in range(len(s))]


@pytest.mark.parametrize("learned", [False, True])
def test_quadratic_model_bands_lower_and_decrease_contain_the_exact_values(learned):
    if learned:  # P = L L' + eps I from the module's float32 L, in exact arithmetic
        torch.manual_seed(4)
        V = nldpc.QuadraticLyapunov(2, eps=0.1)
        with torch.no_grad():
            V.L.copy_(torch.tensor([[1.1, 0.0], [0.3, 0.7]]))
        model = QuadraticModel.from_module(V)
        d = describe_lyapunov(V)
        L = [[_fr(v) for v in row] for row in d.L.detach()]
        P = [[sum(L[i][k] * L[j][k] for k in range(2)) + (_fr(d.eps) if i == j else 0) for j in range(2)]
             for i in range(2)]
    else:  # a decimal P, stored in float64
        Pt = torch.tensor([[2.1, -0.3], [-0.3, 0.9]], dtype=F64)
        model = QuadraticModel.from_matrix(Pt)
        P = [[_fr(v) for v in row] for row in Pt]
    xb, fb, centre, radius, A = _cells_and_image(7)
    vx = model.bounds(xb)
    vx2, vf, sup_diff = model.pair(xb, fb)
    low = model.lower(xb, vx)
    for m in range(xb.M):
        vals = []
        for s in _points(2, xb.M, m):
            x = _x_at(centre, radius, m, s)
            y = [_band(fb, i, m, s)[0] for i in range(2)]  # fb has no deviation: y exactly
            vxe, vfe = _quad_exact(P, x), _quad_exact(P, y)
            for b, e in ((vx, vxe), (vx2, vxe), (vf, vfe)):
                _contains(b, 0, m, s, e)
            assert _fr(sup_diff[m]) >= vfe - vxe, m
            vals.append(vxe)
        assert _fr(low[m]) <= min(vals), m
    # tight at the point cell and at the origin (V = 0 there)
    lo, hi = vx.concretize()
    m = xb.M - 1
    e = _quad_exact(P, _x_at(centre, radius, m, [Fr(0)] * 2))
    assert float(hi[0, m] - lo[0, m]) <= 1e-12 * float(e)
    assert float(hi[0, 0]) <= 1.0 * float(radius[0].square().sum()) * 4  # small near 0: no inflated remainder
    assert float(low[0]) <= 0.0


def _softplus(x: float) -> mpmath.mpf:
    return mpmath.log1p(mpmath.exp(mpmath.mpf(x)))


def _icnn_g_exact(V: nldpc.ICNNLyapunov, x: list) -> tuple:
    """``g(x)`` and ``grad g(x)`` of the module's stored weights in 200-bit arithmetic, by forward mode
    (torch's convention at a kink: ``relu'(0) = 0``, ``leaky'(0) = slope``)."""
    d = describe_lyapunov(V)
    ap = dict(d.activation.params)
    Us = [[[_softplus(float(v)) for v in row] for row in raw.detach()] for raw in d.U_raw]

    def dact(v):
        if d.activation.name == "relu":
            return mpmath.mpf(1) if v > 0 else mpmath.mpf(0)
        if d.activation.name == "leaky_relu":
            return mpmath.mpf(1) if v > 0 else mpmath.mpf(ap["slope"])
        dd = mpmath.mpf(ap["d"])  # smooth_relu
        return mpmath.mpf(0) if v <= 0 else (v / dd if v < dd else mpmath.mpf(1))

    z, dz = None, None  # value and Jacobian (rows: units, cols: inputs)
    for i, lin in enumerate(d.W):
        W, b = lin.weight.detach(), lin.bias.detach()
        pre = [sum(mpmath.mpf(float(W[r, c])) * x[c] for c in range(d.nx)) + mpmath.mpf(float(b[r]))
               for r in range(W.shape[0])]
        dpre = [[mpmath.mpf(float(W[r, c])) for c in range(d.nx)] for r in range(W.shape[0])]
        if i > 0:
            U = Us[i - 1]
            pre = [pre[r] + sum(U[r][q] * z[q] for q in range(len(z))) for r in range(len(pre))]
            dpre = [[dpre[r][c] + sum(U[r][q] * dz[q][c] for q in range(len(z))) for c in range(d.nx)]
                    for r in range(len(pre))]
        if i == len(d.W) - 1:
            return pre[0], dpre[0]
        z = [_act_exact(d.activation.name, ap, mpmath.mpf(v)) for v in pre]
        dz = [[dact(pre[r]) * dpre[r][c] for c in range(d.nx)] for r in range(len(pre))]


def _icnn_exact(V: nldpc.ICNNLyapunov, y: list) -> mpmath.mpf:
    """``V(y)`` of the module's stored weights in 200-bit arithmetic (``grad g(0)`` by forward mode)."""
    d = describe_lyapunov(V)
    op = dict(d.out_activation.params) if d.out_activation is not None else {}
    g0, grad0 = _icnn_g_exact(V, [mpmath.mpf(0)] * d.nx)
    gy, _ = _icnn_g_exact(V, y)
    h = gy - g0
    if d.offset == "tangent":
        h -= sum(grad0[c] * y[c] for c in range(d.nx))
    out = _act_exact(d.out_activation.name, op, h)
    return out + mpmath.mpf(d.eps) * sum(v * v for v in y)


def _mpf(v: Fr) -> mpmath.mpf:
    return mpmath.mpf(v.numerator) / v.denominator


def _contains_mp(b: LinBounds, m: int, s, value) -> None:
    lo, hi = _band(b, 0, m, s)
    assert _mpf(lo) <= value <= _mpf(hi), (m, [float(v) for v in s], float(_mpf(lo) - value), float(_mpf(hi) - value))


@pytest.mark.parametrize(("act", "offset", "kink"), [("relu", "value", False), ("relu", "tangent", False),
                                                   ("smooth_relu", "tangent", False), ("smooth_relu", "value", False),
                                                   ("leaky_relu", "tangent", False), ("relu", "tangent", True),
                                                   ("leaky_relu", "tangent", True)])
def test_icnn_model_bands_lower_and_decrease_contain_the_exact_values(act, offset, kink):
    torch.manual_seed(11)
    V = nldpc.ICNNLyapunov(2, layers=2, width=3, eps=0.05, activation_name=act, smooth_d=0.3, offset=offset)
    with torch.no_grad():  # weights of both signs in W, kinks inside the cells
        for p in V.parameters():
            p.mul_(2.0)
        if kink:  # a unit exactly at its kink at 0: grad g(0) is known only within a wide interval
            V.W[0].bias[0] = 0.0
    V = V.eval()
    model = ICNNModel.from_module(V)
    xb, fb, centre, radius, _ = _cells_and_image(8)
    vx, vf, sup_diff = model.pair(xb, fb)
    vb = model.bounds(xb)
    low = model.lower(xb, vb)
    for m in range(xb.M):
        vals = []
        for s in _points(2, xb.M, m):
            x = [_mpf(v) for v in _x_at(centre, radius, m, s)]
            y = [_mpf(_band(fb, i, m, s)[0]) for i in range(2)]
            vxe, vfe = _icnn_exact(V, x), _icnn_exact(V, y)
            for b, e in ((vx, vxe), (vb, vxe), (vf, vfe)):
                _contains_mp(b, m, s, e)
            assert mpmath.mpf(float(sup_diff[m])) >= vfe - vxe, m
            vals.append(vxe)
        assert mpmath.mpf(float(low[m])) <= min(vals), m
    # the point cell: tight; the origin's cell: V(0) = 0 lies in the band and the floor is 0
    lo, hi = vb.concretize()
    m = xb.M - 1
    e = _icnn_exact(V, [mpmath.mpf(float(v)) for v in centre[m]])
    if not kink:  # (at a kink the tangent offset is only known within the wide interval of grad g(0))
        assert float(hi[0, m] - lo[0, m]) <= 1e-11 * (1 + float(e)), float(hi[0, m] - lo[0, m])
    assert float(low[0]) <= 0.0


def test_closed_loop_step_contains_the_exact_next_state_over_cells():
    # the whole step F(x) = A x + B u0(x) for every A, B in the plant radius: the exact map of the
    # float32 matrices and of the exact policy lies in the band at every sampled point
    plant = nldpc.LinearPlant([[1.1, 0.1], [0.0, 0.3]], [[0.1], [0.7]])
    pol = _make_policy("relu", "clamp", 9)
    cl = closed_loop_model(plant, pol)
    # (the last cell: x2 = 0, so the second row's A x is exact and only B's radius covers B u)
    centre = torch.tensor([[0.0, 0.0], [0.5, -0.4], [1e-3, 2e-3], [0.3, 0.0]], dtype=F64)
    radius = torch.tensor([[0.2, 0.2], [0.05, 0.3], [0.0, 0.0], [0.0, 0.0]], dtype=F64)
    xb = LinBounds.cells(centre, radius)
    _, _, nxt = cl.step(xb)
    stored = ([[_fr(v) for v in row] for row in plant.A.detach()], [[_fr(v) for v in row] for row in plant.B.detach()])
    decimal = ([[Fr("1.1"), Fr("0.1")], [Fr(0), Fr("0.3")]], [[Fr("0.1")], [Fr("0.7")]])  # what the user wrote
    for m in range(xb.M):
        for s in _points(2, xb.M, 20 + m):
            x = _x_at(centre, radius, m, s)
            _, _, u = _policy_exact(pol, x)
            for A, B in (stored, decimal):
                for i in range(2):
                    _contains(nxt, i, m, s, sum(A[i][j] * x[j] for j in range(2)) + B[i][0] * u[0])
    lo, hi = nxt.concretize()
    assert float((hi[:, 2] - lo[:, 2]).max()) <= 1e-6 * 2e-3  # a point: only the plant's float32 radius


def test_lyapunov_models_refuse_the_other_kind_by_name():
    icnn = nldpc.ICNNLyapunov(2, layers=1, width=2)
    quad = nldpc.QuadraticLyapunov(2)
    msg = r"^lyapunov: expected an nldpc\.{}, got {}$"
    with pytest.raises(UnsupportedModelError, match=msg.format("QuadraticLyapunov", "ICNNLyapunov")):
        QuadraticModel.from_module(icnn)
    with pytest.raises(UnsupportedModelError, match=msg.format("ICNNLyapunov", "QuadraticLyapunov")):
        ICNNModel.from_module(quad)
    with pytest.raises(UnsupportedModelError, match=r"convex, with a known structure\), got Linear$"):
        lyapunov_model(torch.nn.Linear(2, 1))
    assert lyapunov_model(quad).P.shape == (2, 2)


def _icnn_grad0_exact(V) -> list:
    """``grad g(0)`` of the module."""
    return _icnn_g_exact(V, [mpmath.mpf(0)] * V.nx)[1]


@pytest.mark.parametrize("act", ["relu", "leaky_relu", "smooth_relu"])
def test_icnn_gradient_at_zero_interval_contains_the_exact_gradient(act):
    # grad g(0) of the module's weights, and of the same module with two units exactly at their kink at
    # 0 (a zero bias in the first layer, and one in the second layer fed by it), where the slope is
    # only known to lie in [slope(0-), slope(0+)]: the interval (gc +- gr) must contain it, exactly
    torch.manual_seed(13)
    V = nldpc.ICNNLyapunov(2, layers=2, width=3, eps=0.05, activation_name=act, smooth_d=0.3, offset="tangent")
    with torch.no_grad():
        for p in V.parameters():
            p.mul_(2.0).add_(0.05)
    for kink in (False, True):
        if kink:
            with torch.no_grad():
                V.W[0].bias[0] = 0.0
        model = ICNNModel.from_module(V.eval())
        gc, gr = model.grad0
        exact = _icnn_grad0_exact(V)
        for j in range(2):
            assert mpmath.mpf(float(gc[j])) - mpmath.mpf(float(gr[j])) <= exact[j], (kink, j)
            assert exact[j] <= mpmath.mpf(float(gc[j])) + mpmath.mpf(float(gr[j])), (kink, j)
            assert float(gr[j]) >= 0
        if not kink:  # no kink: the interval is rounding-sized
            assert float(gr.max()) <= 1e-13 * (1 + float(gc.abs().max()))


def test_lower_floors_are_sound_and_tight_when_the_linear_bound_is_useless():
    # With a linear lower bound of -1e30, lower() returns its interval floor: eps sum_i min y_i^2 for the
    # ICNN, sum_k lam_k min (q_k' y)^2 minus the remainder for the quadratic model. On cells away from the
    # origin both are positive; they must stay below the exact minimum and within rounding of the floor.
    # (the last cell is a point with a zero coordinate: its interval is exactly [0, 0])
    centre = torch.tensor([[1.0, -2.0], [0.5, 0.3], [-0.2, 0.0], [3.0, 0.25], [0.0, 0.7]], dtype=F64)
    radius = torch.tensor([[0.1, 0.2], [0.05, 0.01], [0.1, 0.1], [0.5, 0.5], [0.0, 0.0]], dtype=F64)
    xb = LinBounds.cells(centre, radius)
    useless = LinBounds(torch.zeros(1, 3, 5, dtype=F64), torch.full((1, 3, 5), 1e30, dtype=F64))
    torch.manual_seed(2)
    icnn = ICNNModel.from_module(nldpc.ICNNLyapunov(2, layers=1, width=2, eps=0.3).eval())
    low = icnn.lower(xb, useless)
    for m in range(5):
        mins = []
        for j in range(2):
            lo, hi = _fr(centre[m, j]) - _fr(radius[m, j]), _fr(centre[m, j]) + _fr(radius[m, j])
            mins.append(Fr(0) if lo <= 0 <= hi else min(lo * lo, hi * hi))
        floor = _fr(icnn.eps) * sum(mins)
        assert _fr(low[m]) <= floor, m  # the learned part is >= 0: V >= eps ||y||^2 >= floor
        assert _fr(low[m]) >= floor * (1 - Fr(1, 10**12)), (m, float(low[m]), float(floor))
    Pt = torch.tensor([[2.0, 0.0], [0.0, 0.5]], dtype=F64)
    qm = QuadraticModel.from_matrix(Pt)
    low = qm.lower(xb, useless)
    for m in range(5):
        mins = []
        for j in range(2):
            lo, hi = _fr(centre[m, j]) - _fr(radius[m, j]), _fr(centre[m, j]) + _fr(radius[m, j])
            mins.append(Fr(0) if lo <= 0 <= hi else min(lo * lo, hi * hi))
        exact_min = 2 * mins[0] + Fr(1, 2) * mins[1]  # diagonal P: the minimum over the box, exactly
        assert _fr(low[m]) <= exact_min, m
        assert _fr(low[m]) >= exact_min * (1 - Fr(1, 10**9)) - Fr(1, 10**12), (m, float(low[m]), float(exact_min))


def test_unmodelled_activations_are_refused_with_the_exact_message():
    # the verifier models exactly the listed activations; every other one is refused, naming the part
    with pytest.raises(UnsupportedModelError) as e:
        ICNNModel.from_module(nldpc.ICNNLyapunov(2, layers=1, width=2, activation_name="softplus"))
    assert str(e.value) == (
        "lyapunov.act: the verifier does not model the activation 'softplus' (torch's softplus has a threshold "
        "that breaks exact convexity); expected exactly one of torch.nn.ReLU, nldpc SmoothReLU, torch.nn.LeakyReLU")
    V = nldpc.ICNNLyapunov(2, layers=1, width=2)
    V.act_out = torch.nn.LeakyReLU(0.1)
    with pytest.raises(UnsupportedModelError) as e:
        ICNNModel.from_module(V)
    assert str(e.value) == (
        "lyapunov.act_out (the outer s_out, >= 0 with s_out(0) = 0): the verifier does not model the activation "
        "'leaky_relu'; expected exactly one of torch.nn.ReLU, nldpc SmoothReLU")
    with pytest.raises(UnsupportedModelError) as e:
        PolicyModel.from_module(nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, activation_name="elu"))
    assert str(e.value) == ("policy.net: the verifier does not model the activation 'elu'; expected exactly one of "
                            "torch.nn.ReLU, torch.nn.LeakyReLU, nldpc SmoothReLU, torch.nn.Tanh")


def test_icnn_softplus_radius_covers_large_weights():
    # softplus(U_raw) for U_raw up to 19.9 (below torch's threshold of 20, where F.softplus is the
    # mathematical function): U grows to ~20, its float error to ~8 u, and the radius (8 u U) must
    # cover it exactly; a radius not proportional to U fails here
    V = nldpc.ICNNLyapunov(2, layers=2, width=3, eps=0.01)
    raws = torch.tensor([[0.3, 2.5, 5.5], [9.75, 10.1, 12.3], [15.3, 17.77, 19.9]])
    with torch.no_grad():
        V.U_raw[0].copy_(raws)
    U, Ur = ICNNModel.from_module(V).U[0]
    outside = 0
    for i in range(3):
        for j in range(3):
            t = _softplus(float(V.U_raw[0][i, j].detach()))
            u, r = mpmath.mpf(float(U[i, j])), mpmath.mpf(float(Ur[i, j]))
            assert u - r <= t <= u + r, (i, j)
            outside += abs(u - t) > 2.0**-53  # the float error exceeds u: a radius 8 u / U misses it
    assert outside > 0


def test_quadratic_model_from_a_list_of_decimals_and_refusal_of_singular_p():
    # a P given as Python floats means exactly those float64 values (not their float32 roundings)
    P = [[2.1, -0.3], [-0.3, 0.9]]
    model = QuadraticModel.from_matrix(P)
    assert model.P.dtype == F64 and model.Q.dtype == F64
    Pf = [[Fr(v) for v in row] for row in P]
    pts = torch.tensor([[1.0, 2.0], [-3.7, 0.1], [1e3, -1e3 / 3], [0.0, 0.7]], dtype=F64)  # (a zero end too)
    lo, hi = model.bounds(_point(pts)).concretize()
    for m in range(4):
        e = _quad_exact(Pf, [_fr(v) for v in pts[m]])
        assert _fr(lo[0, m]) <= e <= _fr(hi[0, m]), m
    with pytest.raises(UnsupportedModelError) as exc:
        QuadraticModel.from_matrix([[1.0, 0.0], [0.0, 0.0]])
    assert str(exc.value) == "quadratic V: P must be positive definite, eigenvalues [0.0, 1.0]"


def test_policy_without_biases_or_hidden_layers_and_a_refused_module():
    # no biases: the model's constants are exact zeros; no hidden layer: no activation to relax, the
    # first action is affine and its point enclosure is tight
    for kw in ({"layers": 1, "width": 3, "bias": False}, {"layers": 0, "width": 3}):
        torch.manual_seed(6)
        pol = nldpc.MLPPolicy(2, 1, 1, zero_at_origin=True, **kw).eval()
        model = PolicyModel.from_module(pol)
        pts = torch.tensor([[0.3, -0.1], [2.0, 5.0]], dtype=F64)
        raw, _ = model.bounds(_point(pts))
        lo, hi = raw.concretize()
        for m in range(2):
            _, e, _ = _policy_exact(pol, [_fr(v) for v in pts[m]])
            assert _fr(lo[0, m]) <= e[0] <= _fr(hi[0, m]), (kw, m)
            assert float(hi[0, m] - lo[0, m]) <= 1e-13 * (1 + abs(float(e[0])))
    # a module the description refuses is refused with the description's own message
    from nldpc.nn.describe import UndescribableModuleError

    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2)
    pol.net.register_forward_hook(lambda mod, inp, out: 3 * out)
    with pytest.raises(UndescribableModuleError) as ref:
        describe_policy(pol)
    with pytest.raises(UnsupportedModelError) as exc:
        PolicyModel.from_module(pol)
    assert str(exc.value) == str(ref.value) and str(exc.value)


def test_offset_enclosure_is_used_in_full_where_the_network_is_exact():
    # net(x) = relu(10 x1 + 1): at x1 = -1 the unit is off and net(x) = 0 exactly (a band of width 0),
    # while the enclosure of net(0) = 1 has a rounding-sized width. raw = net(x) - net(0) = -1 exactly:
    # only the whole interval of net(0) keeps the band around it (its upper end alone does not)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=1, zero_at_origin=True)
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[10.0, 0.0]]))
        pol.net[0].bias.fill_(1.0)
        pol.net[2].weight.fill_(1.0)
        pol.net[2].bias.fill_(0.0)
    model = PolicyModel.from_module(pol.eval())
    lo, hi = model.raw_bounds(_point(torch.tensor([[-1.0, 0.0], [-0.5, 3.0]], dtype=F64))).concretize()
    assert float(model.offset[1] - model.offset[0]) > 0  # the enclosure of net(0) is not a point
    for m in range(2):
        assert _fr(lo[0, m]) <= -1 <= _fr(hi[0, m]), m


@pytest.mark.parametrize("offset", ["value", "tangent"])
def test_icnn_offset_enclosure_is_used_in_full_where_the_network_is_exact(offset):
    # g(y) = U relu(10 y1 + 1) - 5 y1 with U = softplus(19.5): at y1 = -4 the unit is off and g(y) = 20 is
    # nearly exact, while the enclosure of g(0) = U has the width of U's radius. V(y) = g(y) - g(0) [- ...]
    # + eps |y|^2 lies in the band only if the whole interval of g(0) is used (found by a search over U,
    # the slope and y against mutmut's ICNNModel.learned 12; tests/MUTANTS.md)
    V = nldpc.ICNNLyapunov(2, layers=1, width=1, eps=1e-3, offset=offset)
    with torch.no_grad():
        V.W[0].weight.copy_(torch.tensor([[10.0, 0.0]]))
        V.W[0].bias.fill_(1.0)
        V.W[1].weight.copy_(torch.tensor([[-5.0, 0.0]]))
        V.W[1].bias.fill_(0.0)
        V.U_raw[0].fill_(19.5)
    model = ICNNModel.from_module(V.eval())
    pts = torch.tensor([[-4.0, 0.0], [-2.0, 0.0], [-7.0, 1.0]], dtype=F64)
    vb = model.bounds(_point(pts))
    for m in range(pts.shape[0]):
        _contains_mp(vb, m, [Fr(0), Fr(0)], _icnn_exact(V, [mpmath.mpf(float(v)) for v in pts[m]]))


def test_icnn_tangent_offset_uses_the_whole_enclosure_of_g0():
    # Two layers: z1 = relu(B) = B is constant (no input weights), z2 = relu(U0 z1 + 10 y1 + b1) with
    # b1 = 1 - U0 B, g = U1 z2. g(0) = U1 (U0 B + b1) ~ 1 carries the width of U0's radius times
    # B ~ 1e6 (about 1e-9), while grad g(0) = (10 U1, 0) is nearly exact. At y1 = -1 the unit is off,
    # g(y) = 0 exactly, and V(y) = g(y) - g(0) - grad g(0)' y ~ 9 lies in the band only if the offset
    # constant keeps the whole interval of g(0) (mutmut's ICNNModel.learned 17, 20, 21, 27:
    # the tangent offset with g(0) collapsed to one end; the slack of the gradient's radius, which
    # covered it in the one-layer test above, is here rounding-sized).
    V = nldpc.ICNNLyapunov(2, layers=2, width=1, eps=1e-3, offset="tangent")
    B = 72_000.0
    with torch.no_grad():
        V.W[0].weight.zero_()
        V.W[0].bias.fill_(B)
        V.U_raw[0].fill_(13.8)
        U0 = mpmath.log1p(mpmath.exp(mpmath.mpf(float(V.U_raw[0].item()))))
        V.W[1].weight.copy_(torch.tensor([[10.0, 0.0]]))
        V.W[1].bias.fill_(float(1 - U0 * B))
        V.W[2].weight.zero_()
        V.W[2].bias.zero_()
        V.U_raw[1].fill_(0.5413)
    pre0 = U0 * B + mpmath.mpf(float(V.W[1].bias.item()))
    assert 0.5 < pre0 < 1.5  # the unit is on at 0, off at y1 = -1
    model = ICNNModel.from_module(V.eval())
    width = float(model.g0[1] - model.g0[0])
    assert width > 1e-10  # the enclosure of g(0) is wide ...
    assert float(model.grad0[1].abs().max()) < 1e-12  # ... the gradient's is not
    pts = torch.tensor([[-1.0, 0.0], [-2.0, 0.5], [-1.5, -3.0]], dtype=F64)
    vb = model.bounds(_point(pts))
    for m in range(pts.shape[0]):
        _contains_mp(vb, m, [Fr(0), Fr(0)], _icnn_exact(V, [mpmath.mpf(float(v)) for v in pts[m]]))
