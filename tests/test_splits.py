"""The splits filtered by the stabilizability QPs: the same states as checking every candidate, for fewer QPs."""

from __future__ import annotations

import torch

import nldpc
import nldpc.baselines as baselines
from conftest import tiny_config_dict
from nldpc.run.build import _stabilizable, build_problem, make_splits

# |x_i| <= 4 of the double integrator: about a quarter of the candidates are not stabilizable, so the
# 300 states need a second round of 300 candidates.
CONFIG = tiny_config_dict(initial_states={"n_train": 200, "n_dev": 60, "n_test": 40, "low": -4.0, "high": 4.0,
                                          "stabilizable_only": True})


def _every_candidate(cfg, problem) -> torch.Tensor:
    """The splits' states as the first version drew them: every candidate of every round checked."""
    s = cfg.initial_states
    n = s.n_train + s.n_dev + s.n_test
    gen = torch.Generator().manual_seed(int(cfg.seed))
    kept, total = [], 0
    while total < n:
        cand = problem.initial_states.sample(max(n, 256), generator=gen)
        good = cand[_stabilizable(problem.linear_box_data(), cand, None)]
        kept.append(good)
        total += good.shape[0]
    return torch.cat(kept)[:n]


def test_only_the_candidates_still_needed_are_checked_and_the_splits_are_unchanged(monkeypatch):
    cfg = nldpc.config_from_dict(CONFIG)
    problem = build_problem(cfg)
    solved = []
    real = baselines.optimal_costs

    def counting(A, B, x0, **kw):
        solved.append(len(x0))
        return real(A, B, x0, **kw)

    monkeypatch.setattr(baselines, "optimal_costs", counting)
    splits = make_splits(cfg, problem)
    checked = sum(solved)
    ref = _every_candidate(cfg, problem)
    assert sum(solved) - checked == 600  # the reference checked both rounds whole
    assert torch.equal(torch.cat([splits.train, splits.dev, splits.test]), ref)
    # Round 1: all 300; round 2: one chunk of 256 (at least that many, for few calls) covers the rest.
    assert solved[:2] == [300, 256] and checked == 556
