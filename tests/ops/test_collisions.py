"""``torchvol.ops.collisions``: tentative collisions for the tracking estimators, the C++ walk
against its twin (the same random numbers)."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.collisions import sample_collisions, sample_collisions_torch
from torchvol.ops.ray_box import ray_box_intersect

from conftest import random_rays

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1), (5, 6, 7), (16, 3, 9)])
def test_sample_collisions_cpp_matches_torch_twin(dtype, shape):
    generator = torch.Generator().manual_seed(8)
    origins, directions = random_rays(800, generator, spread=2.0, axis_aligned=12)
    origins, directions = origins.to(dtype), torch.nn.functional.normalize(directions, dim=-1).to(dtype)
    bounds = torch.tensor(BOUNDS, dtype=dtype)
    t_near, t_far = ray_box_intersect(origins, directions, bounds)
    rate = torch.rand(shape, generator=generator, dtype=torch.float64).to(dtype) * 4
    if rate.numel() > 1:
        rate.view(-1)[0] = 0  # a cell without collisions
    control = torch.rand(shape, generator=generator, dtype=torch.float64).to(dtype)
    cell = (bounds[1] - bounds[0]) / torch.tensor(shape[::-1], dtype=dtype)
    got = sample_collisions(origins, directions, t_near, t_far, rate, control, bounds[0], cell, 99)
    want = sample_collisions_torch(origins, directions, t_near, t_far, rate, control, bounds[0], cell, 99)
    assert got.t.numel() > 100
    for name, g, w in zip(got._fields, got, want):
        if g.dtype == torch.int64:
            assert torch.equal(g, w), name
        else:
            torch.testing.assert_close(g, w, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=1e-6, msg=name)


@needs_extension
def test_sample_collisions_opcheck():
    generator = torch.Generator().manual_seed(9)
    origins, directions = random_rays(40, generator, spread=1.5)
    directions = torch.nn.functional.normalize(directions, dim=-1)
    bounds = torch.tensor(BOUNDS, dtype=torch.float64)
    t_near, t_far = ray_box_intersect(origins, directions, bounds)
    rate = torch.rand(3, 4, 5, dtype=torch.float64)
    args = (origins, directions, t_near, t_far, rate, torch.zeros_like(rate), bounds[0], torch.tensor([0.4, 0.5, 2 / 3], dtype=torch.float64), 5)
    torch.library.opcheck(torch.ops.torchvol.sample_collisions.default, args,
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
