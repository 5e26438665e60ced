"""Throughput of the statistical certificate: closed-loop steps per second on one CPU core.

Times :func:`nldpc.certificates.statistical_certificate` (rollout, constraint checks, ``V`` on
every visited state, the indicator and both bounds) for the double integrator with the
paper's 8 x 40 ICNN ``V`` (random weights: the cost does not depend on them) and, when a run
folder is given, with that run's own ``V``. One thread (``torch.set_num_threads(1)``); pin the
process to one core with ``taskset -c 0`` for the figure the issue asks for. Prints Markdown
(and writes it with ``--out``).

Run::

    taskset -c 0 .venv/bin/python benchmarks/certificate_throughput.py --run /tmp/di_run \\
        --out benchmarks/results/certificate_throughput.md
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.statistical import statistical_certificate  # noqa: E402


def case_paper_v() -> tuple:
    """Double integrator (recommended config) with an 8 x 40 ReLU ICNN, random weights."""
    cfg = nldpc.load_config(_bench.ROOT / "configs" / "double_integrator.toml")
    torch.manual_seed(0)
    problem = nldpc.build_problem(cfg)
    policy = nldpc.build_policy(cfg, problem).eval()
    V = nldpc.ICNNLyapunov(problem.nx, layers=8, width=40, activation_name="relu", offset="tangent").eval()
    return "double integrator, policy 4 x 20, ICNN V 8 x 40 (random weights)", problem, policy, V


def measure(problem, policy, V, *, m: int, steps: int, repeats: int) -> tuple[float, float, object]:
    """Best wall and CPU seconds over ``repeats`` runs, and the last certificate."""
    best_wall, best_cpu, cert = float("inf"), float("inf"), None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        cert = statistical_certificate(problem, policy, V, m=m, delta=1e-6, steps=steps, seed=1)
        best_wall = min(best_wall, time.perf_counter() - w)
        best_cpu = min(best_cpu, time.process_time() - c)
    return best_wall, best_cpu, cert


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", default=[], help="trained run folder(s) to time as well")
    ap.add_argument("--m", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cases = [case_paper_v()]
    for run in args.run:
        r = nldpc.load(run)
        V = r.lyapunov
        cases.append((f"run `{run}` ({r.config.name}, V = {type(V).__name__})", r.problem, r.policy.eval(), V.eval()))
    rows = []
    for label, problem, policy, V in cases:
        wall, cpu, cert = measure(problem, policy, V, m=args.m, steps=args.steps, repeats=args.repeats)
        n = args.m * args.steps
        rows.append([label, args.m, args.steps, f"{n / wall:,.0f}", f"{n / cpu:,.0f}", f"{wall:.2f}",
                     f"{cert.sigma_tilde:.4f}"])
    text = _bench.header("Statistical certificate throughput (closed-loop steps per second, one thread)", argv,
                         notes="Steps = m x T closed-loop steps, each with the policy, the plant, the state and "
                               "input checks and V at the visited state. CPU-time throughput is the figure "
                               "that does not depend on other work on the machine.")
    text += "\n" + _bench.table(["case", "m", "T", "steps/s (wall)", "steps/s (CPU time)", "best wall s",
                                 "sigma~ (uniform on the state box)"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
