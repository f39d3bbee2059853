"""The medium protocol: fields that are no DenseGrid render through the same path.

Truth no one tuned: a protocol-only view of a DenseGrid must render exactly what the grid
renders (its fields are the same function), view-dependent emission has a closed form in a
homogeneous slab, and an MLP field is checked by gradcheck in float64.
"""

import pytest
import torch
from torch import nn

import torchvol as tv
from conftest import random_rays

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
FULL_MARCH = dict(skip_empty=False, stop_transmittance=0.0)
ALWAYS_TRACK = tv.PlacementPolicy(small_march_samples_per_cell=0.0)


def blob_grid(n=16, albedo=None, seed=0):
    """A DenseGrid exactly 0 outside a blob (so skipping acts), float64, with 2 emission channels."""
    g = torch.Generator().manual_seed(seed)
    density = torch.zeros(n, n, n, dtype=torch.float64)
    emission = torch.zeros(2, n, n, n, dtype=torch.float64)
    density[4:10, 5:11, 3:9] = torch.rand(6, 6, 6, generator=g, dtype=torch.float64) * 3 + 0.5
    emission[:, 4:10, 5:11, 3:9] = torch.rand(2, 6, 6, 6, generator=g, dtype=torch.float64)
    return tv.DenseGrid(density, BOUNDS, emission=emission, albedo=albedo)


class ProtocolView:
    """Only the required members of tv.Medium, answered by a DenseGrid: no bounds, no voxels."""

    def __init__(self, grid, scatters=False):
        self.grid, self.bounds = grid, grid.bounds
        self.channels, self.emission_mode = grid.channels, grid.emission_mode
        self.scatters = scatters
        self.seen_directions = []

    def sample(self, points, directions):
        self.seen_directions.append(directions)
        return self.grid.sample(points)


class BoundedView(ProtocolView):
    """... and the grid's coarse bounds: a medium with bounds_grid but no voxel_fields."""

    def bounds_grid(self, cell_size, threshold):
        return self.grid.bounds_grid(cell_size, threshold)


def camera_rays(n=120, seed=3):
    origins, directions = random_rays(n, torch.Generator().manual_seed(seed), spread=2.0)
    return tv.Rays(origins, directions)


def test_protocol_view_renders_what_the_grid_renders():
    grid = blob_grid()
    rays = camera_rays()
    expected = tv.render(grid, rays, 0.05, background=[0.3, 0.6], **FULL_MARCH)
    view = ProtocolView(grid)
    assert isinstance(view, tv.Medium)
    got = tv.render(view, rays, 0.05, background=[0.3, 0.6])  # no bounds: a full march
    for a, b in zip(expected, got):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-14)
    # view-dependent by default: every lookup got the directions of its points' rays
    assert all(d is not None and d.shape[-1] == 3 for d in view.seen_directions)


@pytest.mark.parametrize("shadow", ["exact", "volume"])
def test_protocol_view_scatters_like_the_grid(shadow):
    grid = blob_grid(albedo=torch.tensor([0.7, 0.4], dtype=torch.float64))
    rays = camera_rays(80)
    lights = [tv.DirectionalLight([0.3, 0.2, -1.0], [1.0, 0.5]), tv.PointLight([0.2, 0.1, 2.5], 4.0)]
    settings = dict(lights=lights, phase=tv.HenyeyGreenstein(0.3), background=0.2, shadow=shadow,
                    light_volume_spacing=0.1)
    expected = tv.render(grid, rays, 0.05, **settings, **FULL_MARCH)
    got = tv.render(ProtocolView(grid, scatters=True), rays, 0.05, **settings)
    torch.testing.assert_close(got.radiance, expected.radiance, rtol=1e-12, atol=1e-13)


def test_a_medium_with_bounds_skips_and_tracks():
    grid = blob_grid()
    rays = camera_rays()
    view = BoundedView(grid)
    full = tv.render(grid, rays, 0.05, background=0.5, **FULL_MARCH)
    skipped = tv.render(view, rays, 0.05, background=0.5, policy=ALWAYS_TRACK)
    torch.testing.assert_close(skipped.radiance, full.radiance, rtol=1e-12, atol=1e-13)
    tracker = tv.MajorantGrid(view)
    assert tracker.occupied_fraction < 0.5
    kept = tv.functional.place_intervals(view, rays.origins, rays.directions,
                                         *tv.functional.clip_rays(rays.origins, rays.directions, view.bounds), 0.05,
                                         majorant=tracker)
    every = tv.functional.place_intervals(view, rays.origins, rays.directions,
                                          *tv.functional.clip_rays(rays.origins, rays.directions, view.bounds), 0.05,
                                          skip_empty=False)
    assert int(kept.offsets[-1]) < 0.6 * int(every.offsets[-1])
    # Ratio tracking walks the medium's own bounds: the grid's walk, collision for collision.
    for estimator in ("ratio_tracking", "residual_ratio_tracking", "delta_tracking"):
        torch.testing.assert_close(tv.transmittance(view, rays, estimator, seed=1),
                                   tv.transmittance(grid, rays, estimator, seed=1), rtol=1e-13, atol=1e-14)


def test_view_dependent_emission_in_a_homogeneous_slab():
    # σ constant, L_e(d) = 1 + d_z²: L = L_e(d) (1 - e^{-σ ℓ}) / σ exactly (any step).
    class Glow:
        bounds = torch.tensor(BOUNDS, dtype=torch.float64)
        channels, emission_mode = 1, "source"

        def sample(self, points, directions):
            density = torch.full(points.shape[:1], 1.5, dtype=points.dtype)
            return tv.Fields(density, (1.0 + directions[:, 2:3] ** 2), None)

    directions = torch.nn.functional.normalize(torch.tensor([[0.0, 0, 1], [0.3, 0, 1], [1.0, 0, 0], [0.2, 0.9, 0.3]],
                                                            dtype=torch.float64), dim=-1)
    origins = -3 * directions
    out = tv.render(Glow(), tv.Rays(origins, directions), 0.07)
    t_near, t_far = tv.ops.ray_box_intersect(origins, directions, Glow.bounds)
    length = t_far - t_near
    expected = (1 + directions[:, 2] ** 2) * -torch.expm1(-1.5 * length) / 1.5
    torch.testing.assert_close(out.radiance[:, 0], expected, rtol=1e-13, atol=1e-14)


class MLPField(nn.Module):
    """A tiny MLP medium: density from position, colour from position and view direction
    ("color" mode), albedo a learnt constant; exactly 0 (with 0 derivatives) outside a ball.
    A test can swap ``weights`` for gradcheck's inputs through ``override``."""

    def __init__(self, hidden=6, seed=0, radius=0.6):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        shapes = [(3, hidden), (hidden,), (hidden, 1), (1,), (6, hidden), (hidden,), (hidden, 2), (2,), (2,)]
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.randn(s, generator=g, dtype=torch.float64) * 0.7) for s in shapes])
        self.register_buffer("bounds", torch.tensor(BOUNDS, dtype=torch.float64))
        self.radius = radius
        self.channels, self.emission_mode, self.scatters, self.albedo_channels = 2, "color", True, 2
        self.override = None

    def sample(self, points, directions):
        w1, b1, w2, b2, v1, c1, v2, c2, albedo_logit = self.override or self.weights
        inside = (self.radius ** 2 - (points ** 2).sum(-1)).clamp_min(0.0)  # 0 outside the ball
        density = inside * (3.0 + torch.tanh(torch.tanh(points @ w1 + b1) @ w2 + b2)[:, 0])
        color = torch.sigmoid(torch.tanh(torch.cat([points, directions], dim=-1) @ v1 + c1) @ v2 + c2)
        albedo = torch.sigmoid(albedo_logit).expand(points.shape[0], -1)
        return tv.Fields(density, color, albedo)


@pytest.mark.parametrize("skipping", ["none", "occupancy estimate"])
def test_mlp_medium_gradcheck_with_lights(skipping):
    # Through every stage: view-dependent colour, a sun and a point light with exact shadows,
    # and skipping where an OccupancyGrid estimated from lookups says the field is empty.
    field = MLPField()
    rays = camera_rays(5, seed=4)
    lights = [tv.DirectionalLight([0.3, 0.2, -1.0], [1.0, 0.7]), tv.PointLight([0.1, 0.2, 2.0], 3.0)]
    occupancy = tv.OccupancyGrid(field, threshold=0.0, resolution=8) if skipping != "none" else None
    if occupancy is not None:
        assert 0.05 < occupancy.occupied_fraction < 0.6 and occupancy.estimated

    def outputs(*weights):
        field.override = weights
        out = tv.render(field, rays, 0.15, lights=lights, background=0.3, shadow="exact", majorant=occupancy,
                        policy=ALWAYS_TRACK)
        return out.radiance, out.transmittance, out.depth

    initial = [w.detach().clone().requires_grad_() for w in field.weights]
    assert torch.autograd.gradcheck(outputs, initial)
    # The estimate is right about this ball (occupied cells cover it): the values are the full march's.
    field.override = [w.detach() for w in initial]
    free = tv.render(field, rays, 0.15, lights=lights, background=0.3, shadow="exact")
    skipped = outputs(*initial)
    torch.testing.assert_close(skipped[0], free.radiance, rtol=1e-12, atol=1e-13)


def test_occupancy_estimate_of_a_field_without_bounds():
    field = MLPField(radius=0.5)
    occupancy = tv.OccupancyGrid(field, threshold=0.0, resolution=(8, 8, 8), samples_per_cell=16)
    # cells whose centre is well inside the ball are occupied, those well outside are not
    centres = (torch.arange(8, dtype=torch.float64) + 0.5) / 4 - 1
    z, y, x = torch.meshgrid(centres, centres, centres, indexing="ij")
    r = (x * x + y * y + z * z).sqrt()
    assert bool(occupancy.occupancy[r < 0.3].all()) and not bool(occupancy.occupancy[r > 0.5 + 0.22].any())
    with pytest.raises(ValueError, match="estimated by lookups"):
        tv.transmittance(field, camera_rays(4), "ratio_tracking", majorant=occupancy)
    with pytest.raises(TypeError, match="bounds_grid"):
        tv.MajorantGrid(field)


def test_a_field_that_is_not_a_medium_is_refused():
    class NoSample:
        bounds = torch.tensor(BOUNDS)
        channels, emission_mode = None, "source"

    with pytest.raises(TypeError, match=r"NoSample lacks \['sample'\]"):
        tv.render(NoSample(), camera_rays(2), 0.1)

    class Lies(ProtocolView):
        def sample(self, points, directions):
            return tv.Fields(self.grid.sample(points).density, None, None)

    lying = Lies(blob_grid(), scatters=True)
    with pytest.raises(ValueError, match="scatters is True but sample\\(\\) returned no albedo"):
        tv.render(lying, camera_rays(4), 0.1, lights=[tv.DirectionalLight([0.0, 0, -1], 1.0)])


class VoxelView(BoundedView):
    """... and the grid's voxels: skipping restores the skipped zeros' derivatives (torchvol.march.skipped)."""

    view_dependent = False

    def voxel_fields(self):
        return self.grid.voxel_fields()


def test_a_voxel_medium_that_is_no_dense_grid_gets_exact_skipped_gradients():
    # A zero density's derivative is not 0 (raising it dims what lies behind): with voxel_fields the
    # renderer restores it for any medium, not only DenseGrid, so its gradient is the full march's.
    grid = blob_grid()
    density = grid.density.clone().requires_grad_()
    view = VoxelView(tv.DenseGrid(density, BOUNDS, emission=grid.emission))
    rays = camera_rays()
    skipped = torch.autograd.grad(tv.render(view, rays, 0.05, background=0.5, policy=ALWAYS_TRACK).radiance.sum(),
                                  density)[0]
    full = torch.autograd.grad(tv.render(view.grid, rays, 0.05, background=0.5, **FULL_MARCH).radiance.sum(),
                               density)[0]
    assert float((full * (grid.density == 0)).abs().max()) > 0  # zero voxels do get gradient
    torch.testing.assert_close(skipped, full, rtol=1e-10, atol=1e-13)


def test_a_medium_that_declares_its_lookup_bytes_gets_incoherent_batches_reordered(monkeypatch):
    import sys

    grid = blob_grid()
    rays = camera_rays(400)
    view = ProtocolView(grid)
    march = sys.modules["torchvol.march.integrate"]
    orders = []
    real = march.coherent_order
    monkeypatch.setattr(march, "coherent_order", lambda *a: orders.append(1) or real(*a))
    plain = tv.render(view, rays, 0.05, background=0.5)
    assert not orders  # declares nothing: never reordered
    view.lookup_bytes = 1 << 30
    reordered = tv.render(view, rays, 0.05, background=0.5)
    assert orders  # (random rays: an incoherent batch)
    for a, b in zip(plain, reordered):
        assert torch.equal(a, b)  # rays are independent: the same bits in the caller's order


# --------------------------------------------------------------------------- review regressions


def test_occupancy_estimate_sees_view_dependent_emission():
    # A pure emitter visible only to rays travelling -z: the estimate looks from random directions.
    class OneWayGlow:
        bounds = torch.tensor(BOUNDS, dtype=torch.float64)
        channels, emission_mode = 1, "source"

        def sample(self, points, directions):
            density = torch.zeros(points.shape[0], dtype=points.dtype)
            return tv.Fields(density, (directions[:, 2:3] < -0.5).to(points.dtype), None)

    occupancy = tv.OccupancyGrid(OneWayGlow(), threshold=0.0, resolution=4, samples_per_cell=16)
    assert occupancy.occupied_fraction > 0.9
    rays = tv.Rays(torch.tensor([[0.1, 0.2, 3.0]], dtype=torch.float64), torch.tensor([[0.0, 0, -1]], dtype=torch.float64))
    free = tv.render(OneWayGlow(), rays, 0.1)
    skipped = tv.render(OneWayGlow(), rays, 0.1, majorant=occupancy)
    torch.testing.assert_close(skipped.radiance, free.radiance)
    assert float(free.radiance) > 1.9  # 2 units of path emitting 1 per unit


def test_a_reused_majorant_of_another_box_is_refused():
    grid = blob_grid()
    tracker = tv.MajorantGrid(grid)
    moved = tv.DenseGrid(grid.density, [[-1.0, -1, -1], [2.0, 2, 2]], emission=grid.emission)
    with pytest.raises(ValueError, match="in the box"):
        tv.render(moved, camera_rays(4), 0.1, majorant=tracker)


def test_view_dependent_voxel_colour_medium_gets_directions_in_the_skipped_backward():
    class ColourVoxels(VoxelView):
        view_dependent = True  # (asks for directions; the voxel colour ignores them)

        def sample(self, points, directions):
            assert directions is not None and directions.shape == points.shape
            return self.grid.sample(points)

    density, colour = blob_grid().density.clone().requires_grad_(), torch.rand(2, 16, 16, 16, dtype=torch.float64)
    medium = ColourVoxels(tv.DenseGrid(density, BOUNDS, emission=colour, emission_mode="color"))
    rays = camera_rays(40)
    got = torch.autograd.grad(tv.render(medium, rays, 0.05, policy=ALWAYS_TRACK).radiance.sum(), density)[0]
    full = torch.autograd.grad(tv.render(medium.grid, rays, 0.05, **FULL_MARCH).radiance.sum(), density)[0]
    torch.testing.assert_close(got, full, rtol=1e-10, atol=1e-13)


def test_albedo_channels_are_learnt_from_a_lookup_when_not_declared():
    grid = blob_grid(albedo=torch.tensor([0.7, 0.4], dtype=torch.float64))
    view = ProtocolView(tv.DenseGrid(grid.density, BOUNDS, albedo=grid.albedo), scatters=True)
    light = [tv.DirectionalLight([0.3, 0.2, -1.0], 1.0)]  # one channel, broadcast to the albedo's two
    out = tv.render(view, camera_rays(8), 0.1, lights=light)
    expected = tv.render(view.grid, camera_rays(8), 0.1, lights=light, **FULL_MARCH)
    assert out.radiance.shape == (8, 2)
    torch.testing.assert_close(out.radiance, expected.radiance, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("emission, message", [(lambda p: torch.ones(p.shape[0], 3, dtype=p.dtype), r"emission of shape"),
                                               (lambda p: torch.ones(p.shape[0], dtype=p.dtype), None)])
def test_emission_shapes_are_checked(emission, message):
    class Field:
        bounds = torch.tensor(BOUNDS, dtype=torch.float64)
        channels, emission_mode, view_dependent = 2, "source", False

        def sample(self, points, directions):
            return tv.Fields(torch.ones(points.shape[0], dtype=points.dtype), emission(points), None)

    if message is None:  # (P,): one channel, broadcast to the two
        assert tv.render(Field(), camera_rays(4), 0.1).radiance.shape == (4, 2)
    else:
        with pytest.raises(ValueError, match=message):
            tv.render(Field(), camera_rays(4), 0.1)


@pytest.mark.parametrize("bounds", [torch.zeros(3, 2), torch.zeros(6), [[0.0] * 3, [1.0] * 3], torch.zeros(2, 3, dtype=torch.long)])
def test_bad_bounds_of_a_medium_raise(bounds):
    class Field:
        channels, emission_mode = None, "source"

        def sample(self, points, directions):
            return tv.Fields(torch.ones(points.shape[0]), None, None)

    field = Field()
    field.bounds = bounds
    with pytest.raises(TypeError, match=r"grid.bounds must be a floating \(2, 3\) tensor"):
        tv.render(field, camera_rays(2), 0.1)
