"""Branch and bound over input boxes for the largest verified sublevel set of ``V``.

Every leaf cell ``C`` of the partition of the search box ``R`` carries a *key*: the cell
raises no objection to any level ``c < key``. With ``V_lo <= V`` on ``C`` (sound):

* a cell inside the exempt box ``B_r = {|x|_inf <= r}`` has key ``inf`` (when its inputs are
  proven in their box); the largest bound of ``V(F(x))`` over such cells that can meet
  ``{V <= c}`` is ``inner_level``: condition (d) needs ``c >= inner_level``, since every cell of
  the final partition that meets ``{V <= c}`` is either such a cell or proven decreasing;
* otherwise the key is ``inf`` if ``V(F(x)) - V(x) < -margin`` and the input bounds hold
  on all of ``C``, else ``V_lo``: no point of ``C`` with ``V(x) <= c < V_lo`` exists;
* or, for a cell outside ``B_r`` whose inputs hold, a *level key* (the S-procedure,
  :func:`_level_bounds`): with ``V(F(x)) - (1 + lam) V(x) <= S_M`` on all of ``C`` and ``lam > 0``,
  the states of ``C`` with ``V(x) <= c`` decrease for every ``c < (-margin - S_M) / lam``, whatever
  the part of ``C`` above the level does. It settles the cells across ``{V = c}`` next to the states
  where the decrease vanishes, which input bisection alone refines to a width proportional to the
  distance to the refuted level (a tangency): the search closes that last gap far sooner;
* a cell touching the boundary of ``R`` has key at most ``V_lo`` (then ``V > c`` on
  ``dR``, which for convex ``V`` gives ``{V <= c}`` inside ``R``).

The cells inside the ball are not refined by the search itself (their key is ``inf``); after it,
those that can meet ``{V <= c}`` and whose bound of ``V(F(x))`` exceeds the proven level are split
until the bound fits or a time budget runs out, which tightens ``inner_level``.

The proven level is just below the smallest key. Cells are refined lowest key first;
counterexamples (checked with rigorous point enclosures) give the smallest refuted level,
and the search stops when the two meet within ``rtol``, at the time limit, or at the cell
limit. A stop for time never turns into a claim: the level proven so far is returned with
the open boxes that block a higher one.

The same search over worker processes is
:func:`~nldpc.certificates.parallel_search.sharded_search_level`: this module's loop, with every
large batch of cells (:meth:`_Search.evaluate`, in the search and in the ball's tightening) bounded
in chunk-aligned shares on the workers (``_Search.farm``), hence the same cells, bits and verdict.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from .bounds import LinBounds, down, up
from .split_rule import SLIVER, SPLIT_RULES, kink_maps, smear
from .vertex import repeat_cells

__all__ = ["SearchResult", "Counterexample", "OpenBox", "search_level"]

F64 = torch.float64
INF = float("inf")
_CHUNK = 1024  # cells bounded together: small enough for the intermediate bounds to stay in cache


@dataclass(frozen=True)
class Counterexample:
    """A state that refutes every level ``c >= level`` (checked with rigorous enclosures).

    ``kind`` is ``"decrease"`` (``V(F(x)) - V(x) >= -margin``), ``"input"`` (the input leaves
    its box) or ``"state_box"`` (``x`` outside the state box with ``V(x) <= level``).
    """

    x: tuple[float, ...]
    kind: str
    level: float
    value: float
    message: str


@dataclass(frozen=True)
class OpenBox:
    """A cell still blocking a higher level: ``lower <= x <= upper``, no objection below ``key``."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    key: float


@dataclass(frozen=True)
class SearchResult:
    """Raw outcome of :func:`search_level` (see :class:`~nldpc.certificates.RegionCertificate`).

    ``backend`` is ``"serial"``, ``"process pool"`` or ``"ray"`` (with the reason where a sharded
    search ran serially after all), ``workers`` the processes that bounded cells (this one
    included) and ``worker_cpu`` the CPU seconds the other ones took (not in this process's
    ``time.process_time``).
    """

    bound: float
    refuted: float
    inner_level: float
    worst_decrease: float
    status: str
    counterexamples: tuple[Counterexample, ...]
    open_boxes: tuple[OpenBox, ...]
    cells: int
    seconds: float
    backend: str = "serial"
    workers: int = 1
    worker_cpu: float = 0.0


def bound_cells(cl, V, lo: torch.Tensor, hi: torch.Tensor, *, points: bool = False, chunk: int = _CHUNK,
                margin: float | None = None) -> dict[str, torch.Tensor]:
    """Sound bounds of ``V``, ``V(F(x))``, the decrease and the inputs on the cells ``lo <= x <= hi``
    (shape ``(m, n)``), or at the points ``lo`` when ``points``; ``chunk`` cells at a time.

    For a linear closed loop (one with ``vertex_steps``) and a convex ``V``, the decrease and ``V(F(x))``
    are also bounded at the vertices of the input's bounds (:mod:`~nldpc.certificates.vertex`), and the
    smaller bound kept: on every cell, or with ``margin`` only on those whose first bound leaves
    ``V(F(x)) - V(x) >= -margin`` (the others are settled; their bounds are sound, only less tight).

    Every cell's bounds come from its own chunk, the chunks start at row 0: a worker that bounds
    rows ``[a, b)`` with ``a`` a multiple of ``chunk`` gives the bits the whole call gives for them.
    Returns ``V_lo, V_hi, dV_lo, dV_hi, VF_lo, VF_hi`` (shape ``(m,)``) and ``u_lo, u_hi`` (``(m, nu)``).
    """
    if lo.shape[0] <= chunk:
        return _bound_chunk(cl, V, lo, hi, points, margin)
    parts = [_bound_chunk(cl, V, lo[i:i + chunk], hi[i:i + chunk], points, margin)
             for i in range(0, lo.shape[0], chunk)]
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


#: The S-procedure's multipliers tried on a cell across a level set, relative to the cell's own guess
#: (:func:`_level_bounds`): powers of two, so that ``1 + lam`` and ``c lam`` are exact.
LEVEL_STEPS = (0.25, 1.0, 4.0)


def _bound_chunk(cl, V, lo: torch.Tensor, hi: torch.Tensor, points: bool, margin: float | None = None
                 ) -> dict[str, torch.Tensor]:
    if points:
        centre, rad = lo, torch.zeros_like(lo)
    else:
        centre = 0.5 * (lo + hi)
        rad = up(torch.maximum(hi - centre, centre - lo))
    xb = LinBounds.cells(centre, rad)
    _, u, fx = cl.step(xb)
    if points:
        vx, vf = V.bounds(xb), V.bounds(fx)
        dlo, dhi = vf.sub(vx).concretize()
        dlo, dhi = dlo[0], dhi[0]
    else:
        vx, vf, dhi, excess = V.pair_excess(xb, fx)
        dlo = torch.full_like(dhi, -INF)
    vlo, vhi = vx.concretize()
    vlo = V.lower(xb, vx) if not points else vlo[0]
    vflo, vfhi = vf.concretize()
    vfhi = vfhi[0]
    vertices = getattr(cl, "vertex_steps", None)  # linear closed loops only
    at_v = None
    if not points and vertices is not None and getattr(V, "convex", False):
        dhi, vfhi, at_v = _at_vertices(vertices, V, xb, u, dhi, vfhi, margin)
    ulo, uhi = u.concretize()
    out = {"V_lo": vlo, "V_hi": vhi[0], "dV_lo": dlo, "dV_hi": dhi, "VF_lo": vflo[0], "VF_hi": vfhi,
           "u_lo": ulo.T, "u_hi": uhi.T}
    if not points:
        out["S_M"], out["S_lam"] = _level_bounds(dhi, vlo, out["V_hi"], margin, excess, at_v)
    return out


def _level_bounds(dhi: torch.Tensor, vlo: torch.Tensor, vhi: torch.Tensor, margin: float | None, excess, at_v
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(S_M, S_lam)``, shape ``(M, K)`` each: ``V(F(x)) - (1 + S_lam) V(x) <= S_M`` on each whole cell
    (``S_M = +inf`` on the cells that decrease already).

    The S-procedure for a cell across a level set: on its part of ``{V <= c}``,
    ``V(F(x)) - V(x) <= S_M + lam V(x) <= S_M + lam c``, so that part decreases for every
    ``c < (-margin - S_M) / lam`` although the part above the level may not: the cells that stall a
    search next to a tangency, where the level set meets the states whose decrease vanishes. Any
    ``lam >= 0`` is sound. The guess ``lam0 = 2 sup dV / (sup V - inf V)`` lets the cell's highest
    states (where ``V(F(x)) - V(x)`` is largest) pay for up to half its range of ``V``; ``lam0``
    rounded to a power of two times :data:`LEVEL_STEPS` are tried, the search keeps the best
    (:meth:`_Search.keys`). ``at_v``: ``(pick, nv, excess)`` of the bound at the input's vertices
    (:func:`_at_vertices`), used instead where it was computed (tighter: convex in the input).
    """
    m, K = dhi.numel(), len(LEVEL_STEPS)
    S, L = torch.full((m, K), INF, dtype=F64), torch.ones((m, K), dtype=F64)
    rows = torch.nonzero(dhi >= -(margin or 0.0))[:, 0]
    if rows.numel() == 0:
        return S, L
    guess = torch.nan_to_num(2.0 * dhi[rows] / (vhi[rows] - vlo[rows]), nan=1.0, posinf=4.0)
    lam0 = torch.exp2(torch.round(torch.log2(guess.clamp(2.0**-12, 4.0))))
    lams = lam0[None, :] * torch.tensor(LEVEL_STEPS, dtype=F64)[:, None]  # (K, r), powers of two
    ts = 1.0 + lams  # exact
    if at_v is None:
        bound = excess(ts, rows)
    else:
        pick, nv, vexcess = at_v
        pos = torch.full((m,), -1, dtype=torch.long)
        pos[pick] = torch.arange(pick.numel())
        inv = pos[rows] >= 0
        bound = torch.full((K, rows.numel()), INF, dtype=F64)
        if not bool(inv.all()):
            bound[:, ~inv] = excess(ts[:, ~inv], rows[~inv])
        if bool(inv.any()):
            p = pos[rows[inv]]
            idx = (p[None, :] + pick.numel() * torch.arange(nv)[:, None]).flatten()
            bound[:, inv] = vexcess(ts[:, inv].repeat(1, nv), idx).reshape(K, nv, p.numel()).max(1).values
    S[rows], L[rows] = bound.T, lams.T
    return S, L


def _at_vertices(vertices, V, xb: LinBounds, u: LinBounds, dhi: torch.Tensor, vfhi: torch.Tensor,
                 margin: float | None):
    """``(dhi, vfhi, at_v)`` tightened by the bounds at the vertices of ``u``'s bounds, on the cells the
    first bound leaves open (``dhi >= -margin``; all of them for ``margin=None``); ``at_v`` is
    ``(pick, nv, excess)`` for :func:`_level_bounds` (``None`` where nothing was computed)."""
    pick = torch.arange(dhi.numel()) if margin is None else torch.nonzero(dhi >= -margin)[:, 0]
    if pick.numel() == 0:
        return dhi, vfhi, None
    whole = margin is None
    if not whole:
        xb, u = xb.cols(pick), u.cols(pick)
    fv = vertices(xb, u)
    if fv is None:
        return dhi, vfhi, None
    # V(F(x)) is convex in u: its maximum over u's bounds lies at one of their vertices (see .vertex).
    nv = fv.M // xb.M
    _, vfv, dv, excess = V.pair_excess(repeat_cells(xb, nv), fv)
    vd = dv.reshape(nv, xb.M).max(0).values
    vh = vfv.concretize()[1][0].reshape(nv, xb.M).max(0).values
    if whole:
        return torch.minimum(dhi, vd), torch.minimum(vfhi, vh), (pick, nv, excess)
    dhi, vfhi = dhi.clone(), vfhi.clone()
    dhi[pick], vfhi[pick] = torch.minimum(dhi[pick], vd), torch.minimum(vfhi[pick], vh)
    return dhi, vfhi, (pick, nv, excess)


class _Search:
    def __init__(self, cl, V, lo, hi, *, exempt, margin, input_box, state_box, split_rule: str = "smear",
                 faces: bool = True, level_keys: bool = True):
        if split_rule not in SPLIT_RULES:
            raise ValueError(f"split: expected one of {SPLIT_RULES}, got {split_rule!r}")
        self.split_rule = split_rule
        self.kinks = kink_maps(cl, V) if split_rule == "smear" else ()
        self.cl, self.V = cl, V
        self.lo, self.hi = lo, hi
        self.r = float(exempt)
        self.margin = float(margin)
        self.input_box = input_box
        self.state_box = state_box
        self.faces = faces  # False: the search box's faces cap no key (every cell must decrease)
        self.scale = (hi - lo).clamp(min=1e-300)
        self.cells = 0
        # cells bounded together (read here, so that a test can make it small); a traced plant's
        # graph of hundreds of small ops asks for more at once (``chunk_scale``: its call overhead)
        self.chunk = _CHUNK * int(getattr(cl, "chunk_scale", 1))
        self.farm = None  # bounds batches of cells on worker processes (parallel_search), else None
        self.worker_cpu = 0.0  # CPU seconds the farm's workers spent on this search
        self.settled_V: list[torch.Tensor] = []  # V_lo and sup dV of the cells settled as decreasing
        self.settled_dV: list[torch.Tensor] = []
        self.level_keys = level_keys  # the S-procedure key of a cell across a level set (_level_bounds)
        self.level_cells: list[tuple[torch.Tensor, ...]] = []  # (V_lo, V_hi, S_M, lam, key) of those cells

    def evaluate(self, lo: torch.Tensor, hi: torch.Tensor, *, points: bool = False) -> dict[str, torch.Tensor]:
        """Sound bounds on the cells ``lo <= x <= hi`` (or at the points ``lo`` when ``points``):
        :func:`bound_cells`, on the workers of ``farm`` where one is set (the same chunks, the same bits)."""
        if not points:
            self.cells += lo.shape[0]
        return self.evaluate_many([(lo, hi, points)])[0]

    def evaluate_many(self, batches: list[tuple[torch.Tensor, torch.Tensor, bool]]) -> list[dict[str, torch.Tensor]]:
        """:meth:`evaluate` of several ``(lo, hi, points)`` batches in one round trip to the farm's
        workers, each batch bounded as on its own; counts no cells (the caller does)."""
        if self.farm is not None and any(lo.shape[0] > self.chunk for lo, _, _ in batches):
            return self.farm(batches, self.chunk, self.margin)
        return [bound_cells(self.cl, self.V, lo, hi, points=pts, chunk=self.chunk, margin=self.margin)
                for lo, hi, pts in batches]

    def keys(self, lo, hi, ev, floor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(key, inner)`` of each cell (see the module docstring).

        ``floor`` is a lower bound of ``V`` on each cell known from its parent.
        """
        r = self.r
        if floor is not None:
            ev["V_lo"] = torch.maximum(ev["V_lo"], floor)
        inner = ((lo >= -r) & (hi <= r)).all(1)
        ok = ev["dV_hi"] < -self.margin
        inputs_ok = torch.ones_like(ok)
        if self.input_box is not None:
            inputs_ok = ((ev["u_lo"] >= self.input_box[0]) & (ev["u_hi"] <= self.input_box[1])).all(1)
        ok &= inputs_ok
        key = torch.where(ok, torch.full_like(ev["V_lo"], INF), ev["V_lo"])
        boundary = ((lo <= self.lo) | (hi >= self.hi)).any(1)
        if not self.faces:
            boundary = torch.zeros_like(boundary)
        if self.level_keys and "S_M" in ev:
            # A cell across {V = c}: the decrease on its part of {V <= c} (_level_bounds). Only outside
            # the exempt box and off the faces, so that a parent's key passed on as its children's
            # floor stays a lower bound of V wherever V_lo itself is read (the ball's cells, the faces).
            lam = ev["S_lam"]  # powers of two: num / lam is exact
            num = down(-self.margin - ev["S_M"])
            lkeys = torch.where(num > 0, down(num / lam), torch.full_like(num, -INF))
            lkey, best = lkeys.max(1)
            lam = lam.gather(1, best[:, None])[:, 0]
            outside = ((lo >= r) | (hi <= -r)).any(1)
            use = ~ok & inputs_ok & outside & ~boundary & (lkey > ev["V_lo"])
            if bool(use.any()):
                key = torch.where(use, lkey, key)
                sm = ev["S_M"].gather(1, best[:, None])[:, 0]
                self.level_cells.append((ev["V_lo"][use], ev["V_hi"][use], sm[use], lam[use], lkey[use]))
        key = torch.where(boundary, torch.minimum(key, ev["V_lo"]), key)
        settled = ok & ~boundary & ~inner
        if bool(settled.any()):
            self.settled_V.append(ev["V_lo"][settled])
            self.settled_dV.append(ev["dV_hi"][settled])
        # Inside the ball only the inputs (condition (b)) are required of the cell itself.
        inner_key = torch.where(inputs_ok, torch.full_like(key, INF), ev["V_lo"])
        return torch.where(inner, inner_key, key), inner

    def violations(self, x: torch.Tensor, *, keep: int = 5) -> list[Counterexample]:
        """Rigorously confirmed violations among the states ``x (m, n)``: the ``keep`` lowest of each kind."""
        if x.shape[0] == 0:
            return []
        ev = self.evaluate(x, x, points=True)
        vhi = ev["V_hi"]
        kinds = {"decrease": (x.abs() >= self.r).any(1) & (ev["dV_lo"] >= -self.margin)}
        if self.input_box is not None:
            blo, bhi = self.input_box
            kinds["input"] = ((ev["u_lo"] > bhi) | (ev["u_hi"] < blo)).any(1)
        if self.state_box is not None:
            kinds["state_box"] = ((x < self.state_box[0]) | (x > self.state_box[1])).any(1)
        out = []
        for kind, bad in kinds.items():
            idx = torch.nonzero(bad).flatten()
            idx = idx[torch.argsort(vhi[idx])[:keep]]
            for i in idx.tolist():
                out.append(self._counterexample(kind, x[i], ev, i))
        return out

    def _counterexample(self, kind: str, x: torch.Tensor, ev: dict, i: int) -> Counterexample:
        v = float(ev["V_hi"][i])
        if kind == "decrease":
            d = float(ev["dV_lo"][i])
            msg = f"V(F(x)) - V(x) >= {d:.6g} >= -margin = {-self.margin:.3g} at V(x) <= {v:.6g}"
        elif kind == "input":
            d = float(ev["u_hi"][i].max())
            msg = (f"input in [{ev['u_lo'][i].tolist()}, {ev['u_hi'][i].tolist()}] leaves the box "
                   f"[{self.input_box[0].tolist()}, {self.input_box[1].tolist()}] at V(x) <= {v:.6g}")
        else:
            d = v
            msg = f"x lies outside the state box with V(x) <= {v:.6g}"
        return Counterexample(tuple(x.tolist()), kind, v, d, msg)

    def face_points(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """Points just outside the state box next to boundary cells (refute condition (a))."""
        if self.state_box is None or lo.shape[0] == 0:
            return torch.zeros(0, lo.shape[1], dtype=F64)
        slo, shi = self.state_box
        x = 0.5 * (lo + hi)
        at_lo, at_hi = lo <= self.lo, hi >= self.hi
        x = torch.where(at_lo, down(slo).expand_as(x), x)
        x = torch.where(at_hi & ~at_lo, up(shi).expand_as(x), x)
        return x[(at_lo | at_hi).any(1)]

    def split(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Two children per cell: at the exempt box's faces where a cell straddles them, else at the
        midpoint of one coordinate. ``split_rule = "widest"``: the widest (relative to the search box).
        ``"smear"`` (default): where first-layer units of the policy (or of an ICNN ``V``) cross their
        kink on the cell, the side that widens those pre-activations most (:func:`.split_rule.smear`): halving it
        shrinks the ReLU relaxations' gaps most, and those gaps, not the cell's size, decide the bound
        there; unless that side is under half the widest (relative), then the widest."""
        r = self.r
        width = (hi - lo) / self.scale
        dim = width.argmax(1)
        if self.kinks:
            sm = smear(self.kinks, lo, hi)
            sdim = sm.argmax(1)
            rows0 = torch.arange(lo.shape[0])
            use = (sm.amax(1) > 0) & (SLIVER * width[rows0, sdim] >= width[rows0, dim])
            dim = torch.where(use, sdim, dim)
        point = 0.5 * (lo + hi)
        cross_lo = (lo < -r) & (hi > -r)
        cross_hi = (lo < r) & (hi > r)
        straddle = ~((lo >= -r) & (hi <= r)).all(1) & ~((lo >= r) | (hi <= -r)).any(1)
        cross = (cross_lo | cross_hi) & straddle[:, None]
        wc = torch.where(cross, width, torch.full_like(width, -1.0))
        has = cross.any(1)
        dim = torch.where(has, wc.argmax(1), dim)
        rows = torch.arange(lo.shape[0])
        lo_d, hi_d, mid = lo[rows, dim], hi[rows, dim], point[rows, dim]
        at = torch.where(cross_lo[rows, dim], torch.full_like(mid, -r), torch.full_like(mid, r))
        cut = torch.where(has, at, mid)
        splittable = (cut > lo_d) & (cut < hi_d)
        lo1, hi1, lo2, hi2 = lo.clone(), hi.clone(), lo.clone(), hi.clone()
        hi1[rows, dim] = cut
        lo2[rows, dim] = cut
        return torch.cat([lo1, lo2]), torch.cat([hi1, hi2]), splittable


def _tighten_inner(S: _Search, v: torch.Tensor, vf: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                   level: float, *, deadline: float, batch: int, max_cells: int = 20_000_000):
    """Split the ball's cells whose bound of ``V(F(x))`` exceeds ``level`` (condition (d)).

    The cells that can meet ``{V <= level}`` and whose bound of ``V(F(x))`` is above ``level`` are
    split and bounded again, highest bound first, until every such bound is at most ``level``, the
    time is up, ``max_cells`` cells have been bounded here or they cannot be split. The children
    partition their parents and each child's bound is sound on it, so the maximum over the returned
    cells that meet ``{V <= c}`` still bounds ``V(F(x))`` on the ball's part of ``{V <= c}``.
    Children of a cell whose inputs were proven keep that proof (they are subsets). Returns
    ``(V_lo, VF_hi, lo, hi)`` of the new partition.
    """
    if not level < INF:
        return v, vf, lo, hi
    # The partition lives in buffers with room to grow: each parent is overwritten by its first
    # child and the second children are appended, so a round costs O(batch), not a copy of all
    # (up to 10^6 x n) cells as deleting the parents and concatenating did.
    n = v.numel()
    buf = [torch.cat([b, b.new_empty(b.shape)]) for b in (v, vf, lo, hi)]  # the caller's tensors stay as they are
    start = S.cells
    while time.perf_counter() < deadline and S.cells - start < max_cells:
        v, vf, lo, hi = (b[:n] for b in buf)
        bad = (v < level) & (vf > level)
        if not bool(bad.any()):
            break
        idx = torch.nonzero(bad).flatten()
        idx = idx[torch.topk(vf[idx], min(batch, idx.numel())).indices]
        clo, chi, ok = S.split(lo[idx], hi[idx])
        if not bool(ok.any()):
            break
        okk = torch.cat([ok, ok])
        parents = idx[ok]
        k = parents.numel()
        clo, chi = clo[okk], chi[okk]
        # The centres' point bounds and the children's bounds in one round trip to the workers;
        # the children count only when used.
        centre = 0.5 * (lo[idx] + hi[idx])
        pt, ev = S.evaluate_many([(centre, centre, True), (clo, chi, False)])
        # Hopeless if some centre has V(x) < level and V(F(x)) > level for certain: no partition helps.
        if bool(((pt["V_hi"] < level) & (pt["VF_lo"] > level)).any()):
            break
        S.cells += clo.shape[0]
        # A parent's bounds hold on each child too: keep the tighter of the two.
        cv = torch.maximum(ev["V_lo"], torch.cat([v[parents], v[parents]]))
        cvf = torch.minimum(ev["VF_hi"], torch.cat([vf[parents], vf[parents]]))
        if n + k > buf[0].shape[0]:
            cap = max(2 * buf[0].shape[0], n + k)
            buf = [torch.cat([b[:n], b.new_empty((cap - n, *b.shape[1:]))]) for b in buf]
        for b, c in zip(buf, (cv, cvf, clo, chi), strict=True):
            b[parents] = c[:k]
            b[n:n + k] = c[k:]
        n += k
    return tuple(b[:n] for b in buf)


@dataclass(eq=False)
class _Frontier:
    """The search's state between rounds (mutable, private): the open cells with their keys, the
    cells too small to split, the smallest key dropped, the refuted level, the counterexamples
    and the settled cells inside the ball (``(V_lo, VF_hi, lo, hi)`` chunks, for the tightening)."""

    lo: torch.Tensor
    hi: torch.Tensor
    key: torch.Tensor
    stuck_lo: torch.Tensor
    stuck_hi: torch.Tensor
    stuck_key: torch.Tensor
    dropped: float = INF
    c_hi: float = INF
    cexs: list = field(default_factory=list)
    inner: list = field(default_factory=list)

    @classmethod
    def of(cls, lo: torch.Tensor, hi: torch.Tensor, key: torch.Tensor, *, c_hi: float = INF,
           cexs: list | None = None) -> _Frontier:
        n = lo.shape[1]
        return cls(lo, hi, key, torch.zeros(0, n, dtype=F64), torch.zeros(0, n, dtype=F64),
                   torch.zeros(0, dtype=F64), c_hi=c_hi, cexs=list(cexs or []))

    def bound(self) -> float:
        """The smallest key: every level below it is proven (up to the ball's condition (d))."""
        return min(float(self.key.min()) if self.key.numel() else INF,
                   float(self.stuck_key.min()) if self.stuck_key.numel() else INF, self.dropped)


def _refine(S: _Search, fr: _Frontier, *, t0: float, target, rtol, time_limit, max_cells, batch, check_inner,
            progress=None) -> str:
    """Refine ``fr`` lowest key first until a stop rule holds; returns the status."""
    last_report, report_every = t0, float(getattr(progress, "every", 10.0))
    while True:
        cells = S.cells
        c_lo, c_hi = fr.bound(), fr.c_hi
        if progress is not None and time.perf_counter() - last_report > report_every:
            last_report = time.perf_counter()
            progress(last_report - t0, c_lo, c_hi, int(fr.key.numel()), S.cells)
        if target is not None:
            if c_lo > target:
                return "target_verified"
            if c_hi <= target:
                return "target_refuted"
        goal = c_hi * (1.0 - rtol) if c_hi < INF else INF
        if target is not None:
            goal = min(goal, target * (1.0 + 1e-12) + 1e-300)
        if c_lo >= goal or fr.key.numel() == 0:
            return "converged"
        if time.perf_counter() - t0 > time_limit:
            return "time_limit"
        if cells >= max_cells:
            return "cell_limit"
        _round(S, fr, goal=goal, batch=batch, check_inner=check_inner)


def _round(S: _Search, fr: _Frontier, *, goal: float, batch: int, check_inner: bool) -> None:
    """One round: drop the cells at or above ``goal``, split the ``batch`` lowest keys, bound the
    children, look for counterexamples at the failing ones."""
    live = fr.key < goal
    if not bool(live.all()):
        fr.dropped = min(fr.dropped, float(fr.key[~live].min()))
        fr.lo, fr.hi, fr.key = fr.lo[live], fr.hi[live], fr.key[live]
    k = min(batch, fr.key.numel())
    sel = torch.topk(fr.key, k, largest=False).indices
    keep = torch.ones(fr.key.numel(), dtype=torch.bool)
    keep[sel] = False
    plo, phi, pkey = fr.lo[sel], fr.hi[sel], fr.key[sel]
    fr.lo, fr.hi, fr.key = fr.lo[keep], fr.hi[keep], fr.key[keep]
    clo, chi, ok = S.split(plo, phi)
    floor = torch.cat([pkey, pkey])
    if not bool(ok.all()):  # too small to split in float64: they stay open for good
        fr.stuck_lo = torch.cat([fr.stuck_lo, plo[~ok]])
        fr.stuck_hi = torch.cat([fr.stuck_hi, phi[~ok]])
        fr.stuck_key = torch.cat([fr.stuck_key, pkey[~ok]])
        okk = torch.cat([ok, ok])
        clo, chi, floor = clo[okk], chi[okk], floor[okk]
    ev = S.evaluate(clo, chi)
    ck, cin = S.keys(clo, chi, ev, floor)
    settled_inner = cin & torch.isinf(ck)
    if check_inner and bool(settled_inner.any()):
        fr.inner.append((ev["V_lo"][settled_inner], ev["VF_hi"][settled_inner], clo[settled_inner],
                         chi[settled_inner]))
    # Counterexample candidates: centres of the failing children with the lowest keys.
    fail = torch.isfinite(ck)
    if bool(fail.any()):
        idx = torch.nonzero(fail).flatten()
        idx = idx[torch.topk(ck[idx], min(256, idx.numel()), largest=False).indices]
        pts = torch.cat([0.5 * (clo[idx] + chi[idx]), S.face_points(clo[idx], chi[idx])])
        new = S.violations(pts)
        if new:
            fr.cexs += new
            fr.c_hi = min(fr.c_hi, min(c.level for c in new))
    keepc = torch.isfinite(ck) & (ck < fr.c_hi)
    gone = torch.isfinite(ck) & ~keepc
    if bool(gone.any()):
        fr.dropped = min(fr.dropped, float(ck[gone].min()))
    fr.lo = torch.cat([fr.lo, clo[keepc]])
    fr.hi = torch.cat([fr.hi, chi[keepc]])
    fr.key = torch.cat([fr.key, ck[keepc]])


def search_level(cl, V, lo, hi, *, exempt: float, margin: float, input_box=None, state_box=None,
                 target: float | None = None, rtol: float = 1e-3, time_limit: float | None = 60.0,
                 max_cells: int = 20_000_000, batch: int = 4096, probes: int = 4096, seed: int = 0,
                 check_inner: bool = True, inner_time: float | None = None, progress=None,
                 candidates: torch.Tensor | None = None, split: str = "smear", faces: bool = True,
                 level_keys: bool = True) -> SearchResult:
    """Branch and bound for the largest level (or for ``target``); see the module docstring.

    Parameters
    ----------
    cl : ClosedLoopModel
    V : ICNNModel or QuadraticModel
    lo, hi : Tensor, shape (n,)
        The search box ``R``.
    exempt : float
        Half-width ``r`` of the box ``B_r`` where the decrease is not required.
    margin : float
        Required decrease: ``V(F(x)) - V(x) < -margin``.
    input_box : (Tensor, Tensor), optional
        Input bounds to verify (``None`` when they hold by construction).
    state_box : (Tensor, Tensor), optional
        The state constraints, for counterexamples to condition (a).
    target : float, optional
        Stop as soon as every level up to ``target`` is proven, or one below it refuted.
    time_limit : float or None
        Seconds for the search (``status = "time_limit"`` when reached); ``None``: no wall-clock
        limit, only ``max_cells`` (a result that does not depend on the machine's speed).
    max_cells : int
        Cells bounded before the search stops (``status = "cell_limit"``); the ball's tightening
        afterwards may bound up to as many again.
    inner_time : float, optional
        Seconds for tightening the bound of ``V(F(x))`` on the ball after the search (default: a
        fifth of ``time_limit``, at most 20 s, and no limit but ``max_cells`` when ``time_limit``
        is ``None``; it stops early once a state shows it cannot succeed).
    progress : callable, optional
        Called as ``progress(seconds, proven, refuted, open_cells, cells)`` every ``progress.every``
        seconds where it has that attribute (e.g. :class:`nldpc.training.progress.SearchProgress`),
        else about every 10 s.
    candidates : Tensor, shape (m, n), optional
        Suspected counterexamples (e.g. from :func:`~nldpc.certificates.falsify.falsify`), checked
        with the same rigorous point enclosures as the random probes before the search: those
        confirmed bound the refuted level from the start; the others are ignored.
    split : {"smear", "widest"}
        Which side of a cell to halve (:mod:`~nldpc.certificates.split_rule`): ``"smear"`` (default) follows the
        policy's crossing first-layer units, ``"widest"`` the widest side. Either partition is sound.
    faces : bool
        ``True`` (default): a cell touching the faces of ``R`` has key at most ``V_lo`` (the
        sublevel set must lie inside ``R``). ``False``: the faces cap nothing, so that with a
        ``target`` above ``max V`` on ``R`` the search proves the decrease on **every** cell of ``R``
        outside the exempt box (the ball closure with ``V`` itself, :mod:`~nldpc.certificates.local`).
    level_keys : bool
        ``True`` (default): the S-procedure's level keys on cells across a level set (module
        docstring); ``False``: every cell not proven as a whole is keyed by its ``V_lo`` (for
        comparison, ``benchmarks/level_keys.py``). Either is sound.

    The search on several processes: :func:`~nldpc.certificates.parallel_search.sharded_search_level`.
    """
    S, fr, t0, opts, inner_time = _start(cl, V, lo, hi, exempt=exempt, margin=margin, input_box=input_box,
                                         state_box=state_box, target=target, rtol=rtol, time_limit=time_limit,
                                         max_cells=max_cells, batch=batch, probes=probes, seed=seed,
                                         check_inner=check_inner, inner_time=inner_time, candidates=candidates,
                                         split=split, faces=faces, level_keys=level_keys)
    status = _refine(S, fr, t0=t0, progress=progress, **opts)
    return _finish(S, fr, status, t0=t0, inner_time=inner_time, **opts)


def _start(cl, V, lo, hi, *, exempt, margin, input_box, state_box, target, rtol, time_limit, max_cells, batch, probes,
           seed, check_inner, inner_time, candidates, split="smear", farm=None, faces=True, level_keys=True
           ) -> tuple[_Search, _Frontier, float, dict, float]:
    """The search's first steps (probes, candidates, the root cell): ``(S, fr, t0, opts, inner_time)``;
    ``farm``: where ``S`` bounds its large batches (``None``: here)."""
    if time_limit is None:
        time_limit = INF
    if inner_time is None:
        inner_time = min(20.0, 0.2 * time_limit) if time_limit < INF else INF
    t0 = time.perf_counter()
    lo, hi = lo.to(F64), hi.to(F64)
    S = _Search(cl, V, lo, hi, exempt=exempt, margin=margin, input_box=input_box, state_box=state_box,
                split_rule=split, faces=faces, level_keys=level_keys)
    S.farm = farm
    n = lo.numel()
    cexs: list[Counterexample] = []
    gen = torch.Generator().manual_seed(seed)
    if probes:
        x = lo + (hi - lo) * torch.rand(probes, n, generator=gen, dtype=F64)
        face = lo + (hi - lo) * torch.rand(probes, n, generator=gen, dtype=F64)
        which = torch.randint(n, (probes,), generator=gen)
        side = torch.rand(probes, generator=gen) < 0.5
        face[torch.arange(probes), which] = torch.where(side, lo[which], hi[which])
        cexs += S.violations(torch.cat([x, S.face_points(face, face)]))
    if candidates is not None and candidates.numel():
        cexs += S.violations(candidates.to(F64).reshape(-1, n))
    c_hi = min([c.level for c in cexs], default=INF)

    act_lo, act_hi = lo[None].clone(), hi[None].clone()
    key, _ = S.keys(act_lo, act_hi, S.evaluate(act_lo, act_hi))
    fr = _Frontier.of(act_lo, act_hi, key, c_hi=c_hi, cexs=cexs)
    opts = dict(target=target, rtol=rtol, time_limit=time_limit, max_cells=max_cells, batch=batch,
                check_inner=check_inner)
    return S, fr, t0, opts, inner_time


def _finish(S: _Search, fr: _Frontier, status: str, *, t0: float, check_inner: bool, inner_time: float, batch: int,
            max_cells: int, backend: str = "serial", workers: int = 1, **_) -> SearchResult:
    """The result of a finished search: the consistency check, the ball's tightening, the open boxes."""
    c_lo, c_hi = fr.bound(), fr.c_hi
    if c_lo > c_hi * (1 + 1e-9) + 1e-300:
        raise RuntimeError(f"verifier inconsistency: proven level {c_lo} above a refuted level {c_hi}; please report")
    inner_level = 0.0
    if check_inner and fr.inner:
        deadline = time.perf_counter() + inner_time
        v, vf, blo, bhi = _tighten_inner(S, *(torch.cat(part) for part in zip(*fr.inner, strict=True)), c_lo,
                                         deadline=deadline, batch=batch, max_cells=max_cells)
        meet = v < c_lo  # only cells that can meet {V <= c} for c below the bound matter
        inner_level = float(vf[meet].max()) if bool(meet.any()) else 0.0
    allk = torch.cat([fr.key, fr.stuck_key])
    alllo, allhi = torch.cat([fr.lo, fr.stuck_lo]), torch.cat([fr.hi, fr.stuck_hi])
    order = torch.argsort(allk)[:20]
    boxes = tuple(OpenBox(tuple(alllo[i].tolist()), tuple(allhi[i].tolist()), float(allk[i])) for i in order.tolist()
                  if allk[i] < INF)
    cexs = sorted(fr.cexs, key=lambda c: c.level)
    worst = -INF  # sup dV over the settled cells that can meet {V <= c} for c below the proven bound
    if S.settled_V:
        sv, sd = torch.cat(S.settled_V), torch.cat(S.settled_dV)
        meet = sv < c_lo
        if bool(meet.any()):
            worst = float(sd[meet].max())
    if S.level_cells:  # on a cell's part of {V <= c}: dV <= M + lam min(c, sup V)
        # Only the cells whose key is still at least the bound: one with a lower key was split since,
        # and its children (settled, or keyed at least the bound) cover it.
        lv, lh, lm, ll, lk = (torch.cat(p) for p in zip(*S.level_cells, strict=True))
        meet = (lv < c_lo) & (lk >= c_lo)
        if bool(meet.any()):
            cap = torch.minimum(lh, torch.full_like(lh, c_lo))
            worst = max(worst, float(up(lm + up(ll * cap))[meet].max()))
    return SearchResult(bound=c_lo, refuted=c_hi, inner_level=inner_level, worst_decrease=worst,
                        status=status, counterexamples=tuple(cexs[:10]), open_boxes=boxes, cells=S.cells,
                        seconds=time.perf_counter() - t0, backend=backend, workers=workers, worker_cpu=S.worker_cpu)
