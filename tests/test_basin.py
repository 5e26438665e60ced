"""The verified basin (``certificates/basin.py``): cells proven to enter a verified ``Omega_c``.

Every claim is checked by direct float64 simulation of the real modules from states sampled in
the proven cells: the state and input constraints hold at every step and the trajectory enters
``Omega_c`` within the stated number of steps. The coverage query is checked against points
sampled in the boxes it accepts, and a basin of an ``Omega`` whose ball is not closed is refused.
"""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest
import torch

import conftest
import nldpc
from nldpc.certificates import verify_level, verify_region
from nldpc.certificates.basin import BasinCertificate, _edges, _Raster, check_raster
from nldpc.lqr import solve_dare
from test_nonlinear_closure import _pendulum_loop, pendulum_problem
from test_verifier_soundness import linear_policy, lqr, problem

F64 = torch.float64
DI_A, DI_B = np.array(conftest.DI_A), np.array(conftest.DI_B)
pytestmark = pytest.mark.usefixtures("one_thread")


def _simulate(prob, pol, P, level, x, steps):
    """Direct float64 closed loop: ``(constraints held at every step, entered {x'Px <= level} in time)``."""
    Pd = torch.as_tensor(P, dtype=F64)
    plant = prob.plant.double()
    lo, hi = prob.state_set.lower.double(), prob.state_set.upper.double()
    ulo, uhi = prob.input_set.lower.double(), prob.input_set.upper.double()
    ok = torch.ones(x.shape[0], dtype=torch.bool)
    entered = torch.zeros(x.shape[0], dtype=torch.bool)
    with torch.no_grad():
        for _ in range(steps + 1):
            ok &= ((x >= lo) & (x <= hi)).all(1) | entered
            entered |= ((x @ Pd) * x).sum(1) <= level
            u = pol.double().first_action(x)
            ok &= ((u >= ulo) & (u <= uhi)).all(1) | entered
            x = plant.step(x, u)
    return ok, entered


@pytest.fixture(scope="module")
def di_basin():
    K, P = lqr()
    prob = problem(DI_A, DI_B)
    pol = linear_policy(DI_A, DI_B, K, layers=2, width=8, residual=0.05, seed=1)
    cert = verify_region(prob, pol, P, ball=0.5, time_limit=None, max_cells=400_000, basin=True,
                         basin_raster=256, volume_samples=20_000)
    return prob, pol, P, cert


def test_every_state_of_the_basin_keeps_the_constraints_and_enters_omega_in_time(di_basin):
    prob, pol, P, cert = di_basin
    b = cert.basin
    assert cert.asymptotically_stable and b.verified and b.stop == "fixed_point"
    # not vacuous: the cells cover several times Omega (the ellipsoid is small in this box)
    assert b.cell_fraction > 3 * cert.volume_fraction and b.steps >= 2
    x = (torch.rand(200_000, 2, generator=torch.Generator().manual_seed(5), dtype=F64) * 2 - 1) * 10
    x = x[torch.as_tensor(b.in_cells(x.numpy()))]
    assert x.shape[0] > 10_000
    ok, entered = _simulate(prob, pol, P, cert.level, x, b.steps)
    assert bool(ok.all()) and bool(entered.all())
    assert abs(b.cell_fraction - float(b.raster_mask().mean())) < 1e-12


def test_the_basin_is_no_larger_than_the_states_the_closed_loop_brings_home(di_basin):
    """States the policy does not bring into Omega (sampled, simulated) are never in a proven cell."""
    prob, pol, P, cert = di_basin
    x = (torch.rand(30_000, 2, generator=torch.Generator().manual_seed(6), dtype=F64) * 2 - 1) * 10
    ok, entered = _simulate(prob, pol, P, cert.level, x, 300)
    failing = ~(ok & entered)
    assert int(failing.sum()) > 300  # most of this box is not stabilizable
    assert not cert.basin.in_cells(x[failing].numpy()).any()


def test_states_beyond_a_destabilizing_kink_are_never_in_the_basin():
    """``sat(K x + 3 relu(x_1 - 1))``: LQR near the origin, pushed away beyond ``x_1 = 1``; Omega is the
    same as LQR's, but most states of the box now fail, and none of them lies in a proven cell."""
    K, P = lqr()
    prob = problem(DI_A, DI_B)
    pol = linear_policy(DI_A, DI_B, K, residual=1.0, layers=1, width=1)
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[1.0, 0.0]]))
        pol.net[0].bias.fill_(-1.0)
        pol.net[-1].weight.fill_(3.0)
        pol.net[-1].bias.zero_()
    cert = verify_region(prob, pol.eval(), P, ball=0.5, time_limit=None, max_cells=400_000, basin=True,
                         basin_raster=256, volume_samples=0)
    assert cert.asymptotically_stable and cert.basin.verified and cert.basin.cell_fraction > 0.03
    x = (torch.rand(30_000, 2, generator=torch.Generator().manual_seed(6), dtype=F64) * 2 - 1) * 10
    ok, entered = _simulate(prob, pol, P, cert.level, x, 300)
    home = ok & entered
    assert float(home.double().mean()) < 0.1
    assert not cert.basin.in_cells(x[~home].numpy()).any()
    assert cert.basin.in_cells(x[home].numpy()).mean() > 0.5


def test_the_basin_of_a_traced_nonlinear_plant_holds_on_samples():
    """The pendulum of ``examples/pendulum.py`` (its step traced): the same claims, simulated."""
    plant, pol, A, B = _pendulum_loop()
    prob = pendulum_problem(plant)
    P = solve_dare(A, B, np.eye(2), 0.05 * np.eye(1))
    cert = verify_level(prob, pol, P, 0.5, ball=0.05, time_limit=None, max_cells=400_000, volume_samples=0,
                        basin=True, basin_raster=128)
    b = cert.basin
    assert cert.asymptotically_stable and b.verified and b.steps >= 2
    assert b.cell_fraction > 0.05  # Omega = {x'Px <= 0.5} is far smaller
    x = (torch.rand(100_000, 2, generator=torch.Generator().manual_seed(7), dtype=F64) * 2 - 1) * 4
    x = x[torch.as_tensor(b.in_cells(x.numpy()))]
    assert x.shape[0] > 4000
    ok, entered = _simulate(prob, pol, P, cert.level, x, b.steps)
    assert bool(ok.all()) and bool(entered.all())


def test_a_basin_of_an_omega_whose_ball_is_not_closed_is_refused():
    K, P = lqr()
    prob = problem(DI_A, DI_B)
    pol = linear_policy(DI_A, DI_B, K, residual=0.0)
    cert = verify_region(prob, pol, P, ball=0.5, time_limit=None, max_cells=100_000, close_ball=False,
                         basin=True, basin_raster=64)
    assert cert.verified and not cert.asymptotically_stable
    assert not cert.basin.verified and "ball closed" in cert.basin.reason
    assert not cert.basin.in_cells(np.zeros((1, 2))).any()
    assert "basin: not computed" in cert.statement()


def test_the_coverage_query_accepts_only_boxes_inside_marked_blocks():
    g = torch.Generator().manual_seed(2)
    lo, hi = torch.tensor([-1.0, -2.0], dtype=F64), torch.tensor([3.0, 1.0], dtype=F64)
    R = _Raster(_edges(lo, hi, 32))
    R.mask |= torch.rand(32, 32, generator=g) < 0.8
    S = R.table()
    a = lo + (hi - lo) * torch.rand(4000, 2, generator=g, dtype=F64) * 1.1 - 0.05 * (hi - lo)
    w = torch.rand(4000, 2, generator=g, dtype=F64) ** 2 * 0.6
    a[:200] = torch.stack(R.edges, 1)[torch.randint(0, 33, (200,), generator=g)]  # on the raster's edges
    b = a + w
    hit = R.covered(S, a, b)
    assert 50 < int(hit.sum()) < 3900
    mask = R.mask.numpy()
    for i in torch.nonzero(hit).flatten().tolist():  # points of an accepted box all lie in marked blocks
        pts = a[i] + (b[i] - a[i]) * torch.rand(64, 2, generator=g, dtype=F64)
        pts = torch.cat([pts, a[i:i + 1], b[i:i + 1]])
        assert bool(((pts >= lo) & (pts <= hi)).all())
        idx = [torch.searchsorted(R.edges[d], pts[:, d].contiguous(), right=True) - 1 for d in range(2)]
        idx = [ix.clamp(0, 31) for ix in idx]
        up_ = [torch.searchsorted(R.edges[d], pts[:, d].contiguous(), right=False) - 1 for d in range(2)]
        up_ = [ix.clamp(0, 31) for ix in up_]
        # a point on a shared edge needs only one of its blocks marked
        assert all(bool(mask[i0, j0] or mask[i1, j1] or mask[i0, j1] or mask[i1, j0])
                   for i0, j0, i1, j1 in zip(idx[0].tolist(), idx[1].tolist(), up_[0].tolist(), up_[1].tolist(),
                                             strict=True))
    # a box reaching outside the raster is never covered, even with every block marked
    R.mask[:] = True
    assert not bool(R.covered(R.table(), lo[None] - 1e-12, hi[None]).any())
    assert bool(R.covered(R.table(), lo[None], hi[None]).all())


def test_the_basin_round_trips_through_json_and_bad_rasters_are_refused(di_basin):
    _, _, _, cert = di_basin
    back = BasinCertificate.from_dict(json.loads(json.dumps(cert.to_dict()))["basin"])
    assert back == cert.basin
    x = np.random.default_rng(0).uniform(-10, 10, size=(5000, 2))
    np.testing.assert_array_equal(back.in_cells(x), cert.basin.in_cells(x))
    assert dataclasses.replace(back, verified=False).in_cells(x).sum() == 0
    assert "no cell of the region" in dataclasses.replace(back, proven_cells=0).statement()
    for bad, msg in ((100, "times a power of two"), (0, "integer >= 1"), (2 ** 14, "exceed")):
        with pytest.raises(ValueError, match=f"basin_raster: .*{msg}"):
            check_raster(2, bad)
    K, P = lqr()
    with pytest.raises(ValueError, match="basin_raster"):  # early: before any search
        verify_region(problem(DI_A, DI_B), linear_policy(DI_A, DI_B, K), P, basin=True, basin_raster=96)


def test_certify_basin_end_to_end_is_printed_recorded_and_drawn(tmp_path, capsys):
    """``nldpc certify --basin`` on a tiny run: printed, in ``certificate.json``, checked by simulation of
    the loaded run, and shaded in the verified-region figure."""
    from conftest import tiny_config_dict
    from nldpc.cli import main

    run_dir = tmp_path / "run"
    nldpc.train_run(nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"})), run_dir,
                    progress=False)
    code = main(["--threads", "1", "certify", str(run_dir), "--no-statistical", "--no-compare", "--time-limit",
                 "none", "--max-cells", "200000", "--basin", "--basin-raster", "128", "--quiet"])
    assert code == 0
    out = capsys.readouterr().out
    assert "Basin VERIFIED" in out and "\nbasin of learned QuadraticLyapunov's set: " in out
    learned = json.loads((run_dir / "certificate.json").read_text())["formal"]["learned"]
    assert learned["asymptotically_stable"] and learned["basin"]["verified"]
    run = nldpc.load(run_dir)
    from nldpc.figures.region import verified_basin

    b = verified_basin(json.loads((run_dir / "certificate.json").read_text()))
    assert b.cell_fraction > 2 * learned["volume_fraction"] and b.raster == (128, 128)
    x = (torch.rand(40_000, 2, generator=torch.Generator().manual_seed(8), dtype=F64) * 2 - 1) * 10
    x = x[torch.as_tensor(b.in_cells(x.numpy()))]
    P = copy.deepcopy(run.lyapunov).double()  # .double() is in place: the figure below uses the run's own
    pol, plant = copy.deepcopy(run.policy).double().eval(), copy.deepcopy(run.problem.plant).double()
    entered = torch.zeros(x.shape[0], dtype=torch.bool)
    with torch.no_grad():
        for _ in range(b.steps + 1):
            assert bool((x.abs() <= 10).all(1)[~entered].all())
            entered |= P(x) <= learned["level"]
            x = plant.step(x, pol.first_action(x))
    assert bool(entered.all())
    from nldpc.report import write_report

    md = write_report(run_dir, figures=False, html=False).markdown.read_text()
    summary = next(ln for ln in md.splitlines() if ln.startswith("- certificate: "))
    assert f"basin VERIFIED (cells proven to enter {{V <= {learned['level']:.4g}}} of learned" in summary
    with_basin = float(summary.split("with that set ")[1].split(" %")[0])
    inside = float(summary.split("state box, ")[1].split(" %")[0])
    assert with_basin > inside  # the basin adds to Omega_c's share of the stabilizable set
    assert "| formal: verified basin of learned QuadraticLyapunov's set |" in md
    pytest.importorskip("matplotlib")
    from nldpc import figures

    plot = figures.verified_region(run)
    assert plot.artists.get("basin") and any("basin" in t.get_text() for t in plot.artists["legend"].get_texts())
    with pytest.raises(SystemExit):
        main(["certify", str(run_dir), "--basin-raster", "0"])


def test_a_learned_v_that_anchors_nothing_falls_back_to_a_verified_quadratic_set(tmp_path):
    """The tiny ICNN run's ``V`` fails its ball image; the basin is anchored on the DARE quadratic's set
    (verified, ball closed), named as such, recorded, drawn, and its cells hold in simulation."""
    from conftest import tiny_config_dict
    from nldpc.certificates import certify_run
    from nldpc.figures.region import verified_basin

    run = nldpc.train_run(nldpc.config_from_dict(tiny_config_dict()), tmp_path / "run", progress=False)
    rep = certify_run(run, basin=True, ball=0.1, max_cells=5000, time_limit=None, compare_time_limit=None,
                      compare=False, statistical=False, falsify=False, basin_raster=128)
    assert not rep.region.asymptotically_stable and not rep.region.basin.verified
    anchor, b = rep.basin()
    assert anchor is rep.basin_anchor and anchor.lyapunov == "quadratic (LQR / DARE)"
    assert anchor.asymptotically_stable and b.verified and b.cell_fraction > 0.05
    assert "anchored instead on the verified set of quadratic (LQR / DARE)" in rep.statement()
    cert = json.loads((tmp_path / "run" / "certificate.json").read_text())
    assert verified_basin(cert).mask == b.mask
    P = torch.as_tensor(np.asarray(anchor.matrix), dtype=F64)
    x = (torch.rand(40_000, 2, generator=torch.Generator().manual_seed(9), dtype=F64) * 2 - 1) * 10
    x = x[torch.as_tensor(b.in_cells(x.numpy()))]
    ok, entered = _simulate(run.problem, copy.deepcopy(run.policy), P.numpy(), anchor.level, x, b.steps)
    assert x.shape[0] > 1000 and bool(ok.all()) and bool(entered.all())


def test_a_basin_stopped_by_its_cell_or_time_limit_proves_a_subset(di_basin):
    from nldpc.certificates.basin import basin_cells
    from nldpc.certificates.networks import QuadraticModel, closed_loop_model

    prob, pol, P, cert = di_basin
    cl, Vm = closed_loop_model(prob.plant, pol), QuadraticModel.from_matrix(P)
    lo, hi = prob.state_set.lower.double(), prob.state_set.upper.double()
    full = cert.basin.raster_mask()
    for kw, stop in (({"max_cells": 3000}, "cell_limit"), ({"time_limit": 1e-9}, "time_limit")):
        r = basin_cells(cl, Vm, cert.level, lo, hi, raster=256, horizon=8, chunk=256, **kw)
        assert r["stop"] == stop and 0 < r["bounded"] < cert.basin.bounded_cells
        assert not (r["mask"] & ~full).any() and r["mask"].sum() < full.sum()


def test_the_config_sets_certify_defaults_and_the_command_line_overrides_them(tmp_path, capsys):
    from conftest import tiny_config_dict
    from nldpc.certificates import certify_run
    from nldpc.cli import main

    cfg = nldpc.config_from_dict(tiny_config_dict(lyapunov={"type": "quadratic"},
                                                  certify={"basin": True, "falsify": False, "time_limit": 7.0}))
    run = nldpc.train_run(cfg, tmp_path / "run", progress=False)
    assert "[certify]\nbasin = true" in (tmp_path / "run" / "config.toml").read_text()
    kw = {"ball": 0.05, "max_cells": 100_000, "time_limit": None, "compare": False, "statistical": False,
          "falsify": False, "basin_raster": 64, "write": False}
    assert certify_run(run, **kw).region.basin.verified
    assert certify_run(run, basin=False, **kw).region.basin is None
    args = ["--threads", "1", "certify", str(tmp_path / "run"), "--no-statistical", "--no-compare", "--quiet",
            "--time-limit", "none", "--max-cells", "100000", "--ball", "0.05", "--basin-raster", "64"]
    assert main([*args, "--no-basin"]) == 0 and "Basin VERIFIED" not in capsys.readouterr().out
    assert main(args) == 0 and "Basin VERIFIED" in capsys.readouterr().out
    del args[args.index("--time-limit"):args.index("--time-limit") + 2]  # the config's 7 s and no falsifier
    assert main(args) == 0
    params = json.loads((tmp_path / "run" / "certificate.json").read_text())["parameters"]
    assert params["time_limit"] == 7.0 and params["falsify"] is False and params["basin"] is True
    assert main([*args, "--time-limit", "3", "--falsify"]) == 0
    params = json.loads((tmp_path / "run" / "certificate.json").read_text())["parameters"]
    assert params["time_limit"] == 3.0 and params["falsify"] is True
    with pytest.raises(nldpc.ConfigError, match="certify.basin: expected true or false"):
        nldpc.config_from_dict(tiny_config_dict(certify={"basin": 1}))


def test_the_default_recipe_turns_the_basin_on_up_to_three_states(tmp_path):
    from pathlib import Path

    from nldpc.run.recipe import derive_config

    suite = Path(__file__).resolve().parents[1] / "configs" / "suite"
    assert derive_config(nldpc.load_config(suite / "double_integrator.toml")).certify.basin is True
    assert derive_config(nldpc.load_config(suite / "coupled4.toml")).certify.basin is False  # 4 states
    own = tmp_path / "di.toml"
    own.write_text((suite / "double_integrator.toml").read_text() + "\n[certify]\nbasin = false\n")
    assert derive_config(nldpc.load_config(own)).certify.basin is False  # a given value wins
