"""Mining the initial states whose closed loop breaks the boxes (``training.mine_states``).

The found states are checked against a direct simulation, the rounds against their caps and
filter, and a run with mining against itself: repeated, and killed then resumed, bit for bit.
"""

from __future__ import annotations

import pytest
import torch

import nldpc
from conftest import tiny_config_dict, train_one_thread
from nldpc.rollout import closed_loop
from nldpc.run.checkpoint import load_checkpoint
from nldpc.run.config import ConfigError
from nldpc.run.experiment import resume_run, training_problem
from nldpc.training.mining import Miner, breaking_states, mining_epochs

EPOCHS = 24
# A state box close around the region (|x_i| <= 2 in |x_i| <= 2.6) and a policy without the LQR
# base: many trajectories from states the QP stabilizes break the box, so the rounds find some.
PLAIN = {"constraints": {"x_min": -2.6, "x_max": 2.6},
         "policy": {"layers": 2, "width": 8, "saturation": "clamp", "zero_at_origin": True, "base": "none"},
         "training": {"epochs": EPOCHS, "checkpoint_every": 3, "batch_size": 32},
         "initial_states": {"n_train": 80, "stabilizable_only": True}}
CONFIG = tiny_config_dict(**{**PLAIN, "training": {**PLAIN["training"], "mine_states": 2000}})


@pytest.fixture(scope="module")
def built():
    cfg = nldpc.config_from_dict(CONFIG)
    problem = nldpc.build_problem(cfg)
    torch.manual_seed(0)
    policy = nldpc.build_policy(cfg, problem)
    return cfg, problem, policy


def _breaks(problem, policy, x0: torch.Tensor, steps: int) -> torch.Tensor:
    """Per state, the largest residual of its closed loop (independent of the code under test)."""
    with torch.no_grad():
        tr = closed_loop(problem.plant, policy, x0, steps)
    s = problem.state_set
    over = torch.maximum(tr.x[:, 1:] - s.upper, s.lower - tr.x[:, 1:]).amax((1, 2))
    u = problem.input_set
    return torch.maximum(over, torch.maximum(tr.u - u.upper, u.lower - tr.u).amax((1, 2)))


def test_breaking_states_are_exactly_those_whose_closed_loop_leaves_a_box(built):
    _, problem, policy = built
    pool = problem.initial_states.sample(3000, generator=torch.Generator().manual_seed(1))
    found, worst = breaking_states(problem, policy, pool, steps=12)
    ref = _breaks(problem, policy, pool, 12)
    assert 0 < found.shape[0] < pool.shape[0], "the test needs some states that break the box and some that do not"
    assert found.shape[0] == int((ref > 0).sum())
    assert torch.equal(worst, ref[ref > 0].sort(descending=True).values)  # worst first, the same residuals
    assert torch.equal(_breaks(problem, policy, found, 12), worst)  # each returned state does break it


def test_miner_rounds_caps_filter_and_seed(built):
    cfg, problem, policy = built
    assert mining_epochs(300) == (60, 120, 180, 240) and mining_epochs(3) == (1, 2)
    seen = []

    def keep(x):  # a stand-in for the QP: only states with x_0 > 0
        seen.append(x.shape[0])
        return x[:, 0] > 0

    m = Miner(problem, pool=2000, per_round=7, epochs=EPOCHS, steps=12, seed=5, keep=keep)
    assert m(3, policy) is None and m.log == []  # not a round's epoch
    first = m(m.rounds[0], policy)
    assert 0 < first.shape[0] <= 7 and torch.all(first[:, 0] > 0)
    assert torch.all(_breaks(problem, policy, first, 12) > 0)
    assert max(seen) <= 14 and len(seen) <= 10  # chunks of 2 per_round, ten at most
    rec = m.log[0]
    assert rec["added"] == first.shape[0] and rec["breaking"] >= rec["added"] and rec["pool"] == 2000
    again = Miner(problem, pool=2000, per_round=7, epochs=EPOCHS, steps=12, seed=5, keep=keep)(m.rounds[0], policy)
    assert torch.equal(first, again)  # seeded by the run's seed and the round
    other = Miner(problem, pool=2000, per_round=7, epochs=EPOCHS, steps=12, seed=6, keep=keep)(m.rounds[0], policy)
    assert not torch.equal(first, other)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return train_one_thread(CONFIG, tmp_path_factory.mktemp("mined") / "run")


def _identical(a, b) -> None:
    for x, y in ((a.policy, b.policy), (a.lyapunov, b.lyapunov)):
        sa, sb = x.state_dict(), y.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa), "not bit-identical"


def test_a_mining_run_adds_breaking_states_and_repeats_bit_for_bit(tmp_path, reference, one_thread):
    t = reference.info["training"]
    rounds = t["mining_rounds"]
    assert [r["epoch"] for r in rounds] == list(mining_epochs(EPOCHS))
    assert t["mined_states"] == sum(r["added"] for r in rounds) > 0
    assert all(r["added"] <= max(1, 80 // 40) for r in rounds)
    assert reference.training.other == {}, "mined_states / mining_rounds are typed fields"
    again = nldpc.train_run(nldpc.config_from_dict(CONFIG), tmp_path / "again", progress=False)
    _identical(again, reference)
    plain = nldpc.train_run(nldpc.config_from_dict(tiny_config_dict(**PLAIN)), tmp_path / "plain", progress=False)
    assert not torch.equal(plain.policy.state_dict()["net.0.weight"], reference.policy.state_dict()["net.0.weight"])


class _Killed(Exception):
    pass


def test_a_run_killed_after_a_round_resumes_with_the_mined_states_bit_identical(tmp_path, reference, one_thread):
    calls = {"n": 0}

    def kill_at_11() -> bool:  # the checkpoint is then of epoch 9, after the first two rounds (4, 9)
        calls["n"] += 1
        if calls["n"] == 11:
            raise _Killed
        return False

    run_dir = tmp_path / "run"
    with pytest.raises(_Killed):
        nldpc.train_run(nldpc.config_from_dict(CONFIG), run_dir, progress=False, stop=kill_at_11)
    ckpt = load_checkpoint(run_dir / "checkpoint.safetensors")
    assert ckpt.epoch == 9 and [e for e, _ in ckpt.added] == [4, 9]
    problem = training_problem(nldpc.build_problem(nldpc.config_from_dict(CONFIG)), 0.0)
    assert all(a.shape[1] == problem.nx for _, a in ckpt.added)
    resumed = resume_run(run_dir, progress=False)
    _identical(resumed, reference)
    assert resumed.info["training"]["mined_states"] == reference.info["training"]["mined_states"]


def test_mining_options_are_checked():
    with pytest.raises(ConfigError, match="training.mine_states"):
        nldpc.config_from_dict(tiny_config_dict(training={"mine_states": -1}))
    from nldpc.training.loop import train

    cfg = nldpc.config_from_dict(CONFIG)
    problem = nldpc.build_problem(cfg)
    nets = nldpc.build_policy(cfg, problem), nldpc.build_lyapunov(cfg, problem)
    with pytest.raises(ValueError, match="start_epoch"):
        train(problem, *nets, torch.zeros(4, 2), torch.zeros(4, 2), epochs=2, added=[(3, torch.zeros(1, 2))],
              progress=False)
    with pytest.raises(ValueError, match="not supported with group"):  # checked before the group is used
        train(problem, *nets, torch.zeros(4, 2), torch.zeros(4, 2), epochs=2, augment=lambda e, p: None,
              progress=False, group=object())


def test_the_recipe_mines_50_n_train_but_not_under_torchrun_and_a_given_pool_wins():
    from nldpc.run.experiment import _recipe_mining_alone
    from nldpc.run.recipe import derive_config

    data = tiny_config_dict(recipe="derived")
    for sec in ("objective", "training", "policy", "lyapunov"):
        data.pop(sec)
    data["objective"] = {"Q_x": 5.0, "Q_u": 0.5}
    data["initial_states"] = {"low": -2.0, "high": 2.0, "n_train": 64}
    user = nldpc.config_from_dict(data)
    derived = derive_config(user)
    assert derived.training.mine_states == 50 * 64
    # Under a process group the recipe's pool is dropped (recorded as 0); one process keeps it.
    assert _recipe_mining_alone(derived, user.given, object()).training.mine_states == 0
    assert _recipe_mining_alone(derived, user.given, None) is derived
    data["training"] = {"mine_states": 100}
    user = nldpc.config_from_dict(data)
    assert derive_config(user).training.mine_states == 100
    assert _recipe_mining_alone(derive_config(user), user.given, object()).training.mine_states == 100


@pytest.mark.parametrize("rollout", ["closed_loop", "open_loop"])
def test_mined_rows_enter_the_constraint_penalties_only(built, rollout):
    from nldpc.training.loss import nldpc_loss

    cfg, problem, policy = built
    V = nldpc.build_lyapunov(cfg, problem)
    gen = torch.Generator().manual_seed(4)
    X, M = 4 * torch.rand(10, 2, generator=gen) - 2, 6 * torch.rand(3, 2, generator=gen) - 3
    kw = {"rollout": rollout, "steps": 9}
    both, traj = nldpc_loss(problem, policy, V, torch.cat([X, M]), cost_rows=10, **kw)
    alone, _ = nldpc_loss(problem, policy, V, X, **kw)
    mined, _ = nldpc_loss(problem, policy, V, M, **kw)
    assert torch.allclose(both.objective, alone.objective) and torch.allclose(both.lyapunov, alone.lyapunov)
    for name in ("state", "input", "terminal"):  # each row counts once there, the mined ones too
        want = (10 * getattr(alone, name) + 3 * getattr(mined, name)) / 13
        assert torch.allclose(getattr(both, name), want), name
    assert not torch.allclose(mined.state, alone.state) and traj.x.shape[0] == 13
    with pytest.raises(ValueError, match="cost_rows"):
        nldpc_loss(problem, policy, V, X, cost_rows=11, **kw)
