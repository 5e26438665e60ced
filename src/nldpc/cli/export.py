"""``nldpc export RUN_DIR --format onnx|c|torchscript|aoti|casadi|all --out DIR``: the policy out of Python.

A thin layer over :func:`nldpc.export.export_run`; each export writes its metadata JSON
beside it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import add_trust_argument, load_run

__all__ = ["HELP", "add_arguments", "run"]

HELP = "export a trained policy to ONNX, dependency-free C, TorchScript, an AOTInductor package or CasADi"



def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``nldpc export``."""
    parser.add_argument("run_dir", help="run folder written by `nldpc train`")
    parser.add_argument("--format", choices=("onnx", "c", "torchscript", "aoti", "casadi", "all"), default="all",
                        help="what to write (default: all; aoti compiles C++, about half a minute)")
    parser.add_argument("--out", required=True, help="folder to write the export into")
    parser.add_argument("--name", default=None, help="file and symbol prefix (default: the run's name)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                        help="C arithmetic (default float32; ONNX is always float32, CasADi float64)")
    parser.add_argument("--lyapunov", action="store_true", help="also export the Lyapunov function V")
    parser.add_argument("--sequence", action="store_true", help="ONNX: also output the whole N-step sequence")
    add_trust_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Run ``nldpc export``; returns the exit status (2 on a clear user error)."""
    from ..export import FORMATS, UnsupportedActivationError, export_run
    from ..export.aoti_export import CompileError

    formats = FORMATS if args.format == "all" else (args.format,)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"error: --out {out}: is a file, not a folder; choose a folder for the export", file=sys.stderr)
        return 2
    run = load_run(args)
    try:
        results = export_run(run, out, formats=formats, name=args.name, dtype=args.dtype,
                             sequence=args.sequence, lyapunov=args.lyapunov)
    except (ImportError, UnsupportedActivationError, CompileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for res in results.values():
        err = (res.metadata.get("check") or {}).get("max_abs_error")
        note = "" if err is None else f" ({res.format} vs the torch policy: max |error| {err:.2g})"
        print(f"{res.format}: " + ", ".join(str(f) for f in res.files) + note, file=sys.stderr)
    return 0
