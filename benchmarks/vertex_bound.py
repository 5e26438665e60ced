"""The decrease bounded at the input's vertices against the interval bound alone: gap, cost, search.

For each trained run (``--run``, a linear plant) and each ``V`` (``--lyapunov``: the learned one, the
DARE quadratic of the config's weights, the closed-loop Lyapunov quadratic ``M0' P M0 - P = -Q_x``;
the matrices ``nldpc certify`` compares):

* **cells**: ``--cells`` cells of each ``--width`` centred at uniform states of ``{V <= --level}`` outside
  the ball; the median excess of each bound of ``V(F(x)) - V(x)`` over its sampled maximum (256 points
  and 32 corners per cell, rigorous point enclosures), the share proven decreasing, milliseconds per
  1024 cells (as in the search: the vertex bound only where the interval bound does not prove it);
* **search**: :func:`nldpc.certificates.search.search_level` with the models ``verify_region`` builds,
  the same wall-clock limit for both (the vertex bound costs more per cell, so a cell budget would
  favour it), serial, one thread: status, proven and refuted level, cells.

"Interval" is the verifier without the vertex bound (a closed-loop model whose ``vertex_steps`` returns
``None``); "vertex" the default. Both are sound; the minimum of the two is what the verifier uses.

Run::

    .venv/bin/python benchmarks/vertex_bound.py --run /tmp/pvtol_run --lyapunov learned dare lyapunov \\
        --time-limit 150 --out benchmarks/results/vertex_bound_pvtol.md
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates.certify import comparison_matrices  # noqa: E402
from nldpc.certificates.networks import ClosedLoopModel, _point  # noqa: E402
from nldpc.certificates.search import bound_cells, search_level  # noqa: E402
from nldpc.certificates.verify import _input_mode, _setup  # noqa: E402

F64 = torch.float64


@dataclasses.dataclass(frozen=True, eq=False)
class IntervalOnly(ClosedLoopModel):
    """The same closed loop without the vertex bound (the verifier before it)."""

    def vertex_steps(self, xb, u):
        return None


def interval_only(cl: ClosedLoopModel) -> IntervalOnly:
    return IntervalOnly(**{f.name: getattr(cl, f.name) for f in dataclasses.fields(cl)})


def _lyapunov(run, which: str):
    if which == "learned":
        return run.lyapunov.eval(), "learned " + type(run.lyapunov).__name__
    name = {"dare": "quadratic (LQR / DARE)", "lyapunov": "quadratic (closed-loop Lyapunov, Q = Q_x)"}[which]
    return torch.as_tensor(comparison_matrices(run.problem, run.policy.eval())[name]), name  # certify's own


def _cells(run, Vm, r: float, level: float, width: float, count: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = run.problem.nx
    found = torch.zeros(0, n, dtype=F64)
    scale = 1.0
    for _ in range(60):  # uniform states of {V <= level} outside the ball, by rejection from a box
        x = (torch.rand(20000, n, generator=g, dtype=F64) * 2 - 1) * scale
        v = Vm.bounds(_point(x)).concretize()[1][0]
        keep = x[(v <= level) & (x.abs().max(1).values > r + width)]
        found = torch.cat([found, keep])[:count]
        if found.shape[0] >= count:
            break
        if keep.shape[0] == 0:
            scale *= 0.7
    lo, hi = found - width / 2, found + width / 2
    s = torch.rand(found.shape[0], 256, n, generator=g, dtype=F64) * 2 - 1
    s = torch.cat([s, torch.sign(s[:, :32])], 1)
    pts = (found[:, None, :] + (width / 2) * s).reshape(-1, n)
    return lo, hi, pts


def cell_rows(run, name, cl, Vm, r, level, widths, count):
    rows = []
    for w in widths:
        lo, hi, pts = _cells(run, Vm, r, level, w, count)
        m = lo.shape[0]
        true = bound_cells(cl, Vm, pts, pts, points=True)["dV_hi"].reshape(m, -1).max(1).values
        out = {}
        for label, model in (("interval", interval_only(cl)), ("vertex", cl)):
            bound_cells(model, Vm, lo[:64], hi[:64])
            t0 = time.perf_counter()
            b = bound_cells(model, Vm, lo, hi, margin=0.0)["dV_hi"]
            out[label] = (b, (time.perf_counter() - t0) / m * 1024 * 1e3)
        gi, gv = out["interval"][0] - true, out["vertex"][0] - true
        rows.append([run.config.name, name, f"{w:g}", m, f"{float(gi.median()):.4g}", f"{float(gv.median()):.4g}",
                     f"{float((gv / gi).median()):.3f}", f"{float((out['interval'][0] < 0).double().mean()):.1%}",
                     f"{float((out['vertex'][0] < 0).double().mean()):.1%}", f"{float((true < 0).double().mean()):.1%}",
                     f"{out['interval'][1]:.0f}", f"{out['vertex'][1]:.0f}"])
        print(f"  cells {name} w={w:g}: gap {float(gi.median()):.4g} -> {float(gv.median()):.4g}", file=sys.stderr)
    return rows


def search_rows(run, name, cl, Vm, xlo, xhi, r, in_box, time_limit, bounds=("interval", "vertex")):
    rows = []
    for label, model in (("interval", interval_only(cl)), ("vertex", cl)):
        if label not in bounds:
            continue
        w0 = time.perf_counter()
        res = search_level(model, Vm, xlo, xhi, exempt=r, margin=0.0, input_box=in_box, state_box=(xlo, xhi),
                           time_limit=time_limit, seed=0)
        wall = time.perf_counter() - w0
        print(f"  search {name} {label}: {res.status} {res.bound:.6g} (refuted {res.refuted:.6g}) {res.cells} cells "
              f"{wall:.1f} s", file=sys.stderr)
        rows.append([run.config.name, name, label, res.status, f"{res.bound:.6g}", f"{res.refuted:.6g}", res.cells,
                     f"{wall:.1f}"])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder, linear plant (repeatable)")
    ap.add_argument("--lyapunov", nargs="+", default=["learned", "dare", "lyapunov"],
                    choices=("learned", "dare", "lyapunov"))
    ap.add_argument("--ball", default="auto", help="exempt box half-width, or 'auto' (verify_region's choice)")
    ap.add_argument("--time-limit", type=float, default=150.0, help="seconds per search")
    ap.add_argument("--no-search", action="store_true", help="only the cell statistics")
    ap.add_argument("--search-bounds", nargs="+", default=["interval", "vertex"], choices=("interval", "vertex"),
                    help="which bounds the searches use (default both)")
    ap.add_argument("--level", type=float, default=None, help="cells inside {V <= level} (default: a tenth of "
                    "the smallest V at the centres of the state box's faces)")
    ap.add_argument("--width", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    ap.add_argument("--cells", type=int, default=512)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    text = _bench.header("Bounding the decrease at the input's vertices against the interval bound", argv,
                         notes="One torch thread, serial. Gaps: median over the cells of (bound - sampled max) "
                               "of V(F(x)) - V(x); a smaller gap is a tighter bound. Searches: the same "
                               "wall-clock limit for both; their levels are proven (sound bound propagation).")
    crow, srow = [], []
    for run_dir in args.run:
        run = nldpc.load(run_dir)
        for which in args.lyapunov:
            V0 = run.lyapunov.eval()
            ball = args.ball if args.ball == "auto" else float(args.ball)
            _, _, _, _, cl, _, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V0, ball, None, 0, 0.0)
            V, name = _lyapunov(run, which)
            xlo, xhi, ulo, uhi, cl, Vm, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V, r, None, 0, 0.0)
            in_box, _ = _input_mode(cl, ulo, uhi)
            level = args.level
            if level is None:  # a tenth of V's smallest value at the box's face centres
                level = 0.1 * float(Vm.bounds(_point(torch.diag(xhi))).concretize()[0].min())
            crow += cell_rows(run, name, cl, Vm, r, level, args.width, args.cells)
            if not args.no_search:
                srow += search_rows(run, name, cl, Vm, xlo, xhi, r, in_box, args.time_limit, args.search_bounds)
    text += "\n### Cells\n\n" + _bench.table(
        ["run", "V", "width", "cells", "gap, interval", "gap, vertex", "median ratio", "proven, interval",
         "proven, vertex", "sampled decreasing", "ms / 1024, interval", "ms / 1024, vertex"], crow)
    if srow:
        text += (f"\n### Search ({args.time_limit:g} s each)\n\n"
                 + _bench.table(["run", "V", "bound", "status", "proven level", "refuted", "cells", "wall s"], srow))
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
