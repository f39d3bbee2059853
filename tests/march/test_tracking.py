import sys

import pytest
import torch

import torchvol as tv
from torchvol.ops import ray_box_intersect

from torchvol.march import placement

from tracking_scenes import (
    ALWAYS_TRACK,
    BOUNDS,
    dense_grid,
    hard_rays,
    sparse_grid,
    tracked_render,
)

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def tracked_transmittance(*args, **kwargs):
    """``tv.transmittance`` under ``ALWAYS_TRACK``."""
    return tv.transmittance(*args, policy=ALWAYS_TRACK, **kwargs)


def place_intervals(*args, **kwargs):
    """``torchvol.march.placement.place_intervals`` under ``ALWAYS_TRACK``."""
    return placement.place_intervals(*args, policy=ALWAYS_TRACK, **kwargs)


# --------------------------------------------------------------------------- majorant grid


def test_majorant_and_minorant_bound_the_field_everywhere(dtype):
    grid = dense_grid(dtype, n=20)
    grid_sparse = sparse_grid(dtype, n=20)
    for g in (grid, grid_sparse):
        for cell_size in (1, 3, 8):
            tracker = tv.MajorantGrid(g, cell_size=cell_size)
            points = torch.rand(20000, 3, dtype=dtype) * 2 - 1
            sigma = g.lookup(points).density
            index = torch.floor((points - tracker.lo) / tracker.cell).long()
            index = torch.minimum(index, torch.tensor(tracker.majorant.shape[::-1]) - 1)
            majorant = tracker.majorant[index[:, 2], index[:, 1], index[:, 0]]
            minorant = tracker.minorant[index[:, 2], index[:, 1], index[:, 0]]
            assert bool((sigma <= majorant * (1 + 1e-6) + 1e-6).all())
            assert bool((sigma >= minorant * (1 - 1e-6) - 1e-6).all())
            occupied = tracker.occupancy[index[:, 2], index[:, 1], index[:, 0]]
            assert bool((sigma[~occupied] == 0).all())
            # tight: the bounds are attained at a fine-cell centre of the footprint, not loose
            assert float(tracker.majorant.max()) == pytest.approx(float(g.density.max()))


def test_majorant_update_policy():
    density = torch.zeros(16, 16, 16)
    grid = tv.DenseGrid(density, BOUNDS)
    tracker = tv.MajorantGrid(grid, cell_size=4, update_every=3)
    assert tracker.occupied_fraction == 0
    density[8, 8, 8] = 1.0  # the density changes in place during fitting
    assert [tracker.maybe_update(grid) for _ in range(3)] == [False, False, True]
    assert 0 < tracker.occupied_fraction < 0.2
    with pytest.raises(ValueError, match=r"majorant grid was built for resolution \(16, 16, 16\)"):
        tracked_render(tv.DenseGrid(torch.zeros(8, 8, 8), BOUNDS), hard_rays(torch.float32, 4), 0.1, majorant=tracker)
    for kwargs, message in [(dict(cell_size=0), "cell_size must be an int >= 1"), (dict(threshold=-1.0), "threshold"),
                            (dict(update_every=0), "update_every")]:
        with pytest.raises(ValueError, match=message):
            tv.MajorantGrid(grid, **kwargs)


# --------------------------------------------------------------------------- skipping is exact


@pytest.mark.parametrize("quadrature", tv.QUADRATURES)
@pytest.mark.parametrize("make_grid", [sparse_grid, dense_grid], ids=["sparse", "dense"])
@pytest.mark.parametrize("step", [0.013, 0.05, 0.4])
def test_skipping_gives_the_full_march_answer(make_grid, quadrature, step):
    dtype = torch.float64
    grid = make_grid(dtype)
    rays = hard_rays(dtype)
    full = tracked_render(grid, rays, step, background=[0.3, 0.7], quadrature=quadrature, skip_empty=False, stop_transmittance=0)
    skip = tracked_render(grid, rays, step, background=[0.3, 0.7], quadrature=quadrature, skip_empty=True, stop_transmittance=0)
    for a, b in zip(full, skip):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)


def test_skipping_gradients_match_the_full_march():
    """Equal to rounding for every grid value, zeros inside empty coarse cells included (skipping
    restores the gradient that would grow matter there, docs/physics.md G1–G4), and so for
    parameters behind relu (derivative 0 at the zeros anyway)."""
    dtype = torch.float64
    base = sparse_grid(dtype, emission=True)
    generator = torch.Generator().manual_seed(5)
    raw_density = (base.density - (base.density == 0).to(dtype) * torch.rand(base.density.shape, generator=generator, dtype=dtype)).requires_grad_()
    raw_emission = (base.emission - (base.emission == 0).to(dtype)).requires_grad_()
    rays = hard_rays(dtype, n=600)
    grads, value_grads = [], []
    for skip in (False, True):
        density, emission = torch.relu(raw_density), torch.relu(raw_emission)
        grid = tv.DenseGrid(density, BOUNDS, emission=emission, validate=False)
        out = tracked_render(grid, rays, 0.03, background=0.5, skip_empty=skip, stop_transmittance=0)
        loss = out.radiance.square().sum() + out.depth.sum()
        grads.append(torch.autograd.grad(loss, (raw_density, raw_emission, density, emission)))
    for a, b in zip(grads[0], grads[1]):  # raw parameters behind relu, then the grid values themselves
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
        assert a.abs().sum() > 0
    zeros = (grads[0][2] != 0) & (base.density == 0)
    assert zeros.any()  # zeros that the full march gives a gradient: skipping keeps it
    for a, b, values in zip(grads[0][2:], grads[1][2:], (base.density, base.emission)):  # grid values that are not 0
        nonzero = values != 0
        torch.testing.assert_close(b[nonzero], a[nonzero], rtol=1e-12, atol=1e-12)


def test_skipping_keeps_emission_where_density_is_zero():
    grid = sparse_grid(torch.float64, emission=True)
    tracker = tv.MajorantGrid(grid)
    no_emission = tv.MajorantGrid(tv.DenseGrid(grid.density, BOUNDS))
    assert tracker.occupied_fraction > no_emission.occupied_fraction


# --------------------------------------------------------------------------- early termination


def test_early_termination_error_is_within_its_bound():
    dtype = torch.float64
    z, y, x = torch.meshgrid(*(torch.linspace(-1, 1, 24, dtype=dtype),) * 3, indexing="ij")
    density = 30.0 + 20 * torch.sin(4 * x) * torch.cos(3 * z)  # optically thick: most rays stop early
    emission = (2.0 + torch.cos(5 * y))[None]
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    rays = hard_rays(dtype, n=800)
    full = tracked_render(grid, rays, 0.01, background=1.0, stop_transmittance=0)
    for eps in (1e-2, 1e-5):
        stopped = tracked_render(grid, rays, 0.01, background=1.0, stop_transmittance=eps)
        # Behind the stop, at most background + (max emission / min density) can arrive.
        bound = eps * (1.0 + float(emission.max()) / float(density.min()))
        assert float((stopped.radiance - full.radiance).abs().max()) <= bound
        assert float((stopped.transmittance - full.transmittance).abs().max()) <= eps
        assert float((stopped.radiance - full.radiance).abs().max()) > 0  # it did stop some rays


def test_render_under_inference_mode():
    # Inference tensors have no version counter: the pooled-grid cache must not need one.
    density = torch.rand(16, 16, 16) * (torch.rand(16, 16, 16) > 0.6)
    grid = tv.DenseGrid(density, BOUNDS, albedo=0.5)
    rays = hard_rays(torch.float32, n=100)
    light = [tv.DirectionalLight([0.2, 0.1, -1.0], 1.0)]
    with torch.no_grad():
        expected = tracked_render(grid, rays, 0.05, lights=light).radiance
    with torch.inference_mode():
        got = tracked_render(grid, rays, 0.05, lights=light).radiance
        tracker = tv.MajorantGrid(grid)
        tracker.pooled("occupancy", 0.05, 1e-4)
        tracker.pooled("occupancy", 0.05, 1e-4)
    torch.testing.assert_close(got, expected)


def test_pooled_grids_are_cached_until_the_grids_change():
    grid = tv.DenseGrid(torch.rand(8, 8, 8) * (torch.rand(8, 8, 8) > 0.5), BOUNDS)
    tracker = tv.MajorantGrid(grid)
    first = tracker.pooled("minorant", 0.05, 1e-4)
    assert tracker.pooled("minorant", 0.05, 1e-4) is first  # cached
    tracker.minorant = tracker.minorant + 1.0  # replaced
    assert torch.equal(tracker.pooled("minorant", 0.05, 1e-4), first + 1.0)
    tracker.minorant.mul_(0.0)  # modified in place
    assert float(tracker.pooled("minorant", 0.05, 1e-4).abs().max()) == 0.0
    tracker.update(grid)
    assert torch.equal(tracker.pooled("minorant", 0.05, 1e-4), first)
    fraction = tracker.pooled_occupied_fraction(0.05, 1e-4)
    assert fraction == float(tracker.pooled("occupancy", 0.05, 1e-4).float().mean())
    tracker.occupancy = torch.zeros_like(tracker.occupancy)  # the cached fraction follows the grid
    assert tracker.pooled_occupied_fraction(0.05, 1e-4) == 0.0
    with pytest.raises(ValueError, match="what must be"):
        tracker.pooled("majorant", 0.05, 1e-4)


# --------------------------------------------------------------------------- C++ against torch twin


@needs_extension
def test_render_with_and_without_extension_agree(monkeypatch):
    # Every module asks torchvol.ops._ext.has_extension(), which reads _LOADED: patching that one flag
    # sends render, quadrature and ops to the twins (spied on here: they must really be reached).
    import torchvol.ops._ext as ext
    import torchvol.ops as ops
    import torchvol.march.quadrature as quadrature

    grid = sparse_grid(torch.float64, emission=True)
    rays = hard_rays(torch.float64, n=300)
    with_ext = tracked_render(grid, rays, 0.02, background=0.2)
    reached = set()

    def spy(module, name):
        # The wrapper looks its twin up in the module that defines both (a torchvol.ops.* file).
        module = sys.modules[getattr(module, name).__module__]
        original = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, **k: reached.add(name) or original(*a, **k))

    for module, name in ((ops, "occupied_intervals_torch"), (ops, "trilinear_torch"),
                         (ops, "ray_box_intersect_torch"), (quadrature, "composite_rays_torch"),
                         (quadrature, "interval_nodes_torch")):
        spy(module, name)
    monkeypatch.setattr(ext, "_LOADED", False)
    without = tracked_render(grid, rays, 0.02, background=0.2)
    assert reached == {"occupied_intervals_torch", "trilinear_torch", "ray_box_intersect_torch",
                       "composite_rays_torch", "interval_nodes_torch"}
    for a, b in zip(with_ext, without):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- stress


def test_stress_empty_and_all_occupied_and_long_rays():
    rays = hard_rays(torch.float32, n=300)
    empty = tv.DenseGrid(torch.zeros(16, 16, 16), BOUNDS)
    out = tracked_render(empty, rays, 0.01, background=1.0)
    assert bool((out.transmittance == 1).all()) and bool((out.radiance == 1).all())
    full = tv.DenseGrid(torch.full((16, 16, 16), 0.3), BOUNDS)
    a = tracked_render(full, rays, 0.01, skip_empty=True)
    b = tracked_render(full, rays, 0.01, skip_empty=False, stop_transmittance=0)
    torch.testing.assert_close(a.transmittance, b.transmittance)
    # 10^5 intervals on one ray: a 1000-unit box at step 0.01, mostly empty.
    density = torch.zeros(4, 4, 64)
    density[:, :, 30] = 0.01
    long_grid = tv.DenseGrid(density, [[0.0, 0, 0], [1000.0, 1, 1]])
    long_ray = tv.Rays(torch.tensor([[-1.0, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]]))
    skip = tracked_transmittance(long_grid, long_ray, step_size=0.01)
    march = tracked_transmittance(long_grid, long_ray, step_size=0.01, skip_empty=False)
    torch.testing.assert_close(skip, march, rtol=1e-6, atol=0)
    assert 0.5 < float(skip) < 1.0


def test_bad_tracking_arguments():
    grid = sparse_grid(torch.float32)
    rays = hard_rays(torch.float32, n=4)
    with pytest.raises(ValueError, match=r"stop_transmittance must be a number in \[0, 1\)"):
        tracked_render(grid, rays, 0.1, stop_transmittance=1.5)
    with pytest.raises(TypeError, match="majorant must be a torchvol.MajorantGrid"):
        tracked_render(grid, rays, 0.1, majorant="grid")


def test_stress_huge_batch_in_chunks():
    # 2^20 rays, a homogeneous box: every chunk must give Beer–Lambert, and misses stay at T = 1.
    generator = torch.Generator().manual_seed(6)
    n = 1 << 20
    origins = torch.rand(n, 3, generator=generator) * 4 - 2
    directions = torch.nn.functional.normalize(torch.randn(n, 3, generator=generator), dim=-1)
    rays = tv.Rays(origins, directions, validate=False)
    grid = tv.DenseGrid(torch.full((4, 4, 4), 0.7), BOUNDS)
    t = tracked_transmittance(grid, rays, step_size=0.5, max_samples=1 << 18)
    t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
    torch.testing.assert_close(t, torch.exp(-0.7 * (t_far - t_near)), rtol=1e-5, atol=1e-6)
    assert 0.2 < float((t == 1).float().mean()) < 0.9
