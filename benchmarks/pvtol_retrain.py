"""Falsify -> retrain rounds on a trained run's ``V``, without verification: does the smallest refuted level move?

Each round: :func:`nldpc.certificates.falsify.falsify` for the smallest refuted level (``level=None``,
``--falsify-seconds``), then the decrease counterexamples and ``16`` states within 2 % of the state box
around each are added to ``V``'s training states (half of the neighbours to its dev states) and ``V``
is retrained alone for ``--epochs`` epochs (:func:`nldpc.refine_lyapunov`, the ``V``-only phase's
learning rate and rollout length) -- the same step as :func:`nldpc.certificates.cegis` but without its
verification (which on PVTOL stops at its cell budget far below the levels in question). Prints a
Markdown table (level the box ``|x_i| <= --box`` needs, smallest refuted level, its conditions) and
saves the last ``V`` (``--save``, a ``state_dict``). Refuting is not proving: a round without a decrease
counterexample is evidence for ``V``, not a certificate.

Run::

    .venv/bin/python benchmarks/pvtol_retrain.py --run /tmp/pvtol_run --rounds 4 --save /tmp/V_retrained.pt \\
        --out benchmarks/results/pvtol_retrain.md
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.cegis import _neighbours, box_level  # noqa: E402
from nldpc.certificates.falsify import falsify  # noqa: E402
from nldpc.run.experiment import lyapunov_training_states, training_problem  # noqa: E402
from nldpc.training.lyapunov_phase import refine_lyapunov  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--ball", type=float, default=0.025)
    ap.add_argument("--box", type=float, default=0.25)
    ap.add_argument("--falsify-seconds", type=float, default=30.0)
    ap.add_argument("--save", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = nldpc.load(args.run)
    cfg, t = run.config, run.config.training
    V, pol = copy.deepcopy(run.lyapunov), run.policy.eval()
    tr, dv = lyapunov_training_states(run)
    fit = training_problem(run.problem, cfg.constraints.training_margin)
    gen = torch.Generator().manual_seed(7)
    rows = []
    for k in range(args.rounds + 1):
        t0 = time.perf_counter()
        f = falsify(run.problem, pol, V.eval(), ball=args.ball, level=None, time_limit=args.falsify_seconds, seed=k,
                    keep=64)
        tf = time.perf_counter() - t0
        cex = f.counterexamples[torch.tensor([c == "decrease" for c in f.conditions], dtype=torch.bool)]
        row = [k, tr.shape[0], f"{box_level(V, args.box, run.problem):.4g}", f"{f.level:.4g}",
               ", ".join(sorted(set(f.conditions))) or "-", int(cex.shape[0]), f"{tf:.0f}", "-"]
        if cex.shape[0] and k < args.rounds:
            near = _neighbours(cex, run.problem, 0.02, 16, gen)
            tr = torch.cat([tr, cex.to(tr.dtype), near[0::2].to(tr.dtype)])
            dv = torch.cat([dv, near[1::2].to(dv.dtype)])
            t1 = time.perf_counter()
            refine_lyapunov(fit, pol, V, tr, dv, epochs=args.epochs, lr=t.lyapunov_lr, steps=t.lyapunov_steps,
                            progress=False)
            row[-1] = f"{time.perf_counter() - t1:.0f}"
        rows.append(row)
        print(f"  round {k}: refuted {f.level:.4g} ({row[4]})", file=sys.stderr)
        if not cex.shape[0]:
            break
    if args.save:
        torch.save(V.state_dict(), args.save)
    text = _bench.header(f"Falsify -> retrain rounds on the V of `{run.config.name}` (no verification)", argv,
                         notes="Refuted levels are the falsifier's, confirmed by direct float64 evaluation; "
                               "a round without a decrease counterexample proves nothing.")
    text += "\n" + _bench.table(["round", "V training states", f"level for box {args.box:g}", "smallest refuted",
                                 "conditions", "decrease cex", "falsify s", "retrain s"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
