"""Torque-limited inverted pendulum (suite plant file).

States (theta, omega) in rad, rad/s with theta = 0 upright; input the torque tau in N m.
``m l^2 theta'' = m g l sin(theta) - b omega + tau``, RK4 over each control interval.
With |tau| <= 6 N m < m g l the motor cannot hold the pendulum beyond about 0.66 rad: the
input bound is active for the larger initial states of the region.
"""

import torch

import nldpc


def make_plant(dt=0.05, m=1.0, length=1.0, g=9.81, b=0.1):
    inertia = m * length**2

    def f(x, u):
        th, om = x[:, 0], x[:, 1]
        return torch.stack([om, (m * g * length * torch.sin(th) - b * om + u[:, 0]) / inertia], dim=-1)

    return nldpc.ContinuousPlant(f, nx=2, nu=1, dt=dt, substeps=2, method="rk4")
