"""A falsifier: batched projected gradient ascent on the conditions the verifier proves.

:func:`falsify` searches, with many restarts in one float64 batch, for states that violate a
condition of :func:`~nldpc.certificates.verify_region` for ``Omega_c = {V <= c}`` and the
closed loop ``F(x) = f(x, pi(x))``:

* ``"state_box"`` (a): a state outside the state box with ``V(x) <= c``;
* ``"input"`` (b): ``pi(x)`` outside the input box for ``x`` in ``Omega_c``;
* ``"decrease"`` (c): ``V(F(x)) - V(x) >= -margin`` for ``x`` in ``Omega_c`` with ``|x|_inf >= r``;
* ``"ball_image"`` (d): ``V(F(x)) > c`` for ``x`` in ``Omega_c`` with ``|x|_inf <= r``.

The iterates are projected onto the search region after every step: the state box (clamp), the
ball or its outside (where the condition needs it), and ``{V <= c}`` by a radial bisection towards
the origin (exact projection is not needed: any feasible point is a valid candidate; for a convex
``V`` with ``V(0) = 0`` the segment to the origin stays in the set). Every state reported is
evaluated once more, directly, with the real modules in float64 (the stored policy, the plant's own
``step``) and kept only if that evaluation violates the condition with no tolerance.

A falsifier can only refute: finding nothing proves nothing. Its counterexamples are floating-point
evaluations; :func:`~nldpc.certificates.verify_region` re-checks the ones it uses with rigorous
enclosures before it lets them bound its search.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..sets import Box
from ._threads import torch_threads

__all__ = ["Falsification", "falsify", "CONDITIONS"]

F64 = torch.float64
INF = float("inf")
CONDITIONS = ("state_box", "input", "decrease", "ball_image")
_MONOTONE = ("state_box", "input", "decrease")  # refute every level c >= V(x)


@dataclass(frozen=True)
class Falsification:
    """Outcome of :func:`falsify`.

    Attributes
    ----------
    level : float
        The level examined: the one given, or (``level=None``) the smallest level refuted by a
        counterexample of (a)-(c) (``inf``: none found).
    counterexamples : Tensor, shape (k, n)
        States that violate a condition, each confirmed by direct float64 evaluation.
    violations : Tensor, shape (k,)
        How much each violates its condition, directly evaluated (``> 0``, or ``>= 0`` for the
        decrease): ``V(F(x)) - V(x) + margin``; ``V(F(x)) - c``; the input's distance outside its
        box; the state's distance outside the state box.
    values : Tensor, shape (k,)
        ``V(x)`` of each counterexample: one of (a)-(c) refutes every level ``c >= V(x)``; one of
        (d) refutes the level examined (``level``).
    conditions : tuple of str
        The condition of each counterexample (:data:`CONDITIONS`).
    ball, margin : float
    restarts, steps : int
        Batch size and ascent steps of each run.
    seconds : float
    """

    level: float
    counterexamples: torch.Tensor
    violations: torch.Tensor
    values: torch.Tensor
    conditions: tuple[str, ...]
    ball: float
    margin: float
    restarts: int
    steps: int
    seconds: float

    @property
    def refuted(self) -> bool:
        """Some counterexample was found (the falsifier never proves the contrary)."""
        return len(self.conditions) > 0

    @property
    def refuted_level(self) -> float:
        """Smallest ``V(x)`` of a counterexample of (a)-(c): every level at or above it fails."""
        vals = [float(v) for v, k in zip(self.values, self.conditions, strict=True) if k in _MONOTONE]
        return min(vals, default=INF)

    def states(self, conditions: tuple[str, ...] = _MONOTONE) -> torch.Tensor:
        """The counterexamples of the given conditions, shape ``(j, n)``."""
        keep = [i for i, k in enumerate(self.conditions) if k in conditions]
        return self.counterexamples[keep]

    def lines(self, limit: int = 5) -> list[str]:
        """Plain-language lines, lowest ``V(x)`` first."""
        order = torch.argsort(self.values)[:limit].tolist()
        what = {"decrease": "V(F(x)) - V(x) + margin", "ball_image": "V(F(x)) - c",
                "input": "distance of pi(x) outside the input box", "state_box": "distance outside the state box"}
        return [f"x = {[float(f'{v:.6g}') for v in self.counterexamples[i].tolist()]}: {self.conditions[i]} "
                f"violated, {what[self.conditions[i]]} = {float(self.violations[i]):.4g} at V(x) = "
                f"{float(self.values[i]):.6g} (direct float64 evaluation)" for i in order]

    def to_dict(self) -> dict:
        return {"level": self.level, "refuted_level": self.refuted_level,
                "counterexamples": self.counterexamples.tolist(), "violations": self.violations.tolist(),
                "values": self.values.tolist(), "conditions": list(self.conditions), "ball": self.ball,
                "margin": self.margin, "restarts": self.restarts, "steps": self.steps, "seconds": self.seconds,
                "method": "projected gradient ascent (sampled search; it refutes, it never proves)"}


class _Loop:
    """The real modules in float64: ``V``, ``pi`` and the plant's ``step``."""

    def __init__(self, problem, policy, lyapunov):
        box, ubox = problem.state_set, problem.input_set
        if not isinstance(box, Box) or not isinstance(ubox, Box):
            raise ValueError("falsify needs box state and input constraints")
        self.lo, self.hi = box.lower.to(F64), box.upper.to(F64)
        if not bool(torch.isfinite(self.lo).all() and torch.isfinite(self.hi).all()):
            raise ValueError("falsify needs a finite state box (it searches inside it)")
        self.ulo, self.uhi = ubox.lower.to(F64), ubox.upper.to(F64)
        self.pol = copy.deepcopy(policy).double().eval()
        self.plant = copy.deepcopy(problem.plant).double()
        for m in (self.pol, self.plant):
            for p in m.parameters():
                p.requires_grad_(False)
        if isinstance(lyapunov, torch.nn.Module):
            mod = copy.deepcopy(lyapunov).double().eval()
            for p in mod.parameters():
                p.requires_grad_(False)
            self.V = mod
        else:
            P = torch.as_tensor(np.asarray(lyapunov, dtype=float), dtype=F64)
            self.V = lambda x: ((x @ P) * x).sum(-1)
        self.n = self.lo.numel()

    def parts(self, x: torch.Tensor):
        u = self.pol.first_action(x)
        return self.V(x), self.V(self.plant.step(x, u)), u

    def input_excess(self, u: torch.Tensor) -> torch.Tensor:
        return torch.maximum(u - self.uhi, self.ulo - u).amax(-1)

    def project_level(self, x: torch.Tensor, level: float, iters: int = 24) -> torch.Tensor:
        """Scale each row with ``V(x) > level`` towards the origin until ``V(t x) <= level`` (bisection
        on ``t``; the rows already inside are left as they are)."""
        with torch.no_grad():
            out = self.V(x) > level
            if not bool(out.any()):
                return x
            idx = torch.nonzero(out).flatten()
            xo = x[idx]
            t_lo = torch.zeros(xo.shape[0], 1, dtype=F64)
            t_hi = torch.ones(xo.shape[0], 1, dtype=F64)
            for _ in range(iters):
                mid = 0.5 * (t_lo + t_hi)
                good = (self.V(mid * xo) <= level)[:, None]
                t_lo = torch.where(good, mid, t_lo)
                t_hi = torch.where(good, t_hi, mid)
            x = x.clone()
            x[idx] = t_lo * xo
            return x


def _outside_ball(x: torch.Tensor, r: float) -> torch.Tensor:
    """Push rows with ``|x|_inf < r`` radially out to ``|x|_inf = r``."""
    m = x.abs().amax(1, keepdim=True)
    tiny = m < 1e-300
    x = torch.where(tiny, torch.full_like(x, r), x)
    m = torch.where(tiny, torch.full_like(m, r), m)
    return torch.where(m < r, x * (r / m), x)


def _seeds(L: _Loop, count: int, gen: torch.Generator, extra: torch.Tensor | None) -> torch.Tensor:
    """Half uniform in the box, half at log-uniform distances from the origin, plus ``extra``."""
    half = count // 2
    uni = L.lo + (L.hi - L.lo) * torch.rand(half, L.n, generator=gen, dtype=F64)
    d = torch.rand(count - half, L.n, generator=gen, dtype=F64) * 2 - 1
    d = d / d.abs().amax(1, keepdim=True).clamp(min=1e-300)
    hw = float((0.5 * (L.hi - L.lo)).min())
    rad = hw * 10 ** (torch.rand(count - half, 1, generator=gen, dtype=F64) * 4.0 - 4.0)
    x = torch.cat([uni, d * rad])
    if extra is not None and extra.numel():
        x = torch.cat([extra.to(F64).reshape(-1, L.n), x])
    return torch.maximum(torch.minimum(x, L.hi), L.lo)


def _ascend(L: _Loop, kind: str, x: torch.Tensor, level: float, r: float, margin: float, steps: int
            ) -> torch.Tensor:
    """Signed-gradient ascent of the violation of ``kind`` with projection; returns the final states."""
    width = (L.hi - L.lo)

    def project(z):
        z = torch.maximum(torch.minimum(z, L.hi), L.lo)
        if kind == "decrease":
            z = _outside_ball(z, r)
        elif kind == "ball_image":
            z = z.clamp(-r, r)
        return L.project_level(z, level)

    x = project(x)
    rel = torch.arange(x.shape[0]) % 2 == 1  # half the restarts ascend the relative violation
    for k in range(steps):
        z = x.detach().requires_grad_(True)
        v, vf, u = L.parts(z)
        if kind == "decrease":
            g = vf - v + margin
            g = torch.where(rel, g / v.detach().clamp(min=1e-300), g)
        elif kind == "ball_image":
            g = vf
        else:
            g = L.input_excess(u)
        (grad,) = torch.autograd.grad(g.sum(), z)
        step = 0.02 * (1.0 - k / steps) + 1e-4
        scale = width if kind != "ball_image" else torch.full_like(width, 2 * r)
        # Near the origin a box-sized step jumps over everything: scale with |x| as well.
        size = torch.minimum(scale.expand_as(z), 4 * z.detach().abs().amax(1, keepdim=True) + 1e-12)
        x = project(x + step * size * torch.sign(grad))
    return x


def _face_descent(L: _Loop, count: int, gen: torch.Generator, steps: int) -> torch.Tensor:
    """Points just outside the state box next to the minimisers of ``V`` on its faces."""
    x = L.lo + (L.hi - L.lo) * torch.rand(count, L.n, generator=gen, dtype=F64)
    dim = torch.randint(L.n, (count,), generator=gen)
    side = torch.rand(count, generator=gen) < 0.5
    rows = torch.arange(count)
    face = torch.where(side, L.lo[dim], L.hi[dim])
    mask = torch.zeros(count, L.n, dtype=torch.bool)
    mask[rows, dim] = True
    width = L.hi - L.lo
    for k in range(steps):
        x = torch.where(mask, face[:, None].expand_as(x), x)
        z = x.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(L.V(z).sum(), z)
        x = x - (0.02 * (1.0 - k / steps) + 1e-4) * width * torch.sign(grad)
        x = torch.maximum(torch.minimum(x, L.hi), L.lo)
    out_lo = torch.nextafter(L.lo[dim], torch.full_like(face, -INF))
    out_hi = torch.nextafter(L.hi[dim], torch.full_like(face, INF))
    x = x.detach().clone()
    x[rows, dim] = torch.where(side, out_lo, out_hi)
    return x


def _confirm(L: _Loop, kind: str, x: torch.Tensor, level: float, r: float, margin: float):
    """Direct float64 evaluation: ``(states, violation, V(x))`` of the rows that truly violate ``kind``."""
    with torch.no_grad():
        v, vf, u = L.parts(x)
        inside = v <= level
        if kind == "decrease":
            viol = vf - v + margin
            bad = inside & (x.abs().amax(1) >= r) & (viol >= 0)
        elif kind == "ball_image":
            viol = vf - level
            bad = inside & (x.abs().amax(1) <= r) & (viol > 0)
        elif kind == "input":
            viol = L.input_excess(u)
            bad = inside & (viol > 0)
        else:
            viol = torch.maximum(L.lo - x, x - L.hi).amax(1)
            bad = inside & (viol > 0)
        bad &= torch.isfinite(viol) & torch.isfinite(v)
    return x[bad], viol[bad], v[bad]


def _run(L, kinds, level, r, margin, *, restarts, steps, gen, seeds):
    """Every kind at one level; per kind the confirmed rows."""
    out = {}
    for kind in kinds:
        if kind == "state_box":
            x = _face_descent(L, restarts, gen, steps)
        else:
            x = _ascend(L, kind, _seeds(L, restarts, gen, seeds), level, r, margin, steps)
        out[kind] = _confirm(L, kind, x, level, r, margin)
    return out


def falsify(problem, policy, lyapunov, *, ball: float, level: float | None = None, margin: float = 0.0,
            restarts: int = 512, steps: int = 40, seeds: torch.Tensor | None = None, seed: int = 0,
            time_limit: float | None = 5.0, keep: int = 8, conditions: tuple[str, ...] = CONDITIONS,
            threads: int | None = None) -> Falsification:
    """Search for states that violate a condition of the verifier (see the module docstring).

    Parameters
    ----------
    problem : ControlProblem
        With box state and input constraints (the state box finite).
    policy : torch.nn.Module
        The stored policy (``first_action``); evaluated in float64.
    lyapunov : torch.nn.Module or array_like of shape (n, n)
        ``V`` (a matrix ``P`` means ``V(x) = x' P x``).
    ball : float, keyword-only
        Half-width ``r`` of the exempt box ``|x|_inf <= r``.
    level : float, optional, keyword-only
        The level ``c`` to refute. ``None``: search the smallest level refuted by (a)-(c)
        (geometric bisection over levels, each a full ascent), then (d) just below it.
    margin : float, keyword-only
        Required decrease, as in the verifier.
    restarts, steps : int, keyword-only
        Ascent runs in one batch, and signed-gradient steps of each.
    seeds : Tensor, shape (m, n), optional, keyword-only
        Extra starting states (e.g. centres and corners of the verifier's open cells).
    seed : int, keyword-only
        Seeds the random starts (its own generator).
    time_limit : float or None, keyword-only
        Seconds for the level bisection (``level=None``); each run finishes once started. ``None``:
        no wall-clock limit (the bisection's at most 8 runs; a result independent of the machine's speed).
    keep : int, keyword-only
        Counterexamples kept per condition (lowest ``V(x)`` first).
    conditions : tuple of str, keyword-only
        Which of :data:`CONDITIONS` to search.
    threads : int, optional, keyword-only
        Torch threads to run with (the previous count is restored); ``None`` leaves it.

    Returns
    -------
    Falsification
    """
    if not (isinstance(ball, int | float) and ball > 0):
        raise ValueError(f"ball: expected a number > 0, got {ball!r}")
    if level is not None and not level > 0:
        raise ValueError(f"level: expected a number > 0 or None, got {level!r}")
    if not margin >= 0:
        raise ValueError(f"margin: expected a number >= 0, got {margin!r}")
    for name, v in (("restarts", restarts), ("steps", steps), ("keep", keep)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, int | float)
                                   or not time_limit > 0):
        raise ValueError(f"time_limit: expected seconds > 0 or None (no wall-clock limit), got {time_limit!r}")
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        raise ValueError(f"conditions: expected a non-empty subset of {CONDITIONS}, got {conditions!r}")
    t0 = time.perf_counter()
    with torch_threads(threads):
        L = _Loop(problem, policy, lyapunov)
        gen = torch.Generator().manual_seed(int(seed) + 101)
        r, kw = float(ball), {"restarts": restarts, "steps": steps, "gen": gen, "seeds": seeds}
        if level is not None:
            found = _run(L, conditions, float(level), r, float(margin), **kw)
            examined = float(level)
        else:
            found, examined = _smallest_level(L, conditions, r, float(margin), t0=t0,
                                              time_limit=math.inf if time_limit is None else time_limit, **kw)
    xs, vs, vals, kinds = [], [], [], []
    for kind, (x, viol, v) in found.items():
        order = torch.argsort(v)[:keep]
        xs.append(x[order])
        vs.append(viol[order])
        vals.append(v[order])
        kinds += [kind] * int(order.numel())
    n = problem.nx
    return Falsification(
        level=examined, counterexamples=torch.cat(xs) if xs else torch.zeros(0, n, dtype=F64),
        violations=torch.cat(vs) if vs else torch.zeros(0, dtype=F64),
        values=torch.cat(vals) if vals else torch.zeros(0, dtype=F64), conditions=tuple(kinds),
        ball=r, margin=float(margin), restarts=restarts, steps=steps, seconds=time.perf_counter() - t0)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, (x, v, val) in b.items():
        if k in out:
            x0, v0, val0 = out[k]
            out[k] = (torch.cat([x0, x]), torch.cat([v0, v]), torch.cat([val0, val]))
        else:
            out[k] = (x, v, val)
    return out


def _smallest_level(L, conditions, r, margin, *, t0, time_limit, **kw):
    """Geometric bisection for the smallest level refuted by (a)-(c); then (d) just below it."""
    mono = tuple(c for c in conditions if c in _MONOTONE)
    found: dict = {}
    hi = INF
    if "state_box" in mono:
        found = _run(L, ("state_box",), INF, r, margin, **kw)
        if found["state_box"][2].numel():
            hi = float(found["state_box"][2].min())
    rest = tuple(c for c in mono if c != "state_box")
    if rest:
        if not math.isfinite(hi):  # no face found (cannot happen for a finite box): the largest V in the box
            with torch.no_grad():
                hi = float(L.V(_seeds(L, kw["restarts"], kw["gen"], None)).max())
        lo_ok = 0.0  # a level at which the last run found nothing (not proven)
        level = hi * (1 - 1e-9)
        for _ in range(8):
            new = _run(L, rest, level, r, margin, **kw)
            found = _merge(found, new)
            vals = [v for _, _, v in new.values() if v.numel()]
            if vals:
                hi = min(hi, float(torch.cat(vals).min()))
            else:
                lo_ok = level
            if time.perf_counter() - t0 > time_limit or (lo_ok > 0 and hi <= lo_ok * 1.05):
                break
            level = math.sqrt(max(lo_ok, hi * 1e-6) * hi) if lo_ok < hi else hi * 0.5
    if "ball_image" in conditions and math.isfinite(hi) and hi > 0:
        found = _merge(found, _run(L, ("ball_image",), hi * (1 - 1e-6), r, margin, **kw))
    # Keep only the rows that refute levels up to the final estimate (the monotone kinds all do).
    return found, hi
