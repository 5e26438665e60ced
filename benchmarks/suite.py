"""The problem suite: every problem trained with the default recipe, scored on held-out states.

Each config of ``configs/suite/`` gives only the problem (plant, constraint boxes, ``Q_x``,
``Q_u``, region of initial states); :mod:`nldpc.run.recipe` derives every other knob. For each
problem this trains one run (one thread), draws ``--count`` held-out states uniform in the
problem's region from their own generator (seed ``evaluation.seed + 1000``, independent of the
training splits), and reports, on the held-out states that the reference stabilizes:

* reach ``||x_T|| < 0.01`` after ``evaluation.steps`` steps, state and input violations (count
  of trajectories), ``V`` decreasing at every step outside the 0.01 ball;
* the closed-loop cost over the reference cost. Linear plants: the reference is the exact
  constrained optimum (a QP with ``x_50 = 0``, Clarabel), which is at most the cost of implicit
  MPC; nonlinear plants: the reference is the nonlinear MPC baseline
  (:class:`nldpc.baselines.NonlinearMPC`, SQP with OSQP, horizon ``--mpc-horizon``, by default the
  run's own ``N``, as for the linear problems' implicit MPC; the tables before 2026-12-24 used 10,
  ``nldpc evaluate``'s default) simulated on the nonlinear plant, and the states kept are
  those it brings to the origin without a violation (marked "NMPC" in the table);
* the training time (both phases).

Floors (issue 15): reach >= 99.5 %, 0 violations, decrease >= 99 %, cost <= 1.05, time <= 180 s;
for the wide regions (``*_wide``: the double integrator over ``|x_i| <= 10``, PVTOL over ``|x_i| <= 3``,
evaluated over 100 steps) reach >= 99 % and 0 violations, their decrease and cost reported without a
floor. A missed floor is marked with its value; no problem is dropped.

Run (one thread; ``--epochs`` shortens the joint phase for development only)::

    PYTHONPATH=src python benchmarks/suite.py --out benchmarks/results/suite.md
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.comparison import compare  # noqa: E402
from nldpc.evaluation import evaluate  # noqa: E402
from nldpc.plants.base import LinearPlant  # noqa: E402
from nldpc.run.config import with_overrides  # noqa: E402

# The wide regions (issue 15's last floor): the shipped linear problems over |x_i| <= 10 and 3.
WIDE = ("double_integrator_wide", "pvtol_wide")
SUITE = ("double_integrator", "pvtol", "pvtol_nonlinear", "pendulum", "cartpole", "coupled4", "random8", "maglev",
         *WIDE)
FLOORS = {"reach": 0.995, "decrease": 0.99, "cost": 1.05, "seconds": 180.0}
# A wide region's floors are reach and no violations; its decrease and cost are reported, not floors.
WIDE_FLOORS = {"reach": 0.99, "decrease": None, "cost": None, "seconds": 180.0}


def floors(name: str) -> dict:
    """The floors of problem ``name``: ``FLOORS``, or ``WIDE_FLOORS`` for a wide region (``None``: no floor)."""
    return WIDE_FLOORS if name in WIDE else FLOORS


def held_out(cfg, nx: int, count: int) -> torch.Tensor:
    """``count`` states uniform in the config's region, from a generator of their own."""
    s = cfg.initial_states
    lo = torch.as_tensor(s.low, dtype=torch.get_default_dtype()).reshape(-1).expand(nx)
    hi = torch.as_tensor(s.high, dtype=torch.get_default_dtype()).reshape(-1).expand(nx)
    gen = torch.Generator().manual_seed(cfg.evaluation.seed + 1000)
    return lo + (hi - lo) * torch.rand(count, lo.numel(), generator=gen)


def reference(problem, x0: torch.Tensor, steps: int):
    """Stabilizable mask and optimal cost (``None`` for a nonlinear plant) from the QP."""
    from nldpc.baselines import optimal_costs

    data = problem.linear_box_data()
    res = optimal_costs(data["A"], data["B"], x0.double().numpy(), steps=steps,
                        **{k: data[k] for k in ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")})
    linear = isinstance(problem.plant, LinearPlant)
    return res.feasible, (res.cost if linear else None), linear


def parse_sets(items: list[str] | None) -> dict:
    """``["training.epochs=60", ...]`` -> ``{"training": {"epochs": 60}}`` (values parsed as TOML)."""
    import tomllib

    out: dict = {}
    for item in items or ():
        key, _, value = item.partition("=")
        sec, _, name = key.strip().partition(".")
        if not (sec and name and value):
            raise SystemExit(f"--set: expected section.key=value, got {item!r}")
        out.setdefault(sec, {})[name] = tomllib.loads(f"v = {value}")["v"]
    return out


def run_one(name: str, out_dir: Path, *, count: int, epochs: int | None, reuse: bool = False,
            mpc_horizon: int | None = None, sets: dict | None = None, seed: int | None = None) -> dict:
    cfg = nldpc.load_config(ROOT / "configs" / "suite" / f"{name}.toml")
    if seed is not None:  # the training splits and weights change; the held-out states do not
        cfg = dataclasses.replace(cfg, seed=int(seed))
    if epochs:
        cfg = with_overrides(cfg, training={"epochs": epochs})
    if sets:  # ablations: these keys count as given, the recipe derives the rest
        cfg = with_overrides(cfg, **sets)
    t0, c0 = time.perf_counter(), time.process_time()
    if reuse and (out_dir / name / "model.json").is_file():
        run = nldpc.load(out_dir / name, trust_code=True)
    else:
        run = nldpc.train_run(cfg, out_dir / name, progress=False, overwrite=True)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    cfg, problem = run.config, run.problem
    x0 = held_out(cfg, problem.nx, count)
    linear = isinstance(problem.plant, LinearPlant)
    if linear:
        feasible, opt_cost, _ = reference(problem, x0, cfg.evaluation.steps)
        r = evaluate(problem, run.policy, run.lyapunov, x0, steps=cfg.evaluation.steps,
                     reach_tol=cfg.evaluation.reach_tol, ball=cfg.evaluation.ball,
                     stabilizable=feasible, optimal_cost=opt_cost)
        notes = ""
        mpc_ok = mpc_reached(problem, x0, feasible, steps=cfg.evaluation.steps, horizon=cfg.objective.horizon,
                             reach_tol=cfg.evaluation.reach_tol)
        r_mpc = evaluate(problem, run.policy, run.lyapunov, x0, steps=cfg.evaluation.steps,
                         reach_tol=cfg.evaluation.reach_tol, ball=cfg.evaluation.ball, stabilizable=mpc_ok)
        extra = {"n_mpc": int(mpc_ok.sum()), "reach_mpc": r_mpc.reach_rate, "decrease_mpc": r_mpc.decrease_rate}
    else:  # the nonlinear MPC is the reference: its stabilized states, its closed-loop cost
        comp = compare(problem, run.policy, run.lyapunov, x0, against=("mpc",), steps=cfg.evaluation.steps,
                       reach_tol=cfg.evaluation.reach_tol, ball=cfg.evaluation.ball,
                       mpc_horizon=mpc_horizon or cfg.objective.horizon, timed_states=0)
        r, feasible, notes = comp["policy"], np.array([comp.n_stabilizable]), comp["mpc"].notes
        extra = {"mpc_horizon": int(mpc_horizon or cfg.objective.horizon)}
    t = run.info["training"]
    return {"name": name, "nx": problem.nx, "nu": problem.nu, "linear": linear, "n": count,
            "n_ref": int(np.sum(feasible)), "reach": r.reach_rate, "ref_notes": notes, "state_viol": r.state_violations,
            "input_viol": r.input_violations, "decrease": r.decrease_rate, "cost": r.cost_ratio,
            "seconds": float(t["train_seconds"]), "v_seconds": float(t.get("lyapunov_seconds", float("nan"))),
            "best_epoch": t.get("best_epoch"), "wall": wall, "cpu": cpu, "epochs": cfg.training.epochs,
            "horizon": cfg.objective.horizon, "rollout": cfg.training.rollout_steps,
            "weights": _final_weights(out_dir / name), **extra}


def mpc_reached(problem, x0: torch.Tensor, feasible: np.ndarray, *, steps: int, horizon: int,
                reach_tol: float) -> np.ndarray:
    """Which of the ``feasible`` states implicit linear MPC (horizon ``horizon``, DARE terminal
    weight) brings to ``||x_steps|| < reach_tol`` without a violation: the exact optimum's
    ``x_50 = 0`` is stricter than what a receding-horizon controller does in 50 steps."""
    from nldpc.baselines import LinearMPC

    d = problem.linear_box_data()
    keys = ("Q_x", "Q_u", "x_lb", "x_ub", "u_lb", "u_ub")
    mpc = LinearMPC(d["A"], d["B"], horizon=horizon, **{k: d[k] for k in keys})
    ok = np.zeros(x0.shape[0], dtype=bool)
    tol = 1e-6
    for i in np.nonzero(feasible)[0]:
        X, U, _ = mpc.rollout(x0[i].double().numpy(), steps)
        inside = np.all((X[1:] >= d["x_lb"] - tol) & (X[1:] <= d["x_ub"] + tol))
        ok[i] = bool(inside and np.linalg.norm(X[-1]) < reach_tol)
    return ok


def _final_weights(run_dir: Path) -> dict:
    lines = (run_dir / "train_log.jsonl").read_text().splitlines()
    dev = json.loads(lines[-1])["dev"] if lines else {}
    return {k: v for k, v in dev.items() if k.startswith("w_")}


def _mark(ok: bool, text: str) -> str:
    return text if ok else f"**{text}** (miss)"


def _at_least(value: float, floor: float | None, text: str) -> str:
    """``text``, marked when ``value`` is below ``floor``, or "(no floor)" where there is none."""
    return f"{text} (no floor)" if floor is None else _mark(value >= floor, text)


def _mpc_cell(r: dict) -> str:
    if "n_mpc" not in r:
        return "n/a" if r["linear"] else "(NMPC is the reference)"
    f = floors(r["name"])
    return (f"{r['n_mpc']}/{r['n']}: " + _at_least(r["reach_mpc"], f["reach"], f"{100 * r['reach_mpc']:.1f} %")
            + ", " + _at_least(r["decrease_mpc"], f["decrease"], f"{100 * r['decrease_mpc']:.1f} %"))


def _horizon(r: dict) -> str:
    return f" (N = {r['mpc_horizon']})" if "mpc_horizon" in r else ""


def table(rows: list[dict]) -> str:
    head = ("| problem | nx/nu | N / T | ref. states | reach | state viol. | input viol. | V decrease | "
            "cost / reference | train s (wall / CPU) | MPC-reached states: policy reach, V decrease |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        f = floors(r["name"])
        cost = (f"{r['cost']:.3f} (no floor)" if f["cost"] is None
                else _mark(r["cost"] <= f["cost"], f"{r['cost']:.3f}"))
        ref = f"{r['n_ref']}/{r['n']}" + ("" if r["linear"] else " NMPC")
        reach = _at_least(r["reach"], f["reach"], f"{100 * r['reach']:.1f} %")
        dec = _at_least(r["decrease"], f["decrease"], f"{100 * r['decrease']:.1f} %")
        sv = _mark(r["state_viol"] == 0, str(r["state_viol"]))
        iv = _mark(r["input_viol"] == 0, str(r["input_viol"]))
        secs = _mark(r["seconds"] <= f["seconds"], f"{r['seconds']:.0f}") + f" / {r['cpu']:.0f}"
        lines.append(f"| {r['name']} | {r['nx']}/{r['nu']} | {r['horizon']} / {r['rollout']} | {ref} | {reach} | "
                     f"{sv} | {iv} | {dec} | {cost} | {secs} | {_mpc_cell(r)} |")
    notes = [f"* {r['name']}: nonlinear MPC reference{_horizon(r)}: {r['ref_notes']}"
             for r in rows if r.get("ref_notes")]
    lines += ["", *notes] if notes else []
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="*", default=None, help="problems to run (default: all)")
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--epochs", type=int, default=None, help="override the joint phase's epochs (development)")
    p.add_argument("--runs", default=None, help="keep the run folders here")
    p.add_argument("--reuse", action="store_true", help="evaluate the runs already in --runs instead of training")
    p.add_argument("--out", default=None, help="write the Markdown table here")
    p.add_argument("--json", default=None)
    p.add_argument("--set", nargs="*", default=None, metavar="SECTION.KEY=VALUE",
                   help="give these knobs (TOML values) instead of the recipe's, e.g. training.epochs=60 (ablations)")
    p.add_argument("--seed", type=int, default=None, help="the runs' seed instead of the configs' (spread of a result)")
    p.add_argument("--mpc-horizon", type=int, default=None,
                   help="horizon of the nonlinear MPC reference (default: the run's own horizon N, as the "
                        "linear problems' implicit MPC)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    names = args.only or SUITE
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        runs = Path(args.runs or tmp)
        for name in names:
            try:
                rows.append(run_one(name, runs, count=args.count, epochs=args.epochs, reuse=args.reuse,
                                    mpc_horizon=args.mpc_horizon, sets=parse_sets(args.set), seed=args.seed))
            except Exception as exc:  # noqa: BLE001 - a failing problem is reported, not dropped
                print(f"{name}: FAILED: {type(exc).__name__}: {exc}", flush=True)
                continue
            print(json.dumps(rows[-1]), flush=True)
    failed = [n for n in names if n not in {r["name"] for r in rows}]
    notes = (f"Joint-phase epochs overridden to {args.epochs} (the recipe's are 300). " if args.epochs else "")
    notes += f"Knobs given on the command line (--set): {' '.join(args.set)}. " if args.set else ""
    notes += f"Seed {args.seed} instead of the configs'. " if args.seed is not None else ""
    notes += f"Failed to train: {', '.join(failed)}." if failed else ""
    text = _bench.header("Problem suite, default recipe (issue 15)", argv, notes=notes) + "\n" + table(rows) + "\n"
    _bench.write(args.out, text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
