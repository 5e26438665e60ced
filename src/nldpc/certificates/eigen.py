"""Rigorous upper bounds of the largest eigenvalue of symmetric float64 matrices.

A floating-point eigensolver's answer is within a small multiple of ``u |H|`` of the truth, but
that multiple is a property of the algorithm, not a bound anyone proves for the LAPACK build that
runs. The verifier therefore does not trust it. It uses the computed eigenvalue only to choose a
shift ``t`` and then *proves* ``lambda_max(H) <= t + e`` with a Cholesky factorisation, whose
rounding error has a classical a-priori bound (Demmel 1989; Higham, *Accuracy and Stability of
Numerical Algorithms*, Thm. 10.3, valid for any order of evaluation of the inner products):

* ``A = fl(t I - H)``: the off-diagonal entries are exact (negation), the diagonal ones carry a
  relative error ``u``, so ``A = (t I - H) + E1`` with ``E1`` diagonal, ``|E1_ii| <= 2 u |A_ii|``.
* If the Cholesky factorisation of ``A`` runs to completion with factor ``R``, then
  ``R' R = A + E2`` with ``|E2| <= gamma_{n+1} |R'| |R|`` entrywise (plus, with gradual underflow,
  an absolute ``n (n + 1 + max_i R_ii) eta`` per entry, ``eta = 2^-1074``).
* ``R' R`` is positive semidefinite, so ``t I - H = R' R - E2 - E1 >= -(|E2|_2 + |E1|_2) I`` and
  ``lambda_max(H) <= t + gamma_{n+1} |R|_F^2 + 2 u max_i |A_ii| + n^2 (n + 1 + max_i R_ii) eta``
  (``| |R'| |R| |_2 <= |R|_F^2``).

Where the factorisation fails (a shift below the true eigenvalue, non-finite entries) the bound is
Gershgorin's, ``max_i H_ii + sum_{j != i} |H_ij|``, with its own rounding covered; a matrix with a
non-finite entry gets ``+inf``.
"""

from __future__ import annotations

import torch

from .rounding import ROUND, gamma, up

__all__ = ["lambda_max_upper"]

F64 = torch.float64
_ETA = 2.0**-1074


def lambda_max_upper(H: torch.Tensor) -> torch.Tensor:
    """A proven upper bound of ``lambda_max`` of each exactly symmetric matrix of a batch.

    Parameters
    ----------
    H : torch.Tensor
        ``(..., n, n)`` float64, each matrix exactly symmetric (``H == H^T`` bit for bit: the bound
        is about the matrix as stored).

    Returns
    -------
    torch.Tensor
        ``(...)`` float64, ``>= lambda_max`` of each matrix in exact arithmetic.
    """
    if H.dtype != F64:
        raise TypeError(f"lambda_max_upper: expected float64, got {H.dtype}")
    if H.ndim < 2 or H.shape[-1] != H.shape[-2]:
        raise ValueError(f"lambda_max_upper: expected (..., n, n), got {tuple(H.shape)}")
    batch, n = H.shape[:-2], H.shape[-1]
    H = H.reshape(-1, n, n)
    finite = torch.isfinite(H).flatten(1).all(1)
    Hf = torch.where(finite[:, None, None], H, 0.0)  # a non-finite matrix gets +inf below
    if not torch.equal(Hf, Hf.mT):
        raise ValueError("lambda_max_upper: the matrices must be exactly symmetric")
    eye = torch.eye(n, dtype=F64)
    # Gershgorin: every eigenvalue lies in some disc; n-term sums of the row, rounding covered.
    absH = Hf.abs()
    radius = absH.sum(-1) - absH.diagonal(dim1=-2, dim2=-1)
    rows = absH.sum(-1)
    gersh = up((Hf.diagonal(dim1=-2, dim2=-1) + radius + gamma(n + 1) * rows).amax(-1))
    # A shift a little above the computed eigenvalue, so that t I - H is safely positive definite.
    scale = torch.linalg.matrix_norm(Hf)
    t = up(torch.linalg.eigvalsh(Hf)[:, -1] + 4 * (n + 1) * ROUND * scale)
    A = t[:, None, None] * eye - Hf
    R, info = torch.linalg.cholesky_ex(A)
    fro2 = (R * R).sum((-1, -2))
    diagA = A.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
    rmax = R.diagonal(dim1=-2, dim2=-1).amax(-1)
    # The three terms of the bound, each >= 0, their own products and sums covered by the factor.
    err = up((gamma(n + 1) * fro2 * (1 + gamma(n * n + 1)) + 2 * ROUND * diagA
              + (n * n * _ETA * 4) * (n + 2 + rmax)) * (1 + gamma(4)))
    chol = up(t + err)
    ok = (info == 0) & torch.isfinite(chol)
    best = torch.where(ok, torch.minimum(chol, gersh), gersh)
    best = torch.where(finite, best, torch.full_like(best, float("inf")))
    return best.reshape(batch)
