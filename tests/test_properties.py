"""Property-based tests (hypothesis) of the constraint sets, the rollouts and the statistical bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import nldpc
from nldpc.rollout import closed_loop, open_loop

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# The penalty ||ReLU(h)||_2 carries a floor of 1e-12 (a finite gradient at 0): violations
# below it are not resolved. Everything else is exact.
FLOOR = 1e-12

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False, width=32)


@st.composite
def boxes_and_points(draw):
    dim = draw(st.integers(1, 4))
    a = draw(st.lists(finite, min_size=dim, max_size=dim))
    b = draw(st.lists(finite, min_size=dim, max_size=dim))
    open_lo = draw(st.lists(st.booleans(), min_size=dim, max_size=dim))
    open_hi = draw(st.lists(st.booleans(), min_size=dim, max_size=dim))
    lo = [-math.inf if o else min(x, y) for x, y, o in zip(a, b, open_lo, strict=True)]
    hi = [math.inf if o else max(x, y) for x, y, o in zip(a, b, open_hi, strict=True)]
    n = draw(st.integers(1, 6))
    # Points near the bounds as well as anywhere: the boundary is where mistakes hide.
    near = st.sampled_from([v for v in lo + hi if math.isfinite(v)] or [0.0])
    z = draw(st.lists(st.lists(st.one_of(finite, near), min_size=dim, max_size=dim), min_size=n, max_size=n))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    return lo, hi, torch.tensor(z, dtype=dtype)


@SETTINGS
@given(boxes_and_points())
def test_box_violation_is_nonnegative_and_zero_exactly_inside(data):
    lo, hi, z = data
    box = nldpc.Box(torch.tensor(lo), torch.tensor(hi))
    v = box.violation(z)
    inside = box.contains(z)
    assert v.shape == inside.shape == z.shape[:1]
    assert torch.isfinite(v).all() and (v >= 0).all()
    assert (v[inside] == 0).all()
    # Outside: positive, unless every excess is below the floor; and it is the Euclidean excess.
    lo_t, hi_t = box.lower.to(z), box.upper.to(z)
    excess = torch.relu(torch.cat([lo_t - z, z - hi_t], -1))
    resolvable = ~inside & (excess.max(-1).values > FLOOR * 1e3)
    assert (v[resolvable] > 0).all()
    torch.testing.assert_close(v, excess.norm(dim=-1), rtol=1e-5, atol=2 * FLOOR)
    assert (box.contains(box.clamp(z))).all()


@SETTINGS
@given(st.integers(1, 3), st.integers(1, 4), st.data())
def test_polytope_violation_matches_its_membership(dim, n_h, data):
    G = torch.tensor(data.draw(arrays(np.float64, (n_h, dim), elements=st.floats(-3, 3))))
    g = torch.tensor(data.draw(arrays(np.float64, (n_h,), elements=st.floats(0, 3))))
    z = torch.tensor(data.draw(arrays(np.float64, (5, dim), elements=st.floats(-5, 5))))
    s = nldpc.InequalitySet(lambda x: x @ G.T - g, dim)
    v, inside = s.violation(z), s.contains(z)
    assert (v >= 0).all() and (v[inside] == 0).all()
    resolvable = (z @ G.T - g).max(-1).values > FLOOR * 1e3
    assert (v[resolvable] > 0).all() and not inside[resolvable].any()


class LinearFeedback(torch.nn.Module):
    """``u = K x`` as an N-step policy: ``[K x, K x, ...]``."""

    def __init__(self, K: np.ndarray, horizon: int) -> None:
        super().__init__()
        self.K, self.horizon = torch.as_tensor(K, dtype=torch.get_default_dtype()), horizon

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x @ self.K.T)[:, None, :].expand(-1, self.horizon, -1)

    def first_action(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)[:, 0]


@st.composite
def linear_systems(draw):
    nx, nu = draw(st.integers(1, 4)), draw(st.integers(1, 3))
    entries = st.floats(-1.0, 1.0, allow_nan=False, width=32)
    A = draw(arrays(np.float64, (nx, nx), elements=entries))
    B = draw(arrays(np.float64, (nx, nu), elements=entries))
    K = draw(arrays(np.float64, (nu, nx), elements=entries))
    x0 = draw(arrays(np.float64, (draw(st.integers(1, 5)), nx), elements=st.floats(-2, 2, width=32)))
    return A, B, K, x0, draw(st.integers(1, 8))


def _close(got: torch.Tensor, ref: np.ndarray) -> None:
    scale = max(1.0, float(np.abs(ref).max()))
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=1e-4, atol=1e-5 * scale)


@SETTINGS
@given(linear_systems())
def test_closed_loop_rollout_of_a_linear_plant_matches_numpy(system):
    A, B, K, x0, steps = system
    traj = closed_loop(nldpc.LinearPlant(A, B), LinearFeedback(K, 2), torch.tensor(x0, dtype=torch.float32), steps)
    xs, us, x = [x0], [], x0
    for _ in range(steps):
        u = x @ K.T
        x = x @ A.T + u @ B.T
        xs.append(x)
        us.append(u)
    assert traj.x.shape == (x0.shape[0], steps + 1, A.shape[0]) and traj.steps == steps
    _close(traj.x, np.stack(xs, 1))
    _close(traj.u, np.stack(us, 1))


@SETTINGS
@given(linear_systems())
def test_open_loop_rollout_of_a_linear_plant_matches_numpy(system):
    A, B, K, x0, horizon = system
    policy = LinearFeedback(K, horizon)  # the same input K x0 at every step, without feedback
    traj = open_loop(nldpc.LinearPlant(A, B), policy, torch.tensor(x0, dtype=torch.float32))
    u0, xs, x = x0 @ K.T, [x0], x0
    for _ in range(horizon):
        x = x @ A.T + u0 @ B.T
        xs.append(x)
    assert traj.u.shape == (x0.shape[0], horizon, B.shape[1])
    _close(traj.x, np.stack(xs, 1))


# --- statistical bounds (Theorem 1: Hoeffding; exact Clopper-Pearson) ------------------------

def _stat():
    mod = pytest.importorskip("nldpc.certificates")
    if not hasattr(mod, "clopper_pearson_lower"):
        mod = pytest.importorskip("nldpc.certificates.statistical")
    return mod


@st.composite
def trials(draw, max_m: int = 400):
    m = draw(st.integers(1, max_m))
    return draw(st.integers(0, m)), m, draw(st.floats(1e-6, 0.5))


@SETTINGS
@given(trials())
def test_bounds_lie_in_unit_interval_below_the_empirical_rate(t):
    stat = _stat()
    s, m, delta = t
    cp, h = stat.clopper_pearson_lower(s, m, delta), stat.hoeffding_lower(s, m, delta)
    assert 0.0 <= cp <= s / m <= 1.0
    assert h <= s / m and max(h, 0.0) <= 1.0  # Hoeffding's raw bound may be negative (vacuous)
    assert cp >= h - 1e-9  # the exact bound is never looser than Hoeffding's
    assert (cp > 0) == (s > 0)


@SETTINGS
@given(trials(), st.data())
def test_bounds_are_monotone(t, data):
    stat = _stat()
    s, m, delta = t
    cp, h = stat.clopper_pearson_lower, stat.hoeffding_lower
    if s < m:  # one more success: a higher bound
        assert cp(s + 1, m, delta) >= cp(s, m, delta) and h(s + 1, m, delta) >= h(s, m, delta)
    # The same successes among more trials: a lower bound; the same rate on more trials: a higher one.
    assert cp(s, m + 1, delta) <= cp(s, m, delta) and h(2 * s, 2 * m, delta) >= h(s, m, delta)
    # Less confidence (a larger delta): a higher bound.
    d2 = data.draw(st.floats(delta, 0.9))
    assert cp(s, m, d2) >= cp(s, m, delta) * (1 - 1e-9) and h(s, m, d2) >= h(s, m, delta)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 40), st.floats(0.01, 0.99), st.floats(0.01, 0.3))
def test_bounds_cover_the_true_probability_with_the_stated_confidence(m, p, delta):
    """P(bound > p) <= delta, by exact enumeration of the binomial outcomes."""
    stat = _stat()
    k = np.arange(m + 1)
    log_pmf = np.array([math.lgamma(m + 1) - math.lgamma(i + 1) - math.lgamma(m - i + 1) for i in k])
    pmf = np.exp(log_pmf + k * math.log(p) + (m - k) * math.log1p(-p))
    for bound in (stat.clopper_pearson_lower, stat.hoeffding_lower):
        wrong = sum(pmf[i] for i in k if bound(int(i), m, delta) > p)
        assert wrong <= delta * (1 + 1e-9), bound.__name__


@settings(max_examples=25, deadline=None)
@given(st.floats(0.5, 0.995), st.floats(1e-6, 0.2), st.integers(0, 3))
def test_samples_needed_is_the_smallest_sufficient_sample(kappa, delta, failures):
    stat = _stat()
    n = stat.samples_needed(kappa, delta, failures=failures)
    assert stat.clopper_pearson_lower(n.clopper_pearson - failures, n.clopper_pearson, delta) >= kappa
    if n.clopper_pearson - 1 > failures:
        assert stat.clopper_pearson_lower(n.clopper_pearson - 1 - failures, n.clopper_pearson - 1, delta) < kappa
    if n.hoeffding is not None:
        assert stat.hoeffding_lower(n.hoeffding - failures, n.hoeffding, delta) >= kappa
        assert n.hoeffding >= n.clopper_pearson
