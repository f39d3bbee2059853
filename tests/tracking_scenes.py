"""Scenes and rays of the skipping and early-termination tests (``tests/march/test_tracking.py``) and of
the tests of the ops that walk them (``tests/ops/``)."""
import torch

import torchvol as tv
from torchvol.ops import ray_box_intersect

from conftest import random_rays

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]

#: These tests are about the skipping and termination machinery: render must not skip it
#: for marches too small to pay for a majorant grid (tested on its own in test_tracking.py),
#: nor, with gradients, for grids of fewer than 80 % empty cells (test_placement.py).
ALWAYS_TRACK = tv.PlacementPolicy(small_march_samples_per_cell=0.0, skip_min_empty_fraction_with_gradient=0.1)


def tracked_render(*args, **kwargs):
    """``tv.render`` under ``ALWAYS_TRACK``."""
    return tv.render(*args, policy=ALWAYS_TRACK, **kwargs)


def sparse_grid(dtype, n=32, emission=False, seed=0):
    """A few small blobs in an empty box: most coarse cells are empty."""
    generator = torch.Generator().manual_seed(seed)
    density = torch.zeros(n, n, n, dtype=torch.float64)
    for _ in range(3):
        c = torch.randint(2, n - 6, (3,), generator=generator)
        density[c[0] : c[0] + 4, c[1] : c[1] + 3, c[2] : c[2] + 5] = torch.rand(4, 3, 5, generator=generator, dtype=torch.float64) * 8
    e = None
    if emission:
        e = torch.zeros(2, n, n, n, dtype=torch.float64)
        e[:, 3:6, 20:24, 10:14] = 2.0  # emission where there is no density ("source" mode)
        e[0] += density * 0.3
        e = e.to(dtype)
    return tv.DenseGrid(density.to(dtype), BOUNDS, emission=e)


def dense_grid(dtype, n=24):
    z, y, x = torch.meshgrid(*(torch.linspace(-1, 1, n, dtype=torch.float64),) * 3, indexing="ij")
    density = 1.0 + torch.sin(3 * x) ** 2 * 4 + y.abs()
    return tv.DenseGrid(density.to(dtype), BOUNDS, emission=torch.stack([1 + z, 1 - y * 0.5]).to(dtype))


def hard_rays(dtype, n=1500, seed=1):
    """Random rays plus rays along cell faces, through cell corners (DDA ties), starting inside."""
    generator = torch.Generator().manual_seed(seed)
    origins, directions = random_rays(n, generator, spread=2.0, axis_aligned=12)
    face = 2.0 / 16  # coarse cell size of a 32³ grid with cell_size 2 in a box of 2
    special_o = torch.tensor(
        [[-3.0, -1 + face, 0.1], [-3.0, -1 + face, -1 + face], [-2.0, -2.0, -2.0], [0.0, 0.0, 0.0],
         [-1 + face, -3.0, -1 + 2 * face], [0.3, -0.2, 0.7], [-1.0, -1.0, 0.2], [-3.0, 1.0, 1.0]],
        dtype=torch.float64,
    )
    special_d = torch.tensor(
        [[1.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.5, 0.2], [1.0, 1.0, 0.0],
         [1.0, 0.0, 0.0]],
        dtype=torch.float64,
    )
    origins = torch.cat([origins, special_o])
    directions = torch.cat([directions, special_d])
    return tv.Rays(origins.to(dtype), directions.to(dtype))


def opaque_cube_walk_args(dtype=torch.float32):
    """A fully occupied σ = 50 cube, 200 hard rays: (grid, tracker, ray args, walk args at step 0.01)."""
    grid = tv.DenseGrid(torch.full((16, 16, 16), 50.0, dtype=dtype), BOUNDS)
    rays = hard_rays(dtype, n=200)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    tracker = tv.MajorantGrid(grid)
    occupancy, minorant = tracker.pooled("occupancy", 0.01, 1e-4), tracker.pooled("minorant", 0.01, 1e-4)
    ray_args = (rays.origins, rays.directions, t_near, t_far - t_near)
    return grid, tracker, ray_args, (*ray_args, occupancy, minorant, tracker.lo, 1 / tracker.cell, 0.01, 1e-4)
