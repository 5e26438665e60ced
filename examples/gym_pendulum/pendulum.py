"""Gymnasium's Pendulum-v1 (gymnasium/envs/classic_control/pendulum.py) as an nldpc plant.

State ``x = (theta, theta_dot)``, ``theta = 0`` upright; input the torque ``u``. One step of
``dt = 0.05`` s exactly as gymnasium computes it::

    theta_dot+ = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt, -8, 8)
    theta+     = theta + theta_dot+ dt

with ``g = 10``, ``m = l = 1``. Gymnasium clips the torque to ``[-2, 2]`` inside ``step``; here that
is the input constraint ``|u| <= 2`` of the config (the policy saturates into it), so the model
takes ``u`` as given. Gymnasium keeps ``theta`` unwrapped and prices the wrapped angle
(``angle_normalize``); its observation ``(cos, sin, theta_dot)`` does not see the wrap. With
``wrap = True`` the model wraps ``theta`` into ``[-pi, pi)`` after each step, so the state is what
the reward prices: ``theta^2 + 0.1 theta_dot^2 + 0.001 u^2`` is then the config's stage cost
``Q_x = diag(1, 0.1)``, ``Q_u = 0.001``, and the reward is minus it.

:func:`make_plant_cos_sin` is the same pendulum in the coordinates of gymnasium's observation,
``x = (cos(theta) - 1, sin(theta), theta_dot)`` (origin upright): smooth, with no wrap, and
``x' diag(q, q, 0.1) x = 2 q (1 - cos(theta)) + 0.1 theta_dot^2``, a smooth stand-in for
``theta^2`` that training through long swing-up rollouts can follow (``2 (1 - cos) = theta^2``
to second order). ``(cos, sin)`` is projected onto the unit circle before each step, so any state
of the box is a valid start.
"""

from __future__ import annotations

import math

import torch

import nldpc


def make_plant(g: float = 10.0, m: float = 1.0, l: float = 1.0, dt: float = 0.05, max_speed: float = 8.0,  # noqa: E741
               wrap: bool = True) -> nldpc.FunctionPlant:
    """The Pendulum-v1 step as a batched torch function (see the module docstring)."""

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th, thdot = x[:, 0], x[:, 1]
        thdot = torch.clamp(thdot + (3 * g / (2 * l) * torch.sin(th) + 3.0 / (m * l**2) * u[:, 0]) * dt,
                            -max_speed, max_speed)
        th = th + thdot * dt
        if wrap:  # ((th + pi) mod 2 pi) - pi, gymnasium's angle_normalize
            th = torch.remainder(th + math.pi, 2 * math.pi) - math.pi
        return torch.stack([th, thdot], dim=1)

    return nldpc.FunctionPlant(step, nx=2, nu=1)


def make_plant_cos_sin(g: float = 10.0, m: float = 1.0, l: float = 1.0, dt: float = 0.05,  # noqa: E741
                       max_speed: float = 8.0) -> nldpc.FunctionPlant:
    """The Pendulum-v1 step in ``(cos(theta) - 1, sin(theta), theta_dot)`` (see the module docstring)."""

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        c, s, thdot = x[:, 0] + 1.0, x[:, 1], x[:, 2]
        r = torch.sqrt(c * c + s * s).clamp_min(1e-9)
        c, s = c / r, s / r
        thdot = torch.clamp(thdot + (3 * g / (2 * l) * s + 3.0 / (m * l**2) * u[:, 0]) * dt, -max_speed, max_speed)
        dc, ds = torch.cos(thdot * dt), torch.sin(thdot * dt)  # theta+ = theta + theta_dot+ dt, as a rotation
        return torch.stack([c * dc - s * ds - 1.0, s * dc + c * ds, thdot], dim=1)

    return nldpc.FunctionPlant(step, nx=3, nu=1)
