"""The verifier's split rule: the widest side against the policy's kink smear, same search, same cells budget.

For each trained run (``--run``) and each ``V`` (``--lyapunov learned`` or ``dare``, the DARE
quadratic of the config's weights on the plant): the serial branch and bound
(:func:`nldpc.certificates.search.search_level`, the models :func:`~nldpc.certificates.verify_region`
builds, no wall-clock limit, ``--max-cells``) for the largest level or for ``--level``, once with
``split="widest"`` (the rule before) and once with ``split="smear"`` (the default now). Reported:
status, proven bound, refuted level, the bound of ``V(F(x))`` on the ball (condition (d), after the
ball's tightening), cells, wall seconds. Cell counts do not depend on the machine's speed; the wall
times do (shared machine: compare them only within a table).

Run::

    .venv/bin/python benchmarks/split_rule.py --run /tmp/di_run --run /tmp/pvtol_run --ball 0.05 --ball 0.01 \\
        --level 0 --level 0.003 --max-cells 2000000 --out benchmarks/results/split_rule.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.search import SPLIT_RULES, search_level  # noqa: E402
from nldpc.certificates.verify import _input_mode, _setup  # noqa: E402
from nldpc.lqr import solve_dare  # noqa: E402


def _lyapunov(run, which: str):
    if which == "learned":
        return run.lyapunov.eval(), "learned " + type(run.lyapunov).__name__
    p, o = run.problem, run.config.objective
    A, B = p.plant.A.detach().double().numpy(), p.plant.B.detach().double().numpy()
    P = solve_dare(A, B, o.Q_x * np.eye(p.nx), o.Q_u * np.eye(p.nu))
    return torch.as_tensor(P), "quadratic (DARE)"


def bench(run_dir: str, ball: float, level: float | None, which: str, max_cells: int) -> tuple[str, list]:
    run = nldpc.load(run_dir)
    V, vname = _lyapunov(run, which)
    xlo, xhi, ulo, uhi, cl, Vm, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V, ball, None, 0, 0.0)
    in_box, _ = _input_mode(cl, ulo, uhi)
    rows = []
    for rule in reversed(SPLIT_RULES):  # widest (before) first
        w0 = time.perf_counter()
        res = search_level(cl, Vm, xlo, xhi, exempt=r, margin=0.0, input_box=in_box, state_box=(xlo, xhi),
                           target=level, time_limit=None, max_cells=max_cells, seed=0, split=rule)
        wall = time.perf_counter() - w0
        print(f"  {run.config.name} {vname} {rule}: {res.status} {res.bound:.6g} {res.cells} cells {wall:.1f} s",
              file=sys.stderr)
        rows.append([run.config.name, vname, f"{r:g}", "largest" if level is None else f"{level:g}", rule,
                     res.status, f"{res.bound:.6g}", f"{res.refuted:.6g}", f"{res.inner_level:.4g}", res.cells,
                     f"{wall:.1f}"])
    return vname, rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (repeatable)")
    ap.add_argument("--ball", type=float, action="append", required=True, help="exempt box half-width, one per run")
    ap.add_argument("--level", type=float, action="append", required=True,
                    help="target level, one per run (0: the largest level)")
    ap.add_argument("--lyapunov", action="append", default=None, choices=("learned", "dare"),
                    help="which V, one per run (default learned)")
    ap.add_argument("--max-cells", type=int, default=2_000_000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    k = len(args.run)
    which = args.lyapunov or ["learned"] * k
    if not (len(args.ball) == len(args.level) == len(which) == k):
        ap.error(f"--ball, --level and --lyapunov: one per --run ({k})")
    text = _bench.header("Split rule of the verifier's branch and bound: widest side against the kink smear", argv,
                         notes="Serial search, one torch thread, no wall-clock limit (cells are the measure "
                               "that does not depend on the machine's load). Levels are proven (sound bound "
                               "propagation); either split rule gives a sound partition.")
    rows = []
    for run_dir, ball, level, w in zip(args.run, args.ball, args.level, which, strict=True):
        rows += bench(run_dir, ball, level if level > 0 else None, w, args.max_cells)[1]
    text += "\n" + _bench.table(["run", "V", "ball r", "level", "split", "status", "proven bound", "refuted",
                                 "V(F) on ball", "cells", "wall s"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
