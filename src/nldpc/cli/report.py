"""``nldpc report RUN_DIR``: figures, evaluation, certificate and reproduction data of a run.

Writes ``RUN_DIR/report.md``, ``RUN_DIR/report.html`` (standalone, images embedded) and
the figures under ``RUN_DIR/figures/``.
"""

from __future__ import annotations

import argparse
import sys

from . import add_trust_argument, load_run, positive_int

__all__ = ["HELP", "add_arguments", "run"]

HELP = "write report.md and report.html (figures, metrics, certificate, config) for a run folder"


def _dims(text: str) -> tuple[int, int]:
    try:
        a, b = (int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two coordinates like '3,4', got {text!r}") from None
    if a < 1 or b < 1 or a == b:
        raise argparse.ArgumentTypeError(f"expected two different coordinates >= 1, got {text!r}")
    return a - 1, b - 1



def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``nldpc report``."""
    parser.add_argument("run_dir", help="run folder written by nldpc train / nldpc run")
    parser.add_argument("--svg", action="store_true", help="also write every figure as SVG")
    parser.add_argument("--no-html", action="store_true", help="write report.md only")
    parser.add_argument("--no-figures", action="store_true", help="text-only report (no matplotlib needed)")
    parser.add_argument("--plane", type=_dims, default=None, metavar="I,J",
                        help="state coordinates of the phase-plane figures, counted from 1 as in the labels "
                             "x_1..x_n (default: x_1,x_2; for PVTOL the velocities)")
    parser.add_argument("--resolution", type=positive_int, default=61,
                        help="grid points per axis of the stability-region map (default 61)")
    add_trust_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Write the report; returns the exit status."""
    from ..report import write_report

    def say(msg: str) -> None:
        print(f"  {msg}", file=sys.stderr, flush=True)

    print(f"report of {args.run_dir}", file=sys.stderr)
    rep = write_report(load_run(args), formats=("png", "svg") if args.svg else ("png",), html=not args.no_html,
                       figures=not args.no_figures, dims=args.plane, resolution=args.resolution, progress=say)
    for note in rep.notes:
        print(f"note: {note}", file=sys.stderr)
    failed = [f.name for f in rep.figures.values() if f.error]
    if failed:
        print(f"warning: figures not drawn: {', '.join(failed)}", file=sys.stderr)
    print(f"report: {rep.markdown}" + (f" (and {rep.html})" if rep.html else ""))
    return 0
