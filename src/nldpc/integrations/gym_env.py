"""Gymnasium both ways: an nldpc problem as a ``gymnasium.Env``, and an nldpc policy in any env.

* :class:`ProblemEnv` exposes a :class:`~nldpc.ControlProblem` (its plant, constraints and stage
  cost) as a ``gymnasium.Env``, so RL libraries can train and be compared on exactly the problem
  nldpc solves. Coordinates are the problem's (deviations from the operating point, as the plant
  steps them).
* :class:`PolicyController` runs a trained nldpc policy (a :class:`~nldpc.TrainedRun` or an
  :class:`~nldpc.MLPPolicy`) in any gymnasium environment whose observation determines the state,
  through a user function ``observation -> state``; :func:`run_episodes` rolls it out.

This module needs the optional dependency ``gymnasium`` (``pip install 'nldpc[gym]'``); nothing
else in nldpc imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..plants.base import plant_dtype
from ..plants.operating_point import operating_point_of
from ..problem import ControlProblem
from ..sets import Box

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - exercised by the import-error test
    raise ImportError("nldpc.integrations.gym_env needs the optional dependency 'gymnasium': "
                      "pip install 'nldpc[gym]'") from exc

__all__ = ["ProblemEnv", "PolicyController", "EpisodeStats", "run_episodes"]


def _bounds(s, n: int) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(s, Box):
        return s.lower.double().numpy(), s.upper.double().numpy()
    return np.full(n, -np.inf), np.full(n, np.inf)  # an h(z) <= 0 set declares no box


class ProblemEnv(gymnasium.Env):
    """An nldpc control problem as a ``gymnasium.Env``.

    Observation: the state ``x`` (nx,), a Box from the state constraints (unbounded for a
    non-box set). Action: the input ``u`` (nu,), a Box from the input constraints, clipped into
    it by default, as Gymnasium's own control tasks do. Reward: ``-(x' Q_x x + u' Q_u u)``, minus
    the stage cost of the state the action is applied in and the (clipped) action. Terminated when
    the next state leaves the state set or is not finite; that last observation is returned as it
    is (outside the observation space) with ``info["left_state_set"] = True``. Truncated after
    ``max_steps``.

    Parameters
    ----------
    problem : ControlProblem
    max_steps : int, keyword-only
        Episode length before truncation.
    initial_states : InitialStates, optional, keyword-only
        Distribution ``reset`` draws from (with the env's seeded generator); default the problem's.
        ``reset(options={"state": x0})`` starts at ``x0`` instead.
    clip_actions : bool, keyword-only
        Clip actions into the input box (else the plant gets them as they are).
    dtype : numpy dtype, keyword-only
        Of the spaces and observations (float32 by default, as RL libraries expect).
    """

    metadata = {"render_modes": []}

    def __init__(self, problem: ControlProblem, *, max_steps: int = 200, initial_states=None,
                 clip_actions: bool = True, dtype=np.float32) -> None:
        if not isinstance(problem, ControlProblem):
            raise TypeError(f"ProblemEnv: problem must be an nldpc.ControlProblem, got {type(problem).__name__}")
        if not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"ProblemEnv: max_steps must be an integer >= 1, got {max_steps!r}")
        self.problem, self.max_steps, self.clip_actions = problem, max_steps, bool(clip_actions)
        self.initial_states = problem.initial_states if initial_states is None else initial_states
        self._dtype = plant_dtype(problem.plant)
        x_lo, x_hi = _bounds(problem.state_set, problem.nx)
        self._u_lo, self._u_hi = _bounds(problem.input_set, problem.nu)
        self.observation_space = gymnasium.spaces.Box(x_lo.astype(dtype), x_hi.astype(dtype), dtype=dtype)
        self.action_space = gymnasium.spaces.Box(self._u_lo.astype(dtype), self._u_hi.astype(dtype), dtype=dtype)
        self._x: torch.Tensor | None = None
        self._t = 0

    def _obs(self) -> np.ndarray:
        return self._x[0].double().numpy().astype(self.observation_space.dtype)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: ``x0`` from ``initial_states`` (or ``options["state"]``); returns ``(x0, {})``."""
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            x0 = np.asarray(options["state"], dtype=float).reshape(-1)
            if x0.shape != (self.problem.nx,) or not np.isfinite(x0).all():
                raise ValueError(f"ProblemEnv.reset: options['state'] must be {self.problem.nx} finite numbers, "
                                 f"got {np.asarray(options['state']).tolist()}")
            self._x = torch.as_tensor(x0[None], dtype=self._dtype)
        else:  # seeded from the env's own generator, so reset(seed=s) repeats
            gen = torch.Generator().manual_seed(int(self.np_random.integers(2**62)))
            self._x = self.initial_states.sample(1, generator=gen).to(self._dtype)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        """Apply ``u``; returns ``(x+, -stage_cost(x, u), left_state_set, t >= max_steps, info)``."""
        if self._x is None:
            raise RuntimeError("ProblemEnv.step called before reset")
        u = np.asarray(action, dtype=float).reshape(-1)
        if u.shape != (self.problem.nu,):
            raise ValueError(f"ProblemEnv.step: action must have {self.problem.nu} entries, got shape {u.shape}")
        if self.clip_actions:
            u = np.clip(u, self._u_lo, self._u_hi)
        ut = torch.as_tensor(u[None], dtype=self._dtype)
        with torch.no_grad():
            reward = -float(self.problem.stage_cost(self._x, ut)[0])
            self._x = self.problem.plant.step(self._x, ut)
        self._t += 1
        inside = bool(torch.isfinite(self._x).all()) and bool(self.problem.state_set.contains(self._x)[0])
        return self._obs(), reward, not inside, inside and self._t >= self.max_steps, {"left_state_set": not inside}


class PolicyController:
    """A trained nldpc policy as a controller for a gymnasium environment: ``action = controller(obs)``.

    ``u = clip(u_e + pi(to_state(obs) - x_e))`` with ``pi`` the policy's first input, ``(x_e, u_e)``
    the plant's operating point (zero for a plant whose equilibrium is the origin) and the clip to
    the env's action box.

    Parameters
    ----------
    policy : TrainedRun or MLPPolicy
    action_space : gymnasium.spaces.Box, keyword-only
        The env's action space: its shape must be ``(nu,)``; actions are clipped into it.
    to_state : callable, optional, keyword-only
        ``obs (batch, n_obs) -> x (batch, nx)`` in the plant's physical coordinates, numpy float64;
        default the identity (the observation is the state).
    x_e, u_e : array_like, optional, keyword-only
        Operating point; default the one attached to the run's plant, else zeros.
    """

    def __init__(self, policy, *, action_space, to_state: Callable[[np.ndarray], np.ndarray] | None = None,
                 x_e=None, u_e=None) -> None:
        problem = getattr(policy, "problem", None)
        net = getattr(policy, "policy", policy)
        if not callable(getattr(net, "first_action", None)):
            raise TypeError(f"PolicyController: expected a TrainedRun or an MLPPolicy, got {type(policy).__name__}")
        self.nx, self.nu = int(net.nx), int(net.nu)
        if not isinstance(action_space, gymnasium.spaces.Box) or action_space.shape != (self.nu,):
            raise ValueError(f"PolicyController: the env's action space must be a Box of shape ({self.nu},), "
                             f"got {action_space}")
        op = operating_point_of(problem.plant) if problem is not None else None
        self.x_e = np.asarray(x_e if x_e is not None else (op.x_e if op else np.zeros(self.nx)), dtype=float)
        self.u_e = np.asarray(u_e if u_e is not None else (op.u_e if op else np.zeros(self.nu)), dtype=float)
        if self.x_e.shape != (self.nx,) or self.u_e.shape != (self.nu,):
            raise ValueError(f"PolicyController: x_e must have {self.nx} and u_e {self.nu} entries, "
                             f"got {self.x_e.shape} and {self.u_e.shape}")
        self.net, self.action_space = net.eval(), action_space
        self.to_state = to_state
        self._dtype = next(net.parameters()).dtype

    def state(self, obs: np.ndarray) -> np.ndarray:
        """The physical state of observations ``obs`` (batch, n_obs) -> (batch, nx)."""
        obs = np.atleast_2d(np.asarray(obs, dtype=float))
        x = obs if self.to_state is None else np.atleast_2d(np.asarray(self.to_state(obs), dtype=float))
        if x.shape != (obs.shape[0], self.nx):
            raise ValueError(f"PolicyController: to_state must map observations (batch, n_obs) to states "
                             f"(batch, {self.nx}), got shape {x.shape}")
        return x

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action(s) for one observation (n_obs,) -> (nu,), or a batch (batch, n_obs) -> (batch, nu)."""
        single = np.ndim(obs) == 1
        x = torch.as_tensor(self.state(obs) - self.x_e, dtype=self._dtype)
        with torch.no_grad():
            u = self.net.first_action(x).double().numpy() + self.u_e
        u = np.clip(u, self.action_space.low, self.action_space.high).astype(self.action_space.dtype)
        return u[0] if single else u


@dataclass(frozen=True)
class EpisodeStats:
    """Outcome of :func:`run_episodes`.

    Attributes
    ----------
    returns : ndarray, shape (episodes,)
        Sum of rewards of each episode.
    lengths : ndarray of int, shape (episodes,)
    terminated : ndarray of bool, shape (episodes,)
        Ended by the env (not by truncation).
    first_states, last_states : ndarray, shape (episodes, nx)
        Physical states (through the controller's ``to_state``) at reset and at the end.
    """

    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    first_states: np.ndarray
    last_states: np.ndarray

    @property
    def mean_return(self) -> float:
        return float(self.returns.mean())


def run_episodes(env, controller: PolicyController, *, episodes: int, seed: int | None = 0,
                 options: dict | None = None) -> EpisodeStats:
    """Roll ``controller`` out in ``env`` for ``episodes`` episodes, each until terminated or truncated.

    Parameters
    ----------
    env : gymnasium.Env
    controller : PolicyController
    episodes : int, keyword-only
    seed : int or None, keyword-only
        ``env.reset(seed=seed)`` once before the first episode (then the env's generator goes on), as
        gymnasium recommends; ``None`` leaves the env's generator as it is.
    options : dict, optional, keyword-only
        Passed to every ``reset``.

    Returns
    -------
    EpisodeStats
    """
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"run_episodes: episodes must be an integer >= 1, got {episodes!r}")
    returns, lengths, terminated, first, last = [], [], [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed if k == 0 else None, options=options)
        first.append(controller.state(obs)[0])
        total, steps, done = 0.0, 0, (False, False)
        while not any(done):
            obs, reward, term, trunc, _ = env.step(controller(obs))
            total, steps, done = total + float(reward), steps + 1, (term, trunc)
        returns.append(total)
        lengths.append(steps)
        terminated.append(bool(done[0]))
        last.append(controller.state(obs)[0])
    return EpisodeStats(np.array(returns), np.array(lengths), np.array(terminated), np.array(first), np.array(last))
