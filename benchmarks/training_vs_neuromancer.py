"""Training against NeuroMANCER 1.5.6 on the paper's double integrator, in one run, one thread each.

Per round, back to back on the same machine and the same training and dev states:

1. NeuroMANCER 1.5.6 (``benchmarks/neuromancer_di.py`` in its own virtual environment, which
   this script creates on first use under ``.bench-venvs/neuromancer``) with the paper's settings;
2. ``nldpc train`` on ``configs/double_integrator_paper.toml`` (the same settings);
3. ``nldpc train`` on the recommended ``configs/double_integrator.toml`` (or ``--recommended``).

Import times are measured apart from training (NeuroMANCER's is reported separately); training
time is ``Trainer.train()`` for NeuroMANCER and the training loops of :func:`nldpc.train_run`
(``train_seconds`` in ``model.json``: joint training plus the optional ``V`` refinement) for
ours; both include the per-epoch dev evaluation and model selection. Wall and CPU time
(``time.process_time``, less disturbed by other load on a shared machine) are both reported,
the best of ``--rounds`` beside every round.

All trained policies are then scored with nldpc's metrics on the same held-out states (uniform
in ``|x_i| <= 4`` and ``|x_i| <= 2``, the evaluation section of the paper config), against
the optimal constrained cost; NeuroMANCER's policy is copied into an :class:`nldpc.MLPPolicy`
(checked against its own outputs) and its ``V`` is evaluated in its own venv along the same
closed loops. Prints Markdown (and writes it with ``--out``).

Run::

    .venv/bin/python benchmarks/training_vs_neuromancer.py --out benchmarks/results/training_vs_neuromancer.md
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.run.config import config_to_toml, with_overrides  # noqa: E402
from nldpc.run.evaluate import reference_costs  # noqa: E402

NEUROMANCER = "neuromancer==1.5.6"
VENV = _bench.ROOT / ".bench-venvs" / "neuromancer"
NM_SCRIPT = Path(__file__).resolve().parent / "neuromancer_di.py"
OURS_SCRIPT = Path(__file__).resolve().parent / "_nldpc_train.py"
PAPER = _bench.ROOT / "configs" / "double_integrator_paper.toml"
RECOMMENDED = _bench.ROOT / "configs" / "double_integrator.toml"


# --------------------------------------------------------------------------- the NeuroMANCER venv


def ensure_venv(venv: Path, *, install: bool = True) -> tuple[Path, float | None]:
    """Python of a venv with NeuroMANCER 1.5.6 and wandb, created if missing.

    torch is pinned to the version of this interpreter's torch (``-c`` a constraints file), so
    pip reuses the local build and downloads no other torch.

    Returns
    -------
    python : Path
    install_seconds : float or None
        ``None`` when the venv was already there.
    """
    py = venv / "bin" / "python"
    probe = [str(py), "-c", "import importlib.metadata as m; print(m.version('neuromancer'))"]
    if py.is_file() and subprocess.run(probe, capture_output=True, text=True).stdout.strip() == "1.5.6":
        return py, None
    if not install:
        raise SystemExit(f"no NeuroMANCER venv at {venv}; run without --no-install to create it")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as fh:
        fh.write(f"torch=={torch.__version__.split('+')[0]}\n")
    try:
        subprocess.run([str(py), "-m", "pip", "install", "-q", "-c", fh.name, NEUROMANCER, "wandb"], check=True)
    finally:
        os.unlink(fh.name)
    return py, time.perf_counter() - t0


def neuromancer_version(py: Path) -> str:
    code = ("import importlib.metadata as m; print(', '.join(f'{d} {m.version(d)}' for d in "
            "('neuromancer', 'torch', 'lightning', 'wandb', 'numpy')))")
    return subprocess.run([str(py), "-c", code], capture_output=True, text=True, check=True).stdout.strip()


def _env(threads: int) -> dict:
    """The environment of a timed subprocess: ``threads`` for torch's OpenMP and BLAS pools."""
    return {**os.environ, **{v: str(threads) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}


def run_neuromancer(py: Path, data: Path, out: Path, *, epochs: int, steps: int, threads: int = 1) -> dict:
    """Train NeuroMANCER in its venv; the timings and arrays it wrote."""
    subprocess.run([str(py), str(NM_SCRIPT), "--data", str(data), "--out", str(out), "--epochs", str(epochs),
                    "--threads", str(threads), "--steps", str(steps)], check=True, stdout=subprocess.DEVNULL,
                   env=_env(threads))
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


# --------------------------------------------------------------------------- our side


def run_ours(config: Path, run_dir: Path, *, threads: int = 1) -> dict:
    """:func:`nldpc.train_run` of ``config`` in a fresh process (``_nldpc_train.py``): its times."""
    out = subprocess.run([sys.executable, str(OURS_SCRIPT), str(config), str(run_dir), str(threads)], check=True,
                         capture_output=True, text=True, env=_env(threads)).stdout
    return json.loads(out.strip().splitlines()[-1])


# --------------------------------------------------------------------------- scoring


@dataclasses.dataclass(frozen=True)
class HeldOut:
    """Held-out states by region, with stabilizability and optimal costs from the QP baseline."""

    problem: nldpc.ControlProblem
    x0: dict[str, torch.Tensor]
    feasible: dict[str, np.ndarray]
    cost: dict[str, np.ndarray]
    steps: int
    reach_tol: float
    ball: float


def held_out(cfg: nldpc.ExperimentConfig) -> HeldOut:
    """The states of :func:`nldpc.evaluate_run` for ``cfg`` (one set per evaluation box)."""
    problem, ec = nldpc.build_problem(cfg), cfg.evaluation
    x0, feas, cost = {}, {}, {}
    for i, b in enumerate(ec.boxes):
        region = f"|x_i| <= {b:g}"
        x0[region] = nldpc.uniform_box_states(nldpc.Box.symmetric(b, problem.nx), ec.count, seed=ec.seed + i)
        ref = reference_costs(problem, x0[region], ec.steps)
        feas[region], cost[region] = ref.feasible, ref.cost
    return HeldOut(problem, x0, feas, cost, ec.steps, ec.reach_tol, ec.ball)


def score(h: HeldOut, policy: torch.nn.Module, lyapunov: torch.nn.Module, *,
          reach_tol: float | None = None) -> dict[str, nldpc.EvaluationResult]:
    """:func:`nldpc.evaluate` on every region (``reach_tol`` defaults to the config's)."""
    tol = h.reach_tol if reach_tol is None else reach_tol
    return {r: nldpc.evaluate(h.problem, policy, lyapunov, x, steps=h.steps, reach_tol=tol, ball=h.ball,
                              stabilizable=h.feasible[r], optimal_cost=h.cost[r], region=r) for r, x in h.x0.items()}


def loose_reach(h: HeldOut, policy: torch.nn.Module) -> dict[str, float]:
    """Reach rate with ``||x_T|| < 0.1`` (the tolerance of the design notes' NeuroMANCER figures)."""
    return {r: e.reach_rate for r, e in score(h, policy, nldpc.QuadraticLyapunov(h.problem.nx), reach_tol=0.1).items()}


class _LayerByLayerPolicy(nldpc.MLPPolicy):
    """Evaluated layer by layer as NeuroMANCER does (not fused): the same rounding, which its closed
    loops (unstable plant, no saturation) amplify over 50 steps beyond the check below otherwise."""

    def network(self, z: torch.Tensor, *, rows: int | None = None) -> torch.Tensor:
        return self.net(z)[:, :rows]


def neuromancer_policy(arrays: dict) -> nldpc.MLPPolicy:
    """NeuroMANCER's 4 x 20 relu policy (N = 1, no saturation) as an MLPPolicy, checked on its own outputs."""
    n_layers = sum(1 for k in arrays if k.startswith("W"))
    nx, width, nu = arrays["W0"].shape[1], arrays["W0"].shape[0], arrays[f"W{n_layers - 1}"].shape[0]
    pol = _LayerByLayerPolicy(nx, nu, 1, layers=n_layers - 1, width=width, activation_name="relu")
    lins = [m for m in pol.net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for i, lin in enumerate(lins):
            lin.weight.copy_(torch.as_tensor(arrays[f"W{i}"]))
            lin.bias.copy_(torch.as_tensor(arrays[f"b{i}"]))
        got = pol.first_action(torch.as_tensor(arrays["x_check"], dtype=torch.float32)).double().numpy()
    err = float(np.abs(got - arrays["u_check"]).max())
    if err > 1e-4:
        raise RuntimeError(f"the copy of NeuroMANCER's policy disagrees with it by {err:g}")
    return pol.eval()


def score_neuromancer(h: HeldOut, arrays: dict) -> dict[str, nldpc.EvaluationResult]:
    """Our metrics for NeuroMANCER's policy; the decrease rate from NeuroMANCER's own V along the closed loop."""
    policy = neuromancer_policy(arrays)
    out = score(h, policy, nldpc.QuadraticLyapunov(h.problem.nx))
    X, V, start = arrays["x_cl"], arrays["V_cl"], 0
    for region, x0 in h.x0.items():
        m = x0.shape[0]
        x, v, mask = X[start:start + m], V[start:start + m], h.feasible[region]
        start += m
        with torch.no_grad():
            ours = nldpc.closed_loop(h.problem.plant, policy, x0, h.steps).x.double().numpy()
        if not np.allclose(ours, x, rtol=1e-4, atol=1e-3):
            raise RuntimeError(f"NeuroMANCER's closed loop differs from nldpc's rollout of its policy "
                               f"by up to {np.abs(ours - x).max():g}")
        outside = np.linalg.norm(x[:, :-1], axis=-1) >= h.ball
        ok = ((v[:, 1:] < v[:, :-1]) | ~outside).all(1)
        out[region] = dataclasses.replace(out[region], decrease_rate=float(ok[mask].mean()) if mask.any() else np.nan)
    return out


def floors(res: dict[str, nldpc.EvaluationResult]) -> tuple[bool, str]:
    """The core issue's quality floors on ``|x_i| <= 4`` (stabilizable states) and ``|x_i| <= 2``."""
    big, small = res.get("|x_i| <= 4"), res.get("|x_i| <= 2")
    if big is None or small is None:
        return False, "regions |x_i| <= 4 and <= 2 needed"
    checks = {"reach >= 99.5%": big.reach_rate >= 0.995,
              "no violations": big.input_violations == 0 and big.state_violations == 0,
              "V-decr >= 99%": big.decrease_rate >= 0.99, "cost <= 1.10x": big.cost_ratio <= 1.10,
              "|x|<=2 reach 100%": small.reach_rate == 1.0}
    failed = [k for k, ok in checks.items() if not ok]
    return not failed, "all met" if not failed else "fails: " + ", ".join(failed)


# --------------------------------------------------------------------------- main


def _write_config(cfg: nldpc.ExperimentConfig, path: Path) -> Path:
    path.write_text(config_to_toml(cfg))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions (best reported)")
    p.add_argument("--recommended", default=None, help=f"our recommended config (default {RECOMMENDED.name})")
    p.add_argument("--nm-long-epochs", type=int, default=0,
                   help="also train NeuroMANCER once for this many epochs (e.g. 3000: time to its best quality)")
    p.add_argument("--venv", default=str(VENV), help="NeuroMANCER's virtual environment")
    p.add_argument("--no-install", action="store_true", help="fail instead of creating the venv")
    p.add_argument("--skip-neuromancer", action="store_true", help="our side only")
    p.add_argument("--threads", type=int, default=1, help="torch threads of both trainers (default 1)")
    p.add_argument("--paper-only", action="store_true", help="leave out our recommended config")
    p.add_argument("--tiny", action="store_true", help="2 epochs on 64 states, 20 held-out states (smoke test)")
    p.add_argument("--out", default=None, help="also write the Markdown here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    paper = nldpc.load_config(PAPER)
    rec_path = Path(args.recommended) if args.recommended else RECOMMENDED
    configs = {"nldpc, paper config": (paper, PAPER)}
    if rec_path.is_file() and not args.paper_only:
        configs["nldpc, recommended config"] = (nldpc.load_config(rec_path), rec_path)
    if args.tiny:
        args.rounds, args.nm_long_epochs = 1, 0
        tiny = {"training": {"epochs": 2, "lyapunov_epochs": min(2, paper.training.lyapunov_epochs)},
                "initial_states": {"n_train": 64, "n_dev": 32, "n_test": 32},
                "evaluation": {"count": 20}}
        paper = with_overrides(paper, **tiny)
        configs = {k: (with_overrides(c, **{**tiny, "training": {**tiny["training"], "lyapunov_epochs": min(
            2, c.training.lyapunov_epochs)}}), path) for k, (c, path) in configs.items()}
    h = held_out(paper)
    splits = nldpc.make_splits(paper, h.problem)
    nm_py, install_s, nm_versions = None, None, "not run"
    if not args.skip_neuromancer:
        nm_py, install_s = ensure_venv(Path(args.venv), install=not args.no_install)
        nm_versions = neuromancer_version(nm_py)
    epochs = paper.training.epochs
    times: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    refine: dict[str, list[float]] = {}
    imports: dict[str, list[float]] = {}
    results: dict[str, dict] = {}
    loose: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp_p = Path(tmp)
        data = tmp_p / "data.npz"
        x_eval = torch.cat(list(h.x0.values())).double().numpy()
        np.savez(data, x_train=splits.train.double().numpy(), x_dev=splits.dev.double().numpy(), x_eval=x_eval)
        cfg_files = {k: _write_config(c, tmp_p / f"cfg{i}.toml") for i, (k, (c, _)) in enumerate(configs.items())}
        for r in range(args.rounds):
            if nm_py is not None:
                nm = run_neuromancer(nm_py, data, tmp_p / f"nm{r}.npz", epochs=epochs, steps=h.steps,
                                     threads=args.threads)
                key = f"NeuroMANCER {epochs} epochs"
                times.setdefault(key, []).append(float(nm["train_s"]))
                cpu.setdefault(key, []).append(float(nm["train_cpu_s"]))
                imports.setdefault("torch + neuromancer", []).append(
                    float(nm["import_neuromancer_s"] + nm["import_torch_s"]))
                imports.setdefault("neuromancer alone (torch already imported)", []).append(
                    float(nm["import_neuromancer_s"]))
                if key not in results:
                    results[key] = score_neuromancer(h, nm)
                    loose[key] = loose_reach(h, neuromancer_policy(nm))
            for k, path in cfg_files.items():
                run_dir = tmp_p / f"run_{r}_{len(times)}"
                ours = run_ours(path, run_dir, threads=args.threads)
                times.setdefault(k, []).append(ours["train_s"])
                cpu.setdefault(k, []).append(ours["train_cpu_s"])
                refine.setdefault(k, []).append(ours["refine_s"])
                imports.setdefault("torch + nldpc", []).append(ours["import_s"])
                if k not in results:
                    run = nldpc.load(run_dir)
                    results[k] = score(h, run.policy, run.lyapunov)
                    loose[k] = loose_reach(h, run.policy)
        if nm_py is not None and args.nm_long_epochs:
            nm = run_neuromancer(nm_py, data, tmp_p / "nm_long.npz", epochs=args.nm_long_epochs, steps=h.steps,
                                 threads=args.threads)
            key = f"NeuroMANCER {args.nm_long_epochs} epochs"
            times[key] = [float(nm["train_s"])]
            cpu[key] = [float(nm["train_cpu_s"])]
            results[key] = score_neuromancer(h, nm)
            loose[key] = loose_reach(h, neuromancer_policy(nm))
    text = report(argv, args, configs, rec_path, times, cpu, imports, results, loose, install_s, nm_versions,
                  splits)
    refined = {k: v for k, v in refine.items() if any(v)}
    if refined:
        text += ("\nOf our wall times, the `V` refinement phase (`training.lyapunov_epochs`) took: "
                 + "; ".join(f"{k}: {', '.join(f'{t:.2f}' for t in v)} s" for k, v in refined.items()) + ".\n")
    _bench.write(args.out, text)
    return 0


def report(argv, args, configs, rec_path, times, cpu, imports, results, loose, install_s, nm_versions,
           splits) -> str:
    nm_key = next((k for k in times if k.startswith("NeuroMANCER")), None)
    nm_best = min(times[nm_key]) if nm_key else None
    nm_cpu = min(cpu[nm_key]) if nm_key else None
    sources = {"nldpc, paper config": "configs/double_integrator_paper.toml",
               "nldpc, recommended config": str(rec_path.relative_to(_bench.ROOT)) if rec_path.is_relative_to(
                   _bench.ROOT) else str(rec_path)}
    notes = (f"NeuroMANCER side: {nm_versions} (own venv"
             + (f", created by this run in {install_s:.0f} s" if install_s else "") + "). "
             f"Training states: {splits.train.shape[0]} train / {splits.dev.shape[0]} dev from the paper config "
             f"(N(0, 3^2), seed {configs['nldpc, paper config'][0].seed}), the same for both libraries. "
             f"{args.rounds} round(s), interleaved; torch.set_num_threads({args.threads}) and "
             f"OMP_NUM_THREADS={args.threads} on both sides.")
    text = _bench.header("Training against NeuroMANCER 1.5.6 (paper's double integrator)", argv,
                         notes=notes)
    rows = []
    for k, ts in times.items():
        cfg = configs[k][0] if k in configs else None
        ep = cfg.training.epochs if cfg else int(k.split()[1])
        speed = f"{nm_best / min(ts):.2f}x" if nm_best else "n/a"
        cspeed = f"{nm_cpu / min(cpu[k]):.2f}x" if nm_cpu else "n/a"
        src = f"`{sources[k]}`" if k in sources else "`benchmarks/neuromancer_di.py`"
        rows.append((k, src, ep, f"{min(ts):.2f}", ", ".join(f"{t:.2f}" for t in ts), speed,
                     f"{min(cpu[k]):.2f}", ", ".join(f"{t:.2f}" for t in cpu[k]), cspeed))
    text += "\n" + _bench.table(("trainer", "setting", "epochs", "wall s (best)", "wall, all rounds",
                                 f"wall speed-up vs {nm_key or 'NeuroMANCER'}", "CPU s (best)", "CPU, all rounds",
                                 "CPU speed-up"), rows)
    text += "\n" + _bench.table(("import", "seconds (best)", "all rounds"),
                                [(k, f"{min(v):.2f}", ", ".join(f"{t:.2f}" for t in v)) for k, v in imports.items()])
    qrows = []
    for k, res in results.items():
        ok, why = floors(res)
        for region, e in res.items():
            qrows.append((k, region, f"{e.n_stabilizable}/{e.n_states}", f"{100 * e.reach_rate:.1f}%",
                          f"{100 * loose[k][region]:.1f}%",
                          e.input_violations, e.state_violations, f"{100 * e.decrease_rate:.1f}%",
                          f"{e.cost_ratio:.3f}", why if region == "|x_i| <= 4" else ""))
    text += ("\nQuality with nldpc's metrics on the same held-out states (rates and violations on the "
             "stabilizable states, 50 steps, reach = ||x_50|| < 0.01, cost ratio = mean closed-loop cost / mean "
             "optimal constrained cost):\n\n")
    text += _bench.table(("trainer", "region", "stabilizable", "reach", "reach (< 0.1)", "u-viol", "x-viol",
                          "V-decr", "cost ratio", "quality floors"), qrows)
    return text


if __name__ == "__main__":
    sys.exit(main())
