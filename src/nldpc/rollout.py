"""Batched rollouts of plant and policy.

* closed loop: ``u_k = [pi(x_k)]_0`` (receding horizon, as deployed);
* open loop: ``[u_0 .. u_{N-1}] = pi(x_0)`` applied without feedback (the paper's training graph).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from .nn.policy import MLPPolicy
from .plants.base import Plant

__all__ = ["Trajectory", "closed_loop", "open_loop", "closed_loop_jacobian"]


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
    act = policy.step_function() if hasattr(policy, "step_function") else policy.first_action
    for _ in range(steps):
        u = act(x)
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


def closed_loop_jacobian(problem, policy: torch.nn.Module) -> np.ndarray:
    """``M = A + B d[pi(x)]_0/dx`` at the origin (float64 autograd), shape ``(nx, nx)``."""
    A, B = problem.plant.linearization()
    pol = copy.deepcopy(policy).double().eval()
    J = torch.autograd.functional.jacobian(lambda x: pol.first_action(x)[0],
                                           torch.zeros(1, problem.nx, dtype=torch.float64))
    return A + B @ J.reshape(problem.nu, problem.nx).numpy()
