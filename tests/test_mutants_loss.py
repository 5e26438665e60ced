"""The NLDPC loss against formulas written out here, term by term (not rebuilt from its own terms).

A tiny linear problem with a linear policy ``u = K x`` and ``V(x) = x' P_V x`` is rolled out by
hand in float64; every term of the loss (paper eq. DPC, see ``loss.py`` and DESIGN.md section 2)
is computed from that hand-made trajectory and compared with the library's output. The
inputs are chosen so that every branch matters: some steps decrease and some do not, some
states lie inside the relative penalty's ball and some outside, ``T > 1`` (so ``1/(m T)`` and
``1/m`` differ), and the state and terminal sets are violated somewhere (the input box in a
variant with a smaller box, where the input penalty's sign in the total matters).

Also here: the config refuses ``decrease_rate = 1`` at the field, and the training problem
really is the state box shrunk by ``training_margin``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.run.config import ConfigError
from nldpc.run.experiment import training_problem
from nldpc.training.loss import decrease_penalty, nldpc_loss

F64 = torch.float64
A = [[1.1, 0.2], [0.0, 0.9]]
B = [[0.5], [1.0]]
K = [[-0.4, -0.6]]
P_V = [[1.0, 0.3], [0.3, 4.0]]
P_T = [[1.0, 0.0], [0.0, 2.0]]
X0 = [[1.0, -0.5], [0.2, 0.1], [-1.4, 1.2], [0.05, -0.02]]
T = 3


class _QuadV(torch.nn.Module):
    def __init__(self, P):
        super().__init__()
        self.P = torch.as_tensor(P, dtype=F64)

    def forward(self, x):
        return ((x @ self.P) * x).sum(-1)


@pytest.fixture
def f64():
    before = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    yield
    torch.set_default_dtype(before)


def _problem(**kw) -> nldpc.ControlProblem:
    args = dict(
        plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=2.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(1.5, 2), input_set=nldpc.Box.symmetric(0.3, 1),
        terminal_set=nldpc.Box.symmetric(0.2, 2), terminal_cost=np.array(P_T),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)),
        Q_V=3.0, Q_h=5.0, Q_g=7.0, Q_terminal=11.0, decrease_rate=0.3)
    args.update(kw)
    return nldpc.ControlProblem(**args)


def _policy(horizon: int = 1) -> nldpc.MLPPolicy:
    pol = nldpc.MLPPolicy(2, 1, horizon, layers=1, width=3, base_gains=np.array([K] * horizon))
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    return pol.eval()


def _by_hand():
    """The closed-loop rollout in plain numpy: x (m, T+1, 2), u (m, T, 1)."""
    An, Bn, Kn = np.array(A), np.array(B), np.array(K)
    xs = [np.array(X0)]
    us = []
    for _ in range(T):
        u = xs[-1] @ Kn.T
        us.append(u)
        xs.append(xs[-1] @ An.T + u @ Bn.T)
    return np.stack(xs, 1), np.stack(us, 1)


def _box_violation(z: np.ndarray, half: float) -> np.ndarray:
    r = np.maximum(np.concatenate([-half - z, z - half], -1), 0.0)
    return np.sqrt((r * r).sum(-1))


def _quad(z, P):
    return np.einsum("...i,ij,...j->...", z, np.array(P), z)


def _expected(rate: float, penalty: str, ball: float, u_half: float = 0.3) -> dict:
    x, u = _by_hand()
    m = x.shape[0]
    stage = 2.0 * (x[:, :-1] ** 2).sum(-1) + 0.5 * (u ** 2).sum(-1)  # Q_x = 2 I, Q_u = 0.5
    objective = (stage.sum() + _quad(x[:, -1], P_T).sum()) / (m * T)
    v = _quad(x, P_V)
    v_now, v_next = v[:, :-1], v[:, 1:]
    excess = np.maximum(v_next - (1.0 - rate) * v_now, 0.0)
    if penalty == "absolute":
        lyap = excess.mean()
    else:
        outside = np.linalg.norm(x[:, :-1], axis=-1) >= ball
        lyap = np.where(outside, excess / np.where(outside, v_now, 1.0), 0.0).mean()
    state = _box_violation(x[:, 1:], 1.5).mean()
    inp = _box_violation(u, u_half).mean()
    terminal = _box_violation(x[:, -1], 0.2).mean()
    total = objective + 3.0 * lyap + 5.0 * state + 7.0 * inp + 11.0 * terminal
    return dict(total=total, objective=objective, lyapunov=lyap, state=state, input=inp, terminal=terminal,
                excess=excess, v_now=v_now, x=x)


def _library(problem):
    terms, traj = nldpc_loss(problem, _policy(), _QuadV(P_V), torch.tensor(X0, dtype=F64),
                             rollout="closed_loop", steps=T)
    return terms, traj


def _close(a, b):
    assert float(torch.as_tensor(a).detach()) == pytest.approx(float(b), rel=1e-9, abs=1e-9)


def test_the_hand_rollout_is_the_library_rollout(f64):
    _, traj = _library(_problem())
    x, u = _by_hand()
    np.testing.assert_allclose(traj.x.detach().numpy(), x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(traj.u.detach().numpy(), u, rtol=1e-12, atol=1e-12)


def test_loss_absolute_penalty_matches_the_formulas(f64):
    exp = _expected(0.3, "absolute", 0.0)
    # Every branch is exercised: some steps decrease enough, some do not.
    strict = exp["excess"] > 0
    assert strict.any() and (~strict).any()
    terms, _ = _library(_problem())
    for name in ("objective", "lyapunov", "state", "input", "terminal", "total"):
        _close(getattr(terms, name), exp[name])
    # The rate matters here: (1 - rate) and (1 + rate) give different penalties.
    assert abs(_expected(0.3, "absolute", 0.0)["lyapunov"] - _expected(-0.3, "absolute", 0.0)["lyapunov"]) > 1e-3


def test_loss_input_penalty_enters_the_total_with_its_weight(f64):
    """With an input box of +-0.1 the inputs of the rollout violate it: Q_g * input is added."""
    exp = _expected(0.3, "absolute", 0.0, u_half=0.1)
    assert exp["input"] > 1e-3
    terms, _ = _library(_problem(input_set=nldpc.Box.symmetric(0.1, 1)))
    _close(terms.input, exp["input"])
    _close(terms.total, exp["total"])


def test_loss_default_rollout_is_the_papers_open_loop(f64):
    """Called without ``rollout``: the open-loop rollout over the horizon, as the paper trains."""
    pb = _problem(horizon=3)
    x0 = torch.tensor(X0, dtype=F64)
    default, traj = nldpc_loss(pb, _policy(3), _QuadV(P_V), x0)
    explicit, _ = nldpc_loss(pb, _policy(3), _QuadV(P_V), x0, rollout="open_loop")
    assert traj.steps == 3
    assert default.items() == explicit.items()
    closed, _ = nldpc_loss(pb, _policy(3), _QuadV(P_V), x0, rollout="closed_loop")
    assert closed.items() != default.items()  # the two rollouts differ, so the default is decided


def test_loss_refuses_an_unknown_rollout_by_name(f64):
    with pytest.raises(ValueError, match=r"training\.rollout: expected one of \('closed_loop', 'open_loop'\), "
                                         r"got 'closed'"):
        nldpc_loss(_problem(), _policy(), _QuadV(P_V), torch.tensor(X0, dtype=F64), rollout="closed")


def test_first_nonfinite_names_the_first_bad_component_before_the_total():
    from nldpc.training.loss import LossTerms

    def terms(**bad):
        vals = dict(total=1.0, objective=2.0, lyapunov=3.0, state=4.0, input=5.0, terminal=6.0, local=7.0, tangent=8.0)
        vals.update(bad)
        return LossTerms(**{k: torch.tensor(v) for k, v in vals.items()})

    assert terms().first_nonfinite() is None
    assert terms(total=math.nan).first_nonfinite() == "total"
    assert terms(total=math.inf, objective=math.nan).first_nonfinite() == "objective"
    assert terms(state=math.inf, terminal=-math.inf, total=math.nan).first_nonfinite() == "state"
    assert terms(terminal=math.nan).first_nonfinite() == "terminal"
    assert terms(local=math.inf).first_nonfinite() == "local"
    assert terms(local=math.nan, terminal=math.inf).first_nonfinite() == "terminal"
    assert terms(lyapunov=-math.inf).items()["lyapunov"] == -math.inf


def test_loss_objective_is_normalised_by_m_times_T(f64):
    terms, _ = _library(_problem(Q_V=0.0, Q_h=0.0, Q_g=0.0, Q_terminal=0.0))
    x, u = _by_hand()
    total_cost = (2.0 * (x[:, :-1] ** 2).sum() + 0.5 * (u ** 2).sum() + _quad(x[:, -1], P_T).sum())
    _close(terms.total, total_cost / (len(X0) * T))
    _close(terms.objective, total_cost / (len(X0) * T))


def test_loss_relative_penalty_matches_the_formulas(f64):
    ball = 0.3
    exp = _expected(0.3, "relative", ball)
    outside = np.linalg.norm(exp["x"][:, :-1], axis=-1) >= ball
    # The ball mask matters: states on both sides of it, with a penalty outside.
    assert outside.any() and (~outside).any()
    assert (exp["excess"][outside] > 0).any() and (exp["excess"][~outside] > 0).any()
    terms, _ = _library(_problem(decrease_penalty="relative", decrease_ball=ball))
    _close(terms.lyapunov, exp["lyapunov"])
    _close(terms.total, exp["total"])


def test_decrease_penalty_function_by_hand():
    """decrease_penalty on fixed tensors: (1 - rate), the ball mask and the mean over all entries."""
    pb = _problem(decrease_rate=0.25, decrease_penalty="relative", decrease_ball=1.0)
    v_now = torch.tensor([4.0, 2.0, 1.0, 0.5], dtype=F64)
    v_next = torch.tensor([3.5, 1.0, 2.0, 0.5], dtype=F64)
    x_now = torch.tensor([[2.0, 0.0], [0.0, 1.5], [0.5, 0.0], [0.1, 0.1]], dtype=F64)
    # excess = relu(v_next - 0.75 v_now) = [0.5, 0, 1.25, 0.125]; outside |x| >= 1: [T, T, F, F]
    want = (0.5 / 4.0 + 0.0) / 4
    _close(decrease_penalty(pb, v_now, v_next, x_now), want)
    pa = _problem(decrease_rate=0.25)
    _close(decrease_penalty(pa, v_now, v_next, x_now), (0.5 + 0.0 + 1.25 + 0.125) / 4)


# ---------------------------------------------------------------------------------------------
# Config: decrease_rate


def test_config_refuses_decrease_rate_one_at_the_field():
    with pytest.raises(ConfigError, match=r"objective\.decrease_rate: expected a number in \[0, 1\), got 1"):
        nldpc.config_from_dict(tiny_config_dict(objective={"decrease_rate": 1.0}))
    with pytest.raises(ConfigError, match=r"objective\.decrease_rate"):
        nldpc.config_from_dict(tiny_config_dict(objective={"decrease_rate": 1}))
    cfg = nldpc.config_from_dict(tiny_config_dict(objective={"decrease_rate": 0.999}))
    assert cfg.objective.decrease_rate == 0.999


# ---------------------------------------------------------------------------------------------
# Training margin


def test_training_problem_shrinks_every_finite_side_by_the_margin():
    box = nldpc.Box(torch.tensor([-2.0, -math.inf, -1.0]), torch.tensor([3.0, 1.0, math.inf]))
    pb = nldpc.ControlProblem(
        plant=nldpc.LinearPlant(np.eye(3) * 0.5, np.ones((3, 1))), horizon=1, Q_x=1.0, Q_u=1.0,
        state_set=box, input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((3,), -0.5), torch.full((3,), 0.5)))
    fit = training_problem(pb, 0.25)
    assert fit.state_set.lower.tolist() == [-1.75, -math.inf, -0.75]
    assert fit.state_set.upper.tolist() == [2.75, 0.75, math.inf]
    assert pb.state_set.lower.tolist() == [-2.0, -math.inf, -1.0]  # the real problem is untouched
    assert training_problem(pb, 0.0) is pb


def test_training_sees_the_shrunk_box(f64):
    """A state inside the real box but outside the shrunk one is penalised in training."""
    pb = _problem(Q_V=0.0, Q_g=0.0, Q_terminal=0.0, state_set=nldpc.Box.symmetric(1.5, 2))
    fit = training_problem(pb, 0.5)
    x0 = torch.tensor([[1.3, 0.0]], dtype=F64)  # x_1 = (A - ... ) x0 stays in [-1.5, 1.5] but not in [-1, 1]
    pol, V = _policy(), _QuadV(P_V)
    real, traj = nldpc_loss(pb, pol, V, x0, rollout="closed_loop", steps=1)
    shrunk, _ = nldpc_loss(fit, pol, V, x0, rollout="closed_loop", steps=1)
    x1 = traj.x[0, 1].detach().numpy()
    assert (np.abs(x1) <= 1.5).all() and (np.abs(x1) > 1.0).any()
    assert float(real.state.detach()) == pytest.approx(0.0, abs=1e-11)
    want = np.sqrt((np.maximum(np.abs(x1) - 1.0, 0.0) ** 2).sum())
    _close(shrunk.state, want)
