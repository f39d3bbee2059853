"""Placement (torchvol/march/placement.py): which intervals a march keeps, and the policy that picks the walk.

Skipping and early termination keep the full march's answer (or stay within its bound); these
tests check the walk choices themselves: the stop search, the pre-checks that avoid it or the
majorant grid when they cannot pay, the reuse of a given majorant, and the empty-fraction
thresholds.
"""
import dataclasses
import math
import sys

import pytest
import torch

import torchvol as tv
from torchvol.march import placement
from torchvol.ops import occupied_intervals, ray_box_intersect

from tracking_scenes import ALWAYS_TRACK, BOUNDS, dense_grid, hard_rays, opaque_cube_walk_args, sparse_grid, tracked_render


def place_intervals(*args, **kwargs):
    """``torchvol.march.placement.place_intervals`` under ``ALWAYS_TRACK``."""
    return placement.place_intervals(*args, policy=ALWAYS_TRACK, **kwargs)


def test_render_placement_on_a_fully_occupied_grid_stops_where_the_minorant_says():
    # Every coarse cell occupied: render's walk reads only the minorant (pooled over each
    # interval's reach) and keeps each ray's intervals up to its stop: the per-interval walk's.
    grid, tracker, ray_args, args = opaque_cube_walk_args()
    per_interval = occupied_intervals(*args, -math.log(1e-5))[2].diff()
    placed = place_intervals(grid, *ray_args, 0.01, True, 1e-5, tracker)
    t_near, t_far = ray_args[2], ray_args[2] + ray_args[3]
    full = torch.ceil((t_far - t_near).clamp_min(0) / 0.01).long()
    assert torch.equal(placed.offsets.diff(), per_interval)
    assert int(per_interval.sum()) < 0.5 * int(full.sum())
    # A prefix of each ray's march: no interval index is written (None, the offsets tell it).
    assert placed.interval_index is None


@pytest.mark.parametrize("majorant", [False, True], ids=["built", "given"])
def test_early_termination_that_cannot_act_costs_no_search(monkeypatch, majorant):
    # Density > 0 everywhere and every ray's optical depth far below the stop: render marches
    # every step without building a majorant grid (or searching with the one it is given), and
    # the answer is the full march's; so does skipping alone. A thick medium still stops.
    placement_module = sys.modules["torchvol.march.placement"]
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
    placement_module = sys.modules["torchvol.march.placement"]  # (the default policy: 1/8)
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


def test_a_given_majorant_is_pooled_once_and_reused():
    # A given majorant pools its occupancy for the march's step once, whatever the march's size;
    # later marches of the same grid reuse it, and the answer is the full march's (skipping is exact).
    grid = sparse_grid(torch.float64, emission=True)
    majorant = tv.MajorantGrid(grid)
    rays, step = hard_rays(torch.float64, n=4), 0.05
    skipped = tv.render(grid, rays, step, background=0.5, stop_transmittance=0.0, majorant=majorant)
    pooled = dict(majorant._pooled)
    assert pooled
    again = tv.render(grid, rays, step, background=0.5, stop_transmittance=0.0, majorant=majorant)
    assert majorant._pooled.keys() == pooled.keys()
    full = tv.render(grid, rays, step, background=0.5, skip_empty=False, stop_transmittance=0.0)
    for a, b, c in zip(skipped, again, full):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-14)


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
        searched = occupied_intervals(
            *args, torch.ones_like(tracker.occupancy), tracker.pooled("minorant", 0.01, margin), tracker.lo,
            1 / tracker.cell, 0.01, margin, -math.log(1e-5),
        )
        # (Both are prefixes of the march: the placement writes no interval index.)
        assert checked.interval_index is None and torch.equal(checked.offsets, searched[2]), target
        assert torch.equal(searched[1], torch.arange(len(searched[1])) - searched[2][:-1][searched[0]])
        full = torch.ceil((t_far - t_near).clamp_min(0) / 0.01).long()
        stopped.append(bool((searched[2].diff() < full).any()))
    assert stopped[0] is False and stopped[-1] is True  # both sides of the stop are covered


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


def test_marches_with_gradients_skip_only_where_most_cells_are_empty(monkeypatch):
    # Where the skipped intervals' gradients are restored, skipping needs
    # skip_min_empty_fraction_with_gradient of the cells empty (the backward still visits every
    # skipped node); render tells placement whether it restores them.
    import torchvol.march.integrate as march

    policy = tv.PlacementPolicy(small_march_samples_per_cell=0.0)
    least = policy.skip_min_empty_fraction_with_gradient
    assert policy.skip_min_empty_fraction < 0.5 < least < 0.9
    rays = hard_rays(torch.float64, n=300)
    seen = []

    def spy(*args, **kwargs):
        packed = placement.place_intervals(*args, **kwargs)
        seen.append((kwargs["restores_gradients"], packed.interval_index is not None))
        return packed

    monkeypatch.setattr(march, "place_intervals", spy)
    for empty_fraction in (0.5, 0.9):
        density = torch.ones(32, 32, 32, dtype=torch.float64)
        density[:, :, :int(round(32 * empty_fraction))] = 0.0  # an empty slab of that width
        grid = tv.DenseGrid(density.requires_grad_(), BOUNDS)
        tracker = tv.MajorantGrid(grid)
        pooled_empty = 1.0 - float(tracker.pooled("occupancy", 0.01, 1e-3 * float(tracker.cell.min())).float().mean())
        assert (pooled_empty >= least) == (empty_fraction > least)
        t_near, t_far = ray_box_intersect(rays.origins, rays.directions, grid.bounds)
        args = (rays.origins, rays.directions, t_near, t_far - t_near, 0.01, True, 0.0, tracker)
        full = int(placement.place_intervals(grid, *args[:5], False, 0.0, tracker).offsets[-1])
        assert int(placement.place_intervals(grid, *args, policy=policy).offsets[-1]) < full
        kept = int(placement.place_intervals(grid, *args, policy=policy, restores_gradients=True).offsets[-1])
        assert (kept < full) == (pooled_empty >= least)
        seen.clear()
        out = tv.render(grid, rays, 0.01, background=1.0, policy=policy)
        assert seen == [(True, pooled_empty >= least)]
        with torch.no_grad():
            tv.render(grid, rays, 0.01, background=1.0, policy=dataclasses.replace(policy, fuse_without_grad=False))
        assert seen[1] == (False, True)
        # Either way the full march's gradient.
        ours = torch.autograd.grad(out.radiance.sum(), density)[0]
        full_march = tv.render(grid, rays, 0.01, background=1.0, skip_empty=False, stop_transmittance=0.0)
        torch.testing.assert_close(ours, torch.autograd.grad(full_march.radiance.sum(), density)[0],
                                   rtol=1e-10, atol=1e-12)
