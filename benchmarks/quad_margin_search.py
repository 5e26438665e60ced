"""Rounding-adversarial search against mutants of ``quad_diff_upper`` (issue 20, tests/MUTANTS.md).

For each named mutmut mutant (from an existing ``mutants/``, see ``benchmarks/mutant_check.py``), in
a forked child with that mutant active: evaluate the mutated ``quad_diff_upper`` on many random small
cells (``n = k = 1, 2``, no deviation) built to stress rounding (extreme and mixed scales, ``y``
nearly equal to ``x`` so that ``y'Py - x'Px`` cancels, ``Gy`` nearly ``Gx`` so that ``H`` cancels,
maxima near zero, every term cancelling to a few ulps with ``h = 0``, ``|h| = |G|`` or
``G = 0``), then refine the closest cells by a greedy search over few-ulp perturbations of
their inputs. Every candidate is compared with the exact maximum (``exact_box_max`` of
``tests/test_exact_bounds.py``, in ``Fraction``). A mutant is killed when one bound falls below the
exact maximum; otherwise the smallest gap found is printed in units of ``u * magnitude``::

    PYTHONPATH=src python benchmarks/quad_margin_search.py [--cells 4000] [--rounds 300] NAME ...

Run from the repository root, with the ``mutation`` extra installed and ``mutants/`` generated.
"""

from __future__ import annotations

import argparse
import os
import sys
from fractions import Fraction as Fr

U = Fr(1, 2**53)


def _families(torch, gen, M: int):
    """Random instances ``(P, Gx, hx, Gy, hy)`` of shapes ``(n, n), (M, n, n), (M, n), ...`` per family."""
    F = torch.float64

    def r(*shape):
        return torch.rand(*shape, generator=gen, dtype=F)

    def logu(lo, hi, *shape):
        return 10.0 ** (lo + (hi - lo) * r(*shape))

    def sgn(*shape):
        return torch.where(r(*shape) < 0.5, -1.0, 1.0).to(F)

    out = []
    for n in (1, 2):
        for fam in range(9):
            R = (2 * r(n, n) - 1) * logu(-2, 2, n, n)
            P = R @ R.T + logu(-3, 1, 1) * torch.eye(n, dtype=F)
            if fam == 4:  # indefinite P (the verifier's P is positive definite; the bound does not need it)
                P = 0.5 * (R + R.T)
            P = 0.5 * (P + P.T)
            scale = logu(-3, 8, M, 1)
            hx = (2 * r(M, n) - 1) * scale
            rad = logu(-9, 0, M, n) * scale
            Gx = torch.diag_embed(rad)
            if fam == 0:  # contracting map near the identity: y = A x, rho(A) ~ 1 - 1e-3 .. 1 - 1e-13
                A = torch.eye(n, dtype=F) * (1 - logu(-13, -3, M, 1, 1)) + (2 * r(M, n, n) - 1) * logu(-14, -4, M, 1, 1)
                Gy, hy = A @ Gx, (A @ hx[:, :, None])[:, :, 0]
            elif fam == 1:  # translation: y = x + d, H = 0, cancellation of 1e16 relative
                Gy, hy = Gx.clone(), hx + (2 * r(M, n) - 1) * rad * logu(-6, 1, M, 1)
            elif fam == 2:  # Gy ~ Gx with large G: H cancels
                Gy = Gx * (1 + sgn(M, n, n) * logu(-15, -8, M, n, n))
                Gy = Gy + (2 * r(M, n, n) - 1) * rad[:, :, None] * logu(-15, -9, M, 1, 1)
                hy = hx * (1 + (2 * r(M, n) - 1) * logu(-15, -8, M, n))
            elif fam == 8:  # x balanced (|h| = |G|), y nearly 0: the x terms dominate every margin
                hx = sgn(M, n) * rad
                Gy = Gx * logu(-8, -2, M, 1, 1) * (2 * r(M, n, n) - 1)
                hy = hx * logu(-8, -2, M, 1) * (2 * r(M, n) - 1)
            elif fam in (5, 6, 7):  # every term cancels to a few ulps: h = 0 (H only), |h| = |G|, G = 0 (c0 only)
                ulp = 2.0**-52
                if fam == 5:
                    hx = torch.zeros_like(hx)
                if fam == 6:
                    hx = sgn(M, n) * rad
                if fam == 7:
                    Gx = torch.zeros_like(Gx)
                Gy = Gx * (1 + torch.randint(-4, 5, (M, n, n), generator=gen).to(F) * ulp)
                hy = hx * (1 + torch.randint(-4, 5, (M, n), generator=gen).to(F) * ulp)
            else:  # 1-d style maximum near zero: hx + hy ~ -2 |g| (exact max ~ 0 with large terms)
                Gy = Gx * (1 + (2 * r(M, n, n) - 1) * logu(-12, -2, M, 1, 1))
                hy = -hx - 2 * rad * (1 + (2 * r(M, n) - 1) * logu(-14, -6, M, n))
            out.append((P, Gx, hx, Gy, hy))
    return out


def _search(name: str, cells: int, rounds: int, seed: int) -> str:
    import torch

    from nldpc.certificates import bounds
    from test_exact_bounds import _affine_in_s, _difference_form, _magnitude, exact_box_max

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(seed)

    def witness(P, Gx, hx, Gy, hy, m):
        h = lambda t: [float(v).hex() for v in t.flatten().tolist()]  # noqa: E731
        return f"n={Gx.shape[1]} P={h(P)} Gx={h(Gx[m])} hx={h(hx[m])} Gy={h(Gy[m])} hy={h(hy[m])}"

    def gaps(P, Gx, hx, Gy, hy):
        xb, yb = _affine_in_s(Gx, hx), _affine_in_s(Gy, hy)
        ub = bounds.quad_diff_upper(P, xb, yb)
        res = []
        for m in range(Gx.shape[0]):
            b = float(ub[m])
            if b != b:  # NaN: not a bound
                res.append(Fr(-1))
                continue
            if b == float("inf"):
                res.append(Fr(10**9))
                continue
            exact, _ = exact_box_max(*_difference_form(P, xb, yb, m))
            res.append((Fr(b) - exact) / (U * _magnitude(P, xb, yb, m)))
        return res

    best = None
    for P, Gx, hx, Gy, hy in _families(torch, gen, cells // 10):
        g = gaps(P, Gx, hx, Gy, hy)
        order = sorted(range(len(g)), key=lambda m: g[m])
        if g[order[0]] < 0:
            return (f"KILLED   {name}  (gap {float(g[order[0]]):.3g} u*mag, random)\n    "
                    + witness(P, Gx, hx, Gy, hy, order[0]))
        # greedy refinement of the 4 closest cells: few-ulp perturbations of every input entry
        for m in order[:4]:
            cur = [t[m : m + 1].clone() for t in (Gx, hx, Gy, hy)]
            cur_gap = g[m]
            for _ in range(rounds // 4):
                cand = []
                for t in cur:
                    ulps = torch.randint(-3, 4, t.shape, generator=gen).to(torch.float64)
                    step = torch.nextafter(t.abs(), torch.full_like(t, float("inf"))) - t.abs()
                    c = t + ulps * step
                    cand.append(torch.where(t == 0, t, c))
                cand[0] = torch.diag_embed(torch.diagonal(cand[0], dim1=1, dim2=2))  # x stays a cell
                cg = gaps(P, *cand)[0]
                if cg < cur_gap:
                    cur, cur_gap = cand, cg
                    if cg < 0:
                        return f"KILLED   {name}  (gap {float(cg):.3g} u*mag, refined)\n    " + witness(P, *cur, 0)
            if best is None or cur_gap < best:
                best = cur_gap
        if best is None or g[order[0]] < best:
            best = g[order[0]]
    return f"survived {name}  (smallest gap {float(best):.3g} u*mag)"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=4000)
    ap.add_argument("--rounds", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("names", nargs="+")
    a = ap.parse_args(argv)
    sys.path.insert(0, os.path.abspath("mutants/src"))
    sys.path.insert(0, os.path.abspath("tests"))
    os.environ["MUTANT_UNDER_TEST"] = ""
    import torch  # noqa: F401  (imported once, before the forks)

    killed = 0
    for name in a.names:
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            from mutmut.mutation.trampoline import set_mutant_under_test

            if name != "original":
                set_mutant_under_test(name)
            try:
                msg = _search(name, a.cells, a.rounds, a.seed)
            except Exception as exc:  # noqa: BLE001  (a crash of the mutant is a kill)
                msg = f"KILLED   {name}  (raised {type(exc).__name__}: {exc})"
            os.write(w, msg.encode())
            os._exit(0)
        os.close(w)
        with os.fdopen(r) as f:
            msg = f.read()
        os.waitpid(pid, 0)
        killed += msg.startswith("KILLED")
        print(msg or f"?        {name}", flush=True)
    return 0 if killed == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
