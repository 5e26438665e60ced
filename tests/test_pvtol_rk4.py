"""The nonlinear PVTOL's RK4 step with its hand-written reverse pass (nldpc.plants.pvtol_rk4)."""

import pytest
import torch

import nldpc
from nldpc.plants.continuous import ContinuousPlant
from nldpc.plants.pvtol import HoverPVTOLPlant


def _plain(plant, x, u):
    """The step as the generic ContinuousPlant computes it (autograd through every operation)."""
    return ContinuousPlant.step(plant, x, u)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("substeps", [1, 4])
def test_values_are_the_formulas_to_rounding_and_gradients_agree(dtype, substeps):
    plant = nldpc.pvtol_nonlinear_plant(substeps=substeps)
    assert isinstance(plant, HoverPVTOLPlant)
    torch.manual_seed(0)
    x0 = (torch.randn(300, 6) * 0.8).to(dtype)
    x0[:, 2] *= 3.0  # angles well away from hover, where sin and cos matter
    u0 = (torch.randn(300, 2) * 3.0).to(dtype)
    out = []
    for step in (plant.step, lambda x, u: _plain(plant, x, u)):
        x, u = x0.clone().requires_grad_(), u0.clone().requires_grad_()
        y = x
        for _ in range(5):  # a short rollout: the input reused, the states chained
            y = step(y, u)
        w = torch.linspace(-1, 1, 6, dtype=dtype)
        gx, gu = torch.autograd.grad((y * w).sum() + (y[:, 2] ** 2).sum(), (x, u))
        out.append((y.detach(), gx, gu))
    (y1, gx1, gu1), (y2, gx2, gu2) = out
    # The transposed layout sums the products in another order: the formula's values to rounding.
    scale = y2.abs().max()
    eps = torch.finfo(dtype).eps
    assert (y1 - y2).abs().max() <= 64 * eps * scale
    with torch.no_grad():  # the no-gradient path (dev pass, mining, evaluation) gives those values bit for bit
        y3 = x0
        for _ in range(5):
            y3 = plant.step(y3, u0)
    assert torch.equal(y3, y1)
    tol = {"rtol": 2e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-11, "atol": 1e-12}
    torch.testing.assert_close(gx1, gx2, **tol)
    torch.testing.assert_close(gu1, gu2, **tol)


def test_gradcheck_against_finite_differences():
    plant = nldpc.pvtol_nonlinear_plant()
    torch.manual_seed(1)
    x = (torch.randn(5, 6, dtype=torch.float64) * 1.5).requires_grad_()
    u = (torch.randn(5, 2, dtype=torch.float64) * 2.0).requires_grad_()
    assert torch.autograd.gradcheck(plant.step, (x, u))


def test_the_transposed_layout_runs_on_plain_tensors_and_the_function_where_gradients_are_recorded(monkeypatch):
    """No gradients: the transposed interval; recorded gradients: the Function; Euler: the formula."""
    from nldpc.plants import pvtol, pvtol_rk4

    calls = []
    real, real_t = pvtol_rk4.HoverRK4.apply, pvtol.rk4_transposed
    monkeypatch.setattr(pvtol_rk4.HoverRK4, "apply", lambda *a: calls.append("function") or real(*a))
    monkeypatch.setattr(pvtol, "rk4_transposed", lambda *a: calls.append("transposed") or real_t(*a))
    x, u = torch.randn(4, 6), torch.randn(4, 2)
    plant = nldpc.pvtol_nonlinear_plant()
    with torch.no_grad():
        plant.step(x.requires_grad_(), u)
    plant.step(x.detach(), u)
    assert calls == ["transposed", "transposed"]
    calls.clear()
    nldpc.pvtol_nonlinear_plant(discretization="euler").step(x.requires_grad_(), u)
    assert calls == []
    plant.step(x, u)
    assert calls == ["function"]


def test_linearization_and_the_verifiers_trace_are_unchanged():
    """The Jacobians at hover (autograd through the fast path) are the plain step's; fx traces the
    plain formula (no autograd.Function in the graph)."""
    from nldpc.certificates.traced import trace_step

    plant = nldpc.pvtol_nonlinear_plant()
    A, B = plant.linearization()
    x0, u0 = torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64)
    A2, B2 = torch.autograd.functional.jacobian(lambda x, u: _plain(plant.double(), x, u), (x0, u0))
    torch.testing.assert_close(torch.as_tensor(A), A2[0, :, 0].float().double(), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(torch.as_tensor(B), B2[0, :, 0].float().double(), rtol=1e-6, atol=1e-7)
    traced = trace_step(plant.float())
    assert not any("HoverRK4" in str(n.target) for n in traced.graph.nodes)
    assert any(n.target is torch.sin for n in traced.graph.nodes)
