"""``torchvol.fit.distributed.ProcessGroup.sum_gradients`` over 2 gloo processes: sparse gradients (a
step's rays touch a small part of a large grid) travel as (index, value) pairs, dense ones in one
all-reduce; either way every rank gets the same sum, the sum of the ranks' gradients.
(The fit over 2 processes against 1: tests/fit/test_fitting.py.)"""
import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import torchvol.fit.distributed as distributed
from torchvol.fit.distributed import ProcessGroup


def gradients(rank: int):
    """Per rank: a sparse (D, H, W) field, a sparse (C, D, H, W) one seen non-contiguously, a dense one."""
    g = torch.Generator().manual_seed(10 + rank)
    sparse = torch.zeros(16, 16, 16)
    cells = torch.randint(16**3, (40,), generator=g)
    sparse.view(-1)[cells] = torch.randn(40, generator=g)
    channels = torch.zeros(16, 16, 16, 3)
    channels.view(-1)[torch.randint(channels.numel(), (30,), generator=g)] = torch.randn(30, generator=g)
    dense = torch.randn(5, 6, 7, generator=g)
    return [sparse, channels.permute(3, 0, 1, 2), dense]


def _worker(rank: int, world: int, store: str, out: str):
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        parameters = [torch.nn.Parameter(torch.zeros_like(g)) for g in gradients(rank)]
        for p, g in zip(parameters, gradients(rank)):
            p.grad = g.clone()
        sparse_sums = []
        original = distributed._sum_sparse
        distributed._sum_sparse = lambda grad, *args: sparse_sums.append(grad.shape) or original(grad, *args)
        ProcessGroup(rank, world).sum_gradients(parameters)
        torch.save(([p.grad.contiguous() for p in parameters], sparse_sums), f"{out}.{rank}")
    finally:
        dist.destroy_process_group()


@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed not built")
def test_sparse_and_dense_gradients_sum_to_the_same_on_every_rank(tmp_path):
    world = 2
    mp.spawn(_worker, args=(world, str(tmp_path / "store"), str(tmp_path / "grads")), nprocs=world, join=True)
    loaded = [torch.load(tmp_path / f"grads.{rank}") for rank in range(world)]
    results = [grads for grads, _ in loaded]
    for _, sparse_sums in loaded:  # the two sparse fields went as pairs, the dense one did not
        assert [tuple(shape) for shape in sparse_sums] == [(16, 16, 16), (3, 16, 16, 16)]
    expected = [sum(parts) for parts in zip(*(gradients(rank) for rank in range(world)))]
    for rank_result in results:
        for ours, theirs in zip(rank_result, expected):
            torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=1e-7)
    for a, b in zip(*results):
        assert torch.equal(a, b)  # the grids stay equal: every rank the same bits
