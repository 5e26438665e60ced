"""The process group of ``torchrun --nproc-per-node K -m nldpc train ...`` (the only place that creates one).

``torchrun`` starts ``K`` copies of the command (on each of several machines with its
rendezvous options) and gives each ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and
``MASTER_PORT``. With ``WORLD_SIZE > 1`` the training commands join the group from those
variables (``env://``): gloo for CPU training, NCCL for CUDA (each process on the GPU of its
``LOCAL_RANK``), and hand it to the library; ``WORLD_SIZE`` 1 or unset is the one-process path.
"""

from __future__ import annotations

import os

import torch

from ..run.config import ConfigError

__all__ = ["launched", "join_group", "leave_group", "COMMANDS"]

# Commands that train data-parallel under torchrun; the others would run K times side by side.
COMMANDS = ("train", "run")


def launched() -> bool:
    """Whether this process is one of several started by ``torchrun`` (``WORLD_SIZE > 1``)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1")) > 1
    except ValueError:
        raise ConfigError(f"WORLD_SIZE: expected an integer (set by torchrun), got "
                          f"{os.environ['WORLD_SIZE']!r}") from None


def join_group(device: str):
    """Initialize ``torch.distributed`` from torchrun's variables; the group to train with.

    Parameters
    ----------
    device : str
        ``training.device`` of the run: a CUDA device selects NCCL and this process's GPU
        (``LOCAL_RANK``), anything else gloo.

    Raises
    ------
    ConfigError
        If a variable torchrun sets is missing, or CUDA is asked for and there is too few GPUs.
    """
    import torch.distributed as dist

    missing = [k for k in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise ConfigError(f"WORLD_SIZE = {os.environ['WORLD_SIZE']} but {', '.join(missing)} not set: launch "
                          "several processes with torchrun (`torchrun --nproc-per-node K -m nldpc train ...`)")
    if not dist.is_available():
        raise ConfigError("torchrun: this torch build has no torch.distributed")
    cuda = torch.device(device).type == "cuda"
    if cuda:
        local = int(os.environ["LOCAL_RANK"])
        if not torch.cuda.is_available() or local >= torch.cuda.device_count():
            have = torch.cuda.device_count() if torch.cuda.is_available() else 0
            raise ConfigError(f"training.device = {device!r} with torchrun: process LOCAL_RANK {local} needs GPU "
                              f"{local}, but this machine has {have} CUDA device(s); start at most that many "
                              "processes per machine, or train on 'cpu'")
        torch.cuda.set_device(local)  # "cuda" then means this process's GPU
    dist.init_process_group("nccl" if cuda else "gloo")
    return dist.group.WORLD


def leave_group(group) -> None:
    """Destroy the process group made by :func:`join_group` (no-op for ``None``)."""
    if group is not None:
        import torch.distributed as dist

        dist.destroy_process_group()
