"""Plants ``x_{k+1} = f(x_k, u_k)``: discrete, continuous (ZOH / RK4), PVTOL, user code, python-control.

Every plant is a batched, differentiable ``step(x: (batch, nx), u: (batch, nu)) -> (batch, nx)``
in deviation coordinates, with an :class:`~nldpc.plants.operating_point.OperatingPoint` for physical
units. Nothing here knows about configs, training or run folders.
"""

from __future__ import annotations

from .base import FunctionPlant, LinearPlant, Plant, plant_dtype, probe_step
from .continuous import ContinuousLinearPlant, ContinuousPlant, discretize_linear, integrate
from .operating_point import OperatingPoint, ShiftedPlant, attach_operating_point, operating_point_of
from .pvtol import PVTOLParameters, pvtol_dynamics, pvtol_linear_plant, pvtol_linearization, pvtol_nonlinear_plant
from .statespace import plant_from_statespace, statespace_from_plant
from .user import PlantCodeError, load_user_plant

__all__ = [
    "Plant", "LinearPlant", "FunctionPlant", "plant_dtype", "probe_step",
    "ContinuousLinearPlant", "ContinuousPlant", "discretize_linear", "integrate",
    "OperatingPoint", "ShiftedPlant", "attach_operating_point", "operating_point_of",
    "PVTOLParameters", "pvtol_dynamics", "pvtol_linear_plant", "pvtol_linearization", "pvtol_nonlinear_plant",
    "plant_from_statespace", "statespace_from_plant", "PlantCodeError", "load_user_plant",
]
