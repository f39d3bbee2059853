import math
import sys

import numpy as np
import pytest
import torch

import torchvol as tv

from conftest import RTOL, box_path_length, random_rays

BOUNDS = [[-1.0, -0.5, -0.75], [1.0, 0.5, 1.25]]


def homogeneous_grid(sigma, dtype, emission=None, shape=(3, 4, 5), **kwargs):
    density = torch.full(shape, float(sigma), dtype=dtype)
    if emission is not None:
        emission = torch.tensor(emission, dtype=dtype)[:, None, None, None].expand(-1, *shape).contiguous()
    return tv.DenseGrid(density, BOUNDS, emission=emission, **kwargs)


def ray_batch(n, seed, dtype, spread=2.5):
    generator = torch.Generator().manual_seed(seed)
    origins, directions = random_rays(n, generator, spread=spread, axis_aligned=6)
    rays = tv.Rays(origins.to(dtype), directions.to(dtype))
    length = box_path_length(origins.numpy(), directions.numpy(), np.array(BOUNDS[0]), np.array(BOUNDS[1]))
    return rays, torch.from_numpy(length)


def smooth_grid(dtype, n=16, emission=False):
    """A smooth heterogeneous medium sampled on a cell-centred grid."""
    z, y, x = torch.meshgrid(*(torch.linspace(-1, 1, n, dtype=torch.float64),) * 3, indexing="ij")
    density = 2.0 + 1.5 * torch.sin(2.0 * x + 1.0) * torch.cos(1.5 * y) + torch.exp(-4 * (x**2 + y**2 + z**2)) * 3
    e = None
    if emission:
        e = torch.stack([1.0 + 0.5 * torch.cos(3 * z + x), 0.5 + 0.4 * torch.sin(2 * y)])
        e = e.to(dtype)
    return tv.DenseGrid(density.to(dtype), BOUNDS, emission=e)


@pytest.mark.parametrize("quadrature", tv.QUADRATURES)
@pytest.mark.parametrize("step", [0.013, 0.3, 5.0])
def test_beer_lambert_through_the_box_exact_at_any_step(dtype, quadrature, step):
    rays, length = ray_batch(3000, seed=4, dtype=dtype)
    sigma = 1.7
    out = tv.render(homogeneous_grid(sigma, dtype), rays, step_size=step, quadrature=quadrature)
    expected = torch.exp(-sigma * length)
    assert (length == 0).any() and (length > 0).any()  # misses and hits
    torch.testing.assert_close(out.transmittance.double(), expected, rtol=RTOL[dtype] * 10, atol=RTOL[dtype])
    torch.testing.assert_close(out.optical_depth.double(), sigma * length, rtol=RTOL[dtype] * 10, atol=RTOL[dtype])
    t = tv.transmittance(homogeneous_grid(sigma, dtype), rays, step_size=step, quadrature=quadrature)
    torch.testing.assert_close(t, out.transmittance)
    assert bool((out.transmittance[length == 0] == 1).all())


@pytest.mark.parametrize("emission_mode", ["source", "color"])
def test_emission_integral_with_background_exact(dtype, emission_mode):
    rays, length = ray_batch(2000, seed=5, dtype=dtype)
    sigma, emission, background = 0.8, [0.3, 1.2], torch.tensor([0.25, 2.0], dtype=dtype)
    grid = homogeneous_grid(sigma, dtype, emission=emission, emission_mode=emission_mode)
    out = tv.render(grid, rays, step_size=0.07, background=background)
    transmittance = torch.exp(-sigma * length)[:, None]
    source = torch.tensor(emission, dtype=torch.float64)
    # docs/physics.md (3) with constant σ, L_e:  L = T L_bg + L_e (1 - T) / σ;  colour model: L_e = σ c.
    emitted = source * (1 - transmittance) / (sigma if emission_mode == "source" else 1.0)
    expected = transmittance * background.double() + emitted
    assert out.radiance.shape == (2000, 2)
    torch.testing.assert_close(out.radiance.double(), expected, rtol=RTOL[dtype] * 10, atol=RTOL[dtype] * 10)


def test_sigma_to_zero_limit(dtype):
    rays, length = ray_batch(500, seed=6, dtype=dtype)
    for sigma in [0.0, 1e-30, 1e-9]:
        grid = homogeneous_grid(sigma, dtype, emission=[1.5])
        out = tv.render(grid, rays, step_size=0.1, background=0.5)
        # L = L_bg + L_e d as σ -> 0
        expected = 0.5 * torch.exp(-sigma * length) + 1.5 * length * (1 - sigma * length / 2)
        torch.testing.assert_close(out.radiance[:, 0].double(), expected, rtol=RTOL[dtype] * 10, atol=RTOL[dtype])
        assert bool(torch.isfinite(out.radiance).all())


def test_absorption_only_channels_and_misses():
    grid = homogeneous_grid(1.0, torch.float64)
    rays = tv.Rays(torch.tensor([[0.0, 0, -5], [0.0, 9, -5]], dtype=torch.float64), torch.tensor([[0.0, 0, 1]] * 2, dtype=torch.float64))
    out = tv.render(grid, rays, 0.1)
    assert out.radiance.shape == (2, 1) and bool((out.radiance == 0).all())
    out = tv.render(grid, rays, 0.1, background=[1.0, 2.0, 3.0])
    torch.testing.assert_close(out.radiance[1], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(out.radiance[0], math.exp(-2.0) * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(out.opacity, torch.tensor([1 - math.exp(-2.0), 0.0], dtype=torch.float64))
    # expected depth of a homogeneous slab entered at t = 4.25 over length 2 (midpoint sums to step^2 accuracy)
    depth = 4.25 * (1 - math.exp(-2)) + (1 - math.exp(-2) * 3)  # ∫ (4.25 + s) e^-s ds over [0, 2]
    assert out.depth[0].item() == pytest.approx(depth, rel=1e-3)
    assert out.depth[1].item() == 0


def test_per_ray_background_and_batch_shape():
    grid = homogeneous_grid(0.5, torch.float64, emission=[1.0, 0.0])
    rays, length = ray_batch(24, seed=7, dtype=torch.float64)
    rays = rays.reshape(2, 3, 4)
    background = torch.rand(2, 3, 4, 2, dtype=torch.float64)
    out = tv.render(grid, rays, 0.05, background=background)
    assert out.radiance.shape == (2, 3, 4, 2) and out.transmittance.shape == (2, 3, 4)
    torch.testing.assert_close(out.radiance[..., 1], out.transmittance * background[..., 1])


def test_empty_batch_returns_empty_outputs():
    grid = homogeneous_grid(1.0, torch.float32, emission=[1.0, 1.0, 1.0])
    out = tv.render(grid, tv.Rays(torch.zeros(0, 4, 3), torch.ones(0, 4, 3)), 0.1, background=1.0)
    assert out.radiance.shape == (0, 4, 3) and out.transmittance.shape == (0, 4) and out.depth.shape == (0, 4)
    rays_miss = tv.Rays(torch.tensor([[9.0, 9, 9]]), torch.tensor([[1.0, 0, 0]]))
    assert tv.render(grid, rays_miss, 0.1).transmittance.item() == 1.0


def convergence_errors(quadrature, steps, reference_step=0.001, n=64):
    # A fine grid, so the trilinear kinks at cell-centre planes are weak next to the smooth part.
    grid = smooth_grid(torch.float64, n=n, emission=True)
    rays, _ = ray_batch(400, seed=8, dtype=torch.float64, spread=2.0)
    reference = tv.render(grid, rays, reference_step, quadrature="trapezoid", background=[0.5, 1.0])
    errors = []
    for step in steps:
        out = tv.render(grid, rays, step, quadrature=quadrature, background=[0.5, 1.0])
        errors.append(((out.radiance - reference.radiance).pow(2).mean().sqrt().item(),
                       (out.transmittance - reference.transmittance).pow(2).mean().sqrt().item()))
    return errors


@pytest.mark.parametrize("quadrature, order, band", [("midpoint", 2.0, 0.35), ("trapezoid", 2.0, 0.35),
                                                     ("left", 1.0, 0.35), ("simpson", 2.0, 0.45)])
def test_measured_order_of_convergence_on_a_grid(quadrature, order, band):
    # Trilinear interpolation has kinks at the cell-centre planes, which make the
    # measured order wander around 2 (1.7 to 2.1 at these steps); hence the wider band.
    # Simpson's fourth order needs a smooth field: on a grid the kinks' O(step²) share leaves
    # 2.0 (radiance) and 1.6 (transmittance, smaller than midpoint's: 1.9e-6 vs 6.3e-6) here.
    coarse, fine = convergence_errors(quadrature, [0.08, 0.02])
    for e_coarse, e_fine in zip(coarse, fine):
        measured = math.log(e_coarse / e_fine, 4)  # 4x smaller step
        assert abs(measured - order) < band, (quadrature, measured)


class AnalyticField:
    """A smooth medium given as a function (a tv.Medium that is no grid)."""

    bounds = torch.tensor(BOUNDS, dtype=torch.float64)
    channels = 1
    emission_mode = "source"

    def sample(self, points, directions):
        x, y, z = points.unbind(-1)
        density = 2.0 + 1.5 * torch.sin(2 * x + 1) * torch.cos(1.5 * y) + 3 * torch.exp(-4 * (x * x + y * y + z * z))
        return tv.Fields(density, (1.0 + 0.5 * torch.cos(3 * z + x))[:, None], None)


GAUSS2 = tv.QuadratureRule("gauss-legendre-2", (0.5 - math.sqrt(3) / 6, 0.5 + math.sqrt(3) / 6), (0.5, 0.5), 4)


@pytest.mark.parametrize("quadrature, orders", [
    ("midpoint", (2.0, 2.0)), ("trapezoid", (2.0, 2.0)), ("left", (1.0, 1.0)),
    # Fourth-order rules: the optical depth (transmittance) is fourth order, the emitted radiance
    # second (the compositing of per-interval constants); a rule given as data, not by name, too.
    ("simpson", (2.0, 4.0)), (GAUSS2, (2.0, 4.0)),
], ids=["midpoint", "trapezoid", "left", "simpson", "gauss2"])
def test_measured_order_of_convergence_on_an_analytic_field(quadrature, orders):
    field = AnalyticField()
    rays, _ = ray_batch(300, seed=8, dtype=torch.float64, spread=2.0)
    reference = tv.render(field, rays, 0.0005, quadrature="simpson", background=0.5)
    errors = []
    for step in (0.08, 0.02):
        out = tv.render(field, rays, step, quadrature=quadrature, background=0.5)
        errors.append([(out.radiance - reference.radiance).pow(2).mean().sqrt(),
                       (out.transmittance - reference.transmittance).pow(2).mean().sqrt()])
    for e_coarse, e_fine, order in zip(*errors, orders):
        measured = math.log(e_coarse / e_fine, 4)
        assert abs(measured - order) < 0.15, (quadrature, measured)


def test_a_rule_given_as_data_runs_the_cpp_op_and_its_twin_alike(monkeypatch):
    grid = smooth_grid(torch.float64, emission=True)
    rays, _ = ray_batch(200, seed=3, dtype=torch.float64, spread=2.0)
    ours = tv.render(grid, rays, 0.05, quadrature=GAUSS2, background=0.5)
    monkeypatch.setattr(tv.ops._ext, "_LOADED", False)  # the torch twins
    twins = tv.render(grid, rays, 0.05, quadrature=GAUSS2, background=0.5)
    for a, b in zip(ours, twins):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-14)


def test_float32_agrees_with_float64_on_heterogeneous_grid():
    rays, _ = ray_batch(1000, seed=9, dtype=torch.float64, spread=2.0)
    out64 = tv.render(smooth_grid(torch.float64, emission=True), rays, 0.01, background=1.0)
    rays32 = tv.Rays(rays.origins.float(), rays.directions.float())
    out32 = tv.render(smooth_grid(torch.float32, emission=True), rays32, 0.01, background=1.0)
    torch.testing.assert_close(out32.radiance.double(), out64.radiance, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out32.transmittance.double(), out64.transmittance, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("max_samples", [1, 37, 10_000])
def test_chunking_does_not_change_the_answer(max_samples):
    rays, _ = ray_batch(300, seed=10, dtype=torch.float64, spread=2.0)
    grid = smooth_grid(torch.float64, emission=True)
    whole = tv.render(grid, rays, 0.05, background=0.3)
    chunked = tv.render(grid, rays, 0.05, background=0.3, max_samples=max_samples)
    for a, b in zip(whole, chunked):
        torch.testing.assert_close(a, b, rtol=1e-14, atol=1e-14)


def test_rays_in_any_order_give_the_same_answer(monkeypatch):
    # render marches a batch of incoherent rays (a random training batch) in a coherent
    # order and puts the results back: each ray's values are those of the same rays in
    # image order (bitwise: rays are independent), and so are the gradients.
    import sys

    from torchvol.march.integrate import coherent_order

    policy = tv.PlacementPolicy(sort_rays_min_grid_bytes=0)  # sort even this small grid

    K, poses = tv.orbit_cameras(n_views=2, resolution=24)
    image = tv.rays_from_pinhole(K.double(), poses.double(), 24, 24)
    origins, directions = image.origins.reshape(-1, 3), image.directions.reshape(-1, 3)
    perm = torch.randperm(origins.shape[0], generator=torch.Generator().manual_seed(3))
    t_near, t_far = tv.ops.ray_box_intersect(origins, directions, torch.tensor(BOUNDS, dtype=torch.float64))
    length = (t_far - t_near).clamp_min(0)
    assert coherent_order(origins, directions, t_near, length, torch.tensor(BOUNDS)) is None  # kept as it is
    order = coherent_order(origins[perm], directions[perm], t_near[perm], length[perm], torch.tensor(BOUNDS))
    assert order is not None and torch.equal(torch.sort(order).values, torch.arange(len(perm)))
    density = smooth_grid(torch.float64, emission=True)

    weights = torch.linspace(0.5, 1.5, origins.shape[0], dtype=torch.float64)  # per ray, in image order

    def run(o, d, w):
        o, d = o.clone().requires_grad_(), d.clone().requires_grad_()
        sigma, emission = density.density.clone().requires_grad_(), density.emission.clone().requires_grad_()
        out = tv.render(tv.DenseGrid(sigma, BOUNDS, emission=emission), tv.Rays(o, d), 0.05, background=0.5,
                        policy=policy)
        ((out.radiance * w[:, None]).sum() + (out.depth * w).sum()).backward()
        return out, o.grad, d.grad, sigma.grad, emission.grad

    march_module = sys.modules["torchvol.march.integrate"]
    sorted_batches = []
    monkeypatch.setattr(march_module, "coherent_order",
                        lambda *a: sorted_batches.append(coherent_order(*a) is not None) or coherent_order(*a))
    straight = run(origins, directions, weights)
    mixed = run(origins[perm], directions[perm], weights[perm])
    assert sorted_batches == [False, True]  # the image as it is, the shuffled batch reordered
    for a, b in zip(straight[0], mixed[0]):
        assert torch.equal(a[perm], b)
    for a, b in zip(straight[1:3], mixed[1:3]):
        torch.testing.assert_close(a[perm], b, rtol=1e-12, atol=1e-14)
    for a, b in zip(straight[3:], mixed[3:]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_renderer_module_is_render():
    rays, _ = ray_batch(50, seed=11, dtype=torch.float64)
    grid = smooth_grid(torch.float64, emission=True)
    renderer = tv.VolumeRenderer(step_size=0.05, quadrature="trapezoid", background=0.2)
    expected = tv.render(grid, rays, 0.05, background=0.2, quadrature="trapezoid")
    for a, b in zip(renderer(grid, rays), expected):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert "trapezoid" in repr(renderer)


@pytest.mark.parametrize("quadrature", tv.QUADRATURES)
@pytest.mark.parametrize("emission_mode", ["source", "color"])
def test_gradcheck_density_emission_background(quadrature, emission_mode):
    generator = torch.Generator().manual_seed(12)
    density = (torch.rand(3, 4, 5, generator=generator, dtype=torch.float64) * 2).requires_grad_()
    emission = torch.rand(2, 3, 4, 5, generator=generator, dtype=torch.float64).requires_grad_()
    background = torch.rand(2, dtype=torch.float64).requires_grad_()
    origins, directions = random_rays(6, generator, spread=1.5, axis_aligned=2)
    origins[:2] = torch.tensor([[-3.0, 0.1, 0.2], [0.1, -3.0, 0.3]], dtype=torch.float64)  # axis-aligned hits
    rays = tv.Rays(origins, directions)

    def radiance(density, emission, background):
        grid = tv.DenseGrid(density, BOUNDS, emission=emission, emission_mode=emission_mode, validate=False)
        out = tv.render(grid, rays, 0.23, background=background, quadrature=quadrature)
        return out.radiance, out.transmittance, out.depth

    assert torch.autograd.gradcheck(radiance, (density, emission, background))


@pytest.mark.parametrize("quadrature", tv.QUADRATURES)
def test_gradcheck_ray_origins_and_directions(quadrature):
    # Density and emission are non-zero on the box faces, so moving a ray's box entry or exit
    # changes the answer: the boundary terms must be in the gradient (finite differences see
    # them). Rays from outside, from inside the box, one parallel to an axis, one that misses (none
    # through a cell centre or a face at a node, where the trilinear field has a kink).
    grid = smooth_grid(torch.float64, n=6, emission=True)
    origins = torch.tensor([[0.1, 0.05, -2.0], [-1.7, 0.1, 0.2], [0.27, -0.1, 0.4], [0.2, 0.1, -3.0],
                            [3.0, 3.0, 3.0]], dtype=torch.float64, requires_grad=True)
    directions = torch.tensor([[0.1, 0.05, 1.0], [1.0, -0.1, 0.15], [0.3, 0.9, -0.2], [0.0, 0.0, 1.0],
                               [1.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)

    def outputs(o, d):
        out = tv.render(grid, tv.Rays(o, d), 0.17, background=[0.3, 0.6], quadrature=quadrature)
        return out.radiance, out.transmittance, out.depth

    assert torch.autograd.gradcheck(outputs, (origins, directions))
    # The missing ray gets no gradient; the others do, including where only the entry moves.
    outputs(origins, directions)[0].sum().backward()
    assert float(origins.grad[4].abs().max()) == 0 and bool((origins.grad[:4].abs().sum(-1) > 0).all())


def test_training_loop_loss_falls():
    torch.manual_seed(0)
    target_grid = smooth_grid(torch.float32, n=8)
    generator = torch.Generator().manual_seed(14)
    origins, directions = random_rays(512, generator, spread=2.0)
    rays = tv.Rays(origins.float(), directions.float())
    target = tv.render(target_grid, rays, 0.05, background=1.0).radiance
    raw = torch.nn.Parameter(torch.zeros(8, 8, 8))
    optimizer = torch.optim.Adam([raw], lr=0.1)
    renderer = tv.VolumeRenderer(step_size=0.05, background=1.0)
    losses = []
    for _ in range(40):
        grid = tv.DenseGrid(torch.nn.functional.softplus(raw), BOUNDS, validate=False)
        loss = (renderer(grid, rays).radiance - target).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.1 * losses[0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_stress_density_zero_to_1e6(dtype):
    generator = torch.Generator().manual_seed(15)
    magnitude = 10 ** (torch.rand(6, 7, 8, generator=generator, dtype=torch.float64) * 12 - 6)  # 1e-6 .. 1e6
    density = torch.where(torch.rand(6, 7, 8, generator=generator, dtype=torch.float64) < 0.3, 0.0, magnitude)
    density[0] = 1e6
    density[-1] = 0.0
    density = density.to(dtype).requires_grad_()
    emission = torch.rand(1, 6, 7, 8, generator=generator, dtype=dtype).requires_grad_()
    rays, _ = ray_batch(400, seed=16, dtype=dtype, spread=2.0)
    for step in (1e-3, 0.1, 3.0):
        grid = tv.DenseGrid(density, BOUNDS, emission=emission)
        out = tv.render(grid, rays, step, background=1.0)
        for value in out:
            assert bool(torch.isfinite(value).all())
        assert bool((out.transmittance >= 0).all() and (out.transmittance <= 1).all())
        d_density, d_emission = torch.autograd.grad((out.radiance.sum() + out.depth.sum()), (density, emission))
        assert bool(torch.isfinite(d_density).all()) and bool(torch.isfinite(d_emission).all())


def test_stress_1e4_samples_long_ray_float32():
    # A 100-unit box marched at step 0.01: 10^4 intervals per ray, float32, against the closed form.
    density = torch.full((2, 2, 2), 0.02)
    grid = tv.DenseGrid(density, [[0.0, 0, 0], [100.0, 1, 1]], emission=torch.full((1, 2, 2, 2), 0.5))
    rays = tv.Rays(torch.tensor([[-1000.0, 0.5, 0.5], [50.0, 0.3, 0.7]]), torch.tensor([[1.0, 0, 0], [1.0, 0, 0]]))
    out = tv.render(grid, rays, 0.01, background=0.0)
    length = torch.tensor([100.0, 50.0], dtype=torch.float64)
    expected_t = torch.exp(-0.02 * length)
    torch.testing.assert_close(out.transmittance.double(), expected_t, rtol=2e-6, atol=0)
    torch.testing.assert_close(out.radiance[:, 0].double(), 0.5 / 0.02 * (1 - expected_t), rtol=2e-5, atol=0)


def test_transmittance_bad_estimator():
    with pytest.raises(ValueError, match="estimator must be one of"):
        tv.transmittance(homogeneous_grid(1.0, torch.float32), ray_batch(2, 0, torch.float32)[0], estimator="magic")


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(step_size=0.0), ValueError, "step_size must be a finite number > 0, got 0.0"),
        (dict(step_size=-1), ValueError, "step_size must be a finite number > 0"),
        (dict(step_size=float("nan")), ValueError, "step_size must be a finite number > 0"),
        (dict(step_size="0.1"), TypeError, "step_size must be a number"),
        (dict(quadrature="gauss"), ValueError, "quadrature must be one of"),
        (dict(max_samples=0), ValueError, "max_samples must be an int >= 1"),
        (dict(background=torch.ones(3)), ValueError, r"background must broadcast to the ray batch shape \(4,\) with 2 channels.*got \(3,\)"),
        (dict(background=torch.ones(5, 2)), ValueError, r"background must broadcast.*got \(5, 2\)"),
        (dict(background=torch.ones(2, dtype=torch.float64)), TypeError, "background has dtype torch.float64"),
        (dict(rays="rays"), TypeError, "rays must be a torchvol.Rays"),
        (dict(grid=torch.ones(2, 2, 2)), TypeError, "grid must be a torchvol medium"),
        (dict(rays=tv.Rays(torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64))), TypeError, "rays.origins has dtype torch.float64"),
    ],
)
def test_bad_render_arguments_raise(kwargs, error, message):
    args = dict(
        grid=homogeneous_grid(1.0, torch.float32, emission=[1.0, 1.0]),
        rays=tv.Rays(torch.zeros(4, 3), torch.ones(4, 3)),
        step_size=0.1,
    )
    args.update(kwargs)
    with pytest.raises(error, match=message):
        tv.render(**args)


def test_a_batch_that_misses_the_box_still_backpropagates():
    # A training loop drawing random rays may get a batch that misses: backward must still work.
    density = torch.nn.Parameter(torch.ones(4, 4, 4))
    grid = tv.DenseGrid(density, BOUNDS, emission=torch.ones(1, 4, 4, 4))
    out = tv.render(grid, tv.Rays(torch.tensor([[5.0, 5, 5]]), torch.tensor([[1.0, 0, 0]])), 0.1, background=1.0)
    out.radiance.sum().backward()
    assert density.grad is not None and float(density.grad.abs().sum()) == 0


# --------------------------------------------------------------------------- NaN


@pytest.mark.parametrize("field", ["density", "emission", "background"])
def test_nan_is_refused_where_validated(field):
    density = torch.full((4, 4, 4), 0.5)
    emission = torch.ones(1, 4, 4, 4)
    rays = tv.Rays(torch.tensor([[0.0, 0.0, -3.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
    if field == "background":
        grid = tv.DenseGrid(density, BOUNDS, emission=emission)
        with pytest.raises(ValueError, match=r"background must be finite, got 1 NaN/inf entries"):
            tv.render(grid, rays, 0.1, background=[float("nan")])
        return
    (density if field == "density" else emission).view(-1)[5] = float("nan")
    with pytest.raises(ValueError, match=f"{field} must be (finite|non-negative and not NaN), got 1"):
        tv.DenseGrid(density, BOUNDS, emission=emission)


@pytest.mark.parametrize("twin", [False, True], ids=["extension", "twins"])
@pytest.mark.parametrize("field", ["density", "emission", "background"])
def test_nan_propagates_where_not_validated(dtype, field, twin, monkeypatch):
    # A NaN that gets past validation reaches the radiance of the rays that cross it, in float32
    # compositing (the C++ exponentials) as in the twins and float64; other rays are untouched.
    if twin:
        monkeypatch.setattr(tv.ops._ext, "_LOADED", False)
    density = torch.full((8, 8, 8), 0.5, dtype=dtype)
    emission = torch.ones(1, 8, 8, 8, dtype=dtype)
    background = torch.tensor([[1.0], [1.0]], dtype=dtype)
    if field == "density":
        density[3:5, 3:5, 3:5] = float("nan")
    elif field == "emission":
        emission[:, 3:5, 3:5, 3:5] = float("nan")
    else:
        background[0] = float("nan")
    grid = tv.DenseGrid(density, [[-1.0, -1, -1], [1, 1, 1]], emission=emission, validate=False)
    rays = tv.Rays(torch.tensor([[0.0, 0, -3], [0.9, 0.9, -3]], dtype=dtype),
                   torch.tensor([[0.0, 0, 1], [0, 0, 1]], dtype=dtype))
    out = tv.render(grid, rays, 0.1, background=background, validate=False)
    assert bool(torch.isnan(out.radiance[0]).all())
    assert bool(torch.isfinite(out.radiance[1]).all())
    if field == "density":
        assert bool(torch.isnan(out.transmittance[0]))


# --------------------------------------------------------------------------- backward memory


def _saved_bytes(fn):
    """Bytes of the tensors autograd keeps for the backward while ``fn()`` runs (outside
    checkpointed regions, whose tensors are recomputed instead of kept)."""
    total = [0]

    def pack(tensor):
        total[0] += tensor.numel() * tensor.element_size()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        out = fn()
    return out, total[0]


@pytest.mark.parametrize("lights", [False, True], ids=["emission", "lights"])
def test_recomputed_chunks_give_the_same_gradients(monkeypatch, lights):
    # Many chunks (max_samples 500), skipping, early termination, shadows: the backward that
    # marches each chunk again equals the one that kept every chunk's intermediates.
    density = torch.zeros(12, 12, 12, dtype=torch.float64)
    density[3:8, 2:9, 4:10] = torch.rand(5, 7, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 3
    emission = (density[None] * 0.4).clone().requires_grad_()
    density.requires_grad_()
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, albedo=0.6 if lights else None)
    rays, _ = ray_batch(200, seed=5, dtype=torch.float64, spread=2.0)
    light = [tv.DirectionalLight([0.2, -0.3, -1.0], 1.5)] if lights else []

    def grads(recompute):
        policy = tv.PlacementPolicy(small_march_samples_per_cell=0.0, recompute_chunks_in_backward=recompute)
        out = tv.render(grid, rays, 0.05, lights=light, background=0.4, max_samples=500, shadow="exact",
                        policy=policy)
        loss = out.radiance.sum() + out.transmittance.sum() + 0.1 * out.depth.sum()
        return (out.radiance.detach(),) + torch.autograd.grad(loss, (density, emission))

    for a, b in zip(grads(True), grads(False)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_backward_keeps_per_ray_state_only(monkeypatch):
    # What autograd keeps for the backward does not grow with the samples per ray once a march
    # has several chunks: halving the step doubles the samples (and chunks), not the saved bytes.
    grid = smooth_grid(torch.float32, n=16, emission=True)
    density = grid.density.requires_grad_()
    rays, _ = ray_batch(400, seed=6, dtype=torch.float32, spread=2.0)

    def saved(step, recompute):
        policy = tv.PlacementPolicy(recompute_chunks_in_backward=recompute)
        return _saved_bytes(lambda: tv.render(grid, rays, step, max_samples=400, background=1.0, policy=policy))[1]

    # (Recomputing keeps the first and the last chunk: at most 2 max_samples samples.)
    coarse, fine = saved(0.02, True), saved(0.01, True)
    assert fine < 1.1 * coarse
    kept_coarse, kept_fine = saved(0.02, False), saved(0.01, False)
    assert kept_fine > 1.8 * kept_coarse and kept_fine > 5 * fine
    assert density.requires_grad


def test_no_recompute_without_a_graph(monkeypatch):
    # Grad mode on but nothing requiring grad: no graph, so no chunk is checkpointed (the first
    # checkpoint in a process costs seconds of imports, and its hooks cost every chunk).
    def refuse(*args, **kwargs):
        raise AssertionError("checkpoint used without a graph")

    monkeypatch.setattr(sys.modules["torchvol.march.integrate"], "checkpoint", refuse)
    grid = smooth_grid(torch.float32, n=16, emission=True)
    rays, _ = ray_batch(400, seed=6, dtype=torch.float32, spread=2.0)
    out = tv.render(grid, rays, 0.02, max_samples=1000, background=1.0)
    assert out.radiance.grad_fn is None
