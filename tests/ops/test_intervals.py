"""``torchvol.ops.intervals``: the kept intervals of empty-space skipping and early termination,
the C++ walk against its twin."""
import math

import pytest
import torch

import torchvol as tv
from torchvol.ops.intervals import occupied_intervals, occupied_intervals_torch
from torchvol.ops.ray_box import ray_box_intersect
from torchvol.ops.segmented import segment_ids

from tracking_scenes import BOUNDS, dense_grid, hard_rays, opaque_cube_walk_args, sparse_grid

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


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


def test_early_termination_does_less_work():
    _, _, ray_args, args = opaque_cube_walk_args()
    never = occupied_intervals(*args, math.inf)[0].numel()
    stopped = occupied_intervals(*args, -math.log(1e-5))[0].numel()
    assert stopped < 0.5 * never
    # T = exp(-50 s) reaches 1e-5 after s = 0.23: at most 24 intervals of 0.01 (+1) per ray.
    counts = torch.bincount(occupied_intervals(*args, -math.log(1e-5))[0], minlength=len(ray_args[2]))
    assert int(counts.max()) <= 25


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


@needs_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("stop", [math.inf, 0.5, 3.0])
def test_the_walk_in_chunks_keeps_the_twins_intervals_across_chunk_and_group_ends(dtype, stop):
    # The C++ walk computes the cells of 32 intervals at once and passes empty groups of G
    # intervals with one lookup: groups shorter than, as long as and longer than a chunk, on
    # rays of up to a few hundred intervals through random occupancies, stopping or not.
    generator = torch.Generator().manual_seed(3)
    for trial in range(6):
        n = 8 + 3 * trial
        keep = torch.rand(n, n, n, generator=generator, dtype=torch.float64) < 0.15 + 0.15 * trial
        density = keep * torch.rand(n, n, n, generator=generator, dtype=torch.float64) * 4
        grid = tv.DenseGrid(density.to(dtype), BOUNDS)
        origins = torch.randn(200, 3, generator=generator, dtype=torch.float64) * 2
        directions = torch.nn.functional.normalize(torch.randn(200, 3, generator=generator, dtype=torch.float64)
                                                   - origins * 0.3, dim=1)
        origins, directions = origins.to(dtype), directions.to(dtype)
        t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
        tracker = tv.MajorantGrid(grid, cell_size=1 + trial % 3)
        step = 0.004 + 0.01 * trial
        margin = 1e-3 * float(tracker.cell.min())
        args = (origins, directions, t_near, (t_far - t_near).clamp_min(0), tracker.pooled("occupancy", step, margin),
                tracker.pooled("minorant", step, margin), tracker.lo, 1 / tracker.cell)
        want = occupied_intervals_torch(*args, step, margin, stop, max_elements=1 << 20)
        assert int(want[2][-1]) > 0
        for every in (1, 31, 32, 33, 40, 100):
            groups = () if every == 1 else (every, tracker.pooled_groups(step, margin, every))
            got = torch.ops.torchvol.occupied_intervals(*args, step, margin, stop, *groups)
            for g, w in zip(got, want):
                assert torch.equal(g, w), (trial, every)


@needs_extension
def test_a_ray_of_more_intervals_than_int32_holds_is_an_error_not_a_crash():
    occupancy = torch.zeros(2, 2, 2, dtype=torch.bool)
    occupancy[0, 0, 0] = True  # (not every cell: the walk looks at each interval)
    with pytest.raises(RuntimeError, match="at most 2\\^31"):
        torch.ops.torchvol.occupied_intervals(
            torch.tensor([[-2.0, 0.1, 0.1]]), torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([1.0]), torch.tensor([2.0]),
            occupancy, torch.zeros(2, 2, 2), torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]), 1e-10, 0.0,
            math.inf)


@pytest.mark.parametrize("stop", [math.inf, 2.0])
def test_occupied_intervals_without_ray_index_and_segment_ids(stop):
    # ray_index=False drops only the first output (C++ and twin paths alike); segment_ids
    # rebuilds it from the offsets.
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
