"""Training on small seeded problems: it learns, selects on dev, stops on divergence, repeats."""

from __future__ import annotations

import pytest
import torch

import nldpc
from nldpc.nn.policy import MLPPolicy


def _models(seed=0):
    torch.manual_seed(seed)
    return (MLPPolicy(2, 1, 3, layers=2, width=16, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                      zero_at_origin=True),
            nldpc.ICNNLyapunov(2, layers=2, width=16))


def test_training_lowers_the_loss_and_stabilizes(di_problem):
    pol, V = _models()
    gen = torch.Generator().manual_seed(0)
    X = di_problem.initial_states.sample(256, generator=gen)
    Xdev = di_problem.initial_states.sample(128, generator=gen)
    before = nldpc.nldpc_loss(di_problem, pol, V, Xdev, rollout="closed_loop", steps=15)[0].total.item()
    res = nldpc.train(di_problem, pol, V, X, Xdev, epochs=150, lr=5e-3, rollout="closed_loop",
                      rollout_steps=15, progress=False)
    after = nldpc.nldpc_loss(di_problem, pol, V, Xdev, rollout="closed_loop", steps=15)[0].total.item()
    assert after < 0.5 * before
    assert res.best_dev_loss == pytest.approx(after, rel=1e-5)
    assert res.best_epoch == min(res.history, key=lambda r: r.dev["total"]).epoch
    # The learned closed loop brings states of |x_i| <= 1 close to the origin without violations.
    x0 = nldpc.uniform_box_states(nldpc.Box.symmetric(1.0, 2), 200, seed=9)
    ev = nldpc.evaluate(di_problem, pol, V, x0, steps=40, reach_tol=0.05)
    assert ev.reach_rate > 0.95
    assert ev.input_violations == 0 and ev.state_violations == 0


def test_training_is_deterministic(di_problem):
    gen = torch.Generator().manual_seed(0)
    X = di_problem.initial_states.sample(64, generator=gen)
    weights = []
    for _ in range(2):
        pol, V = _models(seed=5)
        nldpc.train(di_problem, pol, V, X, X, epochs=5, batch_size=16, seed=2, rollout="closed_loop",
                    progress=False)
        weights.append([p.detach().clone() for p in (*pol.parameters(), *V.parameters())])
    assert all(torch.equal(a, b) for a, b in zip(*weights, strict=True))


def test_divergence_stops_with_the_term_and_keeps_last_good_weights(di_problem):
    pol, V = _models()
    calls = {"n": 0}

    class Exploding(nldpc.Plant):
        nx, nu = 2, 1

        def step(self, x, u):
            calls["n"] += 1
            out = di_problem.plant.step(x, u)
            return out * float("inf") if calls["n"] > 40 else out

    problem = nldpc.ControlProblem(
        plant=Exploding(), horizon=3, Q_x=5.0, Q_u=0.5, state_set=di_problem.state_set,
        input_set=di_problem.input_set, initial_states=di_problem.initial_states)
    X = torch.randn(8, 2)
    with pytest.raises(nldpc.TrainingDiverged, match=r"diverged at epoch \d+: the '(dev )?(objective|total)' term"):
        nldpc.train(problem, pol, V, X, X, epochs=50, rollout="closed_loop", progress=False)
    assert all(torch.isfinite(p).all() for p in (*pol.parameters(), *V.parameters()))


def test_bad_training_options_fail_before_training(di_problem):
    pol, V = _models()
    X = torch.randn(4, 2)
    with pytest.raises(ValueError, match="training.rollout"):
        nldpc.train(di_problem, pol, V, X, X, rollout="sideways", progress=False)
    with pytest.raises(ValueError, match="training.lr"):
        nldpc.train(di_problem, pol, V, X, X, lr=-1.0, progress=False)


def test_refine_lyapunov_resumes_from_an_epoch_bit_identical_and_stops_on_request(di_problem):
    import copy

    from nldpc.training.loop import BestSoFar

    gen = torch.Generator().manual_seed(0)
    X = di_problem.initial_states.sample(32, generator=gen)
    Xdev = di_problem.initial_states.sample(16, generator=gen)
    pol, V0 = _models(seed=4)
    kw = {"epochs": 6, "lr": 1e-2, "steps": 10, "progress": False}
    full = copy.deepcopy(V0)
    ref = nldpc.refine_lyapunov(di_problem, pol, full, X, Xdev, **kw)

    saved = {}

    def keep(record, state):
        saved.update(epoch=state["epoch"], weights=copy.deepcopy(state["lyapunov"].state_dict()),
                     optimizer=copy.deepcopy(state["optimizer"].state_dict()),
                     best=BestSoFar(state["best_epoch"], state["best_dev_loss"],
                                    copy.deepcopy(state["best"])))

    first = copy.deepcopy(V0)
    stopped = nldpc.refine_lyapunov(di_problem, pol, first, X, Xdev, **kw, on_epoch=keep,
                                    stop=lambda: saved["epoch"] == 3)
    assert stopped.stopped_at == 3 and [r.epoch for r in stopped.history] == [1, 2, 3]
    assert stopped.best_epoch <= 3
    second = copy.deepcopy(V0)
    second.load_state_dict(saved["weights"])
    rest = nldpc.refine_lyapunov(di_problem, pol, second, X, Xdev, **kw, start_epoch=3,
                                 optimizer_state=saved["optimizer"], best=saved["best"])
    assert [r.epoch for r in rest.history] == [4, 5, 6] and rest.stopped_at is None
    assert [r.train for r in rest.history] == [r.train for r in ref.history[3:]]
    assert (rest.best_epoch, rest.best_dev_loss) == (ref.best_epoch, ref.best_dev_loss)
    assert all(torch.equal(a, b) for a, b in zip(second.parameters(), full.parameters(), strict=True))
