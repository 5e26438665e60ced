"""Command-line interface: a thin layer over the library.

``nldpc train [CONFIG] --out RUN_DIR``, ``nldpc evaluate RUN_DIR`` and
``nldpc run [CONFIG] --out RUN_DIR`` (train then evaluate). With no CONFIG the
double-integrator config shipped inside the package is used.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from .config import ConfigError, default_config_path, load_config
from .storage import CorruptFileError
from .training import TrainingDiverged

__all__ = ["main"]


def _threads(n: int | None) -> None:
    if n:
        torch.set_num_threads(n)


def _config(path: str | None):
    p = Path(path) if path else default_config_path("double_integrator")
    return load_config(p), p


def _print_metrics(results) -> None:
    cols = ("region", "n", "stabilizable", "reach", "u-viol", "x-viol", "V-decr", "cost ratio")
    print("  ".join(f"{c:>12}" for c in cols))
    for r in results.values():
        vals = (r.region, r.n_states, "?" if r.n_stabilizable is None else r.n_stabilizable,
                f"{100 * r.reach_rate:.2f}%", r.input_violations, r.state_violations,
                f"{100 * r.decrease_rate:.2f}%", f"{r.cost_ratio:.4f}")
        print("  ".join(f"{v!s:>12}" for v in vals))


def _cmd_train(args) -> int:
    from .experiment import train_run

    cfg, path = _config(args.config)
    if args.epochs:
        from .config import with_overrides

        cfg = with_overrides(cfg, training={"epochs": args.epochs})
    print(f"training {cfg.name} from {path} into {args.out}", file=sys.stderr)
    run = train_run(cfg, args.out, progress=not args.quiet)
    t = run.info["training"]
    print(f"done in {t['train_seconds']:.1f} s ({t['threads']} threads); best dev epoch {t['best_epoch']}; "
          f"weights in {Path(args.out) / 'model.safetensors'}", file=sys.stderr)
    return 0


def _cmd_evaluate(args) -> int:
    from .experiment import evaluate_run

    results = evaluate_run(args.run_dir)
    _print_metrics(results)
    print(f"metrics written to {Path(args.run_dir) / 'metrics.json'}", file=sys.stderr)
    return 0


def _cmd_run(args) -> int:
    _cmd_train(args)
    args.run_dir = args.out
    return _cmd_evaluate(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``nldpc`` console script."""
    p = argparse.ArgumentParser(prog="nldpc", description="Neural Lyapunov differentiable predictive control")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    sub = p.add_subparsers(dest="command", required=True)
    for name, helptext in (("train", "train a config into a run folder"),
                           ("run", "train, then evaluate (the main job)")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("config", nargs="?", help="TOML config (default: the shipped double integrator)")
        s.add_argument("--out", required=True, help="run folder to write")
        s.add_argument("--epochs", type=int, default=None, help="override training.epochs")
        s.add_argument("--quiet", action="store_true", help="no progress line")
    s = sub.add_parser("evaluate", help="closed-loop evaluation of a run folder")
    s.add_argument("run_dir")
    for name in EXTENSIONS:
        mod = _extension(name)
        if mod is not None:
            mod.add_arguments(sub.add_parser(name, help=mod.HELP))
    return p


# Subcommands that live beside the features they drive: module ``nldpc.cli_<name>`` defines
# ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
EXTENSIONS = ("certify", "report", "export")


def _extension(name: str):
    import importlib

    try:
        return importlib.import_module(f"nldpc.cli_{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"nldpc.cli_{name}":
            return None
        raise


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``nldpc`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    _threads(args.threads)
    handlers = {"train": _cmd_train, "evaluate": _cmd_evaluate, "run": _cmd_run}
    try:
        if args.command in handlers:
            return handlers[args.command](args)
        return _extension(args.command).run(args)
    except (ConfigError, CorruptFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TrainingDiverged as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
