"""SHA-256 of the weights of shipped configs, shortened (15 joint, 40 ``V`` epochs, one small CEGIS round).

The digest is of the tensors (names in sorted order, dtype, shape and bytes), not of the file, so that
it compares weights across changes of the file layout (e.g. the switch to the ``safetensors`` package).

Run it before and after a change that must not alter results, and compare the two outputs line by line
(one torch thread, CPU)::

    PYTHONPATH=src python benchmarks/bit_identity.py [--configs double_integrator pvtol pvtol_certified]

A config with ``[cegis]`` enabled runs one round with small cell budgets (``verify_cells = 20000``,
``refute_cells = 40000``): the round's falsifier, verifier and ``V`` retraining are compared too,
without its hours.
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

import nldpc
from nldpc.run.storage import load_tensors

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["double_integrator", "pvtol"],
                    help="names of configs/*.toml (default: double_integrator pvtol)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            cfg = nldpc.load_config(CONFIGS / f"{name}.toml")
            short = {"epochs": 15, **({"lyapunov_epochs": 40} if cfg.training.lyapunov_epochs else {})}
            cfg = replace(cfg, training=replace(cfg.training, **short))
            if cfg.cegis.enabled:
                cfg = replace(cfg, cegis=replace(cfg.cegis, rounds=1, verify_cells=20000, refute_cells=40000))
            run = nldpc.train_run(cfg, Path(tmp) / name, progress=False)
            tensors, _ = load_tensors(run.run_dir / "model.safetensors")
            h = hashlib.sha256()
            for k in sorted(tensors):
                t = tensors[k].contiguous()
                h.update(f"{k}:{t.dtype}:{tuple(t.shape)}".encode())
                h.update(t.numpy().tobytes())
            digest = h.hexdigest()
            print(name, digest)


if __name__ == "__main__":
    main()
