"""Formally verified region of attraction: size, time, and learned against quadratic ``V``.

For each trained run folder: the largest verified sublevel set ``{V <= c}`` of the learned
``V`` and, with the same verifier, policy, ball and margin, of ``x' P x`` for the LQR/DARE
``P``, the closed-loop Lyapunov ``P`` of the policy's linearization and the identity. The
area (volume) of each set is estimated on uniform samples of the state box, as a fraction of
the box and of the *stabilizable* samples (a QP per sample: some admissible input sequence
brings the state to the origin within 50 steps inside the box). The estimates are sampled;
the levels are proven. With ``--basin`` every ``V`` is also closed at the ball and its verified
set's basin proven (``verify_region(basin=True)``: cells proven to enter the set), with the share
of the stabilizable samples in the set or its basin, and the share the policy's own simulated
closed loop brings home (the basin's ceiling). Prints Markdown (and writes it with ``--out``).

Run::

    .venv/bin/python benchmarks/verify_roa.py --run /tmp/di_run --run /tmp/pvtol_run \\
        --out benchmarks/results/verify_roa.md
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
from nldpc.certificates import verify_region  # noqa: E402
from nldpc.certificates.certify import comparison_matrices  # noqa: E402


def stabilizable_samples(problem, count: int, seed: int) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Uniform samples of the state box and, where a QP can tell, which are stabilizable."""
    lo, hi = problem.state_set.lower.double().numpy(), problem.state_set.upper.double().numpy()
    x = np.random.default_rng(seed).uniform(lo, hi, size=(count, lo.size))
    t0 = time.perf_counter()
    try:
        from nldpc.baselines import optimal_costs

        d = problem.linear_box_data()
        res = optimal_costs(d["A"], d["B"], x, steps=50, **{k: d[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub",
                                                                               "u_lb", "u_ub")})
        return x, res.feasible, time.perf_counter() - t0
    except (ImportError, ValueError):
        return x, None, 0.0


def fractions(cert, V, x: np.ndarray, feasible: np.ndarray | None) -> tuple[str, str, str]:
    """Box fraction, stabilizable fraction and the count of inside-but-not-stabilizable samples."""
    if not cert.verified:
        return "0", "0", "-"
    inside = lyapunov_values(V, x) <= cert.level
    box = f"{inside.mean():.4f}"
    if cert.volume_method.startswith("exact"):
        box = f"{cert.volume_fraction:.4g} (exact)"
    if feasible is None or not feasible.any():
        return box, "n/a", "-"
    return box, f"{(inside & feasible).sum() / feasible.sum():.4f}", str(int((inside & ~feasible).sum()))


def lyapunov_values(V, x: np.ndarray) -> np.ndarray:
    """``V(x)`` in float64 for a module ``V`` or a matrix ``P`` (``x' P x``), shape ``(m,)``."""
    if isinstance(V, torch.nn.Module):
        with torch.no_grad():
            return V.double()(torch.as_tensor(x, dtype=torch.float64)).numpy()
    return np.einsum("ki,ij,kj->k", x, np.asarray(V, float), x)


def basin_columns(cert, V, x: np.ndarray, feasible: np.ndarray | None) -> list[str]:
    """Share of the stabilizable samples in the set or its basin, basin samples not stabilizable, steps, seconds."""
    b = cert.basin
    if b is None or not b.verified or feasible is None or not feasible.any():
        return ["-", "-", "-", "-" if b is None else (b.reason or "-")[:40]]
    tot = (lyapunov_values(V, x) <= cert.level) | b.in_cells(x)
    return [f"{(tot & feasible).sum() / feasible.sum():.4f}", str(int((tot & ~feasible).sum())), str(b.steps),
            f"{b.seconds:.1f}"]


def brought_home(problem, policy, x: np.ndarray, steps: int = 400) -> np.ndarray:
    """Which states the policy's float64 closed loop keeps in both boxes and brings to ``|x|_inf < 1e-3``."""
    import copy

    pol, plant = copy.deepcopy(policy).double().eval(), copy.deepcopy(problem.plant).double()
    lo, hi = problem.state_set.lower.double(), problem.state_set.upper.double()
    ulo, uhi = problem.input_set.lower.double(), problem.input_set.upper.double()
    z = torch.as_tensor(x, dtype=torch.float64)
    ok = torch.ones(z.shape[0], dtype=torch.bool)
    with torch.no_grad():
        for _ in range(steps):
            u = pol.first_action(z)
            ok &= ((z >= lo) & (z <= hi)).all(1) & ((u >= ulo) & (u <= uhi)).all(1)
            z = plant.step(z, u)
    return (ok & (z.abs().amax(1) < 1e-3)).numpy()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (repeatable)")
    ap.add_argument("--time-limit", type=float, default=120.0, help="seconds for the learned V")
    ap.add_argument("--compare-time-limit", type=float, default=120.0, help="seconds per quadratic V")
    ap.add_argument("--ball", default="auto", help="exempt box half-width, or 'auto'")
    ap.add_argument("--rtol", type=float, default=1e-3)
    ap.add_argument("--samples", type=int, default=6000, help="uniform samples for the area estimates")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--close-quadratic", action="store_true", help="also close the ball for the quadratic V")
    ap.add_argument("--basin", action="store_true", help="also prove each verified set's basin (closes the ball)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    ball = args.ball if args.ball == "auto" else float(args.ball)
    text = _bench.header("Verified region of attraction: learned V against quadratic V", argv,
                         notes=f"torch threads: {args.threads}. Levels are proven (sound bound propagation); "
                               "area fractions are estimates on uniform samples of the state box.")
    for run_dir in args.run:
        run = nldpc.load(run_dir)
        problem, policy, V = run.problem, run.policy.eval(), run.lyapunov.eval()
        x, feasible, qp_s = stabilizable_samples(problem, args.samples, seed=7)
        rows = []
        wall0, cpu0 = time.perf_counter(), time.process_time()
        learned = verify_region(problem, policy, V, name=f"learned {type(V).__name__}", ball=ball,
                                time_limit=args.time_limit, rtol=args.rtol, volume_samples=0, basin=args.basin,
                                progress=lambda *a: print(f"  {a[0]:.0f} s: proven {a[1]:.6g}, refuted {a[2]:.6g}",
                                                          file=sys.stderr))
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        certs = [(learned, V, wall, cpu)]
        for name, P in comparison_matrices(problem, policy).items():
            w0, c0 = time.perf_counter(), time.process_time()
            c = verify_region(problem, policy, P, name=name, ball=learned.ball, time_limit=args.compare_time_limit,
                              rtol=args.rtol, volume_samples=0, close_ball=args.close_quadratic or args.basin,
                              basin=args.basin)
            certs.append((c, P, time.perf_counter() - w0, time.process_time() - c0))
        for c, Vc, w, cp in certs:
            box, stab, odd = fractions(c, Vc, x, feasible)
            rows.append([c.lyapunov, c.verified, f"{c.level:.6g}", box, stab, odd, c.status,
                         "yes" if c.asymptotically_stable else ("-" if c.local is None else "no"),
                         f"{w:.1f}", f"{cp:.1f}", c.cells] + (basin_columns(c, Vc, x, feasible) if args.basin else []))
        stab_frac = ("n/a" if feasible is None
                     else f"{feasible.mean():.4f} ({args.samples} samples, {qp_s:.0f} s of QPs)")
        text += (f"\n### {run.config.name} (`{run_dir}`)\n\nState box: "
                 + ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(learned.state_lower, learned.state_upper, strict=True))
                 + f"; ball r = {learned.ball:.4g} ({learned.ball_source}); margin {learned.margin:g}; "
                 f"stabilizable fraction of the box: {stab_frac}.\n\n")
        extra = ["with the basin: of stabilizable", "basin cells not stabilizable", "basin steps", "basin s"]
        if args.basin and feasible is not None:
            home = brought_home(problem, policy, x)
            text += (f"The policy's simulated closed loop (float64, 400 steps, constraints at every step, "
                     f"`|x|_inf < 1e-3` at the end) brings home {(home & feasible).sum() / feasible.sum():.4f} of the "
                     f"stabilizable samples: the basin's ceiling.\n\n")
        text += _bench.table(["V", "verified", "level c", "fraction of box", "fraction of stabilizable",
                              "inside but not stabilizable", "status", "ball closed", "wall s", "CPU s", "cells"]
                             + (extra if args.basin else []), rows)
        text += "\n" + learned.statement() + "\n"
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
