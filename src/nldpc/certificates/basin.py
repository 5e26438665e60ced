"""A verified basin: the cells proven to enter a verified sublevel set, by backward reachability.

A verified ``Omega_c = {V <= c}`` whose ball is closed lies in the region of attraction, but a
single sublevel set of ``V`` is rarely the whole region where the policy works: ``Omega_c`` must
be forward invariant and inside the state box, so its shape follows ``V``'s level sets, not the
set of states the closed loop brings home. :func:`basin_cells` (``verify_region(basin=True)``)
proves more of that set without a new ``V``: it tiles the state box with cells and proves a cell
``C`` when, for some ``j <= horizon``, with the verifier's sound bounds on the closed loop,

(i) the inputs ``u_0 .. u_{j-1}`` and the states ``x_1 .. x_{j-1}`` of every trajectory from ``C``
    lie in their boxes (the inputs by construction of the saturation, or bounded), and
(ii) ``x_j`` lies in ``Omega_c`` (``sup V(x_j) <= c`` over ``C``), or the enclosing box of ``x_j``
     over ``C`` is covered by cells proven in earlier rounds.

``C`` lies in the state box by construction. By induction on the rounds, every trajectory from a
cell proven in round ``k`` keeps the state and input constraints and enters ``Omega_c`` within
``(k + 1) horizon`` steps; from there ``Omega_c``'s own certificate holds. The rounds are Jacobi
iterations (each reads only the cells of earlier rounds), so the step bound is true. The ``j``
steps compose the linear bounds symbolically in the cell's variable.

Cells are dyadic boxes of a regular raster; the rounds run to a fixed point on a coarse grid, then
the cells that fail but whose centre's simulated trajectory converges (a sampled heuristic that
only chooses where to spend work) are split in ``2^n`` and bounded again, down to the raster.
Whether a box is covered is a summed-area query on the raster with exact comparisons against its
float edges. Everything proven rests on the outward-rounded float64 bounds of
:func:`~nldpc.certificates.verify_region`; nothing is sampled but the refinement's choice and the
labelled volume estimate.
"""

from __future__ import annotations

import base64
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .bounds import LinBounds, up

__all__ = ["BasinCertificate", "basin_cells", "check_raster"]

F64 = torch.float64


@dataclass(frozen=True)
class BasinCertificate:
    """The union ``U`` of cells proven to enter a verified ``Omega_c`` (see module doc).

    Attributes
    ----------
    verified : bool
        ``U`` was computed for a verified ``Omega_c`` whose ball is closed (``reason`` otherwise).
    level : float
        ``c`` of ``Omega_c``.
    region_lower, region_upper : tuple of float
        The box the cells tile (inside the state box).
    raster : tuple of int
        Cells per dimension of the finest grid; every proven cell is a block of it.
    coarse : int
        Cells per dimension of the first grid.
    horizon : int
        Closed-loop steps composed per cell (a cell's state after at most that many steps lies in
        ``Omega_c`` or in cells proven before it).
    proven_cells : int
        Proven cells (of any size).
    bounded_cells : int
        Cells whose closed-loop image was bounded.
    steps : int
        Every trajectory from ``U`` enters ``Omega_c`` within this many steps.
    cell_fraction : float
        ``vol(U) / vol(region)``, exact (a count of raster blocks).
    volume_fraction, volume_stderr : float
        ``vol((U | Omega_c) & region) / vol(region)``: a Monte Carlo **estimate** (``V <= c``
        tested in float64 at the samples), not part of the proof.
    seconds : float
    stop : str
        ``"fixed_point"`` (nothing more to prove at the finest raster), ``"time_limit"`` or
        ``"cell_limit"``.
    reason : str
        Why nothing was computed (``verified`` false).
    mask : str
        The proven raster blocks, ``numpy.packbits`` of the C-ordered boolean raster, base64.
    """

    verified: bool
    level: float
    region_lower: tuple[float, ...]
    region_upper: tuple[float, ...]
    raster: tuple[int, ...] = ()
    coarse: int = 0
    horizon: int = 1
    proven_cells: int = 0
    bounded_cells: int = 0
    steps: int = 0
    cell_fraction: float = 0.0
    volume_fraction: float = 0.0
    volume_stderr: float = 0.0
    seconds: float = 0.0
    stop: str = ""
    reason: str = ""
    mask: str = ""

    def raster_mask(self) -> np.ndarray:
        """The proven raster blocks as a boolean array of shape ``raster``."""
        if not self.raster:
            return np.zeros((0,), dtype=bool)
        bits = np.unpackbits(np.frombuffer(base64.b64decode(self.mask), dtype=np.uint8))
        return bits[:int(np.prod(self.raster))].astype(bool).reshape(self.raster)

    def in_cells(self, x) -> np.ndarray:
        """Whether each state of ``x`` (shape ``(m, n)``) lies in a proven cell (closed cells)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if not self.verified or not self.raster:
            return np.zeros(x.shape[0], dtype=bool)
        lo, hi = (torch.tensor(b, dtype=F64) for b in (self.region_lower, self.region_upper))
        edges = _edges(lo, hi, self.raster[0])  # the proof's own edges: the answer is exact
        xt = torch.as_tensor(x, dtype=F64)
        inside = ((xt >= lo) & (xt <= hi)).all(1)
        idx = [(torch.searchsorted(e, xt[:, d].contiguous(), right=True) - 1).clamp(0, self.raster[0] - 1)
               for d, e in enumerate(edges)]  # e[idx] <= x (< e[idx + 1] inside the region)
        hit = torch.as_tensor(self.raster_mask())[tuple(idx)]
        return (inside & hit).numpy()

    def statement(self) -> str:
        if not self.verified:
            return f"basin: not computed ({self.reason})."
        box = ", ".join(f"[{a:.6g}, {b:.6g}]" for a, b in zip(self.region_lower, self.region_upper, strict=True))
        grid = " x ".join(map(str, self.raster))
        if self.proven_cells == 0:
            return (f"Basin: no cell of the region {box} (dyadic blocks of a {grid} raster, {self.bounded_cells} "
                    f"bounded) was proven to enter Omega = {{V <= {self.level:.6g}}}: the basin adds nothing "
                    f"to Omega. Search: {self.stop}.")
        return (f"Basin VERIFIED by sound bound propagation (not sampled): U, the union of {self.proven_cells} "
                f"cells of the region {box} (dyadic blocks of a {grid} raster), each proven to be mapped by the "
                f"closed loop, within {self.horizon} steps that keep the state and input constraints, into "
                f"Omega = {{V <= {self.level:.6g}}} or into cells proven before it. Hence every trajectory from U "
                f"satisfies the state and input constraints at every step, enters Omega within {self.steps} "
                f"steps, and then follows Omega's certificate: U lies in the region of attraction. U covers "
                f"{self.cell_fraction:.4g} of the region (exact); U together with Omega about "
                f"{self.volume_fraction:.4g} (Monte Carlo estimate, standard error {self.volume_stderr:.2g}). "
                f"Search: {self.stop}.")

    @classmethod
    def from_dict(cls, d: dict) -> BasinCertificate:
        """The certificate back from :meth:`to_dict`'s (JSON) form; the statement is derived, not read."""
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k != "statement"})

    def to_dict(self) -> dict:
        d = asdict(self)
        d["statement"] = self.statement()
        return d


def _edges(lo: torch.Tensor, hi: torch.Tensor, R: int) -> list[torch.Tensor]:
    """Raster edges per dimension; the last one is the region's upper bound exactly."""
    out = []
    for d in range(lo.numel()):
        e = lo[d] + (hi[d] - lo[d]) * torch.arange(R + 1, dtype=F64) / R
        e[-1] = hi[d]
        out.append(e)
    return out


def _bound(cl, Vm, blo: torch.Tensor, bhi: torch.Tensor, *, level: float, horizon: int, input_box, state_box,
           chunk: int, deadline: float | None = None) -> dict[str, torch.Tensor]:
    """Sound bounds of ``horizon`` closed-loop steps from the cells ``blo <= x <= bhi`` (shape ``(m, n)``).

    Returns ``inside`` (``V <= level`` on the whole cell), ``enters`` (for some ``j <= horizon``,
    ``V(x_j) <= level`` on the whole cell, with the constraints proven before), and for each
    ``j = 1 .. horizon`` (second axis) ``valid`` (the inputs ``u_0 .. u_{j-1}`` and the states
    ``x_1 .. x_{j-1}`` proven inside their boxes) and the box ``F_lo <= x_j <= F_hi``. The steps
    compose the bounds symbolically in the cell's variable. Past ``deadline`` (``time.perf_counter``)
    it stops between chunks: the results then cover the first cells only.
    """
    keys = ("inside", "enters", "valid", "F_lo", "F_hi")
    xmin, xmax = state_box
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    for s in range(0, blo.shape[0], chunk):
        if deadline is not None and s > 0 and time.perf_counter() > deadline:
            break
        a, b = blo[s:s + chunk], bhi[s:s + chunk]
        centre = 0.5 * (a + b)
        xb = LinBounds.cells(centre, up(torch.maximum(b - centre, centre - a)))
        inside = Vm.bounds(xb).concretize()[1][0] <= level
        valid = torch.ones(a.shape[0], dtype=torch.bool)
        enters = torch.zeros(a.shape[0], dtype=torch.bool)
        vs, los, his = [], [], []
        for _ in range(horizon):
            _, u, xb = cl.step(xb)
            if input_box is not None:
                ulo, uhi = (z.t() for z in u.concretize())
                valid = valid & (ulo >= input_box[0]).all(1) & (uhi <= input_box[1]).all(1)
            enters |= valid & (Vm.bounds(xb).concretize()[1][0] <= level)
            flo, fhi = (z.t() for z in xb.concretize())
            vs.append(valid)
            los.append(flo)
            his.append(fhi)
            valid = valid & (flo >= xmin).all(1) & (fhi <= xmax).all(1)
        vals = (inside, enters, torch.stack(vs, 1), torch.stack(los, 1), torch.stack(his, 1))
        for k, v in zip(keys, vals, strict=True):
            parts[k].append(v)
    return {k: torch.cat(v) for k, v in parts.items()}


class _Raster:
    """The proven blocks on the finest grid and the summed-area table of the coverage test."""

    def __init__(self, edges: list[torch.Tensor]):
        self.edges = edges
        self.R = edges[0].numel() - 1
        self.n = len(edges)
        self.mask = torch.zeros((self.R,) * self.n, dtype=torch.bool)

    def mark(self, ilo: torch.Tensor, size: int) -> None:
        """Set the blocks ``[ilo, ilo + size)`` (shape ``(m, n)``, all of one size)."""
        if ilo.shape[0] == 0:
            return
        g = self.R // size
        coarse = torch.zeros((g,) * self.n, dtype=torch.bool)
        coarse[tuple((ilo // size).T)] = True
        for d in range(self.n):
            coarse = coarse.repeat_interleave(size, dim=d)
        self.mask |= coarse

    def table(self) -> torch.Tensor:
        S = self.mask.to(torch.int64)
        for d in range(self.n):
            S = S.cumsum(d)
        return torch.nn.functional.pad(S, (1, 0) * self.n)

    def covered(self, S: torch.Tensor, flo: torch.Tensor, fhi: torch.Tensor) -> torch.Tensor:
        """Whether the boxes ``[flo, fhi]`` lie in the union of the marked blocks (exact comparisons)."""
        lo_i, hi_i, ok = [], [], torch.ones(flo.shape[0], dtype=torch.bool)
        for d, e in enumerate(self.edges):
            a = torch.searchsorted(e, flo[:, d].contiguous(), right=True) - 1   # e[a] <= flo
            b = torch.searchsorted(e, fhi[:, d].contiguous(), right=False)      # e[b] >= fhi
            ok &= (a >= 0) & (b <= self.R) & (b > a)
            lo_i.append(a.clamp(0, self.R))
            hi_i.append(b.clamp(0, self.R))
        total = torch.zeros(flo.shape[0], dtype=torch.int64)
        for corner in range(2 ** self.n):  # inclusion-exclusion over the 2^n corners
            idx, sign = [], 1
            for d in range(self.n):
                if corner >> d & 1:
                    idx.append(lo_i[d])
                    sign = -sign
                else:
                    idx.append(hi_i[d])
            total += sign * S[tuple(idx)]
        need = torch.ones(flo.shape[0], dtype=torch.int64)
        for d in range(self.n):
            need *= (hi_i[d] - lo_i[d])
        return ok & (total == need)


def check_raster(n: int, raster: int | None) -> None:
    """Raise ``ValueError`` early for a ``basin_raster`` :func:`basin_cells` would refuse."""
    _grids(n, raster)


def _converging(simulate, centres: torch.Tensor) -> torch.Tensor:
    return simulate(centres) if simulate is not None else torch.ones(centres.shape[0], dtype=torch.bool)


def _grids(n: int, raster: int | None) -> tuple[int, int]:
    """``(coarse, raster)``: the first grid and the finest one, cells per dimension (see :func:`basin_cells`)."""
    coarse = {1: 256, 2: 64, 3: 16, 4: 8}.get(n, 4)
    if raster is None:
        raster = coarse
        while (2 * raster) ** n <= 2 ** 20:
            raster *= 2
        return coarse, raster
    if isinstance(raster, bool) or not isinstance(raster, int) or raster < 1:
        raise ValueError(f"basin_raster: expected an integer >= 1, got {raster!r}")
    coarse = min(coarse, raster)
    if raster % coarse or (raster // coarse) & (raster // coarse - 1):
        raise ValueError(f"basin_raster: expected {coarse} times a power of two (cells per dimension for "
                         f"nx = {n}), got {raster}")
    if raster ** n > 2 ** 26:
        raise ValueError(f"basin_raster: {raster}^{n} cells exceed the limit 2^26")
    return coarse, raster


def basin_cells(cl, Vm, level: float, lower: torch.Tensor, upper: torch.Tensor, *, input_box=None,
                state_box=None, horizon: int = 1, raster: int | None = None, time_limit: float | None = 60.0,
                max_cells: int = 4_000_000, chunk: int = 4096, simulate=None) -> dict:
    """The proven cells of the region ``[lower, upper]`` (module doc); raw result for :func:`verify_basin`.

    Parameters
    ----------
    cl : ClosedLoopModel or NonlinearClosedLoopModel
    Vm : ICNNModel or QuadraticModel
    level : float
        A verified level ``c`` of ``V``.
    lower, upper : Tensor, shape (n,)
        The region, inside the state box.
    input_box : (Tensor, Tensor), optional
        Input bounds to prove (``None``: the saturation guarantees them).
    state_box : (Tensor, Tensor), optional
        The state constraints the intermediate states of a macro step must meet (default: the region).
    horizon : int
        Closed-loop steps composed per cell: a cell is proven when, for some ``j <= horizon``, its
        ``j``-th state lies in ``Omega`` or in proven cells, with every input and intermediate state
        before it proven inside its box. More steps help where one step moves a state less than a
        cell's width (a small time step).
    raster : int, optional
        Cells per dimension of the finest grid: a power-of-two multiple of the first grid's
        (``256, 64, 16, 8, 4`` cells per dimension for ``n = 1, 2, 3, 4, >= 5``, or ``raster`` if
        smaller). Default: the largest with at most ``2^20`` cells in all.
    simulate : callable, optional
        ``simulate(centres) -> bool tensor``: which failing cells are worth splitting.
    """
    t0 = time.perf_counter()
    n = lower.numel()
    coarse, raster = _grids(n, raster)
    edges = _edges(lower, upper, raster)
    R = _Raster(edges)
    grid = torch.stack(torch.meshgrid(*[torch.arange(coarse)] * n, indexing="ij"), -1).reshape(-1, n)
    size = raster // coarse
    pending: list[dict] = []   # per block size: index lows, image boxes, not yet proven
    bounded, proven, steps, stop = 0, 0, 0, "fixed_point"
    new = grid * size
    while True:
        if bounded and time_limit is not None and time.perf_counter() - t0 > time_limit:
            stop = "time_limit"
            break
        if bounded + new.shape[0] > max_cells:  # the first cells only, then stop
            stop, new = "cell_limit", new[:max_cells - bounded]
            if new.shape[0] == 0:
                break
        blo = torch.stack([edges[d][new[:, d]] for d in range(n)], 1)
        bhi = torch.stack([edges[d][new[:, d] + size] for d in range(n)], 1)
        b = _bound(cl, Vm, blo, bhi, level=level, horizon=horizon, input_box=input_box,
                   state_box=state_box or (lower, upper), chunk=chunk,
                   deadline=None if time_limit is None else t0 + time_limit)
        if b["inside"].shape[0] < new.shape[0]:  # the deadline passed: the bounded cells only
            stop = "time_limit"
            new, blo, bhi = new[:b["inside"].shape[0]], blo[:b["inside"].shape[0]], bhi[:b["inside"].shape[0]]
        bounded += new.shape[0]
        first = b["inside"] | b["enters"]
        R.mark(new[first], size)
        proven += int(first.sum())
        steps = max(steps, horizon * int(bool(b["enters"].any())))
        keep = b["valid"].any(1) & ~first
        pending.append({"ilo": new[keep], "size": size, "valid": b["valid"][keep], "F_lo": b["F_lo"][keep],
                        "F_hi": b["F_hi"][keep], "centre": (0.5 * (blo + bhi))[keep]})
        rounds = _fixed_point(R, pending)
        proven += rounds[1]
        steps += horizon * rounds[0]
        if size == 1 or stop != "fixed_point":
            break
        last = pending[-1]
        split = _converging(simulate, last["centre"]) if last["ilo"].shape[0] else torch.zeros(0, dtype=torch.bool)
        parents = last["ilo"][split]
        pending[-1] = {k: (v[~split] if isinstance(v, torch.Tensor) else v) for k, v in last.items()}
        size //= 2
        offs = torch.stack(torch.meshgrid(*[torch.arange(2)] * n, indexing="ij"), -1).reshape(-1, n) * size
        new = (parents[:, None, :] + offs[None]).reshape(-1, n)
        if new.shape[0] == 0:
            break
    mask = R.mask.numpy()
    return {"mask": mask, "raster": raster, "coarse": coarse, "proven": proven, "bounded": bounded,
            "steps": steps, "stop": stop, "seconds": time.perf_counter() - t0,
            "cell_fraction": float(mask.mean())}


def _fixed_point(R: _Raster, pending: list[dict]) -> tuple[int, int]:
    """Jacobi rounds until no pending cell is proven: ``(rounds that proved something, cells proven)``."""
    rounds, added = 0, 0
    while True:
        S = R.table()
        hits = [_hits(R, S, p) for p in pending]
        if not any(bool(h.any()) for h in hits):
            return rounds, added
        rounds += 1
        for p, h in zip(pending, hits, strict=True):
            if bool(h.any()):
                R.mark(p["ilo"][h], p["size"])
                added += int(h.sum())
                for k in ("ilo", "valid", "F_lo", "F_hi", "centre"):
                    p[k] = p[k][~h]


def _hits(R: _Raster, S: torch.Tensor, p: dict) -> torch.Tensor:
    """Pending cells with some ``x_j``'s box covered by proven cells, the constraints before it proven."""
    m, h, n = p["F_lo"].shape
    cov = R.covered(S, p["F_lo"].reshape(-1, n), p["F_hi"].reshape(-1, n)).reshape(m, h)
    return (cov & p["valid"]).any(1)


def simulated(problem, policy, lyapunov, level: float, *, steps: int = 200):
    """``simulate`` for :func:`basin_cells`: the float64 closed loop from each centre stays in the
    state box and reaches ``V <= level`` within ``steps`` (a heuristic: it decides nothing)."""
    import copy

    pol = copy.deepcopy(policy).double().eval()
    plant = copy.deepcopy(problem.plant).double()
    V = copy.deepcopy(lyapunov).double().eval() if isinstance(lyapunov, torch.nn.Module) else None
    P = None if V is not None else torch.as_tensor(np.asarray(lyapunov, dtype=float), dtype=F64)
    lo, hi = problem.state_set.lower.to(F64), problem.state_set.upper.to(F64)

    def value(x):
        return V(x) if V is not None else ((x @ P) * x).sum(-1)

    def run(x: torch.Tensor) -> torch.Tensor:
        alive = torch.ones(x.shape[0], dtype=torch.bool)
        done = torch.zeros(x.shape[0], dtype=torch.bool)
        with torch.no_grad():
            for _ in range(steps):
                done |= alive & (value(x) <= level)
                x = plant.step(x, pol.first_action(x))
                alive &= ((x >= lo) & (x <= hi)).all(1) & torch.isfinite(x).all(1)
                if bool((done | ~alive).all()):
                    break
        return done

    return run


def encode_mask(mask: np.ndarray) -> str:
    return base64.b64encode(np.packbits(mask.reshape(-1)).tobytes()).decode("ascii")
