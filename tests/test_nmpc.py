"""The nonlinear MPC baseline (SQP on torch Jacobians, OSQP) and ``nldpc evaluate --against mpc`` with it."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import nldpc
from conftest import DI_A, DI_B
from nldpc.baselines import ClippedLQR, LinearMPC, NonlinearMPC
from nldpc.cli import main
from nldpc.comparison import compare

ROOT = Path(__file__).resolve().parents[1]
PEND = {"Q_x": np.diag([10.0, 1.0]), "Q_u": np.eye(1), "x_lb": np.array([-1.0, -4.0]),
        "x_ub": np.array([1.0, 4.0]), "u_lb": np.array([-6.0]), "u_ub": np.array([6.0])}


def _pendulum():
    spec = importlib.util.spec_from_file_location("suite_pendulum", ROOT / "configs" / "suite" / "pendulum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_plant()


def _np_step(plant):
    def step(x, u):
        with torch.no_grad():
            return plant.step(torch.as_tensor(x, dtype=torch.float32),
                              torch.as_tensor(u, dtype=torch.float32)).double().numpy()
    return step


def _cost(X, U, kw):
    return (np.einsum("mki,ij,mkj->m", X[:, :-1], kw["Q_x"], X[:, :-1])
            + np.einsum("mki,ij,mkj->m", U, kw["Q_u"], U))


def test_pendulum_nmpc_stabilizes_and_costs_no_more_than_lqr():
    plant = _pendulum()
    A, B = plant.linearization()
    mpc = NonlinearMPC(plant.step, A, B, horizon=10, dtype=torch.float32, **PEND)
    step = _np_step(plant)
    # Seeded states, the larger ones where the torque limit (6 N m < m g l) is active for the LQR.
    x0 = np.vstack([np.random.default_rng(0).uniform([-0.2, -0.3], [0.2, 0.3], size=(3, 2)),
                    [[0.4, 0.3], [-0.45, -0.2], [0.3, 0.6]]])
    X, U = mpc.closed_loop(x0, 60, step)
    assert np.abs(X[:, -1]).max() < 0.01  # every state brought to the origin
    assert (np.abs(X) <= PEND["x_ub"] + 1e-6).all() and (np.abs(U) <= 6.0).all()  # symmetric boxes
    assert np.abs(U[3:, 0]).max() > 5.9  # the torque bound is reached
    assert mpc.infeasible_steps == mpc.failed_steps == mpc.unconverged_steps == 0
    lqr = ClippedLQR.from_plant(A, B, **{k: PEND[k] for k in ("Q_x", "Q_u", "u_lb", "u_ub")})
    XL, UL = np.empty_like(X), np.empty_like(U)
    XL[:, 0] = x0
    for k in range(60):
        UL[:, k] = lqr(XL[:, k])
        XL[:, k + 1] = step(XL[:, k], UL[:, k])
    c_mpc, c_lqr = _cost(X, U, PEND), _cost(XL, UL, PEND)
    assert (c_mpc <= c_lqr * (1 + 1e-6)).all() and c_mpc.sum() < c_lqr.sum()  # 1e-6: QP tolerance
    # One state at a time (as deployed, warm-started along its closed loop) gives the same inputs.
    mpc.reset()
    xk = x0[3]
    for k in range(5):
        u = mpc.step(xk)
        assert np.allclose(u, U[3, k], atol=1e-4)
        xk = step(xk[None], u[None])[0]
    assert len(mpc.step_times) == 5


def test_on_a_linear_plant_it_is_the_linear_mpc():
    """Same QP when f is linear: the SQP converges in one step to LinearMPC's inputs, constraints active."""
    A, B = np.array(DI_A), np.array(DI_B)
    kw = {"Q_x": 5 * np.eye(2), "Q_u": 0.5 * np.eye(1), "x_lb": np.array([-10.0, -2.0]),
          "x_ub": np.array([10.0, 2.0]), "u_lb": np.array([-1.0]), "u_ub": np.array([1.0])}
    At, Bt = torch.tensor(DI_A, dtype=torch.float64), torch.tensor(DI_B, dtype=torch.float64)
    nmpc = NonlinearMPC(lambda x, u: x @ At.T + u @ Bt.T, A, B, horizon=8, **kw)
    lmpc = LinearMPC(A, B, horizon=8, **kw)
    x = np.array([[1.0, 0.5], [-1.5, 0.8], [0.5, -0.5], [1.5, 0.0], [-1.0, -1.0]])
    u, _, ok = nmpc.solve(x)
    assert ok.all() and np.abs(u).max() == pytest.approx(1.0)  # the input bound is active
    for i in range(len(x)):
        lmpc.reset()
        assert np.allclose(u[i], lmpc.step(x[i]), atol=1e-4)


def test_infeasible_states_are_reported_and_get_the_clipped_lqr():
    A, B = np.array(DI_A), np.array(DI_B)
    kw = {"Q_x": 5 * np.eye(2), "Q_u": 0.5 * np.eye(1), "x_lb": np.full(2, -10.0), "x_ub": np.full(2, 10.0),
          "u_lb": np.array([-1.0]), "u_ub": np.array([1.0])}
    At, Bt = torch.tensor(DI_A, dtype=torch.float64), torch.tensor(DI_B, dtype=torch.float64)
    nmpc = NonlinearMPC(lambda x, u: x @ At.T + u @ Bt.T, A, B, horizon=5, **kw)
    x = np.array([[9.5, 9.5], [0.5, 0.0]])  # the first leaves the box whatever |u| <= 1 does
    u, _, ok = nmpc.solve(x)
    assert ok.tolist() == [False, True] and nmpc.infeasible_steps == 1 and nmpc.failed_steps == 0
    assert np.allclose(u[0], nmpc.lqr(x[:1])[0])


def _pendulum_problem():
    plant = _pendulum()
    return nldpc.ControlProblem(
        plant=plant, horizon=1, Q_x=np.diag([10.0, 1.0]), Q_u=1.0, state_set=nldpc.Box([-1.0, -4.0], [1.0, 4.0]),
        input_set=nldpc.Box.symmetric(6.0, 1),
        initial_states=nldpc.UniformStates(torch.tensor([-0.5, -1.0]), torch.tensor([0.5, 1.0])))


def test_compare_on_a_nonlinear_plant_uses_the_nonlinear_mpc_as_reference():
    from test_comparison import _lqr_policy

    problem = _pendulum_problem()
    x0 = torch.tensor([[0.2, -0.1], [-0.3, 0.4], [0.45, 1.0]])  # the last falls: 6 N m cannot stop it
    comp = compare(problem, _lqr_policy(problem), nldpc.QuadraticLyapunov(2), x0, against=("lqr", "mpc"),
                   steps=40, timed_states=1)
    assert comp.reference == "nonlinear mpc" and comp.n_stabilizable == 2
    assert comp["mpc"].cost_ratio == pytest.approx(1.0) and comp["mpc"].label.startswith("nonlinear MPC")
    # The policy is the clipped LQR: its cost ratio is the LQR's, finite and >= 1 (barely).
    assert comp["policy"].cost_ratio == pytest.approx(comp["lqr"].cost_ratio, rel=1e-5)
    assert 1.0 <= comp["lqr"].cost_ratio < 1.01
    assert comp["mpc"].timed_steps == 40 and "infeasible QPs (clipped LQR applied): " in comp["mpc"].notes


def test_cli_evaluate_against_mpc_on_a_nonlinear_run(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)  # the plant file is named relative to the repository root
    cfg = tmp_path / "pend.toml"
    cfg.write_text("""
name = "pend_tiny"
recipe = "fixed"
[plant]
type = "python"
factory = "configs/suite/pendulum.py:make_plant"
[constraints]
x_min = [-1.0, -4.0]
x_max = [1.0, 4.0]
u_min = -6.0
u_max = 6.0
[objective]
horizon = 3
Q_x = [10.0, 1.0]
Q_u = 0.1
terminal_cost = "dare"
[initial_states]
distribution = "uniform"
low = [-0.3, -0.5]
high = [0.3, 0.5]
n_train = 16
n_dev = 8
n_test = 0
[policy]
layers = 1
width = 4
saturation = "clamp"
zero_at_origin = true
base = "lqr"
[lyapunov]
type = "quadratic"
[training]
epochs = 1
rollout = "closed_loop"
rollout_steps = 5
[evaluation]
count = 6
regions = [{lower = [-0.3, -0.5], upper = [0.3, 0.5]}]
steps = 60
""")
    run = tmp_path / "run"
    assert main(["--threads", "1", "train", str(cfg), "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--trust-plant-code", "--against", "mpc", "--mpc-horizon", "5",
                 "--timed-states", "1"]) == 0
    out = capsys.readouterr().out
    assert "mpc N=5" in out and "n/a" not in out.split("\n")[1]  # the policy's row has a cost ratio
    comp = json.loads((run / "comparison.json").read_text())["comparison"]["x in [-0.3, 0.3] x [-0.5, 0.5]"]
    assert comp["reference"] == "nonlinear mpc" and comp["n_stabilizable"] == 6
    policy, mpc = comp["controllers"]
    assert np.isfinite(policy["cost_ratio"]) and 0.9 < policy["cost_ratio"] < 2.0
    assert mpc["cost_ratio"] == pytest.approx(1.0) and mpc["step_median_s"] > 0 and mpc["timed_steps"] == 60
    # The report shows the comparison, with what the ratios are taken against.
    from nldpc.report import write_report

    rep = write_report(nldpc.load(run, trust_code=True), figures=False, html=False)
    text = rep.markdown.read_text()
    assert "## Comparison with baselines" in text and "the nonlinear MPC's closed-loop cost" in text
    assert "nonlinear MPC (SQP with OSQP, N = 5)" in text


def test_a_step_that_autograd_cannot_differentiate_is_refused():
    A, B = np.array(DI_A), np.array(DI_B)
    kw = {"Q_x": np.eye(2), "Q_u": np.eye(1), "x_lb": np.full(2, -5.0), "x_ub": np.full(2, 5.0),
          "u_lb": np.array([-1.0]), "u_ub": np.array([1.0])}

    def numpy_step(x, u):  # leaves torch: no gradient flows
        return torch.as_tensor(x.detach().numpy() @ A.T + u.detach().numpy() @ B.T)

    with pytest.raises(ValueError, match="not differentiable by torch autograd"):
        NonlinearMPC(numpy_step, A, B, horizon=3, **kw).solve(np.array([[0.5, 0.0]]))
