"""Data-parallel training: one process against ``torchrun --nproc-per-node K`` (gloo), one thread each.

The shipped double-integrator config (``configs/double_integrator.toml``) scaled to ``--states``
training states (default 100 000) and ``--dev`` dev states, mini-batches of ``--batch-size``,
``--epochs`` epochs; the ``V``-only phase is off by default (``--lyapunov-epochs``) so that the
numbers are of the joint loop that the ranks share, and the states are not filtered by the
stabilizability QP (``stabilizable_only = false``: a QP per state for 10^5 states would dominate;
``--stabilizable-only`` turns it on, to time that phase, which the ranks share out).
Both runs are the command line as a user launches it::

    python -m nldpc --threads 1 train CFG --out ONE
    python -m torch.distributed.run --standalone --nproc-per-node K -m nldpc --threads 1 train CFG --out K_RANKS

Reported: median and total epoch wall time (from ``train_log.jsonl``), the training seconds, the
wall time of the whole command (imports and process start included) and the CPU time of all its
processes (``RUSAGE_CHILDREN``: the sum over the ranks and torchrun's agent) and of each rank (sampled
from ``/proc`` every 0.1 s; the agent's is the rest), the best dev loss, the
largest weight difference between the two runs, and the quality of each on held-out states
(``nldpc.evaluate_run``). The load average (``/proc/loadavg``) is recorded before and after each
run: on a shared machine the speed-up is only as good as the cores that were free.

Run::

    .venv/bin/python benchmarks/distributed_training.py --out benchmarks/results/distributed_training.md
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.run.config import config_to_toml, with_overrides  # noqa: E402
from nldpc.run.storage import load_tensors  # noqa: E402


def load_average() -> str:
    """The 1, 5 and 15 minute load averages."""
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def bench_config(args) -> nldpc.ExperimentConfig:
    base = nldpc.load_config(_bench.ROOT / "configs" / "double_integrator.toml")
    return with_overrides(
        base,
        initial_states={"n_train": args.states, "n_dev": args.dev, "n_test": 100,
                        "stabilizable_only": args.stabilizable_only},
        training={"epochs": args.epochs, "batch_size": args.batch_size, "lyapunov_epochs": args.lyapunov_epochs,
                  "lyapunov_batch_size": args.lyapunov_batch_size, "checkpoint_every": max(1, args.epochs)},
        evaluation={"count": args.eval_count},
    )


def _cpu_of(pid: int) -> tuple[float, str | None]:
    """CPU seconds (user + system) so far of process ``pid`` and its ``RANK`` (``None`` if not a rank)."""
    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    rank = next((e[5:].decode() for e in env if e.startswith(b"RANK=")), None)
    return (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK"), rank


class RankSampler(threading.Thread):
    """Samples the CPU seconds of every process below ``root`` that has a ``RANK`` (every 0.1 s).

    A process's last sample is at most 0.1 s before it exits, so a rank's figure misses at most
    that much of its exit; the agent's is the command's total less the ranks'.
    """

    def __init__(self, root: int) -> None:
        super().__init__(daemon=True)
        self.root, self.cpu, self.done = root, {}, threading.Event()

    def run(self) -> None:
        while not self.done.wait(0.1):
            for d in Path("/proc").iterdir():
                if not d.name.isdigit():
                    continue
                try:
                    ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                    if ppid == self.root:
                        secs, rank = _cpu_of(int(d.name))
                        if rank is not None:
                            self.cpu[rank] = secs
                except (OSError, ValueError, IndexError):  # gone, or not ours to read
                    continue


def run(cmd: list[str], out: Path) -> dict:
    """Run a training command; its timings, the CPU seconds of each rank, and the run folder's summary."""
    before = load_average()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=_bench.ROOT)
    sampler = RankSampler(proc.pid)
    sampler.start()
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t0
    sampler.done.set()
    sampler.join()
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{stderr[-3000:]}")
    log = [json.loads(s) for s in (out / "train_log.jsonl").read_text().splitlines()]
    info = json.loads((out / "model.json").read_text())["training"]
    secs = [r["seconds"] for r in log]
    return {"wall": wall, "cpu": cpu, "epoch_median": statistics.median(secs[1:] or secs), "epochs_total": sum(secs),
            "epochs": secs, "rank_cpu": dict(sorted(sampler.cpu.items())),
            "train_seconds": info["train_seconds"], "best_epoch": info["best_epoch"],
            "best_dev": info["best_dev_loss"], "dev": [r["dev"]["total"] for r in log],
            "load": (before, load_average())}


def quality(out: Path) -> dict:
    res = nldpc.evaluate_run(out, write=False)
    return {k: v for k, v in res.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--states", type=int, default=100_000)
    p.add_argument("--dev", type=int, default=5_000)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=10_000)
    p.add_argument("--lyapunov-epochs", type=int, default=0)
    p.add_argument("--lyapunov-batch-size", type=int, default=0,
                   help="trajectories per AdamW step of the V-only phase (0: full batch)")
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--stabilizable-only", action="store_true",
                   help="filter the states by the stabilizability QP (the shipped config's setting; the ranks "
                        "share the QPs out)")
    p.add_argument("--eval-count", type=int, default=1000)
    p.add_argument("--workdir", default=None, help="keep the run folders here (default: a temporary folder)")
    p.add_argument("--tiny", action="store_true", help="a smoke-test size (no meaningful timing)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.tiny:
        args.states, args.dev, args.epochs, args.batch_size, args.eval_count = 400, 100, 2, 200, 50
    torch.set_num_threads(1)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="nldpc-dist-"))
    work.mkdir(parents=True, exist_ok=True)
    cfg_path = work / "bench.toml"
    cfg_path.write_text(config_to_toml(bench_config(args)))
    py = sys.executable
    one, many = work / "one", work / f"ranks{args.ranks}"
    for d in (one, many):
        if d.exists():
            import shutil

            shutil.rmtree(d)
    r1 = run([py, "-m", "nldpc", "--threads", "1", "train", str(cfg_path), "--out", str(one), "--quiet"], one)
    rk = run([py, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(args.ranks), "-m", "nldpc",
              "--threads", "1", "train", str(cfg_path), "--out", str(many), "--quiet"], many)
    w1, wk = load_tensors(one / "model.safetensors")[0], load_tensors(many / "model.safetensors")[0]
    diff = max(float((w1[k] - wk[k]).abs().max()) for k in w1)
    scale = max(float(w1[k].abs().max()) for k in w1)
    q1, qk = quality(one), quality(many)
    rows = []
    for name, r, q in (("1 process", r1, q1), (f"torchrun, {args.ranks} ranks (gloo)", rk, qk)):
        qual = "; ".join(f"{reg}: reach {100 * v.reach_rate:.1f} %, viol. {v.input_violations}/{v.state_violations}, "
                         f"cost ratio {v.cost_ratio:.3f}, V decreasing {100 * v.decrease_rate:.1f} %"
                         for reg, v in q.items())
        ranks = r["rank_cpu"]
        split = (" (" + ", ".join(f"rank {k}: {v:.1f}" for k, v in ranks.items())
                 + f", agent: {r['cpu'] - sum(ranks.values()):.1f})" if ranks else "")
        rows.append([name, " / ".join(f"{v:.2f}" for v in r["epochs"]), f"{r['epoch_median']:.2f}",
                     f"{r['epochs_total']:.1f}", f"{r['train_seconds']:.1f}", f"{r['wall']:.1f}",
                     f"{r['cpu']:.1f}{split}", f"{r['best_dev']:.6g} (epoch {r['best_epoch']})", qual,
                     f"{r['load'][0]} -> {r['load'][1]}"])
    speed = r1["epochs_total"] / rk["epochs_total"]
    notes = (f"Config: `configs/double_integrator.toml` with {args.states} training and {args.dev} dev states "
             f"(uniform, {'filtered by the stabilizability QP' if args.stabilizable_only else 'not filtered'}), "
             f"mini-batches of {args.batch_size}, {args.epochs} epochs, V-only phase "
             f"{args.lyapunov_epochs} epochs"
             f"{f' on mini-batches of {args.lyapunov_batch_size}' if args.lyapunov_batch_size else ''}; "
             f"float32. Quality: `nldpc.evaluate_run` ({args.eval_count} held-out "
             "states per box, rates on the stabilizable ones).")
    text = _bench.header("Data-parallel training: one process against torchrun", argv, notes=notes) + "\n"
    text += _bench.table(["run", "epoch s (each)", "epoch s (median of 2nd on)", "epochs s (sum)", "training s",
                          "command wall s", "command CPU s (all processes; per rank, sampled)", "best dev loss",
                          "quality (held-out)", "load average before -> after"], rows)
    text += (f"\nSpeed-up of the epochs (sum of epoch seconds): {speed:.2f} x on {args.ranks} ranks. "
             f"Largest weight difference between the runs: {diff:.3g} (largest weight {scale:.3g}); dev loss "
             f"per epoch, 1 process: {', '.join(f'{v:.6g}' for v in r1['dev'])}; {args.ranks} ranks: "
             f"{', '.join(f'{v:.6g}' for v in rk['dev'])}.\n")
    _bench.write(args.out, text)


if __name__ == "__main__":
    main()
