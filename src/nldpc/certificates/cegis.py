"""Counterexample-guided training of ``V``: falsify, add the counterexamples, retrain, verify.

After the training phases, :func:`cegis` runs rounds of

1. verify (:func:`~nldpc.certificates.verify_region`, with its time limit) and stop if the target
   level is proven with the ball closed;
2. falsify (:func:`~nldpc.certificates.falsify.falsify`) at the target level (or for the smallest
   refuted level), seeded by the centres and corners of the verifier's open cells (of both
   searches below); with
   ``refute_time > 0`` and a target, step 1 also runs the branch and bound at the target level
   itself: if it proves the target with the ball closed that is the round's certificate, else its
   confirmed counterexamples below the target join the falsifier's;
3. add the counterexamples and states around them to ``V``'s training states (half of the
   neighbours to its dev states, so that model selection sees them too);
4. retrain ``V`` alone on the frozen policy's closed loop (:func:`nldpc.refine_lyapunov`).

The policy is never changed. The ``V`` kept is the best verified one over all rounds (ball closed
first, then the target met, then the level; a tie keeps the earlier round, except that the round
whose ``V`` nothing refuted, the one that stops the loop, wins it; with a target it wins whatever its
level, as long as its ball closes as well and it does not lose a met target, since every earlier
``V`` was refuted below the target), so a round that makes things worse costs only time.
Every claim is the verifier's: the falsifier and the training only choose what to try next.
:func:`cegis_run` does this for a run folder (``[cegis]`` of its config), writing
``cegis_log.jsonl`` and the ``cegis_*`` fields of the training record.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..sets import Box
from ..training.lyapunov_phase import refine_lyapunov
from .falsify import Falsification, falsify
from .networks import box_vertices
from .verify import RegionCertificate, verify_region

__all__ = ["CegisRound", "CegisResult", "cegis", "cegis_run", "box_level"]

F64 = torch.float64


@dataclass(frozen=True)
class CegisRound:
    """One round: the verification of the current ``V`` and, unless the loop stops there, the
    falsification and retraining that follow it (``-1`` / ``nan`` when they did not run)."""

    round: int
    level: float
    verified: bool
    ball_closed: bool
    status: str
    target_level: float | None
    target_met: bool
    counterexamples: int
    refuted_level: float
    states_added: int
    verify_seconds: float
    falsify_seconds: float
    train_seconds: float
    seconds: float
    verifier_counterexamples: int = -1
    verify_cells: int = -1
    refute_cells: int = -1

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():  # JSON has no inf / nan
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


@dataclass(frozen=True)
class CegisResult:
    """Outcome of :func:`cegis`: why it stopped, every round, and the certificate of the ``V`` kept."""

    status: str
    rounds: tuple[CegisRound, ...]
    best_round: int
    certificate: RegionCertificate
    states_added: int
    seconds: float


def box_level(lyapunov, half_width: float, problem) -> float:
    """``max V`` over the box ``|x_i| <= half_width`` (clipped to the state box): for a convex ``V``
    the largest value at its vertices, so ``{V <= box_level}`` contains that box."""
    box = problem.state_set
    n = problem.nx
    lo = torch.full((n,), -float(half_width), dtype=F64)
    hi = -lo
    if isinstance(box, Box):
        lo, hi = torch.maximum(lo, box.lower.to(F64)), torch.minimum(hi, box.upper.to(F64))
    x = box_vertices(lo, hi)
    with torch.no_grad():
        if isinstance(lyapunov, torch.nn.Module):
            v = copy.deepcopy(lyapunov).double()(x)
        else:
            P = torch.as_tensor(np.asarray(lyapunov, dtype=float), dtype=F64)
            v = ((x @ P) * x).sum(-1)
    return float(v.max())


def _open_cell_seeds(*certs: RegionCertificate | None) -> torch.Tensor | None:
    """Centres and three corners of the open cells of every given certificate, ``(4 k, nx)``, or ``None``.

    The search at the target level (``refute_time``) leaves its open cells on the target's level set,
    where the falsifier looks; the largest-level search's lie further in. Both seed it.
    """
    boxes = [b for c in certs if c is not None for b in c.open_boxes]
    if not boxes:
        return None
    lo = torch.tensor([b.lower for b in boxes], dtype=F64)
    hi = torch.tensor([b.upper for b in boxes], dtype=F64)
    return torch.cat([0.5 * (lo + hi), lo, hi, torch.cat([lo[:, :1], hi[:, 1:]], 1)])


def _neighbours(x: torch.Tensor, problem, radius: float, samples: int, gen: torch.Generator) -> torch.Tensor:
    box = problem.state_set
    lo, hi = box.lower.to(F64), box.upper.to(F64)
    hw = 0.5 * (hi - lo)
    if samples == 0 or x.shape[0] == 0:
        return torch.zeros(0, x.shape[1], dtype=F64)
    d = (torch.rand(x.shape[0], samples, x.shape[1], generator=gen, dtype=F64) * 2 - 1) * radius * hw
    return torch.maximum(torch.minimum((x[:, None] + d).reshape(-1, x.shape[1]), hi), lo)


def _score(c: RegionCertificate, target: float | None) -> tuple:
    met = c.verified and target is not None and c.level >= target
    return (c.asymptotically_stable, met, c.level if c.verified else 0.0)


def _met(cert: RegionCertificate, target: float | None) -> bool:
    """The target level is proven with the ball closed."""
    return target is not None and cert.asymptotically_stable and cert.level >= target


def _seconds(limit: float) -> float | None:
    return None if math.isinf(limit) else limit


def cegis(problem, policy, lyapunov, train_states: torch.Tensor, dev_states: torch.Tensor, *, config,
          fit_problem=None, lr: float = 1e-2, steps: int = 50, seed: int = 0, on_round=None,
          say=None) -> CegisResult:
    """Counterexample-guided rounds on ``lyapunov`` (trained in place; see the module docstring).

    Parameters
    ----------
    problem : ControlProblem
        The real problem (verification and falsification use its constraints).
    policy : torch.nn.Module
        Frozen.
    lyapunov : torch.nn.Module
        Retrained in place; on return it holds the best verified ``V`` of all rounds.
    train_states, dev_states : Tensor, shape (m, nx)
        ``V``'s training and dev states so far (counterexamples are added to copies).
    config : CegisConfig, keyword-only
        ``[cegis]`` (:class:`nldpc.run.config.CegisConfig`).
    fit_problem : ControlProblem, optional, keyword-only
        The problem ``V`` is trained on (e.g. with the training margin); default ``problem``.
    lr, steps : keyword-only
        Learning rate and rollout length of the retraining (the ``V``-only phase's).
    seed : int, keyword-only
    on_round : callable, optional, keyword-only
        ``on_round(record)`` with each :class:`CegisRound` as soon as it is complete.
    say : callable, optional, keyword-only
        ``say(text)``: a line per round.

    Returns
    -------
    CegisResult
    """
    t0 = time.perf_counter()
    fit_problem = fit_problem or problem
    gen = torch.Generator().manual_seed(int(seed) + 4242)
    dtype = train_states.dtype
    tr, dv = train_states, dev_states
    best, best_cert, best_round, added, rounds = None, None, 0, 0, []
    status = "rounds"
    for k in range(config.rounds + 1):
        tr0 = time.perf_counter()
        target = (config.target_level if config.target_level > 0 else
                  box_level(lyapunov, config.target_box, problem) if config.target_box > 0 else None)
        left = config.time_budget - (time.perf_counter() - t0)
        limit = min(config.verify_time, left)
        name = f"learned {type(lyapunov).__name__} (CEGIS round {k})"
        cert = verify_region(problem, policy, lyapunov, name=name,
                             time_limit=_seconds(max(1.0, limit)), max_cells=config.verify_cells,
                             seed=seed, volume_samples=0, ball=config.ball if config.ball > 0 else "auto")
        n_add, n_ver, tf, tt, at_cells = -1, -1, math.nan, math.nan, -1
        v_cells = int(cert.cells)  # the largest-level search's work (cells bounded), for a clock-free budget
        ver_states = torch.zeros(0, problem.nx, dtype=F64)
        at = None
        if config.refute_time > 0 and target is not None and not _met(cert, target):
            left = config.time_budget - (time.perf_counter() - t0)
            at = verify_region(problem, policy, lyapunov, name=name, target=target, ball=cert.ball, seed=seed,
                               volume_samples=0, max_cells=config.refute_cells or config.verify_cells,
                               time_limit=_seconds(min(config.refute_time, max(1.0, left))))
            at_cells = int(at.cells)
            if _met(at, target):  # the target level itself proven, ball closed
                cert = at
            else:  # its confirmed counterexamples below the target join the falsifier's
                xs = [c.x for c in at.counterexamples if c.level <= target]
                ver_states = torch.tensor(xs, dtype=F64) if xs else ver_states
                n_ver = int(ver_states.shape[0])
        tv = time.perf_counter() - tr0
        if best is None or _score(cert, target) > _score(best_cert, target):  # a tie keeps the earlier V
            best, best_cert, best_round = copy.deepcopy(lyapunov.state_dict()), cert, k
        met = _met(cert, target)
        fals: Falsification | None = None
        stop = None
        if met:
            stop = "target_proven"
        elif k == config.rounds:
            stop = "rounds"
        elif time.perf_counter() - t0 > config.time_budget:
            stop = "time_budget"
        if stop is None:
            tf0 = time.perf_counter()
            fals = falsify(problem, policy, lyapunov, ball=cert.ball, level=target, restarts=config.restarts,
                           seeds=_open_cell_seeds(cert, at), seed=seed + k, keep=config.per_round,
                           time_limit=None if math.isinf(left) else max(1.0, min(10.0, left / 4)))
            found = [fals.counterexamples[torch.argsort(fals.values)[:config.per_round]]] if fals.refuted else []
            tf = time.perf_counter() - tf0
            cex = torch.cat([*found, ver_states])
            if cex.shape[0] == 0:
                stop = "no_counterexample"
                # a tie goes to this V: nothing refuted it, where every earlier round's V was refuted
                # (with 6-D traced plants a short search often proves no level at all in any round).
                # With a target the level is not compared: every earlier V was refuted below the target
                # (by the falsifier at the target level, or by the search there), so none of them can
                # ever reach it, and this one may (on PVTOL the rounds kept a V proven to 46.6 and
                # refuted at 98.5 < 103.2 over the last round's, proven to 41.8 and not refuted).
                rank = 2 if target is not None else 3  # with a target: ball closed, target met; no level
                if _score(cert, target)[:rank] >= _score(best_cert, target)[:rank]:
                    best, best_cert, best_round = copy.deepcopy(lyapunov.state_dict()), cert, k
            else:
                box = problem.state_set
                cex = torch.maximum(torch.minimum(cex, box.upper.to(F64)), box.lower.to(F64))
                near = _neighbours(cex, problem, config.neighbourhood, config.samples, gen)
                tr = torch.cat([tr, cex.to(dtype), near[0::2].to(dtype)])
                dv = torch.cat([dv, near[1::2].to(dtype)])
                n_add = int(cex.shape[0] + near.shape[0])
                added += n_add
                tt0 = time.perf_counter()
                refine_lyapunov(fit_problem, policy, lyapunov, tr, dv, epochs=config.epochs, lr=lr, steps=steps,
                                progress=False)
                tt = time.perf_counter() - tt0
        rec = CegisRound(round=k, level=cert.level if cert.verified else 0.0, verified=cert.verified,
                         ball_closed=cert.asymptotically_stable, status=cert.status, target_level=target,
                         target_met=bool(met), counterexamples=-1 if fals is None else len(fals.conditions),
                         refuted_level=math.inf if fals is None else fals.refuted_level, states_added=n_add,
                         verify_seconds=tv, falsify_seconds=tf, train_seconds=tt,
                         seconds=time.perf_counter() - tr0, verifier_counterexamples=n_ver,
                         verify_cells=v_cells, refute_cells=at_cells)
        rounds.append(rec)
        if on_round is not None:
            on_round(rec)
        if say is not None:
            found = ("target proven" if met else "not searched (last round)") if fals is None else \
                f"{rec.counterexamples} counterexamples"
            if n_ver >= 0:
                found += f" (+ {n_ver} from the search at the target level)"
            say(f"cegis round {k}: level {rec.level:.6g} ({'ball closed' if rec.ball_closed else 'ball open'}, "
                f"{cert.status}), target {target if target is not None else '-'}; {found}, "
                f"{max(n_add, 0)} states added, {rec.seconds:.1f} s")
        if stop is not None:
            status = stop
            break
    lyapunov.load_state_dict(best)
    return CegisResult(status=status, rounds=tuple(rounds), best_round=best_round, certificate=best_cert,
                       states_added=added, seconds=time.perf_counter() - t0)


_SAVED_BY_SAVE_MODEL = {"format_version", "name", "seed", "nx", "nu", "horizon", "x_min", "x_max", "u_min", "u_max",
                        "versions", "reproducibility", "sha256"}


def cegis_run(run, *, say=None):
    """Run the ``[cegis]`` rounds of a trained run folder and save the ``V`` kept into it.

    Writes ``cegis_log.jsonl`` (a line per round) and the ``cegis_*`` fields of ``model.json``'s
    training record; removes the derived files (metrics, certificate, report), which described
    the previous ``V``.

    Parameters
    ----------
    run : TrainedRun or path
        A complete run with ``cegis.enabled``.
    say : callable, optional, keyword-only
        ``say(text)``: a line per round.

    Returns
    -------
    TrainedRun
        The run as saved.
    """
    from ..run.experiment import CEGIS_LOG, lyapunov_training_states, training_problem
    from ..run.folder import DERIVED, TrainedRun, load, save_model

    if not isinstance(run, TrainedRun):
        run = load(run)
    cfg = run.config
    if not cfg.cegis.enabled:
        raise ValueError("cegis_run: the run's config has cegis.enabled = false")
    if run.training.status != "complete":
        raise ValueError(f"cegis_run: training of the run is {run.training.status!r}, not 'complete'")
    run_dir = Path(run.run_dir)
    tr, dv = lyapunov_training_states(run)
    log_path = run_dir / CEGIS_LOG
    log_path.unlink(missing_ok=True)

    def log(rec: CegisRound) -> None:
        with open(log_path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"phase": "cegis", **rec.to_dict()}) + "\n")

    t = cfg.training
    res = cegis(run.problem, run.policy, run.lyapunov, tr, dv, config=cfg.cegis,
                fit_problem=training_problem(run.problem, cfg.constraints.training_margin), lr=t.lyapunov_lr,
                steps=t.lyapunov_steps, seed=cfg.seed, on_round=log, say=say)
    c = res.certificate
    summary = dict(run.info.get("training") or {})
    summary.update({"cegis_status": res.status, "cegis_rounds": len(res.rounds) - 1,
                    "cegis_level": c.level if c.verified else 0.0, "cegis_target_level": res.rounds[-1].target_level,
                    "cegis_ball_closed": c.asymptotically_stable, "cegis_states": res.states_added,
                    "cegis_seconds": res.seconds, "cegis_best_round": res.best_round})
    for name in DERIVED:  # they describe the V before these rounds
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    extra = {k: v for k, v in run.info.items() if k not in _SAVED_BY_SAVE_MODEL}
    extra["training"] = summary
    run.policy.cpu().eval()
    run.lyapunov.cpu().eval()
    info = save_model(run_dir, cfg, run.problem, run.policy, run.lyapunov, extra=extra)
    return TrainedRun(cfg, run.problem, run.policy, run.lyapunov, run_dir, info)
