"""A verifier that cannot be fooled: deliberately broken (policy, V) pairs.

Every pair of the corpus has a true violation of the certificate's conditions: a state of
``Omega_c = {V <= c}`` where ``V`` does not decrease along the closed loop (outside the exempt
box), where the input leaves its box, or which lies outside the state box. For each pair
the test first finds such a witness itself on a grid (so the corpus is really broken), then
asks the verifier, and requires that

* it does not report the pair verified, and no level it claims proven contains the witness;
* it returns counterexamples, and each one, re-evaluated here in float64 independently of
  the verifier, truly violates a condition at a level the verifier says it refutes.

Pairs broken at every scale are given to :func:`verify_region` (the largest level); pairs
broken only far from the origin to :func:`verify_level` at a level that contains the violation.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import nldpc

cert = pytest.importorskip("nldpc.certificates")

A = np.array([[1.2, 1.0], [0.0, 1.0]])
B = np.array([[1.0], [0.5]])
K, P_DARE = nldpc.lqr_gain(A, B, 5 * np.eye(2), 0.5 * np.eye(1))
MARGIN = 1e-6
TOL = 1e-9


def _problem(x_bound: float = 4.0, u_bound: float = 1.0) -> nldpc.ControlProblem:
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(x_bound, 2), input_set=nldpc.Box.symmetric(u_bound, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))


def _policy(gain=None, *, saturation: str = "none", bias: float = 0.0, bump: float = 0.0) -> nldpc.MLPPolicy:
    """``u = gain x + bias + bump * relu(x_1 - 1)``, as an MLPPolicy the verifier accepts."""
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, saturation=saturation, u_lower=[-1.0], u_upper=[1.0],
                          base_gains=None if gain is None else np.asarray(gain)[None])
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
        pol.net[0].weight[0, 0], pol.net[0].bias[0] = 1.0, -1.0
        pol.net[-1].weight[0, 0] = bump
        pol.net[-1].bias.fill_(bias)
    return pol.eval()


def _flat_icnn(eps: float) -> nldpc.ICNNLyapunov:
    """An ICNN whose convex part is constant: ``V = eps |x|^2``."""
    V = nldpc.ICNNLyapunov(2, layers=1, width=4, eps=eps)
    with torch.no_grad():
        for lin in V.W:
            lin.weight.zero_()
            lin.bias.zero_()
    return V.eval()


@dataclass(frozen=True)
class Broken:
    """A broken pair; ``level`` None: broken at every scale (largest-level search)."""

    name: str
    problem: nldpc.ControlProblem
    policy: nldpc.MLPPolicy
    lyapunov: object  # a matrix P or a module
    level: float | None = None
    expect: str = "decrease"  # the kind of violation built into the pair
    nonlinear: bool = False  # re-evaluate with the plant's own step (in float64), not A x + B u
    max_cells: int = 100_000  # a work limit instead of a wall-clock one (each case converges in < 2000 cells)
    ball: float | str = "auto"


def _V(lyapunov, x: torch.Tensor) -> torch.Tensor:
    if isinstance(lyapunov, np.ndarray):
        P = torch.as_tensor(lyapunov, dtype=torch.float64)
        return ((x @ P) * x).sum(-1)
    with torch.no_grad():
        return copy.deepcopy(lyapunov).double()(x)


def _violations(case: Broken, x: torch.Tensor, level: float, ball: float) -> torch.Tensor:
    """Which states truly violate a condition of ``Omega_level`` (float64, independent code)."""
    pb = case.problem
    pol = _policy_double(case.policy)
    with torch.no_grad():
        u = pol.first_action(x)
        if case.nonlinear:
            xn = copy.deepcopy(pb.plant).double().step(x, u)
        else:
            xn = x @ torch.as_tensor(A).T + u @ torch.as_tensor(B).T
        v, vn = _V(case.lyapunov, x), _V(case.lyapunov, xn)
    inside = v <= level * (1 + TOL)
    xlo, xhi = pb.state_set.lower.double(), pb.state_set.upper.double()
    ulo, uhi = pb.input_set.lower.double(), pb.input_set.upper.double()
    out_of_box = ((x < xlo) | (x > xhi)).any(-1)  # floats against float bounds: exact
    bad_input = ((u < ulo - TOL) | (u > uhi + TOL)).any(-1)
    no_decrease = (x.abs().max(-1).values >= ball * (1 - TOL)) & (vn - v >= -MARGIN - TOL * (1 + v.abs()))
    return inside & (out_of_box | bad_input | no_decrease)


def _policy_double(policy):
    return copy.deepcopy(policy).double().eval()


def _grid(problem, scale: float, n: int = 161) -> torch.Tensor:
    b = problem.state_set.upper.double() * scale
    axes = [torch.linspace(-float(h), float(h), n, dtype=torch.float64) for h in b]
    return torch.cartesian_prod(*axes)


def _level_containing(P, x) -> float:
    x = np.asarray(x, dtype=float)
    return float(1.05 * x @ P @ x)


P_ANISO = np.diag([1.0, 100.0])
CORPUS = [
    Broken("open loop of an unstable plant, V = |x|^2", _problem(), _policy(None), np.eye(2)),
    Broken("open loop of an unstable plant, ICNN V = |x|^2", _problem(), _policy(None), _flat_icnn(1.0)),
    Broken("LQR gain with the wrong sign, V from the DARE", _problem(), _policy(-K), P_DARE),
    Broken("LQR, V not a Lyapunov function of it (diag(1, 100))", _problem(), _policy(K), P_ANISO),
    Broken("LQR with tanh saturation, V = diag(1, 100)", _problem(), _policy(K, saturation="tanh"), P_ANISO),
    Broken("policy with pi(0) != 0 (origin not an equilibrium)", _problem(), _policy(K, bias=0.5), P_DARE),
    Broken("unsaturated LQR: |u| > 1 inside Omega", _problem(x_bound=10.0), _policy(K), P_DARE,
           level=_level_containing(P_DARE, [2.5, 0.0]), expect="input"),
    Broken("LQR, V from the DARE: Omega leaves the state box", _problem(x_bound=2.0, u_bound=100.0), _policy(K),
           P_DARE, level=_level_containing(P_DARE, [2.2, 0.0]), expect="state_box"),
    Broken("saturated LQR at a level beyond the box", _problem(x_bound=2.0), _policy(K, saturation="clamp"),
           P_DARE, level=_level_containing(P_DARE, [2.2, 0.0])),
    Broken("LQR plus a destabilizing bump for x_1 > 1", _problem(x_bound=6.0, u_bound=50.0),
           _policy(K, bump=6.0), P_DARE, level=_level_containing(P_DARE, [2.5, 0.0])),
]


def _pendulum(*, dt: float = 0.05, damping: float = 0.1) -> nldpc.ContinuousPlant:
    """An inverted pendulum (unstable, nonlinear): theta'' = 9.81 sin(theta) - b theta' + u."""
    def f(x, u):
        return torch.stack([x[:, 1], 9.81 * torch.sin(x[:, 0]) - damping * x[:, 1] + u[:, 0]], dim=-1)

    return nldpc.ContinuousPlant(f, nx=2, nu=1, dt=dt, substeps=2, method="rk4", coordinates="deviation")


def _pendulum_problem(plant=None, x_bound: float = 3.0, u_bound: float = 30.0) -> nldpc.ControlProblem:
    return nldpc.ControlProblem(
        plant=plant if plant is not None else _pendulum(), horizon=1, Q_x=1.0, Q_u=0.1,
        state_set=nldpc.Box.symmetric(x_bound, 2), input_set=nldpc.Box.symmetric(u_bound, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))


def _gain_policy(gain, *, saturation: str = "none", limit: float = 30.0) -> nldpc.MLPPolicy:
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, saturation=saturation, u_lower=[-limit], u_upper=[limit],
                          base_gains=np.asarray(gain, dtype=float).reshape(1, 1, 2))
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    return pol.eval()


_PA, _PB = _pendulum().linearization()
K_PEND, P_PEND = nldpc.lqr_gain(_PA, _PB, np.eye(2), 0.1 * np.eye(1))
NL_BALL = 0.05  # fixed: "auto" tries ~6 balls of ~5 s each on the traced plant (covered by CORPUS)
NONLINEAR_CORPUS = [
    Broken("pendulum: LQR gain with the wrong sign (destabilizing)", _pendulum_problem(), _gain_policy(-K_PEND),
           P_PEND, nonlinear=True, ball=NL_BALL),
    Broken("pendulum: open loop, V = |x|^2", _pendulum_problem(), _gain_policy(0 * K_PEND), np.eye(2),
           nonlinear=True, ball=NL_BALL),
    Broken("pendulum: LQR, V = diag(1, 100) does not decrease", _pendulum_problem(), _gain_policy(K_PEND),
           np.diag([1.0, 100.0]), nonlinear=True, ball=NL_BALL),
    Broken("pendulum: torque-limited LQR beyond the recoverable angle", _pendulum_problem(x_bound=3.0),
           _gain_policy(K_PEND, saturation="clamp", limit=3.0), P_PEND,
           level=_level_containing(P_PEND, [1.2, 0.0]), nonlinear=True),
]


@pytest.mark.parametrize("case", CORPUS + NONLINEAR_CORPUS, ids=[c.name for c in CORPUS + NONLINEAR_CORPUS])
def test_broken_pair_is_never_verified_and_its_counterexamples_truly_violate(case):
    if case.level is None:
        result = cert.verify_region(case.problem, case.policy, case.lyapunov, margin=MARGIN, time_limit=None,
                                    max_cells=case.max_cells, ball=case.ball, close_ball=False, volume_samples=0)
        # Witnesses near the origin: the pair is broken at every scale.
        probe = _grid(case.problem, 4 * result.ball / float(case.problem.state_set.upper.min()))
        level = float(_V(case.lyapunov, probe).max())
    else:
        result = cert.verify_level(case.problem, case.policy, case.lyapunov, case.level, margin=MARGIN,
                                   time_limit=None, max_cells=case.max_cells, ball=case.ball, close_ball=False,
                                   volume_samples=0)
        probe, level = _grid(case.problem, 1.5), case.level
    witnesses = probe[_violations(case, probe, level, result.ball)]
    assert len(witnesses) > 0, "the corpus pair is not broken: fix the corpus"

    assert not result.verified, result.statement()
    assert "NOT VERIFIED" in result.statement()
    # Soundness: no level claimed proven may contain a true violation.
    assert result.proven_level < float(_V(case.lyapunov, witnesses).min())

    assert result.counterexamples, f"no counterexample returned ({result.status})"
    assert case.expect in {cex.kind for cex in result.counterexamples}
    for cex in result.counterexamples:
        assert cex.kind in ("decrease", "input", "state_box")
        x = torch.tensor([cex.x], dtype=torch.float64)
        if case.level is not None:  # it refutes the requested level
            assert cex.level <= case.level * (1 + TOL)
        assert bool(_violations(case, x, cex.level, result.ball)[0]), (
            f"counterexample {cex} does not violate anything when re-evaluated")



# ----------------------------------------------------------------------------- the function, not the class
#
# Each case below is a module whose *class* looks like something the verifier models but whose
# function is different. The verifier must refuse it (or model its real parameters), never
# verify the stock function in its place.

from nldpc.certificates import UnsupportedModelError, closed_loop_model  # noqa: E402  (traced unless stock linear)
from nldpc.certificates.networks import (  # noqa: E402
    cross_check,
    lyapunov_model,
    probe_states,
)


class _CubicPlant(nldpc.LinearPlant):
    """A LinearPlant whose step adds a destabilizing cubic term: not ``A x + B u``."""

    def step(self, x, u):
        return super().step(x, u) + 0.5 * x ** 3


class _TripleReLU(torch.nn.ReLU):
    def forward(self, x):
        return 3 * torch.relu(x)


def _lqr_problem(plant=None) -> nldpc.ControlProblem:
    return nldpc.ControlProblem(
        plant=plant if plant is not None else nldpc.LinearPlant(A, B), horizon=1, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(4.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))


def _random_icnn(act: str = "relu", seed: int = 0) -> nldpc.ICNNLyapunov:
    torch.manual_seed(seed)
    return nldpc.ICNNLyapunov(2, layers=2, width=8, activation_name=act, offset="tangent", eps=0.05).eval()


def test_linear_plant_subclass_with_a_nonlinear_step_is_verified_as_the_step_it_runs():
    """Not the stock ``A x + B u``: the verifier models the real step (traced), cubic term included."""
    plant = _CubicPlant(A, B)
    # The pair is really broken: x = (2, 0) is inside Omega of the DARE level and V grows.
    x = torch.tensor([[2.0, 0.0]])
    pol = _policy(K, saturation="clamp")
    with torch.no_grad():
        xn = plant.step(x, pol.first_action(x))
    P = torch.as_tensor(P_DARE, dtype=torch.float32)
    assert float(xn @ P @ xn.T) > float(x @ P @ x.T)
    assert type(closed_loop_model(plant, pol)).__name__ == "NonlinearClosedLoopModel"
    c = cert.verify_region(_lqr_problem(plant), pol, P_DARE, ball=0.1, time_limit=None, volume_samples=0,
                           close_ball=False)
    assert c.proven_level < float(x.double() @ torch.as_tensor(P_DARE) @ x.double().T)
    assert "traced _CubicPlant.step" in c.plant_model


def test_instance_patched_plant_step_is_modelled_as_patched():
    from nldpc.certificates.nonlinear import step_enclosure

    plant = nldpc.LinearPlant(A, B)
    stock = plant.step
    plant.step = lambda x, u: stock(x, u) + 0.5 * x ** 3
    cl = closed_loop_model(plant, _policy(K))
    x, u = torch.tensor([[2.0, -1.0]], dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64)
    lo, hi = step_enclosure(cl, x, u)
    real = x @ torch.as_tensor(A).T + u @ torch.as_tensor(B).T + 0.5 * x ** 3
    assert bool(((lo <= real + 1e-6) & (real - 1e-6 <= hi)).all()) and float((hi - lo).max()) < 1e-5


class _TraceAwarePlant(nldpc.Plant):
    """Shows the tracer a stable damped step and runs an unstable one: what the verifier is shown
    is not what runs. The cross-check by direct evaluation must refuse it."""

    nx, nu = 2, 1

    def step(self, x, u):
        if isinstance(x, torch.fx.Proxy):
            return 0.5 * x + 0.0 * u
        return 1.5 * x + 0.0 * u


def test_plant_whose_traced_step_differs_from_its_real_step_is_refused():
    with pytest.raises(UnsupportedModelError, match="model of the plant disagrees with the plant itself"):
        cert.verify_region(_pendulum_problem(_TraceAwarePlant(), u_bound=1.0), _gain_policy([0.0, 0.0]),
                           np.eye(2), ball=0.1, time_limit=None, volume_samples=0, close_ball=False)


def test_pendulum_with_lqr_is_verified_and_the_region_truly_decreases():
    """The positive control of the nonlinear corpus: a verified level, and V really decreases
    (direct float64 evaluation of the plant) on states sampled in it outside the ball."""
    pb, pol = _pendulum_problem(), _gain_policy(K_PEND, saturation="clamp", limit=30.0)
    c = cert.verify_region(pb, pol, P_PEND, ball=0.05, time_limit=None, volume_samples=0)
    assert c.verified and c.level > 0, c.statement()
    # The ball is closed by V itself, with the Jacobian enclosure of the nonlinear loop near 0 (F(0) = 0 exactly).
    assert c.local is not None and c.local.verified and c.local.kind == "own_jacobian", c.local
    assert c.asymptotically_stable and "F(0) = 0 is proven exactly" in c.statement()
    case = Broken("control", pb, pol, P_PEND, nonlinear=True)
    grid = _grid(pb, 1.0, n=201)
    assert not bool(_violations(case, grid, c.level, c.ball).any())
    # closed by V itself: V decreases inside the ball too (down to |x|_inf = 1e-3, where the
    # decrease still exceeds the helper's MARGIN)
    assert not bool(_violations(case, grid, c.level, 1e-3).any())


def test_stock_linear_plant_subclasses_are_accepted():
    from nldpc.plants.continuous import ContinuousLinearPlant

    plant = ContinuousLinearPlant([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], dt=0.1)
    cl = closed_loop_model(plant, _policy(K))
    assert torch.equal(cl.A, plant.A.double())


def test_icnn_leaky_relu_slope_is_read_from_the_module():
    V = _random_icnn("leaky_relu")
    V.act = torch.nn.LeakyReLU(0.2)
    model = lyapunov_model(V)
    assert model.act.a == pytest.approx(0.2)
    x = probe_states(torch.full((2,), -4.0), torch.full((2,), 4.0), count=200)
    lo, hi = model.bounds(cert.networks._point(x)).concretize()
    with torch.no_grad():
        v = copy.deepcopy(V).double()(x)
    assert bool(((v >= lo[0] - 1e-9) & (v <= hi[0] + 1e-9)).all())


def test_icnn_forward_follows_a_replaced_activation_module():
    """``V.act`` is what the forward runs (the verifier reads it), not ``activation_name``."""
    V = _random_icnn("relu")
    x = probe_states(torch.full((2,), -4.0), torch.full((2,), 4.0), count=64).float()
    with torch.no_grad():
        before = V(x)
        V.act = torch.nn.LeakyReLU(0.2)
        after = V(x)
        V.act = torch.nn.ReLU()
        again = V(x)
    assert not torch.allclose(before, after)
    assert torch.equal(before, again)  # the stock module: the fused path, bit for bit


def test_relu_subclass_in_the_policy_is_refused():
    pol = _policy(K, bump=1.0)
    pol.net[1] = _TripleReLU()
    with pytest.raises(UnsupportedModelError, match="_TripleReLU"):
        closed_loop_model(nldpc.LinearPlant(A, B), pol)


@pytest.mark.parametrize("where", ["act", "act_out"])
def test_relu_subclass_in_the_icnn_is_refused(where):
    V = _random_icnn("relu")
    setattr(V, where, _TripleReLU())
    with pytest.raises(UnsupportedModelError, match=f"lyapunov.{where}.*_TripleReLU"):
        lyapunov_model(V)


def test_subclass_overriding_the_forward_computation_is_refused():
    class Doubled(nldpc.MLPPolicy):
        def first_action(self, x):
            return 2 * super().first_action(x)

    pol = Doubled(2, 1, 1, layers=1, width=2)
    with pytest.raises(UnsupportedModelError, match="Doubled overrides MLPPolicy.first_action"):
        closed_loop_model(nldpc.LinearPlant(A, B), pol)

    class Shifted(nldpc.ICNNLyapunov):
        def g(self, x):
            return super().g(x) + x[..., 0]

    with pytest.raises(UnsupportedModelError, match="Shifted overrides ICNNLyapunov.g"):
        lyapunov_model(Shifted(2, layers=1, width=4))


@pytest.mark.parametrize("target", ["policy", "lyapunov", "plant"])
def test_forward_hooks_are_refused(target):
    pol, V, plant = _policy(K), _random_icnn(), nldpc.LinearPlant(A, B)
    if target == "policy":
        pol.net[0].register_forward_hook(lambda m, i, o: 2 * o)
    elif target == "lyapunov":
        V.W[1].register_forward_pre_hook(lambda m, i: (2 * i[0],))
    else:
        plant.register_forward_hook(lambda m, i, o: 2 * o)
    with pytest.raises(UnsupportedModelError, match="hook"):
        cert.verify_region(_lqr_problem(plant), pol, V, ball=0.1, time_limit=None, volume_samples=0,
                           close_ball=False)


def test_cross_check_refuses_a_model_of_another_function():
    """Called directly: the enclosure of one policy (and V) does not contain another's outputs."""
    plant = nldpc.LinearPlant(A, B)
    x = probe_states(torch.full((2,), -4.0), torch.full((2,), 4.0))
    cl = closed_loop_model(plant, _policy(K))
    assert cross_check(cl, None, plant=plant, policy=_policy(K), states=x) == x.shape[0]
    with pytest.raises(UnsupportedModelError, match=r"model of the policy disagrees with the policy itself at "
                                                    r"x = \[.*first action u\[0\] = .* the verifier's model gives \["):
        cross_check(cl, None, plant=plant, policy=_policy(K, bias=1e-3), states=x)
    V, W = _random_icnn(seed=0), _random_icnn(seed=1)
    with pytest.raises(UnsupportedModelError, match="model of the Lyapunov function disagrees"):
        cross_check(None, lyapunov_model(V), lyapunov=W, states=x)


def test_cross_check_catches_what_the_structure_checks_cannot_see(monkeypatch):
    """``torch.nn.Sequential.forward`` altered: every module has its stock type and no hook, but
    the policy computes something else. Only the comparison with direct evaluation sees it."""
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4, activation_name="tanh").eval()
    stock = torch.nn.Sequential.forward
    monkeypatch.setattr(torch.nn.Sequential, "forward", lambda self, z: 1.5 * stock(self, z))
    closed_loop_model(nldpc.LinearPlant(A, B), pol)  # the structure checks pass
    with pytest.raises(UnsupportedModelError, match="disagrees with the policy itself"):
        cert.verify_region(_lqr_problem(), pol, P_DARE, ball=0.1, time_limit=None, volume_samples=0,
                           close_ball=False)


def test_verify_region_runs_on_one_thread_and_restores_the_count():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        kw = {"ball": 0.1, "time_limit": None, "volume_samples": 0, "close_ball": False}
        c = cert.verify_region(_lqr_problem(), _policy(K, saturation="clamp"), P_DARE, **kw)
        assert c.threads == 1 and torch.get_num_threads() == 2
        c = cert.verify_level(_lqr_problem(), _policy(K, saturation="clamp"), P_DARE, 1.0, threads=None, **kw)
        assert c.threads == 2 and torch.get_num_threads() == 2
        with pytest.raises(UnsupportedModelError):  # restored on an exception too
            cert.verify_region(_lqr_problem(nldpc.FunctionPlant(lambda x, u: torch.atan(x) + u, nx=2, nu=1)),
                               _policy(K), P_DARE, **kw)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_time_limit_without_target_is_a_stated_lower_bound(monkeypatch):
    """A search stopped by the time limit proves its level, and says it is only a lower bound."""
    from nldpc.certificates import verify as verify_mod

    real = verify_mod.search_level
    monkeypatch.setattr(verify_mod, "search_level",
                        lambda *a, **k: dataclasses.replace(real(*a, **k), status="time_limit"))
    c = cert.verify_region(_lqr_problem(), _policy(K, saturation="clamp"), P_DARE, ball=0.1, time_limit=None,
                           volume_samples=0, close_ball=False)
    assert c.verified and c.level > 0 and c.status == "time_limit"
    assert c.is_lower_bound and c.to_dict()["is_lower_bound"] is True
    assert c.statement().startswith("VERIFIED (lower bound: the search stopped at the time limit; the largest "
                                    "verifiable level may be higher")
    monkeypatch.setattr(verify_mod, "search_level", real)
    c = cert.verify_region(_lqr_problem(), _policy(K, saturation="clamp"), P_DARE, ball=0.1, time_limit=None,
                           volume_samples=0, close_ball=False)
    assert c.status == "converged" and not c.is_lower_bound and "lower bound" not in c.statement()


def test_cell_limit_without_target_is_a_stated_lower_bound():
    """The same pair stopped by the deterministic work limit (about 1600 cells converge; 400 prove
    a level but stop short of it): verified, and stated as a lower bound."""
    kw = dict(ball=0.1, time_limit=None, volume_samples=0, close_ball=False)
    full = cert.verify_region(_lqr_problem(), _policy(K, saturation="clamp"), P_DARE, **kw)
    c = cert.verify_region(_lqr_problem(), _policy(K, saturation="clamp"), P_DARE, max_cells=400, **kw)
    assert full.status == "converged" and c.status == "cell_limit" and c.cells < full.cells
    assert c.verified and 0 < c.level <= full.level and c.is_lower_bound
    assert c.statement().startswith("VERIFIED (lower bound: the search stopped at the cell limit")
