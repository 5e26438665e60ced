"""How training time grows with the state dimension, the horizon and the number of samples.

Three sweeps of :func:`nldpc.train` (one thread, full batch, the training options of the base
config, ``--config``; default ``configs/double_integrator.toml`` or, while that is missing,
``configs/double_integrator_paper.toml``):

* state dimension: random unstable, controllable linear plants with nx = 2, 6, 12, 24 and
  nu = nx / 2 (nu = 1 for nx = 2), N = 10, 1000 samples;
* horizon: the double integrator with N = 1, 10, 30, 1000 samples;
* samples: the double integrator with N = 10 and 300 to 10000 samples.

The rollout length follows the horizon (``rollout_steps = N``), the ``V`` refinement phase is
off and the initial states are not filtered by stabilizability, so that each point measures
the training loop alone. Reported per point: median seconds per epoch (from the second
epoch on), and epochs and seconds to convergence, the first epoch whose dev loss has made
95 % of the decrease it makes within the ``--epochs`` budget. A log-log plot is written
beside the Markdown; a cProfile of one point says where the time goes.

Run::

    .venv/bin/python benchmarks/training_scaling.py --out benchmarks/results/training_scaling.md
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.run.config import with_overrides  # noqa: E402


def random_plant(nx: int, nu: int, *, seed: int, radius: float = 1.1) -> tuple[np.ndarray, np.ndarray]:
    """Random ``A (nx, nx)`` with spectral radius ``radius`` (> 1: unstable) and ``B (nx, nu)``, controllable."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        A = rng.normal(size=(nx, nx))
        A *= radius / np.abs(np.linalg.eigvals(A)).max()
        B = rng.normal(size=(nx, nu)) / np.sqrt(nx)
        ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(nx)])
        if np.linalg.matrix_rank(ctrb) == nx:
            return A, B
    raise RuntimeError("no controllable random plant found")  # pragma: no cover


@dataclass(frozen=True)
class Point:
    """One training run of a sweep."""

    sweep: str
    value: int
    nx: int
    nu: int
    horizon: int
    samples: int
    epochs: int
    epoch_s: float
    epoch_cpu_s: float
    converged_epoch: int
    converged_s: float
    total_s: float


def point_config(base: nldpc.ExperimentConfig, *, nx: int, nu: int, horizon: int, samples: int, epochs: int,
                 seed: int) -> nldpc.ExperimentConfig:
    plant = {"type": "linear"}
    if nx != 2:
        A, B = random_plant(nx, nu, seed=seed)
        plant.update(A=A.tolist(), B=B.tolist())
    else:
        plant.update(A=[list(r) for r in base.plant.A], B=[list(r) for r in base.plant.B])
    return with_overrides(
        base, plant=plant, objective={"horizon": horizon},
        initial_states={"n_train": samples, "n_dev": min(samples, 1000), "n_test": 1, "stabilizable_only": False},
        training={"epochs": epochs, "rollout_steps": horizon, "lyapunov_epochs": 0, "batch_size": 0,
                  "checkpoint_every": epochs},
    )


def train_point(cfg: nldpc.ExperimentConfig):
    torch.manual_seed(cfg.seed)
    problem = nldpc.build_problem(cfg)
    policy, lyapunov = nldpc.build_policy(cfg, problem), nldpc.build_lyapunov(cfg, problem)
    splits = nldpc.make_splits(cfg, problem)
    t = cfg.training
    c0 = time.process_time()
    res = nldpc.train(problem, policy, lyapunov, splits.train, splits.dev, epochs=t.epochs, lr=t.lr,
                      weight_decay=t.weight_decay, rollout=t.rollout, rollout_steps=t.rollout_steps,
                      lr_schedule=t.lr_schedule, grad_clip=t.grad_clip or None, seed=cfg.seed, progress=False)
    return res, time.process_time() - c0


def measure(base, sweep: str, value: int, *, nx: int, nu: int, horizon: int, samples: int, epochs: int) -> Point:
    cfg = point_config(base, nx=nx, nu=nu, horizon=horizon, samples=samples, epochs=epochs, seed=nx)
    res, cpu = train_point(cfg)
    secs = np.array([h.seconds for h in res.history])
    dev = np.array([h.dev["total"] for h in res.history])
    lo = dev.min()
    done = np.flatnonzero(dev - lo <= 0.05 * max(dev[0] - lo, 0.0))
    e = int(done[0]) + 1 if done.size else len(dev)
    return Point(sweep, value, nx, nu, horizon, samples, len(secs), float(np.median(secs[1:] if len(secs) > 1
                 else secs)), cpu / len(secs), e, float(secs[:e].sum()), float(secs.sum()))


def profile(base, *, horizon: int, samples: int, epochs: int) -> str:
    """Where the time of :func:`nldpc.train` goes (cProfile cumulative times of its parts)."""
    cfg = point_config(base, nx=2, nu=1, horizon=horizon, samples=samples, epochs=epochs, seed=0)
    prof = cProfile.Profile()
    prof.enable()
    train_point(cfg)
    prof.disable()
    st = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    parts = {"train (whole loop)": ("training/loop.py", "train"),
             "loss forward, all (train + dev)": ("training/loss.py", "nldpc_loss"),
             "- of which dev loss (no grad)": ("training/loop.py", "dev_loss"),
             "- of which closed-loop rollout": ("rollout.py", "closed_loop"),
             "- of which open-loop rollout": ("rollout.py", "open_loop"),
             "- of which V (ICNN) forward": ("nn/lyapunov.py", "forward"),
             "- of which policy forward (also inside the rollout)": ("nn/policy.py", "forward"),
             "backward": ("_tensor.py", "backward"), "optimizer step": ("optimizer.py", "wrapper"),
             "weight copies (_state)": ("training/loop.py", "_state"), "finite checks": ("training/loop.py", "_finite")}
    found = {}
    for (fname, _, func), (_, _, _, cum, _) in st.items():
        for label, (f, fn) in parts.items():
            if fname.endswith(f) and func == fn:
                found[label] = max(found.get(label, 0.0), cum)
    total = found.get("train (whole loop)", float("nan"))
    rows = [(k, f"{found[k]:.3f}", f"{100 * found[k] / total:.1f}%") for k in parts if k in found]
    return (f"Profile (cProfile, cumulative seconds) of {epochs} epochs of the double integrator, N = {horizon}, "
            f"{samples} samples, rollout `{cfg.training.rollout}`. Times are cumulative and nest (the loss "
            f"holds the rollout, the rollout the policy), so the shares do not add up to 100 %:\n\n"
            + _bench.table(("part", "seconds", "share of the loop"), rows))


def plot(points: list[Point], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        return False
    sweeps = [("nx", "state dimension nx"), ("N", "horizon N"), ("m", "samples m")]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (key, label) in zip(axes, sweeps, strict=True):
        pts = [p for p in points if p.sweep == key]
        if not pts:
            continue
        x = np.array([p.value for p in pts], float)
        y = np.array([p.epoch_s for p in pts])
        ax.loglog(x, y, "o-", label="wall s / epoch (median)")
        ax.loglog(x, [p.epoch_cpu_s for p in pts], "s-", label="CPU s / epoch (mean)")
        ax.loglog(x, y[0] * x / x[0], "k--", lw=0.8, label="linear from the first point")
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("s / epoch")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("nldpc training time per epoch (one thread, full batch)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="base config (training options)")
    p.add_argument("--epochs", type=int, default=60, help="epoch budget of every point")
    p.add_argument("--dims", default="2,6,12,24")
    p.add_argument("--horizons", default="1,10,30")
    p.add_argument("--samples", default="300,1000,3000,10000")
    p.add_argument("--tiny", action="store_true", help="3 epochs, small sweeps (smoke test)")
    p.add_argument("--out", default=None, help="also write the Markdown here (and the plot beside it)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.tiny:
        args.epochs, args.dims, args.horizons, args.samples = 3, "2,4", "1,3", "50,100"
    rec = _bench.ROOT / "configs" / "double_integrator.toml"
    path = Path(args.config) if args.config else (rec if rec.is_file() else _bench.ROOT / "configs" /
                                                 "double_integrator_paper.toml")
    base = nldpc.load_config(path)
    torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))])  # one-time set-up of torch's optimizers
    m0, n0 = (1000, 10) if not args.tiny else (50, 3)
    points: list[Point] = []
    for nx in (int(v) for v in args.dims.split(",")):
        points.append(measure(base, "nx", nx, nx=nx, nu=max(1, nx // 2), horizon=n0, samples=m0, epochs=args.epochs))
    for N in (int(v) for v in args.horizons.split(",")):
        points.append(measure(base, "N", N, nx=2, nu=1, horizon=N, samples=m0, epochs=args.epochs))
    for m in (int(v) for v in args.samples.split(",")):
        points.append(measure(base, "m", m, nx=2, nu=1, horizon=n0, samples=m, epochs=args.epochs))
    rel = path.relative_to(_bench.ROOT) if path.is_relative_to(_bench.ROOT) else path
    notes = (f"Base config `{rel}` (rollout `{base.training.rollout}`, policy {base.policy.layers}x"
             f"{base.policy.width}, V {base.lyapunov.type} {base.lyapunov.layers}x{base.lyapunov.width}); "
             f"{args.epochs} epochs per point, rollout length = N, dev set min(m, 1000) states, one thread.")
    text = _bench.header("Training time: scaling with nx, N and samples", argv, notes=notes)
    rows = []
    for key in ("nx", "N", "m"):
        pts = [q for q in points if q.sweep == key]
        for q in pts:
            growth = (q.epoch_s / pts[0].epoch_s) / (q.value / pts[0].value)
            cgrowth = (q.epoch_cpu_s / pts[0].epoch_cpu_s) / (q.value / pts[0].value)
            rows.append((key, q.value, q.nx, q.nu, q.horizon, q.samples, f"{q.epoch_s * 1e3:.1f}",
                         f"{growth:.2f}", f"{q.epoch_cpu_s * 1e3:.1f}", f"{cgrowth:.2f}", q.converged_epoch,
                         f"{q.converged_s:.2f}", f"{q.total_s:.2f}"))
    text += "\n" + _bench.table(("sweep", "value", "nx", "nu", "N", "samples", "wall ms / epoch (median)",
                                 "growth / linear", "CPU ms / epoch (mean)", "CPU growth / linear",
                                 "epochs to conv.", "wall s to conv.", f"wall s for {args.epochs} epochs"), rows)
    text += ("\n`growth / linear` = (time per epoch / that of the sweep's first point) / (value / first value): "
             "at most 1 means the time grows at most linearly. CPU time (`time.process_time` of the whole "
             "`nldpc.train` call, over the epochs) is less disturbed by other load than wall time.\n")
    if args.out:
        png = Path(args.out).with_suffix(".png")
        if plot(points, png):
            text += f"\n![time per epoch]({png.name})\n"
    text += "\n" + profile(base, horizon=n0, samples=m0, epochs=max(3, args.epochs // 4))
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
