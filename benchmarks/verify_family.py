"""Verified region of trained runs' learned ``V``: level, ball, the largest box inside, time.

For each run folder (not modified): :func:`nldpc.certificates.verify_region` with ball ``"auto"``
and the given time limit and workers, as ``nldpc certify`` runs it. Reports whether it verified,
whether the ball is closed, the level ``c`` (a lower bound on a time limit), the smallest refuted
level, the largest cube ``|x_i| <= b`` inside ``{V <= c}`` (for a convex ``V`` its largest value
on a cube is at a vertex: ``b`` by bisection on the vertices' values, float64 evaluation), the
``V`` family (``quadratic_rank``, near-origin states of the ``V`` phase) and the wall time.

Run::

    .venv/bin/python benchmarks/verify_family.py --run /tmp/c4_a/coupled4 --run /tmp/c4_b/coupled4 \\
        --time-limit 300 --workers 2 --out benchmarks/results/verify_family_coupled4.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates import verify_region  # noqa: E402
from nldpc.certificates.cegis import box_level  # noqa: E402


def largest_cube(lyapunov, level: float, problem, *, hi: float) -> float:
    """Largest ``b`` (to 0.1 %) with ``max V`` over the cube ``|x_i| <= b`` at most ``level``."""
    lo = 0.0
    if box_level(lyapunov, hi, problem) <= level:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if box_level(lyapunov, mid, problem) <= level else (lo, mid)
        if hi - lo <= 1e-3 * hi:
            break
    return lo


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (repeatable)")
    ap.add_argument("--time-limit", type=float, default=300.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--trust-plant-code", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    text = _bench.header("Verified sublevel sets of the learned V", argv,
                         notes=f"One thread per process, {args.workers} worker(s). Levels are proven (sound bound "
                               "propagation); the cube is the largest inside the proven set (vertices, float64).")
    rows = []
    for run_dir in args.run:
        run = nldpc.load(run_dir, trust_code=args.trust_plant_code)
        lc, tc = run.config.lyapunov, run.config.training
        rank, near = getattr(lc, "quadratic_rank", 0), getattr(tc, "lyapunov_near_origin", 0)  # older code too
        t0 = time.perf_counter()
        c = verify_region(run.problem, run.policy.eval(), run.lyapunov.eval(), time_limit=args.time_limit,
                          volume_samples=0, workers=args.workers)
        wall = time.perf_counter() - t0
        box = run.problem.state_set
        half = float((0.5 * (box.upper - box.lower)).min())
        cube = largest_cube(run.lyapunov, c.level, run.problem, hi=half) if c.verified and c.level > 0 else 0.0
        family = f"{lc.type}, rank {rank}" if lc.type == "icnn" else lc.type
        rows.append([f"`{run_dir}`", family, near, c.verified,
                     "yes" if c.asymptotically_stable else "no", f"{c.level:.4g}", f"{c.refuted_level:.4g}",
                     f"{c.ball:.3g}", f"{cube:.3g}", c.status, f"{wall:.2f}"])
        print(rows[-1], file=sys.stderr)
    text += "\n" + _bench.table(["run", "V", "near-origin states", "verified", "ball closed", "level c",
                                 "refuted above", "ball r", "largest cube inside", "status", "wall s"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
