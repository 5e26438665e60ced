"""Cost of a training rollout through a nonlinear plant: the term-by-term form against the shipped one.

A training epoch of the suite's nonlinear PVTOL rolls ~1100 states through 47 plant steps, forward
and backward, and then the 1000 dev states forward only; each step is 4 RK4 substeps. Every tensor
operation there touches a few kilobytes, so it costs its dispatch and autograd node, not its
arithmetic, and the count of operations is the cost. This script times, side by side in one
process and one thread, that rollout (a fixed ``tanh`` linear policy, a quadratic loss) through

* the term-by-term PVTOL model (29 operations per derivative) with the RK4 step written as
  ``x + (h / 2) * k`` (13 operations of combination per substep): the code before ``plant_step``;
* the shipped :func:`nldpc.plants.pvtol.pvtol_nonlinear_plant` (12 per derivative, 7 per substep),
  whose step runs the RK4 interval in the transposed ``(6, batch)`` layout and, where gradients
  are recorded, the hand-written reverse pass of :mod:`nldpc.plants.pvtol_rk4`; the row
  "pvtol_nonlinear, reverse pass" compares it with autograd through the formula in the
  ``(batch, 6)`` layout (``ContinuousPlant.step``, the code before it);

and checks that both give the same states and gradients (float64, to rounding). It does the same
for the suite's other RK4 plants (pendulum, cart-pole, maglev: shipped derivative, old and new
combination). Median of ``--repeat`` rollouts each, interleaved. A second table compares the
verifier's bounds through the traced PVTOL step of both forms (mean width over 256 cells).

Run::

    .venv/bin/python benchmarks/plant_step.py --out benchmarks/results/plant_step.md
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

from nldpc.plants.continuous import ContinuousPlant  # noqa: E402
from nldpc.plants.pvtol import PVTOLParameters, pvtol_nonlinear_plant  # noqa: E402

SUITE = _bench.ROOT / "configs" / "suite"


def _suite_plant(name: str):
    """``make_plant()`` of the suite's plant file ``configs/suite/<name>.py``."""
    spec = importlib.util.spec_from_file_location(f"suite_{name}", SUITE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_plant()


def _term_by_term(p: PVTOLParameters):
    """The hover-deviation PVTOL derivative as it was written before (same function)."""
    def f(x, u):
        th, xd, yd, thd = x[:, 2], x[:, 3], x[:, 4], x[:, 5]
        u1, u2 = u[:, 0], u[:, 1]
        s, co = torch.sin(th), torch.cos(th)
        half = torch.sin(0.5 * th)
        xdd = (u1 * co - u2 * s - p.c * xd) / p.m - p.g * s
        ydd = (u1 * s + u2 * co - p.c * yd) / p.m - 2.0 * p.g * half * half
        thdd = (p.r / p.J) * u1
        return torch.stack([xd, yd, thd, xdd, ydd, thdd], dim=-1)
    return f


def _old_rk4(f, x, u, dt, substeps):
    """The RK4 combination as it was written before: 13 operations per substep."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + (0.5 * h) * k1, u)
        k3 = f(x + (0.5 * h) * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def _rollout(step, x0, K, steps):
    x, loss = x0, 0.0
    for _ in range(steps):
        x = step(x, torch.tanh(x @ K))
        loss = loss + (x * x).sum()
    return loss, x


def _epoch(step, x0, xdev, K, steps):
    """One epoch's plant work: train rollout forward and backward, dev rollout forward."""
    K.grad = None
    loss, _ = _rollout(step, x0, K, steps)
    loss.backward()
    with torch.no_grad():
        _rollout(step, xdev, K, steps)


def _agree(a, b, x0, K, steps) -> float:
    """Largest difference of final states and of gradients of two steps, relative to the largest entry (float64)."""
    x64, K64 = x0.double(), K.detach().double().requires_grad_(True)
    out = []
    for step in (a, b):
        K64.grad = None
        loss, x = _rollout(step, x64, K64, steps)
        loss.backward()
        out.append((x.detach(), K64.grad.clone()))
    return max(float((a - b).abs().max() / a.abs().max()) for a, b in zip(out[0], out[1], strict=True))


def _widths(old_step, cells: int = 256) -> list[list[str]]:
    """Mean width of the traced step's bounds over cells of three sizes, the old form and the shipped."""
    import nldpc
    from nldpc.certificates.bounds import LinBounds
    from nldpc.certificates.traced import trace_step

    new = pvtol_nonlinear_plant().double()
    old = nldpc.ContinuousPlant(_term_by_term(PVTOLParameters()), nx=6, nu=2, dt=new.dt, substeps=new.substeps)
    old = old.double()
    old.step = lambda x, u: old_step(x, u)  # traced as written (fx traces the instance's step)
    gen = torch.Generator().manual_seed(1)
    x = 2 * torch.rand(cells, 6, generator=gen, dtype=torch.float64) - 1
    u = 4 * torch.rand(cells, 2, generator=gen, dtype=torch.float64) - 2
    Cu = torch.zeros(2, 7, cells, dtype=torch.float64)
    Cu[:, 6] = u.T
    rows = []
    for r in (0.02, 0.1, 0.3):
        w = []
        for plant in (old, new):
            out = trace_step(plant).bounds(LinBounds.cells(x, torch.full_like(x, r)),
                                           LinBounds(Cu, torch.zeros_like(Cu)))
            lo, hi = out.concretize()
            w.append(float((hi - lo).mean()))
        rows.append([f"{r}", f"{w[0]:.4f}", f"{w[1]:.4f}"])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1092, help="train states (the suite PVTOL's 1000 + 92 mined)")
    ap.add_argument("--dev", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=47, help="rollout length (the suite PVTOL's T)")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)

    pv = pvtol_nonlinear_plant()
    cases = {"pvtol_nonlinear": (pv, lambda x, u: _old_rk4(_term_by_term(PVTOLParameters()), x, u, pv.dt,
                                                           pv.substeps)),
             "pvtol_nonlinear, reverse pass": (pv, lambda x, u: ContinuousPlant.step(pv, x, u))}
    for name in ("pendulum", "cartpole", "maglev"):
        plant = _suite_plant(name)
        cases[name] = (plant, lambda x, u, p=plant: _old_rk4(p.derivative, x, u, p.dt, p.substeps))

    rows = []
    for name, (plant, old) in cases.items():
        nx, nu = plant.nx, plant.nu
        x0 = 0.5 * (2 * torch.rand(args.batch, nx, generator=gen) - 1)
        xdev = 0.5 * (2 * torch.rand(args.dev, nx, generator=gen) - 1)
        K = (0.1 * torch.randn(nx, nu, generator=gen)).requires_grad_(True)
        new = plant.step
        diff = _agree(old, new, x0, K, args.steps)
        times = {"old": [], "new": []}
        for rep in range(args.repeat + 1):  # the first round warms up
            for key, step in (("old", old), ("new", new)):
                t0 = time.perf_counter()
                _epoch(step, x0, xdev, K, args.steps)
                if rep:
                    times[key].append(time.perf_counter() - t0)
        t_old, t_new = statistics.median(times["old"]), statistics.median(times["new"])
        rows.append([name, f"{plant.substeps}", f"{1e3 * t_old:.0f}", f"{1e3 * t_new:.0f}", f"{t_old / t_new:.2f}",
                     f"{diff:.2g}"])
    text = _bench.header("A training epoch's plant work: the term-by-term form against the shipped one", argv,
                         notes=f"One thread; median of {args.repeat} epochs each, interleaved, in one process: "
                               f"{args.batch} states x {args.steps} steps forward and backward, then {args.dev} "
                               "forward (a fixed tanh linear policy). PVTOL: old = term-by-term derivative and "
                               "old RK4 combination; PVTOL, reverse pass: old = autograd through the shipped "
                               "formula, shipped = the transposed interval and its hand-written reverse pass "
                               "(nldpc.plants.pvtol_rk4); the "
                               "other plants: their own derivative, old RK4 combination.")
    text += _bench.table(["plant", "RK4 substeps", "old ms", "shipped ms", "speed-up",
                          "max relative difference (states, gradient; float64)"], rows)
    old_pv = cases["pvtol_nonlinear"][1]
    text += "\n\nThe verifier's bounds through the traced PVTOL step (float64; states uniform in `|x_i| <= 1`, "
    text += "inputs in `|u_i| <= 2`, the state cell of the given half-width, the input fixed):\n\n"
    text += _bench.table(["cell half-width", "old form: mean width", "shipped: mean width"], _widths(old_pv))
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
