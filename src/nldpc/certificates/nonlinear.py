"""The closed loop ``F(x) = f(x, pi(x))`` of a nonlinear plant, for the formal verifier.

:class:`NonlinearClosedLoopModel` has the interface of
:class:`~nldpc.certificates.networks.ClosedLoopModel` (``step(xb) -> (raw, u, F)``, ``policy``,
``nx``), so the branch and bound of :mod:`~nldpc.certificates.search` proves conditions (a)-(d)
of :func:`~nldpc.certificates.verify_region` unchanged. The plant's part is the bound
propagation through its traced ``step`` (:mod:`~nldpc.certificates.traced`), fed with the
policy's bounds of the first action over the same cells, so the correlation between ``x`` and
``u = pi(x)`` is kept.

Operating points: the problem lives in deviation coordinates (a
:class:`~nldpc.plants.continuous.ContinuousPlant` in physical coordinates shifts by its stored
``x_e``, ``u_e`` and subtracts the stored round-off residual; a
:class:`~nldpc.plants.operating_point.ShiftedPlant` likewise). Those shifts are part of ``step``
and so of the traced graph: the verifier proves exactly the function training used.

What the proof covers: the real-arithmetic closed loop with the policy's stored weights and the
plant's step as traced, its constants as stored. The ball ``|x|_inf <= r`` is closed by
:func:`~nldpc.certificates.local_nonlinear.nonlinear_local_stability` (``F(0) = 0`` proven exactly
and an interval enclosure of the closed loop's Jacobian near 0); where that fails the
certificate says so and convergence is proven only to the smallest verified sublevel set that
contains the ball (``{V <= ultimate_level}``), not to the origin itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..nn.policy import MLPPolicy
from ..plants.base import Plant
from .bounds import LinBounds
from .networks import ClosedLoopModel, PolicyModel, UnsupportedModelError, _hook_free, check_linear_plant
from .networks import closed_loop_model as linear_closed_loop_model
from .traced import TracedStep, trace_step

__all__ = ["NonlinearClosedLoopModel", "closed_loop_model", "nonlinear_closed_loop_model", "step_enclosure"]

F64 = torch.float64


@dataclass(frozen=True, eq=False)
class NonlinearClosedLoopModel:
    """``F(x) = step(x, u0(x))`` with the plant's traced step and the policy's first action."""

    traced: TracedStep
    policy: PolicyModel
    plant_rtol: float = 0.0
    #: The branch and bound bounds ``4 x 1024`` cells at once: the traced graph's hundreds of small
    #: tensor ops cost mostly call overhead, which a larger batch amortizes (PVTOL's RK4 step,
    #: one thread: 0.24 ms per cell in chunks of 1024, 0.15 ms in chunks of 4096, 0.16 in 8192).
    chunk_scale: int = 4

    @property
    def nx(self) -> int:
        return self.traced.nx

    def step(self, xb: LinBounds) -> tuple[LinBounds, LinBounds, LinBounds]:
        """``(raw, u, F)``: bounds of the unsaturated and applied input and of the next state."""
        raw, u = self.policy.bounds(xb)
        return raw, u, self.traced.bounds(xb, u)

    def plant_enclosure(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Enclosure of the traced step at the points ``(x, u)`` (see :func:`step_enclosure`)."""
        return step_enclosure(self, x, u)


def closed_loop_model(plant: Plant, policy: MLPPolicy, *, plant_rtol: float | None = None
                      ) -> ClosedLoopModel | NonlinearClosedLoopModel:
    """The verifier's view of the closed loop ``x+ = f(x, pi(x))``.

    A stock :class:`~nldpc.LinearPlant` (its own ``step``, plain ``A`` and ``B``) gets the exact
    linear model (:func:`nldpc.certificates.networks.closed_loop_model`, unchanged); any other
    plant, a ``LinearPlant`` subclass with its own ``step`` included, gets the bound propagation
    through its traced step, or an :class:`UnsupportedModelError` naming the op and source line.

    Parameters
    ----------
    plant : Plant
    policy : MLPPolicy
    plant_rtol : float, optional, keyword-only
        Relative radius of a linear plant's matrices (see the linear model); a traced plant's
        constants are taken as stored.
    """
    try:
        check_linear_plant(plant)
    except UnsupportedModelError:
        return nonlinear_closed_loop_model(plant, policy)
    return linear_closed_loop_model(plant, policy, plant_rtol=plant_rtol)


def nonlinear_closed_loop_model(plant: Plant, policy: MLPPolicy) -> NonlinearClosedLoopModel:
    """Trace ``plant.step`` and model the policy (refusing what is not modelled, with the reason)."""
    if not isinstance(plant, torch.nn.Module) or not hasattr(plant, "step"):
        raise UnsupportedModelError(f"plant: expected an nldpc.Plant with a step(x, u), got {type(plant).__name__}")
    for attr in ("nx", "nu"):
        if not isinstance(getattr(plant, attr, None), int):
            raise UnsupportedModelError(f"plant.{attr}: expected an integer, got {getattr(plant, attr, None)!r}")
    _hook_free(plant, "plant")
    pol = PolicyModel.from_module(policy)
    if pol.nx != plant.nx or pol.nu != plant.nu:
        raise UnsupportedModelError(
            f"policy: maps {pol.nx} states to {pol.nu} inputs, the plant has nx = {plant.nx}, nu = {plant.nu}")
    cl = NonlinearClosedLoopModel(trace_step(plant), pol)
    zero = torch.zeros(1, plant.nx, dtype=F64)
    cl.step(LinBounds.cells(zero, zero))  # every op of the graph met once: refusals happen here, early
    return cl


def step_enclosure(cl: NonlinearClosedLoopModel, x: torch.Tensor, u: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigorous enclosure ``(lo, hi)``, each ``(M, nx)``, of the traced step at the points ``(x, u)``."""
    x, u = x.to(F64), u.to(F64)
    xb = LinBounds.cells(x, torch.zeros_like(x))
    M, n = x.shape
    C = torch.zeros(u.shape[1], n + 1, M, dtype=F64)
    C[:, n] = u.T
    ub = LinBounds(C, torch.zeros_like(C))
    lo, hi = cl.traced.bounds(xb, ub).concretize()
    return lo.T, hi.T
