"""Nonlinear cart-pole (suite plant file).

States (x, theta, xdot, thetadot) in m, rad, m/s, rad/s with theta = 0 upright; input the
horizontal force F in N. The classical frictionless equations (Barto, Sutton & Anderson 1983)
with cart mass 1 kg, pole mass 0.1 kg, half-length 0.5 m; RK4 over each 0.05 s interval.
"""

import torch

import nldpc


def make_plant(dt=0.05, m_cart=1.0, m_pole=0.1, half_length=0.5, g=9.81):
    total = m_cart + m_pole

    def f(x, u):
        th, xd, thd = x[:, 1], x[:, 2], x[:, 3]
        s, c = torch.sin(th), torch.cos(th)
        tmp = (u[:, 0] + m_pole * half_length * thd**2 * s) / total
        thdd = (g * s - c * tmp) / (half_length * (4.0 / 3.0 - m_pole * c**2 / total))
        xdd = tmp - m_pole * half_length * thdd * c / total
        return torch.stack([xd, thd, xdd, thdd], dim=-1)

    return nldpc.ContinuousPlant(f, nx=4, nu=1, dt=dt, substeps=2, method="rk4")
