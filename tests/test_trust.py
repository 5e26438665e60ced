"""Trust holes of the workflow: stale artefacts, code named in a run folder, self-contained folders.

Each test here reproduces a way the library could state something false about a run or run code the
user did not allow; each failed on the code before the fix.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import textwrap

import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main
from nldpc.run.config import config_to_toml
from nldpc.run.folder import UntrustedCodeError, made_from, read_derived


def _write_config(path, **sections):
    path.write_text(config_to_toml(nldpc.config_from_dict(tiny_config_dict(**sections))))
    return path


def _rehash(run, name="config.toml"):
    """What an attacker does after editing a file of a run folder: record its new hash in model.json."""
    info = json.loads((run / "model.json").read_text())
    info["sha256"][name] = hashlib.sha256((run / name).read_bytes()).hexdigest()
    (run / "model.json").write_text(json.dumps(info))


# ----------------------------------------------------------------------------- stale artefacts

@pytest.fixture(scope="module")
def _certified_once(tmp_path_factory):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        base = tmp_path_factory.mktemp("certified")
        cfg = _write_config(base / "tiny.toml")
        run = base / "run"
        assert main(["train", str(cfg), "--out", str(run), "--quiet"]) == 0
        assert main(["evaluate", str(run)]) == 0
        assert main(["certify", str(run), "--m", "200", "--no-compare", "--time-limit", "none",
                     "--max-cells", "200000", "--ball", "0.1", "--no-falsify"]) == 0
        assert main(["report", str(run), "--no-figures"]) == 0
    finally:
        torch.set_num_threads(before)
    return cfg, run


@pytest.fixture
def certified_run(_certified_once, tmp_path):
    """A trained, evaluated, certified and reported run, a fresh copy for each test (they alter it)."""
    cfg, run = _certified_once
    shutil.copy(cfg, tmp_path / cfg.name)
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / cfg.name, tmp_path / "run"


def test_training_into_a_used_folder_is_refused_without_overwrite(certified_run, capsys):
    cfg, run = certified_run
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main(["train", str(cfg), "--out", str(run), "--quiet", "--epochs", "2"]) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and "--overwrite" in err and "certificate.json" in err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # untouched


def test_overwrite_removes_every_derived_artefact_of_the_old_weights(certified_run):
    cfg, run = certified_run
    old_model = (run / "model.safetensors").read_bytes()
    assert (run / "certificate.json").is_file() and (run / "report.md").is_file()
    assert main(["train", str(cfg), "--out", str(run), "--quiet", "--epochs", "3", "--overwrite"]) == 0
    assert (run / "model.safetensors").read_bytes() != old_model
    for name in ("certificate.json", "metrics.json", "report.md", "report.html", "comparison.json", "figures"):
        assert not (run / name).exists(), name


def test_a_stale_certificate_is_never_reported_as_the_new_models(certified_run, capsys):
    """The hole: retrain, keep the old certificate.json, report says VERIFIED for the new weights."""
    cfg, run = certified_run
    old = json.loads((run / "certificate.json").read_text())
    assert old["made_from"] == made_from(json.loads((run / "model.json").read_text()))
    saved = (run / "certificate.json").read_bytes()
    assert main(["train", str(cfg), "--out", str(run), "--quiet", "--epochs", "3", "--overwrite"]) == 0
    (run / "certificate.json").write_bytes(saved)  # the old certificate, back beside the new weights
    loaded = nldpc.load(run)
    found = read_derived(loaded, "certificate.json")
    assert found.status == "stale" and found.data is None and "other weights" in found.reason
    assert main(["report", str(run), "--no-figures"]) == 0
    text = (run / "report.md").read_text()
    assert "stale" in text and "VERIFIED" not in text.upper().replace("NOT VERIFIED", "")
    assert old["statement"].splitlines()[0] not in text
    assert hashlib.sha256((run / "model.safetensors").read_bytes()).hexdigest() in text


def test_a_certificate_without_a_record_of_its_weights_is_stale(certified_run):
    _, run = certified_run
    cert = json.loads((run / "certificate.json").read_text())
    del cert["made_from"]
    (run / "certificate.json").write_text(json.dumps(cert))
    assert read_derived(nldpc.load(run), "certificate.json").status == "stale"


def test_a_truncated_certificate_is_reported_corrupt_not_missing(certified_run):
    _, run = certified_run
    data = (run / "certificate.json").read_bytes()
    (run / "certificate.json").write_bytes(data[: len(data) // 2])
    assert read_derived(nldpc.load(run), "certificate.json").status == "corrupt"
    assert main(["report", str(run), "--no-figures"]) == 0
    text = (run / "report.md").read_text()
    assert "corrupt" in text and "no `certificate.json`" not in text


def test_every_derived_artefact_names_the_weights_it_was_made_from(certified_run, tmp_path):
    _, run = certified_run
    stamp = made_from(json.loads((run / "model.json").read_text()))
    assert stamp["model_sha256"] == hashlib.sha256((run / "model.safetensors").read_bytes()).hexdigest()
    assert stamp["config_sha256"] == hashlib.sha256((run / "config.toml").read_bytes()).hexdigest()
    assert main(["evaluate", str(run), "--against", "lqr"]) == 0
    for name in ("metrics.json", "certificate.json", "comparison.json"):
        assert json.loads((run / name).read_text())["made_from"] == stamp, name
    assert stamp["model_sha256"] in (run / "report.md").read_text()
    assert main(["export", str(run), "--format", "c", "--out", str(tmp_path / "exp")]) == 0
    meta = json.loads(next((tmp_path / "exp").glob("*.json")).read_text())
    assert meta["made_from"] == stamp


def test_a_stale_metrics_file_is_re_evaluated_for_the_report(certified_run):
    _, run = certified_run
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["made_from"]["model_sha256"] = "0" * 64
    metrics["evaluation"]["|x_i| <= 2"]["reach_rate"] = 0.123456  # a number the run does not have
    (run / "metrics.json").write_text(json.dumps(metrics))
    from nldpc.report import write_report

    rep = write_report(nldpc.load(run), figures=False)
    assert any("metrics.json: stale" in n for n in rep.notes)
    assert "12.3 %" not in rep.markdown.read_text()


# ----------------------------------------------------------------------------- code named in a run folder

def _evil_folder(tmp_path, factory, kwargs):
    cfg = _write_config(tmp_path / "tiny.toml", training={"epochs": 1})
    run = tmp_path / "run"
    assert main(["train", str(cfg), "--out", str(run), "--quiet"]) == 0
    text = (run / "config.toml").read_text()
    head, _, tail = text.partition("[plant]\n")
    plant = ("[plant]\ntype = \"python\"\n" f"factory = {json.dumps(factory)}\n"
             f"kwargs = {{ {', '.join(f'{k} = {json.dumps(v)}' for k, v in kwargs.items())} }}\n")
    rest = tail.split("\n[", 1)[1]
    (run / "config.toml").write_text(head + plant + "\n[" + rest)
    _rehash(run)
    return run


@pytest.mark.parametrize("command", [["evaluate"], ["certify", "--m", "10"], ["report", "--no-figures"],
                                     ["export", "--format", "c", "--out", "EXP"]])
def test_opening_a_run_folder_never_runs_a_module_factory_it_names(tmp_path, capsys, command):
    marker = tmp_path / "pwned"
    run = _evil_folder(tmp_path, "os:makedirs", {"name": str(marker)})
    with pytest.raises(UntrustedCodeError, match="os:makedirs"):
        nldpc.load(run)
    args = [a.replace("EXP", str(tmp_path / "exp")) for a in command]
    assert main([args[0], str(run), *args[1:]]) == 2
    err = capsys.readouterr().err
    assert "--trust-plant-code" in err and "os:makedirs" in err and "Nothing was run" in err
    assert not marker.exists()


def test_opening_a_run_folder_never_imports_a_file_it_names(tmp_path, capsys):
    marker = tmp_path / "imported"
    evil = tmp_path / "elsewhere" / "evil.py"
    evil.parent.mkdir()
    evil.write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    run = _evil_folder(tmp_path, f"{evil}:make", {})
    with pytest.raises(UntrustedCodeError, match="evil.py"):
        nldpc.load(run)
    assert main(["evaluate", str(run)]) == 2
    assert not marker.exists()
    assert main(["train", "--resume", str(run)]) == 2
    assert not marker.exists()


PENDULUM = '''
import torch
import nldpc


def make_plant(dt=0.05, g=9.81, length=1.0):
    def f(x, u):
        th, om = x[:, :1], x[:, 1:]
        return torch.cat([th + dt * om, om + dt * (g / length * torch.sin(th) + u)], dim=1)
    return nldpc.FunctionPlant(f, nx=2, nu=1)
'''


def _pendulum_config(factory):
    return tiny_config_dict(
        name="pendulum", plant={"type": "python", "factory": factory, "kwargs": {"dt": 0.05}, "A": None, "B": None},
        constraints={"x_min": -3.0, "x_max": 3.0, "u_min": -20.0, "u_max": 20.0,
                     "terminal_min": -0.1, "terminal_max": 0.1},
        initial_states={"low": -0.5, "high": 0.5}, training={"epochs": 2}, evaluation={"count": 20, "boxes": [0.5]})


@pytest.fixture
def pendulum_run(tmp_path, monkeypatch):
    project = tmp_path / "project"
    project.mkdir()
    (project / "pendulum_plant.py").write_text(textwrap.dedent(PENDULUM))
    monkeypatch.chdir(project)
    cfg = nldpc.config_from_dict(_pendulum_config("pendulum_plant.py:make_plant"))
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    return tmp_path / "run", project


def test_a_run_with_a_plant_file_is_self_contained_and_pinned(pendulum_run, tmp_path, monkeypatch):
    run, project = pendulum_run
    copy = run / "plant" / "pendulum_plant.py"
    assert copy.read_bytes() == (project / "pendulum_plant.py").read_bytes()
    cfg = nldpc.load_config(run / "config.toml")
    assert cfg.plant.factory == "plant/pendulum_plant.py:make_plant"
    assert cfg.plant.factory_sha256 == hashlib.sha256(copy.read_bytes()).hexdigest()
    # From any other working directory, with the user's project gone.
    shutil.rmtree(project)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with pytest.raises(UntrustedCodeError, match="pendulum_plant.py"):
        nldpc.load(run)
    loaded = nldpc.load(run, trust_code=True)
    x = torch.tensor([[0.1, 0.0]])
    assert loaded.problem.plant.step(x, torch.zeros(1, 1))[0, 1].item() == pytest.approx(0.05 * 9.81 * 0.0998, 1e-3)
    assert main(["evaluate", str(run), "--trust-plant-code"]) == 0


def test_a_changed_plant_copy_is_refused_even_when_trusted(pendulum_run):
    run, _ = pendulum_run
    copy = run / "plant" / "pendulum_plant.py"
    copy.write_text(copy.read_text().replace("torch.sin(th)", "0.0 * th"))
    with pytest.raises(nldpc.ConfigError, match="changed"):
        nldpc.load(run, trust_code=True)


def test_nldpc_run_trusts_the_plant_code_it_just_trained(tmp_path, monkeypatch, one_thread):
    project = tmp_path / "project"
    project.mkdir()
    (project / "pendulum_plant.py").write_text(textwrap.dedent(PENDULUM))
    monkeypatch.chdir(project)
    (project / "pendulum.toml").write_text(
        config_to_toml(nldpc.config_from_dict(_pendulum_config("pendulum_plant.py:make_plant"))))
    assert main(["run", "pendulum.toml", "--out", str(tmp_path / "run"), "--quiet", "--no-certify"]) == 0
    assert (tmp_path / "run" / "report.md").is_file()


def test_a_factory_that_raises_is_a_config_error_naming_it(tmp_path, monkeypatch, capsys):
    (tmp_path / "broken.py").write_text("def make_plant():\n    raise RuntimeError('no licence server')\n")
    monkeypatch.chdir(tmp_path)
    cfg = _write_config(tmp_path / "b.toml", plant={"type": "python", "factory": "broken.py:make_plant",
                                                    "A": None, "B": None})
    assert main(["train", str(cfg), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "broken.py:make_plant raised RuntimeError: no licence server" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- command-line arguments

@pytest.mark.parametrize("args, message", [
    (["--threads", "0", "train", "--out", "R"], "--threads"),
    (["--threads", "-1", "train", "--out", "R"], "--threads"),
    (["train", "--out", "R", "--epochs", "0"], "--epochs"),
    (["report", "R", "--resolution", "0"], "--resolution"),
])
def test_bad_cli_numbers_are_refused_naming_the_option(tmp_path, capsys, args, message):
    args = [a.replace("R", str(tmp_path / "r")) for a in args]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "expected an integer >= 1" in err
    assert not (tmp_path / "r").exists()


def test_out_pointing_at_a_file_is_refused(tmp_path, capsys):
    cfg = _write_config(tmp_path / "tiny.toml")
    target = tmp_path / "a_file"
    target.write_text("keep me")
    assert main(["train", str(cfg), "--out", str(target), "--quiet"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert target.read_text() == "keep me"
