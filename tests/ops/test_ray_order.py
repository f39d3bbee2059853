"""``torchvol.ops.ray_order``: sort keys of rays by where they cross the box."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.ray_box import ray_box_intersect_torch
from torchvol.ops.ray_order import ray_order_keys, ray_order_keys_torch

from conftest import random_rays, special_rays

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def _order_key_inputs(dtype, n=3000, seed=4):
    generator = torch.Generator().manual_seed(seed)
    origins, directions = random_rays(n, generator, axis_aligned=30)
    so, sd = special_rays(torch.float64)
    origins, directions = torch.cat([origins, so]).to(dtype), torch.cat([directions, sd]).to(dtype)
    bounds = torch.tensor([[-1.0, -0.5, 0.0], [1.0, 1.5, 3.0]], dtype=dtype)
    t_near, t_far = ray_box_intersect_torch(origins, directions, bounds)
    path = t_far - t_near
    path[:7] = float("nan")  # a ray without a path
    t_near[7:9] = float("inf")
    return origins, directions, t_near, path, bounds


@needs_extension
@pytest.mark.parametrize("bits", [1, 5, 10])
def test_ray_order_keys_match_the_twin(dtype, bits):
    args = _order_key_inputs(dtype)
    got = torch.ops.torchvol.ray_order_keys(*args, bits)
    assert got.dtype == torch.int64
    assert torch.equal(got, ray_order_keys_torch(*args, bits))


def test_ray_order_keys_order_rays_by_their_end_points(dtype):
    origins, directions, t_near, path, bounds = _order_key_inputs(dtype)
    keys = ray_order_keys(origins, directions, t_near, path, bounds, 5)
    miss = ~(path > 0)
    assert bool((keys[miss] == 1 << 30).all()) and bool((keys[~miss] < 1 << 30).all())
    # In key order, consecutive rays' end points are much closer than in the random order.
    entry = origins + t_near[:, None] * directions
    ends = torch.cat([entry, entry + path[:, None] * directions], dim=1)
    hit = ~miss & torch.isfinite(ends).all(dim=1)
    ends = ends[hit]
    gap = lambda e: float((e[1:] - e[:-1]).abs().mean())  # noqa: E731
    assert gap(ends[torch.argsort(keys[hit])]) < 0.5 * gap(ends)  # 3000 rays in 6-D: ~0.4


@needs_extension
def test_ray_order_keys_opcheck():
    for dtype in (torch.float32, torch.float64):
        args = tuple(t[:64] if t.dim() else t for t in _order_key_inputs(dtype)[:4]) + (_order_key_inputs(dtype)[4],)
        torch.library.opcheck(torch.ops.torchvol.ray_order_keys.default, args + (5,))
