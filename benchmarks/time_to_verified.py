"""Time to a verified controller: train a config and certify its learned ``V``, seed by seed.

For each seed: ``nldpc.train_run`` (one thread), then ``nldpc.certify_run`` with the formal part
only (learned ``V``, ``ball = "auto"``, falsifier first, no quadratic comparisons, no statistical
rollouts), as ``nldpc --threads 1 certify RUN --no-compare --no-statistical`` does. Recorded: the
two training phases' seconds, the certificate's seconds, the verdict, the level, whether the ball
is closed, and the verified set as a fraction of the state box and of its stabilizable part
(uniform samples, one QP per sample: some admissible input sequence brings the state to the
origin within 50 steps inside the box; linear plants only). With ``--basin`` the certificate also
proves the basin (``certify_run(basin=True)``: cells proven to enter the verified set) and the
table adds the share of the stabilizable samples in the verified set or the basin (of the learned
``V``'s set, else of the quadratic one that anchored it), the basin's seconds (part of certify's)
and which set it is of. With ``[cegis]`` enabled its rounds run
after ``train_run`` (as ``nldpc train`` runs them) and count as training. Levels are proven, fractions are
sampled estimates, times are wall clock on one thread.

Run::

    .venv/bin/python benchmarks/time_to_verified.py --config configs/double_integrator.toml \\
        --seeds 0 1 2 3 4 --runs /tmp/ttv --out benchmarks/results/time_to_verified.md
    # a variant: --set training.lyapunov_epochs=300 --set training.lyapunov_batch_size=400
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402
from suite import parse_sets  # noqa: E402
from verify_roa import lyapunov_values, stabilizable_samples  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates import certify_run  # noqa: E402
from nldpc.certificates.cegis import cegis_run  # noqa: E402
from nldpc.run.config import with_overrides  # noqa: E402


def one_seed(cfg, seed: int, run_dir: Path, *, x: np.ndarray, feasible, time_limit: float | None,
             basin: bool = False) -> dict:
    """Train and certify one seed; the row of the table."""
    cfg = dataclasses.replace(cfg, seed=seed)
    t0 = time.perf_counter()
    run = nldpc.train_run(cfg, run_dir, progress=False, overwrite=True)
    if cfg.cegis.enabled:  # as `nldpc train` does after the training phases
        run = cegis_run(run)
    train_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    rep = certify_run(run, compare=False, statistical=False, time_limit=time_limit, threads=1, write=True,
                      basin=True if basin else None)  # None: the config's certify.basin
    cert_s = time.perf_counter() - t1
    c = rep.region
    info = run.info["training"]
    row = {"seed": seed, "train": train_s, "v_phase": float(info.get("lyapunov_seconds", float("nan"))),
           "cegis": (f"{info['cegis_rounds']} ({float(info['cegis_seconds']):.1f} s)"
                     if info.get("cegis_rounds") is not None else "-"),
           "certify": cert_s, "total": train_s + cert_s, "verified": bool(c is not None and c.verified),
           "level": c.level if c is not None else 0.0, "status": c.status if c is not None else "-",
           "closed": bool(c is not None and c.asymptotically_stable), "ball": c.ball if c is not None else 0.0,
           "box": float("nan"), "stab": float("nan"), "basin_stab": float("nan"), "basin_s": float("nan"),
           "basin_steps": "-", "anchor": "-"}
    if row["verified"]:
        inside = lyapunov_values(run.lyapunov, x) <= c.level
        row["box"] = float(inside.mean())
        if feasible is not None and feasible.any():
            row["stab"] = float((inside & feasible).sum() / feasible.sum())
    anchor, b = rep.basin()  # the learned V's set, else the quadratic one that anchored the basin
    if b is not None:
        row["basin_s"], row["basin_steps"] = b.seconds, b.steps
        row["anchor"] = "learned" if anchor is c else anchor.lyapunov
        if feasible is not None and feasible.any():
            V = run.lyapunov if anchor is c else np.asarray(anchor.matrix)
            tot = (lyapunov_values(V, x) <= anchor.level) | b.in_cells(x)
            row["basin_stab"] = float((tot & feasible).sum() / feasible.sum())
    return row



def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/double_integrator.toml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--set", action="append", default=None, metavar="SECTION.KEY=VALUE",
                    help="override a config key (repeatable; values parsed as TOML)")
    ap.add_argument("--runs", required=True, help="folder for the run folders (one per seed)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help="certify's time limit for the learned V (default: the config's certify.time_limit)")
    ap.add_argument("--samples", type=int, default=6000, help="uniform samples for the area estimates")
    ap.add_argument("--basin", action="store_true", help="also prove the basin of the verified set (without it: "
                    "as the config's certify.basin says; the basin columns need the flag)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = nldpc.load_config(args.config)
    if args.set:
        cfg = with_overrides(cfg, **parse_sets(args.set))
    # the state box is the config's, whatever the seed
    x, feasible, _ = stabilizable_samples(nldpc.build_problem(cfg), args.samples, seed=7)
    limit = cfg.certify.time_limit if args.time_limit is None else args.time_limit
    limit = None if math.isinf(limit) else limit
    rows = []
    for seed in args.seeds:
        run_dir = Path(args.runs) / f"seed{seed}"
        r = one_seed(cfg, seed, run_dir, x=x, feasible=feasible, time_limit=limit, basin=args.basin)
        print(f"seed {seed}: {r}", file=sys.stderr)
        rows.append(r)
    stab = "n/a" if feasible is None else f"{feasible.mean():.4f}"
    text = _bench.header("Time to a verified controller", argv,
                         notes=f"One thread. Config `{args.config}`"
                               + (f" with {' '.join(args.set)}" if args.set else "")
                               + f"; the stabilizable part is {stab} of the state box ({args.samples} samples).")
    cols = ["seed", "train s (V phase)", "CEGIS rounds (s)", "certify s", "total s", "verified", "level c", "ball r",
            "ball closed", "status", "of the box", "of the stabilizable set"]
    extra = ["with the basin: of the stabilizable set", "basin s", "basin steps", "basin of"] if args.basin else []
    text += _bench.table(
        cols + extra,
        [[r["seed"], f"{r['train']:.1f} ({r['v_phase']:.1f})", r["cegis"], f"{r['certify']:.1f}", f"{r['total']:.1f}",
          r["verified"], f"{r['level']:.6g}", f"{r['ball']:.3g}", "yes" if r["closed"] else "no", r["status"],
          f"{r['box']:.4f}", f"{r['stab']:.4f}"]
         + ([f"{r['basin_stab']:.4f}", f"{r['basin_s']:.1f}", r["basin_steps"], r["anchor"]] if args.basin else [])
         for r in rows])
    tot = [r["total"] for r in rows]
    text += (f"\nTotal time: median {np.median(tot):.1f} s, max {max(tot):.1f} s; verified with the ball "
             f"closed: {sum(r['verified'] and r['closed'] for r in rows)} of {len(rows)}.\n")
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
