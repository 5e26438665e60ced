"""``nldpc certify RUN_DIR``: statistical and formally verified stability certificates.

Writes ``RUN_DIR/certificate.json`` with both certificates, every parameter and a
plain-language statement of what holds, and prints the statement and the comparison table.
"""

from __future__ import annotations

import argparse
import math
import sys

from . import add_trust_argument, device_name, load_run, positive_int

HELP = "stability certificates of a trained run (statistical and formally verified)"


def _unit_interval(text: str) -> float:
    v = float(text)
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a number in the open interval (0, 1), got {text}")
    return v


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return v


def _seconds(text: str) -> float | None:
    if text == "none":
        return None
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected seconds > 0 or 'none' (no wall-clock limit), got {text}")
    return v


_FROM_CONFIG = object()  # not a string: argparse would pass a string default through _seconds


def _ball(text: str):
    if text == "auto":
        return text
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0 or 'auto', got {text}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nldpc certify``."""
    parser.add_argument("run_dir", help="run folder written by 'nldpc train'")
    parser.add_argument("--m", type=positive_int, default=100_000, help="i.i.d. samples (default 100000)")
    parser.add_argument("--delta", type=_unit_interval, default=1e-6, help="confidence parameter (default 1e-6)")
    parser.add_argument("--steps", type=positive_int, default=None, help="rollout length (default: evaluation.steps)")
    parser.add_argument("--distribution", choices=("box", "training", "sublevel"), default="box",
                        help="initial states: uniform on the state box, the training distribution, or {V <= c}")
    parser.add_argument("--seed", type=int, default=20240617, help="seed of the fresh samples")
    parser.add_argument("--ball", type=_ball, default="auto",
                        help="half-width r of the exempt box |x|_inf <= r, or 'auto' (default: chosen by sampling)")
    parser.add_argument("--margin", type=float, default=0.0,
                        help="required decrease V(F(x)) - V(x) < -margin (default 0: strict decrease)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--level", type=_positive, default=None, metavar="C",
                       help="prove the level c of the learned V instead of searching for the largest one")
    which.add_argument("--box", type=_positive, default=None, metavar="B",
                       help="prove the level whose sublevel set contains the box |x_i| <= B (clipped to the state "
                            "box)")
    parser.add_argument("--time-limit", type=_seconds, default=_FROM_CONFIG,
                        help="seconds for the learned V's verification, or 'none' (only --max-cells limits it); "
                             "default: the run config's certify.time_limit (90)")
    parser.add_argument("--compare-time-limit", type=_seconds, default=30.0,
                        help="seconds per quadratic V, or 'none'")
    parser.add_argument("--rtol", type=_unit_interval, default=1e-3,
                        help="stop each search once the proven level is within this relative distance of a "
                             "refuted one (status 'converged'; default 1e-3)")
    parser.add_argument("--max-cells", type=positive_int, default=20_000_000,
                        help="cells each verifier search may bound (a limit independent of the machine's speed)")
    parser.add_argument("--no-compare", action="store_true", help="skip the quadratic comparison")
    parser.add_argument("--no-formal", action="store_true", help="skip the formal verification")
    parser.add_argument("--quiet", action="store_true", help="no progress (phases and the verifier's search)")
    parser.add_argument("--falsify", action=argparse.BooleanOptionalAction, default=None,
                        help="run the falsifier (projected gradient ascent) before the branch and bound; default: "
                             "the run config's certify.falsify (on)")
    parser.add_argument("--no-statistical", action="store_true", help="skip the statistical certificate")
    parser.add_argument("--device", type=device_name, default=None, metavar="DEVICE",
                        help="torch device of the statistical certificate's rollouts, e.g. cuda (the formal "
                             "verification always runs on the CPU in float64, where its outward rounding holds)")
    parser.add_argument("--workers", type=positive_int, default=1, metavar="N",
                        help="processes that bound the verifier's cells, this one included (default 1; the "
                             "search's result is the same, bit for bit, for every N)")
    parser.add_argument("--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
                        help="the verifier's workers as Ray actors: 'auto' (the default with no ADDRESS: a "
                             "running cluster, else a local one), 'local' (a new local cluster with --workers CPUs) "
                             "or a cluster address; needs pip install 'nldpc[ray]'")
    parser.add_argument("--basin", action=argparse.BooleanOptionalAction, default=None,
                        help="also prove the cells of the state box that the closed loop brings into the verified "
                             "set (the verified region of attraction beyond one sublevel set of V); default: the "
                             "run config's certify.basin")
    parser.add_argument("--basin-raster", type=positive_int, default=None, metavar="N",
                        help="cells per dimension of the basin's finest grid (default: 2^20 cells in all)")
    add_trust_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Run ``nldpc certify``; returns the exit status (2 for bad input)."""
    from pathlib import Path

    from ..certificates.certify import certify_run
    from ..certificates.parallel_search import keep_freed_memory
    from ..training.progress import SearchProgress

    keep_freed_memory()  # this process is ours: no page faults per bounded chunk (see its docstring)
    try:
        run = load_run(args)
        limit = args.time_limit
        if limit is _FROM_CONFIG:
            limit = run.config.certify.time_limit
            limit = None if math.isinf(limit) else float(limit)
        report = certify_run(
            run, m=args.m, delta=args.delta, steps=args.steps, distribution=args.distribution,
            seed=args.seed, ball=args.ball, margin=args.margin, time_limit=limit,
            compare_time_limit=args.compare_time_limit, max_cells=args.max_cells, rtol=args.rtol,
            statistical=not args.no_statistical, formal=not args.no_formal, compare=not args.no_compare,
            device=args.device,
            falsify=args.falsify, workers=args.workers, ray=args.ray, target_level=args.level,
            target_box=args.box, basin=args.basin, basin_raster=args.basin_raster,
            progress=None if args.quiet else (lambda s: print(s, file=sys.stderr)),
            search_progress=None if args.quiet else SearchProgress(stream=sys.stderr))
    except ValueError as exc:  # includes CorruptFileError and UnsupportedModelError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional extra that is not installed (--ray)
        if "pip install 'nldpc[" not in str(exc):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report.statement())
    rows = report.table()
    if rows:
        print()
        print(f"{'V':<46} {'verified':>8} {'level c':>12} {'lower bound':>11} {'vol. fraction':>14} {'status':>16} "
              f"{'seconds':>8}")
        for r in rows:  # "lower bound": the search stopped early; the level is proven, a larger one may hold
            low = "yes" if r["verified"] and r["is_lower_bound"] else "-"
            print(f"{r['V']:<46} {r['verified']!s:>8} {r['level']:>12.6g} {low:>11} {r['volume_fraction']:>14.4g} "
                  f"{r['status']:>16} {r['seconds']:>8.1f}")
    anchor, bas = report.basin()
    if bas is not None:
        print(f"\nbasin of {anchor.lyapunov}'s set: {bas.proven_cells} cells proven to enter it within {bas.steps} "
              f"steps, {bas.cell_fraction:.4g} of the state box (exact); with the set about {bas.volume_fraction:.4g} "
              f"(estimate); {bas.bounded_cells} cells bounded in {bas.seconds:.1f} s ({bas.stop})")
    elif report.region is not None and report.region.basin is not None:
        print(f"\nbasin: not computed ({report.region.basin.reason}; no quadratic comparison anchored one)")
    if report.local_roa:
        print("\nlocal ROA {x' P x <= beta} from the Jacobian enclosure (its own certificate, ball closed):")
        print(f"{'P':<46} {'verified':>8} {'beta':>12} {'box |x_i| <=':>13} {'seconds':>8}")
        for r in report.local_roa:
            print(f"{r.name:<46} {r.verified!s:>8} {r.beta:>12.6g} {r.box:>13.4g} {r.seconds:>8.1f}")
    fals = report.region.falsification if report.region is not None else None
    if fals is not None:
        if fals.refuted:
            print(f"\nfalsifier (projected gradient ascent, {fals.seconds:.1f} s; it refutes, never proves): "
                  f"{len(fals.conditions)} counterexamples, every level >= {fals.refuted_level:.6g} fails:")
            for line in fals.lines(3):
                print(f"  {line}")
        else:
            print(f"\nfalsifier: no counterexample found in {fals.seconds:.1f} s (this proves nothing)")
    if report.region is not None and report.region.counterexamples:
        print("\ncounterexamples (levels at or above these fail):")
        for c in report.region.counterexamples[:3]:
            print(f"  x = {list(c.x)}: {c.message}")
    if report.statistical is not None and report.statistical.failing_states:
        print("\nfailing initial states (statistical certificate):")
        for x0, causes in report.statistical.failing_states[:5]:
            print(f"  x0 = {[round(v, 6) for v in x0]}: {', '.join(causes)}")
    print(f"\ncertificate written to {Path(args.run_dir) / 'certificate.json'}", file=sys.stderr)
    return 0
