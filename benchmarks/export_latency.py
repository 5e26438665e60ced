"""Per-call latency of an exported C policy, beside onnxruntime, torch and OSQP MPC.

For a double-integrator-sized policy (nx = 2, nu = 1, N = 10, 4 x 20 relu) and a PVTOL-sized
one (nx = 6, nu = 2, N = 10, 4 x 20 relu), with random weights unless ``--run`` gives trained
runs: the policy is exported with :func:`nldpc.export.c_sources`, compiled with
``gcc -std=c99 -O2`` into a small timing harness and called many times in a loop in which
each state depends on the previous output (so calls cannot overlap: latency, not throughput).
Reported: the median over repetitions of the mean time per call. onnxruntime (one thread,
batch of 1), torch (one thread, batch of 1) and, for the double integrator, the implicit MPC
of :class:`nldpc.baselines.LinearMPC` (OSQP, N = 10, warm started along closed-loop
rollouts) are timed on the same machine for comparison. Prints Markdown.

Run (pin to one core where the machine is shared)::

    taskset -c 0 .venv/bin/python benchmarks/export_latency.py
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.export import c_export, policy_graph  # noqa: E402

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "{name}_policy.h"
#define NS 1024
static {T} X[NS][{M}_NX];
static int cmp(const void *a, const void *b)
{{ double d = *(const double *)a - *(const double *)b; return (d > 0) - (d < 0); }}
int main(int argc, char **argv)
{{
    long calls = atol(argv[1]), i;
    int reps = atoi(argv[2]), r, j;
    double *t = malloc(sizeof(double) * (size_t)reps);
    {T} x[{M}_NX], u[{M}_NU] = {{0}};
    unsigned s = 12345u;
    for (i = 0; i < NS; ++i)
        for (j = 0; j < {M}_NX; ++j) {{
            s = s * 1664525u + 1013904223u;  /* uniform in [-box, box) */
            X[i][j] = ({T})({box} * ((s >> 8) / 8388608.0 - 1.0));
        }}
    for (r = 0; r < reps; ++r) {{
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (i = 0; i < calls; ++i) {{
            for (j = 0; j < {M}_NX; ++j) x[j] = X[i & (NS - 1)][j];
            x[0] += ({T})1e-6 * u[0];  /* depend on the previous call */
            {name}_policy(x, u);
        }}
        clock_gettime(CLOCK_MONOTONIC, &b);
        t[r] = ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)calls;
    }}
    qsort(t, (size_t)reps, sizeof(double), cmp);
    printf("%.3f %.3f %g\n", t[reps / 2], t[0], (double)u[0]);
    free(t);
    return 0;
}}
"""


def random_policy(nx: int, nu: int, *, horizon: int = 10, seed: int = 0) -> nldpc.MLPPolicy:
    """4 x 20 relu policy with random weights, tanh saturation to |u| <= 1, pi(0) = 0, a base gain."""
    torch.manual_seed(seed)
    gains = 0.1 * np.random.default_rng(seed).normal(size=(horizon, nu, nx))
    return nldpc.MLPPolicy(nx, nu, horizon, layers=4, width=20, activation_name="relu", saturation="tanh",
                           u_lower=[-1.0] * nu, u_upper=[1.0] * nu, zero_at_origin=True, base_gains=gains).eval()


def time_c(policy, *, dtype: str, calls: int, reps: int, workdir: Path, cc: str, box: float) -> tuple[float, float]:
    """Median and best ns per call of the compiled C policy."""
    src = c_export.c_sources(policy_graph(policy), name="bench", dtype=dtype)
    d = workdir / dtype
    d.mkdir(parents=True, exist_ok=True)
    (d / src.header_name).write_text(src.header)
    (d / src.source_name).write_text(src.source)
    (d / "harness.c").write_text(HARNESS.format(name="bench", M="BENCH", T=c_export.C_TYPES[dtype][0], box=box))
    subprocess.run([cc, "-std=c99", "-O2", "harness.c", src.source_name, "-o", "bench", "-lm"], cwd=d, check=True)
    out = subprocess.run([str(d / "bench"), str(calls), str(reps)], capture_output=True, text=True, check=True)
    med, best, _ = out.stdout.split()
    return float(med), float(best)


def time_python(fn, states: np.ndarray, *, reps: int) -> float:
    """Median over ``reps`` of the mean ns per call of ``fn(state)``."""
    fn(states[0])
    per = []
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        for x in states:
            fn(x)
        per.append((time.perf_counter_ns() - t0) / len(states))
    return float(np.median(per))


def time_onnx(policy, states: np.ndarray, *, reps: int) -> float | None:
    try:
        import onnxruntime as ort

        from nldpc.export import onnx_export
    except ImportError:
        return None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    model = onnx_export.onnx_model(policy_graph(policy))
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    xs = states.astype(np.float32)[:, None, :]
    return time_python(lambda x: sess.run(["u"], {"x": x}), xs, reps=reps)


def time_torch(policy, states: np.ndarray, *, reps: int) -> float:
    xs = torch.as_tensor(states, dtype=torch.float32)[:, None, :]
    with torch.no_grad():
        return time_python(policy.first_action, xs, reps=reps)


def time_mpc(states: np.ndarray) -> float | None:
    """Median ns per step of OSQP MPC for the paper's double integrator (N = 10) along rollouts."""
    try:
        from nldpc.baselines import LinearMPC

        mpc = LinearMPC(np.array([[1.2, 1.0], [0.0, 1.0]]), np.array([[1.0], [0.5]]), horizon=10,
                        Q_x=5.0 * np.eye(2), Q_u=0.5 * np.eye(1), x_lb=np.full(2, -10.0), x_ub=np.full(2, 10.0),
                        u_lb=np.full(1, -1.0), u_ub=np.full(1, 1.0))
    except ImportError:
        return None
    times = np.concatenate([mpc.rollout(x0, 20)[2] for x0 in states])
    return float(np.median(times) * 1e9)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN_DIR",
                   help="time a trained run instead of the random policy of the same name (di or pvtol)")
    p.add_argument("--calls", type=int, default=200_000, help="C calls per repetition")
    p.add_argument("--reps", type=int, default=15, help="repetitions (median reported)")
    p.add_argument("--cc", default="gcc")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cc = shutil.which(args.cc)
    if cc is None:
        print(f"error: C compiler {args.cc!r} not found", file=sys.stderr)
        return 2
    cases = {"double integrator": random_policy(2, 1), "PVTOL": random_policy(6, 2, seed=1)}
    sources = dict.fromkeys(cases, "random weights")
    for item in args.run:
        key, _, path = item.partition("=")
        label = {"di": "double integrator", "pvtol": "PVTOL"}.get(key, key)
        cases[label], sources[label] = nldpc.load(path).policy, f"run {path}"
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, policy in cases.items():
            states = rng.uniform(-2.0, 2.0, size=(2000, policy.nx))
            c32 = time_c(policy, dtype="float32", calls=args.calls, reps=args.reps, workdir=Path(tmp) / label,
                         cc=cc, box=2.0)
            c64 = time_c(policy, dtype="float64", calls=args.calls, reps=args.reps, workdir=Path(tmp) / label,
                         cc=cc, box=2.0)
            ort_ns = time_onnx(policy, states[:1000], reps=5)
            torch_ns = time_torch(policy, states[:1000], reps=5)
            mpc_ns = time_mpc(rng.uniform(-2.0, 2.0, size=(25, 2))) if label == "double integrator" else None
            rows.append((label, policy, sources[label], c32, c64, ort_ns, torch_ns, mpc_ns))
    cc_version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    def us(ns: float | None) -> str:
        return "n/a" if ns is None else f"{ns / 1000:.3g}"

    print("## Exported C policy: latency per call\n")
    exe = os.path.relpath(sys.executable) if not os.path.relpath(sys.executable).startswith("..") else sys.executable
    print(f"Command: `{' '.join([exe, *sys.argv])}`"
          f"{' (pinned: taskset)' if hasattr(os, 'sched_getaffinity') and len(os.sched_getaffinity(0)) == 1 else ''}")
    print(f"Machine: {_bench.machine()}")
    print(f"Compiler: {cc_version}, `-std=c99 -O2`; Python {platform.python_version()}, torch {torch.__version__}, "
          f"nldpc {nldpc.__version__}\n")
    print("| policy | nx | nu | N | net | weights | C float32 (us) | C float64 (us) | onnxruntime (us) "
          "| torch (us) | OSQP MPC (us) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, pol, src, c32, c64, o, t, m in rows:
        net = f"{len(pol.net) // 2}x{pol.net[0].out_features} {pol.activation_name}"
        print(f"| {label} | {pol.nx} | {pol.nu} | {pol.horizon} | {net} | {src} | {us(c32[0])} (best {us(c32[1])}) "
              f"| {us(c64[0])} (best {us(c64[1])}) | {us(o)} | {us(t)} | {us(m)} |")
    print(f"\nC: median over {args.reps} repetitions of {args.calls} chained calls; onnxruntime and torch: batch of 1, "
          "one thread, median of 5 x 1000 calls from Python; OSQP MPC: median step time along 25 closed-loop "
          "rollouts of 20 steps (double integrator only).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
