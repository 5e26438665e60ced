"""The verifier's branch and bound on one process, a 2-worker process pool and a local 2-worker Ray cluster.

For each trained run (``--run``, or trained here from ``configs/double_integrator.toml`` and
``configs/pvtol.toml`` with ``--train-epochs``): the ball is chosen once (the sampled ``"auto"``
heuristic, or ``--ball``), then the same search (:func:`nldpc.certificates.parallel_search.sharded_search_level`
on the learned ``V``, the same models :func:`~nldpc.certificates.verify_region` builds, no wall-clock
limit, ``--max-cells`` cap; the largest level, or ``--level``) runs on each backend. With ``workers
= K`` the search runs in this process and bounds every large batch of cells (the search's rounds,
the ball's tightening for condition (d)) in K shares, K - 1 of them on long-lived workers; the
result is the serial one bit for bit, which the column "same" checks (status, levels, ball image,
cells). Reported: status, proven and refuted level, the ball image, cells, wall seconds, CPU
seconds (this process plus the workers'; their start-up not included), speed-up in wall time
against one process (``--repeat R``: every backend R times, interleaved, medians). The Ray
cluster's start is timed apart (column "start s"; its actor's start is inside the wall time); the
process pool's start (the forkserver, paid once per process, and the workers) is inside its wall
time. Prints Markdown (and writes it with ``--out``).

The PVTOL workload (``--workload pvtol``): ``configs/pvtol.toml`` trained for 20 epochs (training
is deterministic: the same weights on every run of this command with the same torch), then level
PVTOL_LEVEL proven with at most PVTOL_CELLS cells: a bounded problem whose result (status,
levels, ball image, cell count) is the same on every backend and does not depend on the machine's
speed; most of its time is the ball's tightening for condition (d), in rounds of 8192 cells::

    .venv/bin/python benchmarks/distributed_verify.py --workload pvtol --workdir /tmp/dv_pvtol \
        --out benchmarks/results/distributed_verify_pvtol.md

Run (on a quiet machine, with fully trained runs)::

    .venv/bin/nldpc --threads 1 train configs/double_integrator.toml --out /tmp/di_run
    .venv/bin/nldpc --threads 1 train configs/pvtol.toml --out /tmp/pvtol_run
    .venv/bin/python benchmarks/distributed_verify.py --run /tmp/di_run --run /tmp/pvtol_run --workers 2 \\
        --max-cells 5000000 --out benchmarks/results/distributed_verify.md

A search that stops at the cell limit is not comparable across backends (which cells were refined
differs); then prove a level instead, e.g. ``--level C_DI --level C_PVTOL`` with levels a little
below the largest ones found (``--train-epochs N`` trains both configs here instead of ``--run``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.parallel_search import keep_freed_memory, ray_session, sharded_search_level  # noqa: E402
from nldpc.certificates.verify import _input_mode, _setup  # noqa: E402
from nldpc.run.config import with_overrides  # noqa: E402

INF = float("inf")
CONFIGS = ("double_integrator.toml", "pvtol.toml")
PVTOL_EPOCHS, PVTOL_LEVEL, PVTOL_CELLS = 20, 0.02, 1_000_000  # --workload pvtol (see the docstring)


def train(config: Path, out: Path, epochs: int, tiny: bool) -> Path:
    cfg = nldpc.load_config(config)
    over = {"training": {"epochs": epochs, "lyapunov_epochs": epochs}}
    if tiny:
        over["initial_states"] = {"n_train": 64, "n_dev": 32, "n_test": 32}
    cfg = with_overrides(cfg, **over)
    print(f"training {config.name} ({epochs} epochs) into {out}", file=sys.stderr)
    nldpc.train_run(cfg, out, progress=False)
    return out


def timed_search(setup: dict, level: float | None, max_cells: int, **backend) -> tuple:
    w0, c0 = time.perf_counter(), time.process_time()
    res = sharded_search_level(setup["cl"], setup["Vm"], setup["xlo"], setup["xhi"], exempt=setup["r"], margin=0.0,
                               input_box=setup["in_box"], state_box=(setup["xlo"], setup["xhi"]), target=level,
                               time_limit=None, max_cells=max_cells, seed=0, **backend)
    return res, time.perf_counter() - w0, time.process_time() - c0 + res.worker_cpu


def bench_run(run_dir: str, level: float | None, args) -> str:
    run = nldpc.load(run_dir)
    problem, policy, V = run.problem, run.policy.eval(), run.lyapunov.eval()
    ball = args.ball if args.ball == "auto" else float(args.ball)
    xlo, xhi, ulo, uhi, cl, Vm, _, r, _, source, _ = _setup(problem, policy, V, ball, None, 0, 0.0)
    in_box, _ = _input_mode(cl, ulo, uhi)
    setup = dict(cl=cl, Vm=Vm, xlo=xlo, xhi=xhi, r=r, in_box=in_box)
    k = args.workers
    backends = (("1 process", {}), (f"process pool, {k} workers", {"workers": k}),
                (f"Ray local, {k} workers", {"workers": k, "ray": "local"}))
    runs: dict[str, list] = {name: [] for name, _ in backends}
    for rep in range(args.repeat):  # interleaved: the machine's drift hits every backend alike
        for name, opts in backends:
            start = None
            if "ray" in opts:
                s0 = time.perf_counter()
                with ray_session("local", k):
                    start = time.perf_counter() - s0
                    res, wall, cpu = timed_search(setup, level, args.max_cells, **opts)
            else:
                res, wall, cpu = timed_search(setup, level, args.max_cells, **opts)
            runs[name].append((res, wall, cpu, start))
            print(f"  {run.config.name}: {name} (repeat {rep + 1}): {res.status}, bound {res.bound:.6g}, {wall:.1f} s",
                  file=sys.stderr)
    rows, ref = [], None
    base = statistics.median(w for _, w, _, _ in runs["1 process"])  # the speed-ups' reference
    for name, _ in backends:
        res = runs[name][0][0]
        keys = {(r.status, r.bound, r.refuted, r.inner_level, r.worst_decrease, r.cells) for r, *_ in runs[name]}
        ref = ref or next(iter(keys))
        _, walls, cpus, starts = zip(*runs[name], strict=True)
        wall, cpu, each = statistics.median(walls), statistics.median(cpus), " / ".join(f"{w:.1f}" for w in walls)
        starts = [s for s in starts if s is not None]
        ball = "holds" if res.inner_level <= min(res.bound, level or INF) else f"fails ({res.inner_level:.4g})"
        rows.append([name, res.backend, res.status, f"{res.bound:.6g}", f"{res.refuted:.6g}", ball, res.cells,
                     "yes" if keys == {ref} else "NO", f"{wall:.1f}", each,
                     f"{cpu:.1f}", f"{statistics.median(starts):.1f}" if starts else "-", f"{base / wall:.2f}"])
    what = f"level {level:g}" if level is not None else "the largest level"
    text = (f"\n### {run.config.name} (`{run_dir}`)\n\n{problem.nx} states; ball r = {r:.4g} ({source}); "
            f"{what}, no time limit, at most {args.max_cells} cells.\n\n")
    cols = ["backend", "ran as", "status", "proven bound", "refuted", "ball image (d)", "cells", "same",
            "wall s (median)", "wall s (each repeat)", "CPU s", "start s", "speed-up"]
    return text + _bench.table(cols, rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", default=None, help="trained run folder (repeatable)")
    ap.add_argument("--train-epochs", type=int, default=None,
                    help="train the double integrator and PVTOL configs with this many epochs instead of --run")
    ap.add_argument("--workdir", default=None, help="where to train (default: a temporary folder)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ball", default="auto", help="exempt box half-width, or 'auto'")
    ap.add_argument("--level", type=float, action="append", default=None,
                    help="prove this level instead of the largest: one for every run, or one per run in order "
                         "(the double integrator, then PVTOL with --train-epochs)")
    ap.add_argument("--max-cells", type=int, default=2_000_000)
    ap.add_argument("--repeat", type=int, default=1,
                    help="run every backend this many times, interleaved; the table gives the medians")
    ap.add_argument("--tiny", action="store_true", help="a smoke run: tiny training sets, few cells")
    ap.add_argument("--workload", choices=("pvtol",), default=None,
                    help=f"pvtol: configs/pvtol.toml trained {PVTOL_EPOCHS} epochs (into --workdir, reused if there), "
                         f"level {PVTOL_LEVEL:g} with at most {PVTOL_CELLS} cells (see the docstring)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    keep_freed_memory()  # as `nldpc certify` does: the workers do it too
    if args.tiny:
        args.train_epochs, args.max_cells = args.train_epochs or 3, min(args.max_cells, 20_000)
    runs = list(args.run or [])
    if args.workload == "pvtol":
        if args.run or args.train_epochs is not None or args.level:
            ap.error("--workload pvtol sets the run, the level and the cells: no --run, --train-epochs, --level")
        args.level, args.max_cells = [PVTOL_LEVEL], PVTOL_CELLS
    with tempfile.TemporaryDirectory() as tmp:
        if args.workload == "pvtol":
            out = Path(args.workdir or tmp) / "pvtol"
            if not (out / "model.json").exists():
                train(_bench.ROOT / "configs" / "pvtol.toml", out, PVTOL_EPOCHS, False)
            runs.append(str(out))
        if args.train_epochs is not None:
            work = Path(args.workdir or tmp)
            runs += [str(train(_bench.ROOT / "configs" / c, work / Path(c).stem, args.train_epochs, args.tiny))
                     for c in CONFIGS]
        if not runs:
            ap.error("give --run RUN_DIR (repeatable) or --train-epochs N")
        text = _bench.header("Distributed verification: one process, a process pool, a local Ray cluster", argv,
                             extra_versions=("ray",),
                             notes=f"One torch thread per process; {args.workers} workers. Wall time includes "
                                   "the process pool's start; the Ray cluster's start is the column 'start s'. "
                                   "The levels are proven (sound bound propagation); with several workers the "
                                   "search is the serial one with its cells bounded in shares on the workers, "
                                   "so the results are the same bit for bit (column 'same').")
        levels = args.level or [None]
        if len(levels) not in (1, len(runs)):
            ap.error(f"--level: expected one value or one per run ({len(runs)}), got {len(levels)}")
        for run_dir, level in zip(runs, levels * len(runs) if len(levels) == 1 else levels, strict=True):
            text += bench_run(run_dir, level, args)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
