"""Train one config with :func:`nldpc.train_run` in a fresh process and report its times as JSON.

Used by ``benchmarks/training_vs_neuromancer.py``: ``python _nldpc_train.py CONFIG RUN_DIR [THREADS]``
prints ``{"import_s", "train_s", "train_cpu_s", "refine_s", "wall_s"}`` on its last line. ``train_s`` is
the training loops' wall time as recorded in ``model.json`` (``train_seconds``: joint
training plus the optional ``V`` refinement, whose share is ``refine_s``); ``train_cpu_s`` is the CPU time of the same
loops (``time.process_time`` around :func:`nldpc.train` and :func:`nldpc.refine_lyapunov`),
which other load on a shared machine disturbs much less than wall time (one-time set-up
of the process, such as torch's first optimizer, is paid before either clock starts).
"""

from __future__ import annotations

import json
import sys
import time


def main(argv: list[str]) -> int:
    config, run_dir = argv[:2]
    threads = int(argv[2]) if len(argv) > 2 else 1
    t0 = time.perf_counter()
    import torch

    import nldpc
    import nldpc.run.experiment as experiment

    import_s = time.perf_counter() - t0
    torch.set_num_threads(threads)
    # The first AdamW of a process costs seconds of one-time set-up (NeuroMANCER's side builds
    # its optimizer before its clock starts): pay it here, outside the CPU clock of train().
    from nldpc.training.loop import adamw

    adamw([torch.nn.Parameter(torch.zeros(1))], lr=1e-3, weight_decay=0.0)
    cpu = [0.0]

    def timed(fn):
        def wrapper(*args, **kwargs):
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                cpu[0] += time.process_time() - c0

        return wrapper

    experiment.train = timed(experiment.train)
    experiment.refine_lyapunov = timed(experiment.refine_lyapunov)
    t1 = time.perf_counter()
    run = experiment.train_run(nldpc.load_config(config), run_dir, progress=False)
    info = run.info["training"]
    print(json.dumps({"import_s": import_s, "train_s": info["train_seconds"], "train_cpu_s": cpu[0],
                      "refine_s": info.get("lyapunov_seconds", 0.0),
                      "wall_s": time.perf_counter() - t1, "threads": torch.get_num_threads()}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
