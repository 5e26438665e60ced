"""Closing the ball of a trained run's quadratic ``V``: with ``V`` itself against the linear piece's own ``P``.

For each run folder (not modified) whose ``V`` is quadratic and whose policy is piecewise linear,
side by side in one process, one thread: :func:`nldpc.certificates.local.close_with_own_quadratic`
(``V``'s own ``P`` on the linear piece, branch and bound over the ball outside it) and
:func:`nldpc.certificates.local.local_stability` (the discrete Lyapunov ``P`` of the linear piece,
branch and bound over an ellipsoid around the ball), each with the same time limit, on the ball
``r`` that ``verify_region``'s ``"auto"`` choice picks (or ``--ball``). Reports whether each closed the
ball, the linear box ``rho``, the proven ``mu``, the cells and the wall time.

Run::

    .venv/bin/python benchmarks/ball_closure.py --run runs/pvtol --time-limit 300 \\
        --out benchmarks/results/ball_closure_pvtol.md
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.ball import suggest_ball  # noqa: E402
from nldpc.certificates.local import close_with_own_quadratic, local_stability  # noqa: E402
from nldpc.certificates.networks import QuadraticModel, closed_loop_model  # noqa: E402


def _cells(reason: str) -> str:
    m = re.search(r"\((\d+) cells\)", reason)
    return m.group(1) if m else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (repeatable)")
    ap.add_argument("--time-limit", type=float, default=300.0, help="seconds for each closure's branch and bound")
    ap.add_argument("--ball", type=float, default=0.0, help="half-width r of the ball (0: the auto choice)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    text = _bench.header("Closing the ball of a quadratic V", argv,
                         notes="One thread; both closures of each run side by side in one process, the same "
                               "time limit each. Every 'yes' is a proof (sound bound propagation).")
    rows = []
    for run_dir in args.run:
        run = nldpc.load(run_dir)
        if not isinstance(run.lyapunov, nldpc.QuadraticLyapunov):
            raise SystemExit(f"{run_dir}: V is {type(run.lyapunov).__name__}, not a QuadraticLyapunov")
        pol, V = run.policy.eval(), run.lyapunov.eval()
        r = args.ball or suggest_ball(run.problem, pol, V).ball
        cl = closed_loop_model(run.problem.plant, pol)
        for name in ("V itself (close_with_own_quadratic)", "linear piece's Lyapunov P (local_stability)"):
            t0 = time.perf_counter()
            if name.startswith("V itself"):
                res = close_with_own_quadratic(cl, QuadraticModel.from_module(V), ball=r, time_limit=args.time_limit)
            else:
                res = local_stability(cl, ball=r, time_limit=args.time_limit)
            wall = time.perf_counter() - t0
            rows.append([f"`{run_dir}`", name, f"{r:.3g}", "yes" if res.verified else "no", f"{res.rho:.3g}",
                         f"{res.mu:.4g}", _cells(res.reason), f"{wall:.1f}", res.reason])
            print(rows[-1], file=sys.stderr)
    text += "\n" + _bench.table(["run", "closure", "ball r", "closed", "linear box rho", "mu", "cells", "wall s",
                                 "reason"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
