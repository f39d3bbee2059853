"""Gradients where skipping acts (torchvol/march/skipped.py): equal to the full march's.

A skipped interval has value 0 but a derivative that is not 0, so these tests
would fail for any renderer that drops skipped intervals from the backward: they
compare against ``skip_empty=False, stop_transmittance=0`` (which marches every
step), on grids with exactly-zero values, all-zero grids, every quadrature
rule, both emission modes and with lights.
"""
import math

import pytest
import torch

import torchvol as tv

# (Small test marches skip: see ALWAYS_TRACK.)
from tracking_scenes import ALWAYS_TRACK, tracked_render

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
FULL_MARCH = dict(skip_empty=False, stop_transmittance=0.0)


def tracked_transmittance(*args, **kwargs):
    """``tv.transmittance`` under ``ALWAYS_TRACK``."""
    return tv.transmittance(*args, policy=ALWAYS_TRACK, **kwargs)


def blob_fields(n=16, zero=False, channels=2, seed=0, dense_color=False):
    """Density and emission that are exactly 0 outside one blob (or everywhere), float64 leaves."""
    g = torch.Generator().manual_seed(seed)
    density = torch.zeros(n, n, n, dtype=torch.float64)
    emission = torch.zeros(channels, n, n, n, dtype=torch.float64)
    if not zero:
        density[4:8, 5:9, 3:7] = torch.rand(4, 4, 4, generator=g, dtype=torch.float64) * 3 + 0.5
        emission[:, 4:8, 5:9, 3:7] = torch.rand(channels, 4, 4, 4, generator=g, dtype=torch.float64)
        emission[:, 10:12, 2:4, 9:12] = 0.7  # emission without density ("source" mode)
    if dense_color:
        emission = torch.rand(channels, n, n, n, generator=g, dtype=torch.float64)
    return density.requires_grad_(), emission.requires_grad_()


def camera_rays(n=150, seed=1):
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, -3.0],
                                                                                      dtype=torch.float64)
    directions = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) + 0.3 * torch.randn(n, 3, generator=g,
                                                                                         dtype=torch.float64)
    return tv.Rays(origins, directions)


def loss_of(out):
    """A loss that weighs every output differently per ray (radiance, transmittance, depth)."""
    n = out.transmittance.shape[0]
    w = torch.linspace(0.1, 1.0, n, dtype=out.transmittance.dtype)
    return (out.radiance * torch.arange(1, out.radiance.shape[-1] + 1)).sum(-1).mul(w).sum() \
        + (out.transmittance * w.flip(0)).sum() + 0.1 * (out.depth * w).sum()


def gradients(leaves, render, **options):
    return torch.autograd.grad(loss_of(render(**options)), leaves, allow_unused=True)


def assert_same_gradients(ours, full, rtol=1e-6):
    for a, b in zip(ours, full):
        if b is None:
            assert a is None or not bool(a.any())
            continue
        scale = float(b.abs().max())
        assert float((a - b).abs().max()) <= rtol * max(scale, 1e-300), (float((a - b).abs().max()), scale)


def test_zero_grid_fit_moves_from_zero():
    # The motivating case: a 24³ all-zero density fitted to views of an absorbing sphere on a
    # white background. With skipped intervals dropped from the backward its gradient was
    # exactly 0 and the loss never moved.
    n = 24
    axis = torch.linspace(-1, 1, n)
    z, y, x = torch.meshgrid(axis, axis, axis, indexing="ij")
    target_grid = tv.DenseGrid(((x ** 2 + y ** 2 + z ** 2) < 0.4).float() * 4.0, BOUNDS)
    K, poses = tv.orbit_cameras(n_views=8, resolution=16)
    rays = tv.rays_from_pinhole(K, poses, 16, 16)
    with torch.no_grad():
        target = tracked_render(target_grid, rays, 0.05, background=1.0).radiance
    density = torch.nn.Parameter(torch.zeros(n, n, n))
    optimizer = torch.optim.Adam([density], lr=0.2)
    losses = []
    for step in range(30):
        out = tracked_render(tv.DenseGrid(density, BOUNDS, validate=False), rays, 0.05, background=1.0)
        loss = ((out.radiance - target) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        if step == 0:
            assert float(density.grad.abs().max()) > 0
            full = tracked_render(tv.DenseGrid(density, BOUNDS, validate=False), rays, 0.05, background=1.0,
                             **FULL_MARCH)
            reference = torch.autograd.grad(((full.radiance - target) ** 2).mean(), density)[0]
            torch.testing.assert_close(density.grad, reference, rtol=1e-5, atol=1e-9)
        optimizer.step()
        with torch.no_grad():
            density.clamp_(min=0.0)
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.2 * losses[0]


@pytest.mark.parametrize("quadrature", ["midpoint", "trapezoid", "left", "simpson"])
@pytest.mark.parametrize("mode", ["source", "color"])
@pytest.mark.parametrize("zero", [False, True], ids=["blob", "all-zero"])
def test_gradients_equal_the_full_march(quadrature, mode, zero):
    density, emission = blob_fields(zero=zero, dense_color=(mode == "color"))
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, emission_mode=mode)
    rays = camera_rays()

    def render(**kw):
        return tracked_render(grid, rays, 0.05, background=[0.5, 0.2], quadrature=quadrature, **kw)

    assert tv.MajorantGrid(grid).occupied_fraction < 0.5  # so that skipping acts
    ours = gradients([density, emission], render)
    full = gradients([density, emission], render, **FULL_MARCH)
    assert float(full[0].abs().max()) > 0  # the test has something to compare
    assert_same_gradients(ours, full)


@pytest.mark.parametrize("shadow, quadrature", [("exact", "midpoint"), ("volume", "midpoint"), ("exact", "simpson")])
@pytest.mark.parametrize("mode", ["source", "color"])
def test_gradients_with_lights_equal_the_full_march(shadow, quadrature, mode):
    # Lights, phase and albedo all carry gradients; skipping and early termination act on camera
    # and shadow rays, on a grid that is mostly empty.
    density, emission = blob_fields(dense_color=(mode == "color"))
    albedo = torch.full((2, 16, 16, 16), 0.6, dtype=torch.float64, requires_grad=True)
    irradiance = torch.tensor([1.0, 0.5], dtype=torch.float64, requires_grad=True)
    intensity = torch.tensor(4.0, dtype=torch.float64, requires_grad=True)
    g = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, albedo=albedo, emission_mode=mode)
    rays = camera_rays(80)
    leaves = [density, emission, albedo, irradiance, intensity, g]

    def render(**kw):
        lights = [tv.DirectionalLight([0.3, 0.2, -1.0], irradiance), tv.PointLight([0.2, 0.1, 2.5], intensity)]
        return tracked_render(grid, rays, 0.05, lights=lights, phase=tv.HenyeyGreenstein(g), background=0.3,
                              shadow=shadow, light_volume_spacing=0.1, quadrature=quadrature, **kw)

    with torch.no_grad():  # values: skipping and early termination (defaults) change none
        for a, b in zip(render(), render(**FULL_MARCH)):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    ours = gradients(leaves, render)
    full = gradients(leaves, render, **FULL_MARCH)
    assert_same_gradients(ours, full)


def test_transmittance_gradients_equal_the_full_march():
    density, _ = blob_fields()
    grid = tv.DenseGrid(density, BOUNDS)
    rays = camera_rays()
    weights = torch.linspace(0.1, 1, 150, dtype=torch.float64)
    ours = torch.autograd.grad((tracked_transmittance(grid, rays, step_size=0.05) * weights).sum(), density)[0]
    full = torch.autograd.grad((tracked_transmittance(grid, rays, step_size=0.05, skip_empty=False,
                                                 stop_transmittance=0.0) * weights).sum(), density)[0]
    assert_same_gradients([ours], [full])


def test_gradients_of_reordered_rays_equal_the_full_march():
    # A 64³ float64 grid (2 MB) with shuffled rays: render marches them in a coherent order.
    n = 64
    density = torch.zeros(n, n, n, dtype=torch.float64)
    density[20:30, 25:40, 10:30] = 2.0
    density.requires_grad_()
    grid = tv.DenseGrid(density, BOUNDS)
    K, poses = tv.orbit_cameras(n_views=2, resolution=12)
    rays = tv.rays_from_pinhole(K.double(), poses.double(), 12, 12).reshape(-1)
    shuffled = torch.randperm(rays.shape[0], generator=torch.Generator().manual_seed(0))
    rays = tv.Rays(rays.origins[shuffled], rays.directions[shuffled])
    render = lambda **kw: tracked_render(grid, rays, 0.04, background=1.0, **kw)  # noqa: E731
    assert_same_gradients(gradients([density], render), gradients([density], render, **FULL_MARCH))


def test_early_termination_gradient_error_is_bounded():
    # Rays that stop behind a dark slab: the gradient error is bounded like the value error
    # (render's docstring): per ray and channel, the L1 norm over the grid of the error of
    # ∂L/∂σ is at most 2 ε ℓ (L_bg + ℓ max L_e), of ∂L/∂L_e at most ε ℓ, of ∂T/∂σ at most 2 ε ℓ.
    n = 16
    density = torch.zeros(n, n, n, dtype=torch.float64)
    density[6:9] = 30.0  # τ ≈ 11 over the slab: rays stop inside it at ε = 1e-4
    density[12:14, 4:12, 4:12] = 2.0  # matter behind the stop
    emission = torch.zeros(1, n, n, n, dtype=torch.float64)
    emission[0, 10:15] = 0.8
    density.requires_grad_(), emission.requires_grad_()
    grid = tv.DenseGrid(density, BOUNDS, emission=emission)
    rays = camera_rays(60)
    eps, background = 1e-4, 0.7
    t_near, t_far = tv.ops.ray_box_intersect(rays.origins, rays.directions, grid.bounds)
    path = (t_far - t_near).clamp_min(0)
    for what in ("radiance", "transmittance"):
        def render(**kw):
            return tracked_render(grid, rays, 0.05, background=background, **kw)

        def grads(**kw):
            out = render(**kw)
            value = out.radiance.sum() if what == "radiance" else out.transmittance.sum()
            return torch.autograd.grad(value, [density, emission])

        stopped = grads(stop_transmittance=eps)
        full = grads(**FULL_MARCH)
        assert float(render(stop_transmittance=eps).transmittance.detach().min()) < eps  # rays do stop
        error_density = float((stopped[0] - full[0]).abs().sum())
        error_emission = float((stopped[1] - full[1]).abs().sum())
        if what == "radiance":
            bound_density = float((2 * eps * path * (background + path * 0.8)).sum())
            assert 0 < error_density <= bound_density
            assert error_emission <= float((eps * path).sum())
        else:
            assert 0 < error_density <= float((2 * eps * path).sum())


def test_occupancy_grid_treats_its_empty_cells_as_empty():
    # The opt-in: cells an OccupancyGrid marks empty are empty (no value, no gradient) until
    # the training loop updates it; a MajorantGrid is rebuilt instead.
    density, _ = blob_fields()
    with torch.no_grad():
        density[12:14, 12:14, 12:14] = 0.004  # below the threshold: marked empty
    grid = tv.DenseGrid(density, BOUNDS)
    rays = camera_rays()
    occupancy = tv.OccupancyGrid(grid, threshold=0.01)
    assert not occupancy.skips_exactly
    out = tracked_render(grid, rays, 0.05, background=1.0, majorant=occupancy)
    masked = density.detach().clone()
    cells = occupancy.occupancy.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
    # The same render of a density zeroed where the occupancy is empty, with skipping off: the same
    # values; and no gradient reaches an empty cell's interior.
    masked[~cells] = 0.0
    reference = tracked_render(tv.DenseGrid(masked, BOUNDS), rays, 0.05, background=1.0, **FULL_MARCH)
    torch.testing.assert_close(out.radiance, reference.radiance, rtol=1e-12, atol=1e-12)
    grad = torch.autograd.grad(out.radiance.sum(), density)[0]
    # Kept intervals may reach into the coarse cells next to occupied ones, and their lookups one
    # fine cell further: the interior of the empty region is what lies beyond both.
    pool = torch.nn.functional.max_pool3d
    near = pool(occupancy.occupancy.double()[None, None], 3, 1, 1)[0, 0] > 0
    near = near.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
    interior = ~(pool(near.double()[None, None], 3, 1, 1)[0, 0] > 0)
    assert bool(interior.any()) and float(grad[interior].abs().max()) == 0.0
    # An update brings the sub-threshold cells back only when they cross the threshold.
    with torch.no_grad():
        density[12:14, 12:14, 12:14] = 0.5
    before = int(occupancy.occupancy.sum())
    assert occupancy.maybe_update(grid) is False and int(occupancy.occupancy.sum()) == before  # not yet
    occupancy.update(grid)
    assert int(occupancy.occupancy.sum()) > before


@pytest.mark.parametrize("change", ["grow", "shrink", "new tensor"])
def test_stale_majorant_grid_is_rebuilt(change):
    # A MajorantGrid reused after the density changed in place (an optimizer step) or was
    # replaced is rebuilt before use: values and gradients stay those of the full march.
    density, _ = blob_fields()
    grid = tv.DenseGrid(density, BOUNDS)
    rays = camera_rays()
    majorant = tv.MajorantGrid(grid)
    tracked_render(grid, rays, 0.05, majorant=majorant)
    assert majorant.is_current(grid)
    with torch.no_grad():
        if change == "grow":
            density[11:14, 2:6, 9:13] = 3.0  # matter where the grid said empty
        elif change == "shrink":
            density[4:8, 5:9, 3:7] *= 0.0  # the blob is gone: its cells are empty now
    if change == "new tensor":
        density = (density.detach() * 0 + 1.0).requires_grad_()  # everything occupied
        grid = tv.DenseGrid(density, BOUNDS)
    assert not majorant.is_current(grid)
    out = tracked_render(grid, rays, 0.05, majorant=majorant, background=1.0)
    assert majorant.is_current(grid)
    full = tracked_render(grid, rays, 0.05, background=1.0, **FULL_MARCH)
    torch.testing.assert_close(out.radiance, full.radiance, rtol=1e-12, atol=1e-12)
    assert_same_gradients(torch.autograd.grad(out.radiance.sum(), density),
                          torch.autograd.grad(full.radiance.sum(), density))


def test_no_gradient_no_extra_work():
    # Under no_grad (and for grids that need no gradient) the march records nothing for the backward.
    density, _ = blob_fields()
    grid = tv.DenseGrid(density.detach(), BOUNDS)
    assert tv.skipped.SkippedIntervals.fields_needing_grad(grid, "source") == (False, False)
    with torch.no_grad():
        grid = tv.DenseGrid(density, BOUNDS)
        assert tv.skipped.SkippedIntervals.fields_needing_grad(grid, "source") == (False, False)


def test_splat_is_the_adjoint_of_the_lookup():
    # <trilinear(V, p), W> = <V, splat(W, p)> for random V, W: the scatter the backward uses.
    g = torch.Generator().manual_seed(3)
    volume = torch.rand(5, 6, 7, 2, generator=g, dtype=torch.float64)
    points = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2 - 1
    weights = torch.rand(40, 2, generator=g, dtype=torch.float64)
    origin, scale = tv.core.grid.index_map(torch.tensor(BOUNDS, dtype=torch.float64), volume.shape[:3])
    lhs = (tv.ops.trilinear(volume, points, origin, scale) * weights).sum()
    rhs = (volume * tv.skipped.splat(weights, points, volume, origin, scale)).sum()
    assert math.isclose(float(lhs), float(rhs), rel_tol=1e-12)
