"""Configs: shipped files load, round-trip, and malformed ones fail naming the field."""

from __future__ import annotations

import pytest

import nldpc
from conftest import tiny_config_dict
from nldpc.run.config import ConfigError, config_to_toml, load_config

SHIPPED = ["double_integrator_paper", "double_integrator", "double_integrator_certified", "double_integrator_fast"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_configs_load_and_roundtrip(name, tmp_path):
    cfg = load_config(nldpc.default_config_path(name))
    p = tmp_path / "c.toml"
    p.write_text(config_to_toml(cfg))
    assert load_config(p) == cfg
    problem = nldpc.build_problem(cfg)
    assert problem.nx == 2 and problem.nu == 1


def test_paper_config_has_the_published_values():
    cfg = load_config(nldpc.default_config_path("double_integrator_paper"))
    o = cfg.objective
    assert (o.horizon, o.Q_x, o.Q_u, o.Q_V, o.Q_h, o.Q_g, o.Q_terminal) == (1, 5.0, 0.5, 2.0, 10.0, 100.0, 1.0)
    assert (cfg.policy.layers, cfg.policy.width, cfg.lyapunov.layers, cfg.lyapunov.width) == (4, 20, 8, 40)
    assert cfg.training.epochs == 300 and cfg.initial_states.n_train == 3333


BAD = [
    ({"objective": {"horizn": 3}}, r"objective: unknown key 'horizn'; did you mean 'horizon'"),
    ({"trainng": {}}, r"unknown key 'trainng'; did you mean 'training'"),
    ({"objective": {"Q_x": "five"}}, r"objective.Q_x: expected"),
    ({"objective": {"Q_V": -1.0}}, r"objective.Q_V: expected a number >= 0, got -1.0"),
    ({"objective": {"horizon": 0}}, r"objective.horizon: expected an integer >= 1, got 0"),
    ({"objective": {"horizon": 2.5}}, r"objective.horizon: expected an integer, got 2.5"),
    ({"objective": {"Q_x": [1.0, 2.0, 3.0]}}, r"objective.Q_x: expected a scalar, 2 diagonal entries"),
    ({"objective": {"Q_u": -0.5}}, r"objective.Q_u: must be positive semidefinite"),
    ({"objective": {"decrease_rate": 1.5}}, r"objective.decrease_rate: expected a number in \[0, 1\)"),
    ({"training": {"rollout": "closedloop"}}, r"training.rollout: .*did you mean 'closed_loop'"),
    ({"training": {"lr": 0.0}}, r"training.lr: expected a number > 0"),
    ({"training": {"epochs": "many"}}, r"training.epochs: expected an integer"),
    ({"constraints": {"x_min": 5.0, "x_max": -5.0}}, r"constraints.x_min\[0\] = 5.0 is above x_max\[0\]"),
    ({"constraints": {"u_max": [1.0, 2.0]}}, r"constraints.u_max: expected a number or 1 numbers, got 2"),
    ({"constraints": {"x_max": float("nan")}}, r"constraints.x_max: expected a number, got NaN"),
    ({"plant": {"A": [[1.0, 0.0]], "B": [[1.0], [0.0]]}}, r"plant.A: expected a square matrix"),
    ({"plant": {"B": [[1.0], [0.5], [0.1]]}}, r"plant.B: expected shape \(2, nu\)"),
    ({"plant": {"A": [[1.0, float("inf")], [0.0, 1.0]]}}, r"plant.A: entries must be finite"),
    ({"policy": {"saturation": "sigmoid"}}, r"policy.saturation: expected one of"),
    ({"policy": {"width": 0}}, r"policy.width: expected an integer >= 1, got 0"),
    ({"lyapunov": {"activation": "tanh"}}, r"lyapunov.activation: expected one of"),
    ({"lyapunov": {"eps": 0.0}}, r"lyapunov.eps: expected a number > 0"),
    ({"initial_states": {"distribution": "gaussian"}}, r"initial_states.distribution: expected one of"),
    ({"initial_states": {"n_train": -3}}, r"initial_states.n_train: expected an integer >= 1"),
    ({"evaluation": {"boxes": []}}, r"evaluation.boxes: expected a list of numbers"),
    ({"seed": "zero"}, r"seed: expected an integer, got 'zero'"),
    ({"certify": {"time_limit": 0.0}}, r"certify.time_limit: expected a number > 0 or inf"),
    ({"certify": {"basin": "yes"}}, r"certify.basin: expected true or false"),
]


@pytest.mark.parametrize(("patch", "message"), BAD)
def test_malformed_config_names_the_field(patch, message):
    data = tiny_config_dict()
    for sec, values in patch.items():
        if isinstance(values, dict) and isinstance(data.get(sec), dict):
            data[sec] = {**data[sec], **values}
        else:
            data[sec] = values
    with pytest.raises(ConfigError, match=message):
        cfg = nldpc.config_from_dict(data, source="bad.toml")
        problem = nldpc.build_problem(cfg)
        nldpc.build_policy(cfg, problem)
        nldpc.build_lyapunov(cfg, problem)


def test_config_errors_name_the_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[objective]\nhorizon = -1\n")
    with pytest.raises(ConfigError, match=r"broken.toml: objective.horizon"):
        load_config(p)
    p.write_text("[objective\n")
    with pytest.raises(ConfigError, match=r"broken.toml: not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "missing.toml")


def test_pvtol_certified_is_pvtol_plus_its_cegis_rounds(tmp_path):
    """The shipped claim "the same training as pvtol.toml": every section but [cegis] (and the name) equal."""
    import dataclasses

    base = load_config(nldpc.default_config_path("pvtol"))
    cert = load_config(nldpc.default_config_path("pvtol_certified"))
    p = tmp_path / "c.toml"
    p.write_text(config_to_toml(cert))
    assert load_config(p) == cert
    assert cert.cegis.enabled and cert.cegis.target_box == 0.25 and cert.cegis.refute_time > 0
    same = dataclasses.replace(cert, name=base.name, cegis=base.cegis, given=base.given)
    assert same == base
