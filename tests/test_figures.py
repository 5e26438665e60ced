"""Figures and the run report, on a tiny double-integrator run trained here."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

import matplotlib.image  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import nldpc  # noqa: E402
from nldpc import figures  # noqa: E402
from nldpc.figures import FIGURES  # noqa: E402
from nldpc.report import write_report  # noqa: E402
from nldpc.run.folder import made_from  # noqa: E402

TINY = {
    "name": "tiny_di",
    "seed": 0,
    "recipe": "fixed",
    "plant": {"type": "linear", "A": [[1.2, 1.0], [0.0, 1.0]], "B": [[1.0], [0.5]]},
    "constraints": {"x_min": -10.0, "x_max": 10.0, "u_min": -1.0, "u_max": 1.0},
    "objective": {"horizon": 2, "Q_x": 5.0, "Q_u": 0.5, "terminal_cost": "dare"},
    "initial_states": {"distribution": "uniform", "low": -2.0, "high": 2.0, "n_train": 64, "n_dev": 32,
                       "n_test": 8},
    "policy": {"layers": 1, "width": 8, "saturation": "tanh", "zero_at_origin": True, "base": "lqr"},
    "lyapunov": {"layers": 2, "width": 8, "eps": 0.01},
    "training": {"epochs": 3},
    "evaluation": {"count": 20, "boxes": [2.0], "steps": 15},
}
RES = 15  # grid of the stability-region map: one QP per point, kept small for speed


def _has_qp() -> bool:
    try:
        import clarabel  # noqa: F401
        import osqp  # noqa: F401
        import scipy  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_run")
    trained = nldpc.train_run(nldpc.config_from_dict(TINY), out, progress=False)
    nldpc.evaluate_run(trained)
    return trained


def assert_image(path) -> None:
    """A decodable PNG that is not a blank canvas."""
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    gray = img[..., :3].mean(-1)
    assert gray.std() > 0.05, f"{path} looks blank"
    assert (gray < 0.5).mean() > 0.002, f"{path} has almost no dark pixels (no text, axes or lines)"


def test_report_renders_and_links_every_figure(run):
    rep = write_report(run, formats=("png", "svg"), resolution=RES)
    assert list(rep.figures) == list(FIGURES)
    for name, rf in rep.figures.items():
        assert not rf.error, rf.error
        png, svg = (run.run_dir / "figures" / f"{name}.{ext}" for ext in ("png", "svg"))
        assert rf.files == [png, svg]
        assert_image(png)
        assert b"<svg" in svg.read_bytes()[:2000]
    if _has_qp():
        assert not any("stabilizable" in n for n in rep.figures["stability_regions"].notes)
        assert not any("MPC" in n for n in rep.figures["time_series"].notes)
    md, html = rep.markdown.read_text(), rep.html.read_text()
    for name in FIGURES:
        assert f"](figures/{name}.png)" in md and f"(figures/{name}.svg)" in md
        assert f'<figure id="{name}"><img alt="{name}.png" src="data:image/png;base64,' in html
    for section in ("## Evaluation", "## Certificate", "## Reproduce", "## Config", "## Training"):
        assert section in md
    assert "certificate: not available" in md
    assert "git revision of nldpc" in md and "seed = 0" in md and "evaluation.seed = 12345" in md
    assert "| torch |" in md and 'name = "tiny_di"' in md
    assert "\\|x_i\\| <= 2" in md  # the evaluation table, with the region's bars escaped
    assert "<table>" in html and "<script" not in html


def test_certificate_level_is_drawn_and_reported(run):
    V = figures._common.batched(run.lyapunov, np.array([[0.5, 0.0], [0.0, 0.5]]))
    c = float(V.max())
    cert = {"made_from": made_from(run.info),
            "formal": {"verified": True, "level": c, "statement": "V decreases on Omega_c."},
            "statistical": {"m": 1000, "delta": 0.05, "hoeffding_lower_bound": 0.9}}
    path = run.run_dir / "certificate.json"
    path.write_text(json.dumps(cert))
    try:
        assert figures.certificate_level(figures.read_certificate(run)) == pytest.approx(c)
        assert "omega" in figures.phase_portrait(run, starts=3).artists
        plot = figures.stability_regions(run, resolution=RES, stabilizable=False)
        assert "omega" in plot.artists
        md = write_report(run, figures=False, html=False).markdown.read_text()
        assert "V decreases on Omega_c." in md and "statistical.hoeffding_lower_bound" in md
        assert "certificate: not available" not in md
    finally:
        path.unlink()


def test_certificate_reading_is_defensive():
    assert figures.certificate_level(None) is None
    assert figures.certificate_level({"formal": {"verified": False, "level": 2.0}}) is None
    assert figures.certificate_level({"status": "failed", "c": 1.0}) is None
    assert figures.certificate_level({"alpha": 0.1, "roa": {"c": 0.3}, "level": 0.7}) == 0.3
    assert figures.certificate_statements({"a": {"summary": " ok "}, "b": [{"statement": "s"}]}) == ["ok", "s"]


def test_figures_draw_into_given_axes(run):
    fig = Figure()
    ax = fig.add_subplot()
    plot = figures.phase_portrait(run, ax=ax, starts=3, field=False)
    assert plot.figure is fig and plot.axes == (ax,)
    assert len(plot.artists["trajectories"]) == 9
    fig3 = Figure()
    axes = [fig3.add_subplot(1, 3, k) for k in (1, 2, 3)]
    plot = figures.stability_regions(run, ax=axes, resolution=RES, stabilizable=False)
    assert plot.axes == tuple(axes) and set(plot.artists["fractions"]) and len(plot.artists["maps"]) == 3
    fig_ts = Figure()
    axes = [fig_ts.add_subplot(3, 1, k) for k in (1, 2, 3)]
    plot = figures.time_series(run, ax=axes, x0=np.array([1.0, -0.5]), steps=10, mpc=False)
    assert plot.artists["x"].shape == (11, 2) and plot.artists["u"].shape == (10, 1)
    with pytest.raises(ValueError, match="expected 3 axes"):
        figures.time_series(run, ax=axes[:2])
    with pytest.raises(ValueError, match="3-D axes"):
        figures.lyapunov_surface(run, ax=Figure().add_subplot())


def test_slice_for_more_than_two_states(run):
    plane = figures.PlaneSlice((2, 3), np.array([0.0, 0.5, 0.0, 0.0, 1.0]), (-1.0, 1.0), (-2.0, 2.0))
    XX, YY, X = plane.grid(4)
    assert X.shape == (16, 5) and np.all(X[:, 1] == 0.5) and np.all(X[:, 4] == 1.0)
    assert np.allclose(X[:, 2], XX.ravel()) and np.allclose(X[:, 3], YY.ravel())
    text = plane.description(["x", "y", "xdot", "ydot", "theta"])
    assert "slice through (xdot, ydot)" in text and "y = 0.5" in text and "theta = 1" in text
    with pytest.raises(ValueError):
        figures.PlaneSlice((1, 1), np.zeros(3), (-1.0, 1.0), (-1.0, 1.0))
    assert figures.default_dims(run) == (0, 1)


def test_labels_use_plant_names_and_units(run, monkeypatch):
    plant = run.problem.plant
    monkeypatch.setattr(plant, "state_names", ("p", "pdot"), raising=False)
    monkeypatch.setattr(plant, "state_units", ("m", "m/s"), raising=False)
    monkeypatch.setattr(plant, "dt", 0.1, raising=False)
    _, _, labels = figures._common.state_labels(run)
    assert labels == ["$p$ [m]", "$\\dot{p}$ [m/s]"]
    assert figures._common.sample_time(run) == 0.1
    plot = figures.time_series(run, steps=5, mpc=False)
    assert plot.axes[-1].get_xlabel() == "time [s]" and plot.axes[0].get_ylabel() == "$p$ [m]"


def test_missing_matplotlib_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"pip install 'nldpc\[plot\]'"):
        figures.require_matplotlib()


class _FakeCertify:
    """Stands in for ``nldpc.cli.certify`` (written elsewhere): writes a certificate.json."""

    HELP = "fake certify"

    @staticmethod
    def add_arguments(parser) -> None:
        parser.add_argument("run_dir")
        parser.add_argument("--trust-plant-code", action="store_true")
        parser.add_argument("--quiet", action="store_true")  # `nldpc run --quiet` passes it on

    @staticmethod
    def run(args) -> int:
        cert = {"made_from": made_from(nldpc.load(args.run_dir).info),
                "formal": {"verified": True, "level": 1e-3, "statement": "fake certificate for the test"}}
        (Path(args.run_dir) / "certificate.json").write_text(json.dumps(cert))
        return 0


def test_cli_report_and_main_job(run, tmp_path, monkeypatch, capsys):
    from nldpc import cli, report

    monkeypatch.setattr(report, "write_report", functools.partial(report.write_report, resolution=RES))
    real_extension = cli._extension
    monkeypatch.setattr(cli, "_extension", lambda name: _FakeCertify if name == "certify" else real_extension(name))
    assert cli.main(["report", str(run.run_dir), "--no-html", "--no-figures", "--plane", "2,1"]) == 0
    assert f"report: {run.run_dir / 'report.md'}" in capsys.readouterr().out
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(nldpc.run.config.config_to_toml(nldpc.config_from_dict(TINY)))
    out = tmp_path / "main_job"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip().splitlines()[-1] == f"report: {out / 'report.md'} (and {out / 'report.html'})"
    for k in range(1, 5):
        assert f"[{k}/4]" in captured.err
    assert (out / "metrics.json").is_file() and (out / "report.html").is_file()
    md = (out / "report.md").read_text()
    assert all(f"figures/{name}.png" in md for name in FIGURES)
    assert "fake certificate for the test" in md and "V(x) <= 0.001" in md
