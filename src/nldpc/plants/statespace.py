"""python-control interop (optional extra ``pip install 'nldpc[control]'``).

:func:`plant_from_statespace` turns a ``control.StateSpace`` into an nldpc plant:
a continuous-time system (``dt = 0``) is discretized here with the given sampling
time (exact zero-order hold by default), a discrete-time system (``dt > 0`` or
``dt = True``) is used as it is. Only ``A`` and ``B`` matter (the policy has full
state feedback); the system's state and input labels become the plant's names.
"""

from __future__ import annotations

import numpy as np

from .base import LinearPlant, Plant
from .continuous import ContinuousLinearPlant
from .operating_point import OperatingPoint, attach_operating_point

__all__ = ["plant_from_statespace", "statespace_from_plant", "is_statespace"]


def _control():
    try:
        import control
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError(
            "python-control is needed for StateSpace interop: pip install 'nldpc[control]'"
        ) from None
    return control


def is_statespace(obj) -> bool:
    """Whether ``obj`` is a ``control.StateSpace`` (without importing python-control)."""
    return any(c.__name__ == "StateSpace" and c.__module__.startswith("control") for c in type(obj).__mro__)


def plant_from_statespace(sys, *, dt: float | None = None, method: str = "zoh", x_e=None, u_e=None,
                          state_units=None, input_units=None) -> LinearPlant:
    """Plant from a ``control.StateSpace``.

    Parameters
    ----------
    sys : control.StateSpace
        Continuous (``sys.dt == 0``) or discrete (``sys.dt > 0`` or ``True``) time.
    dt : float, optional, keyword-only
        Sampling time in seconds; required for a continuous system, and must equal
        ``sys.dt`` (when that is a number) for a discrete one.
    method : {"zoh", "euler"}, keyword-only
        Discretization of a continuous system.
    x_e, u_e : array_like, optional, keyword-only
        Operating point in physical units, for a system that is the linearization there.
    state_units, input_units : sequence of str, optional, keyword-only

    Returns
    -------
    LinearPlant
        A :class:`~nldpc.plants.continuous.ContinuousLinearPlant` for a continuous system; ``plant.dt``
        is the sampling time (``None`` for a discrete system with unspecified ``dt = True``).

    Raises
    ------
    TypeError
        If ``sys`` is not a StateSpace.
    ValueError
        If the timebase is unspecified, ``dt`` is missing or contradicts ``sys.dt``.

    Examples
    --------
    >>> import control  # doctest: +SKIP
    >>> plant = plant_from_statespace(control.ss([[0, 1], [0, 0]], [[0], [1]], [[1, 0]], 0), dt=0.1)  # doctest: +SKIP
    """
    if not is_statespace(sys):
        control = _control()
        hint = " (convert it with control.ss(sys))" if isinstance(sys, control.InputOutputSystem) else ""
        raise TypeError(f"expected a control.StateSpace, got {type(sys).__name__}{hint}")
    A, B = np.asarray(sys.A, dtype=float), np.asarray(sys.B, dtype=float)
    nx, nu = B.shape
    names = {
        "state_names": list(getattr(sys, "state_labels", None) or []) or None,
        "input_names": list(getattr(sys, "input_labels", None) or []) or None,
    }
    op = OperatingPoint.create(nx, nu, x_e=x_e, u_e=u_e, state_units=state_units, input_units=input_units,
                               **names)
    if sys.dt is None:
        raise ValueError(
            "control.StateSpace with an unspecified timebase (dt=None): create it with dt=0 for continuous "
            "time (then pass dt=...) or with its sampling time for discrete time"
        )
    if sys.dt is not True and float(sys.dt) == 0.0:
        if dt is None:
            raise ValueError("continuous-time control.StateSpace: give the sampling time, dt=... seconds")
        return ContinuousLinearPlant(A, B, dt=dt, method=method, operating_point=op)
    sys_dt = None if sys.dt is True else float(sys.dt)
    if dt is not None and sys_dt is not None and not np.isclose(dt, sys_dt):
        raise ValueError(f"discrete-time control.StateSpace has dt = {sys_dt}, but dt = {dt} was given")
    plant = LinearPlant(A, B)
    plant.dt = sys_dt if sys_dt is not None else dt
    return attach_operating_point(plant, op)


def statespace_from_plant(plant: Plant, *, dt: float | None = None):
    """The discrete-time ``control.StateSpace`` ``(A, B, I, 0)`` of a plant's linearization at the origin.

    Parameters
    ----------
    plant : Plant
    dt : float, optional, keyword-only
        Sampling time; defaults to ``plant.dt`` (``True``, unspecified, when absent).

    Returns
    -------
    control.StateSpace
    """
    control = _control()
    A, B = plant.linearization()
    nx, nu = B.shape
    step = dt if dt is not None else getattr(plant, "dt", None)
    kw = {}
    if getattr(plant, "state_names", None):
        kw = {"states": list(plant.state_names), "inputs": list(plant.input_names)}
    return control.ss(A, B, np.eye(nx), np.zeros((nx, nu)), True if step is None else step, **kw)
