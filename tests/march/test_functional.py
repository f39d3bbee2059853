"""``torchvol.march.functional``: the steps of a march as its docstring composes them — clip, place,
nodes, points, look up, composite, background — are ``tv.render`` (a user building another
renderer from them starts from the same answer), and :func:`accumulate` sums per ray."""
import torch

import torchvol as tv
import torchvol.march.functional as F
from torchvol.march.quadrature import interval_means


def scene(mode):
    g = torch.Generator().manual_seed(4)
    density = torch.rand(9, 10, 11, generator=g, dtype=torch.float64) * 4
    density[density < 1.5] = 0  # empty cells: placement skips them
    emission = torch.rand(3, 9, 10, 11, generator=g, dtype=torch.float64)
    grid = tv.DenseGrid(density, [[-1.0, -1.0, -1.0], [1.0, 1.2, 0.9]], emission=emission, emission_mode=mode)
    origins = torch.tensor([[0.1, 0.0, -3.0]], dtype=torch.float64) + 0.5 * torch.randn(50, 3, generator=g,
                                                                                        dtype=torch.float64)
    directions = torch.nn.functional.normalize(
        torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64) + 0.3 * torch.randn(50, 3, generator=g, dtype=torch.float64),
        dim=-1)
    origins[0, 0] = 5.0  # a ray that misses the box
    directions[0] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    return grid, origins, directions


def test_the_docstring_pipeline_is_render():
    background = torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64)
    step = 0.05
    for mode in ("source", "color"):
        grid, origins, directions = scene(mode)
        t_near, length = F.clip_rays(origins, directions, grid.bounds)
        packed = F.place_intervals(grid, origins, directions, t_near, length, step)
        lengths, nodes, midpoints = F.interval_nodes(packed, "midpoint")
        points = F.interval_points(origins, directions, packed, nodes)
        rays = packed.ray_index.repeat_interleave(nodes.shape[1])
        fields = grid.sample(points, directions[rays])
        emitted, optical_depth, depth = F.composite_rays(
            interval_means(fields.density.reshape(nodes.shape), "midpoint"), lengths, midpoints, packed.offsets,
            interval_means(fields.emission.reshape(*nodes.shape, -1), "midpoint"), mode)
        radiance = emitted + torch.exp(-optical_depth)[:, None] * background

        out = tv.render(grid, tv.Rays(origins, directions), step, background=background, stop_transmittance=0.0)
        torch.testing.assert_close(radiance, out.radiance, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(optical_depth, out.optical_depth, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(depth, out.depth, rtol=1e-12, atol=1e-14)
        assert optical_depth[0] == 0 and torch.equal(radiance[0], background)  # the miss sees the background

        # The torch compositing step and accumulate give the same per ray (the twin of the fused op).
        means = interval_means(fields.density.reshape(nodes.shape), "midpoint")
        parts = F.composite(means, lengths, packed.offsets,
                            interval_means(fields.emission.reshape(*nodes.shape, -1), "midpoint"), mode)
        torch.testing.assert_close(parts.optical_depth, optical_depth, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(F.accumulate(parts.weights * midpoints, packed.offsets), depth,
                                   rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(F.accumulate(means * lengths, packed.offsets), optical_depth,
                                   rtol=1e-12, atol=1e-14)
