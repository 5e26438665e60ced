"""Interrupted runs: SIGKILL then ``nldpc train --resume``, Ctrl-C, divergence, crash-safe commits.

The killed and interrupted runs must end with the weights of an uninterrupted run (same
config, seed and thread count), with one log line per epoch.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import nldpc
from conftest import tiny_config_dict, train_one_thread
from nldpc.cli import main
from nldpc.run.checkpoint import load_checkpoint, read_log
from nldpc.run.config import config_to_toml
from nldpc.run.experiment import resume_run

EPOCHS = 24
CONFIG = tiny_config_dict(training={"epochs": EPOCHS, "checkpoint_every": 3, "batch_size": 32},
                          initial_states={"n_train": 64, "n_dev": 16, "n_test": 8})


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: its weights and its log."""
    out = tmp_path_factory.mktemp("reference")
    run = train_one_thread(CONFIG, out / "run")
    return run, read_log(out / "run" / "train_log.jsonl")


def _config_file(tmp_path: Path) -> Path:
    p = tmp_path / "tiny.toml"
    p.write_text(config_to_toml(nldpc.config_from_dict(CONFIG)))
    return p


# The CLI in a child process whose ``stop`` hook, at the end of epoch ``n`` (its log line written,
# before that epoch's checkpoint), writes a marker file and waits for a signal: the test kills or
# interrupts it exactly there, however fast the machine trains.
_HELD_CLI = """
import sys, time
from pathlib import Path
import nldpc.run.experiment as experiment
from nldpc.cli import main
marker, n, real = Path(sys.argv[1]), int(sys.argv[2]), experiment.train_run
def train_run(*args, stop, **kwargs):
    calls = [0]
    def held():
        calls[0] += 1
        if calls[0] == n:
            marker.write_text("held")
            # Until SIGKILL, or SIGINT (the CLI's handler then requests the stop). Not signal.pause():
            # a SIGINT that arrives between the marker and the pause would leave it waiting forever.
            while not stop():
                time.sleep(0.01)
        return stop()
    return real(*args, stop=held, **kwargs)
experiment.train_run = train_run
sys.exit(main(sys.argv[3:]))
"""


def _start_training(tmp_path: Path, hold_at: int) -> tuple[subprocess.Popen, Path]:
    """Start ``nldpc train`` in a child held at the end of epoch ``hold_at``; return when it is held."""
    run, marker = tmp_path / "run", tmp_path / "held"
    cmd = [sys.executable, "-c", _HELD_CLI, str(marker), str(hold_at), "--threads", "1", "train",
           str(_config_file(tmp_path)), "--out", str(run), "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 300.0  # only a bound on a broken child; the test does not race it
    while not marker.is_file():
        if proc.poll() is not None:
            pytest.fail(f"training ended before it was held: {proc.communicate()[1].decode()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("training was not held at the epoch to interrupt at")
        time.sleep(0.01)
    return proc, run


def _same_weights(a: nldpc.TrainedRun, b: nldpc.TrainedRun) -> None:
    for x, y in ((a.policy, b.policy), (a.lyapunov, b.lyapunov)):
        sa, sb = x.state_dict(), y.state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            torch.testing.assert_close(sa[k], sb[k], rtol=1e-6, atol=1e-7, msg=k)


def _same_log(log: list[dict], ref: list[dict]) -> None:
    assert [r["epoch"] for r in log] == list(range(1, EPOCHS + 1))  # no epoch lost or repeated
    for r, q in zip(log, ref, strict=True):
        assert r["train"] == pytest.approx(q["train"], rel=1e-6) and r["dev"] == pytest.approx(q["dev"], rel=1e-6)


def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path, reference, one_thread, capsys):
    proc, run = _start_training(tmp_path, hold_at=5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    # Killed mid-run: a resumable folder, not a loadable model, and it says so.
    ckpt = load_checkpoint(run / "checkpoint.safetensors")
    done = len(read_log(run / "train_log.jsonl"))
    assert (ckpt.epoch, done) == (3, 5)  # killed after epoch 5: the checkpoint of epoch 3, K = 3
    with pytest.raises(nldpc.CorruptFileError, match="--resume"):
        nldpc.load(run)
    with pytest.raises(nldpc.ConfigError, match="unfinished run"):  # a fresh run will not overwrite it
        nldpc.train_run(nldpc.config_from_dict(CONFIG), run, progress=False)

    assert main(["--threads", "1", "train", "--resume", str(run), "--quiet"]) == 0
    resumed = nldpc.load(run)
    assert resumed.info["training"]["status"] == "complete"
    assert resumed.info["training"]["resumed_from_epoch"] == ckpt.epoch
    _same_weights(resumed, reference[0])
    _same_log(read_log(run / "train_log.jsonl"), reference[1])
    # Resuming a complete run does nothing.
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert "--resume RUN_DIR" not in capsys.readouterr().err


def test_ctrl_c_stops_cleanly_with_a_loadable_best_model(tmp_path, reference, one_thread):
    proc, run = _start_training(tmp_path, hold_at=4)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()
    assert b"Traceback" not in err and b"--resume" in err
    stopped = nldpc.load(run)  # the best weights so far, loadable
    info = stopped.info["training"]
    assert info["status"] == "interrupted" and info["stopped_at_epoch"] == 4
    # The best weights so far: the first minimum of the dev losses of epochs 1..4 (ties keep the first).
    dev = [r["dev"]["total"] for r in read_log(run / "train_log.jsonl")]
    assert info["best_epoch"] == 1 + dev.index(min(dev))
    # Stopped at an epoch boundary, with a checkpoint of exactly that epoch: nothing lost.
    assert load_checkpoint(run / "checkpoint.safetensors").epoch == info["stopped_at_epoch"]
    assert len(read_log(run / "train_log.jsonl")) == info["stopped_at_epoch"]

    resumed = resume_run(run, progress=False)
    _same_weights(resumed, reference[0])
    _same_log(read_log(run / "train_log.jsonl"), reference[1])


def test_keyboard_interrupt_inside_the_library_saves_the_best_weights(tmp_path, reference, one_thread):
    calls = {"n": 0}

    def interrupt() -> bool:  # Ctrl-C arriving during epoch 8 (the stop hook runs after each epoch)
        calls["n"] += 1
        if calls["n"] == 7:
            raise KeyboardInterrupt
        return False

    with pytest.raises(KeyboardInterrupt):
        nldpc.train_run(nldpc.config_from_dict(CONFIG), tmp_path / "run", progress=False, stop=interrupt)
    info = nldpc.load(tmp_path / "run").info["training"]
    assert info["status"] == "interrupted" and info["best_epoch"] <= 7
    assert load_checkpoint(tmp_path / "run" / "checkpoint.safetensors").epoch == 6
    _same_weights(resume_run(tmp_path / "run", progress=False), reference[0])


def test_divergence_names_epoch_and_term_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    import nldpc.training.loop as training

    real, calls = training.nldpc_loss, {"n": 0}

    def poisoned(*args, **kwargs):  # the Lyapunov term turns NaN in the training batch of epoch 6
        terms, traj = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 11:  # full batch: one training and one dev call per epoch
            nan = terms.lyapunov * float("nan")
            terms = dataclasses.replace(terms, total=terms.total + nan, lyapunov=nan)
        return terms, traj

    monkeypatch.setattr(training, "nldpc_loss", poisoned)
    cfg = tiny_config_dict(training={"epochs": 10, "checkpoint_every": 2})
    p = tmp_path / "c.toml"
    p.write_text(config_to_toml(nldpc.config_from_dict(cfg)))
    assert main(["train", str(p), "--out", str(tmp_path / "run"), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "diverged at epoch 6" in err and "non-finite" in err and "Traceback" not in err
    assert any(f"'{term}' term" in err for term in ("lyapunov", "total"))
    run = nldpc.load(tmp_path / "run")
    info = run.info["training"]
    assert info["status"] == "diverged" and info["diverged_epoch"] == 6 and info["best_epoch"] <= 5
    typed = run.training
    assert (typed.status, typed.diverged_epoch, typed.best_epoch) == ("diverged", 6, info["best_epoch"])
    assert typed.other == {}, "every key the trainer writes has a typed field"
    assert all(torch.isfinite(v).all() for v in run.policy.state_dict().values())
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.safetensors")
    assert ckpt.epoch == 4  # the last good checkpoint, not overwritten
    with pytest.raises(nldpc.ConfigError, match="resuming would repeat it"):
        resume_run(tmp_path / "run", progress=False)


def test_a_crash_during_the_final_commit_leaves_the_old_or_the_new_model(tmp_path, monkeypatch):
    import nldpc.run.folder as artifacts

    cfg = nldpc.config_from_dict(tiny_config_dict(training={"epochs": 2}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    old = {k: v.clone() for k, v in run.policy.state_dict().items()}
    new_policy = nldpc.build_policy(cfg, run.problem)
    new = new_policy.state_dict()

    # Crash before model.json is written: the previous model is intact.
    def crash(*args, **kwargs):
        raise OSError("power cut")

    monkeypatch.setattr(artifacts, "write_json", crash)
    with pytest.raises(OSError, match="power cut"):
        artifacts.save_model(run.run_dir, cfg, run.problem, new_policy, run.lyapunov)
    monkeypatch.undo()
    loaded = nldpc.load(run.run_dir)
    assert all(torch.equal(loaded.policy.state_dict()[k], old[k]) for k in old)

    # Crash after model.json, before the staged weights are renamed: load finishes the commit.
    real_replace = os.replace

    def crash_on_pending(src, dst):
        if str(src).endswith(".pending"):
            raise OSError("power cut")
        real_replace(src, dst)

    monkeypatch.setattr(artifacts.os, "replace", crash_on_pending)
    with pytest.raises(OSError, match="power cut"):
        artifacts.save_model(run.run_dir, cfg, run.problem, new_policy, run.lyapunov)
    monkeypatch.undo()
    assert (run.run_dir / "model.safetensors.pending").is_file()
    loaded = nldpc.load(run.run_dir)
    assert all(torch.equal(loaded.policy.state_dict()[k], new[k]) for k in new)
    assert not (run.run_dir / "model.safetensors.pending").exists()
    assert json.loads((run.run_dir / "model.json").read_text())["format_version"] == 1


def test_a_cut_last_log_line_is_dropped_on_resume(tmp_path, one_thread, reference):
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] >= 5

    run_dir = tmp_path / "run"
    nldpc.train_run(nldpc.config_from_dict(CONFIG), run_dir, progress=False, stop=stop)
    with open(run_dir / "train_log.jsonl", "ab") as fh:  # a line cut by a kill
        fh.write(b'{"epoch": 6, "train": {"tot')
    _same_weights(resume_run(run_dir, progress=False), reference[0])
    _same_log(read_log(run_dir / "train_log.jsonl"), reference[1])


# The V-only phase (refine_lyapunov) after the joint one, checkpointed too: interrupted in it,
# a run resumes inside it and ends with the weights of an uninterrupted run (its mini-batches'
# shuffles replayed).
JOINT, V_EPOCHS = 6, 8
CONFIG_V = tiny_config_dict(training={"epochs": JOINT, "checkpoint_every": 3, "batch_size": 32,
                                      "lyapunov_epochs": V_EPOCHS, "lyapunov_steps": 10, "lyapunov_region": 4.0,
                                      "lyapunov_samples": 40, "lyapunov_batch_size": 24},
                            initial_states={"n_train": 64, "n_dev": 16, "n_test": 8})


class _Killed(Exception):
    """Stands for a SIGKILL: the session ends at once, with no model written."""


@pytest.fixture(scope="module")
def v_reference(tmp_path_factory):
    """The uninterrupted two-phase run: its weights and both logs."""
    out = tmp_path_factory.mktemp("v_reference") / "run"
    run = train_one_thread(CONFIG_V, out)
    return run, read_log(out / "train_log.jsonl"), read_log(out / "lyapunov_log.jsonl")


def _at_call(n: int, action):
    """A ``stop`` hook (called once per epoch of either phase) that does ``action()`` at call ``n``."""
    calls = {"n": 0}

    def hook() -> bool:
        calls["n"] += 1
        return action() if calls["n"] == n else False

    return hook


def _counting():
    calls = {"n": 0}

    def hook() -> bool:
        calls["n"] += 1
        return False

    return hook, calls


def _kill():
    raise _Killed


def _identical(a: nldpc.TrainedRun, b: nldpc.TrainedRun) -> None:
    for x, y in ((a.policy, b.policy), (a.lyapunov, b.lyapunov)):
        sa, sb = x.state_dict(), y.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), "not bit-identical"


def _same_logs(run_dir: Path, ref) -> None:
    for name, want, n in (("train_log.jsonl", ref[1], JOINT), ("lyapunov_log.jsonl", ref[2], V_EPOCHS)):
        log = read_log(run_dir / name)
        assert [r["epoch"] for r in log] == list(range(1, n + 1)), name  # no epoch lost or repeated
        assert [(r["train"], r["dev"]) for r in log] == [(r["train"], r["dev"]) for r in want], name
    assert all(r["phase"] == "lyapunov" for r in read_log(run_dir / "lyapunov_log.jsonl"))


def test_a_kill_in_the_v_phase_resumes_inside_it_bit_identical(tmp_path, v_reference, one_thread):
    run_dir = tmp_path / "run"
    with pytest.raises(_Killed):  # killed after V epoch 5: the checkpoint is of V epoch 3
        nldpc.train_run(nldpc.config_from_dict(CONFIG_V), run_dir, progress=False, stop=_at_call(JOINT + 5, _kill))
    ckpt = load_checkpoint(run_dir / "checkpoint.safetensors")
    assert (ckpt.phase, ckpt.epoch) == ("lyapunov", 3)
    assert ckpt.joint["best_epoch"] == v_reference[0].info["training"]["best_epoch"]
    assert len(read_log(run_dir / "lyapunov_log.jsonl")) == 5
    kept = read_log(run_dir / "lyapunov_log.jsonl")[:3]
    with pytest.raises(nldpc.CorruptFileError, match="--resume"):
        nldpc.load(run_dir)

    hook, calls = _counting()
    resumed = resume_run(run_dir, progress=False, stop=hook)
    assert calls["n"] == V_EPOCHS - 3  # V epochs 4..8 only: no joint epoch, the V phase not restarted
    info = resumed.info["training"]
    assert info["status"] == "complete" and info["resumed_from_lyapunov_epoch"] == 3
    assert info["resumed_from_epoch"] == JOINT
    ref = v_reference[0].info["training"]
    for key in ("best_epoch", "best_dev_loss", "lyapunov_best_epoch", "lyapunov_dev_penalty",
                "lyapunov_extra_states"):
        assert info[key] == ref[key], key
    _identical(resumed, v_reference[0])
    _identical(nldpc.load(run_dir), v_reference[0])
    assert read_log(run_dir / "lyapunov_log.jsonl")[:3] == kept  # the epochs before the checkpoint are kept
    _same_logs(run_dir, v_reference)
    # Resuming the complete run does nothing.
    hook, calls = _counting()
    resume_run(run_dir, progress=False, stop=hook)
    assert calls["n"] == 0


def test_a_stop_in_the_v_phase_leaves_a_loadable_model_and_a_checkpoint(tmp_path, v_reference, one_thread):
    run_dir = tmp_path / "run"
    stopped = nldpc.train_run(nldpc.config_from_dict(CONFIG_V), run_dir, progress=False,
                              stop=_at_call(JOINT + 5, lambda: True))
    info = nldpc.load(run_dir).info["training"]
    assert info["status"] == "interrupted" and info["stopped_at_lyapunov_epoch"] == 5
    assert "V-only phase" in info["message"] and "--resume" in info["message"]
    # The best V epoch is the first minimum of the logged dev penalties, or 0 (the V it started from)
    # when none of them is below the recorded best.
    dev = [r["dev"]["lyapunov"] for r in read_log(run_dir / "lyapunov_log.jsonl")]
    best, penalty = info["lyapunov_best_epoch"], info["lyapunov_dev_penalty"]
    assert len(dev) == 5
    if best == 0:
        assert min(dev) >= penalty
    else:
        assert dev[best - 1] == penalty == min(dev) and min(dev) not in dev[:best - 1]
    # The frozen policy is the joint phase's result; V the best of its phase so far.
    assert all(torch.equal(v, v_reference[0].policy.state_dict()[k]) for k, v in stopped.policy.state_dict().items())
    ckpt = load_checkpoint(run_dir / "checkpoint.safetensors")
    assert (ckpt.phase, ckpt.epoch) == ("lyapunov", 5)  # nothing lost
    assert all(torch.equal(v, ckpt.best.weights["lyapunov"][k]) for k, v in stopped.lyapunov.state_dict().items())
    assert len(read_log(run_dir / "lyapunov_log.jsonl")) == 5
    with pytest.raises(nldpc.ConfigError, match="unfinished run"):
        nldpc.train_run(nldpc.config_from_dict(CONFIG_V), run_dir, progress=False)

    hook, calls = _counting()
    resumed = resume_run(run_dir, progress=False, stop=hook)
    assert calls["n"] == V_EPOCHS - 5
    assert resumed.info["training"]["resumed_from_lyapunov_epoch"] == 5
    _identical(resumed, v_reference[0])
    _same_logs(run_dir, v_reference)


def test_ctrl_c_in_the_v_phase_saves_the_best_weights_and_resumes(tmp_path, v_reference, one_thread):
    def ctrl_c():
        raise KeyboardInterrupt

    run_dir = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):  # at the end of V epoch 5 (the hook runs after each epoch)
        nldpc.train_run(nldpc.config_from_dict(CONFIG_V), run_dir, progress=False, stop=_at_call(JOINT + 5, ctrl_c))
    info = nldpc.load(run_dir).info["training"]
    assert info["status"] == "interrupted" and "V-only phase" in info["message"]
    assert info["best_epoch"] == v_reference[0].info["training"]["best_epoch"] and info["lyapunov_best_epoch"] <= 5
    assert load_checkpoint(run_dir / "checkpoint.safetensors").epoch == 3
    _identical(resume_run(run_dir, progress=False), v_reference[0])
    _same_logs(run_dir, v_reference)


def test_a_joint_checkpoint_without_a_phase_resumes_both_phases(tmp_path, v_reference, one_thread):
    from nldpc.run.storage import load_tensors, save_tensors

    run_dir = tmp_path / "run"
    with pytest.raises(_Killed):  # killed at joint epoch 4: checkpoint of epoch 3
        nldpc.train_run(nldpc.config_from_dict(CONFIG_V), run_dir, progress=False, stop=_at_call(4, _kill))
    path = run_dir / "checkpoint.safetensors"
    tensors, meta = load_tensors(path)
    assert meta.pop("phase") == "joint"
    save_tensors(path, tensors, meta)  # as written before checkpoints had a phase
    assert (load_checkpoint(path).phase, load_checkpoint(path).epoch) == ("joint", 3)
    (run_dir / "lyapunov_log.jsonl").write_text('{"epoch": 1}\n')  # stale: the V phase starts afresh
    _identical(resume_run(run_dir, progress=False), v_reference[0])
    _same_logs(run_dir, v_reference)


def test_a_damaged_v_phase_checkpoint_or_log_is_refused_naming_the_file(tmp_path, one_thread):
    import shutil

    from nldpc.run.storage import load_tensors, save_tensors

    good = tmp_path / "good"
    nldpc.train_run(nldpc.config_from_dict(CONFIG_V), good, progress=False, stop=_at_call(JOINT + 4, lambda: True))
    tensors, meta = load_tensors(good / "checkpoint.safetensors")
    assert meta["phase"] == "lyapunov"
    for i, edit in enumerate(({"phase": "refine"}, {"joint": "{}"}, {"joint": None})):
        run_dir = tmp_path / str(i)
        shutil.copytree(good, run_dir)
        damaged = {k: v for k, v in {**meta, **edit}.items() if v is not None}
        save_tensors(run_dir / "checkpoint.safetensors", tensors, damaged)
        with pytest.raises(nldpc.CorruptFileError, match="checkpoint.safetensors"):
            resume_run(run_dir, progress=False)
    run_dir = tmp_path / "log"
    shutil.copytree(good, run_dir)
    lines = (run_dir / "lyapunov_log.jsonl").read_text().splitlines(keepends=True)
    (run_dir / "lyapunov_log.jsonl").write_text("".join(lines[:2]))  # ends before the checkpoint's epoch 4
    with pytest.raises(nldpc.CorruptFileError, match="lyapunov_log.jsonl"):
        resume_run(run_dir, progress=False)


def test_training_summary_types_every_key_of_a_two_phase_run(v_reference):
    run = v_reference[0]
    t = run.training
    assert t.other == {}, f"keys without a typed field: {sorted(t.other)}"
    record = run.info["training"]
    assert (t.status, t.best_epoch, t.lyapunov_best_epoch) == ("complete", record["best_epoch"],
                                                              record["lyapunov_best_epoch"])
    assert 1 <= t.best_epoch <= JOINT and 1 <= t.lyapunov_best_epoch <= V_EPOCHS
    assert t.train_seconds == record["train_seconds"] and t.threads == 1


def test_training_summary_keeps_unknown_keys_and_refuses_a_non_object():
    from nldpc.run.folder import TrainingSummary

    t = TrainingSummary.from_json({"status": "complete", "best_epoch": 3, "from_the_future": [1, 2]})
    assert (t.status, t.best_epoch, t.message, t.other) == ("complete", 3, "", {"from_the_future": [1, 2]})
    assert TrainingSummary.from_json(None).status == "-"
    with pytest.raises(ValueError, match="'training' must be an object"):
        TrainingSummary.from_json(["complete"])


def test_a_v_phase_with_the_search_refuses_to_resume_mid_phase(tmp_path, one_thread):
    """The states ``training.lyapunov_adversarial`` adds are not saved: resuming inside that phase
    would train another V than the uninterrupted run, so it is refused with the reason."""
    import copy

    def ctrl_c():
        raise KeyboardInterrupt

    cfg = copy.deepcopy(CONFIG_V)
    cfg["training"].update(lyapunov_adversarial=16, lyapunov_batch_size=0)
    run_dir = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        nldpc.train_run(nldpc.config_from_dict(cfg), run_dir, progress=False, stop=_at_call(JOINT + 5, ctrl_c))
    with pytest.raises(nldpc.ConfigError, match="lyapunov_adversarial.*cannot resume"):
        resume_run(run_dir, progress=False)


def test_patience_ends_the_v_phase_early_complete_and_resumes_to_the_same_stop(tmp_path, one_thread):
    import copy

    data = copy.deepcopy(CONFIG_V)
    data["training"].update(lyapunov_lr=0.3, lyapunov_epochs=12)  # a step this large stalls within 12 epochs
    ref = train_one_thread(data, tmp_path / "ref")
    ref_log = read_log(tmp_path / "ref" / "lyapunov_log.jsonl")
    data["training"]["lyapunov_patience"] = 2
    run = train_one_thread(data, tmp_path / "early")
    info, log = run.info["training"], read_log(tmp_path / "early" / "lyapunov_log.jsonl")
    stop, best = len(log), info["lyapunov_best_epoch"]
    assert stop < 12, "the reference never stalls: this test would test nothing"
    assert info["status"] == "complete" and info["lyapunov_stopped_early_at"] == stop
    assert run.training.lyapunov_stopped_early_at == stop and run.training.other == {}
    assert "lyapunov_stopped_early_at" not in ref.info["training"]
    assert [(r["train"], r["dev"]) for r in log] == [(r["train"], r["dev"]) for r in ref_log[:stop]]
    devs = [r["dev"]["lyapunov"] for r in log]
    assert stop - best == 2 or devs[best - 1] == 0  # two epochs without a better one, the last of them here
    assert all(d >= info["lyapunov_dev_penalty"] for d in devs[best:])
    if ref.info["training"]["lyapunov_best_epoch"] == best:  # nothing later was better: the same V
        _identical(run, ref)
    # Killed in the V phase before the stop: the resumed run stops at the same epoch, with the same V.
    assert stop > 4
    killed = tmp_path / "killed"
    with pytest.raises(_Killed):
        nldpc.train_run(nldpc.config_from_dict(data), killed, progress=False, stop=_at_call(JOINT + 4, _kill))
    resumed = resume_run(killed, progress=False)
    assert resumed.info["training"]["lyapunov_stopped_early_at"] == stop
    _identical(resumed, run)
