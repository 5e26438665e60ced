"""The report's certificate: a one-line result in the summary, a small table, each statement once."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.certificates.certify import certify_run
from nldpc.report import write_report
from nldpc.report._cert import StabilizableShare, certificate_rows, stabilizable_share, summary_line
from nldpc.run.folder import made_from, write_json


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    torch.set_num_threads(1)
    run_dir = tmp_path_factory.mktemp("report") / "run"
    nldpc.train_run(nldpc.config_from_dict(tiny_config_dict()), run_dir, progress=False)
    nldpc.evaluate_run(run_dir)
    return run_dir


def _summary(md: str) -> str:
    return next(line for line in md.splitlines() if line.startswith("- certificate: "))


def test_statistical_only_certificate_is_stated_once_and_summarised_in_one_line(tiny):
    report = certify_run(tiny, m=300, steps=20, formal=False, compare=False)
    md = write_report(tiny, figures=False, html=False).markdown.read_text()
    stat = report.statistical
    assert md.count(stat.statement()) == 1
    line = _summary(md)
    assert "see below" not in line
    assert line == (f"- certificate: statistical: success probability >= {stat.clopper_pearson_lower:.4g} with "
                    f"confidence 1 - {stat.delta:g} (m = 300, sampled, not a proof)")
    section = md.split("## Certificate", 1)[1].split("\n## ", 1)[0]
    assert "| what | value | holds on |" in section
    assert f"| statistical: successes | {stat.successes} of 300 | sampled, not a proof |" in section
    assert "quantity" not in section  # the old wall of flattened keys is gone


def test_formal_statement_is_not_repeated(tiny):
    report = certify_run(tiny, m=200, steps=20, time_limit=None, max_cells=200_000, ball=0.1, compare=False,
                          falsify=False)
    md = write_report(tiny, figures=False, html=False).markdown.read_text()
    assert md.count(report.region.statement()) == 1 and md.count(report.statistical.statement()) == 1


def _verified(run_dir, level: float) -> dict:
    """A certificate.json of the learned V verified at ``level`` (the report's input, written by hand)."""
    info = json.loads((run_dir / "model.json").read_text())
    learned = {"lyapunov": "learned ICNNLyapunov", "level": level, "verified": True, "proven_level": level,
               "status": "converged", "refuted_level": 2 * level, "ball": 0.1, "volume_fraction": 0.25,
               "volume_stderr": 0.004, "state_lower": [-10.0, -10.0], "state_upper": [10.0, 10.0],
               "is_lower_bound": False, "asymptotically_stable": True,
               "local": {"verified": True, "reason": "ok", "rho": 0.2},
               "statement": f"VERIFIED by sound bound propagation ... c = {level}"}
    stat = {"m": 1000, "delta": 1e-6, "steps": 30, "distribution": "the uniform distribution on the box",
            "successes": 990, "clopper_pearson_lower": 0.97, "hoeffding_lower": 0.95,
            "statement": "STATISTICAL (Theorem 1 of the paper; sampled, not a proof): ..."}
    return {"made_from": made_from(info), "parameters": {}, "statement": learned["statement"] + "\n\n"
            + stat["statement"], "statistical": stat,
            "formal": {"available": True, "learned": learned, "comparison": [], "table": []}}


def test_verified_certificate_summary_line_and_table(tiny):
    run = nldpc.load(tiny)
    X = 20 * torch.rand(4000, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) - 10
    with torch.no_grad():
        v = run.lyapunov(X.float()).double().reshape(-1).numpy()
    level = float(np.quantile(v, 0.05))
    write_json(tiny / "certificate.json", _verified(tiny, level))
    md = write_report(tiny, figures=False, html=False).markdown.read_text()
    line = _summary(md)
    assert line.startswith(f"- certificate: VERIFIED Omega_c = {{V <= {level:.4g}}}: 25.0 % of the state box, ")
    assert "% of the stabilizable set (sampled); ball closed (Omega_c lies in the region of attraction" in line
    assert line.endswith("statistical: success probability >= 0.97 with confidence 1 - 1e-06 "
                         "(m = 1000, sampled, not a proof)")
    section = md.split("## Certificate", 1)[1].split("\n## ", 1)[0]
    assert f"| formal: verified level c of learned ICNNLyapunov | {level:.6g} |" in section
    assert "| share of the state box | 25.0 % (± 0.4 %) | the state box [-10, 10], [-10, 10]" in section
    assert "| ball closed | yes | |x|_inf <= 0.1: convergence to the origin proven |" in section.replace("\\|", "|")
    assert section.count("VERIFIED by sound bound propagation") == 1


def test_stabilizable_share_is_the_sampled_fraction_of_stabilizable_states_in_omega(tiny):
    run = nldpc.load(tiny)
    everything = stabilizable_share(run, 1e30, samples=300)
    assert everything.share == 1.0 and 0 < everything.stabilizable < 300  # the input bound limits the set
    nothing = stabilizable_share(run, -1.0, samples=300)
    assert nothing.share == 0.0 and nothing.stabilizable == everything.stabilizable  # same seeded samples
    assert stabilizable_share(run, None).share is None


def test_rows_and_line_without_a_stabilizable_share():
    cert = {"formal": {"available": False, "reason": "plant: nonlinear"}}
    assert summary_line(cert) == "formal: not available"
    assert certificate_rows(cert) == [["formal", "not available", "plant: nonlinear"]]
    learned = {"lyapunov": "V", "verified": True, "level": 1.0, "volume_fraction": 0.5, "ball": 0.1,
               "asymptotically_stable": False, "local": {"verified": False, "reason": "not Schur"}}
    cert = {"formal": {"available": True, "learned": learned, "comparison": []}}
    share = StabilizableShare(None, note="the plant is not linear")
    assert summary_line(cert, share) == ("VERIFIED Omega_c = {V <= 1}: 50.0 % of the state box; "
                                         "ball not closed (not Schur)")
    rows = certificate_rows(cert, share)
    assert ["share of the stabilizable set", "not computed (the plant is not linear)", "the stabilizable set"] in rows


def test_a_certificate_of_another_format_is_summarised_from_its_level():
    cert = {"formal": {"verified": True, "level": 0.5, "statement": "V decreases."},
            "statistical": {"m": 10, "hoeffding_lower_bound": 0.9}}
    assert certificate_rows(cert) == []  # the report then shows the flattened keys instead
    assert summary_line(cert, None, 0.5) == ("verified level c = 0.5 (a certificate.json of another format; "
                                             "details below)")


def test_local_regions_of_attraction_are_reported():
    # A nonlinear plant's learned V is not verified, but a stand-alone local ROA is (formal.local_roa):
    # the report names it, its level and its box, and the refused candidate with its reason.
    learned = {"lyapunov": "V", "verified": False, "level": 0.0, "status": "refuted", "proven_level": 0.0,
               "refuted_level": 0.2}
    roas = [{"name": "DARE P", "verified": True, "beta": 0.0202, "box": 0.0041, "reason": "ok"},
            {"name": "learned P", "verified": False, "beta": 0.0, "box": 0.0, "reason": "mu <= 0"}]
    cert = {"formal": {"available": True, "learned": learned, "comparison": [], "local_roa": roas}}
    line = summary_line(cert)
    assert "local ROA VERIFIED (DARE P: {x' P x <= 0.0202}, contains |x_i| <= 0.0041, converges to the origin)" \
        in line
    rows = certificate_rows(cert)
    assert ["local ROA: learned P", "not verified", "mu <= 0"] in rows
    assert rows[-2][:2] == ["local ROA: DARE P", "beta = 0.0202"] and "|x_i| <= 0.0041" in rows[-2][2]
    # Without verified candidates the summary claims nothing about them.
    cert["formal"]["local_roa"] = roas[1:]
    assert "local ROA" not in summary_line(cert)
