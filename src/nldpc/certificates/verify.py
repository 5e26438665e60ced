"""Formally verified region of attraction: the largest sublevel set of ``V`` that is proven safe.

:func:`verify_region` finds the largest level ``c`` for which, with ``Omega_c = {V <= c}``
and ``F`` the closed-loop map, branch and bound with sound bounds proves

(a) ``Omega_c`` lies inside the state box;
(b) the input constraints hold on ``Omega_c`` (by construction of a clamp/tanh saturation
    whose box lies inside the input box, or verified);
(c) ``V(F(x)) - V(x) < -margin`` for every ``x`` in ``Omega_c`` with ``|x|_inf >= r``;
(d) ``V(F(x)) <= c`` for every ``x`` in ``Omega_c`` with ``|x|_inf <= r``.

and, optionally, closes the ball ``B_r`` with the local linearization
(:func:`~nldpc.certificates.local.local_stability`; for a nonlinear plant the Jacobian enclosure
of :func:`~nldpc.certificates.local_nonlinear.nonlinear_local_stability`). Nothing here is sampled except the
volume estimate, which is labelled as such.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..problem import ControlProblem
from ..sets import Box
from ._threads import torch_threads
from .ball import suggest_ball
from .basin import BasinCertificate, basin_cells, check_raster, encode_mask, simulated
from .bounds import up
from .falsify import CONDITIONS as CONDITIONS_ALL
from .falsify import Falsification
from .falsify import falsify as _falsify
from .local import LocalStability, close_with_own_quadratic, local_stability
from .local_nonlinear import nonlinear_close_with_own_quadratic, nonlinear_local_stability
from .networks import (
    ClosedLoopModel,
    QuadraticModel,
    UnsupportedModelError,
    cross_check,
    lyapunov_model,
    probe_states,
    vertex_upper,
)
from .nonlinear import closed_loop_model
from .parallel_search import check_workers, ray_session, sharded_search_level
from .search import Counterexample, OpenBox, search_level

__all__ = ["RegionCertificate", "verify_region", "verify_level", "region_statement"]

F64 = torch.float64


@dataclass(frozen=True)
class RegionCertificate:
    """A verified sublevel set ``Omega_c = {V <= c}`` and everything needed to restate it.

    Attributes
    ----------
    lyapunov : str
        Which ``V`` (e.g. ``"learned ICNN"``, ``"quadratic (DARE)"``).
    level : float
        The level ``c`` of the certificate: the largest proven level, or the requested one
        (:func:`verify_level`); ``0.0`` when nothing could be proven.
    verified : bool
        Conditions (a)-(d) are proven for ``level``. Never true for a requested level the
        search did not reach (time or cell limit). Without a requested level, a search stopped
        by the time or cell limit is still ``verified`` for the level proven so far, which is then
        only a lower bound of the largest verifiable level: see ``is_lower_bound``.
    is_lower_bound : bool
        ``verified`` and ``level`` is only a sound **lower bound** of the largest verifiable level:
        :func:`verify_region` without a target stopped at the time or cell limit before the proven
        and refuted levels met within ``rtol`` (``status`` ``"time_limit"`` or ``"cell_limit"``). The
        conditions hold for ``level``; a higher level may hold too. ``False`` when the search
        converged, for :func:`verify_level` and when nothing is verified.
    proven_level : float
        The largest level proven when the search stopped (``0.0``: none); always sound.
    status : str
        ``"converged"`` (``level`` within ``rtol`` of ``refuted_level``), ``"time_limit"``,
        ``"cell_limit"``, ``"target_verified"`` / ``"target_refuted"`` (:func:`verify_level`), or
        ``"ball_image_failed"`` (condition (d) fails at the proven level).
    refuted_level : float
        Smallest level refuted by a counterexample (``inf``: none found).
    ball, margin : float
        ``r`` (half-width of the exempt box ``|x|_inf <= r``) and the required decrease.
    ball_level : float
        Sound upper bound of ``max V`` over ``B_r``.
    ball_image_level : float
        Sound upper bound of ``sup V(F(x))`` over the cells of ``B_r`` that meet ``Omega_c`` and are
        not proven decreasing; (d) needs ``c >= ball_image_level``.
    inputs : str
        ``"by saturation"`` or ``"verified"``.
    state_lower, state_upper : tuple of float
    volume_fraction : float
        ``vol(Omega_c) / vol(state box)``: exact for a quadratic ``V``, else a Monte Carlo
        **estimate** (not part of the proof); see ``volume_method``.
    volume_stderr : float
    counterexamples : tuple of Counterexample
    open_boxes : tuple of OpenBox
        Cells blocking a higher level when the search stopped.
    local : LocalStability or None
        The closure of the ball, when attempted.
    cells : int
    seconds : float
    plant_rtol : float
        Relative radius of the plant matrices covered by the proof.
    rtol : float
    ball_source : str
        How ``ball`` was chosen (given, the 1 % default, or the sampled ``"auto"`` heuristic).
    volume_method : str
    threads : int
        Torch threads the verification ran with (see ``threads`` of :func:`verify_region`).
    matrix : tuple of tuple of float
        ``P`` of a quadratic candidate given as a matrix (``V = x' P x``; empty otherwise), so that
        the set can be redrawn from the certificate alone.
    probes_checked : int
        States at which the real modules were checked against the verifier's own model
        (:func:`~nldpc.certificates.networks.cross_check`) before the search.
    falsification : Falsification or None
        The falsifier's run before the search (``falsify=True``): sampled, it can only refute; the
        states it reports are re-checked with rigorous enclosures before they bound the search.
    proven_decrease : float
        ``gamma > 0`` with ``V(F(x)) - V(x) <= -gamma`` proven on all of ``Omega`` outside the ball
        (the worst bound over the cells settled as decreasing, and over the cells across the level
        whose part of ``Omega`` the S-procedure settled; at least ``margin``). Next to a tangency,
        where the level is decided, it is close to ``margin``.
    backend, workers : str, int
        How the branch and bound ran (``"serial"``, ``"process pool"``, ``"ray"``; see ``workers``
        and ``ray`` of :func:`verify_region`) and on how many processes (this one included).
    basin : BasinCertificate or None
        The cells of the state box proven to enter ``Omega_c`` (``basin`` of :func:`verify_region`;
        :mod:`~nldpc.certificates.basin`): with them, the verified part of the region of attraction.
    """

    lyapunov: str
    level: float
    verified: bool
    proven_level: float
    status: str
    refuted_level: float
    ball: float
    margin: float
    ball_level: float
    ball_image_level: float
    inputs: str
    state_lower: tuple[float, ...]
    state_upper: tuple[float, ...]
    volume_fraction: float
    volume_stderr: float
    counterexamples: tuple[Counterexample, ...]
    open_boxes: tuple[OpenBox, ...]
    local: LocalStability | None
    cells: int
    seconds: float
    plant_rtol: float
    rtol: float
    ball_source: str = "given"
    proven_decrease: float = 0.0
    volume_method: str = ""
    is_lower_bound: bool = False
    threads: int = 0
    probes_checked: int = 0
    plant_model: str = "linear"
    falsification: Falsification | None = None
    matrix: tuple = ()
    backend: str = "serial"
    workers: int = 1
    basin: BasinCertificate | None = None

    @property
    def ultimate_level(self) -> float:
        """``max(ball_level, ball_image_level)``: that sublevel set is invariant and attracts ``Omega_c``."""
        return max(self.ball_level, self.ball_image_level)

    @property
    def asymptotically_stable(self) -> bool:
        """``Omega_c`` lies in the region of attraction of the origin (ball closed locally)."""
        return self.verified and self.local is not None and self.local.verified

    def statement(self) -> str:
        """What is proven, in plain language."""
        return region_statement(self)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["falsification"] = None if self.falsification is None else self.falsification.to_dict()
        d["basin"] = None if self.basin is None else self.basin.to_dict()
        d["statement"] = self.statement()
        d["ultimate_level"] = self.ultimate_level
        d["asymptotically_stable"] = self.asymptotically_stable
        return d


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def region_statement(c: RegionCertificate) -> str:
    """The plain-language statement of a :class:`RegionCertificate`."""
    box = ", ".join(f"[{_fmt(a)}, {_fmt(b)}]" for a, b in zip(c.state_lower, c.state_upper, strict=True))
    if not c.verified:
        why = {"ball_image_failed": (f"condition (d) needs c >= {_fmt(c.ball_image_level)} (the bound of V(F(x)) "
                                     f"on |x|_inf <= {_fmt(c.ball)}), above every level at which (a)-(c) were "
                                     "proven; a smaller ball helps only if V decreases arbitrarily close to "
                                     "the origin"),
               "target_refuted": f"the level {_fmt(c.level)} is refuted by a counterexample",
               "time_limit": f"the time limit was reached before the level {_fmt(c.level)} was proven",
               "cell_limit": f"the cell limit was reached before the level {_fmt(c.level)} was proven",
               }.get(c.status, "no level above 0 could be proven")
        return (f"NOT VERIFIED ({c.lyapunov}): {why}. Largest level proven so far: {_fmt(c.proven_level)}; "
                f"smallest refuted level {_fmt(c.refuted_level)}; status {c.status}; "
                f"{len(c.open_boxes)} open boxes reported.")
    gam = c.proven_decrease
    steps = f" after at most {math.ceil(c.level / gam):.3g} steps" if gam > 0 else " in finitely many steps"
    dec = f"<= -{_fmt(gam)} < 0" if gam > 0 else "< 0"  # gamma = margin = 0: each cell's bound is strict
    head = "VERIFIED"
    if c.is_lower_bound:
        why = "the time limit" if c.status == "time_limit" else "the cell limit"
        head = (f"VERIFIED (lower bound: the search stopped at {why}; the largest verifiable level may be "
                f"higher than c = {_fmt(c.level)})")
    s = (f"{head} by sound bound propagation (float64, outward rounding; not sampled) for V = {c.lyapunov}: "
         f"with Omega = {{x : V(x) <= {_fmt(c.level)}}}, (a) Omega lies inside the state box {box}; "
         f"(b) the input constraints hold on Omega ({c.inputs}); (c) V(F(x)) - V(x) {dec} for every x "
         f"in Omega with |x|_inf >= r = {_fmt(c.ball)} (r: {c.ball_source.split(' (')[0]}); "
         f"(d) V(F(x)) <= {_fmt(c.ball_image_level)} <= c for every x in Omega with "
         f"|x|_inf <= {_fmt(c.ball)}. Hence every closed-loop trajectory that starts in Omega stays in Omega, "
         f"satisfies the state and input constraints at every step and enters the box |x|_inf <= {_fmt(c.ball)}"
         f"{steps}")
    if c.ultimate_level <= c.level:
        s += f"; from then on it stays in {{V <= {_fmt(c.ultimate_level)}}}, which contains that box."
    else:
        s += "."
    if c.local is not None and c.local.verified:
        if c.local.kind == "jacobian":
            near = (f"F(0) = 0 is proven exactly, and on |x|_inf <= {_fmt(c.local.rho)} the closed loop is "
                    f"continuously differentiable with every Jacobian in an interval matrix enclosure (centre of "
                    f"spectral radius {_fmt(c.local.spectral_radius)}) all of whose members M satisfy "
                    f"M' P M - P <= -{_fmt(c.local.mu)} I, so F(x) = M x there (mean-value theorem)")
        elif c.local.kind == "own_jacobian":
            near = (f"F(0) = 0 is proven exactly, and on |x|_inf <= {_fmt(c.local.rho)} every directional "
                    f"derivative of the closed loop is M d for some M of an interval matrix enclosure (centre of "
                    f"spectral radius {_fmt(c.local.spectral_radius)}), so F(x) = M x there with M in it (mean "
                    f"value along [0, x])")
        else:
            near = (f"on |x|_inf <= {_fmt(c.local.rho)} the closed loop is exactly linear with a Schur "
                    f"matrix (spectral radius {_fmt(c.local.spectral_radius)})")
        if c.local.kind in ("own", "own_jacobian"):
            s += (f" Closing the ball with V itself: {near}; V's own P satisfies M' P M - P <= "
                  f"-{_fmt(c.local.mu)} I for every matrix M of that enclosure, and V(F(x)) < V(x) is proven by "
                  f"branch and bound on the rest of the ball |x|_inf <= {_fmt(c.ball)} (if any); so V strictly "
                  "decreases on Omega minus the origin.")
        else:
            s += (f" Closing the ball: {near}, and S = {{x' P x <= {_fmt(c.local.beta)}}},"
                  f" which contains the ball |x|_inf <= {_fmt(c.ball)}, is forward invariant with x' P x strictly"
                  f" decreasing on S minus the origin.")
        s += (" Therefore every trajectory from Omega converges to the origin, which is locally exponentially "
              "stable: Omega lies in its region of attraction.")
    elif c.local is not None:
        s += f" The ball was not closed ({c.local.reason}): convergence to the origin itself is not claimed."
    if c.plant_model == "linear":
        plant = f"every plant (A, B) within a relative {_fmt(c.plant_rtol)} of the stored matrices"
    else:
        plant = (f"the plant's {c.plant_model.removeprefix('traced ')} as traced by torch.fx, its constants as "
                 "stored and its operations in exact arithmetic")
    s += (f" The proof concerns the exact real-arithmetic closed loop with the stored weights and {plant}; "
          f"rounding in a deployed float32 evaluation is not covered. Search status: {c.status} "
          f"(refuted above {_fmt(c.refuted_level)}).")
    if c.basin is not None:
        s += " " + c.basin.statement()
    return s


def _as_model(P_or_module):
    if isinstance(P_or_module, np.ndarray | list | tuple) or (
            isinstance(P_or_module, torch.Tensor) and P_or_module.ndim == 2):
        P = torch.as_tensor(np.asarray(P_or_module, dtype=float), dtype=F64)
        return QuadraticModel.from_matrix(P), (lambda x: ((x @ P) * x).sum(-1))
    mod = copy.deepcopy(P_or_module).double().eval()
    return lyapunov_model(P_or_module), (lambda x: mod(x))


def _boxes(problem: ControlProblem):
    if not isinstance(problem.state_set, Box) or not isinstance(problem.input_set, Box):
        raise UnsupportedModelError("the verifier needs box state and input constraints")
    xlo, xhi = problem.state_set.lower.to(F64), problem.state_set.upper.to(F64)
    if not bool(torch.isfinite(xlo).all() and torch.isfinite(xhi).all()):
        raise UnsupportedModelError("the verifier needs a finite state box (it searches inside it)")
    return xlo, xhi, problem.input_set.lower.to(F64), problem.input_set.upper.to(F64)


def _input_mode(cl: ClosedLoopModel, ulo: torch.Tensor, uhi: torch.Tensor):
    box = cl.policy.sat_box
    if box is not None and bool((box[0] >= ulo).all() and (box[1] <= uhi).all()):
        return None, "by construction of the policy's saturation"
    return (ulo, uhi), "verified"


def _models(problem, policy, lyapunov, plant_rtol, seed):
    """The verifier's models, built by the structure checks and then cross-checked against the
    real modules at probe states (:func:`~nldpc.certificates.networks.cross_check`)."""
    xlo, xhi, ulo, uhi = _boxes(problem)
    cl = closed_loop_model(problem.plant, policy, plant_rtol=plant_rtol)
    Vm, Vfun = _as_model(lyapunov)
    V_module = lyapunov if isinstance(lyapunov, torch.nn.Module) else None
    n = cross_check(cl, Vm, plant=problem.plant, policy=policy, lyapunov=V_module,
                    states=probe_states(xlo, xhi, seed=seed))
    return xlo, xhi, ulo, uhi, cl, Vm, Vfun, n


def _setup(problem, policy, lyapunov, ball, plant_rtol, seed, margin):
    xlo, xhi, ulo, uhi, cl, Vm, Vfun, probes = _models(problem, policy, lyapunov, plant_rtol, seed)
    if isinstance(ball, tuple):  # one candidate of the "auto" choice: (r, how it was chosen)
        r, source = ball
    elif ball == "auto":
        choice = suggest_ball(problem, policy, lyapunov, seed=seed, margin=margin)
        r = choice.ball
        est = ", ".join(f"r = {c:.4g}: {e:.4g}" for c, e in zip(choice.candidates, choice.estimates, strict=True))
        source = f"auto (sampled heuristic, {choice.samples} states; estimated largest levels {est})"
    elif ball is None:
        r, source = 0.01 * float((0.5 * (xhi - xlo)).min()), "default: 1 % of the smallest state half-width"
    elif isinstance(ball, int | float) and not isinstance(ball, bool):
        r, source = float(ball), "given"
    else:
        raise ValueError(f"ball: expected a number, 'auto' or None, got {ball!r}")
    if not r > 0 or not bool((-r > xlo).all() and (r < xhi).all()):
        raise ValueError(f"ball: expected 0 < r inside the state box, got {ball!r}")
    if not isinstance(cl, ClosedLoopModel):  # traced plant: its constants as stored
        rt = 0.0
    else:
        rt = plant_rtol if plant_rtol is not None else float(torch.finfo(problem.plant.A.dtype).eps)
    return xlo, xhi, ulo, uhi, cl, Vm, Vfun, r, rt, source, probes


def _ball_level(Vm, r: float, n: int) -> float:
    return vertex_upper(Vm, torch.full((n,), -r, dtype=F64), torch.full((n,), r, dtype=F64))


def _direct_check(cex: Counterexample, problem, policy, Vfun) -> Counterexample:
    pol = copy.deepcopy(policy).double().eval()
    plant = copy.deepcopy(problem.plant).double()
    x = torch.tensor([cex.x], dtype=F64)
    with torch.no_grad():
        u = pol.first_action(x)
        xn = plant.step(x, u)
        v, vn = float(Vfun(x)[0]), float(Vfun(xn)[0])
    msg = (f"{cex.message}; direct float64 evaluation: V(x) = {v:.9g}, V(F(x)) = {vn:.9g}, "
           f"V(F(x)) - V(x) = {vn - v:.3g}, u = {u[0].tolist()}")
    return Counterexample(cex.x, cex.kind, cex.level, cex.value, msg)


def _volume(Vm, Vfun, level: float, xlo, xhi, samples: int, seed: int) -> tuple[float, float, str]:
    """``vol({V <= level}) / vol(box)``: exact for a quadratic ``V`` (the set is inside the box when
    verified), else a Monte Carlo estimate with its standard error."""
    if not level > 0:
        return 0.0, 0.0, "none"
    if isinstance(Vm, QuadraticModel):
        n = Vm.nx
        logv = (n / 2) * math.log(math.pi) - math.lgamma(n / 2 + 1) + (n / 2) * math.log(level) \
            - 0.5 * float(torch.log(Vm.lam).sum()) - float(torch.log(xhi - xlo).sum())
        return math.exp(logv), 0.0, "exact (ellipsoid volume)"
    if samples <= 0:
        return 0.0, 0.0, "none"
    p, err = _mc_share(lambda x: Vfun(x) <= level, xlo, xhi, samples, seed + 7)
    return p, err, f"Monte Carlo estimate ({samples} uniform samples)"


def _mc_share(member, xlo, xhi, samples: int, seed: int) -> tuple[float, float]:
    """Share of the box ``[xlo, xhi]`` where ``member(x)`` (a bool tensor of shape ``(m,)``) holds, and its
    standard error: ``samples`` uniform samples in chunks of 65536 (its own generator, ``seed``)."""
    g = torch.Generator().manual_seed(seed)
    hits = done = 0
    while done < samples:
        m = min(65536, samples - done)
        x = xlo + (xhi - xlo) * torch.rand(m, xlo.numel(), generator=g, dtype=F64)
        with torch.no_grad():
            hits += int(member(x).sum())
        done += m
    p = hits / samples
    return p, math.sqrt(max(p * (1 - p), 1e-300) / samples)


def verify_region(
    problem: ControlProblem,
    policy: torch.nn.Module,
    lyapunov,
    *,
    name: str = "learned",
    ball: float | str | None = "auto",
    margin: float = 0.0,
    time_limit: float | None = 60.0,
    max_cells: int = 20_000_000,
    rtol: float = 1e-3,
    close_ball: bool = True,
    volume_samples: int = 200_000,
    plant_rtol: float | None = None,
    seed: int = 0,
    target: float | None = None,
    probes: int = 4096,
    progress=None,
    threads: int | None = 1,
    falsify: bool = False,
    falsify_seeds: torch.Tensor | None = None,
    workers: int = 1,
    ray: str | None = None,
    basin: bool = False,
    basin_raster: int | None = None,
    basin_horizon: int = 8,
) -> RegionCertificate:
    """Largest verified sublevel set of ``V`` for the closed loop of ``problem`` and ``policy``.

    Parameters
    ----------
    problem : ControlProblem
        Linear plant, box state and input constraints.
    policy : MLPPolicy
    lyapunov : ICNNLyapunov, QuadraticLyapunov or array_like of shape (nx, nx)
        The candidate ``V`` (a matrix ``P`` means ``V(x) = x' P x``).
    name : str, keyword-only
        Label of ``V`` in the result.
    ball : float, "auto" or None, keyword-only
        Half-width ``r`` of the exempt box ``|x|_inf <= r``. ``"auto"`` (default) picks it with
        the sampled heuristic :func:`~nldpc.certificates.ball.suggest_ball`; ``None`` means 1 % of
        the smallest half-width of the state box. The proof holds for the ``r`` reported.
    margin : float, keyword-only
        Required decrease ``V(F(x)) - V(x) < -margin`` outside the ball (default 0: strict
        decrease; the uniform decrease actually proven is reported as ``proven_decrease``).
    time_limit : float or None, keyword-only
        Seconds for the main search (the ball closure has its own 30 s); when reached, ``status``
        is ``"time_limit"``. ``None``: no wall-clock limit anywhere (search, ball tightening, ball
        closure, falsifier), only ``max_cells``: the result then does not depend on the machine's
        speed.
    max_cells : int, keyword-only
        Cells the main search may bound (``status = "cell_limit"`` when reached); the tightening of
        the ball's image and the ball closure's search may each bound as many again.
    rtol : float, keyword-only
        Stop when the proven level is within ``rtol`` of a refuted one.
    close_ball : bool, keyword-only
        Attempt the local-linearization closure of the ball.
    volume_samples : int, keyword-only
        Uniform samples for the volume **estimate**.
    plant_rtol : float, optional, keyword-only
        Relative radius of the plant matrices (default: one ulp of their stored dtype).
    target : float, optional, keyword-only
        Prove (or refute) this level only (see :func:`verify_level`).
    probes : int, keyword-only
        Random states checked first for counterexamples (they only speed the search up).
    progress : callable, optional, keyword-only
        ``progress(seconds, proven_level, refuted_level, open_cells, cells)`` about every 10 s.
    threads : int or None, keyword-only
        Torch threads to run with (default 1: the verifier's small products gain nothing from
        more, and on a loaded machine several threads oversubscribe the cores); the previous
        count is restored afterwards. ``None`` leaves the count as it is. Recorded in the result.
    falsify : bool, keyword-only
        Run the falsifier (:func:`~nldpc.certificates.falsify.falsify`, projected gradient ascent)
        before the branch and bound: for ``target`` at that level, else for the smallest refuted
        level. The states it finds are re-checked with rigorous enclosures; those confirmed refute
        their levels before the search starts, so that no refuted level is searched. It never proves
        anything: the verdict is the branch and bound's. Recorded as ``falsification``.
    falsify_seeds : Tensor, shape (m, nx), optional, keyword-only
        Extra starting states of the falsifier (e.g. centres of open cells of an earlier search).
    workers : int, keyword-only
        Processes that bound the branch and bound's cells, this one included (default 1: this
        process; see :mod:`~nldpc.certificates.parallel_search`). The search's result is the
        same, bit for bit, whatever the number; each worker runs one torch thread.
    ray : str, optional, keyword-only
        The workers as Ray actors: ``"auto"``, ``"local"`` (a new local cluster with ``workers``
        CPUs) or a cluster address (needs ``pip install 'nldpc[ray]'``).
    basin : bool, keyword-only
        When ``Omega_c`` is verified with its ball closed, also prove the cells of the state box
        that the closed loop brings into it (:mod:`~nldpc.certificates.basin`; its own time limit,
        the larger of ``time_limit`` and 60 s, and its own ``max_cells``), recorded as ``basin``.
        Off by default.
    basin_raster : int, optional, keyword-only
        Cells per dimension of the basin's finest grid (default: at most ``2^20`` cells in all).
    basin_horizon : int, keyword-only
        Closed-loop steps composed per basin cell (default 8; ``horizon`` of
        :func:`~nldpc.certificates.basin.basin_cells`).

    Before the search, the verifier's models are cross-checked against the real modules at a
    few dozen probe states (:func:`~nldpc.certificates.networks.cross_check`): a module the
    verifier does not model exactly is refused, never approximated.

    Returns
    -------
    RegionCertificate

    Raises
    ------
    UnsupportedModelError
        When the plant, policy or ``V`` lack the structure the verifier needs.
    """
    if not margin >= 0:
        raise ValueError(f"margin: expected a number >= 0, got {margin!r}")
    if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, int | float)
                                   or not time_limit > 0):
        raise ValueError(f"time_limit: expected seconds > 0 or None (no wall-clock limit), got {time_limit!r}")
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        raise ValueError(f"max_cells: expected an integer >= 1, got {max_cells!r}")
    check_workers(workers, ray)
    if basin:
        check_raster(problem.nx, basin_raster)
        if isinstance(basin_horizon, bool) or not isinstance(basin_horizon, int) or not 1 <= basin_horizon <= 64:
            raise ValueError(f"basin_horizon: expected an integer from 1 to 64, got {basin_horizon!r}")
    with torch_threads(threads), ray_session(ray, workers):  # one session for all its searches
        return _verify_region(problem, policy, lyapunov, name=name, ball=ball, margin=margin,
                              time_limit=time_limit, max_cells=max_cells, rtol=rtol, close_ball=close_ball,
                              volume_samples=volume_samples, plant_rtol=plant_rtol, seed=seed, target=target,
                              probes=probes, progress=progress, falsify=falsify, falsify_seeds=falsify_seeds,
                              workers=workers, ray=ray, basin=basin, basin_raster=basin_raster,
                              basin_horizon=basin_horizon)


def _verify_region(problem, policy, lyapunov, *, name, ball, margin, time_limit, max_cells, rtol, close_ball,
                   volume_samples,
                   plant_rtol, seed, target, probes, progress, falsify=False, falsify_seeds=None, workers=1, ray=None,
                   basin=False, basin_raster=None, basin_horizon=8) -> RegionCertificate:
    t0 = time.perf_counter()
    if isinstance(ball, str) and ball == "auto" and target is None:
        return _verify_auto(problem, policy, lyapunov, t0=t0, name=name, margin=margin, time_limit=time_limit,
                            max_cells=max_cells,
                            rtol=rtol, close_ball=close_ball, volume_samples=volume_samples,
                            plant_rtol=plant_rtol, seed=seed, probes=probes, progress=progress,
                            falsify=falsify, falsify_seeds=falsify_seeds, workers=workers, ray=ray, basin=basin,
                            basin_raster=basin_raster, basin_horizon=basin_horizon)
    xlo, xhi, ulo, uhi, cl, Vm, Vfun, r, rt, source, n_probes = _setup(problem, policy, lyapunov, ball, plant_rtol,
                                                                        seed, margin)
    in_box, in_mode = _input_mode(cl, ulo, uhi)
    fals, candidates = None, None
    if falsify:
        fals = _falsify(problem, policy, lyapunov, ball=r, level=target, margin=margin, seed=seed,
                        seeds=falsify_seeds,
                        time_limit=None if time_limit is None else min(10.0, 0.25 * time_limit),
                        conditions=("state_box", "decrease", "ball_image") if in_box is None else CONDITIONS_ALL)
        candidates = fals.states()
    search = search_level if workers == 1 and ray is None else functools.partial(sharded_search_level,
                                                                                   workers=workers, ray=ray)
    res = search(cl, Vm, xlo, xhi, exempt=r, margin=margin, input_box=in_box, state_box=(xlo, xhi),
                 target=target, rtol=rtol, time_limit=time_limit, max_cells=max_cells, seed=seed, probes=probes,
                 progress=progress, candidates=candidates)
    proven = float(torch.nextafter(torch.tensor(res.bound, dtype=F64), torch.tensor(0.0, dtype=F64)))
    proven = min(proven, res.refuted)
    status = res.status
    ball_img = res.inner_level
    if not (proven > 0 and math.isfinite(proven)):
        proven = 0.0
    elif ball_img > proven:
        proven, status = 0.0, "ball_image_failed"
    if target is None:
        level, verified = proven, proven > 0
    else:
        level = float(target)
        verified = status == "target_verified" and proven >= level and ball_img <= level
    local = None
    if close_ball and verified:
        limit = {"time_limit": None} if time_limit is None else {}
        linear = isinstance(cl, ClosedLoopModel)
        if isinstance(Vm, QuadraticModel):  # V's own P on the ball first (modules local, local_nonlinear)
            own = close_with_own_quadratic if linear else nonlinear_close_with_own_quadratic
            local = own(cl, Vm, ball=r, seed=seed, max_cells=max_cells, **limit)
        if local is None or not local.verified:
            other = (local_stability if linear else nonlinear_local_stability)(cl, ball=r, seed=seed,
                                                                               max_cells=max_cells, **limit)
            if local is not None and not other.verified:
                other = dataclasses.replace(other, reason=f"{other.reason}; {local.reason}")
            local = other
    vol, err, vol_method = _volume(Vm, Vfun, level if verified else proven, xlo, xhi, volume_samples, seed)
    basin_cert = None
    if basin:
        stable = verified and local is not None and local.verified
        basin_cert = _basin(problem, policy, lyapunov, cl, Vm, Vfun, level, xlo, xhi, in_box, stable=stable,
                            raster=basin_raster, horizon=basin_horizon,
                            time_limit=None if time_limit is None else max(float(time_limit), 60.0),
                            max_cells=max_cells, samples=volume_samples, seed=seed)
    seen, unique = set(), []
    for c in res.counterexamples:
        if (c.x, c.kind) not in seen:
            seen.add((c.x, c.kind))
            unique.append(c)
    cexs = tuple(_direct_check(c, problem, policy, Vfun) for c in unique[:5])
    gam = max(float(margin), -res.worst_decrease) if math.isfinite(res.worst_decrease) else float(margin)
    return RegionCertificate(
        lyapunov=name, level=level if verified or target is not None else 0.0, verified=verified,
        proven_level=proven, status=status, refuted_level=res.refuted, ball=r,
        margin=float(margin), ball_level=_ball_level(Vm, r, problem.nx), ball_image_level=ball_img, inputs=in_mode,
        state_lower=tuple(xlo.tolist()), state_upper=tuple(xhi.tolist()), volume_fraction=vol, volume_stderr=err,
        counterexamples=cexs, open_boxes=res.open_boxes, local=local, cells=res.cells,
        seconds=time.perf_counter() - t0, plant_rtol=float(up(torch.tensor(rt))), rtol=float(rtol), ball_source=source,
        volume_method=vol_method, proven_decrease=gam,
        is_lower_bound=bool(verified and target is None and status in ("time_limit", "cell_limit")),
        threads=torch.get_num_threads(), probes_checked=n_probes,
        plant_model="linear" if isinstance(cl, ClosedLoopModel) else f"traced {cl.traced.plant_name}.step",
        falsification=fals, matrix=_matrix_of(lyapunov), backend=res.backend, workers=res.workers, basin=basin_cert)


def _basin(problem, policy, lyapunov, cl, Vm, Vfun, level, xlo, xhi, in_box, *, stable, raster, horizon,
           time_limit, max_cells, samples, seed) -> BasinCertificate:
    """The basin of a verified ``Omega_c`` over the state box (:mod:`~nldpc.certificates.basin`)."""
    box = (tuple(xlo.tolist()), tuple(xhi.tolist()))
    if not stable:
        return BasinCertificate(False, float(level), *box,
                                reason="Omega is not verified with its ball closed, so entering it proves nothing")
    sim = simulated(problem, policy, lyapunov, level, steps=max(200, 100 * problem.nx))
    r = basin_cells(cl, Vm, float(level), xlo, xhi, input_box=in_box, state_box=(xlo, xhi), horizon=horizon,
                    raster=raster, time_limit=time_limit, max_cells=max_cells,
                    chunk=1024 * getattr(cl, "chunk_scale", 4), simulate=sim)
    cert = BasinCertificate(True, float(level), *box, raster=(r["raster"],) * problem.nx, coarse=r["coarse"],
                            proven_cells=r["proven"], bounded_cells=r["bounded"], steps=r["steps"], horizon=horizon,
                            cell_fraction=r["cell_fraction"], seconds=r["seconds"], stop=r["stop"],
                            mask=encode_mask(r["mask"]))
    if samples <= 0:
        return cert
    vol, err = _mc_share(lambda x: (Vfun(x) <= level) | torch.as_tensor(cert.in_cells(x.numpy())), xlo, xhi,
                         samples, seed + 11)
    return dataclasses.replace(cert, volume_fraction=vol, volume_stderr=err)


def _matrix_of(lyapunov) -> tuple:
    if isinstance(lyapunov, torch.nn.Module):
        return ()
    return tuple(map(tuple, np.asarray(lyapunov, dtype=float).tolist()))


def _verify_auto(problem, policy, lyapunov, *, t0: float, time_limit: float | None, seed: int, margin: float,
                 **kwargs) -> RegionCertificate:
    """``ball = "auto"``: the sampled choice first; if its ball image fails, neighbouring candidates.

    A ball whose image ``V(F(B_r))`` exceeds every proven level needs a larger ``r`` when ``V``
    fails just outside the ball (refuted at a level the ball reaches), else a smaller one.
    Each attempt is a complete proof for its own ``r``; the first one whose ball image does
    not fail is returned (later attempts get the time left), else the first attempt.
    """
    _models(problem, policy, lyapunov, kwargs.get("plant_rtol"), seed)  # the checks of _setup, before any sampling
    choice = suggest_ball(problem, policy, lyapunov, seed=seed, margin=margin)
    est = ", ".join(f"r = {c:.4g}: {e:.4g}" for c, e in zip(choice.candidates, choice.estimates, strict=True))
    source = f"auto (sampled heuristic, {choice.samples} states; estimated largest levels {est})"
    cands = list(choice.candidates)
    i, tried, cert, failed, first = cands.index(choice.ball), set(), None, [], None
    while 0 <= i < len(cands) and i not in tried:
        left = None if time_limit is None else time_limit - (time.perf_counter() - t0)
        if cert is not None and left is not None and left < 1.0:
            break
        tried.add(i)
        note = source if not failed else f"{source}; ball image failed for r = {', '.join(failed)}"
        cert = _verify_region(problem, policy, lyapunov, ball=(cands[i], note), margin=margin,
                              time_limit=None if left is None else max(left, 1.0), seed=seed, target=None,
                              **kwargs)
        if cert.status != "ball_image_failed":
            break
        first = first or cert
        failed.append(f"{cands[i]:.4g}")
        # V fails at levels the ball itself reaches (just outside it): grow r; else the level
        # is limited away from the ball, below the ball's image: shrink r.
        i = i + 1 if cert.refuted_level <= cert.ball_level else i - 1
    if cert.status == "ball_image_failed":  # no candidate helped: report the sampled choice
        cert = dataclasses.replace(first, ball_source=f"{source}; ball image failed for r = {', '.join(failed)}")
    return dataclasses.replace(cert, seconds=time.perf_counter() - t0)


def verify_level(problem: ControlProblem, policy: torch.nn.Module, lyapunov, level: float, **kwargs
                 ) -> RegionCertificate:
    """Prove or refute one level ``c`` (conditions (a)-(d) of :func:`verify_region`).

    ``verified`` is true only when the level is proven; on a time or cell limit the result reports
    the largest level proven so far (``status = "time_limit"`` or ``"cell_limit"``, ``verified = False``). Runs with
    one torch thread unless ``threads`` says otherwise (see :func:`verify_region`).
    """
    if not level > 0:
        raise ValueError(f"level: expected a number > 0, got {level!r}")
    return verify_region(problem, policy, lyapunov, target=float(level), **kwargs)
