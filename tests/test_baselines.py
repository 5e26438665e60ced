"""Tests of the numerical baselines on the constrained (unstable) double integrator."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("scipy")
pytest.importorskip("clarabel")
pytest.importorskip("osqp")

from nldpc.baselines import ClippedLQR, LinearMPC, optimal_costs  # noqa: E402
from nldpc.baselines import optimal as optimal_mod  # noqa: E402
from nldpc.lqr import lqr_gain  # noqa: E402

A = np.array([[1.2, 1.0], [0.0, 1.0]])
B = np.array([[1.0], [0.5]])
Q_X = 5.0 * np.eye(2)
Q_U = 0.5 * np.eye(1)
BOX = {
    "x_lb": np.full(2, -10.0),
    "x_ub": np.full(2, 10.0),
    "u_lb": np.full(1, -1.0),
    "u_ub": np.full(1, 1.0),
}
KW = {"Q_x": Q_X, "Q_u": Q_U, **BOX}


def grid(half_width: float, n: int = 41) -> np.ndarray:
    """``n x n`` grid over ``|x_i| <= half_width``, shape (n * n, 2)."""
    g = np.linspace(-half_width, half_width, n)
    return np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)


def trajectory_cost(X: np.ndarray, U: np.ndarray) -> float:
    """``sum_k x_k' Q_x x_k + u_k' Q_u u_k`` over the ``len(U)`` steps of a trajectory."""
    Xs = X[: len(U)]
    return float(np.einsum("ki,ij,kj->", Xs, Q_X, Xs) + np.einsum("ki,ij,kj->", U, Q_U, U))


def clipped_lqr_rollout(policy: ClippedLQR, x0: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    X = np.empty((steps + 1, 2))
    U = np.empty((steps, 1))
    X[0] = x0
    for k in range(steps):
        U[k] = policy(X[k])
        X[k + 1] = A @ X[k] + B @ U[k]
    return X, U


@pytest.fixture(scope="module")
def lqr() -> ClippedLQR:
    return ClippedLQR.from_plant(A, B, Q_x=Q_X, Q_u=Q_U, u_lb=BOX["u_lb"], u_ub=BOX["u_ub"])


# --------------------------------------------------------------------------- optimal_costs


def test_near_origin_matches_unconstrained_lqr(lqr: ClippedLQR) -> None:
    x0 = np.array([[0.5, -0.5], [0.1, 0.2], [-0.3, 0.1], [0.0, 0.0]])
    res = optimal_costs(A, B, x0, **KW)
    assert res.steps == 50  # solve_time_s is wall-clock: not asserted
    assert res.feasible.shape == (4,) and res.feasible.dtype == bool and res.feasible.all()
    assert res.cost.shape == (4,) and res.first_input.shape == (4, 1)
    # No constraint is active: the optimal input is the LQR input and the cost is x0' P x0
    # (the terminal constraint x_50 = 0 costs a negligible tail).
    assert np.all(np.abs(x0 @ lqr.K.T) < 1.0)
    lqr_cost = np.einsum("ki,ij,kj->k", x0, lqr.P, x0)
    np.testing.assert_allclose(res.cost, lqr_cost, rtol=1e-3, atol=1e-8)
    np.testing.assert_allclose(res.first_input, x0 @ lqr.K.T, atol=1e-4)
    assert res.cost[-1] == pytest.approx(0.0, abs=1e-8)


def test_single_state_and_x0_term_included() -> None:
    x0 = np.array([0.5, -0.5])
    one = optimal_costs(A, B, x0, **KW)
    assert one.feasible.shape == (1,)
    # The cost includes x_0' Q_x x_0 on top of the cost-to-go from x_1 under u_0.
    x1 = A @ x0 + B @ one.first_input[0]
    rest = optimal_costs(A, B, x1, steps=49, **KW)
    expected = x0 @ Q_X @ x0 + one.first_input[0] @ Q_U @ one.first_input[0] + rest.cost[0]
    assert one.cost[0] == pytest.approx(expected, rel=1e-6)


def test_states_that_cannot_be_stopped_are_infeasible() -> None:
    # From [9, 9]: x1+ = 1.2*9 + 9 + u >= 18.8 > 10 whatever u, so already x_1 leaves the box;
    # [-9, -9] is its mirror image. [-9, 9] is certified infeasible by the solver: x2 can only
    # change by 0.5 per step while x1 = 1.2 x1 + x2 + u is driven up by the large x2.
    x0 = np.array([[9.0, 9.0], [-9.0, -9.0], [-9.0, 9.0], [9.0, -9.0]])
    res = optimal_costs(A, B, x0, **KW)
    assert not res.feasible.any()
    assert np.isnan(res.cost).all() and np.isnan(res.first_input).all()


def test_initial_state_itself_is_not_constrained() -> None:
    # x0 lies outside the box, but u_0 = -1 brings it to (9.5, -5), from which the origin is reachable.
    x0 = np.array([12.5, -4.5])
    res = optimal_costs(A, B, x0[None, :], **KW)
    assert res.feasible[0]
    x1 = A @ x0 + B @ res.first_input[0]
    assert np.abs(x1).max() <= 10.0 + 1e-6
    assert np.abs(res.first_input).max() <= 1.0 + 1e-6


def test_optimal_cost_below_clipped_lqr(lqr: ClippedLQR) -> None:
    states = grid(4.0, 11)
    res = optimal_costs(A, B, states, **KW)
    compared = 0
    for i, x0 in enumerate(states):
        X, U = clipped_lqr_rollout(lqr, x0, 50)
        if np.abs(X[1:]).max() > 10.0 or np.abs(X[-1]).max() > 1e-6:
            continue  # clipped LQR leaves the box or does not reach the origin
        assert res.feasible[i]
        cost = trajectory_cost(X, U)
        assert res.cost[i] <= cost * (1 + 1e-7) + 1e-7
        compared += 1
    assert compared >= 50


def test_unexpected_clarabel_status_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    def fake_solve(self, x0):
        return "MaxIterations", np.zeros(self.qp.nz)

    monkeypatch.setattr(optimal_mod._ClarabelHorizonQP, "solve", fake_solve)
    monkeypatch.setattr(optimal_mod, "_KKT_MAX", 0)  # every state to Clarabel
    with pytest.raises(RuntimeError, match=r"state 0 .*MaxIterations"):
        optimal_costs(A, B, np.array([[0.5, -0.5]]), **KW)


def test_states_with_no_active_bound_skip_the_solver_and_get_its_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the equality-constrained optimum keeps every bound it is the QP's optimum: the
    verdicts are Clarabel's, the costs and first inputs its own to its tolerance, on a grid that
    holds interior states, states with active bounds and infeasible ones."""
    x0 = grid(4.0, 21)
    calls = {"n": 0}
    solve = optimal_mod._ClarabelHorizonQP.solve

    def counting(self, x):
        calls["n"] += 1
        return solve(self, x)

    monkeypatch.setattr(optimal_mod._ClarabelHorizonQP, "solve", counting)
    fast = optimal_costs(A, B, x0, **KW)
    screened = x0.shape[0] - calls["n"]
    qp = optimal_mod._build_horizon_qp(A, B, steps=50, Q_N=None, **KW)
    Z, inside = optimal_mod._unconstrained(qp, x0)
    monkeypatch.setattr(optimal_mod, "_KKT_MAX", 0)
    ref = optimal_costs(A, B, x0, **KW)
    assert 0 < screened < int(ref.feasible.sum())  # some states skip the solver, not every feasible one
    assert 0 < ref.feasible.mean() < 1  # the grid has infeasible states too
    np.testing.assert_array_equal(fast.feasible, ref.feasible)
    ok = ref.feasible
    np.testing.assert_allclose(fast.cost[ok], ref.cost[ok], rtol=1e-6)
    np.testing.assert_allclose(fast.first_input[ok], ref.first_input[ok], atol=1e-5)
    # The screened states' answers are exact: their inputs keep the box (with the screen's margin).
    assert int(inside.sum()) == screened
    assert (np.abs(Z[inside][:, :50]) <= 1.0 - 1e-6).all()


def test_the_screen_checks_the_bounds() -> None:
    """A state whose unconstrained optimum breaks the input bound is not screened (it is feasible:
    its cost is the constrained one, higher)."""
    qp = optimal_mod._build_horizon_qp(A, B, steps=50, Q_N=None, **KW)
    x0 = np.array([[0.2, -0.1], [3.0, -1.0]])
    Z, inside = optimal_mod._unconstrained(qp, x0)
    assert inside.tolist() == [True, False]
    assert np.abs(Z[1, :50]).max() > 1.0
    res = optimal_costs(A, B, x0, **KW)
    assert res.feasible.tolist() == [True, True]
    free = float(np.einsum("i,ij,j->", Z[1], qp.P.toarray() + np.triu(qp.P.toarray(), 1).T, Z[1])) / 2
    assert res.cost[1] > free + x0[1] @ Q_X @ x0[1]


def test_missing_optional_dependency_message() -> None:
    with pytest.raises(ImportError, match=r"pip install 'nldpc\[baselines\]'"):
        optimal_mod._require("nldpc_no_such_solver.sub", "this baseline")


def test_bad_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="x0"):
        optimal_costs(A, B, np.zeros((3, 3)), **KW)
    with pytest.raises(ValueError, match="origin"):
        optimal_costs(A, B, np.zeros((1, 2)), **{**KW, "x_lb": np.array([1.0, -1.0])})


@pytest.mark.parametrize(
    ("half_width", "low", "high"),
    [(2.0, 1.0, 1.0), (4.0, 0.6, 0.85), (10.0, 0.2, 0.32)],
)
def test_fraction_of_stabilizable_states(half_width: float, low: float, high: float) -> None:
    # Measured on the 41 x 41 grid: 100 % of |x_i| <= 2, 69.8 % of |x_i| <= 4, 26.6 % of |x_i| <= 10.
    states = grid(half_width)
    res = optimal_costs(A, B, states, **KW)
    assert low <= res.fraction_feasible <= high
    # The problem is symmetric under x -> -x: so are the feasible set and the cost.
    mirrored = res.feasible[::-1]  # the grid is symmetric: row i mirrors row n*n - 1 - i
    np.testing.assert_array_equal(res.feasible, mirrored)
    both = res.feasible & mirrored
    np.testing.assert_allclose(res.cost[both], res.cost[::-1][both], rtol=1e-5)


# --------------------------------------------------------------------------- ClippedLQR


def test_clipped_lqr(lqr: ClippedLQR) -> None:
    K, P = lqr_gain(A, B, Q_X, Q_U)
    np.testing.assert_allclose(lqr.K, K)
    np.testing.assert_allclose(lqr.P, P)
    x = np.array([[0.1, -0.2], [5.0, 5.0], [-5.0, -5.0]])
    u = lqr(x)
    assert u.shape == (3, 1)
    np.testing.assert_allclose(u[0], K @ x[0])
    np.testing.assert_allclose(u[1:, 0], [-1.0, 1.0])
    assert lqr(x[0]).shape == (1,)
    np.testing.assert_allclose(lqr(x[0]), u[0])


# --------------------------------------------------------------------------- LinearMPC


def make_mpc(**overrides) -> LinearMPC:
    return LinearMPC(A, B, horizon=10, **{**KW, **overrides})


@pytest.mark.parametrize("x0", [[3.0, -2.0], [-4.0, 3.0], [0.5, -0.5]])
def test_mpc_rollout_from_feasible_state(x0: list[float]) -> None:
    x0 = np.asarray(x0)
    mpc = make_mpc()
    X, U, times = mpc.rollout(x0, 50)
    assert X.shape == (51, 2) and U.shape == (50, 1) and times.shape == (50,)
    # The returned times are exactly the ones the controller recorded (their values are wall-clock).
    assert len(mpc.step_times) == 50 and np.array_equal(times, np.asarray(mpc.step_times))
    assert np.abs(U).max() <= 1.0
    assert np.abs(X).max() <= 10.0 + 1e-6
    assert np.abs(X[-1]).max() < 1e-6
    assert mpc.infeasible_steps == 0 and mpc.failed_steps == 0
    best = optimal_costs(A, B, x0, tol=1e-9, **KW)
    assert best.feasible[0]
    assert trajectory_cost(X, U) >= best.cost[0] - 1e-6


def test_mpc_reset_makes_rollouts_repeatable() -> None:
    mpc = make_mpc()
    X1, U1, _ = mpc.rollout(np.array([2.0, 2.0]), 30)
    mpc.rollout(np.array([-3.0, 1.0]), 10)
    X2, U2, _ = mpc.rollout(np.array([2.0, 2.0]), 30)
    np.testing.assert_array_equal(U1, U2)
    np.testing.assert_array_equal(X1, X2)


def test_mpc_clarabel_fallback_gives_the_same_inputs() -> None:
    x0 = np.array([3.0, -2.0])
    X_ref, U_ref, _ = make_mpc().rollout(x0, 40)
    # One OSQP iteration from a cold start cannot solve the QP, so the first step goes to Clarabel.
    # Later, once no constraint is active, the shifted warm start is already optimal and a single
    # OSQP iteration suffices.
    crippled = make_mpc(max_iter=1)
    crippled.step(x0)
    assert crippled.clarabel_fallbacks == 1
    X, U, _ = crippled.rollout(x0, 40)
    assert crippled.clarabel_fallbacks >= 2
    assert crippled.infeasible_steps == 0 and crippled.failed_steps == 0
    np.testing.assert_allclose(U, U_ref, atol=1e-4)
    np.testing.assert_allclose(X, X_ref, atol=1e-4)


def test_mpc_infeasible_state_returns_clipped_lqr(lqr: ClippedLQR) -> None:
    mpc = make_mpc()
    x = np.array([9.0, 9.0])  # x_1 leaves the box whatever u_0 (see above)
    u = mpc.step(x)
    assert u.shape == (1,)
    np.testing.assert_allclose(u, lqr(x))
    assert mpc.infeasible_steps == 1 and mpc.clarabel_fallbacks == 1
    # Back in the feasible region, the MPC solves again with OSQP.
    mpc.step(np.array([0.5, -0.5]))
    assert mpc.infeasible_steps == 1 and mpc.clarabel_fallbacks == 1


def _screen_against_clarabel(monkeypatch, x0, **kw):
    """``optimal_costs`` with the screen and with every state sent to Clarabel, side by side."""
    fast = optimal_costs(A, B, x0, **kw)
    with monkeypatch.context() as m:
        m.setattr(optimal_mod, "_KKT_MAX", 0)
        ref = optimal_costs(A, B, x0, **kw)
    np.testing.assert_array_equal(fast.feasible, ref.feasible)
    ok = ref.feasible
    np.testing.assert_allclose(fast.cost[ok], ref.cost[ok], rtol=1e-6)
    np.testing.assert_allclose(fast.first_input[ok], ref.first_input[ok], atol=1e-5)
    return fast


def test_the_screen_is_the_optimum_for_a_full_state_weight(monkeypatch: pytest.MonkeyPatch) -> None:
    # A Q_x with off-diagonal entries: the QP's P is stored as its upper triangle, and the screen's
    # Hessian must add the strict upper triangle's transpose once (mutmut _unconstrained 17, 21, 22:
    # a wrong Hessian that a diagonal Q_x cannot tell from the right one).
    qx = np.array([[5.0, 2.0], [2.0, 3.0]])
    kw = {**KW, "Q_x": qx}
    x0 = grid(1.0, 9)
    qp = optimal_mod._build_horizon_qp(A, B, steps=50, Q_N=None, **kw)
    assert int(optimal_mod._unconstrained(qp, x0)[1].sum()) > 20  # the screen answers most of them
    _screen_against_clarabel(monkeypatch, x0, **kw)


def test_the_screen_with_unbounded_states(monkeypatch: pytest.MonkeyPatch) -> None:
    # Only the input is bounded (the states' box infinite): the screen's margins of the infinite
    # bounds are finite (mutmut _unconstrained 54, 70 fail there) and its verdicts Clarabel's.
    kw = {**KW, "x_lb": [-np.inf, -np.inf], "x_ub": [np.inf, np.inf]}
    x0 = grid(4.0, 9)
    qp = optimal_mod._build_horizon_qp(A, B, steps=50, Q_N=None, **kw)
    Z, inside = optimal_mod._unconstrained(qp, x0)
    assert 0 < int(inside.sum()) < x0.shape[0]
    _screen_against_clarabel(monkeypatch, x0, **kw)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_the_screen_refuses_an_optimum_just_outside_a_bound(side: float) -> None:
    # The unconstrained optimum is linear in x0: scaled so that its largest input is 1 + 1e-7 (just
    # outside |u| <= 1, closer than the screen's margin of 1e-6), it must go to the solver; scaled
    # to 1 - 1e-5 it is screened (mutmut _unconstrained 80, 82: the margin added on the wrong side).
    qp = optimal_mod._build_horizon_qp(A, B, steps=50, Q_N=None, **KW)
    d = side * np.array([[0.3, -0.7]])  # the mirror image reaches the lower bound
    Z, _ = optimal_mod._unconstrained(qp, d)
    u = Z[0, :50]
    k = int(np.argmax(side * u))
    assert side * u[k] > 0
    for target, screened in ((1.0 + 1e-7, False), (1.0 - 1e-5, True)):
        x0 = d * (target / (side * u[k]))
        Zs, inside = optimal_mod._unconstrained(qp, x0)
        assert abs(side * Zs[0, k] - target) < 1e-9
        assert bool(inside[0]) is screened, target
