"""The statistical certificate's counts, defaults and statement against a rollout written here.

A 3-state linear loop (a contracting mode, an unstable one, a neutral one) with a linear policy
and ``V(x) = |x|^2`` is rolled out by hand in numpy from known initial states; every failure
cause (state box at any step, input box, non-strict decrease outside the ball, terminal set),
the first failing states, the success count and both lower bounds are recomputed from that
rollout and compared with the library's. Also: the defaults (ball, terminal set), the
descriptions in the statement, sampling of ``{V <= c}``, batching, and every bad argument.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import nldpc
from nldpc.certificates import statistical as st
from nldpc.problem import InitialStates

F64 = torch.float64
A = np.diag([0.9, 1.05, 1.0])
B = np.array([[1.0], [0.0], [0.0]])
K = np.array([[-0.6, 0.0, 0.0]])
U_MAX = 0.5
T = 10


@pytest.fixture(autouse=True)
def _f64():
    """Plant, boxes and policy in float64, so ties of the neutral mode are exact."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    yield
    torch.set_default_dtype(before)


class _Pool(InitialStates):
    """The given states in order, continuing where the last call stopped (so batches differ)."""

    def __init__(self, states: np.ndarray):
        self.states = torch.as_tensor(states, dtype=F64)
        self.next = 0

    def sample(self, n, *, generator):
        out = self.states[self.next:self.next + n]
        self.next += n
        return out


class _SqNorm(torch.nn.Module):
    def forward(self, x):
        return (x * x).sum(-1)


def _states(m: int = 240) -> np.ndarray:
    x = np.random.default_rng(11).uniform(-1.1, 1.1, size=(m, 3))
    x[::7, :2] = 0.0  # only the neutral mode: V(x_{k+1}) == V(x_k) exactly, a tie, so a failure
    x[3::11] = [0.004, 0.0, 0.003]  # inside the ball (|x|_inf < 0.01) from the start: exempt
    if m > 2:
        x[1] = [0.5, 0.0, 1.05]  # only the state box fails: |x_3| > 1 throughout, |u| <= 0.3, V strictly decreasing
        x[2] = [0.0, 0.0, 0.01]  # on the ball's boundary, |x|_inf == ball exactly, V tied: a decrease failure
    if m > 5:
        x[4] = [0.5, 0.001, 0.0]  # enters the ball at k = 4, V grows from k ~ 6 on inside it: exempt, a success
        x[5] = [0.0, 0.0063, 0.0]  # unstable mode: |x_9| = 0.0098 inside the terminal ball, |x_10| = 0.0103 not
    return x


def _problem(**kw) -> nldpc.ControlProblem:
    args = dict(plant=nldpc.LinearPlant(A, B), horizon=1, Q_x=1.0, Q_u=1.0,
                state_set=nldpc.Box.symmetric(1.0, 3), input_set=nldpc.Box.symmetric(U_MAX, 1),
                initial_states=nldpc.UniformStates(torch.full((3,), -1.0), torch.full((3,), 1.0)))
    args.update(kw)
    return nldpc.ControlProblem(**args)


def _policy() -> nldpc.MLPPolicy:
    pol = nldpc.MLPPolicy(3, 1, 1, layers=1, width=2, base_gains=K[None]).double()
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
    return pol.eval()


def _by_hand(x0: np.ndarray, ball: float, term_half: float | None):
    """Failure flags per cause, each of shape (m,), from a numpy rollout."""
    xs, us = [x0], []
    for _ in range(T):
        us.append(xs[-1] @ K.T)
        xs.append(xs[-1] @ A.T + us[-1] @ B.T)
    X, U = np.stack(xs, 1), np.stack(us, 1)
    V = (X * X).sum(-1)
    bad = {
        "state": (np.abs(X) > 1.0).any(-1).any(-1),
        "input": (np.abs(U) > U_MAX).any(-1).any(-1),
        "decrease": ((V[:, 1:] >= V[:, :-1]) & (np.abs(X[:, :-1]).max(-1) >= ball)).any(-1),
        "terminal": (np.zeros(len(x0), bool) if term_half is None else (np.abs(X[:, -1]) > term_half).any(-1)),
    }
    return bad


@pytest.mark.parametrize("batch", [240, 17])
def test_counts_and_bounds_match_the_hand_rollout(batch):
    x0 = _states()
    m, delta = len(x0), 1e-3
    c = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=m, delta=delta, steps=T,
                                   distribution=_Pool(x0), batch_size=batch, failing_examples=4)
    assert c.ball == 0.01  # default: 1 % of the smallest half-width of the state box
    bad = _by_hand(x0, 0.01, 0.01)  # default terminal set: the ball |x|_inf <= 0.01
    anyb = bad["state"] | bad["input"] | bad["decrease"] | bad["terminal"]
    for cause in ("state", "input", "decrease", "terminal"):
        assert 0 < bad[cause].sum() < m, cause  # every cause is decided on some states and not on others
        assert c.failures[cause] == int(bad[cause].sum()), cause
    assert c.failures["any"] == int(anyb.sum())
    s = m - int(anyb.sum())
    assert 0 < s < m
    assert (c.m, c.steps, c.successes, c.sigma_tilde) == (m, T, s, s / m)
    assert c.hoeffding_lower == pytest.approx(s / m - math.sqrt(math.log(2 / delta) / (2 * m)), rel=1e-12)
    assert c.clopper_pearson_lower == st.clopper_pearson_lower(s, m, delta)
    first = np.flatnonzero(anyb)[:4]
    want = [(tuple(x0[i].tolist()), tuple(k for k in ("state", "input", "decrease", "terminal") if bad[k][i]))
            for i in first]
    assert list(c.failing_states) == want
    assert c.dtype == "float64" and c.delta == delta
    # The two states that tell the per-step ball and the last step apart (see _states).
    assert not any(bad[k][4] for k in bad) and [k for k in bad if bad[k][5]] == ["terminal"]


def test_terminal_requirement_can_be_the_problems_own_set_or_none():
    x0 = _states()
    m = len(x0)
    pb = _problem(terminal_set=nldpc.Box.symmetric(0.5, 3))
    c = st.statistical_certificate(pb, _policy(), _SqNorm(), m=m, delta=0.1, steps=T, distribution=_Pool(x0))
    assert c.failures["terminal"] == int(_by_hand(x0, 0.01, 0.5)["terminal"].sum())
    assert c.terminal == "the terminal box [-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5]"
    default = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=m, delta=0.1, steps=T,
                                         distribution=_Pool(x0))
    assert default.terminal == "the terminal box [-0.01, 0.01], [-0.01, 0.01], [-0.01, 0.01]"  # the ball, per state
    none = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=m, delta=0.1, steps=T,
                                      distribution=_Pool(x0), terminal=None)
    bad = _by_hand(x0, 0.01, None)
    assert none.failures["terminal"] == 0 and none.terminal == "no terminal requirement"
    assert none.failures["any"] == int((bad["state"] | bad["input"] | bad["decrease"]).sum())
    assert bad["state"][1] and not (bad["input"][1] or bad["decrease"][1])  # counted in "any" by its state failure
    assert bad["decrease"][2]  # the tie at |x|_inf == ball is not exempt
    given = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=m, delta=0.1, steps=T,
                                       distribution=_Pool(x0), terminal=nldpc.Box.symmetric(0.2, 3), ball=0.05)
    assert given.failures["terminal"] == int(_by_hand(x0, 0.05, 0.2)["terminal"].sum())
    assert given.failures["decrease"] == int(_by_hand(x0, 0.05, 0.2)["decrease"].sum()) and given.ball == 0.05


def test_defaults_timing_and_sets_that_are_not_boxes():
    """The documented defaults (m = 100000, delta = 1e-6, 50 steps, seed 20240617), the timing fields, a
    single step, and state and terminal sets given as inequalities (ball 0.01, 'the terminal set')."""
    import time

    t0 = time.perf_counter()
    c = st.statistical_certificate(_problem(), _policy(), _SqNorm())
    wall = time.perf_counter() - t0
    assert (c.m, c.delta, c.steps, c.seed) == (100_000, 1e-6, 50, 20240617)
    assert 0 < c.seconds <= wall and c.steps_per_second == pytest.approx(100_000 * 50 / c.seconds, rel=1e-12)
    one = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=20, delta=0.1, steps=1)
    assert one.steps == 1
    ineq = nldpc.InequalitySet(lambda z: z.abs() - 1.0, 3)  # the unit box, as inequalities
    x0 = _states()
    term = nldpc.InequalitySet(lambda z: z.abs() - 0.5, 3)
    c = st.statistical_certificate(_problem(state_set=ineq, terminal_set=term), _policy(), _SqNorm(), m=len(x0),
                                   delta=0.1, steps=T, distribution=_Pool(x0))
    assert c.ball == 0.01 and c.terminal == "the terminal set"
    bad = _by_hand(x0, 0.01, 0.5)
    assert [c.failures[k] for k in bad] == [int(v.sum()) for v in bad.values()]
    free = nldpc.Box(torch.full((3,), -math.inf), torch.full((3,), math.inf))
    c = st.statistical_certificate(_problem(state_set=free), _policy(), _SqNorm(), m=8, delta=0.1, steps=2,
                                   distribution=_Pool(_states(8)))
    assert c.ball == 0.01  # no finite side: the absolute default


def test_default_ball_is_one_percent_of_the_smallest_half_width():
    x0 = _states(8)
    box = nldpc.Box(torch.tensor([-1.0, -0.5, -3.0]), torch.tensor([2.0, 0.5, 3.0]))  # half-widths 1.5, 0.5, 3
    c = st.statistical_certificate(_problem(state_set=box), _policy(), _SqNorm(), m=8, delta=0.1, steps=2,
                                   distribution=_Pool(x0))
    assert c.ball == pytest.approx(0.005, rel=1e-12)
    inf = nldpc.Box(torch.tensor([-1.0, -math.inf, -1.0]), torch.tensor([1.0, math.inf, 1.0]))
    c = st.statistical_certificate(_problem(state_set=inf), _policy(), _SqNorm(), m=8, delta=0.1, steps=2,
                                   distribution=_Pool(x0))
    assert c.ball == 0.01


def test_statement_names_every_number_it_rests_on():
    x0 = _states()
    c = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=len(x0), delta=1e-3, steps=T,
                                   distribution=_Pool(x0), seed=99)
    f = c.failures
    text = c.statement()
    for part in (f"m = {len(x0)} i.i.d. initial states drawn from _Pool (seed 99)",
                 f"{c.successes} closed-loop trajectories of {T} steps",
                 "every step with |x_k|_inf >= 0.01", "ended in the terminal box [-0.01, 0.01]",
                 f"(sigma~ = {c.sigma_tilde:.6f})", "1 - delta = 1 - 0.001",
                 f"at least {c.clopper_pearson_lower:.6f} (exact Clopper-Pearson)",
                 f"at least {c.hoeffding_lower:.6f} (Hoeffding, as in the paper)",
                 f"Failures by cause: state: {f['state']}, input: {f['input']}, decrease: {f['decrease']}, "
                 f"terminal: {f['terminal']}."):
        assert part in text, part
    assert text.startswith("STATISTICAL (Theorem 1 of the paper; sampled, not a proof)")
    d = c.to_dict()
    assert d["statement"] == text and d["failures"] == f and d["successes"] == c.successes and d["seed"] == 99


def test_distributions_are_described_and_sampled_where_they_say():
    pb = _problem()
    V = _SqNorm()
    c = st.statistical_certificate(pb, _policy(), V, m=50, delta=0.1, steps=2, distribution="box",
                                   box=nldpc.Box.symmetric(0.5, 3))
    assert c.distribution == "the uniform distribution on the box [-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5]"
    c = st.statistical_certificate(pb, _policy(), V, m=50, delta=0.1, steps=2)
    assert c.distribution == "the uniform distribution on the box [-1, 1], [-1, 1], [-1, 1]"
    c = st.statistical_certificate(pb, _policy(), V, m=50, delta=0.1, steps=2, distribution="training")
    assert c.distribution == "the training distribution (UniformStates)"
    c = st.statistical_certificate(pb, _policy(), V, m=50, delta=0.1, steps=2, distribution="sublevel", level=0.3)
    assert c.distribution == "the uniform distribution on {V <= 0.3} within that box"
    # Same seed, same states, same result; another seed gives other states.
    again = st.statistical_certificate(pb, _policy(), V, m=50, delta=0.1, steps=2, distribution="sublevel",
                                       level=0.3)
    assert again.failing_states == c.failing_states and again.failures == c.failures


def test_sublevel_samples_are_uniform_on_the_set_inside_the_box():
    box = nldpc.Box(torch.tensor([-1.0, -0.4]), torch.tensor([1.0, 1.0]))
    gen = torch.Generator().manual_seed(3)
    x = st._sublevel_sample(box, _SqNorm(), 0.5, 20_000, gen, F64)
    assert x.shape == (20_000, 2) and x.dtype == F64
    assert bool(((x * x).sum(-1) <= 0.5).all())
    assert bool((x >= box.lower).all() and (x <= box.upper).all())
    # Uniform on {|x|^2 <= 0.5, x_2 >= -0.4}: the share of the half x_1 >= 0 is 1/2 by symmetry and
    # the share of the inner disc |x|^2 <= 0.125 (all inside the box) is its area over the set's.
    r2 = 0.5
    h = 0.4
    seg = r2 * math.acos(h / math.sqrt(r2)) - h * math.sqrt(r2 - h * h)  # the disc's part below x_2 = -0.4
    area = math.pi * r2 - seg
    inner = math.pi * 0.125 / area
    sd = math.sqrt(0.25 / 20_000)
    assert abs(float((x[:, 0] >= 0).double().mean()) - 0.5) < 4 * sd
    assert abs(float(((x * x).sum(-1) <= 0.125).double().mean()) - inner) < 4 * sd
    same = st._sublevel_sample(box, _SqNorm(), 0.5, 20_000, torch.Generator().manual_seed(3), F64)
    assert torch.equal(same, x)
    with pytest.raises(ValueError, match=r"distribution 'sublevel': \{V <= 1e-30\} is too small to sample"):
        st._sublevel_sample(box, _SqNorm(), 1e-30, 10, gen, F64)


def test_sublevel_distribution_samples_inside_the_given_box_not_the_state_box():
    """box= bounds the sublevel samples: {|x|^2 <= 0.5} covers the box [-0.3, 0.3]^3, so the samples are uniform
    in that box (every one of them fails the decrease here, so all show up as failing states)."""
    box = nldpc.Box.symmetric(0.3, 3)
    c = st.statistical_certificate(_problem(), _policy(), _SqNorm(), m=60, delta=0.1, steps=T, distribution="sublevel",
                                   level=0.5, box=box, failing_examples=60)
    x = np.array([f[0] for f in c.failing_states])
    assert len(x) > 50 and (np.abs(x) <= 0.3).all()
    assert np.abs(x).max() > 0.25  # the whole box, not a smaller set


def test_states_sampled_in_another_dtype_are_cast_to_the_policys():
    """With float32 the default dtype, the box sampler draws float32 states; the float64 loop gets them as float64."""
    problem, policy = _problem(), _policy()
    torch.set_default_dtype(torch.float32)  # restored by the autouse fixture
    c = st.statistical_certificate(problem, policy, _SqNorm(), m=50, delta=0.1, steps=3, failing_examples=50)
    assert c.dtype == "float64" and c.failures["any"] == 50 and len(c.failing_states) == 50
    x = np.array([f[0] for f in c.failing_states])
    assert np.array_equal(x, x.astype(np.float32).astype(np.float64))  # float32 draws, exactly representable


@pytest.mark.parametrize(("n", "batch"), [(10, 4096), (2000, 8000)])
def test_sublevel_sampling_of_an_empty_set_gives_up_after_1001_batches(n, batch):
    """The rejection budget: batches of max(4 (n - have), 4096) states, refused after the 1001st. The generator's
    state afterwards tells how many states were drawn."""
    box = nldpc.Box.symmetric(1.0, 2)
    gen = torch.Generator().manual_seed(5)
    with pytest.raises(ValueError, match=r"\{V <= -1\} is too small to sample by rejection"):
        st._sublevel_sample(box, _SqNorm(), -1.0, n, gen, F64)  # V >= 0: nothing is ever accepted
    ref = torch.Generator().manual_seed(5)
    for _ in range(1001):
        torch.rand(batch, 2, generator=ref, dtype=F64)
    assert torch.equal(torch.rand(3, generator=gen), torch.rand(3, generator=ref))


def test_sublevel_sampling_of_a_tiny_set_returns_exactly_n_states_in_the_policys_dtype():
    """Rejection over several batches (about one accepted state per batch here): exactly n rows, where
    the batches' running count passes through n - 1 (seed 0: 1, 2, 2, 3, 4, 6); a float64 box, float32 states."""
    box = nldpc.Box(torch.tensor([-1.0, -1.0], dtype=F64), torch.tensor([1.0, 1.0], dtype=F64))
    level = 4 / (4096 * math.pi)  # the disc is 1/4096 of the box
    x = st._sublevel_sample(box, _SqNorm(), level, 5, torch.Generator().manual_seed(0), torch.float32)
    assert x.shape == (5, 2) and x.dtype == torch.float32
    assert bool(((x * x).sum(-1) <= level).all())
    # n = 4 is met exactly by the fifth batch: no sixth one is drawn (the generator goes on from there).
    gen = torch.Generator().manual_seed(0)
    st._sublevel_sample(box, _SqNorm(), level, 4, gen, torch.float32)
    ref = torch.Generator().manual_seed(0)
    for _ in range(5):
        torch.rand(4096, 2, generator=ref, dtype=torch.float32)
    assert torch.equal(torch.rand(3, generator=gen), torch.rand(3, generator=ref))
    # 1/80000 of the box (0.05 accepted states per batch): the accepted states of all batches count
    # towards n, so about 60 batches suffice, well inside the limit of 1000.
    level = 4 / (80_000 * math.pi)
    x = st._sublevel_sample(box, _SqNorm(), level, 3, torch.Generator().manual_seed(0), F64)
    assert x.shape == (3, 2) and bool(((x * x).sum(-1) <= level).all())


@pytest.mark.parametrize(("kw", "msg"), [
    (dict(steps=0), r"^steps: expected an integer >= 1, got 0$"),
    (dict(steps=2.0), r"^steps: expected an integer >= 1, got 2.0$"),
    (dict(m=0), r"^m: expected an integer number of samples >= 1, got 0$"),
    (dict(delta=1.0), r"^delta: expected a confidence parameter in the open interval \(0, 1\), got 1.0$"),
    (dict(distribution="sublevel"), r"^distribution 'sublevel' needs level > 0 \(e\.g\. the verified level c\)$"),
    (dict(distribution="sublevel", level=0.0), r"^distribution 'sublevel' needs level > 0"),
    (dict(distribution="grid"), r"^distribution: expected 'box', 'training', 'sublevel' or an InitialStates, "
                                r"got 'grid'$"),
    (dict(box=nldpc.Box(torch.tensor([-1.0, -1.0, -math.inf]), torch.tensor([1.0, 1.0, 1.0]))),
     r"^distribution 'box' / 'sublevel' needs a finite box \(state constraints or box=\)$"),
])
def test_bad_arguments_are_refused_by_name(kw, msg):
    args = dict(m=10, delta=0.1, steps=3)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        st.statistical_certificate(_problem(), _policy(), _SqNorm(), **args)


def test_clopper_pearson_refuses_more_successes_than_samples():
    with pytest.raises(ValueError, match=r"^successes: expected an integer in \[0, m = 10\], got 11$"):
        st.clopper_pearson_lower(11, 10, 0.1)
    with pytest.raises(ValueError, match=r"^successes: expected an integer in \[0, m = 10\], got -1$"):
        st.clopper_pearson_lower(-1, 10, 0.1)


def _hoeffding_ok(m: int, failures: int, delta: float, kappa: float) -> bool:
    """The paper's bound written out: (m - f) / m - sqrt(ln(2 / delta) / (2 m)) >= kappa."""
    return (m - failures) / m - math.sqrt(math.log(2.0 / delta) / (2.0 * m)) >= kappa


@pytest.mark.parametrize("kappa", [0.1, 0.5, 0.9, 0.99])
@pytest.mark.parametrize("delta", [0.5, 0.05, 1e-4])
@pytest.mark.parametrize("failures", [0, 1, 4])
def test_samples_needed_is_the_smallest_sufficient_number(kappa, delta, failures):
    """Both sample sizes suffice and one sample fewer does not (both bounds grow with m at fixed failures)."""
    s = st.samples_needed(kappa, delta, failures=failures)
    assert (s.kappa, s.delta, s.failures) == (kappa, delta, failures)

    def cp_ok(m: int) -> bool:
        return m > failures and st.clopper_pearson_lower(m - failures, m, delta) >= kappa

    assert cp_ok(s.clopper_pearson) and not cp_ok(s.clopper_pearson - 1)
    h = s.hoeffding
    assert _hoeffding_ok(h, failures, delta, kappa)
    assert h == 1 or not _hoeffding_ok(h - 1, failures, delta, kappa)


@pytest.mark.parametrize(("kw", "msg"), [
    (dict(kappa=0.0), r"^kappa: expected a probability in \(0, 1\), got 0.0$"),
    (dict(kappa=1.0), r"^kappa: expected a probability in \(0, 1\), got 1.0$"),
    (dict(kappa=1.5), r"^kappa: expected a probability in \(0, 1\), got 1.5$"),
    (dict(failures=-1), r"^failures: expected an integer >= 0, got -1$"),
    (dict(failures=1.0), r"^failures: expected an integer >= 0, got 1.0$"),
    (dict(delta=0.0), r"^delta: expected a confidence parameter in the open interval \(0, 1\), got 0.0$"),
])
def test_samples_needed_refuses_bad_arguments_by_name(kw, msg):
    args = dict(kappa=0.9, delta=0.1, failures=0)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        st.samples_needed(args["kappa"], args["delta"], failures=args["failures"])
