"""Data-parallel fitting over processes: ``torchrun --nproc_per_node N -m torchvol fit ...``.

Every process holds the whole dataset and an identical grid. Each optimiser step draws
one global batch of rays from a generator seeded the same on every rank, each rank
renders its slice of it, the gradients are summed over ranks (``all_reduce``, gloo on
CPU, NCCL on CUDA) and every rank takes the same Adam step — so the grids stay equal
and the fit is that of one process with the same global batch (to float rounding:
the sum over rays is taken in another order). Outputs and checkpoints are written by
rank 0 only. Without ``torchrun`` (no ``WORLD_SIZE`` in the environment) nothing here
talks to anyone: :func:`process_group` returns a single-process group.
"""
import os
from dataclasses import dataclass
from typing import Iterable, List

import torch
import torch.distributed as dist
from torch import Tensor

__all__ = ["ProcessGroup", "process_group"]


@dataclass
class ProcessGroup:
    """The processes of a fit: ``rank`` in ``[0, world)``; rank 0 writes."""

    rank: int = 0
    world: int = 1
    initialised_here: bool = False

    @property
    def is_writer(self) -> bool:
        return self.rank == 0

    def slice(self, batch: Tensor) -> Tensor:
        """This rank's part of a global batch `(B, ...)` (contiguous, as even as can be)."""
        return batch.tensor_split(self.world)[self.rank] if self.world > 1 else batch

    def sum_gradients(self, parameters: Iterable[Tensor]) -> None:
        """Sum ``p.grad`` over ranks in place (one flat all-reduce)."""
        if self.world == 1:
            return
        grads: List[Tensor] = [p.grad for p in parameters if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        offset = 0
        for g in grads:
            g.copy_(flat[offset: offset + g.numel()].view_as(g))
            offset += g.numel()

    def sum(self, values: Tensor) -> Tensor:
        """``values`` summed over ranks (a new tensor)."""
        values = values.clone()
        if self.world > 1:
            dist.all_reduce(values)
        return values

    def close(self) -> None:
        if self.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


def process_group(device: torch.device) -> ProcessGroup:
    """The group this process belongs to: from ``torchrun``'s environment (``RANK``,
    ``WORLD_SIZE``, ``MASTER_ADDR``...), else one process. NCCL for CUDA devices (each rank
    on ``cuda:LOCAL_RANK``), gloo otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return ProcessGroup()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        return ProcessGroup(dist.get_rank(), dist.get_world_size(), initialised_here=True)
    return ProcessGroup(dist.get_rank(), dist.get_world_size())
