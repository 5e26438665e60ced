"""Evaluation of a run folder: closed-loop metrics and the comparison with baselines, on held-out states.

:func:`evaluate_run` writes ``metrics.json`` and :func:`compare_run` ``comparison.json``; both are
stamped with the weights they were made from (``made_from``). The held-out states come from the
regions of ``evaluation.regions`` (cubes, per-state bounds or files of states, see
:mod:`nldpc.run.regions`), or from regions given to the call instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..comparison import BASELINES, Comparison, compare, parse_against
from ..evaluation import EvaluationResult, check_device, evaluate, on_device
from .config import ConfigError, _check_region
from .folder import TrainedRun, load, made_from, write_json
from .regions import evaluation_regions, file_sha256, region_label, region_states

__all__ = ["evaluate_run", "compare_run", "reference_costs", "held_out_states"]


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


def held_out_states(run: TrainedRun, regions: Sequence | None = None, *,
                    where: str = "regions") -> list[tuple[str, torch.Tensor]]:
    """``(label, x0)`` of each evaluation region: ``regions`` if given (named ``where`` in errors),
    else the config's.

    The ``i``-th region drawn from bounds uses the seed ``evaluation.seed + i`` (independent of
    training); a file of states gives its states as they are.

    Raises
    ------
    ConfigError
        If a region is malformed, does not match the plant's dimension, or its file is bad.
    """
    ec = run.config.evaluation
    if regions is None:
        where = "evaluation.regions" if ec.regions is not None else "evaluation.boxes"
    specs = tuple(regions) if regions is not None else evaluation_regions(ec)
    if not specs:
        raise ConfigError(f"{where}: no region to evaluate on")
    out: list[tuple[str, torch.Tensor]] = []
    for i, spec in enumerate(specs):
        at = f"{where}[{i}]"
        if regions is not None:
            spec = _check_region(spec, at, allow_file=True)
        x0 = region_states(spec, run.problem.nx, count=ec.count, seed=ec.seed + i, where=at)
        label = region_label(spec)
        if label in dict(out):
            label = f"{label} #{i}"
        out.append((label, x0))
    return out


def _region_records(specs: Sequence) -> list:
    """The regions as written into ``metrics.json``: files with their SHA-256."""
    return [{**s, "sha256": file_sha256(s["file"])} if isinstance(s, dict) and "file" in s else s for s in specs]


def evaluate_run(run: TrainedRun | str | Path, *, regions: Sequence | None = None,
                 write: bool = True, device: str | None = None) -> dict[str, EvaluationResult]:
    """Evaluate a trained run on held-out states of each region of ``evaluation.regions``.

    The states are drawn from ``evaluation.seed``, independent of the training seed, or read
    from a file (:mod:`nldpc.run.regions`). Where the problem is linear with box constraints
    (and a QP solver is installed) rates are on the stabilizable states and the cost is
    compared with the optimal constrained cost.

    Parameters
    ----------
    run : TrainedRun, str or Path
    regions : sequence, optional, keyword-only
        Evaluate on these regions instead of the config's: numbers (cubes), tables
        ``{"lower": [...], "upper": [...]}`` or ``{"file": "states.npy"}``.
    write : bool, keyword-only
        Write ``metrics.json`` into the run folder.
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
    for region, x0 in held_out_states(run, regions):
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
            "config": _config_record(ec, regions),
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
    regions: Sequence | None = None,
    write: bool = True,
) -> dict[str, Comparison]:
    """:func:`compare` on the held-out states of :func:`nldpc.evaluate_run`, one set per evaluation region.

    Parameters
    ----------
    run : TrainedRun, str or Path
        A trained run or its folder.
    against, mpc_horizon, mpc_options, timed_states
        As in :func:`nldpc.comparison.compare`.
    regions : sequence, optional, keyword-only
        As in :func:`evaluate_run`.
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
    for region, x0 in held_out_states(run, regions):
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
            "config": _config_record(ec, regions),
        })
    return out


def _config_record(ec, regions: Sequence | None) -> dict:
    """What the held-out states were made from, for the JSON files."""
    rec = {"count": ec.count, "steps": ec.steps, "seed": ec.seed}
    if regions is None and ec.regions is None:
        return {**rec, "boxes": list(ec.boxes)}  # as before for a config of cubes
    return {**rec, "regions": _region_records(evaluation_regions(ec) if regions is None else regions)}
