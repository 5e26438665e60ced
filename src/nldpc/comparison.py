"""The trained policy beside the baselines it should beat: clipped LQR and implicit MPC.

:func:`compare` rolls out the policy and each baseline from the same initial states on the
problem's own plant and scores them with the same checks (:func:`nldpc.rollout_metrics`):
reach rate, constraint violations, closed-loop cost and its ratio to the optimal
constrained cost, and the wall time of one control step (median and 99th percentile).
:func:`nldpc.run.evaluate.compare_run` does it for a run folder on the held-out states of
:func:`nldpc.evaluate_run`.

The baselines are built from the linearization at the origin with the problem's weights and
box constraints (so they need box state and input sets and the optional ``baselines``
extra), and simulated on the problem's own plant. On a nonlinear plant the MPC baseline is
the nonlinear MPC :class:`nldpc.baselines.NonlinearMPC` (a sequential QP on the linearizations
along its own predictions, same horizon, weights and boxes). There no optimal cost is known, so
unless the caller gives one the costs are compared with the nonlinear MPC's closed-loop cost
on the states it brings to the origin without a violation (which are then the states the
rates are taken on, when stabilizability is not given either); ``Comparison.reference`` says
which.

Example
-------
>>> from nldpc.comparison import comparison_table                # doctest: +SKIP
>>> from nldpc.run.evaluate import compare_run                   # doctest: +SKIP
>>> print(comparison_table(compare_run("runs/di", against=("lqr", "mpc"))))  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .evaluation import TrajectoryChecks, rollout_metrics
from .plants.base import LinearPlant, plant_dtype
from .problem import ControlProblem
from .rollout import Trajectory, closed_loop

__all__ = ["BASELINES", "ControllerMetrics", "Comparison", "compare", "comparison_table",
           "parse_against"]

BASELINES = ("lqr", "mpc")


@dataclass(frozen=True)
class ControllerMetrics:
    """Closed-loop metrics of one controller on the states of a :class:`Comparison`.

    Rates are fractions in [0, 1] over the stabilizable states (all states when that is
    unknown); ``*_violations`` count trajectories with any violation, ``*_all`` over all states.

    Attributes
    ----------
    controller : str
        ``"policy"``, ``"lqr"`` or ``"mpc"``.
    label : str
        Human-readable name, e.g. ``"implicit MPC (OSQP, N = 10)"``.
    reach_rate, reach_rate_all : float
        Fraction with ``||x_T|| < reach_tol``.
    input_violations, state_violations, input_violations_all, state_violations_all : int
    decrease_rate : float
        Fraction whose learned ``V`` decreases at every step outside the ball; ``nan`` for
        the baselines (the certificate is the policy's).
    mean_cost : float
        Mean closed-loop cost over ``steps`` steps on the stabilizable states.
    cost_ratio, median_cost_ratio : float
        Mean cost over mean optimal cost, and the median of the per-state ratios (``nan``
        without optimal costs).
    step_median_s, step_p99_s : float
        Median and 99th percentile of the wall time of one control step, in seconds,
        measured one state at a time (as deployed).
    timed_steps : int
        Number of control steps behind the two times.
    horizon : int or None
        Prediction horizon (the policy's ``N``, the MPC's ``N``; ``None`` for the LQR).
    notes : str
        E.g. how often OSQP fell back to Clarabel.
    """

    controller: str
    label: str
    reach_rate: float
    reach_rate_all: float
    input_violations: int
    state_violations: int
    input_violations_all: int
    state_violations_all: int
    decrease_rate: float
    mean_cost: float
    cost_ratio: float
    median_cost_ratio: float
    step_median_s: float
    step_p99_s: float
    timed_steps: int
    horizon: int | None = None
    notes: str = ""


@dataclass(frozen=True)
class Comparison:
    """All controllers on one set of initial states.

    Attributes
    ----------
    region : str
        Label of the set the states come from, e.g. ``"|x_i| <= 4"``.
    n_states : int
    n_stabilizable : int or None
        ``None`` when stabilizability is unknown (no QP solver, or not a linear box problem).
    steps, reach_tol, ball : int, float, float
        Rollout length and the thresholds of :func:`nldpc.rollout_metrics`.
    mean_optimal_cost : float
        Mean reference cost on the stabilizable states (``nan`` if unknown).
    controllers : tuple of ControllerMetrics
        The policy first, then the baselines in the order asked for.
    reference : str
        What the cost ratios and the stabilizable states are taken against: ``"optimal"`` (given
        optimal costs, e.g. the constrained optimum of a linear plant), ``"nonlinear mpc"`` (the
        nonlinear MPC's closed loop) or ``""`` (none: ratios are ``nan``).
    """

    region: str
    n_states: int
    n_stabilizable: int | None
    steps: int
    reach_tol: float
    ball: float
    mean_optimal_cost: float
    controllers: tuple[ControllerMetrics, ...]
    reference: str = ""

    def __getitem__(self, controller: str) -> ControllerMetrics:
        for c in self.controllers:
            if c.controller == controller:
                return c
        raise KeyError(f"no controller {controller!r} in this comparison; have "
                       f"{[c.controller for c in self.controllers]}")

    def to_dict(self) -> dict:
        return asdict(self)


def parse_against(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"lqr,mpc"`` (or a sequence of names) as a tuple of baseline names, checked.

    Raises
    ------
    ValueError
        Naming an unknown baseline and the known ones.
    """
    names = [s.strip().lower() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    bad = [n for n in names if n not in BASELINES]
    if bad:
        raise ValueError(f"unknown baseline {bad[0]!r}; choose from {', '.join(BASELINES)}")
    return tuple(dict.fromkeys(names))


def _percentiles(times: Sequence[float]) -> tuple[float, float]:
    t = np.asarray(times, dtype=float)
    if t.size == 0:
        return float("nan"), float("nan")
    return float(np.median(t)), float(np.percentile(t, 99))


def _summary(name: str, label: str, c: TrajectoryChecks, mask: np.ndarray, optimal_cost: np.ndarray | None,
             times: Sequence[float], *, decrease: bool, horizon: int | None, notes: str = "") -> ControllerMetrics:
    """The metrics of :func:`nldpc.evaluate` from the checks of one controller."""
    n_s = int(mask.sum())

    def rate(a: np.ndarray) -> float:
        return float(a[mask].mean()) if n_s else float("nan")

    ratio = median_ratio = float("nan")
    if optimal_cost is not None and n_s:
        opt, cl = np.asarray(optimal_cost, float)[mask], c.cost[mask]
        ratio = float(cl.mean() / opt.mean())
        with np.errstate(divide="ignore", invalid="ignore"):
            median_ratio = float(np.median(np.where(opt > 0, cl / opt, 1.0)))
    med, p99 = _percentiles(times)
    return ControllerMetrics(
        controller=name, label=label, reach_rate=rate(c.reached), reach_rate_all=float(c.reached.mean()),
        input_violations=int((~c.input_ok[mask]).sum()), state_violations=int((~c.state_ok[mask]).sum()),
        input_violations_all=int((~c.input_ok).sum()), state_violations_all=int((~c.state_ok).sum()),
        decrease_rate=rate(c.decrease_ok) if decrease else float("nan"),
        mean_cost=float(c.cost[mask].mean()) if n_s else float("nan"), cost_ratio=ratio,
        median_cost_ratio=median_ratio, step_median_s=med, step_p99_s=p99, timed_steps=len(times), horizon=horizon,
        notes=notes,
    )


def _plant_step(problem: ControlProblem) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``f(x, u)`` on numpy arrays ``(batch, nx)``, ``(batch, nu)``, through the problem's torch plant."""
    plant = problem.plant
    dtype = plant_dtype(plant)

    def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return plant.step(torch.as_tensor(x, dtype=dtype), torch.as_tensor(u, dtype=dtype)).double().numpy()

    return step


def _trajectory(X: np.ndarray, U: np.ndarray) -> Trajectory:
    return Trajectory(torch.as_tensor(X), torch.as_tensor(U))


def _time_calls(fn: Callable[[np.ndarray], np.ndarray], step, x0: np.ndarray, steps: int) -> list[float]:
    """Wall time of each ``fn(x)`` along the closed loops from the rows of ``x0`` (one state at a time)."""
    times: list[float] = []
    for x in x0:
        x = x[None, :]
        for _ in range(steps):
            t0 = time.perf_counter()
            u = fn(x)
            times.append(time.perf_counter() - t0)
            x = step(x, np.asarray(u, dtype=float).reshape(1, -1))
    return times


def _baseline_lqr(problem: ControlProblem, data: dict, x0: np.ndarray, steps: int, step, n_timed: int):
    from .baselines import ClippedLQR

    lqr = ClippedLQR.from_plant(data["A"], data["B"], Q_x=data["Q_x"], Q_u=data["Q_u"],
                                u_lb=data["u_lb"], u_ub=data["u_ub"])
    X = np.empty((x0.shape[0], steps + 1, problem.nx))
    U = np.empty((x0.shape[0], steps, problem.nu))
    X[:, 0] = x0
    for k in range(steps):
        U[:, k] = lqr(X[:, k])
        X[:, k + 1] = step(X[:, k], U[:, k])
    times = _time_calls(lambda x: lqr(x[0]), step, x0[:n_timed], steps)
    return _trajectory(X, U), times, "clipped LQR (DARE)", ""


def _baseline_mpc(problem: ControlProblem, data: dict, x0: np.ndarray, steps: int, step, horizon: int,
                  mpc_options: dict):
    from .baselines import LinearMPC

    mpc = LinearMPC(data["A"], data["B"], horizon=horizon, **{k: data[k] for k in
                    ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")}, **mpc_options)
    X = np.empty((x0.shape[0], steps + 1, problem.nx))
    U = np.empty((x0.shape[0], steps, problem.nu))
    X[:, 0] = x0
    for i in range(x0.shape[0]):
        mpc.reset()
        for k in range(steps):
            U[i, k] = mpc.step(X[i, k])
            X[i, k + 1] = step(X[i, k][None, :], U[i, k][None, :])[0]
    notes = (f"OSQP -> Clarabel fallbacks: {mpc.clarabel_fallbacks}; infeasible QPs (clipped LQR applied): "
             f"{mpc.infeasible_steps}; failed solves: {mpc.failed_steps}")
    return _trajectory(X, U), list(mpc.step_times), f"implicit MPC (OSQP, N = {horizon})", notes


def _baseline_nmpc(problem: ControlProblem, data: dict, x0: np.ndarray, steps: int, step, horizon: int,
                   mpc_options: dict, n_timed: int):
    """Nonlinear MPC: closed loops of all states in lockstep, then timed one state at a time."""
    from .baselines import NonlinearMPC

    plant = problem.plant
    mpc = NonlinearMPC(plant.step, data["A"], data["B"], horizon=horizon, dtype=plant_dtype(plant),
                       **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")}, **mpc_options)
    X, U = mpc.closed_loop(x0, steps, step)
    counts = (mpc.infeasible_steps, mpc.failed_steps, mpc.unconverged_steps, mpc.sqp_iterations)
    for x in x0[:n_timed]:  # as deployed: one state at a time, warm-started along its own closed loop
        mpc.reset()
        xk = x[None, :]
        for _ in range(steps):
            xk = step(xk, mpc.step(xk[0])[None, :])
    notes = (f"SQP, {mpc.sqp_iters} QPs per step at most, {counts[3] / max(1, x0.shape[0] * steps):.2f} on "
             f"average; infeasible QPs (clipped LQR applied): {counts[0]}; failed solves: {counts[1]}; "
             f"steps at the iteration limit: {counts[2]} (of {x0.shape[0] * steps})")
    return _trajectory(X, U), list(mpc.step_times), f"nonlinear MPC (SQP with OSQP, N = {horizon})", notes


def compare(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov: torch.nn.Module,
    x0: torch.Tensor,
    *,
    against: Sequence[str] = BASELINES,
    steps: int = 50,
    reach_tol: float = 0.01,
    ball: float = 0.01,
    stabilizable: np.ndarray | None = None,
    optimal_cost: np.ndarray | None = None,
    mpc_horizon: int = 10,
    mpc_options: dict | None = None,
    timed_states: int = 20,
    region: str = "",
) -> Comparison:
    """Roll out the policy and the baselines from ``x0`` and score them alike.

    Parameters
    ----------
    problem : ControlProblem
    policy : MLPPolicy
    lyapunov : torch.nn.Module
        ``V: (batch, nx) -> (batch,)``, checked along the policy's trajectories.
    x0 : Tensor, shape (m, nx)
        Initial states, shared by every controller.
    against : sequence of {"lqr", "mpc"}, keyword-only
        Baselines, in the order they are reported.
    steps : int, keyword-only
        Closed-loop rollout length.
    reach_tol, ball : float, keyword-only
        See :func:`nldpc.rollout_metrics`.
    stabilizable : ndarray of bool, shape (m,), optional, keyword-only
        Which states any admissible controller can bring to the origin (rates are on those).
    optimal_cost : ndarray, shape (m,), optional, keyword-only
        Optimal constrained cost of each state (``nan`` where not stabilizable).
    mpc_horizon : int, keyword-only
        Prediction horizon of the implicit MPC.
    mpc_options : dict, optional, keyword-only
        Further keyword options of :class:`nldpc.baselines.LinearMPC` (tolerances, ``max_iter``)
        or, on a nonlinear plant, of :class:`nldpc.baselines.NonlinearMPC` (also ``sqp_iters``, ``tol``).
    timed_states : int, keyword-only
        The policy, the clipped LQR and the nonlinear MPC are timed one state at a time along
        the closed loops from the first ``timed_states`` states (``steps`` calls each); the
        linear MPC along all of them.
    region : str, keyword-only
        Label kept in the result.

    Returns
    -------
    Comparison

    Raises
    ------
    ValueError
        If a baseline is asked for and the state or input set is not a box.
    ImportError
        If a baseline needs a solver that is not installed (``pip install 'nldpc[baselines]'``).
    """
    against = parse_against(against)
    data = problem.linear_box_data() if against else {}
    m = x0.shape[0]
    if stabilizable is not None and np.asarray(stabilizable).shape != (m,):
        raise ValueError(f"stabilizable: expected shape ({m},), got {np.asarray(stabilizable).shape}")
    kw = {"reach_tol": reach_tol, "ball": ball}
    dev = next(policy.parameters()).device
    with torch.no_grad():
        traj = closed_loop(problem.plant, policy, x0.to(dev), steps)
    checks = rollout_metrics(problem, lyapunov, traj, **kw)
    step = _plant_step(problem)
    n_timed = max(0, min(int(timed_states), m))
    x0_np = x0.double().cpu().numpy()
    pdtype = next(policy.parameters()).dtype
    vdtype = next(lyapunov.parameters(), torch.empty(0, dtype=pdtype)).dtype
    baselines: dict[str, tuple] = {}
    for name in against:
        if name == "lqr":
            out = _baseline_lqr(problem, data, x0_np, steps, step, n_timed)
        elif isinstance(problem.plant, LinearPlant):
            out = _baseline_mpc(problem, data, x0_np, steps, step, int(mpc_horizon), dict(mpc_options or {}))
        else:
            out = _baseline_nmpc(problem, data, x0_np, steps, step, int(mpc_horizon), dict(mpc_options or {}),
                                 n_timed)
        # V is not reported for the baselines; the cast only lets rollout_metrics evaluate it.
        btraj = Trajectory(out[0].x.to(vdtype), out[0].u.to(vdtype))
        baselines[name] = (rollout_metrics(problem, lyapunov, btraj, **kw), *out[1:])
    reference = "" if optimal_cost is None else "optimal"
    if "mpc" in baselines and not isinstance(problem.plant, LinearPlant):
        ref = baselines["mpc"][0]
        if stabilizable is None:  # the states the nonlinear MPC brings home without a violation
            stabilizable = ref.reached & ref.state_ok & ref.input_ok
        if optimal_cost is None:
            optimal_cost, reference = np.where(stabilizable, ref.cost, np.nan), "nonlinear mpc"
    mask = np.ones(m, bool) if stabilizable is None else np.asarray(stabilizable, bool)

    def act(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return policy.first_action(torch.as_tensor(x, dtype=pdtype, device=dev)).cpu().numpy()

    rows = [_summary("policy", "neural policy (torch)", checks, mask, optimal_cost,
                     _time_calls(act, step, x0_np[:n_timed], steps), decrease=True,
                     horizon=problem.horizon)]
    for name in against:
        bchecks, times, label, notes = baselines[name]
        rows.append(_summary(name, label, bchecks, mask, optimal_cost, times, decrease=False,
                             horizon=int(mpc_horizon) if name == "mpc" else None, notes=notes))
    n_s = int(mask.sum())
    mean_opt = float(np.asarray(optimal_cost, float)[mask].mean()) if optimal_cost is not None and n_s else float("nan")
    return Comparison(region=region, n_states=m, n_stabilizable=None if stabilizable is None else n_s,
                      steps=int(steps), reach_tol=float(reach_tol), ball=float(ball), mean_optimal_cost=mean_opt,
                      controllers=tuple(rows), reference=reference)


def _fmt_time(s: float) -> str:
    if not np.isfinite(s):
        return "n/a"
    return f"{s * 1e6:.1f} us" if s < 1e-2 else f"{s * 1e3:.1f} ms"


def _pct(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{100 * v:.2f}%"


def comparison_table(results: dict[str, Comparison] | Comparison, *, markdown: bool = False) -> str:
    """The comparisons as a text (or Markdown) table, one row per controller and region.

    Parameters
    ----------
    results : dict of str to Comparison, or Comparison
    markdown : bool, keyword-only

    Returns
    -------
    str
    """
    comps = [results] if isinstance(results, Comparison) else list(results.values())
    cols = ("region", "controller", "stabilizable", "reach", "u-viol", "x-viol", "V-decr", "cost ratio",
            "median ratio", "step median", "step p99")
    rows = []
    for c in comps:
        stab = "?" if c.n_stabilizable is None else f"{c.n_stabilizable}/{c.n_states}"
        for r in c.controllers:
            ratio, mratio = ("n/a" if not np.isfinite(v) else f"{v:.4f}" for v in (r.cost_ratio, r.median_cost_ratio))
            name = f"mpc N={r.horizon}" if r.controller == "mpc" else r.controller
            rows.append((c.region, name,
                         stab, _pct(r.reach_rate), r.input_violations, r.state_violations, _pct(r.decrease_rate),
                         ratio, mratio, _fmt_time(r.step_median_s), _fmt_time(r.step_p99_s)))
    if markdown:
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(str(v).replace("|", "\\|") for v in row) + " |" for row in rows]
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(cols, *rows, strict=False)]
        lines = ["  ".join(f"{v!s:>{w}}" for v, w in zip(row, widths, strict=True)) for row in (cols, *rows)]
    notes = [f"{c.region}: cost ratios against the nonlinear MPC's closed-loop cost; rates on the "
             f"{c.n_stabilizable} states it brings to the origin without a violation"
             for c in comps if c.reference == "nonlinear mpc"]
    notes += [f"{c.region}, {r.controller}: {r.notes}" for c in comps for r in c.controllers if r.notes]
    return "\n".join(lines + notes)
