"""The stand-alone local region of attraction of a nonlinear loop (nldpc.certificates.local_roa).

Soundness of each step: the tightened robust decrease (sampled members of the interval matrix,
an exact 1-D case), the generalized Jacobian enclosure across kinks (``F(x) in [M] x`` at sampled
``x``, the mean-value inclusion the proof uses), the certificate itself (sampled trajectories
from inside ``{x' P x <= beta}`` stay in it, ``x' P x`` decreases along them and they converge),
the claimed box passing the robust test again, and broken pairs refused.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nldpc
from conftest import tiny_pendulum_dict
from nldpc.certificates import closed_loop_model
from nldpc.certificates.bounds import gamma
from nldpc.certificates.jacobian import step_jacobian
from nldpc.certificates.local import _robust_decrease
from nldpc.certificates.local_nonlinear import closed_loop_jacobian_enclosure
from nldpc.certificates.local_roa import local_roa
from nldpc.certificates.traced import trace_step
from nldpc.lqr import discrete_lyapunov, lqr_gain, solve_dare

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def _pendulum():
    spec = importlib.util.spec_from_file_location("pendulum_plant_file_roa", ROOT / "examples/pendulum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_plant()


def _loop(gain_sign: float = 1.0, activation: str = "relu"):
    """The pendulum with an LQR-based ReLU policy (kinks near the origin) and its problem."""
    plant = _pendulum()
    A, B = plant.linearization()
    K, _ = lqr_gain(A, B, np.eye(2), 0.05 * np.eye(1))
    torch.manual_seed(0)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=6, activation_name=activation, saturation="clamp",
                          u_lower=[-6.0], u_upper=[6.0], zero_at_origin=True,
                          base_gains=gain_sign * K.reshape(1, 1, 2))
    with torch.no_grad():
        for p in pol.net[-1].parameters():
            p.mul_(0.3)
    problem = nldpc.ControlProblem(
        plant=plant, horizon=1, Q_x=1.0, Q_u=0.05, state_set=nldpc.Box.symmetric(4.0, 2),
        input_set=nldpc.Box.symmetric(6.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -1.0), torch.full((2,), 1.0)))
    return problem, pol, solve_dare(A, B, np.eye(2), 0.05 * np.eye(1))


@pytest.fixture(scope="module")
def loop():
    """The stabilized loop, its DARE ``P`` and the verifier's model (traced once for the module)."""
    problem, pol, P = _loop()
    return problem, pol, P, closed_loop_model(problem.plant, pol)


def _old_robust_decrease(Mc, Mr, P):
    """The Frobenius-norm bound alone (before the entrywise bound was added)."""
    n = P.shape[0]
    S = Mc.T @ P @ Mc - P
    S = 0.5 * (S + S.T)
    s_err = gamma(2 * n + 4) * torch.linalg.norm(Mc.abs().T @ P.abs() @ Mc.abs() + P.abs())
    lam = float(torch.linalg.eigvalsh(S).max()) + float(s_err) + 8 * n * 2.0**-53 * float(torch.linalg.norm(S))
    e = float(torch.linalg.norm(Mr))
    pn, mn = float(torch.linalg.norm(P)), float(torch.linalg.norm(Mc))
    worst = lam + 2 * pn * mn * e + pn * e * e
    return -worst - 1e-9 * abs(worst)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 5), st.floats(1e-4, 0.2))
def test_robust_decrease_holds_for_sampled_members(seed, n, scale):
    g = torch.Generator().manual_seed(seed)
    Mc = torch.randn(n, n, generator=g, dtype=F64)
    Mc = 0.8 * Mc / float(torch.linalg.eigvals(Mc).abs().max())  # Schur, spectral radius 0.8
    Mr = scale * torch.rand(n, n, generator=g, dtype=F64) * 0.1
    P = torch.as_tensor(discrete_lyapunov(Mc.numpy(), np.eye(n)), dtype=F64)
    mu = _robust_decrease(Mc, Mr, P)
    assert mu >= _old_robust_decrease(Mc, Mr, P)  # never worse than the norm bound
    if not mu > 0:
        return
    sign = torch.randint(0, 2, (256, n, n), generator=g).to(F64) * 2 - 1  # vertices of the interval matrix
    frac = torch.rand(256, n, n, generator=g, dtype=F64)
    D = torch.cat([sign * Mr, (2 * frac - 1) * Mr])
    M = Mc + D
    worst = torch.linalg.eigvalsh(M.transpose(1, 2) @ P @ M - P).max()
    assert float(worst) <= -mu + 1e-12 * (1 + float(P.abs().max()))


def test_robust_decrease_exact_in_one_dimension_and_tighter_than_the_norm_bound():
    """1-D: the worst member is ``|m| + r``, so ``mu <= p (1 - (|m| + r)^2)``; the entrywise bound proves a
    diagonal enclosure that the Frobenius bound refuses."""
    for m, r in ((0.5, 0.1), (-0.9, 0.05), (0.0, 0.3)):
        Mc, Mr = torch.tensor([[m]], dtype=F64), torch.tensor([[r]], dtype=F64)
        P = torch.tensor([[1.0 / (1 - m * m)]], dtype=F64)
        mu = _robust_decrease(Mc, Mr, P)
        exact = float(P) * (1 - (abs(m) + r) ** 2)
        assert mu <= exact + 1e-15 and mu >= exact - 1e-9 * float(P)  # sound and tight
    Mc = torch.diag(torch.tensor([0.9, 0.1, 0.1, 0.1], dtype=F64))
    Mr = torch.diag(torch.tensor([1e-3, 0.5, 0.5, 0.5], dtype=F64))
    P = torch.eye(4, dtype=F64)
    assert _old_robust_decrease(Mc, Mr, P) < 0 < _robust_decrease(Mc, Mr, P)


def test_generalized_jacobian_contains_the_mean_value_matrix_across_kinks():
    """``F(x) - F(0) in [M] x`` at sampled ``x`` of a box where ReLU units, abs and clamp all change regime."""
    def f(x, u):
        th, om = x[:, 0], x[:, 1]
        return torch.stack([th + 0.1 * om + 0.05 * torch.abs(th - 0.01) - 0.05 * 0.01,
                            0.9 * om + 0.2 * torch.relu(th + 0.02) - 0.2 * 0.02
                            + 0.1 * u[:, 0].clamp(-0.05, 0.05)], 1)
    plant = nldpc.FunctionPlant(f, nx=2, nu=1)
    torch.manual_seed(3)
    pol = nldpc.MLPPolicy(2, 1, 1, layers=2, width=8, activation_name="relu", saturation="clamp",
                          u_lower=[-0.5], u_upper=[0.5], zero_at_origin=True)
    cl = closed_loop_model(plant, pol)
    h = torch.tensor([0.3, 0.2], dtype=F64)
    with pytest.raises(Exception, match="kink|sign|clamp"):
        closed_loop_jacobian_enclosure(cl, h)  # without kinks: refused
    Mc, Mr = closed_loop_jacobian_enclosure(cl, h, kinks=True)
    g = torch.Generator().manual_seed(0)
    x = h * (2 * torch.rand(400, 2, generator=g, dtype=F64) - 1)
    x = torch.cat([x, h * torch.tensor([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]], dtype=F64)])
    with torch.no_grad():
        Fx = plant.double().step(x, pol.double().first_action(x)) - plant.step(0 * x[:1], pol.first_action(0 * x[:1]))
    centre, rad = x @ Mc.T, x.abs() @ Mr.T
    assert bool(((Fx - centre).abs() <= rad + 1e-12).all())
    J = step_jacobian(trace_step(plant), -h, h, -torch.ones(1, dtype=F64), torch.ones(1, dtype=F64), kinks=True)
    assert float(J.Ju_lo[1, 0]) == 0.0 and float(J.Ju_hi[1, 0]) == pytest.approx(0.1)  # clamp: slopes 0 and 0.1


def _simulate(problem, pol, x0, steps):
    plant, pol = problem.plant.double(), pol.double()
    xs = [x0]
    with torch.no_grad():
        for _ in range(steps):
            xs.append(plant.step(xs[-1], pol.first_action(xs[-1])))
    return torch.stack(xs)


def test_local_roa_is_sound_on_sampled_trajectories_and_its_box_passes_again(loop):
    problem, pol, P_dare, cl = loop
    lo, hi = problem.state_set.lower.double(), problem.state_set.upper.double()
    best = local_roa(cl, P_dare, name="dare", state_lower=lo, state_upper=hi, bisections=4)
    assert best.verified and best.beta > 0 and best.box > 0, best.reason
    P = torch.tensor(best.P, dtype=F64)
    h = torch.tensor(best.half_widths, dtype=F64)
    # S inside the enclosure's box, and the box passes the robust test again
    assert bool((torch.sqrt(best.beta * torch.diag(torch.linalg.inv(P))) <= h).all())
    Mc, Mr = closed_loop_jacobian_enclosure(cl, h, kinks=True)
    assert _robust_decrease(Mc, Mr, P) > 0
    # trajectories from S (boundary and inside): x'Px decreases at every step and goes to 0
    g = torch.Generator().manual_seed(1)
    z = torch.randn(100, 2, generator=g, dtype=F64)
    z = z / torch.sqrt(((z @ P) * z).sum(1, keepdim=True)) * np.sqrt(best.beta)
    x0 = torch.cat([z, z * torch.rand(100, 1, generator=g, dtype=F64)])
    xs = _simulate(problem, pol, x0, 150)
    V = ((xs @ P) * xs).sum(-1)
    assert bool((V[1:] < V[:-1]).all()) and bool((best.beta * (1 + 1e-9) >= V).all())
    assert float(V[-1].max()) < 1e-3 * best.beta
    # the box claim: the cube |x_i| <= box lies in S
    corners = best.box * torch.tensor([[1.0, 1.0], [1.0, -1.0]], dtype=F64)
    assert float(((corners @ P) * corners).sum(1).max()) <= best.beta
    assert "ball closed" in best.statement() and "not a level of the main certificate" in best.statement()


def test_broken_pairs_are_refused(loop):
    problem, pol, P_dare, cl = loop
    lo, hi = problem.state_set.lower.double(), problem.state_set.upper.double()
    bad_problem, bad_pol, _ = _loop(gain_sign=-1.0)  # destabilizing: positive feedback
    bad = local_roa(closed_loop_model(bad_problem.plant, bad_pol), P_dare, state_lower=lo, state_upper=hi,
                    halvings=8, bisections=0)
    assert not bad.verified and "robust decrease" in bad.reason
    wrong = local_roa(cl, np.diag([1.0, 1e-4]), state_lower=lo, state_upper=hi, halvings=8, bisections=0)
    assert not wrong.verified  # a P for which the linearization does not decrease x'Px
    A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=F64)  # not an equilibrium at 0
    plant = nldpc.FunctionPlant(lambda x, u: x @ A.T.to(x) + 0.1 * torch.stack([0 * u[:, 0], u[:, 0]], 1) + 1e-9,
                                nx=2, nu=1)
    off = local_roa(closed_loop_model(plant, pol), np.eye(2), state_lower=lo, state_upper=hi)
    assert not off.verified and "F(0) = 0 is not proven" in off.reason
    with pytest.raises(ValueError, match="P: expected shape"):
        local_roa(cl, np.eye(3), state_lower=lo, state_upper=hi)


TINY_PENDULUM = tiny_pendulum_dict(name="tiny_pendulum_roa", initial_states={"n_train": 32, "n_dev": 16},
                                   policy={"width": 4}, training={"epochs": 1, "lyapunov_epochs": 5},
                                   evaluation={"count": 8, "steps": 20})


def test_cli_certify_reports_and_records_the_local_roa(tmp_path, capsys, monkeypatch):
    """``nldpc certify`` on a tiny nonlinear run: the local ROA in the printout, in certificate.json (kind,
    P, beta, half-widths, made_from) and in the region figure's sets, named as its own certificate."""
    import json

    from nldpc import figures
    from nldpc.cli import main

    monkeypatch.chdir(ROOT)  # the plant file path is relative to the working directory
    run = nldpc.train_run(nldpc.config_from_dict(TINY_PENDULUM), tmp_path / "run", progress=False)
    code = main(["--threads", "1", "certify", str(run.run_dir), "--trust-plant-code", "--no-statistical",
                 "--no-compare", "--no-falsify", "--quiet", "--time-limit", "none", "--max-cells", "50",
                 "--ball", "0.04"])
    assert code == 0
    out = capsys.readouterr().out
    assert "local ROA" in out and "ball closed" in out and "not a level of the main certificate" in out
    cert = json.loads((Path(run.run_dir) / "certificate.json").read_text())
    assert cert["made_from"]["model_sha256"]
    loc = cert["formal"]["local_roa"]
    best = loc[0]
    assert best["verified"] and best["kind"] == "local_roa" and best["beta"] > 0 and best["box"] > 0
    P = np.asarray(best["P"])
    assert P.shape == (2, 2) and len(best["half_widths"]) == 2
    assert np.all(np.sqrt(best["beta"] * np.diag(np.linalg.inv(P))) <= np.asarray(best["half_widths"]))
    assert {d["name"] for d in loc} >= {"learned QuadraticLyapunov", "quadratic (LQR / DARE)"}
    assert [d["volume"] for d in loc if d["verified"]] == sorted((d["volume"] for d in loc if d["verified"]),
                                                               reverse=True)
    sets = figures.verified_sets(nldpc.load(run.run_dir, trust_code=True))
    names = [s["name"] for s in sets]
    assert any(n.startswith("local ROA") for n in names) and all(s["closed"] for s in sets if "local" in s["name"])
    # The printed table marks a level that is only a lower bound (the search stopped at --max-cells 50).
    assert "lower bound" in out.splitlines()[[i for i, s in enumerate(out.splitlines()) if "level c" in s][0]]
    for row in cert["formal"]["table"]:
        line = next(s for s in out.splitlines() if s.startswith(row["V"]) and "seconds" not in s)
        assert line.split()[-4] == ("yes" if row["verified"] and row["is_lower_bound"] else "-"), (line, row)
    # The report shows the local ROA as its own certificate.
    from nldpc.report import write_report

    md = write_report(nldpc.load(run.run_dir, trust_code=True), figures=False, html=False).markdown.read_text()
    assert f"| local ROA: {best['name']} | beta = {best['beta']:.4g} |" in md
    assert "local ROA VERIFIED" in md


def test_local_roa_closes_only_the_balls_it_contains():
    """A verified set whose ball was not closed gets convergence to 0 only when S contains its ball."""
    from types import SimpleNamespace

    from nldpc.certificates import CertificateReport
    from nldpc.certificates.local_roa import LocalROA

    def cert(name, ball, verified=True, closed=False):
        return SimpleNamespace(lyapunov=name, ball=ball, verified=verified, asymptotically_stable=closed)

    region = cert("learned", 0.01)
    comp = (cert("dare", 0.05), cert("closed", 0.01, closed=True), cert("refused", 0.01, verified=False))
    good = LocalROA("P", True, "", beta=1.0, box=0.02)
    assert CertificateReport({}, None, region, comp, None, (good,)).balls_closed_by_local_roa() == ["learned"]
    bad = LocalROA("P", False, "refused", box=0.0)
    assert CertificateReport({}, None, region, comp, None, (bad,)).balls_closed_by_local_roa() == []
