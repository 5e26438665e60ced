"""Float error of the tangent lines in ``certificates/relax.py``, measured against 200-bit mpmath.

Supports the verdicts on the margin-reducing mutants in tests/MUTANTS.md (relax.py section): for
each function, the largest ``|dk| / u`` and ``|dm| / (u (|p| + 1))`` over 15,000 points ``p``
(``u = 2^-53``), and the largest share of the stated error ``e`` that the true error uses.

    PYTHONPATH=src python benchmarks/relax_tangent_error.py
"""

from __future__ import annotations

import mpmath
import torch

from nldpc.certificates.relax import ROUND, SmoothReLU, Tanh, TanhSaturation

mpmath.mp.prec = 200


def _mp(x: float) -> mpmath.mpf:
    return mpmath.mpf(float(x))


def report(name, fn, f, fp, p):
    k, m, e = fn.tangent(p[None])
    wk = wm = we = 0.0
    for x, K, M, E in zip(p.tolist(), k.flatten().tolist(), m.flatten().tolist(), e.flatten().tolist(), strict=True):
        X = _mp(x)
        s, v = fp(X), f(X)
        dk, dm = abs(_mp(K) - s), abs(_mp(M) - (v - s * X))
        wk = max(wk, float(dk / ROUND))
        wm = max(wm, float(dm / (ROUND * (abs(X) + 1))))
        we = max(we, float((dk + dm / (abs(X) + 1)) / _mp(E)))
    print(f"{name}: max |dk|/u = {wk:.2f}, max |dm|/(u(|p|+1)) = {wm:.2f}, max (|dk| + |dm|/(|p|+1)) / e = {we:.3f}")


def main() -> None:
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    p = torch.cat([torch.randn(3000, generator=g, dtype=torch.float64) * s for s in (0.01, 0.3, 1, 3, 10)])
    report("Tanh", Tanh(), mpmath.tanh, lambda x: 1 - mpmath.tanh(x) ** 2, p)
    for s in (0.1, 2.0, 1e3):
        sat = TanhSaturation(torch.tensor([-s], dtype=torch.float64), torch.tensor([s], dtype=torch.float64))
        S = _mp(s)
        report(f"TanhSaturation s={s}", sat, lambda x, S=S: S * mpmath.tanh(x / S),
               lambda x, S=S: 1 - mpmath.tanh(x / S) ** 2, p)
    for d in (0.3, 4.0):
        D = _mp(d)
        report(f"SmoothReLU d={d}", SmoothReLU(d),
               lambda x, D=D: 0 if x <= 0 else (x * x / (2 * D) if x < D else x - D / 2),
               lambda x, D=D: min(max(x / D, 0), 1), p)


if __name__ == "__main__":
    main()
