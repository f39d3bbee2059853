import numpy as np
import pytest
import torch
import torch.nn.functional as F

import torchvol as tv
from torchvol.ops.stack import stack_channels_torch

BOUNDS = [[-1.0, -0.5, 0.0], [1.0, 1.5, 3.0]]


def trilinear_reference(volume: np.ndarray, bounds, points: np.ndarray) -> np.ndarray:
    """Cell-centred trilinear with border clamp inside the box and 0 outside (docs/design.md §1), in numpy."""
    lo, hi = np.asarray(bounds[0]), np.asarray(bounds[1])
    D, H, W = volume.shape
    size = np.array([W, H, D])
    out = np.zeros(len(points))
    for n, p in enumerate(points):
        if np.any(p < lo) or np.any(p > hi):
            continue
        u = np.clip((p - lo) / (hi - lo) * size - 0.5, 0, size - 1)  # continuous index (x, y, z)
        i0 = np.minimum(np.floor(u).astype(int), size - 2).clip(0)
        f = u - i0
        value = 0.0
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    k, j, i = (min(i0[2] + dz, D - 1), min(i0[1] + dy, H - 1), min(i0[0] + dx, W - 1))
                    weight = (f[0] if dx else 1 - f[0]) * (f[1] if dy else 1 - f[1]) * (f[2] if dz else 1 - f[2])
                    value += weight * volume[k, j, i]
        out[n] = value
    return out


def test_cell_centres_hold_the_grid_values(dtype):
    density = torch.rand(3, 4, 5, dtype=dtype)
    grid = tv.DenseGrid(density, BOUNDS)
    lo, hi = torch.tensor(BOUNDS, dtype=dtype)
    k, j, i = torch.meshgrid(torch.arange(3), torch.arange(4), torch.arange(5), indexing="ij")
    index = torch.stack([i, j, k], dim=-1).to(dtype)  # x along the last axis
    centres = lo + (index + 0.5) / torch.tensor([5, 4, 3], dtype=dtype) * (hi - lo)
    torch.testing.assert_close(grid.lookup(centres).density, density)


def test_trilinear_border_clamp_and_zero_outside_match_reference():
    generator = torch.Generator().manual_seed(0)
    density = torch.rand(3, 4, 5, generator=generator, dtype=torch.float64)
    grid = tv.DenseGrid(density, BOUNDS)
    lo, hi = torch.tensor(BOUNDS, dtype=torch.float64)
    points = lo + (torch.rand(400, 3, generator=generator, dtype=torch.float64) * 1.4 - 0.2) * (hi - lo)
    # points on the faces and corners are inside (border value), just past them outside (0)
    corner = torch.stack([lo, hi, (lo + hi) / 2 * torch.tensor([1, 1, 0.0]) + torch.tensor([0, 0, 1.0]) * hi])
    outward = torch.tensor([[-1.0, -1, -1], [1, 1, 1], [0, 0, 1]], dtype=torch.float64) * 1e-9
    points = torch.cat([points, corner, corner + outward])
    expected = trilinear_reference(density.numpy(), BOUNDS, points.numpy())
    np.testing.assert_allclose(grid.lookup(points).density.numpy(), expected, rtol=1e-12, atol=1e-12)
    assert (expected[-3:] == 0).all() and (expected[-6:-3] > 0).all()


def test_emission_and_albedo_lookup_channels_last():
    density = torch.rand(2, 3, 4)
    emission = torch.rand(3, 2, 3, 4)
    albedo = torch.rand(3, 2, 3, 4)
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, albedo=albedo)
    points = torch.tensor([[0.0, 0.5, 1.5], [9.0, 0.0, 0.0]])
    fields = grid.lookup(points)
    assert fields.emission.shape == (2, 3) and fields.albedo.shape == (2, 3)
    for c in range(3):
        single = tv.DenseGrid(emission[c], BOUNDS).lookup(points).density
        torch.testing.assert_close(fields.emission[:, c], single)
        torch.testing.assert_close(fields.albedo[:, c], tv.DenseGrid(albedo[c], BOUNDS).lookup(points).density)
    assert (fields.emission[1] == 0).all() and (fields.albedo[1] == 0).all()
    scalar = tv.DenseGrid(density, BOUNDS, albedo=0.7).lookup(points).albedo
    torch.testing.assert_close(scalar, torch.tensor([[0.7], [0.0]]))


def test_parameters_registered_and_gradients_flow_through_given_tensors():
    raw = torch.nn.Parameter(torch.zeros(2, 2, 2))
    grid = tv.DenseGrid(raw, BOUNDS)
    assert dict(grid.named_parameters())["density"] is raw
    raw2 = torch.nn.Parameter(torch.zeros(2, 2, 2))
    grid = tv.DenseGrid(F.softplus(raw2), BOUNDS, validate=False)  # built in a training step
    assert list(grid.parameters()) == []
    grid.lookup(torch.zeros(1, 3) + 0.1).density.sum().backward()
    assert raw2.grad is not None and raw2.grad.abs().sum() > 0
    assert "density" in grid.state_dict()


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(density=torch.ones(2, 2)), ValueError, r"density must have shape \(D, H, W\), got \(2, 2\)"),
        (dict(density=torch.ones(2, 0, 2)), ValueError, r"density must have shape \(D, H, W\), got \(2, 0, 2\)"),
        (dict(density=torch.ones(2, 2, 2, dtype=torch.int32)), TypeError, "density must be a floating-point"),
        (dict(density=-torch.ones(2, 2, 2)), ValueError, r"density must be non-negative.*8 bad entries.*\(2, 2, 2\)"),
        (dict(density=torch.full((2, 2, 2), float("nan"))), ValueError, "density must be non-negative and not NaN"),
        (dict(density=torch.full((2, 2, 2), float("inf"))), ValueError, "density must be finite"),
        (dict(bounds=[[0.0, 0, 0]]), ValueError, r"bounds must have shape \(2, 3\), got \(1, 3\)"),
        (dict(bounds=[[0.0, 0, 1], [1, 1, 1]]), ValueError, "bounds must have min < max"),
        (dict(bounds="box"), TypeError, "bounds must be a tensor or a sequence"),
        (dict(emission=torch.ones(3, 2, 2)), ValueError, r"emission must have shape \(C, 2, 2, 2\).*got \(3, 2, 2\)"),
        (dict(emission=torch.ones(1, 2, 2, 2, dtype=torch.float64)), TypeError, "emission has dtype torch.float64"),
        (dict(albedo=torch.ones(2, 3, 3, 3)), ValueError, r"albedo must have shape.*got \(2, 3, 3, 3\)"),
        (dict(albedo=1.5), ValueError, r"albedo must lie in \[0, 1\]"),
        (dict(emission_mode="nerf"), ValueError, "emission_mode must be one of"),
    ],
)
def test_bad_grid_raises(kwargs, error, message):
    args = dict(density=torch.ones(2, 2, 2), bounds=[[0.0, 0, 0], [1, 1, 1]])
    args.update(kwargs)
    with pytest.raises(error, match=message):
        tv.DenseGrid(**args)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sampler_stacked_and_in_place_lookups_agree(dtype):
    """Few expected points: density and emission are read in place (no channels-last copy);
    many: from one stacked volume. Same values and gradients either way."""
    g = torch.Generator().manual_seed(1)
    density = torch.rand(6, 5, 7, generator=g, dtype=dtype)
    emission = torch.rand(3, 6, 5, 7, generator=g, dtype=dtype)
    bounds = torch.tensor([[-1.0, -0.5, 0.0], [1.0, 0.5, 2.0]], dtype=dtype)
    points = torch.rand(50, 3, generator=g, dtype=dtype) * (bounds[1] - bounds[0]) + bounds[0]
    results = []
    for expected in (1, None, 10**9):
        d, e = density.clone().requires_grad_(), emission.clone().requires_grad_()
        grid = tv.DenseGrid(d, bounds, emission=e)
        sigma, emitted = grid.sampler(expected_points=expected)(points)
        (sigma.sum() + (emitted * torch.arange(1.0, 4.0, dtype=dtype)).sum()).backward()
        results.append((sigma, emitted, d.grad, e.grad))
    for other in results[1:]:
        for a, b in zip(results[0], other):
            torch.testing.assert_close(a, b, rtol=1e-6 if dtype == torch.float32 else 1e-12, atol=1e-7)
    assert results[0][3].shape == emission.shape


def test_render_works_with_subclasses_overriding_sampler():
    """A DenseGrid subclass's own prepared lookups (the Medium protocol's sampler) are what render uses."""

    class Counting(tv.DenseGrid):
        def sampler(self, emission=True, expected_points=None):
            inner = super().sampler(emission, expected_points)
            self.calls = getattr(self, "calls", 0) + 1
            return inner

    density = torch.rand(4, 4, 4, dtype=torch.float64)
    emission = torch.rand(2, 4, 4, 4, dtype=torch.float64)
    rays = tv.Rays(torch.tensor([[0.0, 0.0, -3.0]], dtype=torch.float64), torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    bounds = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    grid = Counting(density, bounds, emission=emission)
    out = tv.render(grid, rays, 0.1)
    plain = tv.render(tv.DenseGrid(density, bounds, emission=emission), rays, 0.1)
    assert grid.calls == 1 and torch.allclose(out.radiance, plain.radiance)


# --------------------------------------------------------------------------- save / load


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_save_load_round_trip(tmp_path, dtype):
    g = torch.Generator().manual_seed(0)
    grid = tv.DenseGrid(torch.rand(3, 4, 5, generator=g, dtype=dtype), [[-1.0, -2, -3], [1, 2, 3]],
                        emission=torch.rand(2, 3, 4, 5, generator=g, dtype=dtype),
                        albedo=torch.rand(2, 3, 4, 5, generator=g, dtype=dtype) * 0.9, emission_mode="color")
    path = tmp_path / "grid.npz"
    grid.save(path)
    again = tv.DenseGrid.load(path)
    for name in ("density", "bounds", "emission", "albedo"):
        a, b = getattr(again, name), getattr(grid, name)
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert again.emission_mode == "color"
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind
    trainable = tv.DenseGrid.load(path, requires_grad=True)
    assert {name for name, _ in trainable.named_parameters()} == {"density", "emission", "albedo"}
    minimal = tv.DenseGrid(torch.ones(2, 2, 2), [[0.0, 0, 0], [1, 1, 1]], albedo=0.5)
    minimal.save(tmp_path / "minimal.npz")
    loaded = tv.DenseGrid.load(tmp_path / "minimal.npz")
    assert loaded.emission is None and float(loaded.albedo) == 0.5


def test_load_refuses_other_files(tmp_path):
    np.savez(tmp_path / "other.npz", density=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match=r"other.npz is not a torchvol grid: it has no 'format' array"):
        tv.DenseGrid.load(tmp_path / "other.npz")


# --------------------------------------------------------------------------- prepared fields


def test_prepared_fields_are_reused_only_where_safe():
    from torchvol.core.grid import stack_channels_last

    density, emission = torch.rand(6, 6, 6, dtype=torch.float64), torch.rand(2, 6, 6, 6, dtype=torch.float64)
    assert stack_channels_last(density, emission) is not stack_channels_last(density, emission)  # no context
    with tv.reuse_prepared_fields():
        first = stack_channels_last(density, emission)
        with tv.reuse_prepared_fields():  # nested: the same cache
            assert stack_channels_last(density, emission) is first
        density.mul_(2.0)  # in place: the copy is stale and made anew
        again = stack_channels_last(density, emission)
        assert again is not first and torch.equal(again[..., 0], density)
        leaf = density.clone().requires_grad_()
        graph = stack_channels_last(leaf, emission)  # a gradient flows through it: never cached
        assert graph.requires_grad and stack_channels_last(leaf, emission) is not graph
    assert stack_channels_last(density, emission) is not again  # freed on leaving


def test_renders_within_reuse_prepared_fields_are_unchanged():
    grid = tv.DenseGrid(torch.rand(16, 16, 16, dtype=torch.float64), [[-1.0, -1, -1], [1, 1, 1]],
                        emission=torch.rand(3, 16, 16, 16, dtype=torch.float64))
    rays = tv.Rays(torch.tensor([[0.1, 0.2, -3.0], [0.3, -0.2, -3.0]], dtype=torch.float64),
                   torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]], dtype=torch.float64))
    plain = tv.render(grid, rays, 0.05, background=0.5)
    with tv.reuse_prepared_fields():
        for _ in range(2):
            for a, b in zip(tv.render(grid, rays, 0.05, background=0.5), plain):
                assert torch.equal(a, b)


def _scratch_in_another_thread(density, emission):
    """What stacked_scratch yields to another thread (entered there, never left: a fresh copy
    where this thread holds the buffer)."""
    import threading

    from torchvol.core.grid import stacked_scratch

    got = []
    worker = threading.Thread(target=lambda d, e: got.append(stacked_scratch(d, e).__enter__()), args=(density, emission))
    worker.start()
    worker.join()
    return got[0]


def test_stacked_scratch_is_refilled_and_freed_with_the_density():
    import gc

    from torchvol.core import grid as grid_module
    from torchvol.core.grid import stacked_scratch

    density, emission = torch.rand(6, 7, 8), torch.rand(3, 6, 7, 8)
    with stacked_scratch(density, emission) as first:
        assert torch.equal(first, stack_channels_torch(density, emission))
        # Another thread's march while this one holds the buffer: a copy of its own.
        other = _scratch_in_another_thread(density, emission)
        assert other is not first and torch.equal(other, first)
    # Writes no version counter sees (.data) are there on the next entry: refilled every time.
    density.data[2, 3, 4] = 7.0
    emission.data[1, 0, 0, 0] = -1.0
    with stacked_scratch(density, emission) as again:
        assert again.data_ptr() == first.data_ptr()  # the same memory, no fresh pages
        assert torch.equal(again, stack_channels_torch(density, emission))
    key = id(density)
    assert key in grid_module._SCRATCH
    del density, first, again
    gc.collect()
    assert key not in grid_module._SCRATCH
    leaf = torch.rand(6, 7, 8, requires_grad=True)
    with stacked_scratch(leaf, emission) as graph:  # a gradient flows: never a kept buffer
        assert graph.requires_grad and id(leaf) not in grid_module._SCRATCH


def test_prepared_copies_go_into_the_kept_buffer_while_the_context_holds_it():
    from torchvol.core.grid import stack_channels_last, stacked_scratch

    density, emission = torch.rand(6, 7, 8), torch.rand(3, 6, 7, 8)
    with stacked_scratch(density, emission) as kept:
        pass
    with tv.reuse_prepared_fields():
        first = stack_channels_last(density, emission)
        assert first.data_ptr() == kept.data_ptr()  # the kept buffer: no fresh pages
        assert torch.equal(first, stack_channels_torch(density, emission))
        # Held by the context: another thread's march gets its own copy and leaves it as it is.
        assert _scratch_in_another_thread(density, emission).data_ptr() != kept.data_ptr()
        with stacked_scratch(density, emission) as inner:  # (within the context: the context's copy)
            assert inner is first
        density.mul_(2.0)  # in place: a fresh copy, the held one untouched
        again = stack_channels_last(density, emission)
        assert again.data_ptr() != kept.data_ptr() and torch.equal(again, stack_channels_torch(density, emission))
        assert torch.equal(first[..., 0], density / 2.0)
    with stacked_scratch(density, emission) as after:  # released on leaving, refilled
        assert after.data_ptr() == kept.data_ptr() and torch.equal(after, stack_channels_torch(density, emission))


def test_fused_renders_see_writes_between_renders():
    # The fused march's stacked buffer is reused from render to render: a change of the fields in
    # between (here one no version counter sees) must show in the next render.
    grid = tv.DenseGrid(torch.rand(16, 16, 16), [[-1.0, -1, -1], [1, 1, 1]], emission=torch.rand(3, 16, 16, 16))
    rays = tv.Rays(torch.tensor([[0.1, 0.2, -3.0], [0.3, -0.2, -3.0]]), torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]))
    policy = tv.PlacementPolicy(fuse_min_lookups_per_voxel=0.0)
    with torch.no_grad():
        before = tv.render(grid, rays, 0.05, background=0.5, policy=policy).radiance
        grid.emission.data.mul_(2.0)
        grid.density.data.mul_(0.5)
        after = tv.render(grid, rays, 0.05, background=0.5, policy=policy).radiance
        fresh = tv.render(tv.DenseGrid(grid.density.clone(), grid.bounds, emission=grid.emission.clone()), rays, 0.05,
                          background=0.5, policy=policy).radiance
    assert not torch.equal(before, after) and torch.equal(after, fresh)
