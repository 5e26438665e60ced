"""The verifier's largest-eigenvalue bounds are proven, not the eigensolver's word.

Each bound ``b`` is checked in exact rational arithmetic: ``b I - H`` must be positive
semidefinite (symmetric Gaussian elimination in :class:`fractions.Fraction`, zero slack).
The eigensolver is then replaced by one that lies (too low by a little or by a lot): every bound
that decides a proof must stay sound, which the former ``eigvalsh + 8 n u |H|_F`` did not.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import torch

from conftest import psd_exact as _psd_exact
from nldpc.certificates import bounds as bounds_mod
from nldpc.certificates import eigen, local
from nldpc.certificates.bounds import LinBounds, quad_diff_upper
from nldpc.certificates.eigen import lambda_max_upper

F64 = torch.float64


def _is_upper_bound(b: float, H: np.ndarray) -> bool:
    n = H.shape[0]
    return _psd_exact([[(Fraction(b) if i == j else Fraction(0)) - Fraction(float(H[i, j])) for j in range(n)]
                       for i in range(n)])


def _sym(A: torch.Tensor) -> torch.Tensor:
    return 0.5 * (A + A.mT)


def _cases(seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for n in (1, 2, 3, 5):
        for scale in (1e-8, 1.0, 3e7):
            out.append(_sym(torch.randn(n, n, generator=g, dtype=F64)) * scale)
            # Rank-deficient and negative semidefinite: lambda_max is exactly 0.
            v = torch.randn(n, 1, generator=g, dtype=F64)
            out.append(-(v @ v.T) * scale)
            # A cluster of eigenvalues at the top, nearly equal.
            Q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=F64))[0]
            lam = torch.linspace(1.0, 1.0 + 1e-14, n, dtype=F64) * scale
            out.append(_sym((Q * lam) @ Q.T))
    out.append(torch.zeros(3, 3, dtype=F64))
    out.append(torch.diag(torch.tensor([1e-300, -1.0, 5e-310], dtype=F64)))
    return out


def test_bounds_are_proven_upper_bounds_and_tight():
    cases = _cases()
    for H in cases:
        b = float(lambda_max_upper(H))
        assert _is_upper_bound(b, H.numpy()), (H, b)
        lam = float(torch.linalg.eigvalsh(H)[-1])
        norm = float(torch.linalg.matrix_norm(H))
        assert b - lam <= 64 * (H.shape[0] + 1) * 2.0**-53 * norm + 1e-300, (b, lam, norm)
    # Batched: the same bounds as one at a time.
    batch = torch.stack([_sym(torch.randn(4, 4, dtype=F64, generator=torch.Generator().manual_seed(s)))
                         for s in range(6)])
    assert torch.equal(lambda_max_upper(batch), torch.stack([lambda_max_upper(h) for h in batch]))


def test_bound_is_sound_when_the_eigensolver_is_too_low(monkeypatch):
    real = torch.linalg.eigvalsh
    H = _sym(torch.randn(4, 4, dtype=F64, generator=torch.Generator().manual_seed(3)))
    exact_ok = []
    for lie in (1e-15, 1e-9, 1e-3, 10.0):
        monkeypatch.setattr(torch.linalg, "eigvalsh", lambda A, lie=lie: real(A) - lie * A.abs().amax())
        b = float(lambda_max_upper(H))
        exact_ok.append(_is_upper_bound(b, H.numpy()))
    assert all(exact_ok)


def test_non_finite_and_refused_inputs():
    H = torch.tensor([[1.0, float("nan")], [float("nan"), 0.0]], dtype=F64)
    assert float(lambda_max_upper(H)) == float("inf")
    with pytest.raises(ValueError, match="exactly symmetric"):
        lambda_max_upper(torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=F64))
    with pytest.raises(TypeError, match="float64"):
        lambda_max_upper(torch.eye(2))
    with pytest.raises(ValueError, match=r"\(\.\.\., n, n\)"):
        lambda_max_upper(torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"\(\.\.\., n, n\), got \(2, 3, 4\)"):
        lambda_max_upper(torch.zeros(2, 3, 4, dtype=F64))


def _lying_eigvalsh(monkeypatch, lie: float):
    real = torch.linalg.eigvalsh
    monkeypatch.setattr(torch.linalg, "eigvalsh", lambda A: real(A) - lie * A.abs().amax())


def test_quad_diff_upper_does_not_trust_the_eigensolver(monkeypatch):
    """y = 2 x on a cell around 0 with P = I: the exact maximum of y'y - x'x is 3 |r|^2 at a vertex.

    A quadratic part whose top eigenvalue the eigensolver under-reports must not lower the bound
    below the exact maximum (before the fix the bound followed the solver down)."""
    r = torch.tensor([[0.5, 0.25]], dtype=F64)
    xb = LinBounds.cells(torch.zeros(1, 2, dtype=F64), r)
    yb = xb.affine(2.0 * torch.eye(2, dtype=F64))
    P = torch.eye(2, dtype=F64)
    exact = 3.0 * float((r * r).sum())
    honest = float(quad_diff_upper(P, xb, yb)[0])
    assert honest >= exact
    _lying_eigvalsh(monkeypatch, 0.5)
    assert bounds_mod.lambda_max_upper is eigen.lambda_max_upper
    assert float(quad_diff_upper(P, xb, yb)[0]) >= exact


def test_robust_decrease_does_not_trust_the_eigensolver(monkeypatch):
    """M = 0.9 I, P = I: M'PM - P = -0.19 I exactly, so mu can be at most 0.19; a solver that
    reports eigenvalues 0.5 too low must not make the decrease look larger."""
    Mc = 0.9 * torch.eye(3, dtype=F64)
    Mr = torch.zeros(3, 3, dtype=F64)
    P = torch.eye(3, dtype=F64)
    assert 0.18 < local._robust_decrease(Mc, Mr, P) <= 0.19
    _lying_eigvalsh(monkeypatch, 0.5)
    assert local._robust_decrease(Mc, Mr, P) <= 0.19


def _gershgorin(H: np.ndarray) -> float:
    return max(H[i, i] + sum(abs(H[i, j]) for j in range(H.shape[0]) if j != i) for i in range(H.shape[0]))


def test_fallback_is_gershgorin_where_the_factorisation_fails(monkeypatch):
    """With an eigensolver far too low, t I - H is indefinite, the Cholesky factorisation fails and the
    bound is Gershgorin's, computed here independently (up to its rounding pad), cell by cell."""
    g = torch.Generator().manual_seed(11)
    H = torch.stack([_sym(torch.randn(3, 3, generator=g, dtype=F64)) + k * torch.eye(3, dtype=F64)
                     for k in (0.0, 5.0, -5.0)])
    _lying_eigvalsh(monkeypatch, 10.0)
    b = lambda_max_upper(H)
    for m in range(3):
        ref = _gershgorin(H[m].numpy())
        assert _is_upper_bound(float(b[m]), H[m].numpy())
        assert ref <= float(b[m]) <= ref + 16 * 2.0**-53 * float(H[m].abs().sum(1).max()), (m, float(b[m]), ref)


def test_batches_of_any_shape_and_the_exact_refusal():
    g = torch.Generator().manual_seed(12)
    H = _sym(torch.randn(2, 3, 4, 4, generator=g, dtype=F64))
    b = lambda_max_upper(H)
    assert b.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            assert float(b[i, j]) == float(lambda_max_upper(H[i, j]))
            assert _is_upper_bound(float(b[i, j]), H[i, j].numpy())
    with pytest.raises(ValueError, match=r"^lambda_max_upper: the matrices must be exactly symmetric$"):
        lambda_max_upper(torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=F64))


def test_error_term_covers_a_shift_at_the_eigenvalue(monkeypatch):
    """An eigensolver low by just the shift puts t at (or a hair below) lambda_max: the factorisation of
    t I - H still succeeds in floating point, t alone is *not* an upper bound, and only the factorisation's
    error term makes the result sound. Which (seed, shift) pairs are such witnesses depends on the CPU's
    LAPACK rounding (seeds 52, 54, 68 on one Intel Xeon; 11 pairs, others among them, on an AMD EPYC), so
    they are searched here, over 100 seeds and 8 shifts, and every one found must be covered."""
    real = torch.linalg.eigvalsh
    witnesses = 0
    for seed in range(100):
        H = _sym(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed), dtype=F64))
        nrm = float(torch.linalg.matrix_norm(H))
        for j in range(8):
            lie = (4 * 4 + 0.5 * j) * 2.0**-53 * nrm
            t = float(torch.nextafter(real(H)[-1] - lie + 16 * 2.0**-53 * nrm, torch.tensor(float("inf"), dtype=F64)))
            if int(torch.linalg.cholesky_ex(t * torch.eye(3, dtype=F64) - H)[1]) != 0 or _is_upper_bound(t, H.numpy()):
                continue  # not a case that needs the error term
            witnesses += 1
            monkeypatch.setattr(torch.linalg, "eigvalsh", lambda A, lie=lie: real(A) - lie)
            assert _is_upper_bound(float(lambda_max_upper(H)), H.numpy()), (seed, j)
            monkeypatch.setattr(torch.linalg, "eigvalsh", real)
    assert witnesses >= 1  # the search must find cases, or the test checks nothing
