"""The V-only phase's mini-batches (``training.lyapunov_batch_size``)."""

from __future__ import annotations

import pytest
import torch

import nldpc
from conftest import tiny_config_dict


def _fit(problem, *, batch_size=None, seed=0, epochs=6, lr=1e-2, patience=0):
    torch.manual_seed(0)
    policy = nldpc.MLPPolicy(2, 1, 3, layers=2, width=8, saturation="clamp", u_lower=[-1.0], u_upper=[1.0])
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, offset="tangent")
    gen = torch.Generator().manual_seed(1)
    X, Xdev = 4 * torch.rand(50, 2, generator=gen) - 2, 4 * torch.rand(20, 2, generator=gen) - 2
    r = nldpc.refine_lyapunov(problem, policy, V, X, Xdev, epochs=epochs, lr=lr, steps=8, progress=False,
                              batch_size=batch_size, seed=seed, patience=patience)
    return r, [p.detach().clone() for p in V.parameters()]


def test_batches_of_all_the_states_are_the_full_batch_bits(di_problem):
    _, full = _fit(di_problem)
    for b in (50, 80):
        _, same = _fit(di_problem, batch_size=b)
        assert all(torch.equal(a, c) for a, c in zip(full, same, strict=True))


def test_mini_batches_take_more_steps_seeded(di_problem):
    r_full, full = _fit(di_problem)
    r_a, a = _fit(di_problem, batch_size=16)  # 16, 16, 16, 2: four steps an epoch
    r_b, b = _fit(di_problem, batch_size=16)
    _, c = _fit(di_problem, batch_size=16, seed=1)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))  # deterministic in the seed
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))  # the seed shuffles
    assert not all(torch.equal(x, y) for x, y in zip(a, full, strict=True))
    # Four AdamW steps an epoch move V further than one: the dev penalty falls faster.
    assert r_a.history[-1].dev["lyapunov"] < r_full.history[-1].dev["lyapunov"]
    with pytest.raises(ValueError, match="lyapunov_batch_size"):
        _fit(di_problem, batch_size=0)


def test_config_refuses_a_negative_batch_size():
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_batch_size: expected an integer >= 0"):
        nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_batch_size": -1}))


@pytest.mark.parametrize("mode", ["relative", "absolute"])
@pytest.mark.parametrize("ball", [0.0, 0.3, 100.0])
def test_trajectory_penalty_is_the_full_penalty_value_and_gradient(di_problem, mode, ball):
    """V evaluated only where a pair counts gives the penalty (and gradient) of V on every state,
    including trajectories that enter the ball and a ball holding every state."""
    from dataclasses import replace

    from nldpc.training.loss import decrease_penalty, trajectory_decrease_penalty

    problem = replace(di_problem, decrease_penalty=mode, decrease_ball=ball)
    torch.manual_seed(3)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, offset="tangent").double()
    x = torch.randn(7, 6, 2, dtype=torch.float64)
    x[:, 2:] *= 0.01  # the last states of each trajectory near the origin
    rows = []

    class Counted(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.V = V

        def forward(self, y):
            rows.append(y.shape[0])
            return self.V(y)

    got = trajectory_decrease_penalty(problem, Counted(), x)
    # With ball 0.3 in the relative mode V sees x_0, x_1, x_2 only (half the states), else all
    # (ball 0: every pair counts; absolute: every pair counts; ball 100: a single state).
    assert rows == ([21] if (mode, ball) == ("relative", 0.3) else [1] if (mode, ball) == ("relative", 100.0)
                    else [42])
    g_got = torch.autograd.grad(got, list(V.parameters()), allow_unused=True)
    v = V(x.reshape(-1, 2)).reshape(7, 6)
    want = decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1])
    g_want = torch.autograd.grad(want, list(V.parameters()), allow_unused=True)
    assert float(want.detach()) > 0 or ball == 100.0
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-15)
    for a, b in zip(g_got, g_want, strict=True):
        if b is None or a is None:
            assert (a is None or not a.any()) and (b is None or not b.any())
        else:
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("kind", ["icnn", "quadratic"])
def test_a_network_V_is_gathered_up_to_nine_tenths_of_the_states_a_quadratic_up_to_half(di_problem, kind):
    """Two thirds of the states needed: an ICNN V sees only those (its layers cost more than the
    gather), a quadratic V sees every state (the gather would cost more than it saves); the
    penalty is the full one either way."""
    from dataclasses import replace

    from nldpc.training.loss import decrease_penalty, trajectory_decrease_penalty

    problem = replace(di_problem, decrease_penalty="relative", decrease_ball=0.3)
    rows = []
    base = nldpc.ICNNLyapunov if kind == "icnn" else nldpc.QuadraticLyapunov

    class Counted(base):
        def forward(self, y):
            rows.append(y.shape[0])
            return super().forward(y)

    torch.manual_seed(4)
    V = (Counted(2, layers=2, width=8, offset="tangent") if kind == "icnn" else Counted(2)).double()
    x = torch.randn(7, 6, 2, dtype=torch.float64) + 1.0
    x[:, 3:] *= 0.01  # x_0, x_1, x_2 outside the ball: they and x_3 are needed, 28 of 42 states
    got = trajectory_decrease_penalty(problem, V, x)
    assert rows == ([28] if kind == "icnn" else [42])
    v = V(x.reshape(-1, 2)).reshape(7, 6)
    torch.testing.assert_close(got, decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1]), rtol=1e-12,
                               atol=1e-15)


@pytest.mark.parametrize("after, every", [(3, 4), (1, 2), (4, 7)])
def test_thinned_tail_is_the_head_pairs_and_every_kth_tail_pair_weighted(di_problem, after, every):
    """``thin_every`` keeps the tail pairs k = after, after + every, ... each standing for its share
    of the tail; the head's pairs all count; the mean is the weighted sum over all T pairs."""
    from dataclasses import replace

    from nldpc.training.loss import decrease_penalty, trajectory_decrease_penalty

    problem = replace(di_problem, decrease_penalty="relative", decrease_ball=0.05)
    torch.manual_seed(4)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8, offset="tangent").double()
    T = 12
    x = torch.randn(5, T + 1, 2, dtype=torch.float64) * torch.logspace(0, -2, T + 1, dtype=torch.float64)[:, None]
    v = V(x.reshape(-1, 2)).reshape(5, T + 1)
    pair = [decrease_penalty(problem, v[:, k], v[:, k + 1], x[:, k]) for k in range(T)]  # each a mean over 5
    tail = list(range(after, T, every))
    want = (sum(pair[:after]) + (T - after) / len(tail) * sum(pair[k] for k in tail)) / T
    got = trajectory_decrease_penalty(problem, V, x, thin_after=after, thin_every=every)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-15)
    assert not torch.isclose(got, decrease_penalty(problem, v[:, :-1], v[:, 1:], x[:, :-1]))  # it does thin
    # every = 1, or no tail: every pair, the unthinned value bit for bit.
    full = trajectory_decrease_penalty(problem, V, x)
    for kw in ({"thin_after": after, "thin_every": 1}, {"thin_after": T, "thin_every": every},
               {"thin_after": 0, "thin_every": every}):
        assert torch.equal(trajectory_decrease_penalty(problem, V, x, **kw), full)


def test_thinning_options_are_checked(di_problem):
    policy = nldpc.MLPPolicy(2, 1, 3, layers=2, width=8)
    V = nldpc.ICNNLyapunov(2, layers=2, width=8)
    X = torch.zeros(4, 2)
    for kw, msg in (({"thin_every": 0}, "lyapunov_thin_every: expected an integer >= 1, got 0"),
                    ({"thin_after": -1}, "lyapunov_thin_after: expected an integer >= 0, got -1")):
        with pytest.raises(ValueError, match=msg):
            nldpc.refine_lyapunov(di_problem, policy, V, X, X, epochs=1, steps=3, progress=False, **kw)
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_thin_every: expected an integer >= 1"):
        nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_thin_every": 0}))


def _stop_epoch(start: float, devs: list[float], patience: int) -> int:
    """Where the patience rule stops, read off the starting ``V``'s and a full run's dev penalties
    (an independent count)."""
    best, at = start, 0
    for e, d in enumerate(devs, 1):
        if d < best:
            best, at = d, e
        if best == 0 or e - at >= patience:
            return e
    return len(devs)


def test_patience_stops_where_the_dev_penalty_stalls_and_keeps_the_best_v(di_problem):
    full, w_full = _fit(di_problem, epochs=60, lr=0.1)
    devs = [r.dev["lyapunov"] for r in full.history]
    stop = _stop_epoch(_fit(di_problem, epochs=0)[0].best_dev_loss, devs, 3)
    assert 3 < stop < 60  # the test's setting does stall (else it tests nothing)
    r, w = _fit(di_problem, epochs=60, lr=0.1, patience=3)
    assert [h.epoch for h in r.history] == list(range(1, stop + 1)) and r.stopped_at is None
    assert [h.dev for h in r.history] == [h.dev for h in full.history[:stop]]
    # The V of the truncated run's best epoch: a run of exactly `stop` epochs, bit for bit.
    short, w_short = _fit(di_problem, epochs=stop, lr=0.1)
    assert (r.best_epoch, r.best_dev_loss) == (short.best_epoch, short.best_dev_loss)
    assert all(torch.equal(a, b) for a, b in zip(w_short, w, strict=True))
    if full.best_epoch <= stop:  # nothing later was better: the full run's V itself
        assert all(torch.equal(a, b) for a, b in zip(w, w_full, strict=True))


def test_patience_stops_at_a_zero_dev_penalty(di_problem):
    from dataclasses import replace

    inside = replace(di_problem, decrease_penalty="relative", decrease_ball=100.0)  # every pair in the ball: 0
    policy = nldpc.MLPPolicy(2, 1, 3, layers=2, width=8)
    X = torch.rand(8, 2)
    for patience, epochs_run in ((0, 5), (50, 1)):
        V = nldpc.ICNNLyapunov(2, layers=2, width=8)
        r = nldpc.refine_lyapunov(inside, policy, V, X, X, epochs=5, steps=3, progress=False, patience=patience)
        assert len(r.history) == epochs_run and r.best_dev_loss == 0 and r.stopped_at is None
    with pytest.raises(ValueError, match="lyapunov_patience: expected an integer >= 0, got -1"):
        nldpc.refine_lyapunov(inside, policy, V, X, X, epochs=1, steps=3, progress=False, patience=-1)
    with pytest.raises(nldpc.ConfigError, match="training.lyapunov_patience: expected an integer >= 0"):
        nldpc.config_from_dict(tiny_config_dict(training={"lyapunov_patience": -1}))
