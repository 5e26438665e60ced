"""Cost of one ``V``-phase step: ``V`` on every visited state against ``V`` only where the penalty reads it.

For a trained run folder, rebuilds the ``V`` phase's train trajectories (its saved splits plus the
seeded extra states, :func:`nldpc.run.experiment.lyapunov_training_states`), then times, side by
side in one process and one thread, the relative decrease penalty's forward and backward

* as before: ``V`` on all ``m (T + 1)`` states, then the penalty;
* as now: :func:`nldpc.training.loss.trajectory_decrease_penalty`, ``V`` on the states outside the
  decrease ball and their successors only,

and checks that both give the same penalty and gradient. Median of ``--repeat`` runs each.

Run::

    .venv/bin/python benchmarks/v_phase_step.py --run /tmp/di_run --out benchmarks/results/v_phase_step.md
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.run.experiment import lyapunov_training_states  # noqa: E402
from nldpc.training.loss import decrease_penalty, trajectory_decrease_penalty  # noqa: E402


def _full(problem, V, x):
    v = V(x.reshape(-1, x.shape[-1])).reshape(x.shape[:2])
    return decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1])


def _time(fn, problem, V, x, repeat: int) -> tuple[float, torch.Tensor, list[torch.Tensor]]:
    out, grads, times = None, None, []
    for _ in range(repeat + 1):  # the first run warms up
        V.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        out = fn(problem, V, x)
        out.backward()
        times.append(time.perf_counter() - t0)
        grads = [p.grad.clone() for p in V.parameters() if p.grad is not None]
    return statistics.median(times[1:]), out.detach(), grads


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (repeatable)")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for run_dir in args.run:
        run = nldpc.load(run_dir)
        problem, V = run.problem, run.lyapunov
        if problem.decrease_penalty != "relative":
            raise SystemExit(f"{run_dir}: objective.decrease_penalty is {problem.decrease_penalty!r}; the "
                             "compaction applies to 'relative' only")
        tr, _ = lyapunov_training_states(run)
        with torch.no_grad():
            x = nldpc.closed_loop(problem.plant, run.policy, tr, run.config.training.lyapunov_steps).x
        outside = x[:, :-1].norm(dim=-1) >= problem.decrease_ball
        t_full, v_full, g_full = _time(_full, problem, V, x, args.repeat)
        t_new, v_new, g_new = _time(trajectory_decrease_penalty, problem, V, x, args.repeat)
        diff = max([abs(float(v_full - v_new))] + [float((a - b).abs().max()) for a, b in zip(g_full, g_new,
                                                                                               strict=True)])
        rows.append([run.config.name, f"{x.shape[0]} x {x.shape[1]}", f"{float(outside.double().mean()):.3f}",
                     f"{1e3 * t_full:.1f}", f"{1e3 * t_new:.1f}", f"{t_full / t_new:.2f}", f"{diff:.2g}"])
    text = _bench.header("One V-phase step: V on every state against V where the penalty reads it", argv,
                         notes=f"One thread; median of {args.repeat} forward+backward passes each, same V, "
                               "same trajectories, in one process.")
    text += _bench.table(["run", "trajectories x states", "pairs outside the ball", "all states ms",
                          "where read ms", "speed-up", "max |difference| (penalty, gradient)"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
