"""From a :class:`~nldpc.run.config.PlantConfig` to a plant in deviation coordinates.

:func:`plant_from_config` builds every plant type of the config with its operating point
and physical-unit metadata, and checks, before any training: the fields that apply to
the type, the dimensions of ``x_e``, ``u_e``, names and units, that a user plant is
batched and differentiable (a probe call), and that ``f(0, 0) = 0`` after shifting.
:func:`shift_constraints` moves bounds given in physical units to deviation coordinates.
"""

from __future__ import annotations

import math

import torch

from ..plants.base import LinearPlant, Plant
from ..plants.continuous import ContinuousLinearPlant
from ..plants.operating_point import OperatingPoint, ShiftedPlant, attach_operating_point, operating_point_of
from ..plants.pvtol import PVTOLParameters, pvtol_linear_plant, pvtol_nonlinear_plant
from ..sets import Box
from .config import ConfigError, PlantConfig

__all__ = ["plant_from_config", "shift_constraints"]


def plant_from_config(pc: PlantConfig) -> Plant:
    """The plant of a ``[plant]`` section.

    Parameters
    ----------
    pc : PlantConfig

    Returns
    -------
    Plant
        ``step(x: (batch, nx), u: (batch, nu)) -> (batch, nx)`` in deviation coordinates,
        with ``f(0, 0) = 0`` and an attached :class:`~nldpc.plants.operating_point.OperatingPoint`.

    Raises
    ------
    ConfigError
        Naming the field, the problem and the fix.
    """
    try:
        _check_fields(pc)
        plant = _make_plant(pc)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(str(exc)) from None
    _check_origin(plant, pc)
    return plant


_APPLIES = {
    "linear": {"A", "B", "dt", "x_e", "u_e"},
    "continuous_linear": {"A", "B", "dt", "discretization", "x_e", "u_e"},
    "pvtol": {"kwargs", "dt", "discretization", "x_e"},
    "pvtol_nonlinear": {"kwargs", "dt", "discretization", "substeps", "x_e", "u_e"},
    "python": {"factory", "factory_sha256", "kwargs", "dt", "discretization", "x_e", "u_e"},
}
_OPTIONAL = ("A", "B", "factory", "factory_sha256", "dt", "discretization", "substeps")
_DISCRETIZATIONS = {"continuous_linear": ("zoh", "euler"), "pvtol": ("zoh", "euler"),
                    "pvtol_nonlinear": ("rk4", "euler"), "python": ("zoh", "euler")}


def _check_fields(pc) -> None:
    applies = _APPLIES[pc.type]
    for name in (*_OPTIONAL, "kwargs", "x_e", "u_e"):
        value = getattr(pc, name)
        if value not in (None, {}) and name not in applies:
            raise ConfigError(
                f"plant.{name} does not apply to type = {pc.type!r} (it uses: {', '.join(sorted(applies))}); "
                "remove it or change plant.type"
            )
    if pc.dt is not None and not (math.isfinite(pc.dt) and pc.dt > 0):
        raise ConfigError(f"plant.dt: expected the sampling time in seconds, a number > 0, got {pc.dt!r}")
    sha = pc.factory_sha256
    if sha is not None and not (len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise ConfigError(f"plant.factory_sha256: expected 64 lowercase hex digits (a SHA-256), got {sha!r}")
    if pc.substeps is not None and pc.substeps < 1:
        raise ConfigError(f"plant.substeps: expected an integer >= 1, got {pc.substeps!r}")
    allowed = _DISCRETIZATIONS.get(pc.type)
    if pc.discretization is not None and allowed is not None and pc.discretization not in allowed:
        raise ConfigError(
            f"plant.discretization = {pc.discretization!r} does not apply to type = {pc.type!r}; "
            f"expected one of {', '.join(map(repr, allowed))}"
        )


def _operating_point(pc, nx: int, nu: int, default: OperatingPoint | None = None) -> OperatingPoint:
    base = default or OperatingPoint.create(nx, nu)
    given = {k: getattr(pc, k) for k in ("state_names", "state_units", "input_names", "input_units")}
    return OperatingPoint.create(
        nx, nu, x_e=base.x_e if pc.x_e is None else pc.x_e, u_e=base.u_e if pc.u_e is None else pc.u_e,
        **{k: getattr(base, k) if v is None else v for k, v in given.items()},
    )


def _attach_if_given(plant: Plant, pc) -> Plant:
    """Attach the config's operating point, names and units where the config gives any.

    Without them the plant keeps what it has (a factory may attach its own); readers fall
    back to zeros and unknown units.
    """
    fields = ("x_e", "u_e", "state_names", "state_units", "input_names", "input_units")
    if all(getattr(pc, k) is None for k in fields):
        return plant
    base = getattr(plant, "operating_point", None)
    return attach_operating_point(plant, _operating_point(pc, plant.nx, plant.nu, base))


def _make_plant(pc) -> Plant:
    if pc.type in ("linear", "continuous_linear"):
        if pc.A is None or pc.B is None:
            raise ConfigError(f"plant: type = {pc.type!r} needs both A and B")
        if pc.type == "linear":
            plant = LinearPlant(pc.A, pc.B)
            if pc.dt is not None:
                plant.dt = pc.dt
        else:
            if pc.dt is None:
                raise ConfigError("plant.dt: type = 'continuous_linear' needs the sampling time dt in seconds")
            plant = ContinuousLinearPlant(pc.A, pc.B, dt=pc.dt, method=pc.discretization or "zoh")
        return _attach_if_given(plant, pc)
    if pc.type in ("pvtol", "pvtol_nonlinear"):
        try:
            params = PVTOLParameters(**pc.kwargs)
        except TypeError as exc:
            raise ConfigError(f"plant.kwargs: {exc}; the PVTOL parameters are m, J, r, g, c") from None
        dt = 0.2 if pc.dt is None else pc.dt
        if pc.type == "pvtol":
            plant = pvtol_linear_plant(dt=dt, discretization=pc.discretization or "zoh", x_e=pc.x_e, params=params)
        else:
            plant = pvtol_nonlinear_plant(dt=dt, substeps=pc.substeps or 4, discretization=pc.discretization or "rk4",
                                          x_e=pc.x_e, u_e=pc.u_e, params=params)
        return attach_operating_point(plant, _operating_point(pc, 6, 2, plant.operating_point))
    from ..plants.base import probe_step
    from ..plants.user import load_user_plant

    plant = load_user_plant(pc.factory, pc.kwargs, dt=pc.dt, discretization=pc.discretization,
                            sha256=pc.factory_sha256)
    _check_sampling(pc, plant)
    shift = pc.x_e is not None or pc.u_e is not None
    default = getattr(plant, "operating_point", None)
    op = _operating_point(pc, plant.nx, plant.nu, None if shift else default)
    try:
        probe_step(plant.step, plant.nx, plant.nu, what=f"the plant's step(x, u) from {pc.factory}",
                   x_offset=op.x_e if shift else None, u_offset=op.u_e if shift else None)
    except ValueError as exc:
        raise ConfigError(f"plant.factory: {exc}") from None
    if not shift:
        return _attach_if_given(plant, pc)
    if isinstance(plant, LinearPlant):
        # A linear map acts on deviations with the same matrices; (x_e, u_e) must be its equilibrium.
        ShiftedPlant(plant, op)  # raises if A x_e + B u_e != x_e
        return attach_operating_point(plant, op)
    return ShiftedPlant(plant, op)


def _check_sampling(pc, plant: Plant) -> None:
    """``plant.dt`` and ``plant.discretization`` of a user plant must agree with what the factory built."""
    have_dt, have_method = getattr(plant, "dt", None), getattr(plant, "method", None)
    if pc.dt is not None and (have_dt is None or not math.isclose(float(have_dt), pc.dt)):
        raise ConfigError(
            f"plant.dt = {pc.dt} does not apply: {pc.factory} built a plant with sampling time {have_dt}; "
            "plant.dt only discretizes a continuous-time control.StateSpace (pass other sampling times to "
            "your factory through plant.kwargs)"
        )
    if pc.discretization is not None and have_method != pc.discretization:
        raise ConfigError(
            f"plant.discretization = {pc.discretization!r} does not apply: {pc.factory} built a plant with "
            f"discretization {have_method!r}; it only applies to a continuous-time control.StateSpace"
        )


def _check_origin(plant: Plant, pc) -> None:
    with torch.no_grad():
        f00 = plant.step(torch.zeros(1, plant.nx), torch.zeros(1, plant.nu))[0]
    if not torch.allclose(f00, torch.zeros_like(f00), atol=1e-6):
        fix = ("give its operating point in physical units as plant.x_e and plant.u_e (the library shifts the "
               "model so that it is the origin)" if pc.x_e is None and pc.u_e is None
               else "plant.x_e and plant.u_e must be an equilibrium of the model")
        raise ConfigError(
            f"plant: f(0, 0) = {[round(v, 6) for v in f00.tolist()]} is not the origin, so the origin is not an "
            f"equilibrium of the learning problem; {fix}"
        )


def shift_constraints(pc: PlantConfig, plant: Plant, state_set: Box, input_set: Box,
                      terminal: Box | None) -> tuple[Box, Box, Box | None]:
    """The constraint boxes in deviation coordinates.

    With ``pc.constraints_in = "physical"`` the boxes of ``[constraints]`` are read in
    physical units and shifted by the plant's ``x_e``, ``u_e``; otherwise they are returned
    as they are.

    Raises
    ------
    ConfigError
        If the operating point lies outside a physical box.
    """
    if pc.constraints_in != "physical":
        return state_set, input_set, terminal
    op = operating_point_of(plant)
    try:
        return (op.box_to_deviation(state_set, kind="state"), op.box_to_deviation(input_set, kind="input"),
                None if terminal is None else op.box_to_deviation(terminal, kind="state"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
