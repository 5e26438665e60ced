"""The ICNN's learned quadratic term ``||R x||^2`` (``quadratic_rank``, issue 17): the module, its
description, the verifier's bounds, the local form, the ``V`` phase's feasible start and the config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import conftest
import nldpc
from conftest import tiny_config_dict
from nldpc.certificates import verify_region
from nldpc.certificates.bounds import LinBounds
from nldpc.certificates.networks import closed_loop_model, lyapunov_model
from nldpc.nn.lyapunov import describe_lyapunov
from nldpc.run.config import ConfigError, config_from_dict
from nldpc.training.local_lyapunov import feasible_start, local_excess, local_form

F64 = torch.float64
DI_A, DI_B = np.array(conftest.DI_A), np.array(conftest.DI_B)
pytestmark = pytest.mark.usefixtures("one_thread")


def icnn(nx=3, rank=3, seed=0, act="relu", scale=1.0):
    torch.manual_seed(seed)
    V = nldpc.ICNNLyapunov(nx, layers=2, width=8, activation_name=act, offset="tangent", eps=0.01,
                           quadratic_rank=rank)
    if rank:
        with torch.no_grad():
            V.R.copy_(scale * torch.randn(rank, nx))
    return V.double().eval()


def _cells(count: int, n: int, *, seed: int, scale: float, width: float):
    """``count`` random cells (centres ~ N(0, scale^2), radii U(0, width)) and 300 points in each."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(count, n, generator=g, dtype=F64) * scale
    r = torch.rand(count, n, generator=g, dtype=F64) * width
    return c, r, c[:, None] + r[:, None] * (2 * torch.rand(count, 300, n, generator=g, dtype=F64) - 1)


def test_module_adds_the_squared_norm_of_R_x():
    V = icnn(rank=2)
    plain = nldpc.ICNNLyapunov(3, layers=2, width=8, offset="tangent", eps=0.01).double()
    plain.load_state_dict({k: v for k, v in V.state_dict().items() if k != "R"})
    x = torch.randn(50, 3, dtype=F64)
    with torch.no_grad():
        want = plain(x) + ((x @ V.R.T) ** 2).sum(1)
        torch.testing.assert_close(V(x), want, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(describe_lyapunov(V)(x), V(x), rtol=1e-13, atol=1e-13)
    assert describe_lyapunov(V).R.shape == (2, 3)
    assert describe_lyapunov(plain).R is None and "R" not in plain.state_dict()


def test_R_starts_scaled_and_nonzero():
    V = nldpc.ICNNLyapunov(2, layers=1, width=4, quadratic_rank=2, init_scale=[4.0, 0.5])
    torch.testing.assert_close(V.R.detach(), torch.tensor([[0.25, 0.0], [0.0, 2.0]]))


@pytest.mark.parametrize("rank", [-1, 4, 1.5, True])
def test_bad_rank_is_refused_by_name(rank):
    with pytest.raises(ValueError, match="quadratic_rank"):
        nldpc.ICNNLyapunov(3, layers=1, width=4, quadratic_rank=rank)


@pytest.mark.parametrize("act", ["relu", "smooth_relu"])
def test_verifier_bounds_contain_sampled_values(act):
    V = icnn(act=act, seed=1)
    m = lyapunov_model(V)
    c, r, pts = _cells(40, 3, seed=2, scale=2.0, width=0.5)
    xb = LinBounds.cells(c, r)
    vb = m.bounds(xb)
    lo, hi = vb.concretize()
    with torch.no_grad():
        v = V(pts.reshape(-1, 3)).reshape(40, 300)
    assert torch.all(v >= lo[0][:, None] - 1e-11) and torch.all(v <= hi[0][:, None] + 1e-11)
    assert torch.all(v.min(1).values >= m.lower(xb, vb) - 1e-11)
    # zero-width cells: tight, so a model that dropped or doubled ||R x||^2 would fail
    plo, phi = m.bounds(LinBounds.cells(c, torch.zeros_like(c))).concretize()
    with torch.no_grad():
        vc = V(c)
    assert torch.all(plo[0] <= vc + 1e-12) and torch.all(vc <= phi[0] + 1e-12)
    assert float((phi - plo).max()) < 1e-9


def test_decrease_bound_contains_sampled_differences():
    K, _ = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 1, layers=2, width=8, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=np.asarray(K).reshape(1, 1, 2)).double().eval()
    plant = nldpc.LinearPlant(DI_A, DI_B).double()
    cl = closed_loop_model(plant, pol)
    V = icnn(nx=2, rank=2, seed=3)
    m = lyapunov_model(V)
    c, r, pts = _cells(60, 2, seed=4, scale=3.0, width=0.4)
    xb = LinBounds.cells(c, r)
    _, _, fb = cl.step(xb)
    _, _, dhi = m.pair(xb, fb)
    flat = pts.reshape(-1, 2)
    with torch.no_grad():
        d = (V(plant.step(flat, pol.first_action(flat))) - V(flat)).reshape(60, 300)
    assert torch.all(d.max(1).values <= dhi + 1e-10)
    # zero-width cells: the bound is the difference itself, to rounding
    _, _, f0 = cl.step(LinBounds.cells(c, torch.zeros_like(c)))
    _, _, d0 = m.pair(LinBounds.cells(c, torch.zeros_like(c)), f0)
    with torch.no_grad():
        dc = V(plant.step(c, pol.first_action(c))) - V(c)
    assert torch.all(d0 >= dc - 1e-10) and float((d0 - dc).max()) < 1e-8


def _excess(M: torch.Tensor, V) -> float:
    with torch.no_grad():
        return float(local_excess(M, local_form(V)))


def _di_problem():
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(DI_A, DI_B), horizon=1, Q_x=1.0, Q_u=1.0,
        state_set=nldpc.Box.symmetric(10.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))


def _lqr_policy():
    K, _ = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=np.asarray(K).reshape(1, 1, 2))
    with torch.no_grad():
        pol.net[-1].weight.zero_()
        pol.net[-1].bias.zero_()
    return pol.eval()


def test_verifier_reasons_about_R_a_broken_pair_is_refused():
    """The same ICNN verifies with a Lyapunov R and is refused with an R along which the loop expands:
    a verifier that left ``||R x||^2`` out would give both the same verdict."""
    prob, pol = _di_problem(), _lqr_policy()
    with torch.no_grad():
        M = (closed_loop_model(prob.plant, pol).A + closed_loop_model(prob.plant, pol).B
             @ pol.first_action(torch.eye(2, dtype=torch.float32)).T.double()).numpy()
    P = nldpc.lqr.discrete_lyapunov(M, np.eye(2))
    good = nldpc.ICNNLyapunov(2, layers=1, width=4, offset="tangent", eps=1e-3, quadratic_rank=2)
    with torch.no_grad():
        for p in good.parameters():
            p.zero_()
        good.U_raw[0].fill_(-30.0)  # the ICNN part ~ 0: V ~ x'(eps I + R'R) x
        good.R.copy_(torch.as_tensor(np.linalg.cholesky(P).T, dtype=torch.float32))
    cert = verify_region(prob, pol, good, time_limit=60, rtol=1e-2, volume_samples=0, close_ball=False, ball=0.05)
    assert cert.verified, cert.statement()
    bad = nldpc.ICNNLyapunov(2, layers=1, width=4, offset="tangent", eps=1e-3, quadratic_rank=1)
    bad.load_state_dict({k: v for k, v in good.state_dict().items() if k != "R"}, strict=False)
    with torch.no_grad():  # a direction that M stretches in this norm: V grows along some trajectories
        w, vec = np.linalg.eig(M.T @ M)
        bad.R.copy_(10 * torch.as_tensor(vec[:, np.argmax(w.real)].real[None, :], dtype=torch.float32))
    x = torch.randn(4000, 2, dtype=torch.float64)
    with torch.no_grad():
        Vb = bad.double()
        grows = Vb(prob.plant.double().step(x, pol.double().first_action(x))) > Vb(x)
    assert bool(grows.any())  # the pair is truly broken near the origin
    cert = verify_region(prob, pol.float(), bad.float(), time_limit=30, rtol=1e-2, volume_samples=0,
                         close_ball=False, ball=0.05)
    assert not cert.verified


def test_local_form_includes_R_and_feasible_start_meets_the_condition():
    V = icnn(nx=2, rank=2, seed=5, scale=0.1)
    R = V.R.detach()
    torch.testing.assert_close(local_form(V), 0.01 * torch.eye(2, dtype=F64) + R.T @ R)
    prob = _di_problem()
    M = torch.as_tensor(np.array([[1.0, 0.8], [-0.3, 0.6]]))  # Schur, far from contracting |x|
    assert _excess(M, V) + prob.local_margin > 0
    before = V.state_dict()["W.0.weight"].clone()
    mu = feasible_start(prob, V, M)
    assert mu > 0 and _excess(M, V) + prob.local_margin < 0
    torch.testing.assert_close(V.state_dict()["W.0.weight"], before)  # only R moved
    low = icnn(nx=2, rank=1, seed=5)
    assert feasible_start(prob, low, M) == 0.0  # rank < nx: not moved


def test_config_key_builds_the_term_and_is_checked():
    from nldpc.run.build import build_lyapunov, build_problem

    base = tiny_config_dict(lyapunov={"offset": "tangent", "quadratic_rank": 2})
    cfg = config_from_dict(base)
    V = build_lyapunov(cfg, build_problem(cfg))
    assert V.R is not None and V.R.shape == (2, 2)
    with pytest.raises(ConfigError, match="lyapunov.quadratic_rank"):
        config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic", "quadratic_rank": 2}))
    with pytest.raises(ConfigError, match="lyapunov.quadratic_rank"):
        config_from_dict(tiny_config_dict(lyapunov={"quadratic_rank": -1}))
    big = config_from_dict(tiny_config_dict(lyapunov={"quadratic_rank": 3}))
    with pytest.raises(ConfigError, match=r"lyapunov.quadratic_rank.*\[0, nx = 2\].*3"):
        build_lyapunov(big, build_problem(big))


def test_trained_run_with_the_term_meets_the_local_condition_and_round_trips(tmp_path):
    """With ReLU hidden units the local form is ``eps I + R'R``: the local term can shape it only through
    ``R``; without ``R`` it stays ``eps I`` and the condition fails on the double integrator's loop."""
    out = {}
    for rank in (0, 2):
        cfg = config_from_dict(tiny_config_dict(lyapunov={"offset": "tangent", "quadratic_rank": rank},
                                                objective={"Q_local": 10.0, "Q_x": 1.0, "Q_u": 50.0},
                                                training={"epochs": 3, "lyapunov_epochs": 30, "lyapunov_lr": 0.01}))
        run = nldpc.train_run(cfg, tmp_path / f"run{rank}", progress=False)
        out[rank] = nldpc.local_lyapunov_check(run.problem, run.policy, run.lyapunov)
        back = nldpc.load(tmp_path / f"run{rank}")
        x = torch.randn(20, 2)
        with torch.no_grad():
            assert torch.equal(back.lyapunov(x), run.lyapunov(x))
        assert (back.lyapunov.R is None) == (rank == 0)
    assert out[0].excess > 0, out
    assert out[2].excess <= -0.05 + 1e-3


@pytest.mark.parametrize("act", ["relu", "leaky_relu"])
def test_learned_part_is_exactly_zero_on_the_origins_affine_piece_and_bounds_still_contain(act):
    """Tangent offset, piecewise-linear units: on cells where every unit keeps its side at 0 the learned
    part is 0 exactly; the bound must say so there (it did not: the deviations of a cell went through
    ``g`` and ``grad g(0)' y`` without cancelling), and still contain the sampled values everywhere."""
    from nldpc.certificates.bounds import LinBounds as LB

    V = icnn(nx=3, rank=0, seed=6, act=act)
    m = lyapunov_model(V)
    assert m.pattern0 is not None
    g = torch.Generator().manual_seed(7)
    c = (2 * torch.rand(400, 3, generator=g, dtype=F64) - 1) * 0.6
    r = torch.rand(400, 3, generator=g, dtype=F64) * 0.05
    pts = c[:, None] + r[:, None] * (2 * torch.rand(400, 200, 3, generator=g, dtype=F64) - 1)
    # a cell with a deviation (as a policy's kink gives F(x)): y = centre + radius s + [-d, d]
    xb = LB.cells(c, r)
    dev = xb.D.clone()
    dev[:, -1] = 1e-3
    yb = LB(xb.C, dev)
    _, zero = m.zero_piece(yb)
    assert 0 < int(zero.sum()) < 400  # both kinds of cells occur
    lo, hi = m.learned(yb).concretize()
    assert torch.all(lo[0, zero] == 0) and torch.all(hi[0, zero] == 0)
    with torch.no_grad():
        h = V.act_out(V.centered(pts.reshape(-1, 3))).reshape(400, 200)
    assert torch.all(h[zero].abs() <= 1e-12)  # the truth, by direct evaluation
    assert torch.all(h >= lo[0][:, None] - 1e-12) and torch.all(h <= hi[0][:, None] + 1e-12)
    # without the test, the same cells' bounds are wider than the deviation
    plain = dataclasses.replace(m, pattern0=None)
    assert float(plain.learned(yb).concretize()[1][0, zero].max()) > 1e-4
    value = lyapunov_model(nldpc.ICNNLyapunov(3, layers=2, width=8, activation_name=act).double())
    assert value.pattern0 is None  # the value offset has no zero piece
    assert lyapunov_model(icnn(nx=3, rank=0, act="smooth_relu")).pattern0 is None


def test_quadratic_init_starts_R_from_a_matrix_and_is_checked():
    P = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 1.0]])
    V = nldpc.ICNNLyapunov(3, layers=1, width=4, quadratic_rank=3, quadratic_init=P).double()
    np.testing.assert_allclose((V.R.T @ V.R).detach().numpy(), P, rtol=1e-6, atol=1e-6)
    low = nldpc.ICNNLyapunov(3, layers=1, width=4, quadratic_rank=1, quadratic_init=P).double()
    lam, Q = np.linalg.eigh(P)
    np.testing.assert_allclose((low.R.T @ low.R).detach().numpy(), lam[-1] * np.outer(Q[:, -1], Q[:, -1]),
                               rtol=1e-5, atol=1e-6)  # the largest eigenpair
    skew = np.eye(3)
    skew[0, 1] = 2.0
    for bad, match in ((np.eye(2), "shape"), (skew, "symmetric"), (-np.eye(3), "semidefinite")):
        with pytest.raises(ValueError, match=f"quadratic_init.*{match}"):
            nldpc.ICNNLyapunov(3, layers=1, width=4, quadratic_rank=2, quadratic_init=bad)
    with pytest.raises(ValueError, match="quadratic_rank >= 1"):
        nldpc.ICNNLyapunov(3, layers=1, width=4, quadratic_init=P)


def test_config_lqr_start_is_the_cost_to_go_over_its_mean_on_the_region():
    from nldpc.run.build import _lqr, build_lyapunov, build_problem

    cfg = config_from_dict(tiny_config_dict(lyapunov={"offset": "tangent", "quadratic_rank": 2,
                                                      "quadratic_init": "lqr"}))
    prob = build_problem(cfg)
    V = build_lyapunov(cfg, prob)
    _, P = _lqr(prob, "test")
    x = (torch.rand(200_000, 2, generator=torch.Generator().manual_seed(0), dtype=F64) * 2 - 1) * 2.0  # |x_i| <= 2
    c0 = float(((x @ torch.as_tensor(P)) * x).sum(1).mean())
    np.testing.assert_allclose((V.R.T @ V.R).detach().double().numpy(), P / c0, rtol=1e-2)


def test_zero_start_leaves_the_joint_phase_alone_and_the_V_phase_starts_R_at_a_lyapunov_matrix(tmp_path):
    """``quadratic_init = "zero"``: through the joint phase R stays 0 and the policy is bit for bit the one
    trained without the term; the V phase then starts R at a Lyapunov matrix of the policy's linearization."""
    base = {"objective": {"Q_local": 10.0, "Q_x": 1.0, "Q_u": 50.0}, "training": {"epochs": 3, "lyapunov_epochs": 0}}
    runs = {}
    for rank in (0, 2):
        cfg = config_from_dict(tiny_config_dict(lyapunov={"offset": "tangent", "quadratic_rank": rank,
                                                          "quadratic_init": "zero"}, **base))
        runs[rank] = nldpc.train_run(cfg, tmp_path / f"joint{rank}", progress=False)
    assert torch.equal(runs[2].lyapunov.R.detach(), torch.zeros(2, 2))
    for (k, a), b in zip(runs[0].policy.state_dict().items(), runs[2].policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    cfg = config_from_dict(tiny_config_dict(lyapunov={"offset": "tangent", "quadratic_rank": 2,
                                                      "quadratic_init": "zero"},
                                            **{**base, "training": {"epochs": 3, "lyapunov_epochs": 1,
                                                                    "lyapunov_lr": 1e-9}}))
    run = nldpc.train_run(cfg, tmp_path / "both", progress=False)
    assert bool((run.lyapunov.R != 0).any())
    check = nldpc.local_lyapunov_check(run.problem, run.policy, run.lyapunov)
    assert check.excess <= -run.problem.local_margin + 1e-3


def test_quadratic_start_normalises_on_the_states_and_skips_a_nonzero_R():
    from nldpc.training.local_lyapunov import quadratic_start

    prob = _di_problem()
    M = torch.as_tensor(np.array([[1.0, 0.8], [-0.3, 0.6]]))
    V = nldpc.ICNNLyapunov(2, layers=1, width=4, offset="tangent", quadratic_rank=2,
                           quadratic_init=np.zeros((2, 2))).double()
    X = torch.randn(500, 2, dtype=F64)
    with torch.no_grad():
        v0 = float(V(X).mean())
    assert quadratic_start(prob, V, M, X)
    with torch.no_grad():  # a tenth of V's mean on the states
        assert float(((X @ V.R.T) ** 2).sum(1).mean()) == pytest.approx(0.1 * v0, rel=1e-9)
    feasible_start(prob, V, M)  # what the V phase does next (eps I is not small beside so small an R'R)
    assert _excess(M, V) <= -prob.local_margin
    before = V.R.detach().clone()
    assert not quadratic_start(prob, V, M, X) and torch.equal(V.R.detach(), before)
