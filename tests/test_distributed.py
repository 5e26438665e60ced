"""Data-parallel training over 2 gloo ranks, stopped and resumed, against one uninterrupted process.

The ranks are started with ``torch.multiprocessing`` and the environment ``torchrun`` gives each
worker (``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``); they join the
group as the command line does (``nldpc.cli.distributed.join_group``), train until one rank asks
to stop, then continue with ``nldpc train --resume`` through ``nldpc.cli.main``, which joins a new
group from those variables as under torchrun. Both sessions run in the same two processes so
that torch is imported once per rank (most of the test's time is those imports and the four builds).
They train in float64, where the only difference from one process, the order of the additions
in the sums over the two shards, stays near 1e-15 per step. (In float32, AdamW's division by
the root of the second moment turns the rounding of the ``V`` gradients, which are mostly
cancellation noise near the origin, into steps of the size of the learning rate; the float32
difference after a few epochs is then ~1e-2, see benchmarks/distributed_training.py.)
"""

from __future__ import annotations

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

import nldpc
from conftest import tiny_config_dict
from nldpc.cli import main
from nldpc.run.config import config_to_toml
from nldpc.run.storage import load_tensors
from nldpc.training.distributed import share

EPOCHS = 4
# Batches of 32, 32 and 1 states: shards of 16 and, in the last batch, 1 and none (a rank without
# states adds nothing to that step); the V-only phase over the ranks too. The states are filtered by
# the stabilizability QPs (2 % of this box's are not stabilizable), which the two ranks share out: the
# 246 states come from both halves of the 256 candidates, rank 0's and rank 1's. The V phase's
# mini-batches of 16 trajectories are shared out the same way (the last, of 1, by one rank).
CONFIG = tiny_config_dict(initial_states={"n_train": 65, "n_dev": 21, "n_test": 160, "low": -2.5, "high": 2.5,
                                          "stabilizable_only": True},
                          training={"epochs": EPOCHS, "batch_size": 32, "checkpoint_every": 1,
                                    "lyapunov_epochs": 2, "lyapunov_steps": 10, "lyapunov_batch_size": 16})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, size: int, ports: tuple[int, int], cfg_path: str, out: str, stop_after: int) -> None:
    """One torchrun worker: float64; train_run stopped after ``stop_after`` epochs, then ``nldpc train --resume``.

    Both sessions in the same processes (torch imports once), each in its own process group.
    """
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(size), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(ports[0]))
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    from nldpc.cli.distributed import join_group, leave_group

    group = join_group("cpu")
    _check_broadcast(rank, group)
    _check_failed_qp(rank, group, cfg_path)
    epochs = iter(range(1, 10**6))
    try:  # only rank 1 asks to stop: every rank must stop after the same epoch
        run = nldpc.train_run(nldpc.load_config(cfg_path), out, progress=False, group=group,
                              stop=lambda: next(epochs) >= stop_after and rank == 1)
    finally:
        leave_group(group)
    assert run.training.status == "interrupted", run.training
    os.environ["MASTER_PORT"] = str(ports[1])
    rc = main(["train", "--resume", out, "--quiet"])
    assert rc == 0, f"rank {rank}: nldpc train --resume exit status {rc}"


def _seeded_modules(seed: int) -> tuple[torch.nn.Module, torch.nn.Module]:
    """Two modules of rank-dependent weights: float64 and float32 parameters, an int64 buffer."""
    torch.manual_seed(seed)
    a = torch.nn.Linear(3, 4).double()
    b = torch.nn.Linear(2, 5)
    b.register_buffer("count", torch.randint(0, 1000, (3,)))
    return a, b


def _check_broadcast(rank: int, group) -> None:
    """``broadcast_modules`` (one flat message per dtype) gives every rank rank 0's tensors, bit for bit."""
    from nldpc.training.distributed import broadcast_modules

    mine = _seeded_modules(rank)
    broadcast_modules(group, *mine)
    ref = _seeded_modules(0)
    got = [t for m in mine for t in [*m.parameters(), *m.buffers()]]
    want = [t for m in ref for t in [*m.parameters(), *m.buffers()]]
    assert all(g.dtype == w.dtype and torch.equal(g, w) for g, w in zip(got, want, strict=True)), rank


def _check_failed_qp(rank: int, group, cfg_path: str) -> None:
    """A stabilizability QP that fails on rank 1 only makes every rank raise (none waits for ever)."""
    import nldpc.baselines as baselines
    from nldpc.run.build import _stabilizable, build_problem

    problem = build_problem(nldpc.load_config(cfg_path))
    cand = problem.initial_states.sample(8, generator=torch.Generator().manual_seed(0))
    real = baselines.optimal_costs

    def broken(*args, **kwargs):
        raise RuntimeError("Clarabel could not decide the QP (injected)")

    baselines.optimal_costs = broken if rank == 1 else real
    try:
        with pytest.raises(RuntimeError, match="injected" if rank == 1 else "failed on another rank"):
            _stabilizable(problem.linear_box_data(), cand, group)
    finally:
        baselines.optimal_costs = real
    # ... and the group still works: the next sharded check gives every rank the one-process verdicts.
    assert torch.equal(_stabilizable(problem.linear_box_data(), cand, group),
                       _stabilizable(problem.linear_box_data(), cand, None))


def _weights(run_dir) -> dict[str, torch.Tensor]:
    return load_tensors(run_dir / "model.safetensors")[0]


def test_share_splits_every_count_into_contiguous_slices():
    for n in (0, 1, 5, 70, 71):
        for size in (1, 2, 3, 8):
            bounds = [share(n, r, size) for r in range(size)]
            assert bounds[0][0] == 0 and bounds[-1][1] == n
            assert all(a[1] == b[0] for a, b in zip(bounds, bounds[1:], strict=False))
            assert max(hi - lo for lo, hi in bounds) - min(hi - lo for lo, hi in bounds) <= 1


def test_two_gloo_ranks_stopped_and_resumed_train_the_one_process_weights(tmp_path):
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(config_to_toml(nldpc.config_from_dict(CONFIG)))
    one, cut = tmp_path / "one", tmp_path / "cut"
    before = (torch.get_default_dtype(), torch.get_num_threads())
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    try:
        assert main(["train", str(cfg_path), "--out", str(one), "--quiet"]) == 0
    finally:
        torch.set_default_dtype(before[0])
        torch.set_num_threads(before[1])
    # Stopped after epoch 2 on a request of rank 1 only, then resumed on 2 ranks by the command line.
    mp.start_processes(_rank, args=(2, (_free_port(), _free_port()), str(cfg_path), str(cut), 2), nprocs=2,
                       start_method="spawn")
    info = json.loads((cut / "model.json").read_text())["training"]
    assert info["status"] == "complete" and info["resumed_from_epoch"] == 2
    # Written once, by rank 0: one log line per epoch, the files of a one-process run.
    assert sorted(p.name for p in cut.iterdir()) == sorted(p.name for p in one.iterdir())
    lines = (cut / "train_log.jsonl").read_text().splitlines()
    assert [json.loads(s)["epoch"] for s in lines] == list(range(1, EPOCHS + 1))
    dev_ref = [json.loads(s)["dev"]["total"] for s in (one / "train_log.jsonl").read_text().splitlines()]
    assert [json.loads(s)["dev"]["total"] for s in lines] == pytest.approx(dev_ref, rel=1e-12)
    # The splits the two ranks filtered (each QP on one rank) are the one process's, bit for bit.
    s_one, s_cut = load_tensors(one / "splits.safetensors")[0], load_tensors(cut / "splits.safetensors")[0]
    assert all(torch.equal(s_one[k], s_cut[k]) for k in ("train", "dev", "test"))
    ref = _weights(one)
    res = _weights(cut)
    assert set(res) == set(ref) and all(t.dtype == torch.float64 for t in res.values())
    diff = max(float((ref[k] - res[k]).abs().max()) for k in ref)
    assert diff < 1e-9, f"2 ranks (stopped, resumed) differ from one uninterrupted process by {diff:g}"


def test_commands_that_run_in_one_process_refuse_torchrun(monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["evaluate", "no-such-run"]) == 2
    assert "torchrun" in capsys.readouterr().err


def test_train_under_torchrun_without_its_variables_is_refused(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    for k in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(k, raising=False)
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(config_to_toml(nldpc.config_from_dict(CONFIG)))
    assert main(["train", str(cfg_path), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "RANK" in err and "torchrun" in err and not (tmp_path / "r").exists()


@pytest.fixture
def one_rank_group():
    """A gloo group of this process alone (no spawn), destroyed after the test."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{_free_port()}", rank=0, world_size=1)
    try:
        yield dist.group.WORLD
    finally:
        dist.destroy_process_group()


def test_one_rank_group_trains_the_one_process_bits(one_rank_group, di_problem):
    """With one rank every share is the whole batch (weight 1): the sharded step is the plain one, bit for bit."""
    results = []
    for group in (None, one_rank_group):
        torch.manual_seed(0)
        policy = nldpc.MLPPolicy(2, 1, 3, layers=2, width=8, saturation="clamp", u_lower=[-1.0], u_upper=[1.0])
        V = nldpc.ICNNLyapunov(2, layers=2, width=8)
        gen = torch.Generator().manual_seed(1)
        X, Xdev = 4 * torch.rand(70, 2, generator=gen) - 2, 4 * torch.rand(20, 2, generator=gen) - 2
        r = nldpc.train(di_problem, policy, V, X, Xdev, epochs=3, batch_size=32, rollout="closed_loop",
                        rollout_steps=5, progress=False, group=group)
        r2 = nldpc.refine_lyapunov(di_problem, policy, V, X, Xdev, epochs=2, steps=5, progress=False, group=group)
        results.append(([h.dev for h in r.history], [h.train for h in r2.history],
                        [p.detach().clone() for p in [*policy.parameters(), *V.parameters()]]))
    (dev_a, v_a, w_a), (dev_b, v_b, w_b) = results
    assert [d["total"] for d in dev_b] == pytest.approx([d["total"] for d in dev_a], rel=1e-6)
    assert [d["lyapunov"] for d in v_b] == pytest.approx([d["lyapunov"] for d in v_a], rel=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(w_a, w_b, strict=True))
