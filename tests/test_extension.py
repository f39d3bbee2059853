"""The extension as a whole: loading (or not) and saying so, its OpenMP build, its ops' results
whatever the thread count, and a render through every op against one through every twin.
Each op against its twin: ``tests/ops/``."""
import os
import subprocess
import sys

import pytest
import torch

import torchvol as tv

from conftest import random_rays

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def test_package_works_without_extension_and_says_so_once():
    code = (
        "import warnings, torch\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    import torchvol as tv\n"
        "    import torchvol.ops\n"
        "    grid = tv.DenseGrid(torch.full((4, 4, 4), 2.0), [[-1.0, -1, -1], [1, 1, 1]])\n"
        "    out = tv.render(grid, tv.Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]])), 0.1)\n"
        "    out = tv.render(grid, tv.Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]])), 0.1)\n"
        "assert not tv.has_extension()\n"
        "assert abs(out.transmittance.item() - torch.exp(torch.tensor(-4.0)).item()) < 1e-6\n"
        "print(sum('C++ extension' in str(w.message) for w in caught))\n"
    )
    env = dict(os.environ, TORCHVOL_DISABLE_EXTENSION="1")
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "1"


@needs_extension
@pytest.mark.skipif(not (sys.platform.startswith("linux") and torch.backends.openmp.is_available()),
                    reason="setup.py passes OpenMP flags on Linux builds of an OpenMP torch only")
def test_extension_is_compiled_with_openmp():
    # Without the flags at::parallel_for silently runs every C++ op on one thread.
    assert torch.ops.torchvol.compiled_with_openmp()


def _uneven_segments(seed=0):
    """Packed intervals of 3000 rays whose lengths ramp from 0 to 200 (many rays without any):
    enough work for the per-ray ops to cut it into several tasks, and cuts that equal ray
    counts would put in the wrong place."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.linspace(0, 200, 3000).long()
    counts[::5] = 0
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
    m = int(offsets[-1])
    return g, offsets, m, len(counts)


def _per_ray_op_results():
    g, offsets, m, r = _uneven_segments()
    density = torch.rand(m, generator=g) * 4
    length = torch.rand(m, generator=g) * 0.02 + 1e-3
    midpoint = torch.rand(m, generator=g)
    emission = torch.rand(m, 3, generator=g)
    ops = torch.ops.torchvol
    out = list(ops.composite_rays(density, length, midpoint, offsets, emission, False))
    grads = (torch.rand(r, 3, generator=g), torch.rand(r, generator=g), torch.rand(r, generator=g))
    out += ops.composite_rays_backward(*grads, density, length, midpoint, offsets, emission, False)
    out += [ops.segmented_cumsum(density, offsets, False), ops.segmented_cumsum(density, offsets, True),
            ops.segmented_sum(emission, offsets), ops.segment_broadcast(grads[0], offsets)]
    base, directions = torch.rand(r, 3, generator=g), torch.rand(r, 3, generator=g)
    distances = torch.rand(m, 2, generator=g)
    out.append(ops.ray_points(base, directions, offsets, distances))
    out += ops.ray_points_backward(torch.rand(m, 2, 3, generator=g), directions, offsets, distances)
    index = torch.cat([torch.arange(int(c)) for c in offsets.diff()])
    out += ops.interval_nodes(index, offsets, offsets.diff().float() * 0.01 + 0.005, None, 0.01, [0.5])
    volume = torch.rand(16, 12, 20, 4, generator=g)
    points = torch.rand(m, 3, generator=g) * 2.2 - 1.1
    origin, scale = torch.full((3,), -1.0), torch.tensor([9.5, 5.5, 7.5])
    out.append(ops.trilinear(volume, points, origin, scale))
    out += ops.trilinear_backward(torch.rand(m, 4, generator=g), volume, points, origin, scale, True, True)
    # The walks deal blocks of rays to the threads in turn: sorted rays, misses last.
    origins, directions = (x.float() for x in random_rays(5000, g, spread=2.0))
    bounds = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    t_near, t_far = ops.ray_box_intersect(origins, directions, bounds)
    order = torch.argsort(ops.ray_order_keys(origins, directions, t_near, t_far - t_near, bounds, 5))
    walk = (origins[order], directions[order], t_near[order], (t_far - t_near)[order])
    occupancy = torch.rand(8, 8, 8, generator=g) > 0.5
    minorant = torch.rand(8, 8, 8, generator=g) * 3
    cell = torch.full((3,), 0.25)
    out += ops.occupied_intervals(*walk, occupancy, minorant, bounds[0], 1 / cell, 0.02, 1e-4, 3.0)
    out.append(ops.optical_depth_reaches(*walk, minorant, bounds[0], cell, 2.0))
    out += ops.sample_collisions(*walk[:3], walk[2] + walk[3], minorant, minorant * 0.5, bounds[0], cell, 7)
    return out


@needs_extension
def test_per_ray_ops_give_the_same_bits_whatever_the_thread_count():
    # The per-ray ops cut uneven rays into tasks of equal work and trilinear's backward into
    # z slabs per thread: neither may change a value.
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _per_ray_op_results()
        torch.set_num_threads(max(2, threads))
        many = _per_ray_op_results()
    finally:
        torch.set_num_threads(threads)
    assert len(one) == len(many)
    for a, b in zip(one, many):
        assert torch.equal(a, b)


SCENE_FOR_BOTH_PATHS = """
import torch, torchvol as tv
g = torch.Generator().manual_seed(0)
density = torch.rand(12, 10, 14, generator=g, dtype=torch.float64) * 4
density[..., :6] = 0.0  # empty space to skip (a slab of coarse cells)
density[density < 0.5] = 0.0
emission = torch.rand(2, 12, 10, 14, generator=g, dtype=torch.float64)
emission[..., :6] = 0.0
density.requires_grad_(); emission.requires_grad_()
grid = tv.DenseGrid(density, [[-1.0, -1, -1], [1, 1, 1]], emission=emission, albedo=0.7)
origins = torch.tensor([[0.1, -0.2, -3.0]], dtype=torch.float64).expand(64, 3).contiguous()
directions = torch.stack([torch.linspace(-0.3, 0.3, 64, dtype=torch.float64),
                          torch.linspace(0.2, -0.2, 64, dtype=torch.float64),
                          torch.ones(64, dtype=torch.float64)], dim=-1)
lights = [tv.DirectionalLight([0.3, 0.2, -1.0], 2.0), tv.PointLight([0.2, 0.1, 2.5], 5.0)]
out = tv.render(grid, tv.Rays(origins, directions), 0.05, lights=lights, phase=tv.HenyeyGreenstein(0.3),
                background=0.5, shadow="volume", light_volume_spacing=0.2, stop_transmittance=1e-2)
out.radiance.sum().backward()
result = (tv.has_extension(), out.radiance.detach(), out.transmittance.detach(), density.grad, emission.grad)
"""


@needs_extension
def test_render_with_and_without_the_extension_agree(tmp_path):
    # Every C++ op against its torch twin end to end: skipping, early termination (at 1e-2), light volumes for
    # both light types, lookups and their gradients, in float64.
    path = tmp_path / "twin.pt"
    code = SCENE_FOR_BOTH_PATHS + f"torch.save(result, {str(path)!r})\n"
    env = dict(os.environ, TORCHVOL_DISABLE_EXTENSION="1")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, timeout=300)
    twin = torch.load(path)
    namespace = {}
    exec(SCENE_FOR_BOTH_PATHS, namespace)
    ours = namespace["result"]
    assert ours[0] and not twin[0]
    assert tv.MajorantGrid(namespace["grid"]).occupied_fraction < 0.9  # so skipping runs
    for a, b in zip(ours[1:], twin[1:]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
