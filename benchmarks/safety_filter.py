"""Would a short predictive safety filter remove an explicit policy's state violations? (an experiment)

The wide PVTOL's explicit policy leaves the state box from 7 of its 545 MPC-stabilizable held-out
states, at steps 1-3 (RESULTS.md, "The wide PVTOL's violations"); nine training variants did not
change that. This script measures, on a trained run of a *linear* plant with box constraints, the
closed loop of the policy behind a ``K``-step predictive safety filter (in the sense of Wabersich and
Zeilinger): at every step the policy's input ``u = pi(x)`` is kept when the policy's own ``K``-step
rollout from ``x`` stays in the box; otherwise it is replaced by the input closest to it (Euclidean)
from which some ``K`` admissible inputs keep the next ``K`` states in the box (a small QP, solved with
SciPy's SLSQP). The rollout of all states is batched; the QP runs only for the flagged rows.

This is not the library's controller and not what ``nldpc certify`` verifies (the certificate is of
the network alone); it measures how far the explicit policy is from a feasible one at the states where
it fails. The held-out states and their reference are ``benchmarks/suite.py``'s.

Run::

    .venv/bin/python benchmarks/safety_filter.py --run RUN_DIR [--run ...] --steps 1 2 3 --out F.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402
from suite import held_out, reference  # noqa: E402

import nldpc  # noqa: E402
from nldpc.plants.base import LinearPlant  # noqa: E402


def _inside(y: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    return np.all((y <= hi + tol) & (y >= lo - tol), axis=-1)


def _project(x, u_pol, A, B, box, k: int):
    """The input nearest ``u_pol`` with ``k`` admissible inputs keeping ``x_1 .. x_k`` in the box."""
    from scipy.optimize import minimize

    xl, xu, ul, uu = box
    nu = u_pol.shape[0]

    def states(z):
        y, out = x, []
        for j in range(k):
            y = A @ y + B @ z[j * nu:(j + 1) * nu]
            out.append(y)
        return np.concatenate(out)

    cons = [{"type": "ineq", "fun": lambda z: np.tile(xu, k) - states(z)},
            {"type": "ineq", "fun": lambda z: states(z) - np.tile(xl, k)}]
    r = minimize(lambda z: float(np.sum((z[:nu] - u_pol) ** 2)), np.tile(u_pol, k), method="SLSQP",
                 bounds=list(zip(np.tile(ul, k), np.tile(uu, k), strict=True)), constraints=cons,
                 options={"ftol": 1e-12, "maxiter": 200})
    return r.x[:nu], bool(r.success)


def filtered_loop(run, x0: np.ndarray, k: int, steps: int) -> dict:
    """Closed loop of ``run``'s policy behind the ``k``-step filter (``k = 0``: no filter), states (m, nx)."""
    problem = run.problem
    A, B = (np.asarray(t, dtype=float) for t in (problem.plant.A, problem.plant.B))
    box = tuple(s.double().numpy() for s in (problem.state_set.lower, problem.state_set.upper,
                                              problem.input_set.lower, problem.input_set.upper))
    pol = run.policy.double()

    def act(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return pol.first_action(torch.as_tensor(x)).numpy()

    x = x0.copy()
    bad = np.zeros(len(x), dtype=bool)
    active = failures = 0
    for _ in range(steps):
        u = act(x)
        if k:
            y = x @ A.T + u @ B.T
            ok = _inside(y, box[0], box[1], 1e-9)
            for _ in range(k - 1):
                y = y @ A.T + act(y) @ B.T
                ok &= _inside(y, box[0], box[1], 1e-9)
            for i in np.nonzero(~ok)[0]:
                u[i], solved = _project(x[i], u[i], A, B, box, k)
                active += 1
                failures += not solved
        x = x @ A.T + u @ B.T
        bad |= ~_inside(x, box[0], box[1], 1e-6)
    reached = int((np.linalg.norm(x, axis=1) < run.config.evaluation.reach_tol).sum())
    return {"violating": int(bad.sum()), "reached": reached, "active": active, "failures": failures}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="trained run folder (a linear plant)")
    ap.add_argument("--steps", type=int, nargs="+", default=[1, 2, 3], help="filter horizons K (0: no filter)")
    ap.add_argument("--count", type=int, default=1000, help="held-out states (the suite's)")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for d in args.run:
        run = nldpc.load(d, trust_code=True)
        if not isinstance(run.problem.plant, LinearPlant):
            raise SystemExit(f"--run {d}: the filter's QP needs a linear plant, got {type(run.problem.plant).__name__}")
        cfg = run.config
        x0 = held_out(cfg, run.problem.nx, args.count)
        feasible, _, _ = reference(run.problem, x0, cfg.evaluation.steps)
        xs = x0.double().numpy()[feasible]
        for k in [0, *args.steps]:
            r = filtered_loop(run, xs, k, cfg.evaluation.steps)
            rows.append([Path(d).name, f"seed {cfg.seed}", "none" if k == 0 else str(k), str(len(xs)),
                         str(r["violating"]), str(r["reached"]), f"{r['active']} of {len(xs) * cfg.evaluation.steps}",
                         str(r["failures"])])
    text = _bench.header("An explicit policy behind a K-step predictive safety filter", argv,
                         notes="The held-out states the exact optimum brings home (benchmarks/suite.py's), "
                               "the evaluation's steps. Not the library's controller; not certified.")
    text += _bench.table(["run", "seed", "filter horizon K", "reference states", "states leaving the box",
                          "reached the 0.01 ball", "steps the filter changed", "QP failures"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
