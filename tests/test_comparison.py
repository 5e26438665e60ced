"""The ``--against`` evaluation: the policy and the baselines on the same states, scored alike."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("scipy")
pytest.importorskip("clarabel")
pytest.importorskip("osqp")

import nldpc  # noqa: E402
from conftest import DI_A, DI_B, tiny_config_dict  # noqa: E402
from nldpc.baselines import optimal_costs  # noqa: E402
from nldpc.cli import main  # noqa: E402
from nldpc.comparison import compare, comparison_table, parse_against  # noqa: E402
from nldpc.run.config import config_to_toml  # noqa: E402

STEPS = 30


def _states(problem: nldpc.ControlProblem, m: int, half: float, seed: int = 0) -> torch.Tensor:
    return nldpc.uniform_box_states(nldpc.Box.symmetric(half, problem.nx), m, seed=seed)


def _reference(problem: nldpc.ControlProblem, x0: torch.Tensor):
    d = problem.linear_box_data()
    return optimal_costs(d["A"], d["B"], x0.double().numpy(), steps=STEPS,
                         **{k: d[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})


def _lqr_policy(problem: nldpc.ControlProblem) -> nldpc.MLPPolicy:
    """An MLPPolicy that is exactly the clipped LQR law (network output zeroed)."""
    A, B = problem.plant.linearization()
    K, _ = nldpc.lqr_gain(A, B, problem.Q_x.double().numpy(), problem.Q_u.double().numpy())
    pol = nldpc.MLPPolicy(problem.nx, problem.nu, 1, layers=1, width=4, saturation="clamp",
                          u_lower=problem.input_set.lower, u_upper=problem.input_set.upper,
                          zero_at_origin=True, base_gains=K[None])
    with torch.no_grad():
        pol.net[-1].weight.zero_()
    return pol.eval()


def test_policy_row_matches_evaluate(di_problem):
    torch.manual_seed(0)
    policy = nldpc.MLPPolicy(2, 1, 3, layers=2, width=8, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                             zero_at_origin=True)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8)
    x0 = _states(di_problem, 24, 3.0)
    ref = _reference(di_problem, x0)
    ev = nldpc.evaluate(di_problem, policy, V, x0, steps=STEPS, stabilizable=ref.feasible, optimal_cost=ref.cost)
    comp = compare(di_problem, policy, V, x0, against=(), steps=STEPS, stabilizable=ref.feasible,
                   optimal_cost=ref.cost, timed_states=2)
    row = comp["policy"]
    assert [c.controller for c in comp.controllers] == ["policy"]
    for name in ("reach_rate", "reach_rate_all", "input_violations", "state_violations", "decrease_rate",
                 "mean_cost", "cost_ratio", "median_cost_ratio"):
        assert getattr(row, name) == pytest.approx(getattr(ev, name), nan_ok=True), name
    assert comp.n_stabilizable == ev.n_stabilizable and comp.mean_optimal_cost == pytest.approx(ev.mean_optimal_cost)
    assert row.timed_steps == 2 * STEPS and 0 < row.step_median_s <= row.step_p99_s


def test_lqr_row_equals_an_lqr_policy_and_mpc_is_near_optimal(di_problem):
    x0 = _states(di_problem, 16, 2.0, seed=1)
    ref = _reference(di_problem, x0)
    assert ref.feasible.all()
    V = nldpc.QuadraticLyapunov(2)
    comp = compare(di_problem, _lqr_policy(di_problem), V, x0, against="lqr,mpc", steps=STEPS,
                   stabilizable=ref.feasible, optimal_cost=ref.cost, mpc_horizon=10, timed_states=3)
    pol, lqr, mpc = comp["policy"], comp["lqr"], comp["mpc"]
    assert lqr.reach_rate == pol.reach_rate and lqr.cost_ratio == pytest.approx(pol.cost_ratio, rel=1e-5)
    assert np.isnan(lqr.decrease_rate) and np.isnan(mpc.decrease_rate)
    assert mpc.reach_rate == 1.0 and mpc.input_violations == 0 and mpc.state_violations == 0
    # Near the origin MPC with the DARE terminal cost is optimal; it is never better than the optimum.
    assert 1.0 - 1e-4 <= mpc.cost_ratio <= 1.01
    assert mpc.timed_steps == 16 * STEPS and lqr.timed_steps == 3 * STEPS
    assert mpc.horizon == 10 and lqr.horizon is None and "Clarabel" in mpc.notes


def test_baselines_are_simulated_on_the_nonlinear_plant():
    A, B = torch.tensor(DI_A), torch.tensor(DI_B)

    def f(x, u):
        return x @ A.T + u @ B.T + 0.05 * torch.sin(x) ** 2

    plant = nldpc.FunctionPlant(f, nx=2, nu=1)
    problem = nldpc.ControlProblem(
        plant=plant, horizon=1, Q_x=5.0, Q_u=0.5, state_set=nldpc.Box.symmetric(10.0, 2),
        input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)),
    )
    x0 = _states(problem, 6, 1.5, seed=2)
    comp = compare(problem, _lqr_policy(problem), nldpc.QuadraticLyapunov(2), x0, against=("lqr",),
                   steps=STEPS, timed_states=1)
    # The policy is the LQR law, rolled out by nldpc.closed_loop on the same nonlinear plant.
    assert comp["lqr"].mean_cost == pytest.approx(comp["policy"].mean_cost, rel=1e-5)
    linear = nldpc.ControlProblem(plant=nldpc.LinearPlant(DI_A, DI_B), horizon=1, Q_x=5.0, Q_u=0.5,
                                  state_set=problem.state_set, input_set=problem.input_set,
                                  initial_states=problem.initial_states)
    lin = compare(linear, _lqr_policy(linear), nldpc.QuadraticLyapunov(2), x0, against=("lqr",), steps=STEPS,
                  timed_states=1)
    assert lin["lqr"].mean_cost != pytest.approx(comp["lqr"].mean_cost, rel=1e-3)
    assert comp.n_stabilizable is None and np.isnan(comp["lqr"].cost_ratio)


def test_parse_against_and_errors(di_problem):
    assert parse_against("lqr, MPC,lqr") == ("lqr", "mpc")
    assert parse_against(["mpc"]) == ("mpc",)
    with pytest.raises(ValueError, match="unknown baseline 'foo'"):
        parse_against("lqr,foo")
    poly = nldpc.InequalitySet(lambda z: z.abs() - 10.0, 2)
    problem = nldpc.ControlProblem(plant=di_problem.plant, horizon=1, Q_x=1.0, Q_u=1.0, state_set=poly,
                                   input_set=di_problem.input_set, initial_states=di_problem.initial_states)
    policy = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4)
    with pytest.raises(ValueError, match="box"):
        compare(problem, policy, nldpc.QuadraticLyapunov(2), torch.zeros(2, 2), against="lqr", steps=3)


def test_table_formats_every_controller(di_problem):
    x0 = _states(di_problem, 4, 1.0)
    comp = compare(di_problem, _lqr_policy(di_problem), nldpc.QuadraticLyapunov(2), x0, against="lqr,mpc",
                   steps=5, timed_states=1, region="|x_i| <= 1")
    text = comparison_table(comp)
    assert "policy" in text and "lqr" in text and "mpc N=10" in text
    md = comparison_table({"r": comp}, markdown=True).splitlines()
    assert md[0].startswith("| region") and md[2].startswith("| \\|x_i\\| <= 1 | policy")
    assert comp.to_dict()["controllers"][2]["controller"] == "mpc"


def test_cli_evaluate_against(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(config_to_toml(nldpc.config_from_dict(tiny_config_dict(
        training={"epochs": 2}, evaluation={"count": 12, "boxes": [2.0], "steps": 20}))))
    run = tmp_path / "run"
    assert main(["train", str(cfg), "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--against", "lqr,mpc", "--mpc-horizon", "5", "--timed-states", "2"]) == 0
    out = capsys.readouterr().out
    assert "mpc N=5" in out and "lqr" in out
    data = json.loads((run / "comparison.json").read_text())
    rows = data["comparison"]["|x_i| <= 2"]["controllers"]
    assert [r["controller"] for r in rows] == ["policy", "lqr", "mpc"]
    assert data["mpc_horizon"] == 5 and rows[2]["timed_steps"] == 12 * 20
    assert (run / "metrics.json").is_file()
    assert main(["evaluate", str(run), "--against", "lqr,nope"]) == 2
    assert "unknown baseline" in capsys.readouterr().err
