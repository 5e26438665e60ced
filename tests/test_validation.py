"""Validation before any work: each malformed config, written to a file and given to
``nldpc train``, fails with exit status 2 and a message naming the file and the field,
and nothing is written. The 26 cases of ``test_config.py`` check the messages of the library
calls; these go through the file and the CLI, with the cross-field checks of the builders.
"""

from __future__ import annotations

import math

import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main

INF, NAN = math.inf, math.nan

# (patch of the tiny config, the field the message must name, a further fragment it must hold)
CASES = [
    ({"seed": -1}, "seed", "expected an integer in [0, 2**63)"),
    ({"seed": 1.5}, "seed", "expected an integer"),
    ({"name": 5}, "name", "expected a string"),
    ({"seeed": 1}, "seeed", "did you mean 'seed'"),
    ({"training": 5}, "training", "expected a table"),
    ({"plant": {"type": "linar"}}, "plant.type", "did you mean 'linear'"),
    ({"plant": {"AA": [[1.0]]}}, "AA", "did you mean 'A'"),
    ({"plant": {"A": [[1.0, 0.0], [0.0]]}}, "plant.A", "rows of equal length"),
    ({"constraints": {"x_min": "low"}}, "constraints.x_min", "expected a number, got 'low'"),
    ({"constraints": {"u_min": 2.0}}, "constraints.u_min[0]", "is above u_max[0]"),
    ({"constraints": {"x_max": [1.0, 2.0, 3.0]}}, "constraints.x_max", "expected a number or 2 numbers, got 3"),
    ({"constraints": {"x_min": 1.0}}, "constraints.x_min[0]", "must contain 0"),
    ({"constraints": {"terminal_min": 0.05}}, "constraints.terminal_min[0]", "must contain 0"),
    ({"constraints": {"terminal_max": None, "terminal_min": -0.1}}, "terminal_min", "give both"),
    ({"constraints": {"u_max": INF}}, "policy.saturation", "finite input bounds"),
    ({"constraints": {"x_min": NAN}}, "constraints.x_min", "NaN"),
    ({"objective": {"Q_x": [[1.0, 2.0], [3.0, 4.0]]}}, "objective.Q_x", "symmetric"),
    ({"objective": {"Q_x": [[1.0, 0.0], [0.0, -1.0]]}}, "objective.Q_x", "positive semidefinite"),
    ({"objective": {"Q_x": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}}, "objective.Q_x", "(2, 2) matrix"),
    ({"objective": {"Q_u": 0.0}}, "objective.Q_u", "objective.terminal_cost = 'dare'"),
    ({"objective": {"Q_h": INF}}, "objective.Q_h", "expected a finite number, got inf"),
    ({"objective": {"Q_g": -2.0}}, "objective.Q_g", "expected a number >= 0"),
    ({"objective": {"decrease_penalty": "relativ"}}, "objective.decrease_penalty", "did you mean 'relative'"),
    ({"objective": {"terminal_cost": "lqr"}}, "objective.terminal_cost", "one of 'none', 'dare'"),
    ({"objective": {"horizon": 0}}, "objective.horizon", "expected an integer >= 1"),
    ({"objective": {"decrease_ball": NAN}}, "objective.decrease_ball", "NaN"),
    ({"initial_states": {"distribution": "normal", "scale": -1.0}}, "initial_states.scale", "a number >= 0"),
    ({"initial_states": {"low": [3.0, 0.0]}}, "initial_states.low[0]", "is above initial_states.high[0]"),
    ({"initial_states": {"high": INF}}, "initial_states.high", "expected a finite number"),
    ({"initial_states": {"low": [1.0, 2.0, 3.0]}}, "initial_states.low", "2 numbers, got 3"),
    ({"initial_states": {"n_dev": 0}}, "initial_states.n_dev", "expected an integer >= 1"),
    ({"initial_states": {"stabilizable_only": "yes"}}, "initial_states.stabilizable_only", "true or false"),
    ({"policy": {"layers": -1}}, "policy.layers", "expected an integer >= 0"),
    ({"policy": {"activation": "Relu"}}, "policy.activation", "did you mean 'relu'"),
    ({"policy": {"bias": 1}}, "policy.bias", "expected true or false"),
    ({"policy": {"input_scale": "state_box"}, "constraints": {"x_min": -INF}}, "policy.input_scale", "finite"),
    ({"policy": {"saturation": "tanh"}, "constraints": {"u_min": 0.0}}, "policy.saturation", "u_min < 0 < u_max"),
    ({"policy": {"base": "lqr"}, "objective": {"terminal_cost": "none"},
      "plant": {"A": [[2.0, 0.0], [0.0, 1.0]], "B": [[0.0], [1.0]]}}, "policy.base = 'lqr'", "LQR"),
    ({"lyapunov": {"type": "convex"}}, "lyapunov.type", "one of 'icnn', 'quadratic'"),
    ({"lyapunov": {"smooth_d": -0.1}}, "lyapunov.smooth_d", "expected a number > 0"),
    ({"lyapunov": {"width": 2.5}}, "lyapunov.width", "expected an integer"),
    ({"lyapunov": {"eps": INF}}, "lyapunov.eps", "finite"),
    ({"training": {"lr": INF}}, "training.lr", "expected a finite number"),
    ({"training": {"batch_size": -4}}, "training.batch_size", "an integer >= 0"),
    ({"training": {"device": "gpu"}}, "training.device", "a torch device"),
    ({"training": {"checkpoint_every": 0}}, "training.checkpoint_every", "an integer >= 1"),
    ({"training": {"lr_schedule": "cosin"}}, "training.lr_schedule", "did you mean 'cosine'"),
    ({"training": {"grad_clip": -1.0}}, "training.grad_clip", "a number >= 0"),
    ({"training": {"weight_decay": "x"}}, "training.weight_decay", "expected a number"),
    ({"training": {"epcohs": 3}}, "epcohs", "did you mean 'epochs'"),
    ({"evaluation": {"boxes": [0.0]}}, "evaluation.boxes[0]", "a number > 0"),
    ({"evaluation": {"boxes": [1.0, INF]}}, "evaluation.boxes[1]", "finite"),
    ({"evaluation": {"steps": 0}}, "evaluation.steps", "an integer >= 1"),
    ({"evaluation": {"reach_tol": 0.0}}, "evaluation.reach_tol", "a number > 0"),
    ({"evaluation": {"seed": -5}}, "evaluation.seed", "an integer in [0, 2**63)"),
]
if not torch.cuda.is_available():
    CASES.append(({"training": {"device": "cuda"}}, "training.device", "CUDA is not available"))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == INF else "-inf" if v == -INF else repr(v))
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return str(v)


def _write(path, data: dict) -> None:
    """Any nested dict as TOML, malformed values included (``None`` drops a key)."""
    top = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    sections = [f"\n[{k}]\n" + "\n".join(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None)
                for k, v in data.items() if isinstance(v, dict)]
    path.write_text("\n".join(top) + "\n" + "\n".join(sections) + "\n")


def _patched(patch: dict) -> dict:
    data = tiny_config_dict()
    for sec, values in patch.items():
        data[sec] = {**data[sec], **values} if isinstance(values, dict) and isinstance(data.get(sec), dict) else values
    return data


def test_there_are_at_least_30_cases():
    assert len(CASES) >= 30
    assert len({field for _, field, _ in CASES}) >= 30  # distinct fields, not one field 30 ways


@pytest.mark.parametrize(("patch", "field", "fragment"), CASES, ids=[c[1] + ":" + c[2][:20] for c in CASES])
def test_malformed_config_fails_before_work_naming_file_and_field(tmp_path, capsys, patch, field, fragment):
    path = tmp_path / "bad_config.toml"
    _write(path, _patched(patch))
    out = tmp_path / "run"
    assert main(["train", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"{path}: " in err, err  # the file
    assert field in err, err  # the field
    assert fragment in err, err  # what was expected (and, in the message, what was given)
    assert not out.exists()  # nothing written before validation passed


def test_the_unmodified_config_is_valid(tmp_path):
    path = tmp_path / "good.toml"
    _write(path, tiny_config_dict())
    cfg = nldpc.load_config(path)
    problem = nldpc.build_problem(cfg)
    nldpc.build_policy(cfg, problem)
    nldpc.build_lyapunov(cfg, problem)


@pytest.mark.parametrize(("text", "fragment"), [
    ("[objective\n", "not valid TOML"),
    ("seed = 1\nseed = 2\n", "not valid TOML"),
    ("name = \"\xff\"\n", None),
])
def test_unreadable_config_files_name_the_file(tmp_path, text, fragment):
    path = tmp_path / "broken.toml"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(nldpc.ConfigError, match="broken.toml: not valid TOML"):
        nldpc.load_config(path)


def test_cli_train_arguments_are_checked(tmp_path, capsys):
    assert main(["train", "--quiet"]) == 2
    assert "--out RUN_DIR" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "give no CONFIG, --out, --epochs or --device" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path / "nothing")]) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_train_api_checks_its_resume_arguments(di_problem):
    pol = nldpc.MLPPolicy(2, 1, 3, layers=1, width=4)
    V = nldpc.ICNNLyapunov(2, layers=1, width=4)
    X = torch.randn(4, 2)
    with pytest.raises(ValueError, match="start_epoch"):
        nldpc.train(di_problem, pol, V, X, X, epochs=3, start_epoch=5, progress=False)
    with pytest.raises(ValueError, match="training.epochs"):
        nldpc.train(di_problem, pol, V, X, X, epochs=0, progress=False)
