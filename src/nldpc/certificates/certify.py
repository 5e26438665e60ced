"""Both certificates for a trained run, and the comparison of the learned ``V`` with quadratic ones.

:func:`certify_run` loads a run folder, computes the statistical certificate and the formally
verified region of attraction, compares the learned ``V`` with ``x' P x`` for the LQR/DARE
``P``, the closed-loop Lyapunov ``P`` of the policy's linearization and the identity (same
verifier, same policy, same ball and margin), and writes ``certificate.json``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..evaluation import check_device
from ..lqr import discrete_lyapunov, solve_dare
from ..nn.lyapunov import QuadraticLyapunov
from ..rollout import closed_loop_jacobian
from ..run.folder import TrainedRun, load, made_from, versions, write_json
from .ball import suggest_ball
from .basin import BasinCertificate
from .bounds import up
from .local_roa import LocalROA, local_roa_candidates
from .networks import QuadraticModel, UnsupportedModelError, lyapunov_model, vertex_upper
from .parallel_search import check_workers, ray_session
from .statistical import StatisticalCertificate, samples_needed, statistical_certificate
from .verify import RegionCertificate, verify_region

__all__ = ["CertificateReport", "certify_run", "comparison_matrices"]


@dataclass(frozen=True)
class CertificateReport:
    """Everything :func:`certify_run` computed; ``to_dict`` is the ``certificate.json`` content.

    ``formal_unavailable`` is the reason the formal part could not run (e.g. a plant the verifier
    does not support), ``None`` when it ran or was not requested; ``certificate.json`` then records
    ``"formal": {"available": false, "reason": ...}`` and the statement says so.

    ``basin_anchor``: with ``basin`` and a learned ``V`` whose set is not verified with its ball
    closed, the first quadratic comparison (LQR / DARE, then the closed-loop Lyapunov ``P``) verified
    with its ball closed, and the basin of its set (``formal.basin_anchor``); ``None`` otherwise.
    :meth:`basin` is the basin of whichever set it was proven for.

    ``local_roa``: for a nonlinear plant, the stand-alone local regions of attraction
    ``{x' P x <= beta}`` (:mod:`~nldpc.certificates.local_roa`), one per ``P`` tried, largest verified
    volume first; recorded under ``formal.local_roa``. They are their own certificates (with the
    ball closed), not levels of the learned ``V``.
    """

    parameters: dict
    statistical: StatisticalCertificate | None
    region: RegionCertificate | None
    comparison: tuple[RegionCertificate, ...]
    formal_unavailable: str | None = None
    local_roa: tuple[LocalROA, ...] = ()
    basin_anchor: RegionCertificate | None = None

    def basin(self) -> tuple[RegionCertificate | None, BasinCertificate | None]:
        """``(the verified set, its verified basin)``: the learned ``V``'s, else the anchor's, else ``(None, None)``."""
        for c in (self.region, self.basin_anchor):
            if c is not None and c.basin is not None and c.basin.verified:
                return c, c.basin
        return None, None

    def table(self) -> list[dict]:
        """One row per ``V``: level, estimated volume fraction, status and time."""
        rows = []
        for c in ((self.region,) if self.region else ()) + self.comparison:
            rows.append({"V": c.lyapunov, "verified": c.verified, "level": c.level,
                         "volume_fraction": c.volume_fraction, "volume_stderr": c.volume_stderr,
                         "status": c.status, "is_lower_bound": c.is_lower_bound,
                         "asymptotically_stable": c.asymptotically_stable,
                         "seconds": c.seconds, "cells": c.cells})
        return rows

    def balls_closed_by_local_roa(self) -> list[str]:
        """Verified sets whose ball was not closed but lies in the best verified local ROA (its box ``>= r``)."""
        best = next((r for r in self.local_roa if r.verified), None)
        if best is None:
            return []
        cands = ((self.region,) if self.region is not None else ()) + self.comparison
        return [c.lyapunov for c in cands if c.verified and not c.asymptotically_stable and 0 < c.ball <= best.box]

    def statement(self) -> str:
        parts = []
        if self.region is not None:
            parts.append(self.region.statement())
            b = self.parameters.get("target_box")
            if b is not None and self.region.verified:
                parts.append(f"Omega contains the box |x_i| <= {b:.6g} (clipped to the state box): V is convex, so "
                             f"its maximum over the box is at a vertex, and every vertex has V <= "
                             f"{self.region.level:.6g} by the verifier's sound bounds.")
            if self.basin_anchor is not None:
                parts.append(f"The learned V's set does not anchor a basin (its ball is not closed or it is not "
                             f"verified); anchored instead on the verified set of {self.basin_anchor.lyapunov}: "
                             + self.basin_anchor.statement())
            best = next((r for r in self.local_roa if r.verified), None)
            if best is not None:
                parts.append(best.statement())
                closes = self.balls_closed_by_local_roa()
                if closes:
                    parts.append(
                        f"S contains the ball |x|_inf <= r of {', '.join(closes)}: every trajectory from those "
                        f"verified sets reaches that ball (V decreases strictly outside it, on a compact set) and "
                        f"from there stays in S, so it converges to the origin too (their ball closed by S).")
            elif self.local_roa:
                parts.append("local ROA: not verified for any P tried (" + "; ".join(
                    f"{r.name}: {r.reason}" for r in self.local_roa) + ")")
        elif self.formal_unavailable is not None:
            parts.append(f"formal certificate: not available: {self.formal_unavailable}")
        if self.statistical is not None:
            parts.append(self.statistical.statement())
        return "\n\n".join(parts)

    def to_dict(self) -> dict:
        return {
            "parameters": self.parameters,
            "statement": self.statement(),
            "statistical": None if self.statistical is None else self.statistical.to_dict(),
            "formal": self._formal_dict(),
        }

    def _formal_dict(self) -> dict | None:
        if self.region is None:
            return None if self.formal_unavailable is None else {
                "available": False, "reason": self.formal_unavailable}
        return {"available": True, "learned": self.region.to_dict(),
                "basin_anchor": None if self.basin_anchor is None else self.basin_anchor.to_dict(),
                "comparison": [c.to_dict() for c in self.comparison],
                "table": self.table(), "local_roa": [r.to_dict() for r in self.local_roa],
                "balls_closed_by_local_roa": self.balls_closed_by_local_roa()}


def comparison_matrices(problem, policy) -> dict[str, np.ndarray]:
    """Quadratic candidates: LQR/DARE ``P``, closed-loop Lyapunov ``P`` (``Q = Q_x``), identity."""
    A, B = problem.plant.linearization()
    Qx, Qu = problem.Q_x.double().numpy(), problem.Q_u.double().numpy()
    out = {}
    with contextlib.suppress(ValueError):
        out["quadratic (LQR / DARE)"] = solve_dare(A, B, Qx, Qu)
    M = closed_loop_jacobian(problem, policy)
    if np.abs(np.linalg.eigvals(M)).max() < 1:
        out["quadratic (closed-loop Lyapunov, Q = Q_x)"] = discrete_lyapunov(M, Qx)
    out["quadratic (identity, x'x)"] = np.eye(problem.nx)
    return out


def _limit(seconds: float | None) -> str:
    return "no time limit" if seconds is None else f"time limit {seconds:g} s"


def box_vertex_level(lyapunov, half_width: float, problem) -> float:
    """A sound upper bound of ``max V`` over the box ``|x_i| <= half_width`` clipped to the state box:
    the verifier's enclosure of ``V`` at the box's ``2^nx`` vertices (``V`` convex: its maximum over
    a box is at a vertex), so ``{V <= c}`` with ``c`` at least this contains the box."""
    n = problem.nx
    if n > 16:
        raise ValueError(f"target_box: the box has 2^{n} vertices (nx = {n}); give target_level instead")
    box = problem.state_set
    lo = torch.maximum(torch.full((n,), -float(half_width), dtype=torch.float64), box.lower.to(torch.float64))
    hi = torch.minimum(torch.full((n,), float(half_width), dtype=torch.float64), box.upper.to(torch.float64))
    return float(up(torch.tensor(vertex_upper(lyapunov_model(lyapunov), lo, hi), dtype=torch.float64)))


def _target(run: TrainedRun, level: float | None, box: float | None) -> float | None:
    for name, v in (("target_level", level), ("target_box", box)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not v > 0):
            raise ValueError(f"{name}: expected a number > 0 or None, got {v!r}")
    if level is not None and box is not None:
        raise ValueError(f"target_level and target_box: give at most one, got {level!r} and {box!r}")
    if box is not None:
        return box_vertex_level(run.lyapunov, float(box), run.problem)
    return None if level is None else float(level)


def certify_run(
    run: TrainedRun | str | Path,
    *,
    m: int = 100_000,
    delta: float = 1e-6,
    steps: int | None = None,
    distribution: str = "box",
    seed: int = 20240617,
    ball: float | str | None = "auto",
    margin: float = 0.0,
    time_limit: float | None = 90.0,
    compare_time_limit: float | None = 30.0,
    max_cells: int = 20_000_000,
    rtol: float = 1e-3,
    statistical: bool = True,
    formal: bool = True,
    compare: bool = True,
    write: bool = True,
    progress=None,
    search_progress=None,
    threads: int | None = 1,
    device: str | None = None,
    falsify: bool | None = None,
    local_roa: bool = True,
    workers: int = 1,
    ray: str | None = None,
    target_level: float | None = None,
    target_box: float | None = None,
    basin: bool | None = None,
    basin_raster: int | None = None,
) -> CertificateReport:
    """Compute both certificates of a run folder and write ``RUN_DIR/certificate.json``.

    Parameters
    ----------
    run : TrainedRun or path
    m, delta : keyword-only
        Samples and confidence parameter of the statistical certificate.
    steps : int, optional, keyword-only
        Rollout length (default: the run's ``evaluation.steps``).
    distribution : {"box", "training", "sublevel"}, keyword-only
        ``"sublevel"`` samples ``{V <= c}`` with the verified ``c`` (needs ``formal``).
    ball, margin, time_limit, rtol : keyword-only
        See :func:`~nldpc.certificates.verify_region`; the quadratic comparisons get
        ``compare_time_limit`` each. ``None``: no wall-clock limit (a result that does not
        depend on the machine's speed).
    max_cells : int, keyword-only
        Cells each verifier search may bound (``max_cells`` of
        :func:`~nldpc.certificates.verify_region`).
    progress : callable, optional, keyword-only
        Called with a status string before each phase (and, without ``search_progress``, with a
        line about every 10 s of each verifier search).
    search_progress : SearchProgress, optional, keyword-only
        Follows each verifier search instead (:class:`nldpc.training.progress.SearchProgress`:
        a live counter of cells and the level proven so far on a terminal).
    threads : int or None, keyword-only
        Torch threads of the formal verification (see :func:`~nldpc.certificates.verify_region`).
    device : str, optional, keyword-only
        Torch device of the statistical certificate's rollouts (e.g. ``"cuda"``). The formal
        verification always runs on the CPU in float64: its outward rounding is reasoned about
        for the CPU's IEEE arithmetic (``nextafter`` after every operation) and is not claimed
        for a GPU's kernels.
    falsify : bool, keyword-only
        Run the falsifier (projected gradient ascent) on the learned ``V`` before its branch and
        bound (``falsify`` of :func:`~nldpc.certificates.verify_region`): a cheap refutation whose
        confirmed counterexamples keep the search off the refuted levels. It never proves anything.
        ``None`` (default): the run config's ``certify.falsify`` (on unless the config turns it off).
    local_roa : bool, keyword-only
        For a nonlinear plant, also compute the stand-alone local region of attraction
        ``{x' P x <= beta}`` from the closed loop's Jacobian enclosure
        (:func:`~nldpc.certificates.local_roa.local_roa_candidates`) for the learned ``V``'s ``P``
        (a quadratic ``V``) and the comparison matrices: a verified region with the ball closed,
        also when the main certificate fails. A few Jacobian enclosures per ``P``, no branch and bound.
    workers, ray : keyword-only
        Worker processes of each branch and bound, and the Ray cluster to run them on (``workers``
        and ``ray`` of :func:`~nldpc.certificates.verify_region`); recorded as ``verifier_backend``
        and ``verifier_workers``.
    target_level, target_box : float, optional, keyword-only
        Prove this level of the learned ``V`` instead of searching for the largest one
        (:func:`~nldpc.certificates.verify_level`), or the level that makes ``{V <= c}`` contain the
        box ``|x_i| <= target_box`` (clipped to the state box; ``c`` a sound upper bound of ``V`` at
        the box's vertices, which bounds it on the box since ``V`` is convex). At most one.
    basin, basin_raster : keyword-only
        Also prove the cells of the state box that the closed loop brings into the learned ``V``'s
        verified set (``basin`` of :func:`~nldpc.certificates.verify_region`): the verified part of
        the region of attraction beyond one sublevel set. When the learned ``V``'s set is not
        verified with its ball closed, the basin is anchored on the first quadratic comparison that
        is (``compare_time_limit`` each; recorded as ``basin_anchor``). ``None`` (default): the run
        config's ``certify.basin`` (off unless the config turns it on).

    When the formal part cannot run (:class:`~nldpc.certificates.UnsupportedModelError`, e.g. a
    nonlinear plant), the statistical part is still computed and written, and the formal part is
    recorded as not available with the reason.
    """
    if device is not None:
        check_device(device, field="device")
    if not isinstance(run, TrainedRun):
        run = load(run)
    samples_needed(0.5, delta)  # validates delta before any work
    if not isinstance(m, int) or m < 1:
        raise ValueError(f"m: expected an integer number of samples >= 1, got {m!r}")
    for field, limit in (("time_limit", time_limit), ("compare_time_limit", compare_time_limit)):
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int | float) or not limit > 0):
            raise ValueError(f"{field}: expected seconds > 0 or None (no wall-clock limit), got {limit!r}")
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        raise ValueError(f"max_cells: expected an integer >= 1, got {max_cells!r}")
    check_workers(workers, ray)
    target = _target(run, target_level, target_box)
    if basin is None:
        basin = bool(run.config.certify.basin)
    if falsify is None:
        falsify = bool(run.config.certify.falsify)
    say = progress or (lambda s: None)

    def tick(sec, proven, refuted, open_cells, cells):
        say(f"  {sec:6.0f} s: proven level {proven:.6g}, refuted above {refuted:.6g}, "
            f"{open_cells} open cells, {cells} cells evaluated")

    def follow(name: str, limit: float | None, **kw):
        """verify_region with the search followed by ``search_progress`` (or ``tick``)."""
        if search_progress is None:
            return verify_region(problem, policy, kw.pop("V"), name=name, time_limit=limit,
                                 max_cells=max_cells, progress=tick if progress else None, workers=workers,
                                 ray=ray, **kw)
        search_progress.start(name, time_limit=limit)
        try:
            return verify_region(problem, policy, kw.pop("V"), name=name, time_limit=limit,
                                 max_cells=max_cells, progress=search_progress, workers=workers, ray=ray, **kw)
        finally:
            search_progress.close()
    problem, policy, V = run.problem, run.policy, run.lyapunov
    steps = int(steps or run.config.evaluation.steps)
    params = {"m": m, "delta": delta, "steps": steps, "distribution": distribution, "seed": seed,
              "ball": ball, "margin": margin, "time_limit": time_limit, "compare_time_limit": compare_time_limit,
              "max_cells": max_cells,
              "rtol": rtol, "ball_norm": "inf", "falsify": bool(falsify),
              "run_dir": str(run.run_dir) if run.run_dir else None,
              "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
              "versions": versions(), "threads": torch.get_num_threads(),
              "device": str(device or "cpu"), "verifier_device": "cpu", "workers": workers, "ray": ray,
              "target_level": target, "target_box": target_box, "basin": bool(basin), "basin_raster": basin_raster}
    region, comp, unavailable = None, [], None
    with ray_session(ray if formal else None, workers):  # one Ray session for all the searches
        if formal:
            what = "largest verified sublevel set" if target is None else f"the level {target:.6g}"
            say(f"formal: {what} of the learned V ({_limit(time_limit)})")
            try:
                region = follow(f"learned {type(V).__name__}", time_limit, V=V, ball=ball, margin=margin, rtol=rtol,
                                seed=seed, threads=threads, falsify=falsify, target=target, basin=basin,
                                basin_raster=basin_raster)
            except UnsupportedModelError as exc:
                unavailable = str(exc)
                say(f"formal: not available: {unavailable}")
        if region is not None:
            params["verifier_threads"] = region.threads
            params["verifier_backend"], params["verifier_workers"] = region.backend, region.workers
            params["ball"] = region.ball
            if compare:
                params["ball_source"] = region.ball_source
                for name, P in comparison_matrices(problem, policy).items():
                    say(f"formal: {name} ({_limit(compare_time_limit)})")
                    comp.append(follow(name, compare_time_limit, V=P, ball=region.ball, margin=margin, rtol=rtol,
                                       seed=seed, close_ball=False, threads=threads))
    anchor = None
    if formal and basin and region is not None and not region.asymptotically_stable:
        with ray_session(ray, workers):
            for name, P in list(comparison_matrices(problem, policy).items())[:2]:
                say(f"formal: basin anchored on {name} ({_limit(compare_time_limit)})")
                cand = follow(name, compare_time_limit, V=P, ball="auto", margin=margin, rtol=rtol, seed=seed,
                              threads=threads, basin=True, basin_raster=basin_raster)
                if cand.asymptotically_stable:
                    anchor = cand
                    break
    rois: tuple[LocalROA, ...] = ()
    if region is not None and local_roa:
        mats = {f"learned {type(V).__name__}": QuadraticModel.from_module(V).P.numpy()} \
            if isinstance(V, QuadraticLyapunov) else {}
        mats.update((k, v) for k, v in comparison_matrices(problem, policy).items() if "identity" not in k)
        say("formal: local region of attraction from the Jacobian enclosure (nonlinear plants)")
        with contextlib.suppress(UnsupportedModelError):  # a linear plant: its main certificate closes the ball
            rois = local_roa_candidates(problem, policy, mats, seed=seed)
    stat = None
    if statistical and params["ball"] == "auto":  # no formal part chose it: the same sampled heuristic
        params["ball"] = suggest_ball(problem, policy, V, seed=seed, margin=margin).ball
    if statistical:
        level = region.level if (region is not None and region.verified) else None
        if distribution == "sublevel" and level is None:
            why = f" (formal certificate not available: {unavailable})" if unavailable else ""
            raise ValueError(f"distribution 'sublevel' needs a verified level: run the formal certificate too{why}")
        say(f"statistical: {m} rollouts of {steps} steps")
        stat = statistical_certificate(problem, policy, V, m=m, delta=delta, steps=steps,
                                       distribution=distribution, level=level, seed=seed,
                                       ball=params["ball"], device=device)
        params["ball"] = stat.ball
    report = CertificateReport(params, stat, region, tuple(comp), unavailable, rois, anchor)
    if write and run.run_dir is not None:
        write_json(Path(run.run_dir) / "certificate.json", {"made_from": made_from(run.info), **report.to_dict()})
    return report
