import math

import pytest
import torch

import torchvol as tv
from torchvol.ops import ray_box_intersect

from conftest import random_rays

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
TRACKERS = ["ratio_tracking", "delta_tracking", "residual_ratio_tracking"]


def heterogeneous_grid(dtype, n=12):
    z, y, x = torch.meshgrid(*(torch.linspace(-1, 1, n, dtype=torch.float64),) * 3, indexing="ij")
    density = 0.8 + 0.7 * torch.sin(3 * x + 1) * torch.cos(2 * y) + 1.5 * torch.exp(-6 * (x**2 + z**2))
    density[:, :, : n // 4] = 0.0  # an empty slab: cells the trackers skip
    return tv.DenseGrid(density.to(dtype), BOUNDS)


def repeated_rays(dtype, n_distinct=6, repeats=4000, seed=0):
    generator = torch.Generator().manual_seed(seed)
    origins, directions = random_rays(n_distinct, generator, spread=0.9, axis_aligned=1)
    origins[0] = torch.tensor([-3.0, 0.1, -0.2], dtype=torch.float64)  # crosses the empty slab
    rays = tv.Rays(origins.to(dtype), directions.to(dtype))
    return rays, tv.Rays(rays.origins.repeat(repeats, 1), rays.directions.repeat(repeats, 1))


@pytest.mark.parametrize("estimator", TRACKERS)
def test_estimators_are_unbiased_on_a_heterogeneous_grid(estimator, dtype):
    grid = heterogeneous_grid(dtype)
    distinct, rays = repeated_rays(dtype)
    reference = tv.transmittance(tv.DenseGrid(grid.density.double(), BOUNDS), tv.Rays(distinct.origins.double(), distinct.directions.double()), step_size=0.001)
    samples = tv.transmittance(grid, rays, estimator, seed=7).reshape(-1, len(reference)).double()
    mean, stderr = samples.mean(0), samples.std(0) / math.sqrt(samples.shape[0])
    assert bool((stderr > 0).all()) or estimator == "residual_ratio_tracking"
    assert bool(((mean - reference).abs() <= 4 * stderr + 2e-4).all()), (mean, reference, stderr)


def test_variance_matches_closed_forms_in_a_homogeneous_medium():
    sigma, length = 1.3, 2.0
    grid = tv.DenseGrid(torch.full((8, 8, 8), sigma, dtype=torch.float64), BOUNDS)
    rays = tv.Rays(torch.tensor([[-3.0, 0.1, 0.2]], dtype=torch.float64).repeat(40000, 1),
                   torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64).repeat(40000, 1))
    T = math.exp(-sigma * length)
    delta = tv.transmittance(grid, rays, "delta_tracking", seed=1)
    assert float(delta.var()) == pytest.approx(T * (1 - T), rel=0.05)
    loose = tv.MajorantGrid(grid)
    loose.majorant = loose.majorant * 2.5  # a looser majorant is still a majorant
    mu = 2.5 * sigma
    ratio, lookups = tv.transmittance(grid, rays, "ratio_tracking", seed=2, majorant=loose, return_lookups=True)
    expected_var = T**2 * (math.exp(sigma**2 * length / mu) - 1)
    assert float(ratio.mean()) == pytest.approx(T, abs=4 * math.sqrt(expected_var / len(ratio)))
    assert float(ratio.var()) == pytest.approx(expected_var, rel=0.05)
    # density lookups: a Poisson number with mean ∫ μ̄ = μ L
    assert float(lookups.double().mean()) == pytest.approx(mu * length, abs=4 * math.sqrt(mu * length / len(lookups)))
    residual = tv.transmittance(grid, rays[:100], "residual_ratio_tracking", seed=3)
    assert float(residual.var()) < 1e-30  # zero up to rounding in var() itself
    torch.testing.assert_close(residual, torch.full((100,), T, dtype=torch.float64), rtol=1e-12, atol=0)


def test_lookups_follow_the_majorant_integral_on_a_heterogeneous_grid():
    grid = heterogeneous_grid(torch.float64)
    tracker = tv.MajorantGrid(grid)
    distinct, rays = repeated_rays(torch.float64, repeats=3000)
    _, lookups = tv.transmittance(grid, rays, "ratio_tracking", seed=4, majorant=tracker, return_lookups=True)
    mean = lookups.double().reshape(-1, 6).mean(0)
    # ∫ μ̄ along each ray, by marching the piecewise-constant majorant finely.
    t_near, t_far = ray_box_intersect(distinct.origins, distinct.directions, grid.bounds)
    s = torch.linspace(0, 1, 20001, dtype=torch.float64)[:-1] + 0.5 / 20000
    t = t_near[:, None] + s * (t_far - t_near)[:, None]
    points = distinct.origins[:, None] + t[..., None] * distinct.directions[:, None]
    index = torch.floor((points - tracker.lo) / tracker.cell).long().clamp(min=0)
    index = torch.minimum(index, torch.tensor(tracker.majorant.shape[::-1]) - 1)
    integral = tracker.majorant[index[..., 2], index[..., 1], index[..., 0]].mean(1) * (t_far - t_near)
    assert bool(((mean - integral).abs() <= 4 * (integral / 3000).sqrt() + 1e-3).all()), (mean, integral)


def test_reproducible_with_seed_and_generator():
    grid = heterogeneous_grid(torch.float32)
    _, rays = repeated_rays(torch.float32, repeats=50)
    for estimator in TRACKERS:
        a = tv.transmittance(grid, rays, estimator, seed=11)
        b = tv.transmittance(grid, rays, estimator, seed=11)
        assert torch.equal(a, b)
        g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
        assert torch.equal(tv.transmittance(grid, rays, estimator, generator=g1),
                           tv.transmittance(grid, rays, estimator, generator=g2))
        if estimator != "residual_ratio_tracking":
            assert not torch.equal(a, tv.transmittance(grid, rays, estimator, seed=12))
    # a ray's estimate depends on its index and the seed, not on the rest of the batch
    for estimator in TRACKERS:
        assert torch.equal(tv.transmittance(grid, rays, estimator, seed=3)[:20],
                           tv.transmittance(grid, rays[:20], estimator, seed=3))


def test_ratio_tracking_is_differentiable_in_density():
    grid = heterogeneous_grid(torch.float64, n=4)
    majorant = tv.MajorantGrid(grid)
    majorant.majorant = majorant.majorant * 3 + 1  # looser bounds: room for gradcheck perturbations
    majorant.minorant = torch.full_like(majorant.minorant, -1.0)
    _, rays = repeated_rays(torch.float64, n_distinct=3, repeats=2)
    density = grid.density.clone().requires_grad_()

    def estimate(density):
        return tv.transmittance(tv.DenseGrid(density, BOUNDS, validate=False), rays, "ratio_tracking", seed=9, majorant=majorant)

    assert torch.autograd.gradcheck(estimate, (density,))
    # and the gradient is an unbiased estimate of the quadrature gradient
    _, many = repeated_rays(torch.float64, n_distinct=1, repeats=20000)
    (g_ratio,) = torch.autograd.grad(tv.transmittance(tv.DenseGrid(density, BOUNDS), many, "ratio_tracking", seed=1, majorant=majorant).mean(), density)
    (g_quad,) = torch.autograd.grad(tv.transmittance(tv.DenseGrid(density, BOUNDS), many[:1], step_size=0.001).mean(), density)
    assert float((g_ratio - g_quad).norm() / g_quad.norm()) < 0.05


def test_stale_majorant_is_detected():
    density = torch.full((8, 8, 8), 0.5, dtype=torch.float64)
    grid = tv.DenseGrid(density, BOUNDS)
    tracker = tv.MajorantGrid(grid)
    density[2:6, 2:6, 2:6] = 5.0  # the density grew after the majorant was built
    _, rays = repeated_rays(torch.float64, repeats=200)
    assert tracker.violations(grid) > 0
    for estimator in TRACKERS:
        with pytest.raises(ValueError, match="density exceeds its majorant in .* coarse cells: the MajorantGrid is stale"):
            tv.transmittance(grid, rays, estimator, seed=0, majorant=tracker)
    for estimator in ("ratio_tracking", "delta_tracking"):  # unchecked grid: the collisions still catch it
        with pytest.raises(ValueError, match="density exceeds its majorant at .* collisions"):
            tv.transmittance(grid, rays, estimator, seed=0, majorant=tracker, check_majorant=False)
    tracker.update(grid)
    assert tracker.violations(grid) == 0
    tv.transmittance(grid, rays, "ratio_tracking", seed=0, majorant=tracker)


def test_empty_and_all_occupied_grids_and_misses():
    _, rays = repeated_rays(torch.float32, repeats=20)
    miss = tv.Rays(torch.tensor([[5.0, 5, 5]]), torch.tensor([[1.0, 0, 0]]))
    for estimator in TRACKERS:
        empty = tv.DenseGrid(torch.zeros(8, 8, 8), BOUNDS)
        assert bool((tv.transmittance(empty, rays, estimator, seed=0) == 1).all())
        assert float(tv.transmittance(empty, miss, estimator, seed=0)) == 1.0
        thick = tv.DenseGrid(torch.full((8, 8, 8), 200.0), BOUNDS)
        assert bool((tv.transmittance(thick, rays, estimator, seed=0).abs() < 1e-6).all())


def test_bad_estimator_arguments():
    grid = heterogeneous_grid(torch.float32)
    rays = tv.Rays(torch.zeros(2, 3), torch.ones(2, 3))
    with pytest.raises(ValueError, match="estimator must be one of"):
        tv.transmittance(grid, rays, "magic")
    with pytest.raises(TypeError, match="seed must be an int"):
        tv.transmittance(grid, rays, "ratio_tracking", seed=1.5)
    with pytest.raises(TypeError, match="generator must be a torch.Generator"):
        tv.transmittance(grid, rays, "ratio_tracking", generator=3)
    with pytest.raises(ValueError, match="return_lookups is for the tracking estimators"):
        tv.transmittance(grid, rays, return_lookups=True)
