"""``torchvol.ops.reach``: whether a ray's optical depth can reach a threshold (render's early-termination
check), an exact walk against its twin."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.collisions import sample_collisions_torch
from torchvol.ops.ray_box import ray_box_intersect
from torchvol.ops.reach import optical_depth_reaches, optical_depth_reaches_torch
from torchvol.march.tracking import footprint_max

from tracking_scenes import BOUNDS, dense_grid, hard_rays, tracked_render

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def test_optical_depth_bound_walk_is_exact_and_bounds_the_optical_depth(dtype):
    # The twin integrates the piecewise-constant field exactly per cell: on a constant field it is
    # value * path length; with the density's footprint maximum per block, it bounds the optical depth.
    grid = dense_grid(torch.float64)
    rays = hard_rays(torch.float64, n=400)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    length = (t_far - t_near).clamp_min(0)
    for block in (1, 3, 8, 24):
        bound = footprint_max(grid.density, block)
        cell = grid.cell_size * block
        walk = sample_collisions_torch(rays.origins, rays.directions, t_near, t_far, torch.zeros_like(bound), bound,
                                       grid.bounds[0], cell, 0)
        exact = tracked_render(grid, rays, 0.002, skip_empty=False, stop_transmittance=0).optical_depth
        assert bool((walk.control_optical_depth >= exact * (1 - 1e-9)).all()), block
        for threshold in (0.0, 0.5, float(exact[exact > 0].median()), float(exact.max()) * 1.2):
            args = [t.to(dtype) for t in (rays.origins, rays.directions, t_near, length, bound, grid.bounds[0], cell)]
            twin = optical_depth_reaches_torch(*args, threshold)
            assert torch.equal(twin, walk.control_optical_depth.to(dtype) >= threshold)
            assert torch.equal(optical_depth_reaches(*args, threshold), twin), (block, threshold)
    constant = torch.full((2, 3, 4), 2.5, dtype=torch.float64)
    cell = (grid.bounds[1] - grid.bounds[0]) / torch.tensor([4.0, 3.0, 2.0], dtype=torch.float64)
    walk = sample_collisions_torch(rays.origins, rays.directions, t_near, t_far, torch.zeros_like(constant), constant,
                                   grid.bounds[0], cell, 0)
    torch.testing.assert_close(walk.control_optical_depth, 2.5 * length, rtol=1e-12, atol=1e-12)


@needs_extension
def test_optical_depth_reaches_opcheck():
    rays = hard_rays(torch.float64, n=60)
    bounds = torch.tensor(BOUNDS, dtype=torch.float64)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, bounds)
    bound = torch.rand(3, 4, 5, dtype=torch.float64) * 3
    cell = torch.tensor([0.4, 0.5, 2 / 3], dtype=torch.float64)
    args = (rays.origins, rays.directions, t_near, t_far - t_near, bound, bounds[0], cell, 2.0)
    torch.library.opcheck(torch.ops.torchvol.optical_depth_reaches.default, args,
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    with pytest.raises(RuntimeError, match="bound must be a non-empty"):
        torch.ops.torchvol.optical_depth_reaches(*args[:4], bound[0], *args[5:])
