"""Evaluation of a run folder: closed-loop metrics and the comparison with baselines, on held-out states.

:func:`evaluate_run` writes ``metrics.json`` and :func:`compare_run` ``comparison.json``; both are
stamped with the weights they were made from (``made_from``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..comparison import BASELINES, Comparison, compare, parse_against
from ..evaluation import EvaluationResult, check_device, evaluate, on_device, uniform_box_states
from ..sets import Box
from .folder import TrainedRun, load, made_from, write_json

__all__ = ["evaluate_run", "compare_run", "reference_costs"]


def reference_costs(problem, x0: torch.Tensor, steps: int):
    """Stabilizability and optimal constrained cost of each state by QP, or ``None``.

    ``None`` when the problem is not linear with box constraints, or when the optional
    QP solver is not installed (then stabilizability is unknown).
    """
    try:
        data = problem.linear_box_data()
    except ValueError:
        return None
    from ..plants.base import LinearPlant

    if not isinstance(problem.plant, LinearPlant):
        return None
    try:
        from ..baselines import optimal_costs

        return optimal_costs(data["A"], data["B"], x0.double().numpy(), steps=steps,
                             **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})
    except ImportError:
        return None


def evaluate_run(run: TrainedRun | str | Path, *, write: bool = True,
                 device: str | None = None) -> dict[str, EvaluationResult]:
    """Evaluate a trained run on held-out states uniform in each box of ``evaluation.boxes``.

    The states come from ``evaluation.seed``, independent of the training seed. Where the
    problem is linear with box constraints (and a QP solver is installed) rates are on the
    stabilizable states and the cost is compared with the optimal constrained cost.

    Parameters
    ----------
    run : TrainedRun or path
    write : bool, keyword-only
        Write ``metrics.json``.
    device : str, optional, keyword-only
        Roll out on this torch device (copies of the networks and the plant; e.g. ``"cuda"``).

    Returns
    -------
    dict of str to EvaluationResult
        Keyed by region, e.g. ``"|x_i| <= 4"``; also written to ``metrics.json``.

    Raises
    ------
    ValueError
        If ``device`` does not exist here (e.g. ``"cuda"`` without a GPU).
    """
    if device is not None:
        check_device(device, field="device")
    if not isinstance(run, TrainedRun):
        run = load(run)
    ec = run.config.evaluation
    problem, policy, lyapunov = run.problem, run.policy, run.lyapunov
    if device is not None:
        problem, policy, lyapunov = on_device(problem, policy, lyapunov, device)
    out: dict[str, EvaluationResult] = {}
    for i, b in enumerate(ec.boxes):
        region = f"|x_i| <= {b:g}"
        box = Box.symmetric(b, problem.nx)
        x0 = uniform_box_states(box, ec.count, seed=ec.seed + i)
        ref = reference_costs(run.problem, x0, ec.steps)  # on the CPU: the QP solver reads numpy arrays
        out[region] = evaluate(
            problem, policy, lyapunov, x0, steps=ec.steps, reach_tol=ec.reach_tol, ball=ec.ball,
            stabilizable=None if ref is None else ref.feasible,
            optimal_cost=None if ref is None else ref.cost, region=region,
        )
    if write and run.run_dir is not None:
        write_json(run.run_dir / "metrics.json", {
            "made_from": made_from(run.info),
            "evaluation": {k: v.to_dict() for k, v in out.items()},
            "config": {"count": ec.count, "steps": ec.steps, "seed": ec.seed, "boxes": list(ec.boxes)},
            "stabilizable_known": bool(np.all([v.n_stabilizable is not None for v in out.values()])),
        })
    return out


def compare_run(
    run,
    *,
    against: Sequence[str] = BASELINES,
    mpc_horizon: int = 10,
    mpc_options: dict | None = None,
    timed_states: int = 20,
    write: bool = True,
) -> dict[str, Comparison]:
    """:func:`compare` on the held-out states of :func:`nldpc.evaluate_run`, one set per evaluation box.

    Parameters
    ----------
    run : TrainedRun, str or Path
        A trained run or its folder.
    against, mpc_horizon, mpc_options, timed_states
        As in :func:`nldpc.comparison.compare`.
    write : bool, keyword-only
        Write ``comparison.json`` into the run folder.

    Returns
    -------
    dict of str to Comparison
        Keyed by region, e.g. ``"|x_i| <= 4"``.
    """
    if not isinstance(run, TrainedRun):
        run = load(run)
    ec, problem = run.config.evaluation, run.problem
    out: dict[str, Comparison] = {}
    for i, b in enumerate(ec.boxes):
        region = f"|x_i| <= {b:g}"
        x0 = uniform_box_states(Box.symmetric(b, problem.nx), ec.count, seed=ec.seed + i)
        ref = reference_costs(run.problem, x0, ec.steps)  # on the CPU: the QP solver reads numpy arrays
        out[region] = compare(
            problem, run.policy, run.lyapunov, x0, against=against, steps=ec.steps, reach_tol=ec.reach_tol,
            ball=ec.ball, stabilizable=None if ref is None else ref.feasible,
            optimal_cost=None if ref is None else ref.cost, mpc_horizon=mpc_horizon, mpc_options=mpc_options,
            timed_states=timed_states, region=region,
        )
    if write and run.run_dir is not None:
        write_json(Path(run.run_dir) / "comparison.json", {
            "made_from": made_from(run.info),
            "comparison": {k: v.to_dict() for k, v in out.items()},
            "against": list(parse_against(against)), "mpc_horizon": int(mpc_horizon),
            "timed_states": int(timed_states), "threads": torch.get_num_threads(),
            "config": {"count": ec.count, "steps": ec.steps, "seed": ec.seed, "boxes": list(ec.boxes)},
        })
    return out
