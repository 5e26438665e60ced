"""SHA-256 of the weights of the double-integrator and PVTOL configs, shortened (15 joint, 40 ``V`` epochs).

The digest is of the tensors (names in sorted order, dtype, shape and bytes), not of the file, so that
it compares weights across changes of the file layout (e.g. the switch to the ``safetensors`` package).

Run it before and after a change that must not alter results, and compare the two outputs line by line
(one torch thread, CPU)::

    PYTHONPATH=src python benchmarks/bit_identity.py
"""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

import nldpc
from nldpc.run.storage import load_tensors

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def main() -> None:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("double_integrator", "pvtol"):
            cfg = nldpc.load_config(CONFIGS / f"{name}.toml")
            short = {"epochs": 15, **({"lyapunov_epochs": 40} if cfg.training.lyapunov_epochs else {})}
            cfg = replace(cfg, training=replace(cfg.training, **short))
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
