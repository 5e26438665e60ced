"""Acceptance numbers of the PVTOL configs: closed-loop metrics on held-out states, training wall time.

For each config (default: ``pvtol``, ``pvtol_nonlinear``, ``pvtol_paper``) and each thread
count (default 1 and 2) the config is trained from scratch in its own process,
``nldpc --threads N train CONFIG --out RUN``, and its wall time taken (process start to end,
and the training loop alone as recorded in ``model.json``). The run of the first thread count
is evaluated with :func:`nldpc.evaluate_run` on 1000 held-out initial states uniform in each
box of ``evaluation.boxes`` (their own seed, independent of training): reach rate
``||x_50|| < 0.01``, trajectories with input / state violations, the fraction on which ``V``
decreases at every step with ``||x_k|| >= 0.01``, and (linear plants) the mean closed-loop
cost over the mean optimal constrained cost from the same states (QP, 50 steps, ``x_50 = 0``).
The clipped LQR law of the same problem is evaluated on the same states for comparison.
Prints Markdown: the command, the machine, the table, and the acceptance checks.

Run::

    .venv/bin/python benchmarks/evaluate_pvtol.py [--configs pvtol pvtol_nonlinear] [--threads 1 2]
        [--out runs/bench_pvtol] [--reuse]

``--reuse`` evaluates existing run folders instead of training. ``--time-epochs K`` only times:
each config is trained for ``K`` epochs of the first phase (the second, ``V``-only phase in
full) with each thread count, and the full first phase is extrapolated linearly in epochs
(on a machine whose cores are shared, a full run with more threads than free cores can take
many times longer than one thread, which says nothing about the code).
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.evaluation import VIOLATION_TOL, uniform_box_states  # noqa: E402
from nldpc.run.config import default_config_path  # noqa: E402
from nldpc.run.evaluate import reference_costs  # noqa: E402
from nldpc.run.folder import read_json  # noqa: E402
from nldpc.sets import Box  # noqa: E402

# Acceptance of issue 3, per config and region: (reach, decrease, cost ratio) lower/upper bounds.
ACCEPT = {
    ("pvtol", "|x_i| <= 1"): {"reach": 0.995, "decrease": 0.99, "cost_ratio": 1.05},
    ("pvtol_nonlinear", "|x_i| <= 0.5"): {"reach": 0.99},
}


def machine() -> str:
    """The shared machine line plus the load at start (the two-thread timings depend on it)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    return f"{_bench.machine()}; torch {torch.__version__}; load average at start {load[0]:.2f}"


def train(config: Path, out: Path, threads: int, epochs: int | None = None) -> dict:
    """Train in a fresh process; wall time of the process and of the training loop."""
    exe = Path(sys.executable).with_name("nldpc")
    cmd = [str(exe), "--threads", str(threads), "train", str(config), "--out", str(out), "--quiet", "--overwrite"]
    if epochs:
        cmd += ["--epochs", str(epochs)]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    info = read_json(out / "model.json")["training"]
    phase2 = info.get("lyapunov_seconds", 0.0)
    return {"threads": threads, "process_s": wall, "train_s": info["train_seconds"], "phase2_s": phase2,
            "load": (load0 + os.getloadavg()[0]) / 2, "command": shlex.join(cmd), "epochs": epochs}


def timing_table(names: list[str], threads: list[int], epochs: int, out: Path) -> list[str]:
    """Per-epoch time of the first phase with each thread count, and the extrapolated full run."""
    lines = ["| config | threads | epochs timed | phase 1 s/epoch | phase 2 (V) s | extrapolated training s | "
             "process s | load |", "|---|---|---|---|---|---|---|---|"]
    for name in names:
        config = default_config_path(name)
        full = nldpc.load_config(config).training.epochs
        for n in threads:
            t = train(config, out / f"{name}_time_t{n}", n, epochs)
            per = (t["train_s"] - t["phase2_s"]) / epochs
            total = per * full + t["phase2_s"]
            lines.append(f"| {name} | {n} | {epochs} | {per:.2f} | {t['phase2_s']:.0f} | {total:.0f} "
                         f"| {t['process_s']:.0f} | {t['load']:.1f} |")
            print(f"timed {name} with {n} threads", file=sys.stderr)
    return lines


def clipped_lqr(problem: nldpc.ControlProblem):
    """The policy ``clip(K x)`` with the LQR gain of the linearization, as an nldpc policy."""
    K, _ = nldpc.lqr_gain(*problem.plant.linearization(), problem.Q_x.double().numpy(), problem.Q_u.double().numpy())
    K_t = torch.as_tensor(K, dtype=torch.get_default_dtype())
    box = problem.input_set

    class ClippedLQR(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.anchor = torch.nn.Parameter(torch.zeros(()))  # evaluate() reads the device from a parameter

        def first_action(self, x: torch.Tensor) -> torch.Tensor:
            return box.clamp(x @ K_t.T.to(x))

    return ClippedLQR()


def evaluate_lqr(run) -> dict:
    ec, problem = run.config.evaluation, run.problem
    out = {}
    for i, b in enumerate(ec.boxes):
        x0 = uniform_box_states(Box.symmetric(b, problem.nx), ec.count, seed=ec.seed + i)
        ref = reference_costs(problem, x0, ec.steps)
        out[f"|x_i| <= {b:g}"] = nldpc.evaluate(
            problem, clipped_lqr(problem), run.lyapunov, x0, steps=ec.steps, reach_tol=ec.reach_tol, ball=ec.ball,
            stabilizable=None if ref is None else ref.feasible, optimal_cost=None if ref is None else ref.cost)
    return out


def row(config: str, policy: str, region: str, r, times: str) -> str:
    stab = "?" if r.n_stabilizable is None else str(r.n_stabilizable)
    ratio = "n/a" if not np.isfinite(r.cost_ratio) else f"{r.cost_ratio:.4f}"
    region = region.replace("|", "\\|")
    return (f"| {config} | {policy} | {region} | {r.n_states} | {stab} | {100 * r.reach_rate:.2f} % | "
            f"{r.input_violations} | {r.state_violations} | {100 * r.decrease_rate:.2f} % | {ratio} | {times} |")


def checks(config: str, region: str, r) -> list[str]:
    acc = ACCEPT.get((config, region))
    if acc is None:
        return []
    out = [f"reach {100 * r.reach_rate:.2f} % >= {100 * acc['reach']:.1f} %: "
           + ("met" if r.reach_rate >= acc["reach"] else "NOT met"),
           f"violations u {r.input_violations}, x {r.state_violations} == 0: "
           + ("met" if r.input_violations == r.state_violations == 0 else "NOT met")]
    if "decrease" in acc:
        out.append(f"V decreasing {100 * r.decrease_rate:.2f} % >= {100 * acc['decrease']:.0f} %: "
                   + ("met" if r.decrease_rate >= acc["decrease"] else "NOT met"))
    if "cost_ratio" in acc:
        out.append(f"cost ratio {r.cost_ratio:.4f} <= {acc['cost_ratio']}: "
                   + ("met" if r.cost_ratio <= acc["cost_ratio"] else "NOT met"))
    return [f"- {config}, {region}: " + "; ".join(out)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["pvtol", "pvtol_nonlinear", "pvtol_paper"])
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    p.add_argument("--out", default="runs/bench_pvtol")
    p.add_argument("--reuse", action="store_true", help="evaluate existing runs, do not train")
    p.add_argument("--time-epochs", type=int, default=0, help="only time K epochs per thread count")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.time_epochs:
        lines = timing_table(args.configs, args.threads, args.time_epochs, Path(args.out))
        print(f"Command: `{shlex.join([Path(sys.executable).name, *sys.argv])}`\n\nMachine: {machine()}\n")
        print("\n".join(lines))
        return 0
    header = [f"Command: `{shlex.join([Path(sys.executable).name, *sys.argv])}`", "", f"Machine: {machine()}", "",
              "| config | policy | region | states | stabilizable | reach \\|\\|x_50\\|\\| < 0.01 | u-viol | x-viol | "
              "V decreasing (learned V) | cost / optimal | training wall time |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines, accept, commands = [], [], []
    for name in args.configs:
        config = default_config_path(name)
        times = []
        if not args.reuse:
            for n in args.threads:
                t = train(config, Path(args.out) / f"{name}_t{n}", n)
                times.append(t)
                commands.append(t["command"])
        times_txt = "; ".join(f"{t['threads']} thr: {t['train_s']:.0f} s loop, {t['process_s']:.0f} s process "
                              f"(load {t['load']:.1f})" for t in times) or "(reused)"
        run_dir = Path(args.out) / f"{name}_t{args.threads[0]}"
        run = nldpc.load(run_dir)
        results = nldpc.evaluate_run(run)
        lqr = evaluate_lqr(run)
        for region, r in results.items():
            lines.append(row(name, "learned", region, r, times_txt))
            lines.append(row(name, "clipped LQR", region, lqr[region], ""))
            accept += checks(name, region, r)
        print(f"evaluated {name}", file=sys.stderr)
    print("\n".join(header + lines))
    print(f"\nViolation tolerance {VIOLATION_TOL:g}. Training commands:\n")
    print("\n".join(f"    {c}" for c in commands) or "    (none: --reuse)")
    print("\nAcceptance (issue 3):\n")
    print("\n".join(accept) or "- (no config with acceptance criteria evaluated)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
