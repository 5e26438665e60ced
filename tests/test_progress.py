"""Training and verifier progress (tqdm on a terminal, plain lines elsewhere) and TensorBoard event files."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main
from nldpc.run.config import ConfigError, config_from_dict
from nldpc.training.progress import SearchProgress, TrainingProgress

TERMS = ("total", "objective", "lyapunov", "state", "input", "terminal", "local", "tangent")


class _TTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def _epoch_record(epoch: int, lr: float):
    from nldpc.training.loop import EpochRecord

    return EpochRecord(epoch, {k: 1.0 + epoch for k in TERMS}, {k: 0.5 for k in TERMS}, 0.01, lr)


def test_plain_lines_when_not_a_terminal_at_the_configured_interval():
    out = io.StringIO()
    bar = TrainingProgress(stream=out, lines=4)
    bar.start(phase="joint", total=100, start_epoch=0)
    for e in range(1, 101):
        bar.epoch(_epoch_record(e, 1e-3), phase="joint")
    bar.close()
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert [int(line.split()[2].split("/")[0]) for line in lines] == [1, 25, 50, 75, 100]
    last = lines[-1]
    assert last.startswith("joint epoch 100/100 (100%) total 101 objective 101 lyapunov 101 state 101 input 101 "
                           "terminal 101 local 101 tangent 101 | dev 0.5 | lr 0.001 |")
    assert "epochs/s, eta" in last


def test_terminal_shows_a_tqdm_bar_with_full_term_names():
    out = _TTY()
    bar = TrainingProgress(stream=out)
    bar.start(phase="joint", total=3, start_epoch=1)
    for e in (2, 3):
        bar.epoch(_epoch_record(e, 1e-3), phase="joint")
    bar.close()
    text = out.getvalue()
    assert "\r" in text and "3/3" in text and "epoch/s" in text
    final = text.split("\r")[-1]
    assert "total 4 objective 4 lyapunov 4 state 4 input 4 terminal 4 local 4 tangent 4 | dev 0.5" in final


def test_terminal_without_tqdm_gets_the_plain_lines(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "tqdm", None)  # the optional package missing
    out = _TTY()
    bar = TrainingProgress(stream=out, lines=2)
    bar.start(phase="joint", total=4, start_epoch=0)
    for e in range(1, 5):
        bar.epoch(_epoch_record(e, 1e-3), phase="joint")
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert [int(line.split()[2].split("/")[0]) for line in lines] == [1, 2, 4]
    search = SearchProgress(stream=out)
    search.start("learned", time_limit=5)
    assert search.every == 10.0


def test_eta_format():
    from nldpc.training.progress import _interval

    assert (_interval(59.6), _interval(61), _interval(3725)) == ("01:00", "01:01", "1:02:05")


def test_search_progress_lines_and_interval():
    out = io.StringIO()
    p = SearchProgress(stream=out)
    p.start("learned ICNN", time_limit=90)
    assert p.every == 10.0
    p(12.0, 0.25, float("inf"), 7, 1234)
    p.close()
    assert out.getvalue() == "      12 s: proven level 0.25, refuted above inf, 7 open cells, 1234 cells evaluated\n"
    tty = _TTY()
    p = SearchProgress(stream=tty)
    p.start("learned ICNN", time_limit=90)
    assert p.every == 0.5
    p(0.6, 0.25, 3.0, 7, 500)
    p(1.2, 0.5, 3.0, 5, 900)
    p.close()
    final = tty.getvalue().split("\r")[-1]
    assert "learned ICNN (limit 90 s)" in final and "900" in final and "proven level 0.5" in final


def test_quiet_training_prints_nothing(tmp_path, capsys):
    cfg = config_from_dict(tiny_config_dict(training={"epochs": 3}))
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


def test_cli_training_progress_to_a_log_is_plain_lines(tmp_path, capsys):
    cfg_path = tmp_path / "tiny.toml"
    from nldpc.run.config import config_to_toml

    cfg_path.write_text(config_to_toml(config_from_dict(tiny_config_dict(
        training={"epochs": 6, "lyapunov_epochs": 4}, logging={"progress_lines": 3}))))
    assert main(["--threads", "1", "train", str(cfg_path), "--out", str(tmp_path / "run")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    joint = [line for line in err.splitlines() if line.startswith("joint epoch")]
    lyap = [line for line in err.splitlines() if line.startswith("lyapunov epoch")]
    assert [line.split()[2] for line in joint] == ["1/6", "2/6", "4/6", "6/6"]
    assert [line.split()[2] for line in lyap] == ["1/4", "2/4", "4/4"]
    assert all("objective" in line and "terminal" in line for line in joint)
    assert main(["--threads", "1", "train", str(cfg_path), "--out", str(tmp_path / "quiet"), "--quiet"]) == 0
    assert not re.search(r"(joint|lyapunov) epoch \d+/", capsys.readouterr().err)


def _scalars(run: Path) -> dict[str, dict[str, list[tuple[int, float]]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = {}
    for phase in ("joint", "lyapunov"):
        acc = EventAccumulator(str(run / phase), size_guidance={"scalars": 0})
        acc.Reload()
        out[phase] = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    return out


def _expected(log: Path) -> dict[str, list[tuple[int, float]]]:
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    tags: dict[str, list[tuple[int, float]]] = {}
    for rec in lines:
        for part in ("train", "dev"):
            for k, v in rec[part].items():
                tags.setdefault(f"{part}/{k}", []).append((rec["epoch"], float(np.float32(v))))
        tags.setdefault("lr", []).append((rec["epoch"], float(np.float32(rec["lr"]))))
    return tags


def test_tensorboard_events_equal_the_run_logs(tmp_path):
    cfg = config_from_dict(tiny_config_dict(training={"epochs": 4, "lyapunov_epochs": 3, "lr_schedule": "cosine"},
                                            logging={"tensorboard": "tb"}))
    nldpc.train_run(cfg, tmp_path / "run", progress=False)
    got = _scalars(tmp_path / "run" / "tb")
    joint, lyap = _expected(tmp_path / "run" / "train_log.jsonl"), _expected(tmp_path / "run" / "lyapunov_log.jsonl")
    assert set(joint) == {*(f"train/{k}" for k in TERMS), *(f"dev/{k}" for k in TERMS), "lr"}
    assert got["joint"] == joint
    assert set(lyap) == {"train/lyapunov", "dev/lyapunov", "lr"} and got["lyapunov"] == lyap
    assert len({v for _, v in got["joint"]["lr"]}) == 4  # the cosine schedule, epoch by epoch


def test_tensorboard_from_the_cli_and_after_resume_each_epoch_once(tmp_path):
    cfg = config_from_dict(tiny_config_dict(training={"epochs": 5, "checkpoint_every": 2}))
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] >= 3

    tb = tmp_path / "tb"
    nldpc.train_run(cfg, tmp_path / "run", progress=False, stop=stop, tensorboard=tb)
    assert main(["--threads", "1", "train", "--resume", str(tmp_path / "run"), "--quiet",
                 "--tensorboard", str(tb)]) == 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb / "joint"), size_guidance={"scalars": 0})
    acc.Reload()
    steps = [e.step for e in acc.Scalars("dev/total")]
    assert steps == [1, 2, 3, 4, 5]
    want = _expected(tmp_path / "run" / "train_log.jsonl")["dev/total"]
    assert [(e.step, e.value) for e in acc.Scalars("dev/total")] == want


def test_tensorboard_config_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"logging\.tensorboard: expected a string"):
        config_from_dict(tiny_config_dict(logging={"tensorboard": 1}))
    with pytest.raises(ConfigError, match=r"logging\.progress_lines: expected an integer >= 1, got 0"):
        config_from_dict(tiny_config_dict(logging={"progress_lines": 0}))
    with pytest.raises(ConfigError, match="did you mean 'tensorboard'"):
        config_from_dict(tiny_config_dict(logging={"tensorbord": "tb"}))


def test_missing_tensorboard_package_is_a_clear_error_before_anything_is_written(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_tb(name, *args, **kw):
        if name == "tensorboard" or name.startswith("tensorboard."):
            raise ImportError("No module named 'tensorboard'")
        return real(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_tb)
    cfg = config_from_dict(tiny_config_dict(logging={"tensorboard": "tb"}))
    with pytest.raises(ConfigError, match=r"logging\.tensorboard = 'tb': .*pip install 'nldpc\[tensorboard\]'"):
        nldpc.train_run(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_training_loop_calls_its_callbacks(di_problem):
    from nldpc.training.progress import TrainingCallback

    class Spy(TrainingCallback):
        def __init__(self):
            self.calls = []

        def start(self, *, phase, total, start_epoch):
            self.calls.append(("start", phase, total, start_epoch))

        def epoch(self, record, *, phase):
            self.calls.append(("epoch", phase, record.epoch))

        def close(self):
            self.calls.append(("close",))

    torch.manual_seed(0)
    policy = nldpc.MLPPolicy(2, 1, di_problem.horizon, layers=1, width=4)
    lyap = nldpc.ICNNLyapunov(2, layers=1, width=4)
    spy = Spy()
    X = torch.rand(8, 2)
    nldpc.train(di_problem, policy, lyap, X, X, epochs=3, progress=False, callbacks=[spy])
    assert spy.calls == [("start", "joint", 3, 0), ("epoch", "joint", 1), ("epoch", "joint", 2),
                         ("epoch", "joint", 3)]  # not closed: the caller owns it


def test_verifier_search_reports_to_its_progress_object_at_its_interval(tmp_path, one_thread):
    from nldpc.certificates.certify import certify_run

    class Spy(SearchProgress):
        def __init__(self):
            super().__init__(stream=io.StringIO())
            self.events = []

        def start(self, name, *, time_limit):
            self.every = 0.0  # every iteration of the branch and bound
            self.events.append(("start", name, time_limit))

        def __call__(self, seconds, proven, refuted, open_cells, cells):
            self.events.append(("tick", proven, cells))

        def close(self):
            self.events.append(("close",))

    run = tmp_path / "run"
    nldpc.train_run(config_from_dict(tiny_config_dict()), run, progress=False)
    spy = Spy()
    report = certify_run(run, statistical=False, compare=False, time_limit=None, max_cells=200_000,
                          ball=0.1, falsify=False, write=False, search_progress=spy)  # one search, no clock
    assert spy.events[0] == ("start", "learned ICNNLyapunov", None) and spy.events[-1] == ("close",)
    ticks = [e for e in spy.events if e[0] == "tick"]
    assert ticks and all(b[2] >= a[2] for a, b in zip(ticks, ticks[1:], strict=False))  # cells only grow
    assert report.region is not None


def test_certify_quiet_prints_no_progress(tmp_path, capsys, one_thread):
    run = tmp_path / "run"
    nldpc.train_run(config_from_dict(tiny_config_dict()), run, progress=False)
    args = ["certify", str(run), "--m", "100", "--steps", "10", "--no-compare", "--time-limit", "none",
            "--max-cells", "200000", "--ball", "0.1", "--no-falsify"]
    assert main(args) == 0
    assert "formal: largest verified sublevel set of the learned V (no time limit)" in capsys.readouterr().err
    assert main([*args, "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"certificate written to {run / 'certificate.json'}"]
