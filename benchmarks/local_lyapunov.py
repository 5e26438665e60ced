"""The local Lyapunov condition of trained runs, and the local region of attraction it allows.

For each run folder: ``lambda_max(M0' P M0 - P)`` and the worst relative change ``e`` of ``x' P x``
per step on the closed loop's linearization ``M0`` at the equilibrium (``P``: the learned ``V``'s
local quadratic form, :mod:`nldpc.training.local_lyapunov`), the spectral radius of ``M0``, the
weight ``Q_local`` the run trained with, and the stand-alone local region of attraction
``{x' P x <= beta}`` of :mod:`nldpc.certificates.local_roa` for the learned ``P`` (quadratic ``V``;
ball closed, sound float64 Jacobian enclosure), with the largest box ``|x_i| <= b`` inside it.
``--comparisons`` adds the comparison ``P``'s of ``nldpc certify``.

Run::

    PYTHONPATH=src .venv/bin/python benchmarks/local_lyapunov.py --run /tmp/lv_pvn --run /tmp/lv_pvn_off \\
        --out benchmarks/results/local_lyapunov_runs.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.certify import comparison_matrices  # noqa: E402
from nldpc.certificates.local_roa import local_roa_candidates  # noqa: E402
from nldpc.certificates.networks import QuadraticModel  # noqa: E402

HEADER = ["run", "Q_local", "lambda_max(M0'PM0 - P)", "e (relative)", "rho(M0)", "P", "local ROA verified",
          "beta", "box |x_i| <=", "seconds", "reason"]


def rows_for(path: str, *, comparisons: bool) -> list[list[str]]:
    run = nldpc.load(path, trust_code=True)
    problem, policy, V = run.problem, run.policy, run.lyapunov
    chk = nldpc.local_lyapunov_check(problem, policy, V)
    mats = {}
    if isinstance(V, nldpc.QuadraticLyapunov):
        mats[f"learned {type(V).__name__}"] = QuadraticModel.from_module(V).P.numpy()
    if comparisons:
        mats.update(comparison_matrices(problem, policy))
    if isinstance(problem.plant, nldpc.LinearPlant):  # its main certificate closes the ball (`nldpc certify`)
        mats = {}
    res = local_roa_candidates(problem, policy, mats) if mats else []
    head = [Path(path).name, f"{problem.Q_local:g}", f"{chk.lambda_max:.4g}", f"{chk.excess:.4g}",
            f"{chk.spectral_radius:.4g}"]
    out = []
    for r in res:
        out.append(head + [r.name, str(bool(r.verified)), f"{r.beta:.4g}" if r.verified else "0",
                           f"{r.box:.4g}", f"{r.seconds:.1f}", r.reason[:200]])
    return out or [head + ["-"] * 6]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="run folder (repeatable)")
    ap.add_argument("--comparisons", action="store_true", help="also the comparison P's of nldpc certify")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = [r for p in args.run for r in rows_for(p, comparisons=args.comparisons)]
    text = _bench.header("The local Lyapunov condition at the equilibrium and the local region of attraction", argv)
    _bench.write(args.out, text + "\n" + _bench.table(HEADER, rows))


if __name__ == "__main__":
    main()
