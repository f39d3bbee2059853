import math
import sys

import pytest
import torch

import torchvol as tv
from torchvol.ops import (
    ray_points,
    ray_points_torch,
    segment_broadcast,
    segment_broadcast_torch,
    occupied_voxels_torch,
    trilinear_torch,
    footprint_bounds_torch,
    occupied_intervals,
    occupied_intervals_torch,
    ray_box_intersect,
    segmented_cumsum,
    segmented_cumsum_torch,
    segmented_sum,
    segmented_sum_torch,
    window_reduce_torch,
)

from torchvol import placement
from torchvol.tracking import footprint_max

from conftest import random_rays

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


#: These tests are about the skipping and termination machinery: render must not skip it
#: for marches too small to pay for a majorant grid (tested on its own below).
ALWAYS_TRACK = tv.PlacementPolicy(small_march_samples_per_cell=0.0)


def tracked_render(*args, **kwargs):
    """``tv.render`` under ``ALWAYS_TRACK``."""
    return tv.render(*args, policy=ALWAYS_TRACK, **kwargs)


def tracked_transmittance(*args, **kwargs):
    """``tv.transmittance`` under ``ALWAYS_TRACK``."""
    return tv.transmittance(*args, policy=ALWAYS_TRACK, **kwargs)


def place_intervals(*args, **kwargs):
    """``torchvol.placement.place_intervals`` under ``ALWAYS_TRACK``."""
    return placement.place_intervals(*args, policy=ALWAYS_TRACK, **kwargs)
BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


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


def test_sparse_scene_places_far_fewer_samples():
    grid = sparse_grid(torch.float32)
    rays = hard_rays(torch.float32)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    tracker = tv.MajorantGrid(grid)
    occupancy, minorant = tracker.pooled("occupancy", 0.01, 1e-4), tracker.pooled("minorant", 0.01, 1e-4)
    args = (rays.origins, rays.directions, t_near, t_far - t_near)
    kept = occupied_intervals(*args, occupancy, minorant, tracker.lo, 1 / tracker.cell, 0.01, 1e-4, math.inf)[0]
    everything = torch.ceil((t_far - t_near) / 0.01).sum()
    assert 0 < kept.numel() < 0.1 * float(everything)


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


def opaque_cube_walk_args(dtype=torch.float32):
    """A fully occupied σ = 50 cube, 200 hard rays: (grid, tracker, ray args, walk args at step 0.01)."""
    grid = tv.DenseGrid(torch.full((16, 16, 16), 50.0, dtype=dtype), BOUNDS)
    rays = hard_rays(dtype, n=200)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    tracker = tv.MajorantGrid(grid)
    occupancy, minorant = tracker.pooled("occupancy", 0.01, 1e-4), tracker.pooled("minorant", 0.01, 1e-4)
    ray_args = (rays.origins, rays.directions, t_near, t_far - t_near)
    return grid, tracker, ray_args, (*ray_args, occupancy, minorant, tracker.lo, 1 / tracker.cell, 0.01, 1e-4)


def test_early_termination_does_less_work():
    _, _, ray_args, args = opaque_cube_walk_args()
    never = occupied_intervals(*args, math.inf)[0].numel()
    stopped = occupied_intervals(*args, -math.log(1e-5))[0].numel()
    assert stopped < 0.5 * never
    # T = exp(-50 s) reaches 1e-5 after s = 0.23: at most 24 intervals of 0.01 (+1) per ray.
    counts = torch.bincount(occupied_intervals(*args, -math.log(1e-5))[0], minlength=len(ray_args[2]))
    assert int(counts.max()) <= 25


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


def test_optical_depth_bound_walk_is_exact_and_bounds_the_optical_depth(dtype):
    # The twin integrates the piecewise-constant field exactly per cell: on a constant field it is
    # value * path length; with the density's footprint maximum per block, it bounds the optical depth.
    from torchvol.ops import optical_depth_reaches, optical_depth_reaches_torch, sample_collisions_torch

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
@pytest.mark.parametrize("stop", [math.inf, 2.0])
@pytest.mark.parametrize("step", [0.007, 0.05, 0.6])
def test_occupied_intervals_cpp_matches_torch_twin(dtype, step, stop):
    for grid in (sparse_grid(dtype), dense_grid(dtype)):
        rays = hard_rays(dtype, n=700)
        t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
        tracker = tv.MajorantGrid(grid, cell_size=5)
        margin = 1e-3 * float(tracker.cell.min())
        occupancy, minorant = tracker.pooled("occupancy", step, margin), tracker.pooled("minorant", step, margin)
        args = (rays.origins, rays.directions, t_near, t_far - t_near, occupancy, minorant, tracker.lo,
                1 / tracker.cell)
        got = torch.ops.torchvol.occupied_intervals(*args, step, margin, stop)
        want = occupied_intervals_torch(*args, step, margin, stop, max_elements=5000)
        for g, w in zip(got, want):
            assert torch.equal(g, w)
        # Passing empty groups of G intervals at once keeps exactly the same intervals.
        for every in (2, 7):
            groups = tracker.pooled_groups(step, margin, every)
            grouped = torch.ops.torchvol.occupied_intervals(*args, step, margin, stop, every, groups)
            twin = occupied_intervals_torch(*args, step, margin, stop, every, groups, max_elements=5000)
            for g, t, w in zip(grouped, twin, want):
                assert torch.equal(g, w) and torch.equal(t, w)
    # Bounds per group of 3 intervals (every cell occupied, minorant pooled for the group).
    grid = dense_grid(dtype)
    rays = hard_rays(dtype, n=700)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    tracker = tv.MajorantGrid(grid, cell_size=5)
    margin = 1e-3 * float(tracker.cell.min())
    args = (rays.origins, rays.directions, t_near, t_far - t_near, torch.ones_like(tracker.occupancy),
            tracker.pooled("minorant", 3 * step, margin), tracker.lo, 1 / tracker.cell)
    got = torch.ops.torchvol.occupied_intervals(*args, step, margin, stop, 3)
    want = occupied_intervals_torch(*args, step, margin, stop, 3, max_elements=5000)
    for g, w in zip(got, want):
        assert torch.equal(g, w)
    if stop < math.inf:  # the group bound stops no sooner than the per-interval walk
        fine = (*args[:5], tracker.pooled("minorant", step, margin), *args[6:])
        per_interval = occupied_intervals_torch(*fine, step, margin, stop)[2].diff()
        assert torch.all(got[2].diff() >= per_interval)


@pytest.mark.parametrize("stop", [math.inf, 2.0])
def test_occupied_intervals_without_ray_index_and_segment_ids(stop):
    # ray_index=False drops only the first output (C++ and twin paths alike); segment_ids
    # rebuilds it from the offsets.
    from torchvol.ops import segment_ids

    grid = sparse_grid(torch.float64)
    rays = hard_rays(torch.float64, n=300)
    tracker = tv.MajorantGrid(grid)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    args = (rays.origins, rays.directions, t_near, t_far - t_near, tracker.pooled("occupancy", 0.02, 1e-4),
            tracker.pooled("minorant", 0.02, 1e-4), tracker.lo, 1 / tracker.cell, 0.02, 1e-4, stop)
    rays_of, intervals, offsets = occupied_intervals(*args)
    empty, intervals_only, offsets_only = occupied_intervals(*args, ray_index=False)
    assert empty.shape == (0,) and empty.dtype == torch.int64
    assert torch.equal(intervals_only, intervals) and torch.equal(offsets_only, offsets)
    assert rays_of.numel() > 100 and torch.equal(segment_ids(offsets), rays_of)
    assert torch.equal(segment_ids(offsets, int(offsets[-1])), rays_of)
    if tv.has_extension():
        empty, intervals_only, _ = torch.ops.torchvol.occupied_intervals(*args, 1, None, False)
        assert empty.numel() == 0 and torch.equal(intervals_only, intervals)


@pytest.mark.parametrize("stop", [math.inf, 2.0])
def test_occupied_intervals_without_interval_index_on_a_full_occupancy(stop):
    # interval_index=False, occupancy true everywhere: each ray keeps its first intervals,
    # so only the second output is dropped (C++ and twin paths alike); on a partly empty
    # occupancy it is refused, since the index would be needed.
    grid, tracker, ray_args, args = opaque_cube_walk_args(torch.float64)
    everywhere = (*ray_args, torch.ones_like(tracker.occupancy), *args[5:], stop)
    rays_of, intervals, offsets = occupied_intervals(*everywhere)
    assert torch.equal(intervals, torch.arange(len(intervals)) - offsets[:-1][rays_of])
    same_rays, empty, same_offsets = occupied_intervals(*everywhere, interval_index=False)
    assert empty.shape == (0,) and empty.dtype == torch.int64
    assert torch.equal(same_rays, rays_of) and torch.equal(same_offsets, offsets)
    sparse = tv.MajorantGrid(sparse_grid(torch.float64))
    partly = (*ray_args, sparse.pooled("occupancy", 0.01, 1e-4), sparse.pooled("minorant", 0.01, 1e-4), sparse.lo,
              1 / sparse.cell, 0.01, 1e-4, stop)
    with pytest.raises((ValueError, RuntimeError), match="interval_index=False needs an occupancy"):
        occupied_intervals(*partly, interval_index=False)


def test_nan_bounds_never_stop_a_ray_and_a_nan_majorant_is_occupied():
    # A NaN lower bound makes the running optical depth NaN, which never reaches the stop:
    # the C++ walk and its twin keep every later interval alike. A NaN majorant (where the
    # footprint bound met the NaN) counts as occupied, never as empty.
    grid, tracker, ray_args, args = opaque_cube_walk_args(torch.float64)
    minorant = args[5].clone()
    minorant.view(-1)[::3] = float("nan")
    walk = (*args[:5], minorant, *args[6:], -math.log(1e-5))
    got = occupied_intervals(*walk)
    want = occupied_intervals_torch(*walk)
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    assert int(got[2][-1]) > int(occupied_intervals(*args, -math.log(1e-5))[2][-1])
    density = torch.zeros(8, 8, 8, dtype=torch.float64)
    density[0, 0, 0] = float("nan")
    nan_grid = tv.MajorantGrid(tv.DenseGrid(density, BOUNDS, validate=False))
    assert bool(nan_grid.occupancy[0, 0, 0]) and not bool(nan_grid.occupancy[-1, -1, -1])


@needs_extension
def test_occupied_intervals_opcheck():
    grid = sparse_grid(torch.float64)
    rays = hard_rays(torch.float64, n=50)
    t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    tracker = tv.MajorantGrid(grid)
    occupancy, minorant = tracker.pooled("occupancy", 0.05, 1e-4), tracker.pooled("minorant", 0.05, 1e-4)
    args = (rays.origins, rays.directions, t_near, t_far - t_near, occupancy, minorant, tracker.lo, 1 / tracker.cell,
            0.05, 1e-4, 3.0)
    torch.library.opcheck(torch.ops.torchvol.occupied_intervals.default, args,
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
def test_occupied_voxels_cpp_matches_twin(dtype):
    generator = torch.Generator().manual_seed(4)
    density = torch.rand(5, 6, 7, generator=generator, dtype=dtype) * (torch.rand(5, 6, 7, generator=generator) > 0.5)
    emission = torch.randn(3, 5, 6, 7, generator=generator, dtype=dtype) * (torch.rand(3, 5, 6, 7, generator=generator) > 0.9)
    emission[:, :2] = 0.0
    emission[1, 0, 0, 0] = -0.5  # negative emission is non-zero too
    emission[2, 0, 0, 1] = float("nan")  # so is NaN (it must not be skipped out of sight)
    density[0, 1, 0] = float("nan")  # NaN density is not above the threshold
    for threshold in (0.0, 0.5):
        got = torch.ops.torchvol.occupied_voxels(density, emission, threshold)
        assert torch.equal(got, occupied_voxels_torch(density, emission, threshold))
        assert 0 < int(got.sum()) < got.numel()
    torch.library.opcheck(torch.ops.torchvol.occupied_voxels.default, (density, emission, 0.0),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (5, 4, 3, 1), (6, 7, 5, 3)])
def test_trilinear_cpp_matches_grid_sample_twin_values_and_gradients(dtype, shape):
    generator = torch.Generator().manual_seed(sum(shape))
    volume = torch.rand(shape, generator=generator, dtype=dtype).requires_grad_()
    # Points inside, on and beyond the border (clamped), as the renderer's rounding can give.
    points = (torch.rand(500, 3, generator=generator, dtype=dtype) * 1.4 - 0.2).requires_grad_()
    origin = torch.tensor([0.05, -0.1, 0.02], dtype=dtype)
    scale = torch.tensor([shape[2] - 1, shape[1] - 1, shape[0] - 1], dtype=dtype).clamp_min(1) * 1.1
    ours = torch.ops.torchvol.trilinear(volume, points, origin, scale)
    twin = trilinear_torch(volume, points, origin, scale)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(ours, twin, **tol)
    weights = torch.rand(ours.shape, generator=generator, dtype=dtype)
    grads = torch.autograd.grad((ours * weights).sum(), (volume, points))
    twin_grads = torch.autograd.grad((twin * weights).sum(), (volume, points))
    torch.testing.assert_close(grads[0], twin_grads[0], **tol)
    torch.testing.assert_close(grads[1], twin_grads[1], **tol)
    # A non-contiguous volume gives the same values.
    strided = volume.detach().permute(3, 0, 1, 2).contiguous().permute(1, 2, 3, 0)
    torch.testing.assert_close(torch.ops.torchvol.trilinear(strided, points.detach(), origin, scale), ours.detach())


@needs_extension
def test_trilinear_volume_gradient_by_slabs_matches_twin_and_is_thread_independent():
    """Many points: the volume gradient is scattered by z-slabs, one task each (points
    crossing slab cuts, clamped ones and points bunched in z included): equal to the
    grid_sample twin's, and bitwise the same on 1 and 2 threads."""
    g = torch.Generator().manual_seed(4)
    volume = torch.rand(9, 6, 7, 2, generator=g, dtype=torch.float64)
    points = torch.rand(30000, 3, generator=g, dtype=torch.float64) * 1.4 - 0.2
    points[:10000, 2] = points[:10000, 2] * 0.1 + 0.6  # most points in a few z cells
    origin, scale = torch.zeros(3, dtype=torch.float64), torch.tensor([6.0, 5.0, 8.0], dtype=torch.float64)
    grad = torch.rand(30000, 2, generator=g, dtype=torch.float64)
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append(torch.ops.torchvol.trilinear_backward(grad, volume, points, origin, scale, True, True))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])
    leaf = volume.clone().requires_grad_()
    (trilinear_torch(leaf, points, origin, scale) * grad).sum().backward()
    torch.testing.assert_close(results[1][0], leaf.grad, rtol=1e-12, atol=1e-12)


@needs_extension
def test_trilinear_reads_channels_first_grids_in_place():
    """A (C, D, H, W) grid permuted to (D, H, W, C) is read with its strides: same values
    and gradients as a contiguous copy, the volume gradient in the volume's layout."""
    g = torch.Generator().manual_seed(2)
    volume = torch.rand(3, 5, 4, 6, generator=g, dtype=torch.float64)
    points = torch.rand(40, 3, generator=g, dtype=torch.float64) * 1.2 - 0.1
    origin, scale = torch.zeros(3, dtype=torch.float64), torch.tensor([5.0, 3.0, 4.0], dtype=torch.float64)
    strided = volume.clone().requires_grad_()
    view = strided.permute(1, 2, 3, 0)
    assert not view.is_contiguous()
    copy = view.detach().contiguous().requires_grad_()
    weights = torch.rand(40, 3, generator=g, dtype=torch.float64)
    a = torch.ops.torchvol.trilinear(view, points, origin, scale)
    b = torch.ops.torchvol.trilinear(copy, points, origin, scale)
    assert torch.equal(a, b)
    (a * weights).sum().backward()
    (b * weights).sum().backward()
    torch.testing.assert_close(strided.grad.permute(1, 2, 3, 0), copy.grad, rtol=0, atol=1e-15)
    torch.library.opcheck(torch.ops.torchvol.trilinear.default, (view, points, origin, scale),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    sliced = volume.permute(1, 2, 3, 0)[:, 1:3]  # not a dense permutation: copied inside
    torch.testing.assert_close(torch.ops.torchvol.trilinear(sliced, points, origin, scale),
                               trilinear_torch(sliced, points, origin, scale))


@needs_extension
def test_trilinear_gradcheck_and_opcheck():
    generator = torch.Generator().manual_seed(9)
    volume = torch.rand(4, 3, 5, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    # Away from cell faces (the field has kinks there) and inside the grid (the border clamps).
    points = (torch.rand(40, 3, generator=generator, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    origin = torch.zeros(3, dtype=torch.float64)
    scale = torch.tensor([4.0, 2.0, 3.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda v, p: torch.ops.torchvol.trilinear(v, p, origin, scale), (volume, points))
    torch.library.opcheck(torch.ops.torchvol.trilinear.default, (volume, points, origin, scale),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1), (7, 5, 3), (16, 9, 12), (2, 33, 4)])
@pytest.mark.parametrize("cell_size", [1, 2, 3, 4])
def test_footprint_bounds_cpp_matches_torch_twin(dtype, shape, cell_size):
    volume = torch.rand(shape, generator=torch.Generator().manual_seed(sum(shape) + cell_size), dtype=dtype)
    volume[volume < 0.3] = 0.0  # ties and zeros, as in sparse media
    ours = torch.ops.torchvol.footprint_bounds(volume, cell_size)
    twin = footprint_bounds_torch(volume, cell_size)
    assert torch.equal(ours[0], twin[0]) and torch.equal(ours[1], twin[1])
    # A non-contiguous input gives the same answer.
    flipped = volume.transpose(0, 2).contiguous().transpose(0, 2)
    assert torch.equal(torch.ops.torchvol.footprint_bounds(flipped, cell_size)[0], ours[0])
    # Bool masks pool as any / all, like the max / min of their 0/1 values.
    mask = volume > 0
    any_, all_ = torch.ops.torchvol.footprint_bounds(mask, cell_size)
    assert any_.dtype == torch.bool and torch.equal(any_, ours[0] > 0) and torch.equal(all_, ours[1] > 0)
    assert all(torch.equal(a, b) for a, b in zip(footprint_bounds_torch(mask, cell_size), (any_, all_)))
    torch.library.opcheck(torch.ops.torchvol.footprint_bounds.default, (volume, cell_size),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1), (7, 5, 3), (16, 9, 12), (2, 33, 4)])
@pytest.mark.parametrize("span", [0, 1, 2, 5, 40])
def test_window_reduce_cpp_matches_torch_twin_and_definition(shape, span):
    g = torch.Generator().manual_seed(sum(shape) + span)
    volume = torch.rand(shape, generator=g, dtype=torch.float64)
    volume[volume < 0.3] = 0.0
    for vol, take_max in [(volume, True), (volume, False), (volume.float(), True), (volume > 0.8, True)]:
        ours = torch.ops.torchvol.window_reduce(vol, span, take_max)
        assert ours.dtype == vol.dtype and ours.shape == vol.shape
        assert torch.equal(ours, window_reduce_torch(vol, span, take_max))
        # The definition, at one cell: the reduction over the window starting there.
        d, h, w = (n // 2 for n in shape)
        window = vol[d : d + span + 1, h : h + span + 1, w : w + span + 1]
        expected = window.any() if vol.dtype == torch.bool else (window.max() if take_max else window.min())
        assert ours[d, h, w] == expected
        torch.library.opcheck(torch.ops.torchvol.window_reduce.default, (vol, span, take_max),
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    flipped = volume.transpose(0, 2).contiguous().transpose(0, 2)
    assert torch.equal(torch.ops.torchvol.window_reduce(flipped, span, False), window_reduce_torch(volume, span, False))
    with pytest.raises(RuntimeError, match="bool volumes take the max"):
        torch.ops.torchvol.window_reduce(volume > 0.5, span, False)


@needs_extension
def test_segmented_cumsum_cpp_matches_twin_opcheck_and_gradcheck(dtype):
    generator = torch.Generator().manual_seed(3)
    counts = torch.randint(0, 9, (40,), generator=generator)
    counts[5] = 0
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
    values = torch.rand(int(counts.sum()), generator=generator, dtype=dtype)
    for reverse in (False, True):
        torch.testing.assert_close(
            torch.ops.torchvol.segmented_cumsum(values, offsets, reverse), segmented_cumsum_torch(values, offsets, reverse)
        )
    v64 = values.double().requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.segmented_cumsum.default, (v64, offsets, False))
    assert torch.autograd.gradcheck(lambda v: segmented_cumsum(v, offsets), (v64,))
    assert torch.autograd.gradcheck(lambda v: segmented_cumsum_torch(v, offsets), (v64,))


def random_segments(seed: int, n: int = 30):
    """(generator, counts (n,), offsets (n + 1,)) of packed segments of 0..6 values, the first empty."""
    generator = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 7, (n,), generator=generator)
    counts[0] = 0
    return generator, counts, torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])


@needs_extension
@pytest.mark.parametrize("channels", [None, 3])
def test_segmented_sum_cpp_matches_twin_opcheck_and_gradcheck(dtype, channels):
    generator, counts, offsets = random_segments(4)
    shape = (int(counts.sum()),) if channels is None else (int(counts.sum()), channels)
    values = torch.rand(shape, generator=generator, dtype=dtype)
    got = torch.ops.torchvol.segmented_sum(values, offsets)
    torch.testing.assert_close(got, segmented_sum_torch(values, offsets))
    assert got.shape == (30,) + shape[1:] and bool((got[0] == 0).all())
    v64 = values.double().requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.segmented_sum.default, (v64, offsets))
    assert torch.autograd.gradcheck(lambda v: segmented_sum(v, offsets), (v64,))


@needs_extension
@pytest.mark.parametrize("channels", [None, 3])
def test_segment_broadcast_cpp_matches_twin_opcheck_and_gradcheck(dtype, channels):
    generator, counts, offsets = random_segments(5)
    shape = (30,) if channels is None else (30, channels)
    values = torch.rand(shape, generator=generator, dtype=dtype)
    got = torch.ops.torchvol.segment_broadcast(values, offsets)
    assert torch.equal(got, segment_broadcast_torch(values, offsets))
    assert got.shape == (int(counts.sum()),) + shape[1:]
    v64 = values.double().requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.segment_broadcast.default, (v64, offsets))
    assert torch.autograd.gradcheck(lambda v: segment_broadcast(v, offsets), (v64,))
    # With segment ids the twin path gathers (no output-size sync on GPUs): the same values.
    ids = torch.repeat_interleave(torch.arange(30), counts)
    assert torch.equal(segment_broadcast_torch(values, offsets), values.index_select(0, ids))
    # Its backward is segmented_sum and the other way round: second derivatives too.
    assert torch.autograd.gradgradcheck(lambda v: segment_broadcast(v, offsets), (v64,))
    m64 = torch.rand(int(counts.sum()), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradgradcheck(lambda v: segmented_sum(v, offsets), (m64,))


@needs_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("nodes", [1, 2])
def test_ray_points_cpp_matches_twin_opcheck_and_gradcheck(dtype, nodes):
    g = torch.Generator().manual_seed(nodes)
    counts = torch.tensor([0, 3, 1, 0, 7, 2])
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
    base, directions = (torch.randn(len(counts), 3, generator=g, dtype=dtype) for _ in range(2))
    distances = torch.rand(int(counts.sum()), nodes, generator=g, dtype=dtype)
    ours = ray_points(base, directions, offsets, distances)
    twin = ray_points_torch(base, directions, offsets, distances)
    assert ours.shape == (int(counts.sum()), nodes, 3)
    torch.testing.assert_close(ours, twin, rtol=0, atol=0)
    leaves = [x.clone().requires_grad_() for x in (base, directions, distances)]
    weights = torch.randn(ours.shape, generator=g, dtype=dtype)
    (ray_points(leaves[0], leaves[1], offsets, leaves[2]) * weights).sum().backward()
    twin_leaves = [x.clone().requires_grad_() for x in (base, directions, distances)]
    (ray_points_torch(twin_leaves[0], twin_leaves[1], offsets, twin_leaves[2]) * weights).sum().backward()
    for a, b in zip(leaves, twin_leaves):
        torch.testing.assert_close(a.grad, b.grad)
    torch.library.opcheck(torch.ops.torchvol.ray_points.default, (leaves[0], leaves[1], offsets, leaves[2]))
    if dtype == torch.float64:
        assert torch.autograd.gradcheck(lambda b, d, s: ray_points(b, d, offsets, s), leaves)


def test_segmented_cumsum_is_per_segment_not_global():
    # A huge first segment must not cost the later ones their precision (float32, scanned in float64).
    values = torch.cat([torch.full((1000,), 1e6), torch.full((3,), 1e-3)]).float()
    offsets = torch.tensor([0, 1000, 1003])
    for scan in (segmented_cumsum, segmented_cumsum_torch):
        out = scan(values, offsets)
        torch.testing.assert_close(out[-3:], torch.tensor([0.0, 1e-3, 2e-3]), rtol=1e-6, atol=0)
    for total in (segmented_sum, segmented_sum_torch):
        torch.testing.assert_close(total(values, offsets), torch.tensor([1e9, 3e-3]), rtol=1e-6, atol=0)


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
