"""Throughput of the statistical certificate: closed-loop steps per second.

The statistical certificate (paper, Theorem 1) rolls out the closed loop from ``m`` sampled
initial states and checks every step (state and input constraints, decrease of ``V``). This
times that work, batched, one thread: :func:`nldpc.closed_loop` followed by
:func:`nldpc.rollout_metrics`, for the double integrator and PVTOL configs and growing ``m``;
where ``nldpc.certificates`` exposes ``statistical_certificate`` it is timed as well. Prints
Markdown (and writes it with ``--out``).

Run::

    .venv/bin/python benchmarks/statistical_throughput.py --out benchmarks/results/statistical_throughput.md
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402

CASES = {"double integrator": "double_integrator", "PVTOL": "pvtol"}


def load_case(label: str, run: str | None):
    """Problem, policy, V and the first evaluation box of a case (a trained run or random weights)."""
    if run:
        r = nldpc.load(run)
        return r.problem, r.policy.eval(), r.lyapunov.eval(), r.config.evaluation.boxes[0], f"run `{run}`"
    name = CASES[label]
    path = _bench.ROOT / "configs" / f"{name}.toml"
    if not path.is_file():
        name = f"{name}_paper"
        path = _bench.ROOT / "configs" / f"{name}.toml"
    cfg = nldpc.load_config(path)
    torch.manual_seed(0)
    problem = nldpc.build_problem(cfg)
    return (problem, nldpc.build_policy(cfg, problem).eval(), nldpc.build_lyapunov(cfg, problem).eval(),
            cfg.evaluation.boxes[0], f"`configs/{name}.toml`, random weights")


def statistical_function():
    """``nldpc.certificates.statistical_certificate`` if the certificates package has it, else ``None``."""
    try:
        mod = importlib.import_module("nldpc.certificates")
    except ImportError:
        return None
    return getattr(mod, "statistical_certificate", None)


def best_time(fn, rounds: int) -> float:
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def time_checks(problem, policy, V, x0: torch.Tensor, steps: int, rounds: int) -> float:
    """Best seconds of one batched closed-loop rollout from ``x0`` and its per-trajectory checks."""
    def run() -> None:
        with torch.no_grad():
            traj = nldpc.closed_loop(problem.plant, policy, x0, steps)
        nldpc.rollout_metrics(problem, V, traj)

    return best_time(run, rounds)


def time_statistical(stat, problem, policy, V, x0: torch.Tensor, steps: int, rounds: int) -> float:
    return best_time(lambda: stat(problem, policy, V, x0, steps=steps), rounds)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN_DIR", help="NAME: di or pvtol")
    p.add_argument("--sizes", default="100,1000,10000,100000", help="numbers of sampled initial states m")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--tiny", action="store_true", help="small sizes, one round (smoke test)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.tiny:
        args.sizes, args.steps, args.rounds = "10,100", 5, 1
    torch.set_num_threads(1)
    runs = {{"di": "double integrator", "pvtol": "PVTOL"}.get(k, k): v
            for k, _, v in (item.partition("=") for item in args.run)}
    stat = statistical_function()
    rows, sources = [], []
    for label in CASES:
        problem, policy, V, box, source = load_case(label, runs.get(label))
        sources.append(f"{label}: {source}")
        for m in (int(s) for s in args.sizes.split(",")):
            x0 = nldpc.uniform_box_states(nldpc.Box.symmetric(box, problem.nx), m, seed=0)
            t = time_checks(problem, policy, V, x0, args.steps, args.rounds)
            rows.append((label, "closed_loop + rollout_metrics", m, args.steps, f"{t:.4f}",
                         f"{m * args.steps / t:.3g}"))
            if stat is not None:
                try:
                    t = time_statistical(stat, problem, policy, V, x0, args.steps, args.rounds)
                except TypeError as exc:  # an API this script does not know
                    print(f"statistical_certificate not timed: {exc}", file=sys.stderr)
                    stat = None
                else:
                    rows.append((label, "statistical_certificate", m, args.steps, f"{t:.4f}",
                                 f"{m * args.steps / t:.3g}"))
    notes = (f"Policies and V: {'; '.join(sources)}. States uniform in the config's first evaluation box; "
             f"one thread; best of {args.rounds}. Steps per second = m x steps / seconds.")
    text = _bench.header("Statistical certificate: closed-loop steps per second", argv, notes=notes)
    text += "\n" + _bench.table(("plant", "what", "m", "steps", "seconds (best)", "closed-loop steps / s"), rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
