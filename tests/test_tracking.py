import math
import sys

import pytest
import torch

import torchvol as tv
from torchvol.ops import occupied_intervals, ray_box_intersect

from torchvol import placement

from tracking_scenes import (
    ALWAYS_TRACK,
    BOUNDS,
    dense_grid,
    hard_rays,
    opaque_cube_walk_args,
    sparse_grid,
    tracked_render,
)

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def tracked_transmittance(*args, **kwargs):
    """``tv.transmittance`` under ``ALWAYS_TRACK``."""
    return tv.transmittance(*args, policy=ALWAYS_TRACK, **kwargs)


def place_intervals(*args, **kwargs):
    """``torchvol.placement.place_intervals`` under ``ALWAYS_TRACK``."""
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
    """Exact for every grid value that is not 0 and for parameters behind relu / softplus.

    A zero grid value inside an empty coarse cell gets no gradient with skipping
    (the full march gives it the gradient that would grow matter there); relu
    has derivative 0 there anyway, and softplus / exp never give exactly 0.
    """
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
    for a, b in zip(grads[0][:2], grads[1][:2]):  # parameters behind relu: exact everywhere
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
        assert a.abs().sum() > 0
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


def test_render_placement_on_a_fully_occupied_grid_stops_by_blocks():
    # Every coarse cell occupied: render finds the stop in blocks of stop_search_block_cells
    # coarse cells (here 16³ fine -> 8³ coarse cells of 0.25, 25 steps of 0.01 each), at or
    # after the per-interval walk's stop and at most one block later.
    grid, tracker, ray_args, args = opaque_cube_walk_args()
    per_interval = occupied_intervals(*args, -math.log(1e-5))[2].diff()
    placed = place_intervals(grid, *ray_args, 0.01, True, 1e-5, tracker)
    interval_index, by_blocks = placed.interval_index, placed.offsets.diff()
    t_near, t_far = ray_args[2], ray_args[2] + ray_args[3]
    full = torch.ceil((t_far - t_near).clamp_min(0) / 0.01).long()
    block = 25 * ALWAYS_TRACK.stop_search_block_cells
    assert torch.all(by_blocks >= per_interval) and torch.all(by_blocks <= torch.minimum(per_interval + block, full))
    assert int(by_blocks.sum()) < 0.5 * int(full.sum())
    # A prefix of each ray's march: no interval index is written (None, the offsets tell it).
    assert interval_index is None


@pytest.mark.parametrize("majorant", [False, True], ids=["built", "given"])
def test_early_termination_that_cannot_act_costs_no_search(monkeypatch, majorant):
    # Density > 0 everywhere and every ray's optical depth far below the stop: render marches
    # every step without building a majorant grid (or searching with the one it is given), and
    # the answer is the full march's; so does skipping alone. A thick medium still stops.
    placement_module = sys.modules["torchvol.placement"]
    rays = hard_rays(torch.float64, n=300)
    thin = tv.DenseGrid(dense_grid(torch.float64).density * 0.2, BOUNDS)  # optical depths < 6, stop at 11.5
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, thin.bounds)
    args = (rays.origins, rays.directions, t_near, t_far - t_near, 0.01)
    full = place_intervals(thin, *args, False, 0.0, None)
    assert full.interval_index is None  # the full march: each ray's first intervals, no index written
    tracker = tv.MajorantGrid(thin) if majorant else None
    calls = []
    real = placement_module.occupied_intervals
    monkeypatch.setattr(placement_module, "occupied_intervals", lambda *a, **k: calls.append(k) or real(*a, **k))
    if not majorant:
        monkeypatch.setattr(placement_module, "MajorantGrid", None)  # building one would fail
    for skip_empty, stop in ((True, 1e-5), (False, 1e-5), (True, 0.0)):
        calls.clear()
        placed = place_intervals(thin, *args, skip_empty, stop, tracker)
        assert placed.interval_index is None and torch.equal(placed.ray_index, full.ray_index)
        assert torch.equal(placed.offsets, full.offsets)
        # One walk, the full march's (no lookup_every: no stop search).
        assert calls == [{"ray_index": True, "interval_index": False}]
    monkeypatch.setattr(placement_module, "occupied_intervals", real)
    monkeypatch.setattr(placement_module, "MajorantGrid", tv.MajorantGrid)
    thick = tv.DenseGrid(thin.density * 40, BOUNDS)
    stopped = place_intervals(thick, *args, True, 1e-5, tv.MajorantGrid(thick) if majorant else None)
    assert stopped.ray_index.numel() < 0.7 * full.ray_index.numel()
    torch.testing.assert_close(tracked_render(thin, rays, 0.01, background=1.0).radiance,
                               tracked_render(thin, rays, 0.01, background=1.0, stop_transmittance=0).radiance,
                               rtol=0, atol=0)


def test_a_march_too_small_for_any_grid_builds_none(monkeypatch):
    # Fewer samples than small_march_samples_per_cell of the grid's cells: render marches every
    # step without building a majorant grid or bounding the density, and the answer is the full
    # march's (which early termination could only have approximated); a larger batch does build.
    placement_module = sys.modules["torchvol.placement"]  # (the default policy: 1/8)
    grid = sparse_grid(torch.float64)
    cells = grid.density.numel()
    rays = hard_rays(torch.float64, n=4)
    step = 0.2
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    assert float((t_far - t_near).sum()) / step < cells / 8  # the scene is small enough
    built, real_bounds = [], placement_module.footprint_bounds
    monkeypatch.setattr(placement_module, "MajorantGrid", lambda *a, **k: built.append(1) or tv.MajorantGrid(*a, **k))
    monkeypatch.setattr(placement_module, "footprint_bounds", None)  # bounding the density would fail
    small = tv.render(grid, rays, step, background=0.5)
    assert not built
    full = tv.render(grid, rays, step, background=0.5, skip_empty=False, stop_transmittance=0)
    for a, b in zip(small, full):
        assert torch.equal(a, b)
    monkeypatch.setattr(placement_module, "footprint_bounds", real_bounds)
    many = hard_rays(torch.float64, n=2000)
    tv.render(grid, many, 0.01, background=0.5)
    assert built


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_stop_check_never_changes_the_placement(dtype):
    # Near the stop (max optical depth around -log(1e-5) = 11.5), placement with the pre-check
    # must equal the stop search's: whenever the check skips the search, the search would have
    # kept every interval (its bound is the density's maximum, the search's the minorant).
    rays = hard_rays(dtype, n=400)
    base = dense_grid(torch.float64).density
    stopped = []
    for target in (8.0, 11.0, 11.4, 11.6, 12.5, 30.0):
        grid = tv.DenseGrid((base * (target / 12.0)).to(dtype), BOUNDS)
        tracker = tv.MajorantGrid(grid)
        t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
        args = (rays.origins, rays.directions, t_near, t_far - t_near)
        checked = place_intervals(grid, *args, 0.01, True, 1e-5, None)
        margin = 1e-3 * float(tracker.cell.min())
        per_block = max(1, int(ALWAYS_TRACK.stop_search_block_cells * float(tracker.cell.min()) // 0.01))
        searched = occupied_intervals(
            *args, torch.ones_like(tracker.occupancy), tracker.pooled("minorant", per_block * 0.01, margin), tracker.lo,
            1 / tracker.cell, 0.01, margin, -math.log(1e-5), lookup_every=per_block,
        )
        # (Both are prefixes of the march: the placement writes no interval index.)
        assert checked.interval_index is None and torch.equal(checked.offsets, searched[2]), target
        assert torch.equal(searched[1], torch.arange(len(searched[1])) - searched[2][:-1][searched[0]])
        full = torch.ceil((t_far - t_near).clamp_min(0) / 0.01).long()
        stopped.append(bool((searched[2].diff() < full).any()))
    assert stopped[0] is False and stopped[-1] is True  # both sides of the stop are covered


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


def test_render_skips_only_where_enough_cells_are_empty():
    SKIP_MIN_EMPTY_FRACTION = ALWAYS_TRACK.skip_min_empty_fraction
    rays = hard_rays(torch.float64, n=300)
    for empty_fraction in (0.03, 0.5):
        density = torch.ones(32, 32, 32, dtype=torch.float64)
        n_empty = int(round(32 * empty_fraction))
        density[:, :, :n_empty] = 0.0  # an empty slab of that width
        grid = tv.DenseGrid(density, BOUNDS)
        tracker = tv.MajorantGrid(grid)
        t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
        args = (rays.origins, rays.directions, t_near, t_far - t_near)
        kept = int(place_intervals(grid, *args, 0.01, True, 0.0, tracker).offsets[-1])
        full = int(place_intervals(grid, *args, 0.01, False, 0.0, tracker).offsets[-1])
        pooled_empty = 1.0 - float(tracker.pooled("occupancy", 0.01, 1e-3 * float(tracker.cell.min())).float().mean())
        if pooled_empty < SKIP_MIN_EMPTY_FRACTION:
            assert kept == full  # too little to skip: the full march
        else:
            assert kept < full
        assert (pooled_empty < SKIP_MIN_EMPTY_FRACTION) == (empty_fraction < SKIP_MIN_EMPTY_FRACTION)
        # Either way the same values.
        torch.testing.assert_close(tracked_render(grid, rays, 0.01, background=1.0).radiance,
                                   tracked_render(grid, rays, 0.01, background=1.0, skip_empty=False).radiance,
                                   rtol=1e-12, atol=1e-14)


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
    # Every module asks torchvol._ext.has_extension(), which reads _LOADED: patching that one flag
    # sends render, quadrature and ops to the twins (spied on here: they must really be reached).
    import torchvol._ext as ext
    import torchvol.ops as ops
    import torchvol.quadrature as quadrature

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
