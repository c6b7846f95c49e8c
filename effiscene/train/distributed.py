"""Distributed data-parallel training on PyTorch's own engine (torchrun + DDP).

``effiscene train`` runs unchanged under
``torchrun --nproc_per_node N -m effiscene.cli.main train ...`` (or the
``effiscene`` script): torchrun sets ``RANK`` / ``WORLD_SIZE`` /
``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT``; :func:`init_distributed`
reads them and starts the process group — ``nccl`` on GPUs (one per local
rank), ``gloo`` on CPU. Without those variables (or with ``WORLD_SIZE=1``)
everything is a no-op and training runs in one process.

The trainer wraps its stage module in ``DistributedDataParallel``
(:func:`wrap_ddp`: gradients averaged by all-reduce during ``backward``,
buffers broadcast from rank 0), shards the data with
``DistributedSampler``, and lets only rank 0 (:attr:`DistInfo.is_main`)
write logs and checkpoints. :func:`param_checksum` +
:func:`gather_objects` let the trainer check at the end that every rank
holds the same parameters.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "DistInfo",
    "resolve_device",
    "init_distributed",
    "wrap_ddp",
    "unwrap",
    "all_reduce_mean",
    "gather_objects",
    "barrier",
    "cleanup",
    "param_checksum",
    "broadcast_buffers",
]


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size``, its device and backend."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that logs, validates and checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(device: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"`` → ``cuda:local_rank`` if CUDA is available else ``cpu``; ``"cuda"`` requires CUDA."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            from effiscene.errors import InputError

            raise InputError("--device cuda", "CUDA is not available on this machine")
        return torch.device("cuda", local_rank)
    if device == "cpu":
        return torch.device("cpu")
    raise ValueError(f"device must be auto, cpu or cuda, got {device!r}")


def init_distributed(device: str = "auto", timeout_s: float = 600.0) -> DistInfo:
    """Start the process group when launched by torchrun; otherwise a single-process DistInfo."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return DistInfo(0, 1, 0, dev, None)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=timedelta(seconds=timeout_s))
    return DistInfo(dist.get_rank(), dist.get_world_size(), local_rank, dev, backend)


def wrap_ddp(module: nn.Module, info: DistInfo, find_unused_parameters: bool = True) -> nn.Module:
    """``DistributedDataParallel(module)`` when distributed (only if it has trainable parameters).

    ``find_unused_parameters`` defaults to True: stage modules run several
    networks and not every parameter is reached by every loss term in every
    configuration.
    """
    if not info.distributed or not any(p.requires_grad for p in module.parameters()):
        return module
    ids = [info.device.index] if info.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids, find_unused_parameters=find_unused_parameters)


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (or the module itself)."""
    return module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module


def all_reduce_mean(values: dict[str, float], info: DistInfo) -> dict[str, float]:
    """Average a dict of floats over the ranks (identity when not distributed)."""
    if not info.distributed or not values:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= info.world_size
    return {k: float(v) for k, v in zip(keys, t.tolist())}


def gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """``[obj of rank 0, obj of rank 1, …]`` on every rank (``[obj]`` when not distributed)."""
    if not info.distributed:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    """Destroy the process group (if this process started one)."""
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()


def broadcast_buffers(module: nn.Module, info: DistInfo) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank.

    DDP broadcasts buffers at the start of each forward, so after the last
    step every rank holds the statistics of its own last batch; calling this
    at the end makes the whole state — not only the parameters — identical.
    """
    if not info.distributed:
        return
    for buf in unwrap(module).buffers():
        dist.broadcast(buf.data, src=0)


def param_checksum(module: nn.Module, buffers: bool = False) -> str:
    """SHA-256 of every parameter's bytes (and buffers' if ``buffers``), in name order."""
    h = hashlib.sha256()
    mod = unwrap(module)
    state = mod.state_dict() if buffers else dict(mod.named_parameters())
    for name in sorted(state):
        t = state[name]
        h.update(name.encode())
        if torch.is_tensor(t):
            h.update(t.detach().to("cpu").contiguous().numpy().tobytes())
    return h.hexdigest()
