"""A torque-limited inverted pendulum, as a user plant file (only documented torch ops).

States ``(theta, omega)``: angle from upright (rad) and angular velocity (rad/s); input the
torque ``u`` (N m). With ``m l^2 = inertia``::

    inertia * theta'' = m g l sin(theta) - b omega + u

integrated with RK4 over each control interval. The torque limit is the config's input box
(``constraints.u_min``/``u_max``); with ``|u| <= 6`` and ``m g l = 9.81`` the pendulum can be
held only within ``|theta| <= asin(6 / 9.81) = 0.66`` rad, so the region of attraction is a
genuinely nonlinear set. Upright is the equilibrium: ``f(0, 0) = 0``.

Config: ``plant = { type = "python", factory = "examples/pendulum.py:make_plant" }``
(see ``configs/pendulum.toml``).
"""

import torch

import nldpc


def make_plant(*, mgl: float = 9.81, damping: float = 0.5, inertia: float = 1.0, dt: float = 0.05,
               substeps: int = 2) -> nldpc.Plant:
    """The pendulum as an :class:`nldpc.ContinuousPlant` (RK4, ``substeps`` per interval of ``dt`` s)."""

    def f(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        theta, omega = x[:, 0], x[:, 1]
        alpha = (mgl * torch.sin(theta) - damping * omega + u[:, 0]) / inertia
        return torch.stack([omega, alpha], dim=-1)

    return nldpc.ContinuousPlant(f, nx=2, nu=1, dt=dt, substeps=substeps, method="rk4", coordinates="deviation")
