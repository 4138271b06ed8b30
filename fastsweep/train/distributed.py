"""The distributed set-up from torchrun's environment variables, and the training device."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

__all__ = ["Dist", "setup_distributed", "training_device"]


@dataclass
class Dist:
    """This process's place in the run: rank, world size, local rank (one GPU per local rank)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialised_here: bool = False

    @property
    def active(self) -> bool:
        return self.world > 1

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.active:
            t = t.clone()
            torch.distributed.all_reduce(t)
        return t

    def any(self, flag: bool, device) -> bool:
        """True on every rank when ``flag`` is True on any (every rank stops at the same step)."""
        if not self.active:
            return bool(flag)
        t = torch.tensor(float(flag), device=device)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return bool(t.item())


def setup_distributed(device_kind: str) -> Dist:
    """A :class:`Dist` from ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK``; initialises the process
    group (NCCL on CUDA, gloo on the CPU) unless the caller did."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    here = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")
        here = True
    return Dist(rank=rank, world=world, local_rank=local, initialised_here=here)


def training_device(name: str, dist: Dist) -> torch.device:
    """``auto`` / ``cpu`` / ``cuda`` / ``cuda:N`` -> the device (``cuda`` under torchrun: the
    local rank's GPU), made current."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device: {name!r} asked for, but this PyTorch build has no CUDA device "
                             "(use --device cpu)")
        if dev.index is None:
            dev = torch.device("cuda", dist.local_rank if dist.active else torch.cuda.current_device())
        if dev.index >= torch.cuda.device_count():
            raise ValueError(f"device: {name!r} asked for, but there are {torch.cuda.device_count()} CUDA devices")
        torch.cuda.set_device(dev)
    return dev
