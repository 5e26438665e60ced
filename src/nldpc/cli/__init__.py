"""Command-line interface: a thin layer over the library.

``nldpc train [CONFIG] --out RUN_DIR`` (``nldpc train --resume RUN_DIR`` continues an
interrupted run; Ctrl-C stops after the current epoch with a checkpoint),
``nldpc evaluate RUN_DIR [--against lqr,mpc]``, ``nldpc certify``, ``nldpc report``,
``nldpc export`` and ``nldpc run [CONFIG] --out RUN_DIR`` (train, evaluate, certify, report:
the main job). With no CONFIG the double-integrator config shipped inside the package is used.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

import torch

from ..run.config import ConfigError, default_config_path, load_config
from ..run.storage import CorruptFileError
from ..training.loop import TrainingDiverged

__all__ = ["main"]


def _threads(n: int | None) -> None:
    if n is not None:
        torch.set_num_threads(n)


def positive_int(text: str) -> int:
    """``argparse`` type: an integer >= 1, with a message naming what was given."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return v


def add_trust_argument(parser: argparse.ArgumentParser) -> None:
    """``--trust-plant-code``: allow a run whose plant is user code to import and run it."""
    parser.add_argument("--trust-plant-code", action="store_true",
                        help="allow loading a run whose plant is Python code (its copy in the run folder, checked "
                             "against the hash recorded at training); without it such a run is refused, nothing run")


def device_name(text: str) -> str:
    """``argparse`` type: a torch device name ('cpu', 'cuda', 'cuda:1'), checked to exist here."""
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a torch device such as 'cpu', 'cuda' or 'cuda:0', "
                                         f"got {text!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"{text!r}: CUDA is not available here (no GPU, or a CPU-only torch)")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise argparse.ArgumentTypeError(f"{text!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return text


def add_device_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """``--device``: where the networks and the rollouts run."""
    parser.add_argument("--device", type=device_name, default=None, metavar="DEVICE",
                        help=f"torch device, e.g. cpu or cuda ({what})")


def load_run(args):
    """``nldpc.load(args.run_dir)`` with the trust the command line gave."""
    from ..run.folder import load

    return load(args.run_dir, trust_code=bool(getattr(args, "trust_plant_code", False)))


def _config(path: str | None):
    p = Path(path) if path else default_config_path("double_integrator")
    return load_config(p), p


def _print_metrics(results, comparisons=None) -> None:
    if comparisons is not None:
        from ..comparison import comparison_table

        print(comparison_table(comparisons))
        return
    cols = ("region", "n", "stabilizable", "reach", "u-viol", "x-viol", "V-decr", "cost ratio")
    print("  ".join(f"{c:>12}" for c in cols))
    for r in results.values():
        vals = (r.region, r.n_states, "?" if r.n_stabilizable is None else r.n_stabilizable,
                f"{100 * r.reach_rate:.2f}%", r.input_violations, r.state_violations,
                f"{100 * r.decrease_rate:.2f}%", f"{r.cost_ratio:.4f}")
        print("  ".join(f"{v!s:>12}" for v in vals))


class _StopOnSignal:
    """Ctrl-C (SIGINT) or SIGTERM once: stop after the current epoch; Ctrl-C twice: stop at once.

    Installed only around training and only in the main thread; the previous handlers
    are restored on exit. Calling the object tells whether a stop was requested.
    """

    def __init__(self) -> None:
        self.requested = False
        self.saved: dict = {}

    def __enter__(self) -> _StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.saved[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        os.write(2, b"\nstopping after this epoch (a checkpoint will be written); Ctrl-C again stops at once\n")

    def __exit__(self, *exc) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)

    def __call__(self) -> bool:
        return self.requested


def _cmd_train(args) -> int:
    from ..run.experiment import resume_run, train_run
    from .distributed import join_group, launched, leave_group

    resume = getattr(args, "resume", None)
    device = getattr(args, "device", None)
    if resume is not None:
        if args.config or args.out or args.epochs is not None or args.overwrite or device is not None:
            raise ConfigError("train --resume RUN_DIR continues a run with its saved config and folder: "
                              "give no CONFIG, --out, --epochs or --device (nor --overwrite) with it")
        out = Path(resume)
        device = load_config(out / "config.toml").training.device if (out / "config.toml").is_file() else "cpu"
    else:
        if not args.out:
            raise ConfigError("train: give --out RUN_DIR (a new run) or --resume RUN_DIR (an interrupted one)")
        cfg, path = _config(args.config)
        overrides = {"epochs": args.epochs} if args.epochs is not None else {}
        if device is not None:
            overrides["device"] = device
        if overrides:
            from ..run.config import with_overrides

            cfg = with_overrides(cfg, training=overrides)
        out = Path(args.out)
        device = cfg.training.device
    group = join_group(device) if launched() else None
    lead = group is None or group.rank() == 0
    args.lead = lead  # nldpc run: the other ranks end after training
    try:
        if lead:
            ranks = f" on {group.size()} processes" if group is not None else ""
            print(f"resuming the run in {out}{ranks}" if resume is not None
                  else f"training {cfg.name} from {path} into {out}{ranks}", file=sys.stderr)
        with _StopOnSignal() as stop:
            if resume is not None:
                run = resume_run(out, progress=lead and not args.quiet, stop=stop, trust_code=args.trust_plant_code,
                                 tensorboard=args.tensorboard, group=group)
            else:
                run = train_run(cfg, out, progress=lead and not args.quiet, source=str(path), stop=stop,
                                overwrite=args.overwrite, tensorboard=args.tensorboard, group=group)
    finally:
        leave_group(group)
    if not lead:
        return 0
    t = run.training
    if t.status == "complete" and run.config.cegis.enabled:
        from ..certificates.cegis import cegis_run

        c = run.config.cegis
        print(f"counterexample-guided training of V: up to {c.rounds} rounds, {c.time_budget:g} s", file=sys.stderr)
        run = cegis_run(run, say=None if args.quiet else (lambda s: print(f"  {s}", file=sys.stderr, flush=True)))
        t = run.training
        print(f"cegis: {t.cegis_status}; level {t.cegis_level:.6g} proven "
              f"({'ball closed' if t.cegis_ball_closed else 'ball not closed'}) in {t.cegis_seconds:.1f} s",
              file=sys.stderr)
    if t.status == "interrupted":
        print(f"{t.message}; the best weights so far (epoch {t.best_epoch}) are in "
              f"{out / 'model.safetensors'}", file=sys.stderr)
        raise KeyboardInterrupt
    print(f"done in {t.train_seconds:.1f} s ({t.threads} threads); best dev epoch {t.best_epoch}; "
          f"weights in {out / 'model.safetensors'}", file=sys.stderr)
    return 0


def parse_regions(args) -> list | None:
    """The regions of ``--region`` (TOML values) and ``--states`` (files), in order; ``None`` without any."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib  # type: ignore[no-redef]

    out: list = []
    for text in getattr(args, "region", None) or ():
        try:
            out.append(tomllib.loads(f"v = {text}")["v"])
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"--region {text!r}: expected a number b (the cube |x_i| <= b) or a TOML table "
                              "such as '{lower = [-1, -2], upper = [1, 2]}'") from None
    out += [{"file": f} for f in getattr(args, "states", None) or ()]
    return out or None


def _cmd_evaluate(args) -> int:
    from ..run.evaluate import evaluate_run

    run = load_run(args)
    regions = parse_regions(args)
    if regions is not None:
        from ..run.evaluate import held_out_states

        held_out_states(run, regions, where="--region/--states")  # a bad one is refused before any rollout
    against = getattr(args, "against", None)
    if against:
        from ..comparison import parse_against
        from ..run.evaluate import compare_run

        try:
            baselines = parse_against(against)
            comps = compare_run(run, against=baselines, mpc_horizon=args.mpc_horizon,
                                timed_states=args.timed_states, regions=regions)
        except (ValueError, ImportError) as exc:
            print(f"error: --against: {exc}", file=sys.stderr)
            return 2
    results = evaluate_run(run, regions=regions, device=getattr(args, "device", None))
    _print_metrics(results, comps if against else None)
    print(f"metrics written to {Path(args.run_dir) / 'metrics.json'}"
          + (f" and {Path(args.run_dir) / 'comparison.json'}" if against else ""), file=sys.stderr)
    return 0


def _cmd_run(args) -> int:
    """The main job: train, evaluate, certify (where the certify module is installed), report."""
    def step(k: int, text: str) -> None:
        print(f"[{k}/4] {text}", file=sys.stderr, flush=True)

    step(1, "training")
    _cmd_train(args)
    if not args.lead:  # another torchrun rank: rank 0 evaluates, certifies and reports
        return 0
    args.run_dir = args.out
    args.trust_plant_code = True  # the code this command just trained, from the config the user gave
    step(2, "evaluating")
    rc = _cmd_evaluate(args)
    if rc:
        return rc
    notes: list[str] = []
    step(3, "certifying")
    try:
        mod = None if args.no_certify else _extension("certify")
    except ImportError as exc:
        mod, why = None, f"nldpc.cli.certify cannot be imported: {exc}"
    else:
        why = "skipped (--no-certify)" if args.no_certify else "the certify module is not installed"
    if mod is None:
        print(f"  certificate: not available ({why})", file=sys.stderr)
    else:
        cp = argparse.ArgumentParser(prog="nldpc certify")
        mod.add_arguments(cp)
        try:
            rc = mod.run(cp.parse_args([str(args.out), "--trust-plant-code", *(["--quiet"] if args.quiet else [])]))
        except SystemExit as exc:  # its arguments need more than the run folder
            rc, why = exc.code or 1, "nldpc certify needs more arguments than the run folder"
        except Exception as exc:  # noqa: BLE001 - the report is still written, with the failure noted
            rc, why = 1, f"{type(exc).__name__}: {exc}"
        else:
            why = f"exit status {rc}"
        if rc:
            notes.append(f"certification failed ({why})")
            print(f"  warning: certification failed ({why}); the report goes on without it", file=sys.stderr)
    step(4, "writing the report")
    from ..report import write_report

    rep = write_report(load_run(args), notes=notes,
                       progress=None if args.quiet else lambda msg: print(f"  {msg}", file=sys.stderr, flush=True))
    print(f"report: {rep.markdown}" + (f" (and {rep.html})" if rep.html else ""))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``nldpc`` console script."""
    p = argparse.ArgumentParser(prog="nldpc", description="Neural Lyapunov differentiable predictive control")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (an integer >= 1)")
    sub = p.add_subparsers(dest="command", required=True)
    for name, helptext in (("train", "train a config into a run folder"),
                           ("run", "train, evaluate, certify and report (the main job)")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("config", nargs="?", help="TOML config (default: the shipped double integrator)")
        s.add_argument("--out", required=name == "run", help="run folder to write")
        if name == "train":
            s.add_argument("--resume", metavar="RUN_DIR", default=None,
                           help="continue an interrupted run from its last checkpoint")
            add_trust_argument(s)
        s.add_argument("--overwrite", action="store_true",
                       help="replace the run in a non-empty --out folder (its model, metrics, certificate, report "
                            "and figures are removed first)")
        s.add_argument("--epochs", type=positive_int, default=None, help="override training.epochs (>= 1)")
        add_device_argument(s, "override training.device")
        s.add_argument("--quiet", action="store_true", help="no progress output")
        s.add_argument("--tensorboard", metavar="DIR", default=None,
                       help="write TensorBoard event files of every loss term, the dev loss and the learning rate "
                            "to DIR (overrides the config's logging.tensorboard; needs nldpc[tensorboard])")
        if name == "run":
            s.add_argument("--no-certify", action="store_true", help="skip the certificate step")
    s = sub.add_parser("evaluate", help="closed-loop evaluation of a run folder")
    s.add_argument("run_dir")
    s.add_argument("--against", default=None, metavar="lqr,mpc",
                   help="also evaluate these baselines on the same states (clipped LQR; implicit MPC: OSQP on a "
                        "linear plant, sequential QP on the linearizations of a nonlinear one)")
    s.add_argument("--region", action="append", default=None, metavar="REGION",
                   help="evaluate on this region instead of the config's: a number b (|x_i| <= b) or per-state "
                        "bounds as a TOML table, e.g. '{lower = [-1, -2], upper = [1, 2]}' (repeatable)")
    s.add_argument("--states", action="append", default=None, metavar="FILE",
                   help="evaluate on the initial states of this .npy or .csv file, shape (k, nx) (repeatable; "
                        "after the --region ones)")
    add_trust_argument(s)
    add_device_argument(s, "run the closed-loop rollouts there")
    s.add_argument("--mpc-horizon", type=positive_int, default=10, help="horizon N of the implicit MPC (default 10)")
    s.add_argument("--timed-states", type=int, default=20,
                   help="time the policy and the LQR per step along this many closed loops (default 20)")
    for name in EXTENSIONS:
        mod = _extension(name)
        if mod is not None:
            mod.add_arguments(sub.add_parser(name, help=mod.HELP))
    return p


# Subcommands that live beside the features they drive: module ``nldpc.cli.<name>`` defines
# ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
EXTENSIONS = ("certify", "report", "export", "init")


def _extension(name: str):
    import importlib

    try:
        return importlib.import_module(f"nldpc.cli.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"nldpc.cli.{name}":
            return None
        raise


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``nldpc`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    _threads(args.threads)
    handlers = {"train": _cmd_train, "evaluate": _cmd_evaluate, "run": _cmd_run}
    from .distributed import COMMANDS, launched

    try:
        if args.command not in COMMANDS and launched():
            raise ConfigError(f"nldpc {args.command} runs in one process: torchrun (WORLD_SIZE > 1) is for "
                              f"{' and '.join(COMMANDS)}; start it without torchrun")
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
