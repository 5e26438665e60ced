"""The branch and bound's split rule (``split="smear"`` against ``"widest"``): which side is halved,
and that either rule gives the same sound answer."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

import conftest
import nldpc
from nldpc.certificates.networks import QuadraticModel, closed_loop_model
from nldpc.certificates.search import _Search, search_level

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")


def kinked_search(rule: str) -> _Search:
    """A search whose policy has one first-layer unit with its kink on the line x_2 = 1."""
    pol = SimpleNamespace(layers=((torch.tensor([[0.0, 2.0]], dtype=F64), torch.tensor([-2.0], dtype=F64)),))
    lo, hi = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
    return _Search(SimpleNamespace(policy=pol), SimpleNamespace(), lo, hi, exempt=0.1, margin=0.0,
                   input_box=None, state_box=None, split_rule=rule)


def cut_dims(S: _Search, lo, hi) -> list[int]:
    clo, chi, ok = S.split(torch.tensor(lo, dtype=F64), torch.tensor(hi, dtype=F64))
    assert bool(ok.all())
    m = len(lo)
    # The children partition the parent: they differ from it on one side each, at the same cut.
    return [int(torch.nonzero(chi[i] != torch.tensor(hi[i], dtype=F64)).item()) for i in range(m)] + \
        [int(torch.nonzero(clo[m + i] != torch.tensor(lo[i], dtype=F64)).item()) for i in range(m)]


def test_smear_halves_the_side_that_crosses_a_kink():
    # Cell 1: wide in x_1, the kink x_2 = 1 crosses it -> smear cuts x_2, widest cuts x_1.
    # Cell 2: the kink misses it -> both cut the widest side. Cell 3: the kink's side is a sliver
    # (0.2 against 8) -> the widest side after all.
    lo = [[0.5, 0.5], [0.5, 2.0], [0.5, 0.9]]
    hi = [[2.5, 1.5], [2.5, 2.5], [8.5, 1.1]]
    assert cut_dims(kinked_search("smear"), lo, hi) == [1, 0, 0] * 2
    assert cut_dims(kinked_search("widest"), lo, hi) == [0, 0, 0] * 2


def test_split_rule_must_be_known():
    with pytest.raises(ValueError, match="split: expected one of"):
        kinked_search("largest")


def test_both_rules_prove_the_same_sound_level():
    """A saturated ReLU residual policy on the double integrator: the two rules refine different cells
    but converge to the same level within rtol, and no sampled state below it violates the decrease."""
    A, B = np.array(conftest.DI_A), np.array(conftest.DI_B)
    K, P = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
    torch.manual_seed(1)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=2, width=8, activation_name="relu", saturation="clamp", u_lower=[-1.0],
                          u_upper=[1.0], zero_at_origin=True, base_gains=np.asarray(K, float).reshape(1, 1, 2))
    with torch.no_grad():
        pol.net[-1].weight.mul_(0.05)
    pol.eval()
    prob = nldpc.ControlProblem(plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=1.0, Q_u=1.0,
                                state_set=nldpc.Box.symmetric(10.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
                                initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))
    cl = closed_loop_model(prob.plant, pol)
    Vm = QuadraticModel.from_matrix(torch.as_tensor(P, dtype=F64))
    lo, hi = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
    kw = dict(exempt=0.2, margin=0.0, state_box=(lo, hi), time_limit=None, max_cells=400_000, probes=512,
              rtol=1e-2)
    res = {rule: search_level(cl, Vm, lo, hi, split=rule, **kw) for rule in ("widest", "smear")}
    assert {r.status for r in res.values()} == {"converged"}
    a, b = res["widest"].bound, res["smear"].bound
    assert abs(a - b) <= 2e-2 * max(a, b)
    x = torch.rand(400_000, 2, generator=torch.Generator().manual_seed(0), dtype=F64) * 20 - 10
    Pt = torch.as_tensor(P, dtype=F64)
    with torch.no_grad():
        fx = x @ torch.as_tensor(A).T + pol.double().first_action(x) @ torch.as_tensor(B).T
    v, vf = ((x @ Pt) * x).sum(1), ((fx @ Pt) * fx).sum(1)
    bad = (vf - v >= 0) & (x.abs().amax(1) >= 0.2)
    smallest_bad = float(v[bad].min()) if bool(bad.any()) else float("inf")
    assert b <= smallest_bad
    assert b > 0
