import math

import numpy as np
import pytest
import torch

import torchvol as tv
import torchvol.march.scattering as scattering

from conftest import random_rays

SLAB = [[-60.0, -60.0, 0.0], [60.0, 60.0, 0.5]]
BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def homogeneous(sigma, bounds, albedo, dtype=torch.float64, emission=None):
    e = None if emission is None else torch.full((1, 4, 4, 4), emission, dtype=dtype)
    return tv.DenseGrid(torch.full((4, 4, 4), sigma, dtype=dtype), bounds, albedo=albedo, emission=e)


def smooth_grid(dtype=torch.float64, n=16, albedo=0.7):
    z, y, x = torch.meshgrid(*(torch.linspace(-1, 1, n, dtype=torch.float64),) * 3, indexing="ij")
    density = 1.5 + torch.sin(2 * x + 1) * torch.cos(1.5 * y) + 2 * torch.exp(-4 * (x**2 + (y - 0.2) ** 2 + z**2))
    return tv.DenseGrid(density.to(dtype), BOX, albedo=albedo)


# --------------------------------------------------------------------------- phase functions


def sphere_integral(phase, power=0):
    """∫ p(μ) μ^power dω over the sphere, with nodes packed towards μ = ±1 (peaked lobes)."""
    towards_ends = np.logspace(-11, math.log10(2.0), 40000)
    mu = np.unique(np.concatenate([np.linspace(-1, 1, 200001), 1 - towards_ends, -1 + towards_ends]).clip(-1, 1))
    p = phase(torch.from_numpy(mu)).numpy()
    return 2 * math.pi * np.trapezoid(p * mu**power, mu)


@pytest.mark.parametrize("phase, mean_cosine", [
    (tv.Isotropic(), 0.0), (tv.Rayleigh(), 0.0), (tv.HenyeyGreenstein(0.0), 0.0), (tv.HenyeyGreenstein(0.6), 0.6),
    (tv.HenyeyGreenstein(-0.8), -0.8), (tv.HenyeyGreenstein(0.999), 0.999), (tv.HenyeyGreenstein(-0.999), -0.999),
])
def test_phase_functions_are_normalised_with_mean_cosine_g(phase, mean_cosine):
    assert sphere_integral(phase) == pytest.approx(1.0, abs=2e-5)
    assert sphere_integral(phase, power=1) == pytest.approx(mean_cosine, abs=2e-5)


def test_hg_forward_means_positive_g():
    hg = tv.HenyeyGreenstein(0.7)
    assert hg(torch.tensor(1.0)) > hg(torch.tensor(-1.0))


# --------------------------------------------------------------------------- closed forms


def hanrahan_krueger(sigma, albedo, thickness, irradiance, p, mu_i, mu_r):
    """Single scattering reflected by a homogeneous slab lit through its top face (Hanrahan & Krueger 1993)."""
    return albedo * p * irradiance * mu_i / (mu_i + mu_r) * (1 - math.exp(-sigma * thickness * (1 / mu_i + 1 / mu_r)))


@pytest.mark.parametrize("theta_i, theta_r, g", [(0.0, 0.0, 0.0), (0.3, 0.5, 0.4), (1.0, 0.2, -0.6), (0.6, 1.2, 0.9)])
def test_slab_lit_through_its_top_face(theta_i, theta_r, g):
    sigma, albedo, irradiance = 2.0, 0.8, 3.0
    grid = homogeneous(sigma, SLAB, albedo)
    light = tv.DirectionalLight([math.sin(theta_i), 0.0, -math.cos(theta_i)], irradiance)
    view = torch.tensor([[math.sin(theta_r) * math.cos(0.7), math.sin(theta_r) * math.sin(0.7), -math.cos(theta_r)]], dtype=torch.float64)
    rays = tv.Rays(torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64) - 2 * view, view)
    phase = tv.HenyeyGreenstein(g)
    p = float(phase(-(light.direction * view[0]).sum()))
    expected = hanrahan_krueger(sigma, albedo, 0.5, irradiance, p, math.cos(theta_i), math.cos(theta_r))
    errors = []
    for step in (0.04, 0.01):
        out = tv.render(grid, rays, step, lights=[light], phase=phase, shadow="exact")
        errors.append(abs(float(out.radiance[0, 0]) - expected))
    assert errors[1] < 1e-3 * expected
    assert math.log(errors[0] / errors[1], 4) == pytest.approx(2.0, abs=0.1)  # measured order


def test_box_lit_straight_down_is_exact_along_horizontal_rays(dtype):
    sigma, albedo, irradiance = 1.5, 0.6, 2.0
    grid = homogeneous(sigma, BOX, albedo, dtype)
    light = tv.DirectionalLight([0.0, 0.0, -1.0], irradiance)
    heights = torch.tensor([-0.7, 0.0, 0.45, 0.9], dtype=dtype)
    origins = torch.stack([torch.full_like(heights, -3.0), torch.full_like(heights, 0.2), heights], dim=-1)
    rays = tv.Rays(origins, torch.tensor([[1.0, 0.0, 0.0]], dtype=dtype).expand(4, 3))
    p = 1 / (4 * math.pi)  # cos θ = 0
    expected = albedo * p * irradiance * torch.exp(-sigma * (1 - heights.double())) * (1 - math.exp(-2 * sigma))
    for step in (0.7, 0.05):  # exact at any step: the source is constant along these rays
        out = tv.render(grid, rays, step, lights=[light], shadow="exact", stop_transmittance=0)
        torch.testing.assert_close(out.radiance[:, 0].double(), expected, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=0)


def airlight_isotropic(sigma, albedo, intensity, camera, direction, light, length):
    """Sun et al. 2005: single scattering of an isotropic point light in a homogeneous medium.

    L = A0 [F(A1, π/4 + ξ1/2) - F(A1, γ/2)], A0 = ρσI e^{-σD cos γ} / (2π D sin γ),
    A1 = σ D sin γ, F(u, v) = ∫_0^v exp(-u tan ξ) dξ (by Gauss–Legendre here).
    """
    to_light = np.asarray(light) - np.asarray(camera)
    D = np.linalg.norm(to_light)
    gamma = math.acos(np.dot(to_light, direction) / D)
    A0 = albedo * sigma * intensity * math.exp(-sigma * D * math.cos(gamma)) / (2 * math.pi * D * math.sin(gamma))
    A1 = sigma * D * math.sin(gamma)
    xi1 = math.atan((length - D * math.cos(gamma)) / (D * math.sin(gamma)))
    nodes, weights = np.polynomial.legendre.leggauss(200)

    def F(u, v):
        xi = 0.5 * v * (nodes + 1)
        return 0.5 * v * np.sum(weights * np.exp(-u * np.tan(xi)))

    return A0 * (F(A1, math.pi / 4 + xi1 / 2) - F(A1, gamma / 2))


def airlight_direct(sigma, albedo, intensity, camera, direction, light, length, phase):
    """The same integral taken directly along the ray (composite Gauss–Legendre, float64)."""
    nodes, weights = np.polynomial.legendre.leggauss(64)
    edges = np.linspace(0, length, 401)
    total = 0.0
    for a, b in zip(edges[:-1], edges[1:]):
        s = a + (b - a) * 0.5 * (nodes + 1)
        x = np.asarray(camera) + s[:, None] * np.asarray(direction)
        offset = x - np.asarray(light)
        r = np.linalg.norm(offset, axis=1)
        cos = -(offset / r[:, None]) @ np.asarray(direction)
        p = phase(torch.from_numpy(cos)).numpy()
        total += 0.5 * (b - a) * np.sum(weights * np.exp(-sigma * s) * albedo * sigma * p * intensity / r**2 * np.exp(-sigma * r))
    return total


@pytest.mark.parametrize("g", [0.0, 0.5, -0.3])
def test_point_light_in_a_homogeneous_medium(g):
    sigma, albedo, intensity = 0.8, 0.9, 5.0
    grid = homogeneous(sigma, [[-10.0, -10, -10], [10, 10, 10]], albedo)
    light_position = (0.3, 1.2, 0.4)
    camera = np.array([-2.0, 0.0, 0.0])
    direction = np.array([1.0, 0.1, 0.05]) / np.linalg.norm([1.0, 0.1, 0.05])
    length = 10.0  # the camera is inside the medium: the ray leaves the box after ~12; end the test ray earlier
    phase = tv.HenyeyGreenstein(g)
    expected = airlight_direct(sigma, albedo, intensity, camera, direction, light_position, 100.0, phase)
    if g == 0.0:
        sun = airlight_isotropic(sigma, albedo, intensity, camera, direction, light_position, 100.0)
        assert sun == pytest.approx(expected, rel=1e-9)  # two independent references agree
    rays = tv.Rays(torch.from_numpy(camera)[None], torch.from_numpy(direction)[None])
    light = tv.PointLight(light_position, intensity)
    errors = []
    for step in (0.02, 0.005):
        out = tv.render(grid, rays, step, lights=[light], phase=phase, shadow="exact", stop_transmittance=0)
        errors.append(abs(float(out.radiance[0, 0]) - expected) / expected)
    assert errors[1] < 1e-4
    assert math.log(errors[0] / errors[1], 4) == pytest.approx(2.0, abs=0.25)


# --------------------------------------------------------------------------- the scene decides the work


def test_no_lights_or_zero_albedo_cost_nothing(monkeypatch):
    calls = []
    original = scattering.InScattering.__init__

    def counting(self, *args, **kwargs):
        calls.append(1)
        original(self, *args, **kwargs)

    monkeypatch.setattr(scattering.InScattering, "__init__", counting)
    generator = torch.Generator().manual_seed(0)
    origins, directions = random_rays(200, generator, spread=2.0)
    rays = tv.Rays(origins, directions)
    light = tv.DirectionalLight([0.0, 0.0, -1.0], 1.0)
    plain = tv.render(smooth_grid(albedo=None), rays, 0.05, background=0.4)
    dark = tv.render(smooth_grid(albedo=0.0), rays, 0.05, lights=[light], background=0.4)
    unlit = tv.render(smooth_grid(albedo=0.7), rays, 0.05, background=0.4)
    assert calls == []
    for a, b in ((plain, dark), (plain, unlit)):
        torch.testing.assert_close(a.radiance, b.radiance, rtol=0, atol=0)
    tv.render(smooth_grid(albedo=0.7), rays, 0.05, lights=[light])
    assert calls == [1]


def test_emission_and_scattering_add():
    grid_both = homogeneous(1.0, BOX, 0.5, emission=0.3)
    grid_emit = homogeneous(1.0, BOX, 0.0, emission=0.3)
    grid_scatter = homogeneous(1.0, BOX, 0.5)
    generator = torch.Generator().manual_seed(1)
    origins, directions = random_rays(100, generator, spread=2.0)
    rays = tv.Rays(origins, directions)
    light = [tv.PointLight([0.2, 0.1, 2.0], 3.0)]
    both = tv.render(grid_both, rays, 0.05, lights=light, shadow="exact")
    parts = tv.render(grid_emit, rays, 0.05, lights=light).radiance + tv.render(grid_scatter, rays, 0.05, lights=light, shadow="exact").radiance
    torch.testing.assert_close(both.radiance, parts, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------- light transmittance volume


def assert_light_volume_error_falls_with_spacing(light, seed):
    """Light volumes at spacings 0.2, 0.1, 0.05 against exact shadows: falling at about
    second order, below 1e-3 of the peak radiance at the finest."""
    grid = smooth_grid()
    rays = tv.Rays(*random_rays(400, torch.Generator().manual_seed(seed), spread=2.0))
    exact = tv.render(grid, rays, 0.02, lights=[light], shadow="exact").radiance
    scale = float(exact.abs().max())
    errors = []
    for spacing in (0.2, 0.1, 0.05):
        volume = tv.render(grid, rays, 0.02, lights=[light], shadow="volume", light_volume_spacing=spacing).radiance
        errors.append(float((volume - exact).square().mean().sqrt()) / scale)
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3
    assert math.log2(errors[1] / errors[2]) > 1.5  # about second order in the spacing


def test_light_volume_error_against_exact_shadows_falls_with_spacing():
    assert_light_volume_error_falls_with_spacing(tv.DirectionalLight([0.3, -0.2, -1.0], 2.0), seed=2)


def test_auto_picks_the_volume_for_large_images_only(monkeypatch):
    built = []
    original = scattering.LightSpaceVolume.build
    monkeypatch.setattr(scattering.LightSpaceVolume, "build", lambda self, *a, **k: built.append(1) or original(self, *a, **k))
    grid = smooth_grid(n=8)
    light = [tv.DirectionalLight([0.0, 0.0, -1.0], 1.0)]
    generator = torch.Generator().manual_seed(3)
    few = tv.Rays(*random_rays(4, generator, spread=1.0))
    tv.render(grid, few, 0.05, lights=light)
    assert built == []
    many = tv.Rays(*random_rays(3000, generator, spread=1.0))
    tv.render(grid, many, 0.05, lights=light)
    assert built == [1]
    tv.render(grid, many, 0.05, lights=[tv.PointLight([0.0, 0, 3], 1.0)])  # outside: a perspective lattice
    assert built == [1, 1]
    tv.render(grid, many, 0.05, lights=[tv.PointLight([0.0, 0, 0.5], 1.0)])  # inside the box: exact
    tv.render(grid, many, 0.05, lights=[tv.PointLight([0.0, 0, 1.05], 1.0)])  # next to a face: exact
    assert built == [1, 1]


def test_point_light_volume_support_and_errors():
    grid = smooth_grid(n=8)
    assert scattering.LightSpaceVolume.supports(grid, tv.DirectionalLight([1.0, 0, 0], 1.0))
    assert scattering.LightSpaceVolume.supports(grid, tv.PointLight([0.0, 0, 3], 1.0))
    assert not scattering.LightSpaceVolume.supports(grid, tv.PointLight([0.0, 0, 0], 1.0))
    with pytest.raises(ValueError, match="point light must lie outside the box"):
        scattering.LightSpaceVolume(grid, tv.PointLight([0.0, 0, 0], 1.0), 0.1)
    # shadow="volume" with a light the lattice cannot cover falls back to exact shadows.
    rays = tv.Rays(*random_rays(50, torch.Generator().manual_seed(5), spread=1.0))
    inside = [tv.PointLight([0.1, 0.2, 0.0], 2.0)]
    torch.testing.assert_close(
        tv.render(grid, rays, 0.05, lights=inside, shadow="volume").radiance,
        tv.render(grid, rays, 0.05, lights=inside, shadow="exact").radiance,
    )


@pytest.mark.parametrize("position", [(0.3, -0.2, 2.5), (-2.2, 0.4, 0.3), (1.6, 1.5, 1.7)])
def test_point_light_volume_error_against_exact_shadows_falls_with_spacing(position):
    assert_light_volume_error_falls_with_spacing(tv.PointLight(list(position), 6.0), seed=6)


# --------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("shadow", ["exact", "volume"])
@pytest.mark.parametrize("emission_mode", ["source", "color"])
def test_gradcheck_through_camera_and_shadow_paths(shadow, emission_mode):
    generator = torch.Generator().manual_seed(4)
    density = (torch.rand(3, 3, 4, generator=generator, dtype=torch.float64) + 0.2).requires_grad_()
    albedo = (torch.rand(2, 3, 3, 4, generator=generator, dtype=torch.float64) * 0.8).requires_grad_()
    emission = (torch.rand(2, 3, 3, 4, generator=generator, dtype=torch.float64) * 0.3).requires_grad_()
    irradiance = torch.tensor([1.0, 2.0], dtype=torch.float64, requires_grad=True)
    intensity = torch.tensor(3.0, dtype=torch.float64, requires_grad=True)
    g = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    origins, directions = random_rays(5, generator, spread=1.0)
    rays = tv.Rays(origins, directions)

    def radiance(density, albedo, emission, irradiance, intensity, g):
        grid = tv.DenseGrid(density, BOX, emission=emission, albedo=albedo, emission_mode=emission_mode, validate=False)
        lights = [tv.DirectionalLight([0.2, 0.1, -1.0], irradiance), tv.PointLight([0.1, 0.3, 1.7], intensity)]
        return tv.render(grid, rays, 0.3, lights=lights, phase=tv.HenyeyGreenstein(g), shadow=shadow,
                         shadow_step=0.25, light_volume_spacing=0.7).radiance

    assert torch.autograd.gradcheck(radiance, (density, albedo, emission, irradiance, intensity, g))


def test_shadow_path_gradient_is_there():
    # Density only on the light's side of a horizontal camera ray: it only shadows.
    density = torch.zeros(8, 4, 4, dtype=torch.float64)
    density[:4] = 1.0  # lower half: the camera ray runs through it at z = -0.5
    density[6:] = 2.0  # upper half: between the ray and the light above
    density.requires_grad_()
    grid = tv.DenseGrid(density, BOX, albedo=0.5)
    rays = tv.Rays(torch.tensor([[-3.0, 0.0, -0.5]], dtype=torch.float64), torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    out = tv.render(grid, rays, 0.05, lights=[tv.DirectionalLight([0.0, 0.0, -1.0], 1.0)], shadow="exact")
    (grad,) = torch.autograd.grad(out.radiance.sum(), density)
    assert float(grad[6:].sum()) < 0  # more density above: darker below


# --------------------------------------------------------------------------- stress


def test_stress_light_inside_grazing_extreme_g_and_albedo(dtype):
    grid64 = smooth_grid(torch.float64, albedo=1.0)
    grid = smooth_grid(dtype, albedo=1.0)
    generator = torch.Generator().manual_seed(5)
    origins, directions = random_rays(300, generator, spread=2.0)
    rays = tv.Rays(origins.to(dtype), directions.to(dtype))
    rays64 = tv.Rays(origins, directions)
    # With |g| -> 1 the phase value is ill-conditioned in cos θ (d log p / d cos θ ~ 3 / (1 - g)² = 3e6),
    # so float32 rounding of directions alone moves it by ~1e-4 relative: a looser band there.
    cases = [
        ([tv.PointLight([0.1, 0.0, 0.2], 2.0)], tv.Isotropic(), 1e-5),  # light inside the volume
        ([tv.DirectionalLight([1.0, 0.0, -1e-4], 1.0)], tv.HenyeyGreenstein(0.999), 2e-3),  # grazing, sharp lobe
        ([tv.DirectionalLight([0.0, 1.0, 0.0], 1.0)], tv.HenyeyGreenstein(-0.999), 2e-3),
    ]
    for lights, phase, rtol in cases:
        out = tv.render(grid, rays, 0.02, lights=[l.to(dtype) for l in lights], phase=phase)
        ref = tv.render(grid64, rays64, 0.02, lights=lights, phase=phase)
        assert bool(torch.isfinite(out.radiance).all()) and bool((out.radiance >= 0).all())
        scale = float(ref.radiance.abs().max())
        assert float((out.radiance.double() - ref.radiance).abs().max()) <= (rtol if dtype == torch.float32 else 1e-12) * scale
    # The gradient with the light inside the volume: central differences of the same march
    # (float64, no early termination: where a ray stops moves with the density) on the voxel
    # of the largest derivative and three random ones.
    density = grid64.density.clone().requires_grad_()

    def loss(d):
        return tv.render(tv.DenseGrid(d, BOX, albedo=1.0), rays64, 0.02, lights=cases[0][0],
                         stop_transmittance=0.0).radiance.sum()

    (grad,) = torch.autograd.grad(loss(density), density)
    assert bool(torch.isfinite(grad).all())
    flat = grad.flatten()
    picks = [int(flat.abs().argmax())] + torch.randint(flat.numel(), (3,), generator=generator).tolist()
    with torch.no_grad():
        for index in picks:
            bump = torch.zeros(flat.numel(), dtype=torch.float64)
            bump[index] = 1e-5
            bump = bump.view_as(density)
            central = (loss(density + bump) - loss(density - bump)) / 2e-5
            assert float(central) == pytest.approx(float(flat[index]), rel=1e-6, abs=1e-9 * float(flat.abs().max()))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("make, error, message", [
    (lambda: tv.DirectionalLight([0.0, 0, 0], 1.0), ValueError, "direction must be a non-zero vector"),
    (lambda: tv.DirectionalLight([0.0, 1.0], 1.0), ValueError, r"direction must have shape \(3,\), got \(2,\)"),
    (lambda: tv.DirectionalLight([0.0, 0, 1], -1.0), ValueError, "irradiance must be non-negative"),
    (lambda: tv.PointLight([0.0, 0, 1], [1.0, float("nan")]), ValueError, "intensity must be finite|intensity must be non-negative"),
    (lambda: tv.PointLight([0.0, float("inf"), 1], 1.0), ValueError, "position must be finite"),
    (lambda: tv.HenyeyGreenstein(1.0), ValueError, r"\|g\| < 1"),
    (lambda: tv.HenyeyGreenstein(-1.5), ValueError, r"\|g\| < 1"),
    (lambda: tv.HenyeyGreenstein("0.3"), TypeError, "g must be a number"),
])
def test_bad_lights_and_phases_raise(make, error, message):
    with pytest.raises(error, match=message):
        make()


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(lights=["sun"]), TypeError, r"lights\[0\] must be a DirectionalLight or PointLight"),
    (dict(lights=[tv.DirectionalLight([0, 0, -1.0], 1.0)], phase="hg"), TypeError, "phase must be a torchvol phase function"),
    (dict(lights=[tv.DirectionalLight([0, 0, -1.0], 1.0)], shadow="cached"), ValueError, "shadow must be one of"),
    (dict(lights=[tv.DirectionalLight([0, 0, -1.0], [1.0, 1.0])]), ValueError, "channel counts must be 1 or one common C"),
    (dict(lights=[tv.DirectionalLight([0, 0, -1.0], 1.0)], shadow_step=0.0), ValueError, "shadow_step must be a finite number > 0"),
])
def test_bad_scattering_arguments_raise(kwargs, error, message):
    grid = tv.DenseGrid(torch.ones(2, 2, 2), BOX, albedo=torch.full((3,), 0.5))
    with pytest.raises(error, match=message):
        tv.render(grid, tv.Rays(torch.zeros(2, 3), torch.ones(2, 3)), 0.1, **kwargs)


def test_albedo_of_zeros_being_fitted_gets_its_gradient():
    """An albedo grid of exactly 0 that requires grad must still scatter in the render (value 0,
    gradient not): raising it would brighten the pixel. Skipping single scattering because no
    albedo is non-zero would zero that gradient, and a fit from albedo 0 would never move."""
    density = torch.full((4, 4, 4), 1.0, dtype=torch.float64)
    albedo = torch.zeros(1, 4, 4, 4, dtype=torch.float64, requires_grad=True)
    grid = tv.DenseGrid(density, [[-1.0, -1, -1], [1, 1, 1]], albedo=albedo)
    rays = tv.Rays(torch.tensor([[0.0, 0.0, -3.0]], dtype=torch.float64),
                   torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    light = tv.DirectionalLight([1.0, 0.0, 0.0], 1.0)
    out = tv.render(grid, rays, 0.1, lights=[light])
    assert float(out.radiance.detach().abs().max()) == 0.0
    out.radiance.sum().backward()
    assert float(albedo.grad.sum()) > 0.0
