"""``MLPPolicy.first_action`` computes the first input alone: the same function as ``forward(x)[:, 0]``.

Checked for every path the policy takes (fused ReLU network and layer by layer, small and large
batches, with and without ``pi(0) = 0``, the LQR base, ``base_tangent``, each saturation), for the
values and for the gradients of the weights, and that the fused path really multiplies only the
first input's rows of the output layer.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nldpc.nn import fused_relu
from nldpc.nn.policy import MLPPolicy

NX, NU, N = 3, 2, 6


def _policy(*, activation="relu", zero=True, base=True, tangent=False, saturation="clamp", seed=0):
    torch.manual_seed(seed)
    gains = np.random.default_rng(seed).normal(size=(N, NU, NX)) if base else None
    pol = MLPPolicy(NX, NU, N, layers=2, width=16, activation_name=activation, saturation=saturation,
                    u_lower=[-1.0, -0.5], u_upper=[2.0, 0.5], zero_at_origin=zero, base_gains=gains,
                    base_tangent=tangent)
    return pol.double()


CASES = [dict(), dict(zero=False), dict(base=False), dict(tangent=True), dict(saturation="tanh"),
         dict(saturation="none"), dict(activation="tanh"), dict(zero=False, base=False, saturation="none")]


@pytest.mark.parametrize("kw", CASES, ids=[str(c) or "default" for c in CASES])
@pytest.mark.parametrize("batch", [1, 5, 200])
def test_first_action_is_the_first_input_of_the_sequence_values_and_gradients(kw, batch):
    pol = _policy(**kw)
    x = torch.randn(batch, NX, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 2
    want = pol(x)[:, 0]
    got = pol.first_action(x)
    assert got.shape == (batch, NU)
    assert torch.allclose(got, want, atol=1e-12, rtol=1e-12)
    weights = torch.randn(batch, NU, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    params = [p for p in pol.parameters() if p.requires_grad]
    g_want = torch.autograd.grad((pol(x)[:, 0] * weights).sum(), params, allow_unused=True)
    g_got = torch.autograd.grad((pol.first_action(x) * weights).sum(), params, allow_unused=True)
    for a, b in zip(g_want, g_got, strict=True):
        a = torch.zeros_like(b) if a is None else a
        b = torch.zeros_like(a) if b is None else b
        assert torch.allclose(a, b, atol=1e-12, rtol=1e-10)


def test_the_fused_path_multiplies_only_the_first_inputs_rows(monkeypatch):
    pol = _policy()
    seen = []
    real = fused_relu.relu_network

    def spy(z, A, **kw):
        seen.append(A[-1].shape[0])
        return real(z, A, **kw)

    monkeypatch.setattr("nldpc.nn.policy.relu_network", spy)
    x = torch.randn(64, NX, dtype=torch.float64)
    pol.first_action(x)
    pol(x)
    assert seen == [NU, N * NU]
