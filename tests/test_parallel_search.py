"""The sharded branch and bound (process pool and Ray): the serial verdict and levels up to ``rtol``.

Every search here runs with ``time_limit=None`` and a cell cap, so no outcome depends on the
machine's speed. The first pool of the session starts the forkserver (a few seconds).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import warnings

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.certificates import closed_loop_model, verify_level
from nldpc.certificates.networks import QuadraticModel
from nldpc.certificates.parallel_search import _records, _Shared, ray_session, sharded_search_level
from nldpc.certificates.search import _Frontier, _refine, _Search, search_level
from test_verifier_soundness import DI_A, DI_B, linear_policy, lqr, problem

F64 = torch.float64
RTOL = 1e-3
LO, HI = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
KW = dict(exempt=0.1, margin=0.0, state_box=(LO, HI), time_limit=None, probes=256, max_cells=200_000, batch=64,
          rtol=RTOL)
pytestmark = pytest.mark.usefixtures("one_thread")


def _lqr_loop():
    """Clipped LQR on the double integrator with its DARE ``P``: converges in about 1800 cells."""
    K, P = lqr()
    cl = closed_loop_model(problem(DI_A, DI_B).plant, linear_policy(DI_A, DI_B, K))
    return cl, QuadraticModel.from_matrix(torch.as_tensor(P, dtype=F64)), P


def _broken_loop():
    """A destabilizing gain: ``x'x`` fails just outside the ball."""
    cl = closed_loop_model(problem(DI_A, DI_B).plant, linear_policy(DI_A, DI_B, [[0.3, 0.3]]))
    return cl, QuadraticModel.from_matrix(torch.eye(2, dtype=F64))


def _agree(r, ref):
    """Same verdict, proven and refuted levels within ``rtol`` of each other."""
    assert r.status == ref.status
    assert r.bound == pytest.approx(ref.bound, rel=RTOL)
    assert r.refuted == pytest.approx(ref.refuted, rel=RTOL)
    assert r.bound <= r.refuted * (1 + 1e-9)
    assert (r.inner_level <= r.bound) == (ref.inner_level <= ref.bound)  # condition (d): the same verdict
    assert r.counterexamples and [c.level for c in r.counterexamples] == sorted(c.level for c in r.counterexamples)


def test_process_pool_gives_the_serial_level_for_any_worker_count():
    cl, V, _ = _lqr_loop()
    serial = search_level(cl, V, LO, HI, **KW)
    assert serial.backend == "serial" and serial.workers == 1 and serial.status == "converged"
    one = sharded_search_level(cl, V, LO, HI, workers=1, **KW)  # one worker: the serial search, bit for bit
    assert (one.bound, one.refuted, one.cells, one.inner_level, one.backend) == (
        serial.bound, serial.refuted, serial.cells, serial.inner_level, "serial")
    for k in (2, 3):
        r = sharded_search_level(cl, V, LO, HI, workers=k, **KW)
        assert r.backend == "process pool" and r.workers == k and r.worker_cpu > 0
        _agree(r, serial)
        assert r.worst_decrease == pytest.approx(serial.worst_decrease, rel=1e-2)
        assert r.cells > 8 * k


def test_process_pool_proves_a_target_level():
    K, P = lqr()
    pol = linear_policy(DI_A, DI_B, K)
    kw = dict(volume_samples=0, close_ball=False, time_limit=None, ball=0.1)
    serial = verify_level(problem(DI_A, DI_B), pol, P, 13.0, **kw)
    sharded = verify_level(problem(DI_A, DI_B), pol, P, 13.0, workers=2, **kw)
    assert serial.verified and sharded.verified and sharded.status == serial.status == "target_verified"
    assert (sharded.backend, sharded.workers) == ("process pool", 2) and serial.backend == "serial"


def test_destabilizing_policy_is_refuted_with_every_worker_count():
    cl, V = _broken_loop()
    kw = {**KW, "probes": 0}  # the refutation has to come from the search itself
    serial = search_level(cl, V, LO, HI, **kw)
    assert serial.refuted < 0.02 and serial.status == "converged"
    for k in (2, 3):
        r = sharded_search_level(cl, V, LO, HI, workers=k, **kw)
        assert r.backend == "process pool"
        _agree(r, serial)
        x = np.array(r.counterexamples[0].x)  # a true violation of the decrease, checked directly
        xn = np.array(DI_A) @ x + np.array(DI_B)[:, 0] * np.clip(0.3 * x.sum(), -1, 1)
        assert xn @ xn >= x @ x and np.abs(x).max() >= 0.1


class _Link:
    """A stand-in for the other shards: they refuted ``level`` and bounded ``cells``."""

    def __init__(self, level: float, cells: int = 0):
        self.level, self.cells, self.posted = level, cells, []

    def exchange(self, level: float, cells: int):
        self.posted.append(level)
        return self.level, cells + self.cells


def _shard_search(cl, V):
    S = _Search(cl, V, LO, HI, exempt=0.1, margin=0.0, input_box=None, state_box=(LO, HI))
    key, _ = S.keys(LO[None], HI[None], S.evaluate(LO[None], HI[None]))
    return S, _Frontier.of(LO[None].clone(), HI[None].clone(), key)


def test_a_level_refuted_by_another_shard_stops_this_one():
    cl, V, _ = _lqr_loop()
    opts = dict(target=13.0, rtol=RTOL, time_limit=float("inf"), max_cells=200_000, batch=64, check_inner=True)
    S, fr = _shard_search(cl, V)
    assert _refine(S, fr, t0=0.0, shared=_Link(2.0), **opts) == "target_refuted"  # before any refinement
    assert S.cells == 1 and fr.c_hi == 2.0
    S, fr = _shard_search(cl, V)
    # Without a target the goal falls to 2 (1 - rtol): the search converges there, far short of 13.
    status = _refine(S, fr, t0=0.0, shared=_Link(2.0), **{**opts, "target": None})
    assert status == "converged" and 2.0 * (1 - RTOL) <= fr.bound() < 13.0 and fr.c_hi == 2.0
    S, fr = _shard_search(cl, V)
    assert _refine(S, fr, t0=0.0, shared=_Link(float("inf"), cells=199_990), **opts) == "cell_limit"


def test_shared_array_keeps_the_smallest_level_and_sums_the_cells():
    sh = _Shared(mp.get_context("spawn").Array("d", [float("inf"), 0.0, 0.0]), base=5)
    assert sh.post(0, 3.0, 10) == (3.0, 15)
    assert sh.post(1, 4.0, 7) == (3.0, 22)
    assert sh.post(1, 1.5, 8) == (1.5, 23) == sh.view()


def test_settled_records_give_the_same_worst_decrease_below_every_level():
    g = torch.Generator().manual_seed(0)
    v = [torch.rand(500, generator=g, dtype=F64) * 10, torch.rand(300, generator=g, dtype=F64) * 10]
    d = [-torch.rand(500, generator=g, dtype=F64), -torch.rand(300, generator=g, dtype=F64)]
    rv, rd = _records(v, d)
    sv, sd = torch.cat(v), torch.cat(d)
    assert rv.numel() < 50
    for c in (0.05, 0.5, 2.0, 7.3, 11.0):
        assert float(rd[rv < c].max()) == float(sd[sv < c].max())


class _Unpicklable:
    """A closed loop with a lambda attached (as a user's traced plant may have): pickle refuses it."""

    def __init__(self, cl):
        self.cl, self.note = cl, lambda: "not picklable"

    def step(self, xb):
        return self.cl.step(xb)


def test_a_closed_loop_that_does_not_pickle_runs_serially_with_the_reason():
    cl, V, _ = _lqr_loop()
    serial = search_level(cl, V, LO, HI, **KW)
    with pytest.warns(RuntimeWarning, match="does not pickle"):
        r = sharded_search_level(_Unpicklable(cl), V, LO, HI, workers=2, **KW)
    assert r.backend.startswith("serial (the closed loop does not pickle") and r.workers == 1
    # The serial search went on from the split: the very same result.
    assert (r.bound, r.refuted, r.cells, r.status, r.inner_level) == (serial.bound, serial.refuted, serial.cells,
                                                                     serial.status, serial.inner_level)


def test_bad_worker_options_are_named():
    cl, V, _ = _lqr_loop()
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers: expected an integer >= 1"):
            sharded_search_level(cl, V, LO, HI, workers=bad, **KW)
    with pytest.raises(ValueError, match="ray: expected None, 'auto', 'local' or a cluster address"):
        sharded_search_level(cl, V, LO, HI, ray=2, **KW)


def test_missing_ray_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"pip install 'nldpc\[ray\]'"), ray_session("local", 2):
        pass


def test_local_ray_cluster_gives_the_serial_level():
    import ray

    cl, V, _ = _lqr_loop()
    serial = search_level(cl, V, LO, HI, **KW)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        r = sharded_search_level(cl, V, LO, HI, workers=2, ray="local", **KW)
    assert not ray.is_initialized()  # the cluster it started is shut down
    assert r.backend == "ray" and r.workers == 2
    _agree(r, serial)


def test_certify_cli_with_two_workers(tmp_path, capsys):
    from nldpc.certificates import certify_run
    from nldpc.cli import main

    run_dir = tmp_path / "run"
    nldpc.train_run(nldpc.config_from_dict(tiny_config_dict()), run_dir, progress=False)
    common = ["--m", "200", "--steps", "10", "--no-compare", "--time-limit", "none", "--max-cells", "200000",
              "--ball", "0.1", "--quiet", "--no-falsify"]
    assert main(["--threads", "1", "certify", str(run_dir), "--workers", "2", *common]) == 0
    cert = json.loads((run_dir / "certificate.json").read_text())
    p, learned = cert["parameters"], cert["formal"]["learned"]
    assert p["workers"] == 2 and p["ray"] is None
    assert (p["verifier_backend"], p["verifier_workers"]) == (learned["backend"], learned["workers"])
    assert learned["backend"] in ("process pool", "process pool (ended before the split)")
    serial = certify_run(run_dir, m=200, steps=10, compare=False, time_limit=None, max_cells=200_000, ball=0.1,
                         falsify=False, write=False, statistical=False).region
    assert serial.backend == "serial" and learned["verified"] == serial.verified and learned["status"] == serial.status
    assert learned["level"] == pytest.approx(serial.level, rel=RTOL)
    with pytest.raises(SystemExit):
        main(["certify", str(run_dir), "--workers", "0"])
    capsys.readouterr()
