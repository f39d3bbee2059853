"""``torchvol.ops.march``: the fused march without gradient against its twin, the unfused march
(``PlacementPolicy(fuse_without_grad=False)``), bit for bit; when render takes it; its schema."""
import dataclasses
import math

import pytest
import torch

import torchvol as tv
import torchvol.march.integrate
from torchvol.march.functional import clip_rays
from torchvol.core.grid import index_map
from torchvol.march.placement import choose_walk
from torchvol.ops.rules import RULES

from tracking_scenes import ALWAYS_TRACK, BOUNDS, dense_grid, hard_rays, sparse_grid

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")

#: The placement machinery runs even on these small scenes (ALWAYS_TRACK), fused however few their
#: lookups; the twin marches unfused.
FUSED = dataclasses.replace(ALWAYS_TRACK, fuse_min_lookups_per_voxel=0.0)
UNFUSED = dataclasses.replace(ALWAYS_TRACK, fuse_without_grad=False)


@pytest.fixture
def fused_calls(monkeypatch):
    """A list that gets one entry per call of the fused op from integrate_rays."""
    calls = []
    op = torchvol.march.integrate.march_rays

    def counted(*args, **kwargs):
        calls.append(args[0].shape[0])
        return op(*args, **kwargs)

    monkeypatch.setattr(torchvol.march.integrate, "march_rays", counted)
    return calls


def grid_with_mode(grid, mode):
    density, emission = grid.voxel_fields()
    return tv.DenseGrid(density, BOUNDS, emission=emission, emission_mode=mode)


def assert_same_outputs(fused, unfused):
    for name in ("radiance", "transmittance", "optical_depth", "depth"):
        a, b = getattr(fused, name), getattr(unfused, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert torch.equal(a, b), f"{name}: max abs difference {float((a - b).abs().max())}"


@needs_extension
@pytest.mark.parametrize("scene", ["dense", "sparse"])
@pytest.mark.parametrize("mode", ["source", "color"])
@pytest.mark.parametrize("rule", tv.QUADRATURES)
@pytest.mark.parametrize("stop", [0.0, 1e-2])
def test_render_fused_is_bitwise_the_unfused_march(dtype, scene, mode, rule, stop, fused_calls):
    """Every output bit for bit: the same kept intervals (skipping, early termination), nodes,
    lookups, rule means and float64 compositing; rays that miss included (hard_rays has them)."""
    grid = grid_with_mode(dense_grid(dtype) if scene == "dense" else sparse_grid(dtype, emission=True), mode)
    rays = hard_rays(dtype)
    kw = dict(quadrature=rule, stop_transmittance=stop, background=0.5)
    with torch.no_grad():
        fused = tv.render(grid, rays, 0.03, policy=FUSED, **kw)
        assert len(fused_calls) == 1
        unfused = tv.render(grid, rays, 0.03, policy=UNFUSED, **kw)
    assert len(fused_calls) == 1
    assert_same_outputs(fused, unfused)
    assert bool((fused.transmittance < 1).any()) and bool((fused.transmittance == 1).any())  # hits and misses


@needs_extension
def test_scenes_take_every_walk(dtype):
    """The scenes above exercise the three walks of placement: the full march, the early-stop
    walk (dense, with a stop: every cell occupied) and skipping with groups and a stop (sparse)."""
    rays = hard_rays(dtype)

    def walk(grid, stop):
        t_near, length = clip_rays(rays.origins, rays.directions, grid.bounds)
        return choose_walk(grid, rays.origins, rays.directions, t_near, length, 0.03, True, stop, None, ALWAYS_TRACK)

    full = walk(dense_grid(dtype), 0.0)
    assert full.prefixes and full.occupancy.numel() == 1 and math.isinf(full.stop_optical_depth)
    stop_search = walk(dense_grid(dtype), 1e-2)
    assert stop_search.prefixes and bool(stop_search.occupancy.all()) and stop_search.stop_optical_depth < math.inf
    skipping = walk(sparse_grid(dtype, emission=True), 1e-2)
    assert not skipping.prefixes and not bool(skipping.occupancy.all()) and skipping.group_occupancy is not None


@needs_extension
def test_transmittance_and_empty_batch_fused(dtype, fused_calls):
    grid = sparse_grid(dtype)
    rays = hard_rays(dtype)
    with torch.no_grad():
        fused = tv.transmittance(grid, rays, step_size=0.02, policy=FUSED, stop_transmittance=1e-3)
        unfused = tv.transmittance(grid, rays, step_size=0.02, policy=UNFUSED, stop_transmittance=1e-3)
        assert torch.equal(fused, unfused)
        empty = tv.Rays(rays.origins[:0], rays.directions[:0])
        out = tv.render(grid_with_mode(dense_grid(dtype), "source"), empty, 0.03, policy=FUSED)
    assert len(fused_calls) == 2
    assert out.radiance.shape == (0, 2) and out.depth.shape == (0,)


@needs_extension
@pytest.mark.parametrize("light", ["directional", "point"])
def test_shadow_rays_are_fused(dtype, light, fused_calls):
    """A scattering render: the camera march has in-scattering (unfused), its shadow rays (optical
    depth only, with t_max towards a point light) are fused, and nothing changes."""
    base = sparse_grid(dtype, emission=True)
    density, emission = base.voxel_fields()
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, albedo=torch.tensor([0.8], dtype=dtype))
    lights = [tv.DirectionalLight(torch.tensor([0.3, -0.4, 1.0], dtype=dtype), torch.tensor(2.0, dtype=dtype))
              if light == "directional" else
              tv.PointLight(torch.tensor([0.2, 1.6, -0.3], dtype=dtype), torch.tensor(5.0, dtype=dtype))]
    rays = hard_rays(dtype, n=300)
    kw = dict(lights=lights, phase=tv.HenyeyGreenstein(0.3), shadow="exact", stop_transmittance=1e-3)
    with torch.no_grad():
        fused = tv.render(grid, rays, 0.05, policy=FUSED, **kw)
        n_fused = len(fused_calls)
        unfused = tv.render(grid, rays, 0.05, policy=UNFUSED, **kw)
    assert n_fused >= 1 and len(fused_calls) == n_fused
    assert_same_outputs(fused, unfused)


@needs_extension
def test_gradients_take_the_unfused_march(fused_calls, monkeypatch):
    """With a gradient to build the unfused march runs, and its gradients are those of the pure-torch
    twins (an implementation of their own: no C++ op at all); without one, the same leaf requiring
    grad is marched fused."""
    grid = dense_grid(torch.float64)
    density, emission = (t.clone().requires_grad_() for t in grid.voxel_fields())
    rays = hard_rays(torch.float64, n=200)
    out = tv.render(tv.DenseGrid(density, BOUNDS, emission=emission), rays, 0.05, policy=FUSED)
    out.radiance.sum().backward()
    assert not fused_calls
    grads = density.grad.clone(), emission.grad.clone()
    density.grad = emission.grad = None
    with monkeypatch.context() as patch:
        patch.setattr(tv.ops._ext, "_LOADED", False)  # every op's torch twin
        tv.render(tv.DenseGrid(density, BOUNDS, emission=emission), rays, 0.05, policy=FUSED).radiance.sum().backward()
    assert grads[0].abs().sum() > 0 and grads[1].abs().sum() > 0
    torch.testing.assert_close(grads[0], density.grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(grads[1], emission.grad, rtol=1e-10, atol=1e-12)
    origins = rays.origins.clone().requires_grad_()
    tv.render(grid, tv.Rays(origins, rays.directions), 0.05, policy=FUSED).radiance.sum().backward()
    assert not fused_calls and origins.grad is not None
    with torch.no_grad():
        tv.render(tv.DenseGrid(density, BOUNDS, emission=emission), rays, 0.05, policy=FUSED)
    assert len(fused_calls) == 1



@needs_extension
def test_few_lookups_march_unfused_in_place(fused_calls):
    """A render of fewer lookups per voxel than PlacementPolicy.fuse_min_lookups_per_voxel marches
    unfused (no stacked copy of the fields), with the fused march's bits; within
    reuse_prepared_fields (a shared copy), and without emission (no copy), it fuses."""
    grid = dense_grid(torch.float32)
    rays = hard_rays(torch.float32, n=20)
    few = dataclasses.replace(ALWAYS_TRACK, fuse_min_lookups_per_voxel=1e6)
    with torch.no_grad():
        forced = tv.render(grid, rays, 0.05, policy=FUSED)
        assert len(fused_calls) == 1
        unfused = tv.render(grid, rays, 0.05, policy=few)
        assert len(fused_calls) == 1
        assert_same_outputs(forced, unfused)
        with tv.reuse_prepared_fields():
            tv.render(grid, rays, 0.05, policy=few)
        assert len(fused_calls) == 2
        tv.transmittance(grid, rays, step_size=0.05, policy=few)
        assert len(fused_calls) == 3
        # The default policy: 2 rays look up far fewer points than 3 % of the grid's 24³ voxels.
        tv.render(grid, hard_rays(torch.float32, n=2), 0.05)
        assert len(fused_calls) == 3
        tv.render(grid, rays, 0.05)  # ... 20 rays, about 800 lookups, more
        assert len(fused_calls) == 4

@needs_extension
def test_the_lookups_that_decide_count_only_the_kept_coarse_cells(fused_calls):
    """Skipping keeps a small share of a sparse grid's intervals: the lookups measured against
    fuse_min_lookups_per_voxel are the full march's times the share of coarse cells the walk keeps."""
    grid = sparse_grid(torch.float32, emission=True)
    rays = hard_rays(torch.float32)  # (enough samples for a majorant grid: small_march_samples_per_cell)
    t_near, length = clip_rays(rays.origins, rays.directions, grid.bounds)
    walk = choose_walk(grid, rays.origins, rays.directions, t_near, length, 0.03, True, 0.0, None, tv.PlacementPolicy())
    share = float(walk.occupancy.float().mean())
    assert walk.occupied_fraction == pytest.approx(share, rel=1e-12)  # (kept with the majorant grid)
    assert 0 < share < 0.5
    full = float(torch.ceil(length.clamp_min(0) / 0.03).sum()) / grid.density.numel()
    with torch.no_grad():
        for threshold, fuses in ((full * share ** 0.5, False), (full * share * 0.5, True)):
            before = len(fused_calls)
            policy = tv.PlacementPolicy(fuse_min_lookups_per_voxel=threshold)
            tv.render(grid, rays, 0.03, stop_transmittance=0.0, policy=policy)
            assert (len(fused_calls) > before) == fuses


def op_args(dtype, rule="simpson", optical_depth_only=False):
    grid = sparse_grid(dtype, emission=True)
    rays = hard_rays(dtype, n=100)
    t_near, length = clip_rays(rays.origins, rays.directions, grid.bounds)
    walk = choose_walk(grid, rays.origins, rays.directions, t_near, length, 0.03, True, 1e-2, None, ALWAYS_TRACK)
    density, emission = grid.voxel_fields()
    volume = torch.cat([density[..., None], emission.permute(1, 2, 3, 0)], dim=-1)
    return (rays.origins, rays.directions, t_near, length, walk.occupancy, walk.minorant, walk.grid_lo,
            walk.inv_cell, 0.03, walk.margin, walk.stop_optical_depth, walk.lookup_every, walk.group_occupancy,
            volume, *index_map(grid.bounds, density.shape), list(RULES[rule].nodes), list(RULES[rule].weights),
            True, False, optical_depth_only)


@needs_extension
@pytest.mark.parametrize("optical_depth_only", [False, True])
def test_opcheck(optical_depth_only):
    args = op_args(torch.float64, optical_depth_only=optical_depth_only)
    torch.library.opcheck(torch.ops.torchvol.march_rays.default, args,
                          test_utils=("test_schema", "test_faketensor", "test_aot_dispatch_dynamic"))
    emitted, optical_depth, depth = torch.ops.torchvol.march_rays(*args)
    n_rays = args[0].shape[0]
    assert emitted.shape == (n_rays, 0 if optical_depth_only else 2) and optical_depth.shape == (n_rays,)
    assert depth.shape == ((0,) if optical_depth_only else (n_rays,))


@needs_extension
def test_bad_inputs_name_the_argument():
    args = list(op_args(torch.float32))
    args[13] = args[13][..., 0]  # a (D, H, W) volume
    with pytest.raises(RuntimeError, match=r"march_rays: volume must have shape \(D, H, W, 1 \+ C\)"):
        torch.ops.torchvol.march_rays(*args)
    args = list(op_args(torch.float32))
    args[13] = args[13].double()
    with pytest.raises(RuntimeError, match="march_rays: the volume, its origin and scale must have dtype"):
        torch.ops.torchvol.march_rays(*args)


@needs_extension
def test_rays_of_too_many_intervals_are_refused():
    # Interval indices are 32-bit inside the op: a batch with a ray of 2^31 or more intervals is
    # refused, naming the ray, before any ray is walked.
    args = list(op_args(torch.float32))
    args[3] = args[3].clone()
    args[3][args[3].argmax()] = 30.0
    args[8] = 1e-8
    with pytest.raises(RuntimeError, match=r"march_rays: ray \d+ has more than 2\^31 - 1 intervals"):
        torch.ops.torchvol.march_rays(*args)
