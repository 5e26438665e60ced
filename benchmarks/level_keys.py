"""The branch and bound with and without the S-procedure's level keys: proven level, refuted level, cells.

A cell across a level set ``{V = c}`` whose decrease fails only on its part above ``c`` gets a *level
key* (``nldpc.certificates.search``: ``V(F(x)) - (1 + lam) V(x) <= S_M`` on the cell proves the decrease
on its part of ``{V <= c}`` for ``c < -S_M / lam``). "off" is the same search with those keys disabled
(every unproven cell keyed by its ``V_lo``, the verifier before them). Both are sound.

Cases:

* ``di_lqr`` (always): the double integrator under the saturated LQR law with the LQR's own ``P``
  (the case of ``tests/test_level_keys.py``), search box ``|x_i| <= 10``, ball ``0.1``, no clock:
  the cells each search needs to converge to ``--rtol``;
* each ``--run`` (a linear plant) and ``--lyapunov`` (``learned``, ``dare``, ``lyapunov``: the ``V``s
  ``nldpc certify`` compares), with ``verify_region``'s automatic ball of the learned ``V``: the same
  wall-clock limit for both (a cell costs a little more with the keys), serial, one thread.

Run::

    .venv/bin/python benchmarks/level_keys.py --run /tmp/pvtol_run --lyapunov lyapunov dare \\
        --time-limit 600 --out benchmarks/results/level_keys_pvtol.md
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
from vertex_bound import _lyapunov  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates import search as search_mod  # noqa: E402
from nldpc.certificates.networks import QuadraticModel, closed_loop_model  # noqa: E402
from nldpc.certificates.verify import _input_mode, _setup  # noqa: E402

F64 = torch.float64


def _search(cl, Vm, lo, hi, *, keys: bool, **kw):
    t0 = time.perf_counter()
    res = search_mod.search_level(cl, Vm, lo, hi, level_keys=keys, **kw)
    return res, time.perf_counter() - t0


def _row(case, name, keys, res, wall):
    gap = (res.refuted - res.bound) / res.refuted if np.isfinite(res.refuted) and res.refuted > 0 else float("nan")
    print(f"  {case} {name} keys={'on' if keys else 'off'}: {res.status} {res.bound:.6g} (refuted {res.refuted:.6g}, "
          f"gap {gap:.2%}) {res.cells} cells {wall:.1f} s", file=sys.stderr)
    return [case, name, "on" if keys else "off", res.status, f"{res.bound:.6g}", f"{res.refuted:.6g}", f"{gap:.3%}",
            res.cells, f"{wall:.1f}"]


def di_rows(rtol: float) -> list[list]:
    A, B = np.array([[1.2, 1.0], [0.0, 1.0]]), np.array([[1.0], [0.5]])
    K, P = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=np.asarray(K, float).reshape(1, 1, 2))
    with torch.no_grad():
        pol.net[-1].weight.zero_()
        pol.net[-1].bias.zero_()
    cl = closed_loop_model(nldpc.LinearPlant(A, B), pol.eval())
    Vm = QuadraticModel.from_matrix(torch.as_tensor(P, dtype=F64))
    lo, hi = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
    rows = []
    for keys in (True, False):
        res, wall = _search(cl, Vm, lo, hi, keys=keys, exempt=0.1, margin=0.0, state_box=(lo, hi), time_limit=None,
                            rtol=rtol, probes=256)
        rows.append(_row("di_lqr (saturated LQR, its P)", "LQR P", keys, res, wall))
    return rows


def run_rows(run_dir: str, which: str, time_limit: float, rtol: float) -> list[list]:
    run = nldpc.load(run_dir)
    V0 = run.lyapunov.eval()
    _, _, _, _, cl, _, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V0, "auto", None, 0, 0.0)
    V, name = _lyapunov(run, which)
    xlo, xhi, ulo, uhi, cl, Vm, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V, r, None, 0, 0.0)
    in_box, _ = _input_mode(cl, ulo, uhi)
    rows = []
    for keys in (True, False):
        res, wall = _search(cl, Vm, xlo, xhi, keys=keys, exempt=r, margin=0.0, input_box=in_box,
                            state_box=(xlo, xhi), time_limit=time_limit, rtol=rtol, seed=0)
        rows.append(_row(run.config.name, name, keys, res, wall))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", default=[], help="trained run folder, linear plant (repeatable)")
    ap.add_argument("--lyapunov", nargs="+", default=["lyapunov", "dare"], choices=["learned", "dare", "lyapunov"])
    ap.add_argument("--time-limit", type=float, default=60.0, help="seconds per search of a run (both modes)")
    ap.add_argument("--rtol", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    text = _bench.header("Level keys (the S-procedure on cells across a level set) against none", argv,
                         notes="Serial, one torch thread. The same search with and without the level keys; "
                               "di_lqr without a clock (cells to converge), the runs with the same wall-clock "
                               "limit for both. gap = (refuted - proven) / refuted.")
    rows = di_rows(args.rtol)
    for run_dir in args.run:
        for which in args.lyapunov:
            rows += run_rows(run_dir, which, args.time_limit, args.rtol)
    text += "\n" + _bench.table(["case", "V", "level keys", "status", "proven level", "refuted above", "gap", "cells",
                                 "wall s"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
