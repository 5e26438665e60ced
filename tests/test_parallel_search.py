"""The branch and bound with its cells bounded on worker processes (pool and Ray): the serial search, bit for bit.

Every search here runs with ``time_limit=None`` and a cell cap, so no outcome depends on the
machine's speed. The searches bound their cells in chunks of 32 (``_Search.chunk``, 1024 by
default), so that the children of a round of 64 cells go to the workers in shares of whole chunks
(``worker_cpu > 0``), as 8192 children do in the default chunks. The first pool of the session starts the
forkserver (a few seconds).
"""

from __future__ import annotations

import contextlib
import json
import warnings

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.certificates import closed_loop_model, search, verify_level
from nldpc.certificates.networks import QuadraticModel
from nldpc.certificates.parallel_search import _farm, _shares, ray_session, sharded_search_level
from nldpc.certificates.search import _CHUNK, _Search, _tighten_inner, search_level
from test_verifier_soundness import DI_A, DI_B, linear_policy, lqr, problem

F64 = torch.float64
RTOL = 1e-3
LO, HI = torch.full((2,), -10.0, dtype=F64), torch.full((2,), 10.0, dtype=F64)
KW = dict(exempt=0.1, margin=0.0, state_box=(LO, HI), time_limit=None, probes=256, max_cells=200_000, batch=64,
          rtol=RTOL)
pytestmark = pytest.mark.usefixtures("one_thread", "small_chunks")


@pytest.fixture
def small_chunks(monkeypatch):
    monkeypatch.setattr(search, "_CHUNK", 32)  # read by _Search(): the chunks the farm deals out


def _lqr_loop():
    """Clipped LQR on the double integrator with its DARE ``P``: converges in about 1800 cells."""
    K, P = lqr()
    cl = closed_loop_model(problem(DI_A, DI_B).plant, linear_policy(DI_A, DI_B, K))
    return cl, QuadraticModel.from_matrix(torch.as_tensor(P, dtype=F64)), P


def _broken_loop():
    """A destabilizing gain: ``x'x`` fails just outside the ball."""
    cl = closed_loop_model(problem(DI_A, DI_B).plant, linear_policy(DI_A, DI_B, [[0.3, 0.3]]))
    return cl, QuadraticModel.from_matrix(torch.eye(2, dtype=F64))


def _same(r, ref):
    """The serial search's result, bit for bit: levels, cells, status, ball image, counterexamples, open boxes."""
    fields = ("status", "bound", "refuted", "inner_level", "worst_decrease", "cells", "counterexamples", "open_boxes")
    assert {f: getattr(r, f) for f in fields} == {f: getattr(ref, f) for f in fields}
    assert r.counterexamples and r.bound <= r.refuted * (1 + 1e-9)


def test_shares_are_whole_chunks_in_order():
    assert _shares(10, 2) == [(0, 10)]  # one chunk: bounded here
    assert _shares(2 * _CHUNK, 2) == [(0, _CHUNK), (_CHUNK, 2 * _CHUNK)]
    assert _shares(8 * _CHUNK + 5, 2) == [(0, 4 * _CHUNK), (4 * _CHUNK, 8 * _CHUNK + 5)]
    assert _shares(3 * _CHUNK, 5) == [(0, _CHUNK), (_CHUNK, 2 * _CHUNK), (2 * _CHUNK, 3 * _CHUNK)]
    for rows, k in ((7 * _CHUNK + 1, 3), (12 * _CHUNK, 4), (5000, 2)):
        sh = _shares(rows, k)
        assert sh[0][0] == 0 and sh[-1][1] == rows and len(sh) == k
        assert all(b == c and a % _CHUNK == 0 for (a, b), (c, _) in zip(sh, sh[1:], strict=False))


def test_weighted_shares_follow_the_speeds_in_whole_chunks():
    """The farm sizes the shares by each process's measured speed: still whole chunks in order,
    every share at least one chunk, the weights' proportions up to a chunk."""
    assert _shares(16 * _CHUNK, 2, weights=[1.0, 1.0]) == _shares(16 * _CHUNK, 2)
    assert _shares(16 * _CHUNK, 2, weights=[1.0, 3.0]) == [(0, 4 * _CHUNK), (4 * _CHUNK, 16 * _CHUNK)]
    assert _shares(16 * _CHUNK + 7, 2, weights=[3.0, 1.0]) == [(0, 13 * _CHUNK), (13 * _CHUNK, 16 * _CHUNK + 7)]
    assert _shares(4 * _CHUNK, 2, weights=[1e-9, 1.0]) == [(0, _CHUNK), (_CHUNK, 4 * _CHUNK)]  # never empty
    assert _shares(4 * _CHUNK, 2, weights=[1.0, 1e-9]) == [(0, 3 * _CHUNK), (3 * _CHUNK, 4 * _CHUNK)]
    sh = _shares(9 * _CHUNK, 3, weights=[1.0, 1e-9, 1.0])
    assert [b - a for a, b in sh] == [4 * _CHUNK, _CHUNK, 4 * _CHUNK]
    assert _shares(_CHUNK, 2, weights=[1.0, 5.0]) == [(0, _CHUNK)]  # one chunk: bounded here


def _ball_grid(k: int):
    """A search on the clipped LQR loop (chunks of 4 cells) and the ball |x| <= 1 in k x k cells."""
    cl, Vm, _ = _lqr_loop()
    g = torch.linspace(-1.0, 1.0, k + 1, dtype=F64)
    lo = torch.cartesian_prod(g[:-1], g[:-1])
    S = _Search(cl, Vm, LO, HI, exempt=1.0, margin=0.0, input_box=None, state_box=None)
    S.chunk = 4
    return S, lo, lo + 2.0 / k


def test_uneven_shares_give_the_same_bits():
    """Whatever the speeds make of the shares, every chunk is bounded as the serial search bounds it."""
    S, lo, hi = _ball_grid(8)
    cl, Vm = S.cl, S.V
    ref = S.evaluate_many([(lo, hi, False), (lo, lo, True)])
    with _farm(cl, Vm, 2, None, wait=True) as (farm, _, _):
        S.farm = farm
        for speed in ([1.0, 1.0], [1.0, 7.0], [7.0, 1.0]):
            farm.speed = list(speed)
            got = S.evaluate_many([(lo, hi, False), (lo, lo, True)])
            for a, b in zip(ref, got, strict=True):
                assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
        assert farm.batches == 3 and farm.speed != [7.0, 1.0]  # it measured, and the speeds moved


def test_a_worker_still_starting_gets_no_share():
    """Until ``ready(j)`` says so, the farm bounds everything here (same bits), never waits on worker j."""
    from nldpc.certificates.parallel_search import _Farm

    cl, Vm, _ = _lqr_loop()
    lo = torch.rand(40, 2, dtype=F64, generator=torch.Generator().manual_seed(0)) - 0.5
    hi = lo + 0.01
    started = []

    def submit(j, *a):
        raise AssertionError("a share went to a worker that had not started")

    farm = _Farm(cl, Vm, 1, submit, None, ready=lambda j: bool(started))
    got = farm([(lo, hi, False)], chunk=4)[0]
    ref = search.bound_cells(cl, Vm, lo, hi, chunk=4)
    assert farm.batches == 0 and all(torch.equal(got[k], ref[k]) for k in ref)
    started.append(True)
    with pytest.raises(AssertionError, match="had not started"):
        farm([(lo, hi, False)], chunk=4)  # once started, it gets its share


def test_process_pool_gives_the_serial_search_for_any_worker_count():
    cl, V, _ = _lqr_loop()
    serial = search_level(cl, V, LO, HI, **KW)
    assert serial.backend == "serial" and serial.workers == 1 and serial.status == "converged"
    one = sharded_search_level(cl, V, LO, HI, workers=1, **KW)  # one worker: the serial search itself
    assert one.backend == "serial"
    _same(one, serial)
    for k in (2, 3):
        r = sharded_search_level(cl, V, LO, HI, workers=k, wait_for_workers=True, **KW)
        assert r.backend == "process pool" and r.workers == k and r.worker_cpu > 0
        _same(r, serial)
    # Stopped by a cell limit: still the serial search's partial result (no timing in it).
    kw = {**KW, "max_cells": serial.cells // 3}
    part = search_level(cl, V, LO, HI, **kw)
    assert part.status == "cell_limit"
    _same(sharded_search_level(cl, V, LO, HI, workers=2, wait_for_workers=True, **kw), part)


def test_ball_tightening_is_the_same_with_one_and_two_workers():
    """Condition (d): the ball's cells refined with their bounds computed on 2 processes give the
    serial partition and bounds, bit for bit (chunks of 4 cells here: every round goes to the workers)."""
    cl, Vm, _ = _lqr_loop()
    g = torch.linspace(-1.0, 1.0, 9, dtype=F64)  # the ball |x| <= 1 in 8 x 8 cells
    lo = torch.cartesian_prod(g[:-1], g[:-1])
    hi = lo + 0.25
    runs = []
    for workers in (1, 2):
        with _farm(cl, Vm, workers, None, wait=True) if workers > 1 else _no_farm() as (farm, _, _):
            S = _Search(cl, Vm, LO, HI, exempt=1.0, margin=0.0, input_box=None, state_box=None)
            S.farm, S.chunk = farm, 4
            ev = S.evaluate(lo, hi)
            assert float(ev["VF_hi"][ev["V_lo"] < 9.0].max()) > 11.0  # the unrefined image exceeds the level
            out = _tighten_inner(S, ev["V_lo"], ev["VF_hi"], lo, hi, 9.0, deadline=float("inf"), batch=64)
            runs.append((out, S.cells, farm.batches if farm else 0, farm.cpu if farm else 0.0))
    (serial, cells1, _, _), (sharded, cells2, batches, cpu) = runs
    assert cells1 == cells2 > lo.shape[0]  # it refined
    assert batches >= 3 and cpu > 0
    for a, b in zip(serial, sharded, strict=True):
        assert torch.equal(a, b)
    meet = serial[0] < 9.0
    assert float(serial[1][meet].max()) <= 9.0  # tightened until the image fits the level


def test_ball_tightening_partitions_its_cells_and_leaves_the_callers_tensors():
    """The tightening refines in place (parents overwritten by a child, the other appended): the result
    is still a partition of the cells it was given (same total volume, every cell inside one of them,
    bounds no looser than the parent's), and the tensors passed in are not modified."""
    S, lo, hi = _ball_grid(4)
    ev = S.evaluate(lo, hi)
    args = (ev["V_lo"], ev["VF_hi"], lo, hi)
    before = [a.clone() for a in args]
    v, vf, clo, chi = _tighten_inner(S, *args, 9.0, deadline=float("inf"), batch=5)
    assert all(torch.equal(a, b) for a, b in zip(args, before, strict=True))
    assert clo.shape[0] > 2 * lo.shape[0]  # it refined past the buffer first allocated (2 n rows): it grew
    assert torch.isclose((chi - clo).prod(1).sum(), (hi - lo).prod(1).sum(), rtol=1e-12)
    inside = ((clo[:, None, :] >= lo[None]) & (chi[:, None, :] <= hi[None])).all(2)
    assert bool((inside.sum(1) == 1).all())
    parent = inside.float().argmax(1)
    assert bool((v >= ev["V_lo"][parent]).all()) and bool((vf <= ev["VF_hi"][parent]).all())
    assert float(vf[v < 9.0].max()) <= 9.0


@contextlib.contextmanager
def _no_farm():
    yield None, "serial", 1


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
        r = sharded_search_level(cl, V, LO, HI, workers=k, wait_for_workers=True, **kw)
        assert r.backend == "process pool" and r.worker_cpu > 0
        _same(r, serial)
        x = np.array(r.counterexamples[0].x)  # a true violation of the decrease, checked directly
        xn = np.array(DI_A) @ x + np.array(DI_B)[:, 0] * np.clip(0.3 * x.sum(), -1, 1)
        assert xn @ xn >= x @ x and np.abs(x).max() >= 0.1


class _Unpicklable:
    """A closed loop with a lambda attached (as a user's traced plant may have): pickle refuses it."""

    def __init__(self, cl):
        self.cl, self.note = cl, lambda: "not picklable"

    def step(self, xb):
        return self.cl.step(xb)

    def vertex_steps(self, xb, u):
        return self.cl.vertex_steps(xb, u)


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
        r = sharded_search_level(cl, V, LO, HI, workers=2, ray="local", wait_for_workers=True, **KW)
    assert not ray.is_initialized()  # the cluster it started is shut down
    assert r.backend == "ray" and r.workers == 2 and r.worker_cpu > 0
    _same(r, serial)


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


def test_a_traced_plant_from_a_user_file_pickles_and_gives_the_serial_search():
    """The traced step keeps only the graph and the plant's tensors (not the plant module, whose
    ``f`` is a local function of a user file): it goes to the workers, with the serial result."""
    from nldpc.lqr import solve_dare
    from test_nonlinear_closure import _pendulum_loop, pendulum_problem

    plant, pol, A, B = _pendulum_loop()
    cl = closed_loop_model(plant, pol)
    P = torch.as_tensor(solve_dare(A, B, np.eye(2), 0.05 * np.eye(1)), dtype=F64)
    V = QuadraticModel.from_matrix(P)
    lo, hi = pendulum_problem(plant).state_set.lower.double(), pendulum_problem(plant).state_set.upper.double()
    kw = {**KW, "state_box": (lo, hi), "exempt": 0.05, "batch": 256, "target": 2.0, "max_cells": 20_000}
    serial = search_level(cl, V, lo, hi, **kw)
    r = sharded_search_level(cl, V, lo, hi, workers=2, wait_for_workers=True, **kw)
    assert r.backend == "process pool" and r.worker_cpu > 0
    fields = ("status", "bound", "refuted", "inner_level", "worst_decrease", "cells", "open_boxes")
    assert {f: getattr(r, f) for f in fields} == {f: getattr(serial, f) for f in fields}
