"""The main job as library functions: train a config into a run folder, then evaluate it.

The CLI is a thin layer over :func:`train_run` and :func:`evaluate_run`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from .artifacts import TrainedRun, load, model_tensors, save_model, write_json
from .builders import build_lyapunov, build_policy, build_problem, make_splits
from .config import ExperimentConfig
from .evaluation import EvaluationResult, evaluate, uniform_box_states
from .sets import Box
from .storage import save_tensors
from .training import EpochRecord, TrainingDiverged, refine_lyapunov, train

__all__ = ["train_run", "evaluate_run", "reference_costs"]


class _RunLog:
    """Appends one JSON line per epoch and writes checkpoints every ``every`` epochs."""

    def __init__(self, run_dir: Path, every: int, total: int) -> None:
        self.run_dir, self.every, self.total = run_dir, every, total
        self.fh = open(run_dir / "train_log.jsonl", "w", buffering=1)  # noqa: SIM115 - closed in close()

    def __call__(self, record: EpochRecord, state: dict) -> None:
        self.fh.write(json.dumps({"epoch": record.epoch, "train": record.train, "dev": record.dev,
                                  "seconds": record.seconds, "lr": record.lr}) + "\n")
        if record.epoch % self.every == 0 or record.epoch == self.total:
            self.checkpoint(state)

    def checkpoint(self, state: dict) -> None:
        tensors = model_tensors(state["policy"], state["lyapunov"])
        best = state["best"]
        tensors.update({f"best.policy.{k}": v for k, v in best["policy"].items()})
        tensors.update({f"best.lyapunov.{k}": v for k, v in best["lyapunov"].items()})
        meta = {"epoch": str(state["epoch"]), "best_epoch": str(state["best_epoch"]),
                "best_dev_loss": repr(state["best_dev_loss"])}
        save_tensors(self.run_dir / "checkpoint.safetensors", tensors, meta)

    def close(self) -> None:
        self.fh.close()


def train_run(cfg: ExperimentConfig, run_dir: str | Path, *, progress: bool = True) -> TrainedRun:
    """Train the experiment of ``cfg`` into ``run_dir``.

    Everything is built and validated before training starts. On divergence the last
    good weights are saved with ``"status": "diverged"`` in ``model.json`` and
    :class:`~nldpc.training.TrainingDiverged` is re-raised.

    Parameters
    ----------
    cfg : ExperimentConfig
    run_dir : str or Path
        Created if missing.
    progress : bool, keyword-only
        Show the progress line.

    Returns
    -------
    TrainedRun
    """
    run_dir = Path(run_dir)
    torch.manual_seed(cfg.seed)
    problem = build_problem(cfg)
    policy = build_policy(cfg, problem)
    lyapunov = build_lyapunov(cfg, problem)
    splits = make_splits(cfg, problem)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_tensors(run_dir / "splits.safetensors", {"train": splits.train, "dev": splits.dev, "test": splits.test})
    t = cfg.training
    log = _RunLog(run_dir, t.checkpoint_every, t.epochs)
    status, message = "complete", ""
    t0 = time.perf_counter()
    try:
        result = train(
            problem, policy, lyapunov, splits.train, splits.dev,
            epochs=t.epochs, lr=t.lr, weight_decay=t.weight_decay, batch_size=t.batch_size or None,
            rollout=t.rollout, rollout_steps=t.rollout_steps or None, lr_schedule=t.lr_schedule,
            grad_clip=t.grad_clip or None, seed=cfg.seed, device=t.device, progress=progress, on_epoch=log,
        )
        summary = {"best_epoch": result.best_epoch, "best_dev_loss": result.best_dev_loss,
                   "train_seconds": result.seconds}
        if t.lyapunov_epochs:
            ref = refine_lyapunov(problem, policy, lyapunov, splits.train, splits.dev, epochs=t.lyapunov_epochs,
                                  lr=t.lyapunov_lr, steps=t.lyapunov_steps, device=t.device, progress=progress)
            summary.update({"lyapunov_best_epoch": ref.best_epoch, "lyapunov_dev_penalty": ref.best_dev_loss,
                            "lyapunov_seconds": ref.seconds})
            summary["train_seconds"] += ref.seconds
    except TrainingDiverged as exc:
        status, message = "diverged", str(exc)
        summary = {"diverged_epoch": exc.epoch, "diverged_term": exc.term}
    finally:
        log.close()
    policy.cpu().eval()
    lyapunov.cpu().eval()
    problem.plant.cpu()
    summary.update({"status": status, "message": message, "wall_seconds": time.perf_counter() - t0,
                    "threads": torch.get_num_threads()})
    info = save_model(run_dir, cfg, problem, policy, lyapunov, extra={"training": summary})
    run = TrainedRun(cfg, problem, policy, lyapunov, run_dir, info)
    if status == "diverged":
        raise TrainingDiverged(summary["diverged_epoch"], summary["diverged_term"])
    return run


def reference_costs(problem, x0: torch.Tensor, steps: int):
    """Stabilizability and optimal constrained cost of each state by QP, or ``None``.

    ``None`` when the problem is not linear with box constraints, or when the optional
    QP solver is not installed (then stabilizability is unknown).
    """
    try:
        data = problem.linear_box_data()
    except ValueError:
        return None
    from .plants import LinearPlant

    if not isinstance(problem.plant, LinearPlant):
        return None
    try:
        from .baselines import optimal_costs

        return optimal_costs(data["A"], data["B"], x0.double().numpy(), steps=steps,
                             **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})
    except ImportError:
        return None


def evaluate_run(run: TrainedRun | str | Path, *, write: bool = True) -> dict[str, EvaluationResult]:
    """Evaluate a trained run on held-out states uniform in each box of ``evaluation.boxes``.

    The states come from ``evaluation.seed``, independent of the training seed. Where the
    problem is linear with box constraints (and a QP solver is installed) rates are on the
    stabilizable states and the cost is compared with the optimal constrained cost.

    Returns
    -------
    dict of str to EvaluationResult
        Keyed by region, e.g. ``"|x_i| <= 4"``; also written to ``metrics.json``.
    """
    if not isinstance(run, TrainedRun):
        run = load(run)
    ec = run.config.evaluation
    problem = run.problem
    out: dict[str, EvaluationResult] = {}
    for i, b in enumerate(ec.boxes):
        region = f"|x_i| <= {b:g}"
        box = Box.symmetric(b, problem.nx)
        x0 = uniform_box_states(box, ec.count, seed=ec.seed + i)
        ref = reference_costs(problem, x0, ec.steps)
        out[region] = evaluate(
            problem, run.policy, run.lyapunov, x0, steps=ec.steps, reach_tol=ec.reach_tol, ball=ec.ball,
            stabilizable=None if ref is None else ref.feasible,
            optimal_cost=None if ref is None else ref.cost, region=region,
        )
    if write and run.run_dir is not None:
        write_json(run.run_dir / "metrics.json", {
            "evaluation": {k: v.to_dict() for k, v in out.items()},
            "config": {"count": ec.count, "steps": ec.steps, "seed": ec.seed, "boxes": list(ec.boxes)},
            "stabilizable_known": bool(np.all([v.n_stabilizable is not None for v in out.values()])),
        })
    return out
