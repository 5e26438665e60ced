"""The CLI end to end on a tiny config, and nldpc.load of the run folder it writes."""

from __future__ import annotations

import json

import pytest
import torch

import conftest
import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main
from nldpc.run.config import config_to_toml


def _write_config(tmp_path, **sections):
    p = tmp_path / "tiny.toml"
    p.write_text(config_to_toml(nldpc.config_from_dict(tiny_config_dict(**sections))))
    return p


def test_train_evaluate_load_end_to_end(tmp_path, capsys):
    cfg = _write_config(tmp_path)
    run = tmp_path / "run"
    assert main(["--threads", "1", "train", str(cfg), "--out", str(run), "--quiet"]) == 0
    for name in ("config.toml", "model.safetensors", "model.json", "splits.safetensors", "train_log.jsonl",
                 "checkpoint.safetensors"):
        assert (run / name).is_file(), name
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2, 3, 4, 5]
    assert set(log[0]["train"]) == {"total", "objective", "lyapunov", "state", "input", "terminal", "local", "tangent"}
    info = json.loads((run / "model.json").read_text())
    assert info["nx"] == 2 and info["nu"] == 1 and info["seed"] == 3
    assert info["versions"]["torch"] == torch.__version__

    assert main(["evaluate", str(run)]) == 0
    out = capsys.readouterr().out
    assert "|x_i| <= 2" in out
    metrics = json.loads((run / "metrics.json").read_text())["evaluation"]["|x_i| <= 2"]
    loaded = nldpc.load(run)
    # The rates recomputed here: 40 states uniform in |x_i| <= 2 from the evaluation seed, the closed
    # loop x+ = A x + B [pi(x)]_0 for 30 steps; reached when |x_30| < reach_tol; decreasing when
    # V(x_k+1) < V(x_k) at every step with |x_k| >= ball. All 40 are stabilizable here.
    ec = loaded.config.evaluation
    x = -2.0 + 4.0 * torch.rand(40, 2, generator=torch.Generator().manual_seed(ec.seed))
    A, B = torch.tensor(conftest.DI_A), torch.tensor(conftest.DI_B)
    decreasing = torch.ones(40, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(30):
            x_next = x @ A.T + loaded.policy(x)[:, 0] @ B.T
            decreasing &= (loaded.lyapunov(x_next) < loaded.lyapunov(x)) | (x.norm(dim=-1) < ec.ball)
            x = x_next
    reached = int((x.norm(dim=-1) < ec.reach_tol).sum())
    assert metrics["n_states"] == metrics["n_stabilizable"] == 40
    assert metrics["reach_rate"] == metrics["reach_rate_all"] == reached / 40
    assert metrics["decrease_rate"] == int(decreasing.sum()) / 40

    x = torch.randn(7, 2)
    assert loaded.policy(x).shape == (7, 3, 1)
    assert loaded.lyapunov(x).shape == (7,)
    assert torch.equal(loaded.policy.first_action(torch.zeros(1, 2)), torch.zeros(1, 1))
    assert loaded.splits()["test"].shape == (32, 2)


def test_cli_reports_config_errors_without_traceback(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[objective]\nQ_V = -2.0\n")
    assert main(["train", str(p), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "objective.Q_V" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()  # nothing written before validation passed


def test_load_rejects_corrupted_run(tmp_path):
    cfg = _write_config(tmp_path, training={"epochs": 1})
    run = tmp_path / "run"
    assert main(["train", str(cfg), "--out", str(run), "--quiet"]) == 0
    w = run / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(nldpc.CorruptFileError, match="do not match the hash"):
        nldpc.load(run)
    (run / "model.json").write_text("{not json")
    with pytest.raises(nldpc.CorruptFileError, match="corrupted JSON"):
        nldpc.load(run)
    assert main(["evaluate", str(run)]) == 2
