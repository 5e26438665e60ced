"""Adaptive penalty weights (nldpc.training.multipliers.DualAscent)."""

from __future__ import annotations

import math

import pytest

from nldpc.training.multipliers import DualAscent


def _dev(state=0.0, lyapunov=0.0, inp=0.0, objective=1.0):
    return {"total": 0.0, "objective": objective, "state": state, "lyapunov": lyapunov, "input": inp,
            "terminal": 0.0}


def test_weights_grow_on_dev_violations_and_relax_to_the_configured_floor(di_problem):
    m = DualAscent(di_problem, rate=0.1, max_factor=10.0)
    p = m.update(_dev(state=1e-3))
    assert p.Q_h == pytest.approx(10.0 * math.exp(0.1)) and pytest.approx(2.0) == p.Q_V  # V term below tol
    for _ in range(40):  # ln(10) / 0.1 = 23 growing steps reach the ceiling
        p = m.update(_dev(state=1e-3, lyapunov=0.5))
    assert p.Q_h == pytest.approx(100.0) and pytest.approx(20.0) == p.Q_V  # the ceiling, 10 x
    for _ in range(3):
        p = m.update(_dev())
    assert p.Q_h == pytest.approx(100.0 * math.exp(-0.075))  # relaxes 4 times slower than it grows
    for _ in range(150):  # ln(10) / 0.025 = 92 relaxing steps reach the floor
        p = m.update(_dev())
    assert p.Q_h == pytest.approx(10.0) and p.Q_g == pytest.approx(100.0)  # never below the configured value
    assert di_problem.Q_h == 10.0  # the problem given is not changed


def test_selection_prices_every_epoch_the_same_and_restore_resumes(di_problem):
    m = DualAscent(di_problem, rate=0.1, max_factor=10.0)
    feasible, violating = _dev(objective=5.0), _dev(objective=4.0, state=0.02)
    before = (m.score(feasible), m.score(violating))
    for _ in range(7):
        m.update(violating)
    assert (m.score(feasible), m.score(violating)) == before  # independent of the current weights
    assert m.score(feasible) < m.score(violating)  # 4 + 10 x 10 x 0.02 > 5
    other = DualAscent(di_problem, rate=0.1, max_factor=10.0)
    assert other.restore(m.log_items()).Q_h == pytest.approx(m.problem().Q_h)


def test_only_the_chosen_terms_adapt(di_problem):
    m = DualAscent(di_problem, rate=0.1, max_factor=10.0, terms=("state", "input"))
    for _ in range(5):
        p = m.update(_dev(state=1e-3, lyapunov=0.5, inp=1e-3))
    assert p.Q_h == pytest.approx(10.0 * math.exp(0.5)) and p.Q_g == pytest.approx(100.0 * math.exp(0.5))
    assert p.Q_V == 2.0  # violated on every epoch, yet fixed
    assert m.log_items()["w_Q_V"] == 2.0
    # Model selection still prices every term at the ceiling.
    assert m.score(_dev(lyapunov=0.1)) == pytest.approx(1.0 + 10.0 * 2.0 * 0.1)


def test_bad_options_are_refused(di_problem):
    with pytest.raises(ValueError, match="DualAscent terms"):
        DualAscent(di_problem, terms=("state", "decrease"))
    with pytest.raises(ValueError, match="multiplier_rate"):
        DualAscent(di_problem, rate=0.0)
    with pytest.raises(ValueError, match="multiplier_max"):
        DualAscent(di_problem, max_factor=0.5)


def test_a_resumed_run_continues_with_the_adapted_weights(tmp_path, one_thread):
    """Stopped at a checkpoint and resumed, a dual-ascent run ends with the weights of an uninterrupted one."""
    import torch

    import nldpc
    from conftest import tiny_config_dict
    from nldpc.run.checkpoint import read_log
    from nldpc.run.experiment import resume_run

    # A tight state box so that the multipliers move during these few epochs.
    data = tiny_config_dict(constraints={"x_min": -2.2, "x_max": 2.2},
                            training={"epochs": 8, "checkpoint_every": 2, "multipliers": "dual_ascent",
                                      "multiplier_rate": 0.3})
    whole = nldpc.train_run(nldpc.config_from_dict(data), tmp_path / "whole", progress=False)
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] == 4

    nldpc.train_run(nldpc.config_from_dict(data), tmp_path / "cut", progress=False, stop=stop)
    resumed = resume_run(tmp_path / "cut", progress=False)
    log_whole = read_log(tmp_path / "whole" / "train_log.jsonl")
    assert log_whole[-1]["dev"]["w_Q_h"] > log_whole[0]["dev"]["w_Q_h"] / math.exp(0.3)  # it did adapt
    assert [r["dev"]["w_Q_h"] for r in read_log(tmp_path / "cut" / "train_log.jsonl")] == \
        [r["dev"]["w_Q_h"] for r in log_whole]
    for a, b in zip(whole.policy.state_dict().values(), resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_constraints_mode_keeps_q_v_through_a_run(tmp_path, one_thread):
    """``training.multipliers = "constraints"``: Q_h adapts during the run, Q_V stays as configured."""
    import nldpc
    from conftest import tiny_config_dict
    from nldpc.run.checkpoint import read_log

    data = tiny_config_dict(constraints={"x_min": -2.2, "x_max": 2.2},
                            training={"epochs": 6, "multipliers": "constraints", "multiplier_rate": 0.3})
    cfg = nldpc.config_from_dict(data)
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    log = read_log(tmp_path / "run" / "train_log.jsonl")
    assert log[-1]["dev"]["w_Q_h"] > cfg.objective.Q_h  # it did adapt
    assert {r["dev"]["w_Q_V"] for r in log} == {cfg.objective.Q_V}
    assert any(r["dev"]["lyapunov"] > 1e-2 for r in log)  # though violated (dual ascent would have grown it)
