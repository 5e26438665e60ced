"""Counterexample-guided training of ``V`` on trained runs: verified region before and after.

For each trained run folder (trained without ``[cegis]``): the largest verified sublevel set of
the learned ``V`` (ball ``"auto"``), then a copy of the run with ``[cegis]`` enabled
(:func:`nldpc.certificates.cegis.cegis_run`: falsify -> add counterexamples -> retrain ``V`` ->
verify, rounds) and the same verification of the ``V`` it keeps. Reports, for both, whether the
ball is closed, the level, and the fraction of the *stabilizable* samples (a QP per sample, as in
``verify_roa.py``) inside the verified set (an estimate; the levels are proven), with the rounds
and times of CEGIS. Prints Markdown (and writes it with ``--out``).

Run::

    .venv/bin/python benchmarks/cegis.py --run /tmp/di_seed0 --run /tmp/di_seed1 --threads 1 \\
        --out benchmarks/results/cegis_di.md
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402
from verify_roa import fractions, stabilizable_samples  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates import verify_region  # noqa: E402
from nldpc.certificates.cegis import cegis_run  # noqa: E402
from nldpc.run.config import with_overrides  # noqa: E402


def _row(label: str, c, V, x, feasible, seconds: float) -> list:
    box, stab, _ = fractions(c, V, x, feasible)
    return [label, c.verified, "yes" if c.asymptotically_stable else "no", f"{c.level:.6g}", f"{c.ball:.3g}",
            box, stab, c.status, f"{seconds:.1f}"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (repeatable; not modified)")
    ap.add_argument("--work", default="/tmp/cegis_bench", help="folder for the CEGIS copies of the runs")
    ap.add_argument("--time-limit", type=float, default=60.0, help="seconds of each final verification")
    ap.add_argument("--samples", type=int, default=4000, help="uniform samples for the area estimates")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=300, help="V epochs per round")
    ap.add_argument("--verify-time", type=float, default=30.0, help="verifier seconds per round")
    ap.add_argument("--budget", type=float, default=600.0, help="seconds of CEGIS per run")
    ap.add_argument("--per-round", type=int, default=64)
    ap.add_argument("--neighbours", type=int, default=16)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    load = os.getloadavg()
    text = _bench.header(
        "Counterexample-guided training of V: verified region with and without CEGIS", argv,
        notes=f"torch threads: {args.threads}; load average at the start {load[0]:.1f} / {load[1]:.1f} / "
              f"{load[2]:.1f} (1 / 5 / 15 min) on 2 cores: wall times are inflated accordingly. Levels are "
              "proven (sound bound propagation); fractions are estimates on uniform samples of the state box.")
    rows, rounds_text = [], ""
    for run_dir in args.run:
        run = nldpc.load(run_dir)
        problem, policy = run.problem, run.policy.eval()
        x, feasible, _ = stabilizable_samples(problem, args.samples, seed=7)
        name = f"{run.config.name} seed {run.config.seed}"
        t0 = time.perf_counter()
        base = verify_region(problem, policy, run.lyapunov.eval(), time_limit=args.time_limit, volume_samples=0)
        rows.append(_row(f"{name}: trained V", base, run.lyapunov, x, feasible, time.perf_counter() - t0))
        work = Path(args.work) / Path(run_dir).name
        if work.exists():
            shutil.rmtree(work)
        shutil.copytree(run_dir, work)
        copy = nldpc.load(work)
        cfg = with_overrides(copy.config, cegis={
            "enabled": True, "rounds": args.rounds, "epochs": args.epochs, "verify_time": args.verify_time,
            "time_budget": args.budget, "per_round": args.per_round, "samples": args.neighbours})
        copy = dataclasses.replace(copy, config=cfg)
        lines: list[str] = []
        t1 = time.perf_counter()

        def say(s: str, lines: list[str] = lines) -> None:
            lines.append(s)
            print(s, file=sys.stderr)

        out = cegis_run(copy, say=say)
        cegis_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        after = verify_region(problem, policy, out.lyapunov.eval(), time_limit=args.time_limit, volume_samples=0)
        rows.append(_row(f"{name}: after CEGIS ({out.training.cegis_status}, {out.training.cegis_rounds} rounds, "
                         f"{cegis_s:.0f} s)", after, out.lyapunov, x, feasible, time.perf_counter() - t2))
        rounds_text += f"\n{name} (`{run_dir}`, CEGIS copy `{work}`):\n\n" + "\n".join(f"- {s}" for s in lines) + "\n"
    text += "\n" + _bench.table(["run / V", "verified", "ball closed", "level c", "ball r", "fraction of box",
                                 "fraction of stabilizable", "status", "verify s"], rows)
    text += "\nRounds (level proven by that round's verification with its time limit, before its retraining):\n"
    text += rounds_text
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
