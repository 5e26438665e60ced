"""The verifier's branch and bound with its cell bounds computed on worker processes: a process pool or Ray.

:func:`sharded_search_level` runs the serial search (:func:`~nldpc.certificates.search.search_level`:
the same rounds, the same frontier, the same ball tightening for condition (d)) in this process,
and hands every large batch of cells it bounds (the children of a round, the ball's cells split by
the tightening together with their probe points, the probes) to a :class:`_Farm`: the batch is cut
into contiguous shares of whole ``_CHUNK``-row chunks, sized by each process's measured speed,
``workers - 1`` long-lived workers bound one share each while this process bounds the last, and
the shares are joined in order. :func:`~nldpc.certificates.search.bound_cells`
bounds every chunk on its own, so each cell gets the very bits the serial search gives it: the
sharded search *is* the serial search (cells, levels, counterexamples, ball image, status under a
cell limit), whatever the number of workers; only a wall-clock ``time_limit`` can stop it at
another round. Soundness is the serial search's.

Why this split of the work: bounding cells is nearly all of a verification's time (the frontier's
bookkeeping, splitting and the counterexample checks stay here and are cheap), a round of the
default ``batch`` has 8192 children (8 chunks: 4 per worker with 2), and what travels per round is
the cells' corners and their bounds (a few hundred kB), never the models: each worker gets the
closed loop and ``V`` once, when it starts. Batches of one chunk or less (early rounds, the
counterexample checks) are bounded here.

Backends: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers - 1`` processes with the
``"forkserver"`` start method (``"spawn"`` where there is none; never a fork of a process holding
torch's thread pools; as with any of these, a script that searches needs the
``if __name__ == "__main__":`` guard), the models pickled once into its initializer; or Ray
(``ray`` extra): ``workers - 1`` actors of one CPU each, the models put once in the object store.
A closed loop that the standard pickle cannot carry (a traced nonlinear plant) makes the pool run
the search serially instead, with the reason recorded in ``backend``; Ray's serializer carries it.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import inspect
import multiprocessing as mp
import pickle
import threading
import time
import warnings
from collections.abc import Callable, Iterator

import numpy as np
import torch

from .search import _CHUNK, SearchResult, _finish, _refine, _start, bound_cells, search_level

__all__ = ["sharded_search_level", "ray_session"]

_WORKER: dict = {}  # a pool worker's models, set once by its initializer
_RAY_HINT = "the ray backend needs Ray: pip install 'nldpc[ray]'"


def _shares(rows: int, parts: int, chunk: int = _CHUNK, weights: list[float] | None = None) -> list[tuple[int, int]]:
    """``[a, b)`` row ranges of at most ``parts`` contiguous shares of whole ``chunk``-row chunks
    (the last one takes the partial chunk), sized in proportion to ``weights`` (default: as even in
    chunks as they can be); every share has at least one chunk."""
    chunks = -(-rows // chunk)
    k = max(1, min(parts, chunks))
    if weights is None or k < parts:
        cuts = [i * chunks // k for i in range(k + 1)]
    else:
        total, acc, cuts = float(sum(weights)), 0.0, [0]
        for i, w in enumerate(weights[:-1], start=1):
            acc += w
            cuts.append(min(max(round(acc / total * chunks), cuts[-1] + 1), chunks - (k - i)))
        cuts.append(chunks)
    cuts = [min(rows, c * chunk) for c in cuts]
    return [(cuts[i], cuts[i + 1]) for i in range(k)]


def _bound_shares(cl, V, shares: list[tuple[np.ndarray, np.ndarray, bool]], chunk: int, margin: float | None = None
                  ) -> tuple[list[dict], float]:
    """A worker's task: the bounds of each of its shares (numpy arrays: what travels) and the CPU
    seconds they took."""
    cpu = time.process_time()
    out = [{k: v.numpy() for k, v in bound_cells(cl, V, torch.from_numpy(lo), torch.from_numpy(hi), points=points,
                                                  chunk=chunk, margin=margin).items()} for lo, hi, points in shares]
    return out, time.process_time() - cpu


class _Farm:
    """Bounds batches of cells in shares: ``submit(j, shares, chunk)`` starts remote worker ``j`` on
    its list of ``(lo, hi, points)`` shares (one task) and returns a handle, ``collect(handle) ->
    (bounds, cpu)`` waits for it; the last share of every batch is bounded here, while the others
    run. ``cpu``: the workers' CPU seconds."""

    def __init__(self, cl, V, remote: int, submit: Callable, collect: Callable, ready: Callable | None = None):
        self.cl, self.V, self.remote = cl, V, remote
        self.submit, self.collect = submit, collect
        self._ready = ready  # ready(j): has worker j started (non-blocking); None: all have
        self.started = [ready is None] * remote
        self.cpu = 0.0
        self.batches = 0  # farm calls dealt out to the workers
        self.speed = [1.0] * (remote + 1)  # rows per second of each worker and of this process (last)
        self._measured = [False] * (remote + 1)

    def _learn(self, rows: list[int], seconds: list[float]) -> None:
        """Update the speeds from one call (a moving average): the next shares are sized by them,
        so that a worker slowed by its transport or this process by its bookkeeping gets fewer
        chunks. Only the timing depends on it: every chunk gets the same bits wherever it is bounded."""
        for j, (r, t) in enumerate(zip(rows, seconds, strict=True)):
            if r > 0 and t > 0:
                self.speed[j] = 0.7 * self.speed[j] + 0.3 * r / t if self._measured[j] else r / t
                self._measured[j] = True

    def __call__(self, batches: list[tuple[torch.Tensor, torch.Tensor, bool]], chunk: int = _CHUNK,
                 margin: float | None = None) -> list[dict[str, torch.Tensor]]:
        """The bounds of every ``(lo, hi, points)`` batch, as :func:`bound_cells` gives them: each
        batch cut in chunk-aligned shares, one task per worker for all its shares (one round trip
        for the lot: the ball's tightening bounds its probe points and its children together)."""
        # A worker still starting (its torch import, the models) gets no share yet: this process
        # bounds its chunks meanwhile, to the same bits.
        self.started = [ok or bool(self._ready(j)) for j, ok in enumerate(self.started)]
        up = [j for j, ok in enumerate(self.started) if ok]
        speed = [self.speed[j] for j in up] + [self.speed[-1]]
        cut = [_shares(lo.shape[0], len(up) + 1, chunk, speed) for lo, _, _ in batches]
        if all(len(c) == 1 for c in cut):
            return [bound_cells(self.cl, self.V, lo, hi, points=pts, chunk=chunk, margin=margin)
                    for lo, hi, pts in batches]
        self.batches += 1
        t0 = time.perf_counter()
        arrays = [(lo.contiguous().numpy(), hi.contiguous().numpy(), pts) for lo, hi, pts in batches]
        tasks: list[list[tuple[int, tuple]]] = [[] for _ in range(self.remote)]  # worker j: (batch, share)
        rows = [0] * (self.remote + 1)  # rows of each worker and of this process (last), for the speeds
        for i, ((lo, hi, pts), c) in enumerate(zip(arrays, cut, strict=True)):
            for j, (a, b) in zip(up, c[:-1], strict=False):
                tasks[j].append((i, (lo[a:b], hi[a:b], pts)))
                rows[j] += b - a
            rows[-1] += c[-1][1] - c[-1][0]
        handles = [(j, self.submit(j, [sh for _, sh in t], chunk, margin)) for j, t in enumerate(tasks) if t]
        here = [bound_cells(self.cl, self.V, lo[c[-1][0]:c[-1][1]], hi[c[-1][0]:c[-1][1]], points=pts, chunk=chunk,
                            margin=margin) for (lo, hi, pts), c in zip(batches, cut, strict=True)]
        t_here = time.perf_counter() - t0
        parts: list[list[dict]] = [[] for _ in batches]
        took = [0.0] * self.remote
        for j, h in handles:
            evs, cpu = self.collect(h)
            self.cpu += cpu
            waited = time.perf_counter() - t0
            took[j] = waited if waited > t_here + 1e-3 else cpu  # done before this process: its own time
            for (i, _), ev in zip(tasks[j], evs, strict=True):
                parts[i].append({k: torch.as_tensor(np.array(v)) for k, v in ev.items()})  # Ray's arrays are read-only
        self._learn(rows, [*took, t_here])
        out = []
        for p, h in zip(parts, here, strict=True):
            p.append(h)
            out.append({k: torch.cat([q[k] for q in p]) for k in h})
        return out


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory in this worker process instead of giving it back.

    Bounding a chunk allocates and frees intermediates of a few MB each; a fresh process's malloc
    serves them with ``mmap`` or trims them off the heap's top on ``free``, so every chunk faults
    its pages in again: measured on PVTOL, ~25 000 page faults and 0.04-0.08 s of system time per
    4096 cells, a worker ~1.7 x slower than the calling process whose heap had grown. A fixed mmap
    threshold (32 MiB, glibc's maximum) and a 1 GiB trim threshold keep them. Called in the worker
    processes and by the command line (``nldpc certify``), which own their processes; the library
    never calls it in the user's process. A no-op off glibc. Returns whether it applied."""
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018  (an AttributeError off glibc)
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 32 * 2**20)) and bool(mallopt(M_TRIM_THRESHOLD, 2**30))


def _pool_init(payload: bytes) -> None:
    torch.set_num_threads(1)
    keep_freed_memory()
    _WORKER["models"] = pickle.loads(payload)


def _ready() -> None:
    """A no-op task: submitted at the start, it makes the pool start its processes."""


def _pool_shares(shares: list, chunk: int, margin: float | None = None) -> tuple[list[dict], float]:
    return _bound_shares(*_WORKER["models"], shares, chunk, margin)


class _RayBounder:
    """A Ray actor holding the models: bounds the shares sent to it."""

    def __init__(self, models: tuple):
        torch.set_num_threads(1)
        keep_freed_memory()
        self.cl, self.V = models

    def ready(self) -> None:
        """Returns once the actor has started (its models loaded)."""

    def bound(self, shares: list, chunk: int, margin: float | None = None) -> tuple[list[dict], float]:
        return _bound_shares(self.cl, self.V, shares, chunk, margin)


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


_SEARCH_DEFAULTS = {k: v.default for k, v in inspect.signature(search_level).parameters.items()
                    if v.kind is v.KEYWORD_ONLY and v.default is not inspect.Parameter.empty and k != "progress"}


def sharded_search_level(cl, V, lo, hi, *, workers: int = 1, ray: str | None = None, progress=None,
                         wait_for_workers: bool = False, **kwargs) -> SearchResult:
    """:func:`~nldpc.certificates.search.search_level` with its cells bounded on ``workers`` processes
    (see the module docstring): the same result, cell for cell.

    Parameters
    ----------
    cl, V, lo, hi, progress, **kwargs
        As for :func:`~nldpc.certificates.search.search_level` (keyword-only options).
    workers : int, keyword-only
        Processes that bound cells, this one included (``workers - 1`` are started); ``1``
        (default) without ``ray``: exactly the serial ``search_level``. With ``ray``, ``1`` means
        one per CPU of the cluster.
    ray : str, optional, keyword-only
        The workers as Ray actors: ``"auto"`` (a running cluster, else a new local one),
        ``"local"`` (a new local cluster with ``workers`` CPUs) or a cluster address. Needs the
        ``ray`` extra.
    wait_for_workers : bool, keyword-only
        ``False`` (default): until a worker has started (its torch import and models, a second or
        more), this process bounds its shares itself; ``True``: every batch waits for the workers
        (tests use it so that a small search reaches them). The result is the same either way.

    Returns
    -------
    SearchResult
        With ``backend`` and ``workers`` saying how it ran, ``worker_cpu`` the other processes' CPU seconds.
    """
    check_workers(workers, ray)
    if workers == 1 and ray is None:
        return search_level(cl, V, lo, hi, progress=progress, **kwargs)
    with _farm(cl, V, workers, ray, wait=wait_for_workers) as (farm, backend, used):
        S, fr, t0, opts, inner_time = _start(cl, V, lo, hi, **{"input_box": None, "state_box": None,
                                                               **_SEARCH_DEFAULTS, **kwargs}, farm=farm)
        status = _refine(S, fr, t0=t0, progress=progress, **opts)
        result = _finish(S, fr, status, t0=t0, inner_time=inner_time, backend=backend, workers=used, **opts)
    return dataclasses.replace(result, worker_cpu=farm.cpu if farm is not None else 0.0)


@contextlib.contextmanager
def _farm(cl, V, workers: int, ray: str | None, *, wait: bool = False) -> Iterator[tuple[_Farm | None, str, int]]:
    """``(farm, backend, workers)`` for the block: the workers started, and stopped after it; with
    ``wait``, the farm's first batch waits for them to start instead of bounding without them."""
    if ray is not None:
        with ray_session(ray, workers) as rt:
            if workers == 1:
                workers = max(1, int(rt.cluster_resources().get("CPU", 1)))
            if workers == 1:
                yield None, "serial (a Ray cluster of one CPU)", 1
                return
            models = rt.put((cl, V))  # once: every actor gets it from the object store
            actors = [rt.remote(num_cpus=1)(_RayBounder).remote(models) for _ in range(workers - 1)]
            pings = [a.ready.remote() for a in actors]
            try:
                yield (_Farm(cl, V, workers - 1, lambda j, *a: actors[j].bound.remote(*a), rt.get,
                             ready=None if wait else lambda j: bool(rt.wait([pings[j]], timeout=0)[0])), "ray",
                       workers)
            finally:
                for a in actors:
                    rt.kill(a)
        return
    try:
        payload = pickle.dumps((cl, V))
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        reason = f"the closed loop does not pickle for worker processes ({exc})"
        warnings.warn(f"workers={workers}: {reason}; running the search serially (the same search, one "
                      "worker; the ray backend's serializer can carry it)", RuntimeWarning, stacklevel=4)
        yield None, f"serial ({reason})", 1
        return
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])  # the server imports torch once; each worker forks from it
    else:
        ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers - 1, mp_context=ctx, initializer=_pool_init,
                                initargs=(payload,)) as pool:
        # The pool starts its processes (the forkserver's torch import, ~1.5 s) on a first submit,
        # which blocks: done on a thread, it overlaps the search's serial start.
        pings: list[cf.Future] = []
        warm = threading.Thread(target=lambda: pings.extend(pool.submit(_ready) for _ in range(workers - 1)),
                                daemon=True)
        warm.start()
        try:
            yield (_Farm(cl, V, workers - 1, lambda j, *a: pool.submit(_pool_shares, *a), lambda f: f.result(),
                         ready=None if wait else lambda j: len(pings) > j and pings[j].done()), "process pool",
                   workers)
        finally:
            warm.join()

