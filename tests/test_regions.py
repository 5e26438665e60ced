"""Regions as users state them: cubes, per-state bounds and files of states (evaluation, V fitting)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main
from nldpc.run.config import ConfigError, config_from_dict, config_to_toml
from nldpc.run.evaluate import evaluate_run, held_out_states
from nldpc.run.regions import load_states_file, region_box, region_label, region_states
from nldpc.training.lyapunov_states import converging_states

BOX = {"lower": [-1.0, -0.25], "upper": [0.5, 2.0]}


def _cfg(evaluation=None, training=None):
    d = tiny_config_dict(training=training or {})
    d["evaluation"] = {"count": 16, "steps": 20, **(evaluation or {})}
    return d


@pytest.mark.parametrize("spec, match", [
    ({"lower": [1.0, 0.0], "upper": [0.0, 3.0]}, r"regions\[0\]: lower\[0\] = 1.0 is above upper\[0\] = 0.0"),
    ({"lower": [-1.0, -1.0, -1.0], "upper": [1.0, 1.0]}, "lower has 3 entries and upper 2"),
    ({"lower": [-1.0, float("nan")], "upper": 1.0}, r"regions\[0\].lower\[1\]: expected a number, got NaN"),
    ({"lower": [-1.0, -float("inf")], "upper": 1.0}, r"regions\[0\].lower\[1\]: expected a finite number"),
    ({"lower": -1.0}, "needs both lower and upper.*upper is missing"),
    ({"lowr": -1.0, "upper": 1.0}, "unknown key 'lowr'.*did you mean 'lower'"),
    ({"file": "states.txt"}, r"regions\[0\].file: expected a .npy or .csv file"),
    ({"file": "s.npy", "lower": 0.0}, "a file of states takes no bounds"),
    (-2.0, r"regions\[0\]: expected a number > 0 or a table"),
    ("wide", r"regions\[0\]: expected a number"),
])
def test_region_tables_are_checked_at_load(spec, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(_cfg({"regions": [spec]}))


def test_lyapunov_region_table_and_its_errors():
    cfg = config_from_dict(_cfg(training={"lyapunov_region": BOX}))
    assert cfg.training.lyapunov_region == {"lower": (-1.0, -0.25), "upper": (0.5, 2.0)}
    with pytest.raises(ConfigError, match="lyapunov_region: unknown key 'file'"):
        config_from_dict(_cfg(training={"lyapunov_region": {"file": "x.npy"}}))
    with pytest.raises(ConfigError, match="lyapunov_region: lower = 2.0 is above upper = 1.0"):
        config_from_dict(_cfg(training={"lyapunov_region": {"lower": 2.0, "upper": 1.0}}))
    with pytest.raises(ConfigError, match="lyapunov_region.*a number >= 0"):
        config_from_dict(_cfg(training={"lyapunov_region": -1.0}))


def test_regions_round_trip_and_boxes_still_load():
    cfg = config_from_dict(_cfg({"regions": [2.0, BOX, {"file": "held_out.csv"}]}))
    text = config_to_toml(cfg)
    assert "boxes" not in text  # regions replace the cubes; writing both would not load back
    assert nldpc.run.config.tomllib.loads(text)["evaluation"]["regions"][1] == BOX
    assert config_from_dict(nldpc.run.config.tomllib.loads(text)) == cfg
    old = config_from_dict(_cfg({"boxes": [2.0, 1.0]}))
    assert old.evaluation.regions is None and "regions" not in config_to_toml(old)
    with pytest.raises(ConfigError, match="give regions or boxes"):
        config_from_dict(_cfg({"boxes": [1.0], "regions": [1.0]}))
    over = nldpc.run.config.with_overrides(old, evaluation={"regions": [BOX]})
    assert over.evaluation.regions == (cfg.evaluation.regions[1],)


def test_per_state_box_sampling_is_inside_seeded_and_the_cube_unchanged():
    x = region_states(BOX, 2, count=4000, seed=5)
    assert x.shape == (4000, 2) and x.dtype == torch.get_default_dtype()
    lo, hi = torch.tensor(BOX["lower"]), torch.tensor(BOX["upper"])
    assert ((x >= lo) & (x <= hi)).all()
    # It fills the box (each coordinate reaches near both of its own bounds), not a cube.
    assert torch.allclose(x.min(0).values, lo, atol=0.01) and torch.allclose(x.max(0).values, hi, atol=0.01)
    assert torch.equal(x, region_states(BOX, 2, count=4000, seed=5))
    assert not torch.equal(x, region_states(BOX, 2, count=4000, seed=6))
    # A number is the cube of before, drawn exactly as before.
    assert torch.equal(region_states(2.0, 2, count=50, seed=3),
                       nldpc.uniform_box_states(nldpc.Box.symmetric(2.0, 2), 50, seed=3))
    assert region_label(2.0) == "|x_i| <= 2" and region_label(BOX) == "x in [-1, 0.5] x [-0.25, 2]"


def test_region_dimension_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"evaluation.regions\[0\].lower: expected a number or 2 numbers"):
        region_box({"lower": [-1.0, -1.0, -1.0], "upper": 1.0}, 2, where="evaluation.regions[0]")
    d = _cfg({"regions": [1.0, {"lower": [-1.0, -1.0, -1.0], "upper": 1.0}]})
    with pytest.raises(ConfigError, match=r"evaluation.regions\[1\].lower: expected a number or 2 numbers"):
        nldpc.train_run(config_from_dict(d), "/nonexistent/never-written", progress=False)


def test_converging_states_in_a_per_state_box(di_problem):
    from test_lyapunov_states import _lqr_policy

    pol = _lqr_policy(di_problem)
    box = nldpc.Box(torch.tensor([-0.5, -3.0]), torch.tensor([0.25, 3.0]))
    kept = converging_states(di_problem, pol, region=box, count=300, steps=60, seed=1)
    assert 0 < kept.shape[0] <= 300
    assert ((kept >= box.lower) & (kept <= box.upper)).all()
    assert kept[:, 1].abs().max() > 1.0 and kept[:, 0].abs().max() <= 0.5  # not the cube of either bound
    # The number and the equal symmetric box draw the same states.
    assert torch.equal(converging_states(di_problem, pol, region=2.0, count=100, steps=30, seed=4),
                       converging_states(di_problem, pol, region=nldpc.Box.symmetric(2.0, 2), count=100,
                                         steps=30, seed=4))
    with pytest.raises(ValueError, match="region has 3 states"):
        converging_states(di_problem, pol, region=nldpc.Box.symmetric(1.0, 3), count=10, steps=5, seed=0)


def test_v_fitting_region_as_bounds_trains(tmp_path):
    d = _cfg(training={"epochs": 2, "lyapunov_epochs": 1, "lyapunov_steps": 10, "lyapunov_samples": 32,
                       "lyapunov_region": {"lower": [-3.0, -1.0], "upper": [3.0, 1.0]}})
    run = nldpc.train_run(config_from_dict(d), tmp_path / "run", progress=False)
    assert 0 < run.info["training"]["lyapunov_extra_states"] <= 32
    saved = (tmp_path / "run" / "config.toml").read_text()
    assert "lyapunov_region = {lower = [-3.0, -1.0], upper = [3.0, 1.0]}" in saved


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("regions") / "run"
    return nldpc.train_run(config_from_dict(_cfg({"regions": [BOX]}, training={"epochs": 2})), run_dir,
                           progress=False)


def test_evaluation_on_per_state_bounds_and_on_files(tiny_run, tmp_path, monkeypatch):
    res = evaluate_run(tiny_run)
    assert list(res) == ["x in [-1, 0.5] x [-0.25, 2]"] and res[next(iter(res))].n_states == 16
    states = np.array([[0.1, -0.2], [1.5, 0.3], [-0.4, 0.0]])
    np.save(tmp_path / "s.npy", states)
    (tmp_path / "s.csv").write_text("pos,vel\n" + "\n".join(",".join(map(str, r)) for r in states) + "\n")
    monkeypatch.chdir(tmp_path)  # relative paths are taken from the working directory
    res = evaluate_run(tiny_run, regions=[{"file": "s.npy"}, {"file": "s.csv"}, 2.0])
    assert list(res) == ["file s.npy", "file s.csv", "|x_i| <= 2"]
    assert res["file s.npy"].n_states == 3 and res["file s.csv"].to_dict() == {
        **res["file s.npy"].to_dict(), "region": "file s.csv"}
    x_file = dict(held_out_states(tiny_run, [{"file": "s.csv"}]))["file s.csv"]
    assert torch.equal(x_file, torch.as_tensor(states, dtype=torch.get_default_dtype()))
    meta = json.loads((tiny_run.run_dir / "metrics.json").read_text())["config"]
    assert meta["regions"][0]["file"] == "s.npy" and len(meta["regions"][0]["sha256"]) == 64


@pytest.mark.parametrize("array, match", [
    (np.zeros((4, 3)), r"has shape \(4, 3\); expected \(k, 2\)"),
    (np.zeros(4), r"has shape \(4,\); expected \(k, 2\)"),
    (np.zeros((0, 2)), r"has shape \(0, 2\)"),
    (np.array([[0.0, 1.0], [np.inf, 0.0]]), "row 1, column 0 is inf"),
    (np.array([["a", "b"]]), "holds <U1 values; expected real numbers"),
])
def test_bad_state_files_are_refused(tmp_path, array, match):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(ConfigError, match=match):
        load_states_file(tmp_path / "bad.npy", 2, where="evaluation.regions[0].file")
    with pytest.raises(ConfigError, match="no such file of states"):
        load_states_file(tmp_path / "missing.npy", 2)
    (tmp_path / "bad.csv").write_text("1,2\n3,x\n")
    with pytest.raises(ConfigError, match="cannot read .*bad.csv as a .csv array"):
        load_states_file(tmp_path / "bad.csv", 2)


def test_cli_evaluate_region_and_states(tiny_run, tmp_path, capsys):
    np.save(tmp_path / "s.npy", np.array([[0.1, -0.2], [0.5, 0.3]]))
    rd = str(tiny_run.run_dir)
    assert main(["evaluate", rd, "--region", "{lower = [-0.5, -0.5], upper = [0.5, 1]}",
                 "--states", str(tmp_path / "s.npy")]) == 0
    out = capsys.readouterr().out
    assert "x in [-0.5, 0.5] x [-0.5, 1]" in out and "file " in out
    np.save(tmp_path / "wrong.npy", np.zeros((3, 5)))
    assert main(["evaluate", rd, "--states", str(tmp_path / "wrong.npy")]) == 2
    assert "--region/--states[0].file: " in capsys.readouterr().err
    assert main(["evaluate", rd, "--region", "{lower = [1, 0], upper = [0, 1]}"]) == 2
    assert "--region/--states[0]: lower[0] = 1.0 is above upper[0] = 0.0" in capsys.readouterr().err
    assert main(["evaluate", rd, "--region", "lower = 1"]) == 2
    assert "--region 'lower = 1'" in capsys.readouterr().err


def test_figures_span_the_per_state_regions(tmp_path):
    from nldpc.run.regions import region_half_widths

    ec = config_from_dict(_cfg({"regions": [BOX, 0.5]})).evaluation
    assert region_half_widths(ec, 2).tolist() == [1.0, 2.0]
    np.save(tmp_path / "s.npy", np.array([[0.1, -3.0], [-0.7, 0.2]]))
    only_file = config_from_dict(_cfg({"regions": [{"file": str(tmp_path / "s.npy")}]})).evaluation
    assert region_half_widths(only_file, 2).tolist() == pytest.approx([0.7, 3.0])
    assert region_half_widths(config_from_dict(_cfg({"boxes": [2.0, 3.0]})).evaluation, 2).tolist() == [3.0, 3.0]
