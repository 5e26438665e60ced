"""From a validated :class:`~nldpc.run.config.ExperimentConfig` to problem, models and data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..lqr import lqr_gain
from ..nn.lyapunov import ICNNLyapunov, QuadraticLyapunov
from ..nn.policy import MLPPolicy
from ..plants.base import Plant
from ..problem import ControlProblem, NormalStates, UniformStates
from ..sets import Box
from .build_plant import plant_from_config, shift_constraints
from .config import ConfigError, ExperimentConfig

__all__ = ["build_plant", "build_problem", "build_policy", "build_lyapunov", "make_splits", "Splits"]


def _vec(value, n: int, where: str, *, what: str = "", finite: bool = False) -> torch.Tensor:
    """``value`` (a number, broadcast, or ``n`` numbers) as a tensor of shape ``(n,)``; ``what`` is
    added to the count in the error, ``finite`` refuses infinite entries."""
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr.item())
    if arr.size != n:
        raise ConfigError(f"{where}: expected a number or {n} numbers{what}, got {arr.size}")
    if finite and not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where}: expected finite numbers, got {arr.tolist()}")
    return torch.as_tensor(arr, dtype=torch.get_default_dtype())


def build_plant(cfg: ExperimentConfig) -> Plant:
    """The plant named by ``cfg.plant``, in deviation coordinates, with its physical-unit metadata.

    Every plant carries an :class:`~nldpc.plants.operating_point.OperatingPoint` (``plant.x_e``,
    ``plant.u_e``, ``plant.state_names`` ...); see :func:`nldpc.run.build_plant.plant_from_config`
    for what is checked before any training.

    Raises
    ------
    ConfigError
        Naming the field, the problem and the fix.
    """
    return plant_from_config(cfg.plant)


def _box(lo, hi, n: int, name: str) -> Box:
    lo_t = _vec(lo, n, f"constraints.{name}_min")
    hi_t = _vec(hi, n, f"constraints.{name}_max")
    bad = torch.nonzero(lo_t > hi_t).flatten().tolist()
    if bad:
        i = bad[0]
        raise ConfigError(
            f"constraints.{name}_min[{i}] = {lo_t[i].item()} is above {name}_max[{i}] = {hi_t[i].item()}"
        )
    return Box(lo_t, hi_t)


def build_problem(cfg: ExperimentConfig, plant: Plant | None = None) -> ControlProblem:
    """The :class:`ControlProblem` of a config (the plant is built unless given)."""
    plant = plant or build_plant(cfg)
    nx, nu = plant.nx, plant.nu
    c, o, s = cfg.constraints, cfg.objective, cfg.initial_states
    state_set = _box(c.x_min, c.x_max, nx, "x")
    input_set = _box(c.u_min, c.u_max, nu, "u")
    terminal = None
    if (c.terminal_min is None) != (c.terminal_max is None):
        raise ConfigError("constraints: give both terminal_min and terminal_max, or neither")
    if c.terminal_min is not None:
        terminal = _box(c.terminal_min, c.terminal_max, nx, "terminal")
    state_set, input_set, terminal = shift_constraints(cfg.plant, plant, state_set, input_set, terminal)
    for name, box in (("x", state_set), ("u", input_set), ("terminal", terminal)):
        _check_contains_origin(box, name, cfg.plant.constraints_in)
    if s.distribution == "normal":
        dist = NormalStates(_vec(s.scale, nx, "initial_states.scale"))
    else:
        lo, hi = _vec(s.low, nx, "initial_states.low"), _vec(s.high, nx, "initial_states.high")
        bad = torch.nonzero(lo > hi).flatten().tolist()
        if bad:
            i = bad[0]
            raise ConfigError(f"initial_states.low[{i}] = {lo[i].item()} is above initial_states.high[{i}] = "
                              f"{hi[i].item()}; low must not exceed high")
        dist = UniformStates(lo, hi)
    try:
        problem = ControlProblem(
            plant=plant, horizon=o.horizon, Q_x=_weight(o.Q_x), Q_u=_weight(o.Q_u),
            state_set=state_set, input_set=input_set, terminal_set=terminal, initial_states=dist,
            Q_V=o.Q_V, Q_h=o.Q_h, Q_g=o.Q_g, Q_terminal=o.Q_terminal, decrease_rate=o.decrease_rate,
            decrease_penalty=o.decrease_penalty, decrease_ball=o.decrease_ball,
            Q_local=o.Q_local, local_margin=o.local_margin, Q_tangent=o.Q_tangent,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if o.terminal_cost == "dare":
        _, P = _lqr(problem, "objective.terminal_cost = 'dare'")
        object.__setattr__(problem, "terminal_cost", torch.as_tensor(P, dtype=torch.get_default_dtype()))
    return problem


def _weight(q):
    return np.asarray(q, dtype=float)


def _lqr(problem: ControlProblem, option: str) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain and DARE solution of the linearization; ``option`` names the setting that needs it."""
    A, B = problem.plant.linearization()
    R = problem.Q_u.double().numpy()
    if np.linalg.eigvalsh(R).min() <= 0:
        raise ConfigError(f"{option} needs an LQR, and so a positive definite objective.Q_u; "
                          f"got eigenvalues {np.linalg.eigvalsh(R).tolist()}")
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            K, P = lqr_gain(A, B, problem.Q_x.double().numpy(), R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"{option}: the LQR of the linearized plant failed: {exc}") from None
    # The Riccati iteration can stop on overflow; only a stabilizing solution is an LQR.
    rho = np.abs(np.linalg.eigvals(A + B @ K)).max() if np.all(np.isfinite(K)) else np.inf
    if not (np.all(np.isfinite(P)) and np.abs(P).max() < 1e100 and rho < 1):
        raise ConfigError(f"{option}: the LQR of the linearized plant failed: (A, B) is not stabilizable "
                          f"(closed-loop spectral radius {rho:.3g}, Riccati solution of size {np.abs(P).max():.3g})")
    return K, P


def _check_contains_origin(box: Box | None, name: str, units: str) -> None:
    """The equilibrium must lie in every constraint box (in deviation coordinates)."""
    if box is None:
        return
    bad = torch.nonzero((box.lower > 0) | (box.upper < 0)).flatten().tolist()
    if bad:
        i = bad[0]
        shifted = " after the shift to deviation coordinates" if units == "physical" else ""
        raise ConfigError(
            f"constraints.{name}_min[{i}] / {name}_max[{i}]: the box [{box.lower[i].item()}, {box.upper[i].item()}]"
            f"{shifted} must contain 0, the equilibrium"
        )


def build_policy(cfg: ExperimentConfig, problem: ControlProblem) -> MLPPolicy:
    """The policy network of a config; ``base = "lqr"`` uses the DARE of the linearization."""
    pc = cfg.policy
    gains = None
    if pc.base == "lqr":
        A, B = problem.plant.linearization()
        K, _ = _lqr(problem, "policy.base = 'lqr'")
        gains = MLPPolicy.predictive_gains(A, B, K, problem.horizon)
    scale = None
    if pc.input_scale == "state_box":
        box = problem.state_set
        scale = torch.maximum(box.upper.abs(), box.lower.abs())
        if not torch.isfinite(scale).all():
            raise ConfigError("policy.input_scale = 'state_box' needs finite state bounds")
    elif pc.input_scale == "region":
        scale = region_scale(problem, "policy.input_scale = 'region'")
    sat_box = problem.input_set if pc.saturation != "none" else None
    try:
        return MLPPolicy(
            problem.nx, problem.nu, problem.horizon, layers=pc.layers, width=pc.width,
            activation_name=pc.activation, bias=pc.bias, saturation=pc.saturation,
            u_lower=None if sat_box is None else sat_box.lower, u_upper=None if sat_box is None else sat_box.upper,
            zero_at_origin=pc.zero_at_origin, base_gains=gains, input_scale=scale, base_tangent=pc.base_tangent,
            dead_zone=pc.dead_zone,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def region_scale(problem: ControlProblem, where: str) -> torch.Tensor:
    """Half-widths of the region of initial states (``3 sigma`` of a normal one), shape ``(nx,)``."""
    dist = problem.initial_states
    if isinstance(dist, UniformStates):
        scale = torch.maximum(torch.as_tensor(dist.low).abs(), torch.as_tensor(dist.high).abs())
    else:
        scale = 3 * torch.as_tensor(dist.scale).abs()
    if not bool((scale > 0).all()):
        raise ConfigError(f"{where}: the region of initial states must have a non-zero extent in every state, "
                          f"got {scale.tolist()}")
    return scale


def _mean_quadratic(problem: ControlProblem, P: np.ndarray) -> float:
    """``E[x0' P x0]`` over the region of initial states (uniform box or normal), exactly."""
    dist = problem.initial_states
    if isinstance(dist, UniformStates):
        lo, hi = torch.as_tensor(dist.low).double().numpy(), torch.as_tensor(dist.high).double().numpy()
        mu = np.broadcast_to(0.5 * (lo + hi), (problem.nx,))
        var = np.broadcast_to((hi - lo) ** 2 / 12.0, (problem.nx,))
    else:
        mu = np.zeros(problem.nx)
        var = np.broadcast_to(torch.as_tensor(dist.scale).double().numpy() ** 2, (problem.nx,))
    mean = float(np.trace(P * var[None, :]) + mu @ P @ mu)
    if not mean > 0:
        raise ConfigError(f"lyapunov.quadratic_init = 'lqr': the region of initial states gives E[x' P x] = {mean}")
    return mean


def build_lyapunov(cfg: ExperimentConfig, problem: ControlProblem) -> torch.nn.Module:
    """The Lyapunov candidate of a config."""
    lc = cfg.lyapunov
    if lc.type == "icnn":
        scale = region_scale(problem, "lyapunov.init_scale = 'region'") if lc.init_scale == "region" else None
        start = None
        if lc.quadratic_rank and lc.quadratic_init == "lqr":
            _, P = _lqr(problem, "lyapunov.quadratic_init = 'lqr'")
            start = P / _mean_quadratic(problem, P)
        elif lc.quadratic_rank and lc.quadratic_init == "zero":
            start = np.zeros((problem.nx, problem.nx))
        try:  # the module checks what only the problem decides (quadratic_rank <= nx), as build_policy's does
            return ICNNLyapunov(problem.nx, layers=lc.layers, width=lc.width, activation_name=lc.activation,
                                eps=lc.eps, smooth_d=lc.smooth_d, offset=lc.offset, init_scale=scale,
                                quadratic_rank=lc.quadratic_rank, quadratic_init=start)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return QuadraticLyapunov(problem.nx, eps=lc.eps)


@dataclass(frozen=True)
class Splits:
    """Initial states of the train, dev and test splits, each ``(n, nx)``."""

    train: torch.Tensor
    dev: torch.Tensor
    test: torch.Tensor


def make_splits(cfg: ExperimentConfig, problem: ControlProblem, *, group=None) -> Splits:
    """Sample the train/dev/test initial states from the config's distribution and seed.

    With ``initial_states.stabilizable_only`` states that no admissible input sequence
    can bring to the origin (a QP per state, :func:`nldpc.baselines.optimal_costs`)
    are rejected and resampled. With a process ``group`` (every rank calls this with the same
    arguments) the QPs are shared out: each rank solves a contiguous share of rank 0's
    candidates and the verdicts are summed, so every rank returns the one-process splits
    (each QP depends on its own state only).
    """
    s = cfg.initial_states
    n = s.n_train + s.n_dev + s.n_test
    gen = torch.Generator().manual_seed(int(cfg.seed))
    if not s.stabilizable_only:
        X = problem.initial_states.sample(n, generator=gen)
    else:
        try:
            data = problem.linear_box_data()
        except ValueError as exc:
            raise ConfigError(f"initial_states.stabilizable_only: {exc}") from None
        kept: list[torch.Tensor] = []
        total = 0
        for _ in range(50):
            cand = problem.initial_states.sample(max(n, 256), generator=gen)
            # Only as many candidates as may still be needed are checked, in order (the rest of the
            # round would be cut off below): the first n stabilizable ones, and so the splits, are
            # those of checking the whole round, for fewer QPs (2/3 of them at a 75 % rate).
            start = 0
            while start < cand.shape[0] and total < n:
                chunk = cand[start:start + max(n - total, 256)]
                good = chunk[_stabilizable(data, chunk, group)]
                kept.append(good)
                total += good.shape[0]
                start += chunk.shape[0]
            if total >= n:
                break
        else:
            raise ConfigError("initial_states.stabilizable_only: too few stabilizable states in the distribution")
        X = torch.cat(kept)[:n]
    return Splits(X[: s.n_train], X[s.n_train: s.n_train + s.n_dev], X[s.n_train + s.n_dev:])


def _stabilizable(data: dict, cand: torch.Tensor, group) -> torch.Tensor:
    """Which rows of ``cand (m, nx)`` are stabilizable (bool, shape ``(m,)``); with ``group``, each rank its share.

    Every rank reaches the one reduction even when its QPs fail, and all of them raise then,
    so that no rank waits for one that gave up.
    """
    from ..baselines import optimal_costs

    def solve(x: torch.Tensor) -> torch.Tensor:
        res = optimal_costs(data["A"], data["B"], x.double().numpy(), steps=50,
                            **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})
        return torch.as_tensor(res.feasible)

    if group is None:
        return solve(cand)
    from ..training.distributed import broadcast_object, reduce_values, share, world

    cand = broadcast_object(cand, group)  # rank 0's candidates, whatever another rank's sampler gives
    rank, size = world(group)
    lo, hi = share(cand.shape[0], rank, size)
    flags = torch.zeros(cand.shape[0] + 1, dtype=torch.float64)  # the last entry counts failed ranks
    error = None
    try:
        if hi > lo:
            flags[lo:hi] = solve(cand[lo:hi]).to(torch.float64)
    except Exception as exc:  # noqa: BLE001 - re-raised below, after the reduction every rank takes part in
        flags[-1], error = 1.0, exc
    flags = reduce_values(flags, group)
    if error is not None:
        raise error
    if flags[-1] > 0:
        raise RuntimeError("initial_states.stabilizable_only: the stabilizability QPs failed on another rank "
                           "(its error is in that rank's output)")
    return flags[:-1] > 0.5
