"""Formal verification of nonlinear closed loops (traced plant step): levels, coverage, time.

For each run folder: the largest verified sublevel set ``{V <= c}`` of the learned ``V`` and of
the quadratic comparison ``V``'s of ``nldpc certify`` (LQR/DARE, closed-loop Lyapunov, identity),
with the same verifier, policy and ball, each with its own time limit. Reported per ``V``: the
level, the wall time, whether the set contains the box ``|x_i| <= b`` (``--box``; decided by the
verifier's own upper bound of ``V`` at the box corners, ``V`` convex), whether the ball was
closed (convergence to the origin itself, :mod:`nldpc.certificates.local_nonlinear`), the
fraction of the evaluation box inside the verified set and the fraction of its states from which
the policy converges (direct float64 simulation, ``|x_T|_inf < 1e-3`` after ``--steps`` steps:
sampled, not proven) that lie in it. The levels are proven; the fractions are estimates on a
grid (2-D plants) or on uniform samples (higher dimensions).

Run::

    PYTHONPATH=src .venv/bin/python benchmarks/verify_nonlinear.py --run /tmp/pvn --box 0.1 \\
        --run /tmp/pend --time-limit 120 --out benchmarks/results/verify_nonlinear.md
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import itertools
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.certificates import verify_level, verify_region  # noqa: E402
from nldpc.certificates.certify import comparison_matrices  # noqa: E402
from nldpc.certificates.networks import _point  # noqa: E402
from nldpc.certificates.verify import _as_model  # noqa: E402

F64 = torch.float64


def box_inside(V, level: float, b: float, n: int) -> bool:
    """``{|x_i| <= b} subset {V <= level}``: the sound upper bound of ``V`` at the corners (convex ``V``)."""
    Vm, _ = _as_model(V)
    corners = torch.tensor(list(itertools.product([-b, b], repeat=n)), dtype=F64)
    return bool(Vm.bounds(_point(corners)).concretize()[1].max() <= level)


def _half_widths(problem, b: float) -> torch.Tensor:
    """Half-widths of the evaluation box ``|x_i| <= b``, clipped to the state box."""
    lo, hi = problem.state_set.lower.double(), problem.state_set.upper.double()
    return torch.minimum(torch.full_like(lo, b), torch.minimum(lo.abs(), hi.abs()))


def converging(problem, policy, half: float, steps: int, grid: int = 121, samples: int = 20000,
               seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """States of the evaluation box (a grid for 2-D plants, uniform samples otherwise) and which converge."""
    h = _half_widths(problem, half)
    if problem.nx == 2:
        x0 = torch.cartesian_prod(*(torch.linspace(-float(v), float(v), grid, dtype=F64) for v in h))
    else:
        g = torch.Generator().manual_seed(seed)
        x0 = h * (2 * torch.rand(samples, problem.nx, generator=g, dtype=F64) - 1)
    pol, plant = copy.deepcopy(policy).double().eval(), copy.deepcopy(problem.plant).double()
    xlo, xhi = problem.state_set.lower.double(), problem.state_set.upper.double()
    x, ok = x0.clone(), torch.ones(x0.shape[0], dtype=torch.bool)
    with torch.no_grad():
        for _ in range(steps):
            x = plant.step(x, pol.first_action(x))
            ok &= ((x >= xlo) & (x <= xhi)).all(1)
    return x0, ok & (x.abs().max(1).values < 1e-3)


def _closed(c) -> str:
    if c.local is None:
        return "-"
    if c.local.verified:
        return f"yes (rho = {c.local.rho:.3g})"
    return f"no ({c.local.reason[:60]})"


def run_one(path: str, *, time_limit: float, box: float | None, steps: int, target: bool = False,
            only: str | None = None, ball: float | str = "auto", close_ball: bool = True,
            figure: Path | None = None, basin: bool = False) -> list[list[str]]:
    run = nldpc.load(path, trust_code=True)
    problem, policy = run.problem, run.policy
    cands = {f"learned {type(run.lyapunov).__name__}": run.lyapunov, **comparison_matrices(problem, policy)}
    cands = {k: v for k, v in cands.items() if only is None or only in k}
    rows, certs = [], []
    conv = None
    conv = converging(problem, policy, float(run.config.evaluation.boxes[-1]), steps)
    for name, V in cands.items():
        t0, c0 = time.perf_counter(), time.process_time()
        if target and box is not None:  # prove the level of the box's corners directly
            level = float(_as_model(V)[0].bounds(_point(torch.tensor(
                list(itertools.product([-box, box], repeat=problem.nx)), dtype=F64))).concretize()[1].max())
            c = verify_level(problem, policy, V, level * (1 + 1e-6), name=name, ball=ball, time_limit=time_limit,
                             volume_samples=0, close_ball=close_ball, basin=basin)
        else:
            c = verify_region(problem, policy, V, name=name, ball=ball, time_limit=time_limit, volume_samples=0,
                              close_ball=close_ball, basin=basin)
        sec, cpu = time.perf_counter() - t0, time.process_time() - c0
        if ball == "auto" and c.verified:
            ball = c.ball  # the comparisons use the learned V's ball, as nldpc certify does
        row = [Path(path).name, name, f"{c.level:.4g}" if c.verified else "0 (not verified)", f"{c.ball:.3g}",
               c.status, f"{sec:.1f} ({cpu:.1f})"]
        row.append("-" if box is None else ("yes" if c.verified and box_inside(V, c.level, box, problem.nx)
                                            else "no"))
        x0, ok = conv
        _, Vfun = _as_model(V)
        with torch.no_grad():
            inside = (Vfun(x0) <= c.level) if c.verified else torch.zeros_like(ok)
        what = "grid" if problem.nx == 2 else "samples"
        row.append(f"{float(inside.sum()) / ok.numel():.3f}")
        row.append(f"{float((inside & ok).sum()) / max(int(ok.sum()), 1):.3f} "
                   f"({int(ok.sum())} of {ok.numel()} {what} converge)")
        row.insert(5, _closed(c))
        if basin:
            b = c.basin
            if b is not None and b.verified:
                tot = inside | torch.as_tensor(b.in_cells(x0.numpy()))
                row.append(f"{float((tot & ok).sum()) / max(int(ok.sum()), 1):.3f} ({b.steps} steps, "
                           f"{b.seconds:.1f} s)")
            else:
                row.append("-")
        rows.append(row)
        certs.append(c)
    if figure is not None:
        draw(run, certs, figure)
    return rows


def draw(run, certs, figure: Path) -> None:
    """Write the certificates into the run's ``certificate.json`` (as ``nldpc certify`` would, first one as
    the learned entry) and draw :func:`nldpc.figures.verified_region` to ``figure`` (a .png path)."""
    from nldpc.certificates import CertificateReport
    from nldpc.figures import verified_region
    from nldpc.run.folder import made_from, write_json

    learned = next((c for c in certs if c.lyapunov.startswith("learned")), None)
    rest = tuple(c for c in certs if c is not learned)
    if learned is None:  # the figure draws the learned entry from the run's own V: mark it as not verified
        learned = dataclasses.replace(rest[0], lyapunov="learned (not run)", verified=False)
    report = CertificateReport({"source": "benchmarks/verify_nonlinear.py"}, None, learned, rest)
    write_json(Path(run.run_dir) / "certificate.json", {"made_from": made_from(run.info), **report.to_dict()})
    verified_region(nldpc.load(run.run_dir, trust_code=True)).save(figure.with_suffix(""), formats=("png",))


def run_local(path: str, *, ball: float, time_limit: float, steps: int) -> list[list[str]]:
    """The closure alone as a certificate: ``S = {x' P x <= beta}`` with ``x' P x`` strictly decreasing on
    ``S \\ {0}`` (Jacobian enclosure on the box ``|x|_inf <= rho``, branch and bound on the rest), which is
    forward invariant and in the region of attraction; inside the state box by its half-widths
    ``sqrt(beta (P^-1)_ii)`` (with 2 % margin), the inputs by the policy's saturation box."""
    from nldpc.certificates.local_nonlinear import nonlinear_local_stability
    from nldpc.certificates.nonlinear import closed_loop_model
    from nldpc.certificates.verify import _input_mode

    run = nldpc.load(path, trust_code=True)
    problem, policy = run.problem, run.policy
    cl = closed_loop_model(problem.plant, policy)
    t0, c0 = time.perf_counter(), time.process_time()
    loc = nonlinear_local_stability(cl, ball=ball, time_limit=time_limit)
    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
    x0, ok = converging(problem, policy, float(run.config.evaluation.boxes[-1]), steps)
    row = [Path(path).name, "local quadratic x'P x (P: discrete Lyapunov of the Jacobian centre)"]
    if not (loc.verified and loc.P):
        return [row + ["0 (not verified)", f"{ball:.3g}", loc.reason[:80], "no", f"{sec:.1f} ({cpu:.1f})", "-", "0",
                       "0"]]
    P = torch.tensor(loc.P, dtype=F64)
    half = torch.sqrt(loc.beta * torch.diag(torch.linalg.inv(P))) * 1.02
    lo, hi = problem.state_set.lower.double(), problem.state_set.upper.double()
    in_box = bool((half < hi).all() and (-half > lo).all())
    in_mode = _input_mode(cl, problem.input_set.lower.double(), problem.input_set.upper.double())[1]
    verified = in_box and in_mode.startswith("by construction")
    inside = ((x0 @ P) * x0).sum(1) <= loc.beta
    what = "grid" if problem.nx == 2 else "samples"
    status = (f"S in the state box: {in_box}; inputs {in_mode}; rho = {loc.rho:.3g}, mu = {loc.mu:.3g}; "
              f"S half-widths {', '.join(f'{v:.3g}' for v in half.tolist())}")
    return [row + [f"{loc.beta:.4g}" if verified else "0 (not verified)", f"{ball:.3g}", status,
                   f"yes (rho = {loc.rho:.3g})", f"{sec:.1f} ({cpu:.1f})", "-",
                   f"{float(inside.sum()) / ok.numel():.2e}",
                   f"{float((inside & ok).sum()) / max(int(ok.sum()), 1):.2e} "
                   f"({int(ok.sum())} of {ok.numel()} {what} converge)"]]


def run_local_roa(path: str, *, steps: int, box: float | None) -> list[list[str]]:
    """The stand-alone local region of attraction of :mod:`nldpc.certificates.local_roa` (what ``nldpc certify``
    reports for a nonlinear run): ``{x' P x <= beta}`` for the learned ``P`` (quadratic ``V``), the comparison
    ``P``'s and the Lyapunov ``P`` of the Jacobian at 0, ball closed, no branch and bound."""
    from nldpc.certificates.local_roa import local_roa_candidates
    from nldpc.certificates.networks import QuadraticModel
    from nldpc.nn.lyapunov import QuadraticLyapunov

    run = nldpc.load(path, trust_code=True)
    problem, policy, V = run.problem, run.policy, run.lyapunov
    mats = {f"learned {type(V).__name__}": QuadraticModel.from_module(V).P.numpy()} \
        if isinstance(V, QuadraticLyapunov) else {}
    mats.update(comparison_matrices(problem, policy))
    t0, c0 = time.perf_counter(), time.process_time()
    res = local_roa_candidates(problem, policy, mats)
    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
    x0, ok = converging(problem, policy, float(run.config.evaluation.boxes[-1]), steps)
    what = "grid" if problem.nx == 2 else "samples"
    rows = []
    for r in res:
        row = [Path(path).name, f"local ROA, P: {r.name}", f"{r.beta:.4g}" if r.verified else "0 (not verified)",
               "-", r.reason[:90], "yes" if r.verified else "-", f"{r.seconds:.1f} (all P: {sec:.1f} wall, "
               f"{cpu:.1f} CPU)", f"{r.box:.3g}" + ("" if box is None else f" ({'>=' if r.box >= box else '<'} {box})")]
        if r.verified:
            P = torch.tensor(r.P, dtype=F64)
            inside = ((x0 @ P) * x0).sum(1) <= r.beta
        else:
            inside = torch.zeros_like(ok)
        row.append(f"{float(inside.sum()) / ok.numel():.3g}")
        row.append(f"{float((inside & ok).sum()) / max(int(ok.sum()), 1):.3g} "
                   f"({int(ok.sum())} of {ok.numel()} {what} converge)")
        rows.append(row)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="run folder (repeatable)")
    ap.add_argument("--box", type=float, action="append", help="box half-width to check, per run ('-' none)")
    ap.add_argument("--time-limit", type=float, default=120.0, help="seconds per V")
    ap.add_argument("--steps", type=int, default=300, help="simulation steps of the convergence grid")
    ap.add_argument("--target", action="store_true", help="prove the level of the --box corners (verify_level)")
    ap.add_argument("--only", help="only the V whose name contains this")
    ap.add_argument("--ball", default="auto", help="half-width r of the exempt ball, or 'auto'")
    ap.add_argument("--no-close-ball", action="store_true", help="skip the closure of the ball")
    ap.add_argument("--figure", type=Path, help="draw the verified region to this .png (one --run only); writes "
                    "the run's certificate.json")
    ap.add_argument("--local", type=float, help="certify only the closure of the ball of this half-width "
                    "(S = {x' P x <= beta} around the origin, see run_local)")
    ap.add_argument("--local-roa", action="store_true", help="the stand-alone local region of attraction from the "
                    "Jacobian enclosure (run_local_roa); 'box inside' is then the largest b with |x_i| <= b inside")
    ap.add_argument("--basin", action="store_true", help="also prove the basin of each verified set (cells proven "
                    "to enter it) and add the share of the converging states in the set or its basin")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    boxes = (args.box or []) + [None] * len(args.run)
    rows = []
    for path, b in zip(args.run, boxes, strict=False):
        if args.local_roa:
            rows += run_local_roa(path, steps=args.steps, box=b)
            continue
        if args.local is not None:
            rows += run_local(path, ball=args.local, time_limit=args.time_limit, steps=args.steps)
            continue
        rows += run_one(path, time_limit=args.time_limit, box=b, steps=args.steps, target=args.target,
                        only=args.only, ball=args.ball if args.ball == "auto" else float(args.ball),
                        close_ball=not args.no_close_ball, figure=args.figure, basin=args.basin)
    head = ["run", "V", "verified level", "ball r", "status", "ball closed", "wall s (CPU s)", "box inside",
            "evaluation box inside", "converging states of the evaluation box inside"]
    if args.basin:
        head.append("with the basin: converging states inside (its steps, s)")
    note = ("Levels are proven (sound bound propagation through the traced plant step); 'ball closed': "
            "convergence to the origin itself proven by the Jacobian enclosure near 0 (else only to the "
            "smallest sublevel set containing the ball). The evaluation box is |x_i| <= evaluation.boxes[-1], "
            "clipped to the state box; the fractions of it (and of its converging states) inside the "
            "verified set are estimates on a grid (2-D) or on 20000 uniform samples (higher dimensions).")
    if args.local_roa:
        note = ("Local ROA rows: S = {x' P x <= beta} (the 'verified level' column is beta) proven forward invariant "
                "with every trajectory converging to the origin (ball closed) by the interval enclosure of the closed "
                "loop's generalized Jacobian on a box around S (nldpc.certificates.local_roa), one P per row, the "
                "time of that P and of all P together; 'box inside': the largest b with |x_i| <= b inside S. "
                "The fractions of the evaluation box and of its converging states inside S are estimates on a grid "
                "(2-D) or on 20000 uniform samples (higher dimensions).")
    _bench.write(args.out, _bench.header("Verified sublevel sets of nonlinear closed loops", argv, notes=note)
                 + "\n" + _bench.table(head, rows) + "\n")


if __name__ == "__main__":
    main()
