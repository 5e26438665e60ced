"""The statistical certificate, the sample-size helper, certify_run, the CLI and bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import conftest
import nldpc
from conftest import tiny_config_dict
from nldpc.certificates import verify_region
from nldpc.certificates.certify import certify_run, comparison_matrices
from nldpc.certificates.statistical import (
    clopper_pearson_lower,
    hoeffding_lower,
    samples_needed,
    statistical_certificate,
)
from nldpc.cli import main

DI_A, DI_B = np.array(conftest.DI_A), np.array(conftest.DI_B)
pytestmark = pytest.mark.usefixtures("one_thread")


def di_problem(**kw) -> nldpc.ControlProblem:
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(DI_A, DI_B), horizon=1, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(10.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        initial_states=nldpc.UniformStates(torch.full((2,), -2.0), torch.full((2,), 2.0)), **kw)


def clipped(K) -> nldpc.MLPPolicy:
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=4, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          zero_at_origin=True, base_gains=np.asarray(K, float).reshape(1, 1, 2))
    with torch.no_grad():
        pol.net[-1].weight.zero_()
        pol.net[-1].bias.zero_()
    return pol.eval()


# ----------------------------------------------------------------------------- bounds and sample sizes

def test_samples_needed_matches_the_closed_forms():
    s = samples_needed(0.99, 1e-6)
    assert (s.clopper_pearson, s.hoeffding) == (1375, 72544)
    assert s.clopper_pearson == math.ceil(math.log(1e6) / math.log(1 / 0.99))
    with_failures = samples_needed(0.99, 1e-6, failures=3)
    assert with_failures.clopper_pearson > 1375 and with_failures.hoeffding > 72544
    m = with_failures.clopper_pearson
    assert clopper_pearson_lower(m - 3, m, 1e-6) >= 0.99 > clopper_pearson_lower(m - 4, m - 1, 1e-6)


def test_clopper_pearson_is_exact_and_conservative():
    stats = pytest.importorskip("scipy.stats")
    for k, m in [(9_990, 10_000), (10_000, 10_000), (5, 10), (1, 1000), (5_000, 10_000), (0, 7)]:
        ours = clopper_pearson_lower(k, m, 1e-6)
        exact = 0.0 if k == 0 else stats.beta.ppf(1e-6, k, m - k + 1)
        assert ours <= exact + 1e-300
        assert ours >= exact * (1 - 1e-9)
    assert clopper_pearson_lower(100, 100, 0.05) == pytest.approx(0.05 ** (1 / 100), rel=1e-12)


def test_hoeffding_is_the_papers_formula():
    assert hoeffding_lower(990, 1000, 1e-3) == pytest.approx(0.99 - math.sqrt(math.log(2e3) / 2000))


@pytest.mark.parametrize("delta", [0, 1, -0.1, 1.5, float("nan")])
def test_bad_delta_is_rejected(delta):
    with pytest.raises(ValueError, match="delta"):
        hoeffding_lower(1, 10, delta)
    with pytest.raises(ValueError, match="delta"):
        samples_needed(0.9, delta)


@pytest.mark.parametrize("m", [0, -3, 2.5])
def test_bad_m_is_rejected(m):
    with pytest.raises(ValueError, match="m: expected"):
        clopper_pearson_lower(0, m, 0.1)


# ----------------------------------------------------------------------------- the statistical certificate

def test_statistical_certificate_agrees_with_the_formal_one_on_the_verified_set():
    K, P = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    problem, pol = di_problem(), clipped(K)
    formal = verify_region(problem, pol, P, time_limit=None, volume_samples=0, close_ball=False, probes=256)
    assert formal.verified
    V = nldpc.QuadraticLyapunov(2, P=P).double()
    problem.plant.double()
    pol.double()
    stat = statistical_certificate(problem, pol, V, m=4000, delta=1e-3, steps=60, distribution="sublevel",
                                   level=formal.level, ball=formal.ball, terminal=None)
    assert stat.failures["state"] == stat.failures["input"] == stat.failures["decrease"] == 0
    assert stat.sigma_tilde == 1.0 and stat.successes == 4000
    assert stat.clopper_pearson_lower == pytest.approx(1e-3 ** (1 / 4000), rel=1e-9)
    assert stat.hoeffding_lower == pytest.approx(1 - math.sqrt(math.log(2e3) / 8000))
    assert "(m = 4000" not in stat.statement() and "m = 4000" in stat.statement() and "1e-03" not in stat.statement()


def test_statistical_failures_are_broken_down_by_cause():
    problem = di_problem(terminal_set=nldpc.Box.symmetric(0.1, 2))
    pol = clipped([[0.3, 0.3]])  # destabilising
    V = nldpc.QuadraticLyapunov(2, P=np.eye(2))
    stat = statistical_certificate(problem, pol, V, m=500, delta=0.01, steps=20, seed=5)
    f = stat.failures
    assert f["any"] == 500 - stat.successes and f["decrease"] > 0 and f["state"] > 0 and f["terminal"] > 0
    assert f["input"] == 0  # the clamp keeps the inputs in the box
    assert len(stat.failing_states) == 5 and all(causes for _, causes in stat.failing_states)
    assert stat.hoeffding_lower < stat.clopper_pearson_lower <= stat.sigma_tilde
    with pytest.raises(ValueError, match="delta"):
        statistical_certificate(problem, pol, V, m=10, delta=1.0)
    with pytest.raises(ValueError, match="m: expected"):
        statistical_certificate(problem, pol, V, m=0, delta=0.1)
    with pytest.raises(ValueError, match="sublevel"):
        statistical_certificate(problem, pol, V, m=10, delta=0.1, distribution="sublevel")


def test_comparison_matrices_are_positive_definite():
    K, _ = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    mats = comparison_matrices(di_problem(), clipped(K))
    assert len(mats) == 3
    for P in mats.values():
        assert np.linalg.eigvalsh(P).min() > 0


# ----------------------------------------------------------------------------- run folders and the CLI

@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    torch.set_num_threads(1)
    run_dir = tmp_path_factory.mktemp("cert") / "run"
    nldpc.train_run(nldpc.config_from_dict(tiny_config_dict()), run_dir, progress=False)
    return run_dir


def test_statistical_alone_chooses_the_ball_by_sampling(tiny_run):
    from nldpc.certificates import suggest_ball

    report = certify_run(tiny_run, m=500, steps=20, formal=False, write=False)
    assert report.region is None and report.statistical is not None
    run = nldpc.load(tiny_run)
    # The same sampled heuristic (same seed) that the formal part would use, not a fixed default.
    choice = suggest_ball(run.problem, run.policy, run.lyapunov, seed=20240617)
    assert report.statistical.ball == choice.ball == report.parameters["ball"]


def test_certify_cli_writes_both_certificates(tiny_run, capsys):
    code = main(["--threads", "1", "certify", str(tiny_run), "--m", "2000", "--delta", "1e-6", "--steps", "20",
                 "--time-limit", "none", "--compare-time-limit", "none", "--max-cells", "200000", "--ball", "0.1",
                 "--rtol", "0.002"])
    assert code == 0
    out = capsys.readouterr().out
    assert "STATISTICAL" in out and "vol. fraction" in out
    cert = json.loads((tiny_run / "certificate.json").read_text())
    p = cert["parameters"]
    for key in ("m", "delta", "ball", "margin", "steps", "seed", "time_limit", "rtol", "versions"):
        assert key in p
    assert p["m"] == 2000 and p["delta"] == 1e-6
    assert p["time_limit"] is None and p["compare_time_limit"] is None and p["max_cells"] == 200_000
    assert p["rtol"] == 0.002 and cert["formal"]["learned"]["rtol"] == 0.002
    stat = cert["statistical"]
    assert stat["m"] == 2000 and stat["delta"] == 1e-6
    # The bounds of the written counts, by the formulas (scipy's beta quantile for Clopper-Pearson).
    k = stat["successes"]
    beta = pytest.importorskip("scipy.stats").beta
    exact = 0.0 if k == 0 else (1e-6 ** (1 / 2000) if k == 2000 else beta.ppf(1e-6, k, 2000 - k + 1))
    assert stat["clopper_pearson_lower"] == pytest.approx(exact, rel=1e-9, abs=1e-300)
    assert stat["hoeffding_lower"] == pytest.approx(k / 2000 - math.sqrt(math.log(2e6) / 4000), rel=1e-12)
    formal = cert["formal"]
    learned = formal["learned"]
    for key in ("level", "verified", "ball", "margin", "seconds", "statement", "status", "counterexamples"):
        assert key in learned
    assert len(formal["table"]) == 1 + len(formal["comparison"]) >= 2
    assert cert["statement"].startswith("VERIFIED" if learned["verified"] else "NOT VERIFIED")
    # The falsifier ran first, is printed and recorded; a level it refutes is never the verified one.
    assert p["falsify"] is True and "falsifier" in out
    fals = learned["falsification"]
    assert fals["method"].startswith("projected gradient ascent")
    if fals["refuted_level"] is not None and learned["verified"]:
        assert learned["level"] <= fals["refuted_level"]


def test_certify_run_sublevel_distribution_samples_the_verified_set(tiny_run):
    """A pair the verifier proves (clipped LQR and its DARE V): the statistical part samples {V <= c}."""
    import dataclasses

    K, P = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    run = dataclasses.replace(nldpc.load(tiny_run), run_dir=None, problem=di_problem(), policy=clipped(K),
                              lyapunov=nldpc.QuadraticLyapunov(2, P=P))
    rep = certify_run(run, m=500, delta=1e-3, steps=20, time_limit=None, compare=False, write=False,
                      distribution="sublevel")
    assert rep.region.verified and rep.region.level > 0
    assert f"{{V <= {rep.region.level:g}}}" in rep.statistical.distribution
    # What the formal certificate proves on that set holds on every sampled trajectory.
    f = rep.statistical.failures
    assert f["state"] == f["input"] == f["decrease"] == 0


def test_certify_run_sublevel_distribution_needs_a_verified_level(tiny_run, tmp_path):
    _, run = _unsupported_copy(tiny_run, tmp_path)  # the formal verifier refuses this plant: no level
    with pytest.raises(ValueError, match="'sublevel' needs a verified level.*formal certificate not available"):
        certify_run(run, m=500, delta=1e-3, steps=20, compare=False, write=False, distribution="sublevel")


def test_certify_bad_input_gives_clear_errors(tiny_run, tmp_path, capsys):
    assert main(["certify", str(tmp_path / "nowhere")]) == 2
    assert "no such run folder" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in tiny_run.iterdir():
        if f.name != "model.safetensors" and f.is_file():
            (broken / f.name).write_bytes(f.read_bytes())
    assert main(["certify", str(broken)]) == 2
    assert "model.safetensors" in capsys.readouterr().err
    for bad in (["--delta", "0"], ["--delta", "1"], ["--m", "0"], ["--time-limit", "0"], ["--time-limit", "never"],
                ["--compare-time-limit", "-1"], ["--max-cells", "0"], ["--rtol", "0"], ["--rtol", "1"]):
        with pytest.raises(SystemExit) as exc:
            main(["certify", str(tiny_run), *bad])
        assert exc.value.code == 2
    with pytest.raises(ValueError, match="delta"):
        certify_run(tiny_run, delta=2.0, write=False)
    with pytest.raises(ValueError, match="m: expected"):
        certify_run(tiny_run, m=0, write=False)
    with pytest.raises(ValueError, match=r"compare_time_limit: expected seconds > 0 or None"):
        certify_run(tiny_run, compare_time_limit=0, write=False)
    with pytest.raises(ValueError, match=r"max_cells: expected an integer >= 1, got 0"):
        certify_run(tiny_run, max_cells=0, write=False)


def test_ball_is_chosen_by_sampling_and_stated():
    from nldpc.certificates import suggest_ball

    K, P = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    problem, pol = di_problem(), clipped(K)
    choice = suggest_ball(problem, pol, P, samples=4000)
    assert choice.ball in choice.candidates and len(choice.estimates) == len(choice.candidates)
    cert = verify_region(problem, pol, P, time_limit=None, volume_samples=0, close_ball=False, probes=256)
    assert cert.ball_source.startswith("auto") and cert.ball in choice.candidates
    for bad in (-1.0, 0.0, 20.0, "big"):
        with pytest.raises(ValueError, match="ball"):
            verify_region(problem, pol, P, ball=bad, time_limit=1)
    with pytest.raises(ValueError, match="margin"):
        verify_region(problem, pol, P, margin=-1.0)
    for bad in (0, -1.0, True, "5"):
        with pytest.raises(ValueError, match=r"time_limit: expected seconds > 0 or None"):
            verify_region(problem, pol, P, time_limit=bad)
    for bad in (0, 2.5, True, None):
        with pytest.raises(ValueError, match=r"max_cells: expected an integer >= 1"):
            verify_region(problem, pol, P, max_cells=bad)


def test_auto_ball_retries_a_smaller_ball_when_the_sampled_choice_fails(monkeypatch):
    import functools

    import nldpc.certificates.verify as verify
    from nldpc.certificates import BallChoice

    K, _ = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    problem, pol, P = di_problem(), clipped(K), np.eye(2)
    # With the ball's cells refined after the search, x'x with r = 1 verifies ...
    tight = verify_region(problem, pol, P, ball=1.0, time_limit=None, volume_samples=0, close_ball=False, probes=256)
    assert tight.verified and tight.ball_image_level <= tight.level
    # ... without that refinement the coarse bound of the ball's image (12.5) lies above the largest
    # provable level (2.42), so a sampled choice of r = 1 fails; "auto" must go on to smaller
    # candidates and prove one.
    monkeypatch.setattr(verify, "search_level", functools.partial(verify.search_level, inner_time=0.0))
    bad = BallChoice(1.0, (0.25, 0.5, 1.0), (2.4, 2.4, 2.4), 0)
    monkeypatch.setattr(verify, "suggest_ball", lambda *a, **k: bad)
    direct = verify_region(problem, pol, P, ball=1.0, time_limit=None, volume_samples=0, close_ball=False, probes=256)
    assert direct.status == "ball_image_failed" and not direct.verified
    cert = verify_region(problem, pol, P, time_limit=None, volume_samples=0, close_ball=False, probes=256)
    assert cert.verified and cert.ball == 0.5
    assert cert.level == pytest.approx(2.42, rel=2e-3)
    assert "ball image failed for r = 1" in cert.ball_source


class _BentPlant(nldpc.LinearPlant):
    """A plant the formal verifier does not support: its step uses an op it has no rule for (atan)."""

    def step(self, x, u):
        return super().step(x, u) + 0.01 * torch.atan(x) ** 3


def _unsupported_copy(tiny_run, tmp_path, function_plant: bool = False):
    """A copy of the tiny run folder, and the run loaded with its plant replaced by ``_BentPlant``
    (or an equivalent nonlinear :class:`nldpc.FunctionPlant`)."""
    import dataclasses
    import shutil

    from nldpc.run.folder import load

    run_dir = tmp_path / "bent"
    shutil.copytree(tiny_run, run_dir)
    (run_dir / "certificate.json").unlink(missing_ok=True)
    run = load(run_dir)
    plant = _BentPlant(run.problem.plant.A.numpy(), run.problem.plant.B.numpy())
    if function_plant:
        A, B = plant.A.clone(), plant.B.clone()
        plant = nldpc.FunctionPlant(lambda x, u: x @ A.to(x.dtype).T + u @ B.to(x.dtype).T + 0.01 * torch.atan(x) ** 3,
                                    nx=plant.nx, nu=plant.nu)
    return run_dir, dataclasses.replace(run, problem=dataclasses.replace(run.problem, plant=plant))


def test_certify_run_without_a_formal_part_still_writes_the_statistical_one(tiny_run, tmp_path):
    run_dir, run = _unsupported_copy(tiny_run, tmp_path)
    report = certify_run(run, m=300, delta=1e-3, steps=10, time_limit=4, compare_time_limit=2)
    assert report.region is None and report.statistical is not None
    assert "does not model torch.atan" in report.formal_unavailable
    cert = json.loads((run_dir / "certificate.json").read_text())
    assert cert["formal"]["available"] is False and "_BentPlant" in cert["formal"]["reason"]
    assert cert["statistical"]["m"] == 300
    assert "formal certificate: not available: " in cert["statement"] and "STATISTICAL" in cert["statement"]
    from nldpc.figures._common import certificate_level, certificate_statements, read_certificate

    assert certificate_level(read_certificate(run)) is None
    assert any("formal certificate: not available: " in s for s in certificate_statements(cert))
    from nldpc.report import write_report

    write_report(run_dir, figures=False, html=False)
    assert "formal certificate: not available: plant _BentPlant.step" in (run_dir / "report.md").read_text()


def test_certify_cli_exits_0_and_prints_why_the_formal_part_is_missing(tiny_run, tmp_path, monkeypatch, capsys):
    from nldpc.certificates import certify as certify_mod
    from nldpc.cli import certify as cli_certify

    run_dir, run = _unsupported_copy(tiny_run, tmp_path, function_plant=True)
    monkeypatch.setattr(certify_mod, "load", lambda path: run)
    monkeypatch.setattr(cli_certify, "load_run", lambda args: run)
    code = main(["--threads", "1", "certify", str(run_dir), "--m", "300", "--delta", "1e-3", "--steps", "10",
                 "--time-limit", "4", "--compare-time-limit", "2"])
    assert code == 0
    out = capsys.readouterr().out
    assert "formal certificate: not available: plant FunctionPlant.step: the formal verifier does not model " \
           "torch.atan" in out
    assert "STATISTICAL" in out
    assert json.loads((run_dir / "certificate.json").read_text())["formal"]["available"] is False


def test_certify_box_proves_the_level_that_contains_the_box_and_samples_agree(tiny_run, capsys):
    """``target_box``: the level is a sound bound of V at the box's vertices; the proof is of that level;
    every sampled state of the box lies in the proven set; a box too large is refuted, not claimed."""
    import dataclasses

    from nldpc.certificates.certify import box_vertex_level

    K, P = nldpc.lqr_gain(DI_A, DI_B, 5 * np.eye(2), 0.5 * np.eye(1))
    run = dataclasses.replace(nldpc.load(tiny_run), run_dir=None, problem=di_problem(), policy=clipped(K),
                              lyapunov=nldpc.QuadraticLyapunov(2, P=P))
    rep = certify_run(run, time_limit=None, compare=False, write=False, statistical=False, target_box=0.5)
    c = rep.region.level
    assert rep.region.verified and rep.parameters["target_level"] == c == box_vertex_level(run.lyapunov, 0.5,
                                                                                          run.problem)
    corners = torch.tensor([[0.5, 0.5], [0.5, -0.5], [-0.5, 0.5], [-0.5, -0.5]], dtype=torch.float64)
    assert float((((corners @ torch.as_tensor(P)) * corners).sum(1)).max()) <= c
    x = (torch.rand(20_000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 1) * 0.5
    assert float(((x @ torch.as_tensor(P)) * x).sum(1).max()) <= c
    assert "contains the box |x_i| <= 0.5" in rep.statement()
    big = certify_run(run, time_limit=None, compare=False, write=False, statistical=False, target_box=9.0)
    assert not big.region.verified and "contains the box" not in big.statement()
    with pytest.raises(ValueError, match="give at most one"):
        certify_run(run, write=False, target_box=0.5, target_level=1.0)
    with pytest.raises(ValueError, match=r"target_box: expected a number > 0 or None, got -1"):
        certify_run(run, write=False, target_box=-1)
    with pytest.raises(SystemExit) as exc:
        main(["certify", str(tiny_run), "--box", "0.5", "--level", "1"])
    assert exc.value.code == 2
    assert main(["--threads", "1", "certify", str(tiny_run), "--level", "1e-3", "--no-statistical", "--no-compare",
                 "--time-limit", "none", "--max-cells", "200000", "--ball", "0.1", "--quiet"]) == 0
    cert = json.loads((tiny_run / "certificate.json").read_text())
    assert cert["parameters"]["target_level"] == 1e-3 and cert["formal"]["learned"]["level"] == 1e-3
