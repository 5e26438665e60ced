"""Helpers shared by the benchmark scripts: machine and version lines, timing, Markdown output.

Not part of the library; each benchmark script imports it from its own folder.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"

SHARED_NOTE = "The machine was shared with other work while this ran (2 cores); one thread per process."


def machine() -> str:
    """CPU model, cores available to this process, OS."""
    cpu = "unknown CPU"
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{platform.machine()} {cpu}, {n} core(s) available, {platform.platform()}"


def versions(*extra: str) -> str:
    """Versions of Python, nldpc, torch, numpy and the named distributions that are installed."""
    parts = [f"Python {platform.python_version()}"]
    for dist in ("nldpc", "torch", "numpy", *extra):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            parts.append(f"{dist} {importlib.metadata.version(dist)}")
    return ", ".join(parts)


def code_version() -> str:
    """``git`` commit of the repository and whether the work tree had uncommitted changes."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "not a git checkout"
    return f"commit {head}" + (" with uncommitted changes" if dirty else "")


#: The code the script runs: the tree when it started (its modules are imported then), not when it writes.
STARTED = code_version()


def speed_probe(repeats: int = 30) -> float:
    """Milliseconds of a fixed training-like workload on one thread (fastest of ``repeats``): lower is faster.

    A closed loop of the double integrator under a 2 x 20 ReLU policy, 25 steps from 1000 fixed
    states, forward and backward, in float32 -- the small-batch dispatch and autograd work that the
    training times measure. The same code and the same machine type gave seconds that differed by
    a third to a half from hour to hour (``benchmarks/RESULTS.md``); a header records this probe when
    the script started and when it wrote, so that times taken at different hours can be compared.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        A = torch.tensor([[1.0, 0.1], [0.0, 1.0]])
        B = torch.tensor([[0.005], [0.1]])
        W1, W2 = torch.randn(20, 2, generator=gen), torch.randn(20, 20, generator=gen)
        W3 = (0.1 * torch.randn(1, 20, generator=gen)).requires_grad_(True)
        x0 = torch.rand(1000, 2, generator=gen) * 8 - 4
        times = []
        for _ in range(int(repeats) + 5):  # the first five warm up (allocator, kernels), not counted
            t0 = time.perf_counter()
            x, cost = x0, 0.0
            for _ in range(25):
                u = torch.relu(torch.relu(x @ W1.T) @ W2.T) @ W3.T - 0.5 * x[:, 1:]
                x = x @ A.T + u.clamp(-1.0, 1.0) @ B.T
                cost = cost + (x * x).sum()
            cost.backward()
            W3.grad = None
            times.append(time.perf_counter() - t0)
        # The fastest: the machine's own speed, not the share other processes left this one.
        return float(np.min(times[5:]) * 1e3)
    finally:
        torch.set_num_threads(threads)


#: The probe when the script started (imported): with the one in :func:`header`, the machine's speed around the run.
PROBE_START = speed_probe()


def command(argv: Sequence[str] | None = None) -> str:
    """The command line that is running, relative to the repository root where possible."""
    exe = Path(sys.executable)
    with contextlib.suppress(ValueError):
        exe = exe.relative_to(ROOT)
    script = Path(sys.argv[0]).resolve()
    with contextlib.suppress(ValueError):
        script = script.relative_to(ROOT)
    args = list(sys.argv[1:] if argv is None else argv)
    return " ".join(shlex.quote(str(a)) for a in (exe, script, *args))


def header(title: str, argv: Sequence[str] | None, *, extra_versions: Sequence[str] = (), notes: str = "") -> str:
    """Markdown section header: title, command, machine, versions, and the shared-machine note."""
    now = code_version()
    code = STARTED if now == STARTED else f"{STARTED} when it started (the tree was at {now} when it wrote this)"
    lines = [f"## {title}", "", f"Command: `{command(argv)}`", "", f"Machine: {machine()}", "",
             f"Versions: {versions(*extra_versions)}; code: {code}", "",
             f"Date: {time.strftime('%Y-%m-%d %H:%M %Z')}. {SHARED_NOTE}", "",
             f"Speed probe (`_bench.speed_probe`, ms, lower is faster): {PROBE_START:.1f} when it started, "
             f"{speed_probe():.1f} when it wrote this."]
    if notes:
        lines += ["", notes]
    return "\n".join(lines) + "\n"


def write(path: str | Path | None, text: str) -> None:
    """Print ``text``; also write it to ``path`` (folders created) when given."""
    print(text)
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def time_calls(fn: Callable, inputs: Sequence, *, warmup: int = 20) -> np.ndarray:
    """Wall time of each call ``fn(x)`` for ``x`` in ``inputs``, in seconds, after ``warmup`` untimed calls."""
    for x in inputs[:warmup]:
        fn(x)
    out = np.empty(len(inputs))
    clock = time.perf_counter_ns
    for i, x in enumerate(inputs):
        t0 = clock()
        fn(x)
        out[i] = clock() - t0
    return out * 1e-9


def stats(times: np.ndarray) -> tuple[float, float]:
    """Median and 99th percentile of ``times``."""
    t = np.asarray(times, dtype=float)
    return float(np.median(t)), float(np.percentile(t, 99))


def us(seconds: float) -> str:
    """Seconds as microseconds with 3 significant digits."""
    return "n/a" if seconds is None or not np.isfinite(seconds) else f"{seconds * 1e6:.3g}"


def table(header_row: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A Markdown table (``|`` inside cells escaped)."""
    out = ["| " + " | ".join(header_row) + " |", "|" + "---|" * len(header_row)]
    out += ["| " + " | ".join(str(v).replace("|", "\\|") for v in row) + " |" for row in rows]
    return "\n".join(out) + "\n"
