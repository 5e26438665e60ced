"""The verifier's branch and bound sharded over worker processes: a process pool or a Ray cluster.

:func:`sharded_search_level` runs the serial refinement
(:func:`~nldpc.certificates.search._refine`) until ``8 * workers`` cells are open, deals them
round-robin in key order into one shard per worker (so that each shard gets a like share of low
and high keys; all shards run at once, so that under a cell or time limit every one of them is
refined lowest key first, as the serial search would) and runs the same loop on each shard in a
worker, from the refuted level known at the split. The shards share two numbers through a small
shared object, polled once a round: the smallest refuted level (a counterexample in one shard
lowers every shard's goal: early refutation) and the cells bounded by all of them (for
``max_cells``). The merge is exact bookkeeping: the proven bound is the minimum of the shards'
bounds and of what the warm-up dropped, the refuted level the minimum, counterexamples and the
ball's cells are gathered; then the same workers tighten the ball's image on shares of the ball's
cells to the merged level (each cell is refined on its own, so this is the serial tightening's
work dealt out), and this process finishes what a share's budget left. Every shard's bound is
sound for its cells, the shards partition the open cells, so the merged bound is sound; the search
stops on the same rules, so the verdict and the levels of a search that converges (or settles its
target) agree with the serial search's up to its ``rtol`` (which cells are refined in which order
differs, hence not bit for bit); one stopped by the cell or time limit has a sound bound that can
differ by more.

Backends: a :class:`concurrent.futures.ProcessPoolExecutor` with the ``"forkserver"`` start method
(``"spawn"`` where there is none; never a fork of a process holding torch's thread pools; as with
any of these, a script that searches needs the ``if __name__ == "__main__":`` guard) and a
``multiprocessing`` array as the shared object; or Ray (``ray`` extra), the shards as tasks and
the shared object an actor. The models travel pickled (the pool) or with Ray's serializer; a
closed loop that the standard pickle cannot carry (a traced nonlinear plant) makes the pool run
the search serially instead, with the reason recorded in ``backend``: the serial search is the
one-worker case of the same search, so nothing about the result changes but the time.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import inspect
import multiprocessing as mp
import pickle
import time
import warnings
from dataclasses import dataclass

import torch

from .search import INF, SearchResult, _finish, _Frontier, _refine, _Search, _start, _tighten_inner, search_level

__all__ = ["sharded_search_level", "ray_session"]

_PER_WORKER = 1  # shards per worker: more would queue, and a queued shard gets no cells under a limit
_WORKER: dict = {}  # a pool worker's models and shared array, set once by its initializer
_RAY_HINT = "the ray backend needs Ray: pip install 'nldpc[ray]'"


@dataclass(frozen=True)
class _Problem:
    """What a worker needs to rebuild the search (:class:`~nldpc.certificates.search._Search`)."""

    cl: object
    V: object
    lo: torch.Tensor
    hi: torch.Tensor
    exempt: float
    margin: float
    input_box: tuple | None
    state_box: tuple | None

    @classmethod
    def of(cls, S: _Search) -> _Problem:
        return cls(S.cl, S.V, S.lo, S.hi, S.r, S.margin, S.input_box, S.state_box)

    def search(self) -> _Search:
        return _Search(self.cl, self.V, self.lo, self.hi, exempt=self.exempt, margin=self.margin,
                       input_box=self.input_box, state_box=self.state_box)


@dataclass(frozen=True)
class _ShardResult:
    status: str
    frontier: _Frontier  # the shard's 20 lowest open cells; ``dropped`` carries its whole bound
    settled_V: torch.Tensor  # the records of the running max of sup dV, in increasing V_lo
    settled_dV: torch.Tensor
    cells: int
    cpu: float  # the shard's CPU seconds in its worker


class _Shared:
    """Best refuted level and cells per shard: ``[level, cells_0, ..., cells_{K-1}]``."""

    def __init__(self, arr, base: int):
        self.arr, self.base = arr, base

    def post(self, shard: int, level: float, cells: int) -> tuple[float, int]:
        with self.arr.get_lock():
            a = self.arr
            if level < a[0]:
                a[0] = level
            a[1 + shard] = cells
            return a[0], self.base + int(sum(a[1:]))

    def view(self) -> tuple[float, int]:
        with self.arr.get_lock():
            return self.arr[0], self.base + int(sum(self.arr[1:]))


class _RayShared:
    """The Ray actor behind the shared numbers (created with ``num_cpus=0``: it takes no worker's CPU)."""

    def __init__(self, level: float, shards: int, base: int):
        self.level, self.cells, self.base = level, [0] * shards, base

    def post(self, shard: int, level: float, cells: int) -> tuple[float, int]:
        self.level = min(self.level, level)
        self.cells[shard] = cells
        return self.view()

    def view(self) -> tuple[float, int]:
        return self.level, self.base + sum(self.cells)


class _Link:
    """A shard's view of the shared numbers (the ``shared`` of :func:`_refine`)."""

    def __init__(self, shard: int, post):
        self.shard, self._post = shard, post

    def exchange(self, level: float, cells: int) -> tuple[float, int]:
        return self._post(self.shard, level, cells)


def _records(v: list, d: list) -> tuple[torch.Tensor, torch.Tensor]:
    """``(V_lo, sup dV)`` of the settled cells where the running max of ``sup dV`` (in increasing
    ``V_lo``) grows: ``max{dV : V_lo < c}`` is the same over these as over all of them."""
    if not v:
        return torch.zeros(0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64)
    sv, sd = torch.cat(v), torch.cat(d)
    order = torch.argsort(sv, stable=True)
    sv, sd = sv[order], sd[order]
    run = torch.cummax(sd, 0).values
    grow = torch.ones_like(run, dtype=torch.bool)
    grow[1:] = run[1:] > run[:-1]
    return sv[grow], sd[grow]


def _run_shard(problem: _Problem, fr: _Frontier, link: _Link, opts: dict, deadline: float) -> _ShardResult:
    """One shard: the serial loop on its cells; ``deadline`` is wall-clock (``time.time``) seconds."""
    torch.set_num_threads(1)
    cpu = time.process_time()
    S = problem.search()
    left = deadline - time.time() if deadline < INF else INF
    status = _refine(S, fr, t0=time.perf_counter(), shared=link, **{**opts, "time_limit": max(left, 0.0)})
    link.exchange(fr.c_hi, S.cells)
    allk = torch.cat([fr.key, fr.stuck_key])
    order = torch.argsort(allk)[:20]
    top = _Frontier.of(torch.cat([fr.lo, fr.stuck_lo])[order], torch.cat([fr.hi, fr.stuck_hi])[order], allk[order],
                       c_hi=fr.c_hi, cexs=sorted(fr.cexs, key=lambda c: c.level)[:10])
    top.dropped, top.inner = fr.bound(), fr.inner
    sv, sd = _records(S.settled_V, S.settled_dV)
    return _ShardResult(status, top, sv, sd, S.cells, time.process_time() - cpu)


def _pool_init(payload: bytes, arr, base: int) -> None:
    torch.set_num_threads(1)
    _WORKER["problem"] = pickle.loads(payload)
    _WORKER["shared"] = _Shared(arr, base)


def _pool_shard(index: int, fr: _Frontier, opts: dict, deadline: float) -> _ShardResult:
    return _run_shard(_WORKER["problem"], fr, _Link(index, _WORKER["shared"].post), opts, deadline)


def _ray_shard(problem: _Problem, index: int, fr: _Frontier, opts: dict, deadline: float, actor) -> _ShardResult:
    import ray

    return _run_shard(problem, fr, _Link(index, lambda *a: ray.get(actor.post.remote(*a))), opts, deadline)


@contextlib.contextmanager
def ray_session(address: str | None, workers: int = 1):
    """Ray connected for the block: ``"auto"`` (a running cluster, else a new local one),
    ``"local"`` (a new local cluster with ``workers`` CPUs, or all when ``workers == 1``) or an
    address. A session that was already connected is used as it is; one started here is shut
    down afterwards. Yields the ``ray`` module (``None`` for ``address=None``: nothing to do)."""
    if address is None:
        yield None
        return
    try:
        import ray
    except ImportError:
        raise ImportError(f"ray={address!r}: {_RAY_HINT}") from None
    if ray.is_initialized():
        yield ray
        return
    if address == "local":
        ray.init(address="local", num_cpus=workers if workers > 1 else None, include_dashboard=False,
                 object_store_memory=200 * 2**20, log_to_driver=False)
    else:
        ray.init(address=None if address == "auto" else address, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def check_workers(workers, ray) -> None:
    """Refuse a bad ``workers`` or ``ray`` option (before any work)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    if ray is not None and (not isinstance(ray, str) or not ray):
        raise ValueError(f"ray: expected None, 'auto', 'local' or a cluster address, got {ray!r}")


def sharded_search_level(cl, V, lo, hi, *, workers: int = 1, ray: str | None = None, progress=None,
                         **kwargs) -> SearchResult:
    """:func:`~nldpc.certificates.search.search_level` over ``workers`` shards (see the module docstring).

    Parameters
    ----------
    cl, V, lo, hi, progress, **kwargs
        As for :func:`~nldpc.certificates.search.search_level` (keyword-only options).
    workers : int, keyword-only
        Worker processes; ``1`` (default) without ``ray``: exactly the serial ``search_level``. With
        ``ray``, ``1`` means one shard per CPU of the cluster.
    ray : str, optional, keyword-only
        Run the shards as Ray tasks: ``"auto"`` (a running cluster, else a new local one),
        ``"local"`` (a new local cluster with ``workers`` CPUs) or a cluster address. Needs the
        ``ray`` extra.

    Returns
    -------
    SearchResult
        With ``backend`` and ``workers`` saying how it ran.
    """
    check_workers(workers, ray)
    if workers == 1 and ray is None:
        return search_level(cl, V, lo, hi, progress=progress, **kwargs)
    S, fr, t0, opts, inner_time = _start(cl, V, lo, hi, **{"input_box": None, "state_box": None,
                                                           **_SEARCH_DEFAULTS, **kwargs})
    status, backend, used = sharded_refine(S, fr, t0=t0, progress=progress, workers=workers, ray=ray,
                                           inner_time=inner_time, **opts)
    return _finish(S, fr, status, t0=t0, inner_time=inner_time, backend=backend, workers=used, **opts)


_SEARCH_DEFAULTS = {k: v.default for k, v in inspect.signature(search_level).parameters.items()
                    if v.kind is v.KEYWORD_ONLY and v.default is not inspect.Parameter.empty and k != "progress"}


def _deal(fr: _Frontier, shards: int, c_hi: float) -> list[_Frontier]:
    """The open cells of ``fr``, round-robin in key order: shards with like key distributions."""
    order = torch.argsort(fr.key, stable=True)
    return [_Frontier.of(fr.lo[order[j::shards]], fr.hi[order[j::shards]], fr.key[order[j::shards]], c_hi=c_hi)
            for j in range(shards)]


def _merge(S: _Search, fr: _Frontier, results: list[_ShardResult], target) -> str:
    """Fold the shards' results into ``fr`` and ``S``; the status of the whole search."""
    parts = [r.frontier for r in results]
    fr.lo, fr.hi, fr.key = (torch.cat([getattr(p, a) for p in parts]) for a in ("lo", "hi", "key"))
    fr.dropped = min([fr.dropped] + [p.dropped for p in parts])
    fr.c_hi = min([fr.c_hi] + [p.c_hi for p in parts])
    for p in parts:
        fr.cexs += p.cexs
        fr.inner += p.inner
    for r in results:
        S.cells += r.cells
        S.worker_cpu += r.cpu
        S.settled_V.append(r.settled_V)
        S.settled_dV.append(r.settled_dV)
    c_lo = fr.bound()
    statuses = {r.status for r in results}
    if target is not None and c_lo > target:
        return "target_verified"
    if target is not None and fr.c_hi <= target:
        return "target_refuted"
    for s in ("time_limit", "cell_limit"):
        if s in statuses:
            return s
    return "converged"


def _payload(S: _Search) -> bytes | str:
    """The pickled search problem, or why the standard pickle cannot carry it."""
    try:
        return pickle.dumps(_Problem.of(S))
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        return f"the closed loop does not pickle for worker processes ({exc})"


def sharded_refine(S: _Search, fr: _Frontier, *, t0: float, workers: int, ray: str | None, progress=None,
                   inner_time: float = INF, **opts) -> tuple[str, str, int]:
    """The refinement of :func:`~nldpc.certificates.search.search_level` over ``workers`` shards.

    Returns ``(status, backend, workers)``; ``fr`` and ``S`` hold the merged result. A search that
    ends before ``8 * workers`` cells are open never starts a worker. After the merge the same
    workers tighten the ball's image (:func:`~nldpc.certificates.search._tighten_inner`) on their
    share of the ball's cells, to the merged level: the cells are refined each on its own, so this
    is the serial tightening's work dealt out; the parent's pass in ``_finish`` then finds them
    done (or goes on where a share stopped at its time or cell budget).
    """
    if ray is not None:
        with ray_session(ray, workers) as rt:
            if workers == 1:
                workers = max(1, int(rt.cluster_resources().get("CPU", 1)))
            status = _refine(S, fr, t0=t0, progress=progress, split_at=8 * workers, **opts)
            if status != "split":
                return status, "ray (ended before the split)", workers
            status = _run_ray(rt, S, fr, t0=t0, shards=_PER_WORKER * workers, progress=progress, opts=opts,
                              inner_time=inner_time)
            return status, "ray", workers
    status = _refine(S, fr, t0=t0, progress=progress, split_at=8 * workers, **opts)
    if status != "split":
        return status, "process pool (ended before the split)", workers
    payload = _payload(S)
    if isinstance(payload, str):
        warnings.warn(f"workers={workers}: {payload}; running the search serially (the same search, one "
                      "worker; the ray backend's serializer can carry it)", RuntimeWarning, stacklevel=3)
        return _refine(S, fr, t0=t0, progress=progress, **opts), f"serial ({payload})", 1
    status = _run_pool(payload, S, fr, t0=t0, workers=workers, progress=progress, opts=opts, inner_time=inner_time)
    return status, "process pool", workers


def _deadline(t0: float, time_limit: float) -> float:
    return time.time() + (time_limit - (time.perf_counter() - t0)) if time_limit < INF else INF


def _report(progress, t0: float, bound: float, shared_view, shards: list[_Frontier]):
    """Progress while the shards run: the bound at the split (sound, if stale), the shared numbers."""
    if progress is not None:
        level, cells = shared_view()
        progress(time.perf_counter() - t0, bound, level, sum(int(s.key.numel()) for s in shards), cells)


def _run_pool(payload: bytes, S: _Search, fr: _Frontier, *, t0: float, workers: int, progress, opts: dict,
              inner_time: float) -> str:
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])  # the server imports torch once; each worker forks from it
    else:
        ctx = mp.get_context("spawn")
    arr = ctx.Array("d", [fr.c_hi] + [0.0] * (_PER_WORKER * workers))
    shared = _Shared(arr, S.cells)
    shards, bound = _deal(fr, _PER_WORKER * workers, fr.c_hi), fr.bound()
    fr.lo, fr.hi, fr.key = fr.lo[:0], fr.hi[:0], fr.key[:0]  # all dealt out; stuck and dropped stay here
    deadline, every = _deadline(t0, opts["time_limit"]), float(getattr(progress, "every", 10.0))
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pool_init,
                                initargs=(payload, arr, S.cells)) as pool:
        futs = [pool.submit(_pool_shard, j, s, opts, deadline) for j, s in enumerate(shards)]
        while cf.wait(futs, timeout=every).not_done:
            _report(progress, t0, bound, shared.view, shards)
        status = _merge(S, fr, [f.result() for f in futs], opts["target"])
        jobs = _inner_jobs(fr, workers, inner_time, opts)
        if jobs:
            _gather_inner(S, fr, [f.result() for f in [pool.submit(_pool_tighten, *job) for job in jobs]])
    return status


def _run_ray(rt, S: _Search, fr: _Frontier, *, t0: float, shards: int, progress, opts: dict, inner_time: float) -> str:
    actor = rt.remote(num_cpus=0)(_RayShared).remote(fr.c_hi, shards, S.cells)
    task = rt.remote(num_cpus=1)(_ray_shard)
    problem = rt.put(_Problem.of(S))
    parts, bound = _deal(fr, shards, fr.c_hi), fr.bound()
    fr.lo, fr.hi, fr.key = fr.lo[:0], fr.hi[:0], fr.key[:0]
    deadline, every = _deadline(t0, opts["time_limit"]), float(getattr(progress, "every", 10.0))
    refs = [task.remote(problem, j, s, opts, deadline, actor) for j, s in enumerate(parts)]
    while rt.wait(refs, num_returns=len(refs), timeout=every)[1]:
        _report(progress, t0, bound, lambda: rt.get(actor.view.remote()), parts)
    results = rt.get(refs)
    rt.kill(actor)
    status = _merge(S, fr, results, opts["target"])
    jobs = _inner_jobs(fr, shards, inner_time, opts)
    if jobs:
        tighten = rt.remote(num_cpus=1)(_tighten_part)
        _gather_inner(S, fr, rt.get([tighten.remote(problem, *job) for job in jobs]))
    return status


def _inner_jobs(fr: _Frontier, parts: int, inner_time: float, opts: dict) -> list[tuple]:
    """The ball's settled cells in ``parts`` shares (round-robin by their bound of ``V(F(x))``,
    highest first) with the merged level, the deadline and a share of ``max_cells``."""
    level = fr.bound()
    if not (opts["check_inner"] and fr.inner and level < INF):
        return []
    v, vf, lo, hi = (torch.cat(c) for c in zip(*fr.inner, strict=True))
    order = torch.argsort(vf, descending=True, stable=True)
    deadline = time.time() + inner_time if inner_time < INF else INF
    return [(tuple(t[order[j::parts]] for t in (v, vf, lo, hi)), level, deadline, opts["batch"],
             max(1, opts["max_cells"] // parts)) for j in range(parts)]


def _tighten_part(problem: _Problem, part: tuple, level: float, deadline: float, batch: int, max_cells: int):
    """A worker's share of the ball's tightening: ``((V_lo, VF_hi, lo, hi), cells, CPU seconds)``."""
    torch.set_num_threads(1)
    cpu = time.process_time()
    S = problem.search()
    left = deadline - time.time() if deadline < INF else INF
    out = _tighten_inner(S, *part, level, deadline=time.perf_counter() + max(left, 0.0), batch=batch,
                         max_cells=max_cells)
    return out, S.cells, time.process_time() - cpu


def _pool_tighten(part: tuple, level: float, deadline: float, batch: int, max_cells: int):
    return _tighten_part(_WORKER["problem"], part, level, deadline, batch, max_cells)


def _gather_inner(S: _Search, fr: _Frontier, results: list) -> None:
    fr.inner = [r[0] for r in results]
    for _, cells, cpu in results:
        S.cells += cells
        S.tightened += cells  # the parent's pass gets only what is left of max_cells
        S.worker_cpu += cpu
