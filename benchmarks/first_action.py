"""Cost of a training rollout's policy: the whole predicted sequence against the first input alone.

A closed-loop rollout applies the first of the policy's ``N`` predicted inputs. Before
``MLPPolicy.first_action`` computed it alone, every step computed all ``N nu`` outputs of the
network, their base gain, bias and saturation, and then kept ``nu`` of them; the backward pass
carried zero gradients for the rest. This script times, side by side in one process and one
thread, the default recipe's closed-loop rollout of each suite problem's derived policy (its
``T`` steps from ``--states`` states in its region, a quadratic loss, forward and backward) with

* ``forward(x)[:, 0]``, the computation before (the same function);
* ``first_action(x)``, the first input alone;

and checks that both give the same states and gradients (float64, to rounding). Median of
``--repeat`` rollouts each, interleaved. The policies are freshly initialised (training changes
the weights, not the work).

Run::

    .venv/bin/python benchmarks/first_action.py --out benchmarks/results/first_action.md
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

import nldpc  # noqa: E402
from nldpc.run.recipe import derive_config  # noqa: E402

SUITE = _bench.ROOT / "configs" / "suite"
PROBLEMS = ("double_integrator", "pvtol", "pvtol_wide", "pvtol_nonlinear", "pendulum", "cartpole")


def _setup(name: str, states: int):
    cfg = derive_config(nldpc.load_config(SUITE / f"{name}.toml"))
    problem = nldpc.build_problem(cfg)
    torch.manual_seed(0)
    policy = nldpc.build_policy(cfg, problem)
    s = cfg.initial_states
    lo = torch.as_tensor(s.low, dtype=torch.float32).expand(problem.nx)
    hi = torch.as_tensor(s.high, dtype=torch.float32).expand(problem.nx)
    x0 = lo + (hi - lo) * torch.rand(states, problem.nx, generator=torch.Generator().manual_seed(1))
    return cfg, problem, policy, x0


def _loss(plant, act, x0: torch.Tensor, steps: int) -> torch.Tensor:
    x, total = x0, x0.new_zeros(())
    for _ in range(steps):
        u = act(x)
        x = plant.step(x, u)
        total = total + (x * x).sum() + (u * u).sum()
    return total


def _time(plant, policy, act, x0, steps) -> float:
    policy.zero_grad(set_to_none=True)
    t0 = time.perf_counter()
    _loss(plant, act, x0, steps).backward()
    return time.perf_counter() - t0


def _same(problem, policy, x0, steps) -> float:
    """Largest difference of the loss and the weights' gradients between the two paths (float64)."""
    plant = copy.deepcopy(problem.plant).to(torch.float64)  # copies: the timed modules stay float32
    pol = copy.deepcopy(policy).double()
    x = x0.double()
    out = []
    for act in (lambda z: pol(z)[:, 0], pol.first_action):
        pol.zero_grad(set_to_none=True)
        loss = _loss(plant, act, x, steps)
        loss.backward()
        out.append((loss.detach(), [p.grad.clone() if p.grad is not None else torch.zeros_like(p)
                                    for p in pol.parameters()]))
    (la, ga), (lb, gb) = out
    rel = float((la - lb).abs() / la.abs().clamp_min(1e-300))
    # Gradients against the largest entry of all (an output bias that pi(0) = 0 cancels has a
    # gradient of rounding noise only, whose relative difference means nothing).
    scale = max(float(a.abs().max()) for a in ga)
    for a, b in zip(ga, gb, strict=True):
        rel = max(rel, float((a - b).abs().max()) / scale)
    return rel


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=int, default=1100, help="rollout batch (the suite's 1000 + mined)")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--tiny", action="store_true", help="two problems, 3 repeats, 64 states (smoke test)")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    problems = PROBLEMS[:2] if args.tiny else PROBLEMS
    repeat, states = (3, 64) if args.tiny else (args.repeat, args.states)
    rows = []
    for name in problems:
        cfg, problem, policy, x0 = _setup(name, states)
        steps = cfg.training.rollout_steps
        old, new = (lambda z, p=policy: p(z)[:, 0]), policy.first_action
        t_old, t_new = [], []
        _time(problem.plant, policy, old, x0, steps)  # warm up both
        _time(problem.plant, policy, new, x0, steps)
        for _ in range(repeat):
            t_old.append(_time(problem.plant, policy, old, x0, steps))
            t_new.append(_time(problem.plant, policy, new, x0, steps))
        a, b = statistics.median(t_old), statistics.median(t_new)
        diff = _same(problem, policy, x0, steps)
        rows.append([name, f"{problem.nx}/{problem.nu}", f"{cfg.objective.horizon} x {problem.nu}", steps,
                     f"{a * 1e3:.1f}", f"{b * 1e3:.1f}", f"{a / b:.2f}", f"{diff:.1e}"])
    text = _bench.header("The policy's first input alone in a training rollout", argv) + "\n"
    text += (f"One thread; {states} states, the derived `T` steps, forward and backward, median of {repeat}; "
             "freshly initialised derived policies.\n\n")
    text += _bench.table(["problem", "nx/nu", "outputs (N x nu)", "T", "forward(x)[:, 0] ms", "first_action ms",
                          "speed-up", "largest difference, loss and gradients (relative, float64)"], rows)
    _bench.write(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
