"""The default recipe (nldpc.run.recipe): derived knobs, explicit values winning, the suite configs.

The expected values are computed here independently of the library: the DARE by scipy, the
saturation ratio on the region's corners (|K x| is convex, so its maximum over a box is at a
corner), and the formulas of the recipe's docstring written out again.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import tomllib
import torch

import nldpc
from conftest import DI_A, DI_B
from nldpc.run.config import config_from_dict, config_to_toml, load_config, with_overrides
from nldpc.run.recipe import derive, derive_config

SUITE = Path(__file__).resolve().parent.parent / "src" / "nldpc" / "configs" / "suite"
ROOT = Path(__file__).resolve().parent.parent

PROBLEM_ONLY = {
    "name": "di_problem_only",
    "plant": {"type": "linear", "A": DI_A, "B": DI_B},
    "constraints": {"x_min": -10.0, "x_max": 10.0, "u_min": -1.0, "u_max": 1.0},
    "objective": {"Q_x": 5.0, "Q_u": 0.5},
    "initial_states": {"low": -4.0, "high": 4.0},
}


def _expected_di():
    A, B = np.array(DI_A), np.array(DI_B)
    Q, R = 5.0 * np.eye(2), 0.5 * np.eye(1)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    rho = np.abs(np.linalg.eigvals(A + B @ K)).max()
    tau = -1 / math.log(rho)
    corners = np.array([[a, b] for a in (-4, 4) for b in (-4, 4)], float)
    kappa = max(1.0, np.abs(corners @ K.T).max() / 1.0)
    settle = max(tau, 1.0) * math.sqrt(kappa)
    return rho, tau, kappa, settle, P


def test_derivation_on_the_double_integrator_matches_an_independent_computation():
    rho, tau, kappa, settle, P = _expected_di()
    d = derive(config_from_dict(PROBLEM_ONLY))
    assert d.rho == pytest.approx(rho, rel=1e-4)
    assert d.tau == pytest.approx(tau, rel=1e-3)
    assert d.kappa == pytest.approx(kappa, rel=1e-4)  # the corners give the maximum
    # A has the eigenvalues 1.2 and 1: the rollout is capped where 1.2^T <= 100 (ln 100 / ln 1.2 = 25.26).
    lam = np.abs(np.linalg.eigvals(np.array(DI_A))).max()
    assert lam == pytest.approx(1.2)
    T = min(min(max(math.ceil(6 * settle), 20), 60), math.floor(math.log(100) / math.log(lam)))
    assert d.values["objective.horizon"] == min(max(math.ceil(2 * settle), 10), 20) == 10
    assert d.values["training.rollout_steps"] == T == 25 and 1.2**25 <= 100 < 1.2**26
    assert d.open_loop_rho == pytest.approx(1.2)
    # c0 = mean x0' P x0 over the uniform region |x_i| <= 4: 16/3 trace(P) exactly; 2048 samples + corners.
    c0 = 16 / 3 * np.trace(P)
    assert d.cost_scale == pytest.approx(c0, rel=0.08)
    assert d.values["objective.Q_V"] == pytest.approx(d.cost_scale / T, rel=2e-3)
    assert d.values["objective.Q_h"] == pytest.approx(100 * d.cost_scale / T / 10.0, rel=2e-3)
    assert d.values["constraints.training_margin"] == pytest.approx(0.3)
    assert d.values["objective.decrease_rate"] == pytest.approx(min(0.02, (1 - rho**2) / 4), rel=1e-2)
    assert d.values["policy.saturation"] == "clamp" and d.values["policy.base"] == "lqr"


def _scalar_problem(a: float, b: float = 1.0, u_max: float = 1.0, x0: float = 4.0) -> dict:
    return {"name": "scalar", "plant": {"type": "linear", "A": [[a]], "B": [[b]]},
            "constraints": {"x_min": -10.0, "x_max": 10.0, "u_min": -u_max, "u_max": u_max},
            "objective": {"Q_x": 1.0, "Q_u": 1.0}, "initial_states": {"low": -x0, "high": x0}}


def _scalar_lqr(a: float, b: float, q: float = 1.0, r: float = 1.0) -> tuple[float, float]:
    """Scalar DARE p = q + a^2 p - (a b p)^2 / (r + b^2 p), solved in closed form; gain k."""
    # b^2 p^2 + (r (1 - a^2) - q b^2) p - q r = 0, the positive root
    c1 = r * (1 - a * a) - q * b * b
    p = (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)
    return p, -a * b * p / (r + b * b * p)


@pytest.mark.parametrize("a", [1.3, 1.5, 2.0])
def test_rollout_of_an_unstable_plant_is_capped_by_the_growth_of_a_lost_trajectory(a):
    # x+ = a x + u, |u| <= 1, region |x| <= 4: the LQR asks 4 |k| > 1, so kappa > 1 and the
    # uncapped rollout would be clip(ceil(6 t_s), 20, 60) >= 20; a^T <= 100 caps it lower.
    p, k = _scalar_lqr(a, 1.0)
    rho = abs(a + k)
    kappa = max(1.0, 4 * abs(k))
    settle = max(-1 / math.log(rho), 1.0) * math.sqrt(kappa)
    N = min(max(math.ceil(2 * settle), 10), 20)
    uncapped = min(max(math.ceil(6 * settle), 20), 60)
    cap = math.floor(math.log(100) / math.log(a))  # 1.3: 17, 1.5: 11, 2.0: 6 (< N = 10: T = N)
    d = derive(config_from_dict(_scalar_problem(a)))
    assert d.rho == pytest.approx(rho, rel=1e-6) and d.kappa == pytest.approx(kappa, rel=1e-6)
    assert d.values["objective.horizon"] == N
    assert d.values["training.rollout_steps"] == max(min(uncapped, cap), N) < uncapped
    assert a ** d.values["training.rollout_steps"] <= 100 or d.values["training.rollout_steps"] == N


def test_rollout_of_a_stable_plant_is_not_capped():
    p, k = _scalar_lqr(0.9, 1.0)
    settle = max(-1 / math.log(abs(0.9 + k)), 1.0) * math.sqrt(max(1.0, 4 * abs(k)))
    d = derive(config_from_dict(_scalar_problem(0.9)))
    assert d.open_loop_rho == pytest.approx(0.9)
    assert d.values["training.rollout_steps"] == min(max(math.ceil(6 * settle), 20), 60)


def test_v_phase_fits_also_on_the_whole_state_box():
    # Per-state box: the V phase's extra states are drawn in exactly that box, 2 n_train of them.
    data = {**PROBLEM_ONLY, "constraints": {"x_min": [-10.0, -6.0], "x_max": [8.0, 6.0], "u_min": -1.0, "u_max": 1.0},
            "initial_states": {"low": -4.0, "high": 4.0, "n_train": 64}}
    cfg = derive_config(config_from_dict(data))
    assert cfg.training.lyapunov_region == {"lower": (-10.0, -6.0), "upper": (8.0, 6.0)}
    assert cfg.training.lyapunov_samples == 128 and cfg.training.lyapunov_epochs == 300
    assert cfg.training.lyapunov_patience == 100
    assert derive_config(config_from_dict(tomllib.loads(config_to_toml(cfg)))) == cfg
    assert derive(config_from_dict(PROBLEM_ONLY)).values["training.lyapunov_samples"] == 2000
    # No finite state box: nothing to draw in, the phase keeps the splits' states only.
    free = {**PROBLEM_ONLY, "constraints": {"u_min": -1.0, "u_max": 1.0}}
    cfg = derive_config(config_from_dict(free))
    assert cfg.training.lyapunov_region == 0.0 and cfg.training.lyapunov_samples == 0


def test_v_is_drawn_for_the_regions_size_unless_the_config_says_otherwise():
    cfg = derive_config(config_from_dict(PROBLEM_ONLY))
    assert cfg.lyapunov.init_scale == "region"
    data = {**PROBLEM_ONLY, "lyapunov": {"init_scale": "none"}}
    assert derive_config(config_from_dict(data)).lyapunov.init_scale == "none"


# A sampled double integrator (dt = 0.1): its LQR closed loop is slow and far from normal.
SLOW = {**PROBLEM_ONLY, "name": "slow", "plant": {"type": "linear", "A": [[1.0, 0.1], [0.0, 1.0]],
                                                  "B": [[0.005], [0.1]]},
        "objective": {"Q_x": 1.0, "Q_u": 1.0}, "initial_states": {"low": -1.0, "high": 1.0}}


def _closed_loop_gain(data: dict) -> float:
    A, B = np.array(data["plant"]["A"]), np.array(data["plant"]["B"])
    q, r = data["objective"]["Q_x"], data["objective"]["Q_u"]
    P = scipy.linalg.solve_discrete_are(A, B, q * np.eye(2), r * np.eye(1))
    K = -np.linalg.solve(r * np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    return float(np.linalg.norm(A + B @ K, 2))


def test_the_quadratic_term_is_derived_where_eps_x2_cannot_decrease_along_the_linearized_loop():
    # ||A + B K||_2 < 1: eps |x|^2, V's form next to the origin, decreases there; no term.
    g_di, g_slow = _closed_loop_gain(PROBLEM_ONLY), _closed_loop_gain(SLOW)
    assert g_di < 1 < g_slow  # the two branches
    di, slow = derive(config_from_dict(PROBLEM_ONLY)), derive(config_from_dict(SLOW))
    assert di.closed_loop_gain == pytest.approx(g_di, rel=1e-6)
    assert slow.closed_loop_gain == pytest.approx(g_slow, rel=1e-6)
    assert di.values["lyapunov.quadratic_rank"] == 0
    cfg = derive_config(config_from_dict(SLOW))
    assert cfg.lyapunov.quadratic_rank == 2 and cfg.lyapunov.quadratic_init == "zero"
    # A quadratic V (given) has no ICNN part to add it to; a rank the config gives wins.
    assert derive_config(config_from_dict({**SLOW, "lyapunov": {"type": "quadratic"}})).lyapunov.quadratic_rank == 0
    assert derive_config(config_from_dict({**SLOW, "lyapunov": {"quadratic_rank": 1}})).lyapunov.quadratic_rank == 1


def test_the_derived_quadratic_term_leaves_the_joint_phase_bit_for_bit(tmp_path, one_thread):
    # R = 0 through the joint phase is a stationary point: the policy trains exactly as without the term;
    # the V phase then starts R at the frozen loop's Lyapunov matrix.
    small = {"training": {"epochs": 3, "lyapunov_epochs": 2, "lyapunov_samples": 16},
             "initial_states": {"n_train": 32, "n_dev": 16, "n_test": 8}}
    runs = {}
    for rank in (2, 0):
        cfg = with_overrides(config_from_dict(SLOW), lyapunov={"quadratic_rank": rank}, **small)
        runs[rank] = nldpc.train_run(cfg, tmp_path / f"r{rank}", progress=False)
    a, b = runs[2].policy.state_dict(), runs[0].policy.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    R = runs[2].lyapunov.R
    assert R is not None and bool((R != 0).any())  # started by the V phase
    assert runs[0].lyapunov.R is None


def test_the_local_term_alone_is_accepted_where_the_recipe_derives_the_tangent_offset():
    """Bug: a problem-only config adding ``objective.Q_local`` was refused (the offset's library default
    'value' was checked before the recipe set 'tangent')."""
    data = {**PROBLEM_ONLY, "objective": {**PROBLEM_ONLY["objective"], "Q_local": 3.0},
            "lyapunov": {"quadratic_rank": 2}}
    cfg = derive_config(config_from_dict(data))
    assert cfg.lyapunov.offset == "tangent" and cfg.objective.Q_local == 3.0 and cfg.lyapunov.quadratic_rank == 2
    with pytest.raises(nldpc.ConfigError, match="needs lyapunov.offset = 'tangent'"):
        config_from_dict({**data, "lyapunov": {"offset": "value"}})
    with pytest.raises(nldpc.ConfigError, match="needs lyapunov.offset = 'tangent'"):
        config_from_dict({**data, "recipe": "fixed"})


def test_explicit_values_win_and_the_rest_is_derived():
    data = {**PROBLEM_ONLY, "objective": {**PROBLEM_ONLY["objective"], "horizon": 7},
            "training": {"epochs": 11, "multipliers": "none"}}
    cfg = derive_config(config_from_dict(data))
    assert cfg.objective.horizon == 7 and cfg.training.epochs == 11 and cfg.training.multipliers == "none"
    assert cfg.training.rollout_steps == 25 and cfg.policy.zero_at_origin and cfg.objective.terminal_cost == "dare"
    assert cfg.initial_states.distribution == "uniform" and cfg.initial_states.low == -4.0
    # Deriving again changes nothing; the TOML text reads back to the same completed config.
    assert derive_config(cfg) == cfg
    assert derive_config(config_from_dict(tomllib.loads(config_to_toml(cfg)))) == cfg


def test_fixed_recipe_and_python_built_configs_are_left_alone():
    fixed = config_from_dict({**PROBLEM_ONLY, "recipe": "fixed"})
    assert derive_config(fixed) == fixed and fixed.objective.horizon == 1
    built = nldpc.ExperimentConfig()
    assert derive_config(built) is built
    # with_overrides keeps track of what was given
    over = with_overrides(config_from_dict(PROBLEM_ONLY), training={"epochs": 3})
    assert derive_config(over).training.epochs == 3 and derive_config(over).objective.horizon == 10


def test_a_region_is_needed_when_the_state_box_is_not_finite():
    data = {**PROBLEM_ONLY, "constraints": {"u_min": -1.0, "u_max": 1.0}, "initial_states": {}}
    with pytest.raises(nldpc.ConfigError, match="initial_states.low"):
        derive_config(config_from_dict(data))


def test_a_problem_only_config_builds_and_trains(tmp_path, one_thread):
    cfg = with_overrides(config_from_dict(PROBLEM_ONLY), training={"epochs": 3, "lyapunov_epochs": 2},
                         initial_states={"n_train": 64, "n_dev": 32, "n_test": 8})
    assert cfg.initial_states.stabilizable_only is False  # not given: the recipe will switch it on
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    saved = load_config(tmp_path / "run" / "config.toml")
    assert saved.objective.horizon == 10 and saved.training.multipliers == "dual_ascent"
    assert saved.training.epochs == 3 and saved.initial_states.n_train == 64 and saved.initial_states.stabilizable_only
    log = nldpc.run.checkpoint.read_log(tmp_path / "run" / "train_log.jsonl")
    assert len(log) == 3 and {"w_Q_h", "w_Q_V", "w_Q_g"} <= set(log[-1]["dev"])
    assert run.info["training"]["status"] == "complete"


@pytest.mark.parametrize("name", sorted(p.stem for p in SUITE.glob("*.toml")))
def test_each_suite_config_loads_validates_and_derives(name, monkeypatch):
    monkeypatch.chdir(ROOT)  # plant files are named relative to the repository root
    cfg = load_config(SUITE / f"{name}.toml")
    assert cfg.recipe == "derived"
    # problem data only: no training knob is given
    assert not {k for k in cfg.given if k.startswith(("training", "policy", "lyapunov"))}
    full = derive_config(cfg)
    problem = nldpc.build_problem(full)
    policy = nldpc.build_policy(full, problem)
    assert problem.horizon == full.objective.horizon >= 10
    with torch.no_grad():
        assert torch.equal(policy.first_action(torch.zeros(1, problem.nx)), torch.zeros(1, problem.nu))
    corners = torch.stack([torch.as_tensor(np.broadcast_to(np.asarray(v, float), (problem.nx,)).copy(),
                                           dtype=torch.get_default_dtype())
                           for v in (full.initial_states.low, full.initial_states.high)])
    assert bool(problem.state_set.contains(corners).all())  # the region lies inside the state box


def test_nldpc_init_writes_the_completed_config_with_comments(tmp_path):
    from nldpc.cli import main

    problem = tmp_path / "problem.toml"
    problem.write_text(
        'name = "di"\n[plant]\ntype = "linear"\nA = [[1.2, 1.0], [0.0, 1.0]]\nB = [[1.0], [0.5]]\n'
        "[constraints]\nx_min = -10.0\nx_max = 10.0\nu_min = -1.0\nu_max = 1.0\n"
        "[objective]\nQ_x = 5.0\nQ_u = 0.5\n[initial_states]\nlow = -4.0\nhigh = 4.0\n")
    out = tmp_path / "full.toml"
    assert main(["init", str(problem), "--out", str(out)]) == 0
    text = out.read_text()
    assert "horizon = 10  # derived" in text and "Q_x = 5.0\n" in text and "# library default" in text
    assert load_config(out) == derive_config(load_config(problem))
    assert main(["init", str(problem), "--out", str(out)]) == 2  # exists: refused without --overwrite


def test_the_v_phase_thins_past_the_rollout_the_run_will_have():
    # The double integrator: T = 25 of 50 steps, every pair; a 200-step evaluation: every 7th past 25.
    cfg = derive_config(config_from_dict(PROBLEM_ONLY))
    assert (cfg.training.lyapunov_thin_after, cfg.training.lyapunov_thin_every) == (25, 1)
    long = {**PROBLEM_ONLY, "evaluation": {"steps": 200}}
    cfg = derive_config(config_from_dict(long))
    assert (cfg.training.lyapunov_steps, cfg.training.lyapunov_thin_after, cfg.training.lyapunov_thin_every) == (
        200, 25, (200 - 25) // 25)
    # Given lengths are the run's: rollout 0 means the horizon, here the given one.
    given = {**long, "objective": {**PROBLEM_ONLY["objective"], "horizon": 12}, "training": {"rollout_steps": 0}}
    cfg = derive_config(config_from_dict(given))
    assert (cfg.training.lyapunov_thin_after, cfg.training.lyapunov_thin_every) == (12, (200 - 12) // 12)
