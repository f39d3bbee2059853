"""Data-parallel fitting over processes: ``torchrun --nproc_per_node N -m torchvol fit ...``.

Every process holds the whole dataset and an identical grid. Each optimiser step draws
one global batch of rays from a generator seeded the same on every rank, each rank
renders its slice of it, the gradients of the data term are summed over ranks (gloo on CPU,
NCCL on CUDA; as pairs of index and value where the rays touched a small part of the grid),
every rank adds the priors' and takes the same Adam step — so the grids stay equal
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
        """Sum ``p.grad`` over ranks in place, every rank getting the same tensors.

        A step's rays touch a fraction of a large grid, and the rest of each rank's gradient is
        exactly zero: a gradient whose nonzero entries, as (index, value) pairs from every rank,
        take fewer bytes than the gradient itself travels so (an ``all_gather`` of the pairs,
        summed on each rank in rank order); the others in one flat ``all_reduce``.
        """
        if self.world == 1:
            return
        grads: List[Tensor] = [p.grad for p in parameters if p.grad is not None]
        nonzero = [torch.count_nonzero(g) for g in grads]
        largest = torch.stack(nonzero).reshape(-1) if grads else torch.zeros(0, dtype=torch.int64)
        if grads:
            dist.all_reduce(largest, op=dist.ReduceOp.MAX)
        dense, sparse = [], []
        for g, n in zip(grads, largest.tolist()):
            index_bytes = 4 if g.numel() < 2**31 else 8
            (sparse if self.world * n * (index_bytes + g.element_size()) < g.numel() * g.element_size()
             else dense).append((g, n))
        if dense:
            flat = torch.cat([g.reshape(-1) for g, _ in dense])
            dist.all_reduce(flat)
            offset = 0
            for g, _ in dense:
                g.copy_(flat[offset: offset + g.numel()].view_as(g))
                offset += g.numel()
        for g, n in sparse:
            _sum_sparse(g, n, self.world)

    def sum(self, values: Tensor) -> Tensor:
        """``values`` summed over ranks (a new tensor)."""
        values = values.clone()
        if self.world > 1:
            dist.all_reduce(values)
        return values

    def close(self) -> None:
        if self.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


def _sum_sparse(grad: Tensor, count: int, world: int) -> None:
    """``grad`` summed over ranks in place from every rank's nonzero entries (at most ``count`` on any
    rank): each rank's (index, value) pairs, padded to ``count`` with zeros at index 0, are gathered and
    added in rank order, so every rank computes the same sum."""
    work = grad.contiguous()  # (grad itself where it is contiguous)
    flat = work.view(-1)
    index = flat.nonzero().reshape(-1)
    index = index.to(torch.int32) if flat.numel() < 2**31 else index
    padded = torch.zeros(count, dtype=index.dtype, device=flat.device)
    padded[: index.numel()] = index
    values = torch.zeros(count, dtype=flat.dtype, device=flat.device)
    values[: index.numel()] = flat[index.long()]
    indices = [torch.empty_like(padded) for _ in range(world)]
    gathered = [torch.empty_like(values) for _ in range(world)]
    dist.all_gather(indices, padded)
    dist.all_gather(gathered, values)
    flat.zero_()
    for rank_index, rank_values in zip(indices, gathered):
        flat.index_add_(0, rank_index.long(), rank_values)
    if work is not grad:
        grad.copy_(work)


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
