"""The verified-region figure for a nonlinear run: drawn from a real nonlinear certificate, naming its weights."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

import nldpc  # noqa: E402
from conftest import tiny_pendulum_dict  # noqa: E402
from nldpc import figures  # noqa: E402
from nldpc.certificates import CertificateReport, verify_level  # noqa: E402
from nldpc.certificates.certify import comparison_matrices  # noqa: E402
from nldpc.run.folder import made_from, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = tiny_pendulum_dict()


@pytest.fixture(scope="module")
def certified(tmp_path_factory):
    """A tiny trained pendulum run with a real nonlinear certificate of the DARE quadratic (one
    proven level, to keep the test short), written as ``nldpc certify`` writes it."""
    out = tmp_path_factory.mktemp("tiny_pendulum")
    mp = pytest.MonkeyPatch()
    mp.chdir(ROOT)  # the plant file path is relative to the working directory
    try:
        run = nldpc.train_run(nldpc.config_from_dict(PENDULUM), out / "run", progress=False)
    finally:
        mp.undo()
    P = comparison_matrices(run.problem, run.policy)["quadratic (LQR / DARE)"]
    dare = verify_level(run.problem, run.policy, P, 0.05, name="quadratic (LQR / DARE)", ball=0.02,
                        time_limit=None, max_cells=200_000, volume_samples=0, close_ball=False)
    report = CertificateReport({}, None, dataclasses.replace(dare, lyapunov="learned", verified=False), (dare,))
    write_json(Path(run.run_dir) / "certificate.json", {"made_from": made_from(run.info), **report.to_dict()})
    return nldpc.load(out / "run", trust_code=True), report


def test_nonlinear_certificate_is_drawn_and_names_its_weights(certified, tmp_path):
    run, report = certified
    verified = [c for c in (report.region, *report.comparison) if c.verified]
    assert verified, report.statement()
    assert all(c.plant_model.startswith("traced") for c in verified)
    sets = figures.verified_sets(run)
    assert [s["name"] for s in sets] == ["quadratic (LQR / DARE)"]  # the unverified "learned" entry is not drawn
    plot = figures.verified_region(run)
    assert len(plot.axes) == 1 and all(plot.artists["sets"][s["name"]] for s in sets)
    sha = made_from(run.info)["model_sha256"]
    assert sha[:16] in plot.artists["stamp"].get_text()
    files = plot.save(tmp_path / "verified_region", formats=("png",))
    assert files[0].is_file() and files[0].stat().st_size > 10_000
    assert "verified_region" in figures.FIGURES  # render_figures and the report draw it for every run


def test_a_stale_certificate_is_never_drawn(certified, tmp_path):
    run, _ = certified
    path = Path(run.run_dir) / "certificate.json"
    good = path.read_text()
    data = json.loads(good)
    data["made_from"]["model_sha256"] = "0" * 64  # made from other weights
    path.write_text(json.dumps(data))
    try:
        plot = figures.verified_region(run)
        assert not figures.verified_sets(run) and any("no verified set" in n for n in plot.notes)
    finally:
        path.write_text(good)
