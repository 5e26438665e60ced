"""Magnetic levitation in physical units (suite plant file), operating point away from the origin.

States (y, v): the air gap in m (positive downward from the magnet) and its rate in m/s;
input the coil current i in A. ``m y'' = m g - k (i / y)^2``: the ball hangs at the gap
y_e = 0.01 m with i_e = y_e sqrt(m g / k) = 0.7 A; the open loop is unstable (a pole near
+44 rad/s). The model is written in physical units; the config gives the bounds in physical units
(constraints_in = "physical").
RK4 with 4 substeps over each 5 ms interval. The factory attaches the operating point (it
computes i_e from the parameters); the library integrates the model around it.
"""

import math

import torch

import nldpc
from nldpc.plants.operating_point import OperatingPoint


def make_plant(dt=0.005, m=0.05, g=9.81, k=1e-4, gap=0.01):
    def f(x, u):
        y, v = x[:, 0], x[:, 1]
        return torch.stack([v, g - (k / m) * (u[:, 0] / y) ** 2], dim=-1)

    op = OperatingPoint.create(2, 1, x_e=[gap, 0.0], u_e=[gap * math.sqrt(m * g / k)],
                               state_names=("y", "v"), state_units=("m", "m/s"),
                               input_names=("i",), input_units=("A",))
    return nldpc.ContinuousPlant(f, nx=2, nu=1, dt=dt, substeps=4, method="rk4", operating_point=op)
