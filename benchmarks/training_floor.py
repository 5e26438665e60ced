"""How close :func:`nldpc.train` is to the bare eager-PyTorch loop on the paper's setting.

On the paper's double integrator (``configs/double_integrator_paper.toml``: N = 1, 3333 train
and 3333 dev states, 4 x 20 policy, 8 x 40 ICNN, full batch) this times, per epoch and one
thread, best of ``--rounds``:

* ``nldpc.train`` (dev loss and model selection every epoch, finite checks, last-good snapshot);
* the bare loop: loss, backward, AdamW step and the dev loss, nothing else;
* the bare loop without the dev loss.

The difference between the first two is all that the library adds; the bare loop is the floor
for this model in eager PyTorch on this machine. Prints Markdown (and writes it with ``--out``).

Run::

    .venv/bin/python benchmarks/training_floor.py --out benchmarks/results/training_floor.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.run.config import default_config_path, with_overrides  # noqa: E402
from nldpc.training.loop import adamw  # noqa: E402
from nldpc.training.loss import nldpc_loss  # noqa: E402


def _models(cfg):
    torch.manual_seed(0)
    problem = nldpc.build_problem(cfg)
    return problem, nldpc.build_policy(cfg, problem), nldpc.build_lyapunov(cfg, problem)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--tiny", action="store_true", help="3 epochs on 64 states (smoke test)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = nldpc.load_config(default_config_path("double_integrator_paper"))
    if args.tiny:
        cfg = with_overrides(cfg, initial_states={"n_train": 64, "n_dev": 64, "n_test": 8})
        args.epochs, args.rounds = 3, 1
    t = cfg.training
    problem, _, _ = _models(cfg)
    splits = nldpc.make_splits(cfg, problem)
    adamw([torch.nn.Parameter(torch.zeros(1))], lr=1e-3, weight_decay=0.0)  # one-time optimizer set-up, untimed

    def library() -> None:
        problem, pol, V = _models(cfg)
        nldpc.train(problem, pol, V, splits.train, splits.dev, epochs=args.epochs, lr=t.lr,
                    weight_decay=t.weight_decay, rollout=t.rollout, progress=False)

    def bare(dev: bool) -> None:
        problem, pol, V = _models(cfg)
        opt = adamw([*pol.parameters(), *V.parameters()], lr=t.lr, weight_decay=t.weight_decay)
        for _ in range(args.epochs):
            terms, _ = nldpc_loss(problem, pol, V, splits.train, rollout=t.rollout)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()
            if dev:
                with torch.no_grad():
                    nldpc_loss(problem, pol, V, splits.dev, rollout=t.rollout)

    cases = {"nldpc.train": library, "bare loop (loss, backward, step, dev loss)": lambda: bare(True),
             "bare loop without the dev loss": lambda: bare(False)}
    best = {k: float("inf") for k in cases}
    for _ in range(args.rounds):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / args.epochs)
    floor = best["bare loop (loss, backward, step, dev loss)"]
    rows = [(name, f"{1e3 * sec:.2f}", f"{sec / floor:.2f}") for name, sec in best.items()]
    text = _bench.header("Training loop against the bare eager loop (paper's double integrator)", argv,
                         notes=f"{args.epochs} epochs per timing, best of {args.rounds} interleaved rounds, "
                               "one thread; the same states and initial weights for every case.")
    text += "\n" + _bench.table(["loop", "ms per epoch", "relative to the bare loop"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
