"""Every file of a run folder damaged in turn: a clear error naming the file, never a deep traceback.

Two folders are damaged: a complete run (read by :func:`nldpc.load`, ``evaluate`` and the
JSON readers) and an interrupted one (read by :func:`nldpc.resume_run`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main
from nldpc.run.checkpoint import read_log
from nldpc.run.config import ConfigError
from nldpc.run.experiment import resume_run
from nldpc.run.folder import read_json
from nldpc.run.storage import CorruptFileError, load_tensors, save_tensors

CONFIG = tiny_config_dict(training={"epochs": 4, "checkpoint_every": 2},
                          initial_states={"n_train": 32, "n_dev": 16, "n_test": 8},
                          evaluation={"count": 16, "steps": 10})


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])


def _empty(p: Path) -> None:
    p.write_bytes(b"")


def _flip(p: Path) -> None:
    """One byte in the middle inverted (bit rot)."""
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


def _flip_tail(p: Path) -> None:
    """The last byte inverted: inside the tensor data of a safetensors file."""
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF
    p.write_bytes(bytes(data))


def _garbage(p: Path) -> None:
    p.write_bytes(b"\x00\x01not a file of this kind\xff" * 3)


def _delete(p: Path) -> None:
    p.unlink()


DAMAGE = {"truncated": _truncate, "empty": _empty, "flipped": _flip, "flipped_tail": _flip_tail,
          "garbage": _garbage, "deleted": _delete}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A complete, evaluated run and a run interrupted after epoch 3 of 4."""
    root = tmp_path_factory.mktemp("runs")
    cfg = nldpc.config_from_dict(CONFIG)
    nldpc.train_run(cfg, root / "complete", progress=False)
    nldpc.evaluate_run(root / "complete")
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] >= 3

    nldpc.train_run(cfg, root / "interrupted", progress=False, stop=stop)
    return root


def _copy(folders: Path, name: str, tmp_path: Path) -> Path:
    dst = tmp_path / name
    shutil.copytree(folders / name, dst)
    return dst


def _expect_clear_error(action, filename: str) -> str:
    with pytest.raises((CorruptFileError, ConfigError)) as info:
        action()
    message = str(info.value)
    assert filename in message, message
    assert "Traceback" not in message and "\n" not in message.strip()
    return message


COMPLETE_FILES = ["model.json", "model.safetensors", "config.toml", "splits.safetensors"]


@pytest.mark.parametrize("damage", sorted(DAMAGE))
@pytest.mark.parametrize("filename", COMPLETE_FILES)
def test_damaged_complete_run_fails_to_load_naming_the_file(folders, tmp_path, filename, damage):
    run = _copy(folders, "complete", tmp_path)
    DAMAGE[damage](run / filename)
    _expect_clear_error(lambda: nldpc.load(run), filename)


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_metrics_json_gives_a_clear_error(folders, tmp_path, damage):
    run = _copy(folders, "complete", tmp_path)
    DAMAGE[damage](run / "metrics.json")
    _expect_clear_error(lambda: read_json(run / "metrics.json"), "metrics.json")
    nldpc.load(run)  # the model itself is intact


@pytest.mark.parametrize("damage", sorted(DAMAGE))
@pytest.mark.parametrize("filename", ["checkpoint.safetensors", "train_log.jsonl", "config.toml",
                                      "splits.safetensors"])
def test_damaged_interrupted_run_fails_to_resume_naming_the_file(folders, tmp_path, filename, damage):
    run = _copy(folders, "interrupted", tmp_path)
    if filename == "checkpoint.safetensors" and damage == "deleted":
        pytest.skip("without a checkpoint the run starts over on its saved splits (tested below)")
    DAMAGE[damage](run / filename)
    _expect_clear_error(lambda: resume_run(run, progress=False), filename)


def test_resume_without_a_checkpoint_starts_over_on_the_saved_splits(folders, tmp_path):
    run = _copy(folders, "interrupted", tmp_path)
    (run / "checkpoint.safetensors").unlink()
    resumed = resume_run(run, progress=False)
    assert resumed.info["training"]["status"] == "complete"
    reference = nldpc.load(folders / "complete")
    for k, v in reference.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[k], v)


def _rehash(run: Path, name: str) -> None:
    """Update model.json to a file's new contents, as a careless or hostile edit would."""
    info = json.loads((run / "model.json").read_text())
    info["sha256"][name] = hashlib.sha256((run / name).read_bytes()).hexdigest()
    (run / "model.json").write_text(json.dumps(info))


@pytest.mark.parametrize("edit", ["nan", "shape", "missing"])
def test_weights_that_match_their_hash_but_not_the_config_are_rejected(folders, tmp_path, edit):
    run = _copy(folders, "complete", tmp_path)
    tensors, meta = load_tensors(run / "model.safetensors")
    name = next(k for k in tensors if k.startswith("policy.") and k.endswith("weight"))
    if edit == "nan":
        tensors[name] = torch.full_like(tensors[name], float("nan"))
    elif edit == "shape":
        tensors[name] = torch.zeros(3, 3)
    else:
        del tensors[name]
    save_tensors(run / "model.safetensors", tensors, meta)
    _rehash(run, "model.safetensors")
    message = _expect_clear_error(lambda: nldpc.load(run), "model.safetensors")
    assert ("non-finite" in message) if edit == "nan" else ("do not fit the config" in message)


@pytest.mark.parametrize("sidecar", [[], {"format_version": 1}, {"format_version": 99, "sha256": {}},
                                     {"format_version": 1, "sha256": {"model.safetensors": "0", "config.toml": 3}},
                                     {"format_version": 1, "sha256": {"../model.safetensors": "0",
                                                                      "config.toml": "0", "model.safetensors": "0"}}])
def test_malformed_sidecars_are_rejected(folders, tmp_path, sidecar):
    run = _copy(folders, "complete", tmp_path)
    (run / "model.json").write_text(json.dumps(sidecar))
    _expect_clear_error(lambda: nldpc.load(run), "model.json")


def test_a_checkpoint_from_another_run_is_refused(folders, tmp_path):
    run = _copy(folders, "interrupted", tmp_path)
    other = tmp_path / "other"
    nldpc.train_run(nldpc.config_from_dict({**CONFIG, "seed": 11}), other, progress=False)
    shutil.copy(other / "checkpoint.safetensors", run / "checkpoint.safetensors")
    message = _expect_clear_error(lambda: resume_run(run, progress=False), "checkpoint.safetensors")
    assert "does not match" in message


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_log_of_a_complete_run_is_reported_by_the_strict_reader(folders, tmp_path, damage):
    run = _copy(folders, "complete", tmp_path)
    DAMAGE[damage](run / "train_log.jsonl")
    _expect_clear_error(lambda: read_log(run / "train_log.jsonl", upto=4), "train_log.jsonl")


@pytest.mark.parametrize("filename", COMPLETE_FILES)
def test_cli_reports_a_damaged_run_without_traceback(folders, tmp_path, capsys, filename):
    run = _copy(folders, "complete", tmp_path)
    _flip(run / filename)
    assert main(["evaluate", str(run)]) == 2
    err = capsys.readouterr().err
    assert filename in err and "Traceback" not in err
