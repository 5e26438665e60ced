"""Why the verifier cannot prove a level of a learned quadratic V: local part, kinks, counterexamples, open cells.

For a trained run (``--run``) with a linear plant and its learned ``V`` (and, for comparison, the
DARE quadratic of the config's weights and the closed-loop Lyapunov quadratic ``M0' P M0 - P = -I``),
prints Markdown with

* the local picture: the box ``|x|_inf <= rho`` where the closed loop is exactly linear (``F(x) = M0 x``),
  the spectral radius of ``M0``, and the largest eigenvalue of ``P^-1/2 (M0' P M0 - P) P^-1/2`` (``< 0``:
  ``V`` is a strict Lyapunov function of the linearization, decreasing by that fraction per step);
  the distance (inf-norm) from the origin of the policy's nearest first-layer kinks;
* the levels that the acceptance boxes ``|x_i| <= a`` need (``max V`` over their corners) and the ball's
  (``max V`` on ``|x|_inf <= r``, and the sampled ``max V(F(x))`` there, which condition (d) needs);
* the falsifier's smallest refuted level (:func:`nldpc.certificates.falsify.falsify`, confirmed by direct
  float64 evaluation) with its state, and the linear piece of the closed loop at that state (its largest
  relative decrease eigenvalue: ``> 0`` means the counterexample region is genuine, no verifier helps);
* with ``--level``: the branch and bound at that level for ``--max-cells`` cells, then its open cells: which
  condition they fail, their position and size, and the gap between the bound of ``V(F(x)) - V(x)`` and
  its sampled maximum on each (relaxation looseness against a genuine violation).

Run::

    .venv/bin/python benchmarks/pvtol_diagnosis.py --run /tmp/pvtol_run --ball 0.025 --level 0.01 --max-cells 300000 \\
        --out benchmarks/results/pvtol_diagnosis.md
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates import search as _search  # noqa: E402
from nldpc.certificates.falsify import falsify  # noqa: E402
from nldpc.certificates.local import _closed_loop_matrix, _linear_box  # noqa: E402
from nldpc.certificates.verify import _input_mode, _setup  # noqa: E402
from nldpc.lqr import discrete_lyapunov, solve_dare  # noqa: E402

F64 = torch.float64


def rel_decrease(M: np.ndarray, P: np.ndarray) -> float:
    """Largest eigenvalue of ``P^-1/2 (M' P M - P) P^-1/2``: ``max (V(Mx) - V(x)) / V(x)``."""
    Li = np.linalg.inv(np.linalg.cholesky(P))
    return float(np.linalg.eigvalsh(Li @ (M.T @ P @ M - P) @ Li.T).max())


def corner_level(P: np.ndarray, a: float) -> float:
    c = np.array(list(itertools.product([-a, a], repeat=P.shape[0])))
    return float(np.einsum("ki,ij,kj->k", c, P, c).max())


def step_fn(run):
    pol, plant = run.policy.double().eval(), run.problem.plant.double()

    def F(x):
        with torch.no_grad():
            return plant.step(x, pol.first_action(x))
    return F, pol, plant


def local_part(run, cl, P, r: float) -> list[str]:
    rho = r
    for _ in range(60):
        ok, masks = _linear_box(cl, rho)
        if ok:
            break
        rho *= 0.5
    M0 = _closed_loop_matrix(cl, masks)[0].numpy()
    W0, b0 = cl.policy.layers[0]
    dist = np.sort((b0.abs() / W0.abs().sum(1)).numpy())[:4]
    F, _, _ = step_fn(run)
    g = torch.Generator().manual_seed(3)
    x = (torch.rand(200_000, P.shape[0], generator=g, dtype=F64) * 2 - 1) * r
    Pt = torch.as_tensor(P)
    img = float(((F(x) @ Pt) * F(x)).sum(1).max())
    return [f"- closed loop exactly linear on |x|_inf <= rho = {rho:.4g} (ball r = {r:g}); spectral radius of M0 "
            f"{np.abs(np.linalg.eigvals(M0)).max():.4f}",
            f"- learned V = x' P x: eigenvalues of P {np.array2string(np.linalg.eigvalsh(P), precision=4)}; "
            f"largest eigenvalue of P^-1/2 (M0' P M0 - P) P^-1/2: **{rel_decrease(M0, P):.4g}** "
            "(< 0: strict Lyapunov function of the linearization)",
            f"- nearest first-layer kinks of the policy (inf-norm distance of w'x + b = 0 from 0): "
            f"{np.array2string(dist, precision=4)}",
            f"- levels needed: box |x_i| <= 0.25: {corner_level(P, 0.25):.4g}, 0.5: {corner_level(P, 0.5):.4g}, "
            f"1: {corner_level(P, 1.0):.4g}; V on the ball: max {corner_level(P, r):.4g}; "
            f"sampled max V(F(x)) on the ball (condition (d) needs c above it): {img:.4g}"], M0


def falsified(run, P: np.ndarray, r: float, name: str, seconds: float) -> str:
    f = falsify(run.problem, run.policy.eval(), torch.as_tensor(P), ball=r, level=None, time_limit=seconds,
                seed=0, keep=2)
    line = (f"| {name} | {corner_level(P, 0.25):.4g} | {f.level:.4g} | "
            f"{', '.join(sorted(set(f.conditions))) or '-'} |")
    dec = [i for i, k in enumerate(f.conditions) if k == "decrease"]
    if dec:
        x = f.counterexamples[dec[0]][None].to(F64)
        F, pol, plant = step_fn(run)
        J = torch.autograd.functional.jacobian(lambda z: plant.step(z, pol.first_action(z)), x)[0, :, 0, :]
        line += (f" {float(x.abs().max()):.3g} | {rel_decrease(J.numpy(), P):.4g} | "
                 f"{np.array2string(x[0].numpy(), precision=3)} |")
    else:
        line += " - | - | - |"
    return line


def open_cells(run, V, r: float, level: float, max_cells: int) -> list[str]:
    xlo, xhi, ulo, uhi, cl, Vm, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V, r, None, 0, 0.0)
    in_box, _ = _input_mode(cl, ulo, uhi)
    S, fr, t0, opts, _ = _search._start(cl, Vm, xlo, xhi, exempt=r, margin=0.0, input_box=in_box,
                                        state_box=(xlo, xhi), target=level, rtol=1e-3, time_limit=None,
                                        max_cells=max_cells, batch=4096, probes=4096, seed=0, check_inner=True,
                                        inner_time=None, candidates=None)
    status = _search._refine(S, fr, t0=t0, **opts)
    lo, hi = fr.lo, fr.hi
    ev = S.evaluate(lo, hi)
    dec = ev["dV_hi"] >= 0
    inp = (((ev["u_lo"] < in_box[0]) | (ev["u_hi"] > in_box[1])).any(1) if in_box is not None
           else torch.zeros_like(dec))
    bnd = ((lo <= xlo) | (hi >= xhi)).any(1)
    cen, w = 0.5 * (lo + hi), hi - lo
    m, K = min(4000, lo.shape[0]), 128
    g = torch.Generator().manual_seed(1)
    x = (lo[:m, None] + w[:m, None] * torch.rand(m, K, lo.shape[1], generator=g, dtype=F64)).reshape(-1, lo.shape[1])
    F, _, _ = step_fn(run)
    P = Vm.P
    vx = ((x @ P) * x).sum(1)
    fx = F(x)
    dv = (((fx @ P) * fx).sum(1) - vx).reshape(m, K)
    dmax = dv.max(1).values
    W0, b0 = cl.policy.layers[0]
    cross = ((cen @ W0.T + b0).abs() < (0.5 * w) @ W0.abs().T).sum(1)
    q = lambda t, p=(0, 0.5, 0.9, 1): np.array2string(np.quantile(t.numpy(), p), precision=3)  # noqa: E731
    inner = ""
    if fr.inner:
        v, vf = (torch.cat(p) for p in list(zip(*fr.inner, strict=True))[:2])
        meet = v < level
        inner = (f"; ball cells meeting {{V <= c}}: {int(meet.sum())}, their bound of V(F(x)) before the ball's "
                 f"tightening {float(vf[meet].max()) if bool(meet.any()) else 0:.4g}")
    return [f"- search at level {level:g} (ball r = {r:g}): {status} after {S.cells} cells, "
            f"{time.perf_counter() - t0:.0f} s; proven bound {fr.bound():.4g}; {lo.shape[0]} open cells{inner}",
            f"- open cells failing the decrease (c): {int(dec.sum())}, the inputs (b): {int(inp.sum())}, "
            f"touching the state box: {int(bnd.sum())}",
            f"- centres' |x|_inf (quantiles 0, .5, .9, 1): {q(cen.abs().amax(1))}; V_lo: {q(ev['V_lo'])}",
            f"- widest side / |centre|_2: {q(w.max(1).values / cen.norm(dim=1))}; first-layer units crossing "
            f"their kink per cell: {q(cross.double())}",
            f"- bound of V(F(x)) - V(x): {q(ev['dV_hi'])}; sampled max ({K} states per cell, {m} cells): "
            f"{q(dmax)}; cells with a sampled violation: {int((dmax >= 0).sum())}",
            f"- gap bound - sampled max: {q(ev['dV_hi'][:m] - dmax)}; sampled max / V: "
            f"{q(dmax / vx.reshape(m, K).min(1).values.clamp(min=1e-300))}"]


def sampled_in_level_set(run, V, P: np.ndarray, c: float, r: float, count: int = 2_000_000) -> str:
    """Uniform samples of the ellipsoid ``{V <= c}`` outside the ball: the largest ``(V(F(x)) - V(x)) / V(x)``."""
    F, _, _ = step_fn(run)
    Vd = V.double().eval()
    L = torch.linalg.cholesky(torch.linalg.inv(torch.as_tensor(P)))
    g = torch.Generator().manual_seed(0)
    worst, kept, bad = -np.inf, 0, 0
    for _ in range(count // 200_000):
        z = torch.randn(200_000, P.shape[0], generator=g, dtype=F64)
        z = z / z.norm(dim=1, keepdim=True) * torch.rand(200_000, 1, generator=g, dtype=F64) ** (1 / P.shape[0])
        x = (z * c ** 0.5) @ L.T
        with torch.no_grad():
            v = Vd(x)
            dv = Vd(F(x)) - v
        keep = (v <= c) & (x.abs().amax(1) >= r)
        kept, bad = kept + int(keep.sum()), bad + int((keep & (dv >= 0)).sum())
        worst = max(worst, float((dv[keep] / v[keep]).max()))
    return (f"Uniform samples of {{V <= {c:.4g}}} outside the ball: {kept}, with V(F(x)) - V(x) >= 0: {bad}; "
            f"largest (V(F(x)) - V(x)) / V(x): {worst:.4g}.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--ball", type=float, default=0.025)
    ap.add_argument("--level", type=float, default=None, help="also run the search at this level and describe "
                    "its open cells")
    ap.add_argument("--max-cells", type=int, default=100_000)
    ap.add_argument("--falsify-seconds", type=float, default=40.0)
    ap.add_argument("--state", default=None, help="a state_dict for the run's V (e.g. from pvtol_retrain.py --save)")
    ap.add_argument("--box", type=float, default=0.25,
                    help="also falsify the learned V at the level this box needs (4096 restarts x 80 steps)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = nldpc.load(args.run)
    V = run.lyapunov
    if args.state:
        V.load_state_dict(torch.load(args.state))
    V = V.eval()
    if not isinstance(V, nldpc.QuadraticLyapunov):
        ap.error(f"--run: needs a quadratic learned V, got {type(V).__name__}")
    *_, cl, Vm, _, r, _, _, _ = _setup(run.problem, run.policy.eval(), V, args.ball, None, 0, 0.0)
    P = Vm.P.numpy()
    what = f" (V from `{args.state}`)" if args.state else ""
    text = _bench.header(f"Diagnosis of the verification of `{run.config.name}`{what}", argv,
                         notes="Counterexamples are direct float64 evaluations (the falsifier's); proven "
                               "numbers come from the sound search.")
    lines, M0 = local_part(run, cl, P, r)
    text += f"\n### `{args.run}`: local picture\n\n" + "\n".join(lines) + "\n"
    o, p = run.config.objective, run.problem
    A, B = p.plant.A.detach().double().numpy(), p.plant.B.detach().double().numpy()
    comps = [("learned V", P), ("DARE quadratic", solve_dare(A, B, o.Q_x * np.eye(p.nx), o.Q_u * np.eye(p.nu))),
             ("closed-loop Lyapunov, M0'PM0 - P = -I", discrete_lyapunov(M0, np.eye(p.nx)))]
    text += ("\n### Falsifier (smallest refuted level)\n\n| V | level for box 0.25 | smallest refuted level | "
             "conditions | decrease cex: abs(x)_inf | its linear piece: max eig of P^-1/2 (M'PM - P) P^-1/2 | "
             "state |\n|---|---|---|---|---|---|---|\n")
    for name, Pm in comps:
        text += falsified(run, np.asarray(Pm, float), r, name, args.falsify_seconds) + "\n"
    box_c = corner_level(P, args.box)
    t0 = time.perf_counter()
    strong = falsify(run.problem, run.policy.eval(), V, ball=r, level=box_c, restarts=4096, steps=80, seed=5,
                     conditions=("decrease", "input", "ball_image"))
    found = f"refuted ({', '.join(sorted(set(strong.conditions)))})" if strong.refuted else "no counterexample"
    text += (f"\nLearned V at the level of the box |x_i| <= {args.box:g} (c = {box_c:.4g}), 4096 restarts x 80 "
             f"steps, conditions (b)-(d): {found} ({time.perf_counter() - t0:.0f} s).\n")
    text += sampled_in_level_set(run, V, P, box_c, r) + "\n"
    if args.level is not None:
        text += "\n### Open cells of the search\n\n" + "\n".join(open_cells(run, V, r, args.level, args.max_cells))
        text += "\n"
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
