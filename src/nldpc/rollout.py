"""Batched rollouts of plant and policy.

* closed loop: ``u_k = [pi(x_k)]_0`` (receding horizon, as deployed);
* open loop: ``[u_0 .. u_{N-1}] = pi(x_0)`` applied without feedback (the paper's training graph).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .plants import Plant
from .policy import MLPPolicy

__all__ = ["Trajectory", "closed_loop", "open_loop"]


@dataclass(frozen=True)
class Trajectory:
    """States ``x: (batch, T+1, nx)`` and inputs ``u: (batch, T, nu)``."""

    x: torch.Tensor
    u: torch.Tensor

    @property
    def steps(self) -> int:
        return self.u.shape[1]


def closed_loop(plant: Plant, policy: MLPPolicy, x0: torch.Tensor, steps: int) -> Trajectory:
    """Roll out the receding-horizon closed loop ``x_{k+1} = f(x_k, [pi(x_k)]_0)``.

    Parameters
    ----------
    plant, policy
    x0 : Tensor, shape (batch, nx)
    steps : int

    Returns
    -------
    Trajectory
    """
    xs, us = [x0], []
    x = x0
    for _ in range(steps):
        u = policy.first_action(x)
        x = plant.step(x, u)
        xs.append(x)
        us.append(u)
    return Trajectory(torch.stack(xs, 1), torch.stack(us, 1))


def open_loop(plant: Plant, policy: MLPPolicy, x0: torch.Tensor) -> Trajectory:
    """Apply the whole predicted sequence ``pi(x0)`` of length ``N`` without feedback."""
    U = policy(x0)
    xs, x = [x0], x0
    for k in range(U.shape[1]):
        x = plant.step(x, U[:, k])
        xs.append(x)
    return Trajectory(torch.stack(xs, 1), U)
