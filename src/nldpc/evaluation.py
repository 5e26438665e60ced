"""Closed-loop evaluation on held-out initial states.

Metrics follow the acceptance criteria of the project: reach rate ``||x_T|| < tol``,
input and state constraint violations, the Lyapunov decrease along every trajectory, and
the closed-loop cost against the optimal constrained cost (where a QP baseline can give it).
Rates are reported on the stabilizable states when those are known.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .problem import ControlProblem
from .rollout import Trajectory, closed_loop
from .sets import Box

__all__ = ["EvaluationResult", "evaluate", "rollout_metrics", "uniform_box_states", "TrajectoryChecks",
           "check_device", "on_device"]

VIOLATION_TOL = 1e-6


@dataclass(frozen=True)
class TrajectoryChecks:
    """Per-trajectory outcomes of a closed-loop rollout, each of shape ``(m,)``."""

    reached: np.ndarray
    state_ok: np.ndarray
    input_ok: np.ndarray
    decrease_ok: np.ndarray
    cost: np.ndarray
    final_norm: np.ndarray


def rollout_metrics(
    problem: ControlProblem,
    lyapunov: torch.nn.Module,
    traj: Trajectory,
    *,
    reach_tol: float = 0.01,
    ball: float = 0.01,
) -> TrajectoryChecks:
    """Check every trajectory of a batch.

    Parameters
    ----------
    problem : ControlProblem
    lyapunov : torch.nn.Module
    traj : Trajectory
        ``x: (m, T+1, nx)``, ``u: (m, T, nu)``.
    reach_tol : float, keyword-only
        ``reached`` means ``||x_T|| < reach_tol``.
    ball : float, keyword-only
        The decrease ``V(x_{k+1}) < V(x_k)`` is required at steps with ``||x_k|| >= ball``.

    Returns
    -------
    TrajectoryChecks
    """
    x, u = traj.x, traj.u
    m, T1, nx = x.shape
    with torch.no_grad():
        V = lyapunov(x.reshape(-1, nx)).reshape(m, T1)
        state_ok = problem.state_set.contains(x[:, 1:], tol=VIOLATION_TOL).all(1)
        input_ok = problem.input_set.contains(u, tol=VIOLATION_TOL).all(1)
        outside = x[:, :-1].norm(dim=-1) >= ball
        decrease_ok = ((V[:, 1:] < V[:, :-1]) | ~outside).all(1)
        cost = problem.stage_cost(x[:, :-1].double(), u.double()).sum(1)
        final = x[:, -1].norm(dim=-1)
    return TrajectoryChecks(
        reached=(final < reach_tol).cpu().numpy(),
        state_ok=state_ok.cpu().numpy(),
        input_ok=input_ok.cpu().numpy(),
        decrease_ok=decrease_ok.cpu().numpy(),
        cost=cost.cpu().numpy(),
        final_norm=final.double().cpu().numpy(),
    )


@dataclass(frozen=True)
class EvaluationResult:
    """Closed-loop metrics on a set of initial states.

    Rates are fractions in [0, 1] over the stabilizable states (all states when
    stabilizability is unknown); ``*_violations`` count trajectories with any violation.
    ``cost_ratio`` is mean closed-loop cost over mean optimal cost on the stabilizable
    states (``nan`` without a QP baseline).
    """

    n_states: int
    n_stabilizable: int | None
    steps: int
    reach_tol: float
    ball: float
    reach_rate: float
    reach_rate_all: float
    input_violations: int
    state_violations: int
    input_violations_all: int
    state_violations_all: int
    decrease_rate: float
    mean_cost: float
    mean_optimal_cost: float
    cost_ratio: float
    median_cost_ratio: float
    region: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov: torch.nn.Module,
    x0: torch.Tensor,
    *,
    steps: int = 50,
    reach_tol: float = 0.01,
    ball: float = 0.01,
    stabilizable: np.ndarray | None = None,
    optimal_cost: np.ndarray | None = None,
    region: str = "",
) -> EvaluationResult:
    """Roll out the closed loop from ``x0`` and compute the metrics.

    Parameters
    ----------
    problem, policy, lyapunov
    x0 : Tensor, shape (m, nx)
    steps : int, keyword-only
    reach_tol, ball : float, keyword-only
        See :func:`rollout_metrics`.
    stabilizable : ndarray of bool, shape (m,), optional, keyword-only
        Which states any admissible controller can bring to the origin.
    optimal_cost : ndarray, shape (m,), optional, keyword-only
        Optimal constrained cost of each state (``nan`` where not stabilizable).
    region : str, keyword-only
        Label of the set the states were drawn from, kept in the result.

    Returns
    -------
    EvaluationResult
    """
    dev = next(policy.parameters()).device
    with torch.no_grad():
        traj = closed_loop(problem.plant, policy, x0.to(dev), steps)
    c = rollout_metrics(problem, lyapunov, traj, reach_tol=reach_tol, ball=ball)
    m = x0.shape[0]
    mask = np.ones(m, bool) if stabilizable is None else np.asarray(stabilizable, bool)
    n_s = int(mask.sum())

    def rate(a: np.ndarray) -> float:
        return float(a[mask].mean()) if n_s else float("nan")

    if optimal_cost is not None and n_s:
        opt = np.asarray(optimal_cost, float)[mask]
        cl = c.cost[mask]
        mean_opt, ratio = float(opt.mean()), float(cl.mean() / opt.mean())
        with np.errstate(divide="ignore", invalid="ignore"):
            median_ratio = float(np.median(np.where(opt > 0, cl / opt, 1.0)))
    else:
        mean_opt = ratio = median_ratio = float("nan")
    return EvaluationResult(
        n_states=m,
        n_stabilizable=None if stabilizable is None else n_s,
        steps=steps,
        reach_tol=reach_tol,
        ball=ball,
        reach_rate=rate(c.reached),
        reach_rate_all=float(c.reached.mean()),
        input_violations=int((~c.input_ok[mask]).sum()),
        state_violations=int((~c.state_ok[mask]).sum()),
        input_violations_all=int((~c.input_ok).sum()),
        state_violations_all=int((~c.state_ok).sum()),
        decrease_rate=rate(c.decrease_ok),
        mean_cost=float(c.cost[mask].mean()) if n_s else float("nan"),
        mean_optimal_cost=mean_opt,
        cost_ratio=ratio,
        median_cost_ratio=median_ratio,
        region=region,
    )


def uniform_box_states(box: Box, count: int, *, seed: int) -> torch.Tensor:
    """``count`` states uniform in ``box``, from their own seeded generator; ``(count, nx)``."""
    gen = torch.Generator().manual_seed(int(seed))
    lo, hi = box.lower, box.upper
    return lo + (hi - lo) * torch.rand(count, box.dim, generator=gen)


def check_device(device: str | torch.device, *, field: str = "device") -> torch.device:
    """``torch.device(device)``, refused early where it does not exist here.

    Raises
    ------
    ValueError
        Naming ``field``: not a device name, or CUDA (MPS) asked for where it is not available.
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{field}: expected a torch device such as 'cpu', 'cuda' or 'cuda:0', "
                         f"got {device!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{field}: {str(device)!r}, but CUDA is not available here (no GPU, or a CPU-only torch)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{field}: {str(device)!r}, but this machine has {torch.cuda.device_count()} "
                             "CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{field}: {str(device)!r}, but MPS is not available here")
    return dev


def on_device(problem: ControlProblem, policy: torch.nn.Module, lyapunov: torch.nn.Module,
              device: str | torch.device, *, field: str = "device"):
    """Copies of the problem's plant, the policy and ``V`` on ``device`` (the originals are untouched).

    Returns
    -------
    problem, policy, lyapunov
        The problem is the same but for its plant; the sets follow the tensors they are
        applied to, so they need no copy.
    """
    dev = check_device(device, field=field)
    plant = copy.deepcopy(problem.plant).to(dev)
    return (dataclasses.replace(problem, plant=plant), copy.deepcopy(policy).to(dev),
            copy.deepcopy(lyapunov).to(dev))
