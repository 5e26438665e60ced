"""The falsifier (projected gradient ascent) and counterexample-guided training of ``V``.

The falsifier must find planted violations, and every state it reports must violate a condition
when re-evaluated here independently (the corpus's own float64 check); on a pair the verifier
proves at a level it must report nothing at that level. Used before the branch and bound it only
refutes: the verdicts stay those of the search.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import shutil
import sys

import numpy as np
import pytest
import torch

import nldpc
from conftest import tiny_config_dict
from nldpc.certificates import verify_level, verify_region
from nldpc.certificates.falsify import falsify
from test_verifier_corpus import _V, CORPUS, MARGIN, P_DARE, Broken, K, _policy, _problem, _violations

FAST = {"restarts": 128, "steps": 20, "time_limit": None}  # the bisection by its run count, not the clock
BUMP = next(c for c in CORPUS if "bump" in c.name)
WRONG_SIGN = next(c for c in CORPUS if "wrong sign" in c.name)
INPUT = next(c for c in CORPUS if c.expect == "input")
BOX = next(c for c in CORPUS if c.expect == "state_box")


def _true(case: Broken, f, ball: float) -> None:
    """Each counterexample violates its condition when re-evaluated independently."""
    assert f.refuted
    for i, kind in enumerate(f.conditions):
        x = f.counterexamples[i:i + 1]
        if kind == "ball_image":
            assert float(x.abs().max()) <= ball
            assert float(_V(case.lyapunov, x)) <= f.level
            continue
        assert bool(_violations(case, x, float(f.values[i]), ball)[0]), (kind, x)


@pytest.mark.parametrize("case", [BUMP, INPUT, BOX], ids=["bump", "input", "state_box"])
def test_planted_violation_at_a_level_is_found_and_true(case, one_thread):
    f = falsify(case.problem, case.policy, case.lyapunov, ball=0.05, level=case.level, margin=MARGIN, **FAST)
    assert case.expect in f.conditions
    assert bool((f.values <= case.level).all())
    _true(case, f, 0.05)


def test_smallest_refuted_level_of_a_destabilizing_policy_is_small_and_true(one_thread):
    f = falsify(WRONG_SIGN.problem, WRONG_SIGN.policy, WRONG_SIGN.lyapunov, ball=0.05, margin=MARGIN, **FAST)
    assert "decrease" in f.conditions
    # The wrong-sign loop is unstable at every scale: the refuted level is far below the box's.
    assert f.refuted_level < 0.1 * float(_V(P_DARE, torch.tensor([[4.0, 0.0]], dtype=torch.float64)))
    _true(WRONG_SIGN, f, 0.05)


def test_a_V_that_increases_somewhere_is_refuted_where_it_increases(one_thread):
    """V = x' P x with P_DARE, and a policy that is the LQR except a push outwards for x_1 > 1."""
    f = falsify(BUMP.problem, BUMP.policy, BUMP.lyapunov, ball=0.05, level=BUMP.level, margin=MARGIN,
                conditions=("decrease",), **FAST)
    assert f.conditions and set(f.conditions) == {"decrease"}
    assert bool((f.counterexamples[:, 0] > 1.0).all())  # only there does it fail
    assert bool((f.violations >= 0).all())


def test_correct_pair_is_never_reported_at_its_verified_level(one_thread):
    pb, pol = _problem(), _policy(K, saturation="clamp")
    c = verify_region(pb, pol, P_DARE, ball=0.05, time_limit=None, volume_samples=0, close_ball=False)
    assert c.verified
    f = falsify(pb, pol, P_DARE, ball=0.05, level=c.level, **FAST)
    assert not f.refuted, f.lines()
    assert f.counterexamples.shape == (0, 2)


def test_falsifier_before_the_search_refutes_but_never_changes_a_proof(one_thread):
    pb, pol = _problem(), _policy(K, saturation="clamp")
    plain = verify_region(pb, pol, P_DARE, ball=0.05, time_limit=None, volume_samples=0, close_ball=False)
    with_f = verify_region(pb, pol, P_DARE, ball=0.05, time_limit=None, volume_samples=0, close_ball=False,
                           falsify=True)
    assert with_f.verified and with_f.falsification is not None
    assert with_f.level <= with_f.falsification.refuted_level  # a refuted level is never claimed
    assert with_f.level == pytest.approx(plain.level, rel=2e-3)
    json.dumps(with_f.to_dict()["falsification"])  # serialisable (certificate.json)
    broken = verify_level(BUMP.problem, BUMP.policy, BUMP.lyapunov, BUMP.level, margin=MARGIN, time_limit=None,
                          close_ball=False, volume_samples=0, falsify=True)
    assert not broken.verified and broken.status == "target_refuted"
    assert broken.falsification.refuted


def test_falsify_arguments_are_checked():
    with pytest.raises(ValueError, match="ball"):
        falsify(BUMP.problem, BUMP.policy, BUMP.lyapunov, ball=0.0)
    with pytest.raises(ValueError, match="conditions"):
        falsify(BUMP.problem, BUMP.policy, BUMP.lyapunov, ball=0.1, conditions=("decay",))
    with pytest.raises(ValueError, match="restarts"):
        falsify(BUMP.problem, BUMP.policy, BUMP.lyapunov, ball=0.1, restarts=0)
    with pytest.raises(ValueError, match=r"time_limit: expected seconds > 0 or None"):
        falsify(BUMP.problem, BUMP.policy, BUMP.lyapunov, ball=0.1, time_limit=0)


# ----------------------------------------------------------------------------- counterexample-guided training

def _cegis_dict(**cegis) -> dict:
    return tiny_config_dict(
        training={"lyapunov_epochs": 5, "lyapunov_lr": 0.01, "lyapunov_steps": 20},
        cegis={"enabled": True, "rounds": 1, "epochs": 5, "restarts": 64, "per_round": 8, "samples": 4,
               "verify_time": math.inf, "time_budget": math.inf, "verify_cells": 20_000, "ball": 0.2, **cegis})


def test_cegis_rounds_run_log_and_keep_the_best_verified_V(tmp_path, one_thread):
    from nldpc.certificates.cegis import cegis_run
    from nldpc.run.experiment import train_run

    # An unreachable target: every round runs. No clock bounds it (verify_cells and the falsifier's
    # step count do), so the same rounds run on any machine.
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=1e6))
    run = train_run(cfg, tmp_path / "run", progress=False)
    shutil.copytree(tmp_path / "run", tmp_path / "twin")
    lines = []
    out = cegis_run(run, say=lines.append)
    t = out.training
    assert t.cegis_status == "rounds"  # round 0 refuted (counterexamples found, V retrained), round 1 the last
    recs = [json.loads(s) for s in (tmp_path / "run" / "cegis_log.jsonl").read_text().splitlines()]
    assert [r["round"] for r in recs] == [0, 1] and recs[0]["counterexamples"] > 0 and recs[0]["states_added"] > 0
    assert t.cegis_rounds == len(recs) - 1 and len(lines) == len(recs)
    for r in recs:
        assert r["phase"] == "cegis" and r["target_level"] == 1e6 and not r["target_met"]
        assert {"level", "counterexamples", "states_added", "seconds", "verify_seconds"} <= set(r)
    best = max(recs, key=lambda r: (r["ball_closed"], r["level"]))
    assert t.cegis_level == pytest.approx(best["level"])
    assert isinstance(t.cegis_states, int) and t.cegis_states == sum(max(r["states_added"], 0) for r in recs)
    again = nldpc.load(tmp_path / "run")  # the saved V is the kept one, and loads
    assert again.training.cegis_status == t.cegis_status
    x = torch.randn(16, 2)
    with torch.no_grad():
        assert torch.equal(again.lyapunov(x), out.lyapunov(x))
    # Bit-identical on a second run from the same trained folder: same rounds, same V.
    twin = cegis_run(tmp_path / "twin")
    recs2 = [json.loads(s) for s in (tmp_path / "twin" / "cegis_log.jsonl").read_text().splitlines()]
    clock = {"seconds", "verify_seconds", "falsify_seconds", "train_seconds"}
    assert [{k: v for k, v in r.items() if k not in clock} for r in recs2] == \
        [{k: v for k, v in r.items() if k not in clock} for r in recs]
    sa, sb = twin.lyapunov.state_dict(), out.lyapunov.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def _linear_lqr_pair():
    """Clipped LQR with every hidden unit off near the origin (the loop is linear there) and its DARE ``V``."""
    pol = nldpc.MLPPolicy(2, 1, 1, layers=1, width=2, saturation="clamp", u_lower=[-1.0], u_upper=[1.0],
                          base_gains=np.asarray(K)[None], zero_at_origin=True)
    with torch.no_grad():
        for p in pol.net.parameters():
            p.zero_()
        pol.net[0].bias.fill_(-1.0)
    return _problem(), pol, nldpc.QuadraticLyapunov(2, P=P_DARE)


def test_cegis_stops_when_the_target_is_proven(tmp_path, one_thread):
    from nldpc.certificates.cegis import cegis

    pb, pol, V = _linear_lqr_pair()
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=1e-3)).cegis
    res = cegis(pb, pol, V, torch.zeros(4, 2), torch.zeros(4, 2), config=cfg)
    assert res.status == "target_proven" and len(res.rounds) == 1 and res.states_added == 0
    assert res.certificate.asymptotically_stable and res.rounds[0].target_met


@pytest.mark.parametrize(("cegis", "match"), [
    ({"rounds": 0}, r"cegis.rounds: expected an integer >= 1, got 0"),
    ({"neighbourhood": 2.0}, r"cegis.neighbourhood: expected a number in \(0, 1\]"),
    ({"target_level": -1.0}, r"cegis.target_level: expected a number >= 0"),
    ({"target_level": 1.0, "target_box": 0.5}, r"give at most one target"),
    ({"verify_time": 0.0}, r"cegis.verify_time: expected a number > 0 or inf \(seconds; inf: no clock\), got 0.0"),
    ({"time_budget": math.nan}, r"cegis.time_budget: expected a number, got NaN"),
    ({"time_budget": -math.inf}, r"cegis.time_budget: expected a number > 0 or inf"),
    ({"verify_cells": 0}, r"cegis.verify_cells: expected an integer >= 1, got 0"),
    ({"enabled": "yes"}, r"cegis.enabled: expected true or false"),
    ({"round": 3}, r"unknown key 'round'; did you mean 'rounds'"),
])
def test_cegis_config_errors_name_the_field(cegis, match):
    with pytest.raises(nldpc.ConfigError, match=match):
        nldpc.config_from_dict(tiny_config_dict(cegis=cegis))


def test_cegis_section_round_trips_through_toml(tmp_path):
    from nldpc.run.config import config_to_toml, load_config

    cfg = nldpc.config_from_dict(_cegis_dict(target_box=0.5))
    p = tmp_path / "c.toml"
    p.write_text(config_to_toml(cfg))
    assert load_config(p).cegis == cfg.cegis


def test_cegis_refute_time_adds_the_verifiers_confirmed_counterexamples(tmp_path, one_thread, monkeypatch):
    """With a falsifier that finds nothing, ``refute_time`` still continues the round with the branch
    and bound's counterexamples below the target (each a real violation), and without it the rounds stop."""
    from nldpc.run.experiment import lyapunov_training_states, train_run

    cegis_mod = sys.modules["nldpc.certificates.cegis"]  # the package exports the function under that name
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=1e6, refute_time=math.inf))
    run = train_run(cfg, tmp_path / "run", progress=False)
    real = cegis_mod.falsify

    def blind(*args, **kwargs):  # the same call, with every counterexample dropped
        f = real(*args, **kwargs)
        return dataclasses.replace(f, counterexamples=f.counterexamples[:0], violations=f.violations[:0],
                                   values=f.values[:0], conditions=(), level=math.inf)

    monkeypatch.setattr(cegis_mod, "falsify", blind)
    tr, dv = lyapunov_training_states(run)
    V0 = copy.deepcopy(run.lyapunov)
    res = cegis_mod.cegis(run.problem, run.policy, run.lyapunov, tr, dv, config=cfg.cegis)
    first = res.rounds[0]
    assert first.verifier_counterexamples > 0 and first.states_added > first.verifier_counterexamples
    # the states it adds: the target-level search's counterexamples, each a real violation of (a) or (c)
    at = verify_region(run.problem, run.policy, V0, target=1e6, ball=0.2, seed=0, volume_samples=0,
                       time_limit=None, max_cells=20_000)
    states = torch.tensor([c.x for c in at.counterexamples if c.level <= 1e6], dtype=torch.float64)
    assert states.shape[0] == first.verifier_counterexamples
    box = run.problem.state_set
    Vd, pol, plant = V0.double(), copy.deepcopy(run.policy).double(), copy.deepcopy(run.problem.plant).double()
    with torch.no_grad():
        v, vn = Vd(states), Vd(plant.step(states, pol.first_action(states)))
    outside = ((states < box.lower.double()) | (states > box.upper.double())).any(1)
    assert torch.all(outside | (vn - v >= 0))
    off = dataclasses.replace(cfg.cegis, refute_time=0.0)
    stopped = cegis_mod.cegis(run.problem, run.policy, copy.deepcopy(V0), tr, dv, config=off)
    assert stopped.status == "no_counterexample" and stopped.rounds[0].verifier_counterexamples == -1


def test_cegis_refute_time_proves_the_target_the_largest_level_search_did_not_reach(monkeypatch, one_thread):
    """The largest-level search is starved (5 cells); the search at the target level proves it, ball closed."""
    cegis_mod = sys.modules["nldpc.certificates.cegis"]
    real = cegis_mod.verify_region

    def starved(*args, **kwargs):
        if kwargs.get("target") is None:
            kwargs["max_cells"] = 5
        return real(*args, **kwargs)

    monkeypatch.setattr(cegis_mod, "verify_region", starved)
    pb, pol, V = _linear_lqr_pair()
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=5.0)).cegis
    assert cegis_mod.cegis(pb, pol, V, torch.zeros(4, 2), torch.zeros(4, 2), config=cfg).status != "target_proven"
    on = dataclasses.replace(cfg, refute_time=math.inf)
    res = cegis_mod.cegis(pb, pol, V, torch.zeros(4, 2), torch.zeros(4, 2), config=on)
    assert res.status == "target_proven" and len(res.rounds) == 1 and res.rounds[0].target_met
    assert res.certificate.asymptotically_stable and res.certificate.level == 5.0


def test_cegis_keeps_the_unrefuted_V_when_no_round_verifies_a_level(tmp_path, one_thread, monkeypatch):
    """No round proves a level (the searches are starved): the tie between the rounds goes to the last
    one's ``V``, which neither the falsifier nor the search refuted, not to the refuted ``V`` of round 0."""
    from nldpc.run.experiment import lyapunov_training_states, train_run

    cegis_mod = sys.modules["nldpc.certificates.cegis"]
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=1e6, rounds=3))
    run = train_run(cfg, tmp_path / "run", progress=False)
    real_verify, real_falsify = cegis_mod.verify_region, cegis_mod.falsify
    calls = []

    def starved(*args, **kwargs):
        return real_verify(*args, **{**kwargs, "max_cells": 1})

    def once(*args, **kwargs):  # the real falsifier in round 0, then one that finds nothing
        f = real_falsify(*args, **kwargs)
        calls.append(f.refuted)
        if len(calls) == 1:
            return f
        return dataclasses.replace(f, counterexamples=f.counterexamples[:0], violations=f.violations[:0],
                                   values=f.values[:0], conditions=(), level=math.inf)

    monkeypatch.setattr(cegis_mod, "verify_region", starved)
    monkeypatch.setattr(cegis_mod, "falsify", once)
    tr, dv = lyapunov_training_states(run)
    V0 = {k: v.clone() for k, v in run.lyapunov.state_dict().items()}
    res = cegis_mod.cegis(run.problem, run.policy, run.lyapunov, tr, dv, config=cfg.cegis)
    assert calls[0] and res.rounds[0].states_added > 0  # round 0's V was refuted and retrained
    assert not any(r.verified for r in res.rounds)
    assert res.status == "no_counterexample" and res.best_round == 1
    now = run.lyapunov.state_dict()
    assert not all(torch.equal(now[k], V0[k]) for k in V0)  # the retrained V, not round 0's


def test_falsifier_is_seeded_by_the_open_cells_of_the_search_at_the_target(monkeypatch, one_thread):
    # On PVTOL (pvtol_certified.toml, this session's machine) the largest-level search proved 51 and the
    # target search at 105.7 ended by its time limit with neither proof nor counterexample; the falsifier,
    # seeded only by the first search's open cells (deep inside the target's level set), found nothing, so
    # the rounds stopped, and `nldpc certify` then refuted the target at V = 103.7. The target search's open
    # cells lie on the target's level set, where the falsifier looks: they seed it too.
    import importlib

    C = importlib.import_module("nldpc.certificates.cegis")  # the module, not the function of that name
    certs, seeds = [], []
    real_verify = C.verify_region

    def verify(*args, **kw):
        c = real_verify(*args, **kw)
        certs.append((kw.get("target"), c))
        return c

    class Seen(Exception):
        pass

    def fals(*args, **kw):  # the seeds of round 0's falsifier are all this test needs
        seeds.append(kw["seeds"])
        raise Seen

    monkeypatch.setattr(C, "verify_region", verify)
    monkeypatch.setattr(C, "falsify", fals)
    pb, pol, V = _linear_lqr_pair()
    # A target far above what 300 cells can prove: both searches stop at their cell limit with open cells.
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=1e3, refute_time=math.inf, verify_cells=300,
                                             rounds=1)).cegis
    with pytest.raises(Seen):
        C.cegis(pb, pol, V, torch.zeros(4, 2), torch.zeros(4, 2), config=cfg)
    at = next(c for t, c in certs if t is not None)
    assert at.open_boxes and seeds and seeds[0] is not None
    lo = torch.tensor([b.lower for b in at.open_boxes], dtype=torch.float64)
    hi = torch.tensor([b.upper for b in at.open_boxes], dtype=torch.float64)
    for centre in 0.5 * (lo + hi):
        assert bool((seeds[0] == centre).all(1).any())
    first = next(c for t, c in certs if t is None)
    assert seeds[0].shape[0] == 4 * (len(first.open_boxes) + len(at.open_boxes))


def test_with_a_target_the_V_nothing_refuted_wins_over_a_refuted_one_with_a_higher_level(monkeypatch):
    # Round 0: proven to 50, refuted below the target; round 1: proven to 40, nothing refutes it. Every
    # earlier V can never reach the target, so the last one is kept (before: round 0's, by its level;
    # on PVTOL `nldpc certify` then refuted the kept V at its target).
    import importlib
    from types import SimpleNamespace

    C = importlib.import_module("nldpc.certificates.cegis")
    levels = iter([50.0, 40.0])

    def verify(*args, target=None, **kw):
        level = next(levels) if target is None else 10.0
        return SimpleNamespace(verified=True, level=level, asymptotically_stable=True, status="time_limit",
                               open_boxes=(), counterexamples=(), ball=0.2, cells=100)

    calls = []

    def fals(problem, policy, lyapunov, **kw):
        calls.append(kw["level"])
        refuted = len(calls) == 1
        x = torch.zeros(1 if refuted else 0, 2, dtype=torch.float64)
        return SimpleNamespace(refuted=refuted, counterexamples=x, values=torch.zeros(x.shape[0]),
                               conditions=("decrease",) * x.shape[0], refuted_level=99.0 if refuted else math.inf)

    def refine(problem, policy, lyapunov, *args, **kw):
        with torch.no_grad():
            lyapunov.L.mul_(2.0)  # round 1's V: L doubled

    monkeypatch.setattr(C, "verify_region", verify)
    monkeypatch.setattr(C, "falsify", fals)
    monkeypatch.setattr(C, "refine_lyapunov", refine)
    pb, pol, _ = _linear_lqr_pair()
    V = nldpc.QuadraticLyapunov(2)
    cfg = nldpc.config_from_dict(_cegis_dict(target_level=100.0, refute_time=math.inf, rounds=3)).cegis
    res = C.cegis(pb, pol, V, torch.zeros(4, 2), torch.zeros(4, 2), config=cfg)
    assert res.status == "no_counterexample" and calls == [100.0, 100.0]
    assert res.best_round == 1 and res.certificate.level == 40.0
    assert torch.equal(V.L.detach(), 2.0 * torch.eye(2))
    # Without a target the level still decides: round 0's V (proven to 50) is kept.
    levels = iter([50.0, 40.0])
    calls.clear()
    V = nldpc.QuadraticLyapunov(2)
    cfg = nldpc.config_from_dict(_cegis_dict(rounds=3)).cegis
    res = C.cegis(pb, pol, V, torch.zeros(4, 2), torch.zeros(4, 2), config=cfg)
    assert res.best_round == 0 and torch.equal(V.L.detach(), torch.eye(2))


def test_cegis_refute_cells_bounds_the_target_search_and_rounds_log_both_searches_cells(monkeypatch, one_thread):
    """``refute_cells`` is the target-level search's cell budget (0: ``verify_cells``), and each round
    records the cells both searches evaluated, so that a clock-bound run's work can be replayed clock-free."""
    cegis_mod = sys.modules["nldpc.certificates.cegis"]
    real = cegis_mod.verify_region
    seen = []

    def recording(*args, **kwargs):
        cert = real(*args, **kwargs)
        seen.append((kwargs.get("target"), kwargs["max_cells"], cert.cells))
        return cert

    monkeypatch.setattr(cegis_mod, "verify_region", recording)
    pb, pol, V = _linear_lqr_pair()
    base = nldpc.config_from_dict(_cegis_dict(target_level=1e6, refute_time=math.inf, verify_cells=300)).cegis
    for refute_cells, expected in ((0, 300), (40, 40)):
        seen.clear()
        cfg = dataclasses.replace(base, refute_cells=refute_cells, rounds=0)  # verify only: V is not retrained
        res = cegis_mod.cegis(pb, pol, copy.deepcopy(V), torch.zeros(4, 2), torch.zeros(4, 2), config=cfg)
        (t0, m0, c0), (t1, m1, c1) = seen[:2]
        assert t0 is None and m0 == 300 and t1 == 1e6 and m1 == expected
        assert (res.rounds[0].verify_cells, res.rounds[0].refute_cells) == (c0, c1) and c1 > 0
    with pytest.raises(nldpc.ConfigError, match=r"cegis\.refute_cells"):
        nldpc.config_from_dict(_cegis_dict(refute_cells=-1))
