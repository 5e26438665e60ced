"""Data-parallel training over a ``torch.distributed`` process group (DDP semantics).

Every function takes the process group explicitly; this module holds no state of its own.
Each rank evaluates the loss on its contiguous share of every (global) batch of initial
states; one ``all_reduce`` per optimizer step sums the gradients and the loss terms, each
rank's contribution weighted by its share of the batch, so that the reduced gradient is the
gradient of the one-process loss on the whole batch (every loss term is a mean over the
batch, see :mod:`nldpc.training.loss`) up to the order of the floating-point additions.
Every rank then takes the same AdamW step on the same weights, and every decision (the
divergence guard, model selection, the adaptive multipliers, a requested stop) is taken on
reduced numbers that are identical on all ranks, so the ranks never drift apart.

Why not :class:`torch.nn.parallel.DistributedDataParallel`: the loss calls the networks
through several methods (``policy.first_action``, the fused ``V``), not one ``forward``, which
DDP's hooks expect; the reduction here is the same arithmetic, bucketed into one tensor.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.distributed as dist

__all__ = ["world", "share", "reduce_step", "reduce_values", "broadcast_modules", "agreed_stop",
           "broadcast_object"]


def world(group) -> tuple[int, int]:
    """``(rank, size)`` of this process in ``group``.

    Raises
    ------
    RuntimeError
        If ``torch.distributed`` has not been initialized.
    """
    if not dist.is_available() or not dist.is_initialized():
        raise RuntimeError("group: torch.distributed is not initialized (torch.distributed.init_process_group, "
                           "which the nldpc command line does itself under torchrun)")
    return dist.get_rank(group), dist.get_world_size(group)


def share(n: int, rank: int, size: int) -> tuple[int, int]:
    """The contiguous slice ``[lo, hi)`` of ``n`` items that ``rank`` of ``size`` takes.

    The first ``n % size`` ranks take one item more; a rank may get none when ``n < size``.
    """
    base, extra = divmod(int(n), int(size))
    lo = rank * base + min(rank, extra)
    return lo, lo + base + (1 if rank < extra else 0)


def _device(group, like: torch.device | None = None) -> torch.device:
    """Where a message of ``group`` lives: CPU for gloo, this rank's current GPU for NCCL."""
    if dist.get_backend(group) == "gloo":
        return torch.device("cpu")
    if like is not None and like.type == "cuda":
        return like
    return torch.device("cuda", torch.cuda.current_device())


def reduce_step(params: Sequence[torch.Tensor], values: torch.Tensor, group) -> torch.Tensor:
    """Sum the gradients and ``values`` over the ranks in one ``all_reduce``; set the summed gradients.

    The message is float64 (the sum of float32 gradients is rounded once, back to their dtype).

    Parameters
    ----------
    params : sequence of Tensor
        Their ``.grad`` holds this rank's gradient of its weighted loss (``None`` where unused
        or where this rank had no states); on return, the sum over the ranks, and ``None``
        only where no rank had a gradient (a one-process step leaves such a parameter alone).
    values : Tensor, shape (k,)
        This rank's loss terms, already weighted by its share of the batch.
    group : ProcessGroup

    Returns
    -------
    Tensor, shape (k,)
        The summed ``values`` (the terms of the whole batch), float64 on CPU.
    """
    dev = _device(group, params[0].device if params else None)
    f64 = torch.float64
    present = torch.tensor([0.0 if p.grad is None else 1.0 for p in params], dtype=f64)
    parts = [values.detach().reshape(-1).to(dtype=f64, device=dev), present.to(dev)]
    parts += [torch.zeros(p.numel(), dtype=f64, device=dev) if p.grad is None
              else p.grad.detach().reshape(-1).to(dtype=f64, device=dev) for p in params]
    buf = torch.cat(parts)
    dist.all_reduce(buf, op=dist.ReduceOp.SUM, group=group)
    k = values.numel()
    had = buf[k:k + len(params)].tolist()
    offset = k + len(params)
    for p, h in zip(params, had, strict=True):
        n = p.numel()
        p.grad = buf[offset:offset + n].view(p.shape).to(device=p.device, dtype=p.dtype) if h > 0 else None
        offset += n
    return buf[:k].cpu()


def reduce_values(values: torch.Tensor, group) -> torch.Tensor:
    """Sum a vector of (weighted) values over the ranks, in float64; returned on CPU."""
    buf = values.detach().to(device=_device(group), dtype=torch.float64).clone()
    dist.all_reduce(buf, op=dist.ReduceOp.SUM, group=group)
    return buf.cpu()


def broadcast_modules(group, *modules: torch.nn.Module, src: int = 0) -> None:
    """Give every rank the parameters and buffers of rank ``src`` (as DDP does at construction).

    One ``broadcast`` per dtype (the tensors of a dtype flattened into one message, copied
    back bit for bit), not one per tensor.
    """
    root = dist.get_global_rank(group, src)
    by_dtype: dict[torch.dtype, list[torch.Tensor]] = {}
    for m in modules:
        for t in [*m.parameters(), *m.buffers()]:
            by_dtype.setdefault(t.dtype, []).append(t)
    with torch.no_grad():
        for tensors in by_dtype.values():
            dev = _device(group, tensors[0].device)
            flat = torch.cat([t.detach().reshape(-1).to(dev) for t in tensors])
            dist.broadcast(flat, src=root, group=group)
            offset = 0
            for t in tensors:
                t.copy_(flat[offset:offset + t.numel()].view(t.shape))
                offset += t.numel()


def agreed_stop(stop: Callable[[], bool] | None, group) -> Callable[[], bool]:
    """A ``stop()`` that is true on every rank as soon as it is true on one (a collective call).

    Every rank must call it the same number of times (once per epoch, as the run log does).
    """
    def agreed() -> bool:
        flag = torch.tensor([1.0 if (stop is not None and stop()) else 0.0], dtype=torch.float64)
        flag = flag.to(_device(group))
        dist.all_reduce(flag, op=dist.ReduceOp.MAX, group=group)
        return bool(flag.item() > 0)

    return agreed


def broadcast_object(obj, group, *, src: int = 0):
    """``obj`` of rank ``src`` on every rank (pickled: for the small description of a session)."""
    box = [obj if dist.get_rank(group) == src else None]
    kw = {} if dist.get_backend(group) == "gloo" else {"device": _device(group)}
    dist.broadcast_object_list(box, src=dist.get_global_rank(group, src), group=group, **kw)
    return box[0]
