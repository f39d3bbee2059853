"""render / transmittance with ``tolerance=ε``: the achieved relative RMS error stays within 2x of ε,
against converged references (float64, steps far below the chosen ones), on the scenes of the other
tests and on scenes the step rule never saw (an analytic field, a sparse blob grid, lights)."""
import pytest
import torch

import torchvol as tv
from conftest import random_rays
from torchvol.tolerance import relative_rms

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def smooth_medium(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2 - 1
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    density = 1.5 + torch.sin(2.1 * x + 0.3) * torch.cos(1.7 * y) + 0.8 * torch.exp(-3 * (x * x + z * z))
    emission = torch.stack([0.5 + 0.3 * torch.cos(2 * z + y), 0.4 + 0.2 * torch.rand(n, n, n, generator=g, dtype=torch.float64)])
    return tv.DenseGrid(density, BOUNDS, emission=emission)


def blob_medium(n=24):
    density = torch.zeros(n, n, n, dtype=torch.float64)
    emission = torch.zeros(1, n, n, n, dtype=torch.float64)
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2 - 1
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    r2 = (x - 0.2) ** 2 + (y + 0.1) ** 2 + z ** 2
    density[r2 < 0.3] = (4 * torch.exp(-4 * r2))[r2 < 0.3]
    emission[0][r2 < 0.3] = 1.0 + x[r2 < 0.3]
    return tv.DenseGrid(density, BOUNDS, emission=emission)


class Analytic:
    """A smooth field no step rule was tuned on."""

    bounds = torch.tensor(BOUNDS, dtype=torch.float64)
    channels, emission_mode, view_dependent = 1, "source", False

    def sample(self, points, directions):
        x, y, z = points.unbind(-1)
        density = 2.0 + 1.5 * torch.sin(3 * x + 1) * torch.cos(2 * y) + 2 * torch.exp(-5 * (x * x + y * y + z * z))
        return tv.Fields(density, (1.0 + 0.5 * torch.cos(4 * z + x))[:, None], None)


def rays(n=1500, seed=4):
    origins, directions = random_rays(n, torch.Generator().manual_seed(seed), spread=2.0)
    return tv.Rays(origins, directions)


SCENES = {"smooth grid": smooth_medium, "sparse blob": blob_medium, "analytic": Analytic}


@pytest.mark.parametrize("scene", list(SCENES))
@pytest.mark.parametrize("tolerance", [1e-3, 1e-4])
def test_render_reaches_the_tolerance(scene, tolerance):
    medium, batch = SCENES[scene](), rays()
    reference = tv.render(medium, batch, 0.0004, background=0.6, quadrature="simpson")
    out = tv.render(medium, batch, tolerance=tolerance, background=0.6)
    achieved = relative_rms(out.radiance, reference.radiance)
    assert tolerance / 8 < achieved < 2 * tolerance, (scene, achieved / tolerance)


@pytest.mark.parametrize("light", ["directional", "point"])
def test_render_with_lights_reaches_the_tolerance(light):
    grid = blob_medium()
    grid = tv.DenseGrid(grid.density, BOUNDS, albedo=0.7)
    lights = [tv.DirectionalLight([0.3, 0.2, -1.0], 2.0) if light == "directional" else tv.PointLight([0.2, 0.3, 2.5], 8.0)]
    batch = rays(600)
    reference = tv.render(grid, batch, 0.001, lights=lights, background=0.2, shadow="exact")
    for tolerance in (1e-2, 1e-3):
        out = tv.render(grid, batch, tolerance=tolerance, lights=lights, background=0.2, shadow="exact")
        achieved = relative_rms(out.radiance, reference.radiance)
        assert tolerance / 8 < achieved < 2 * tolerance, (light, achieved / tolerance)


@pytest.mark.parametrize("quadrature", ["midpoint", "simpson"])
def test_transmittance_reaches_the_tolerance(quadrature):
    medium, batch = Analytic(), rays()
    reference = tv.transmittance(medium, batch, step_size=0.0004, quadrature="simpson")
    for tolerance in (1e-4, 1e-6):
        got = tv.transmittance(medium, batch, tolerance=tolerance, quadrature=quadrature)
        achieved = relative_rms(got, reference)
        assert tolerance / 8 < achieved < 2 * tolerance, (quadrature, achieved / tolerance)


def test_the_reported_step_is_the_one_render_marches_with():
    grid, batch = smooth_medium(), rays(300)
    step = tv.tolerance_step(grid, batch, 1e-4, background=0.6)
    assert 0 < step < 0.5
    for a, b in zip(tv.render(grid, batch, tolerance=1e-4, background=0.6),
                    tv.render(grid, batch, step, background=0.6)):
        assert torch.equal(a, b)
    homogeneous = tv.DenseGrid(torch.full((4, 4, 4), 2.0, dtype=torch.float64), BOUNDS)
    assert tv.tolerance_step(homogeneous, batch, 1e-6) == 0.5  # exact at any step: the largest


@pytest.mark.parametrize("bad, error", [(0.0, ValueError), (1.0, ValueError), (-1e-3, ValueError), ("1e-3", TypeError),
                                        (True, TypeError)])
def test_bad_tolerances_raise(bad, error):
    with pytest.raises(error, match="tolerance must be a number in"):
        tv.render(smooth_medium(), rays(4), tolerance=bad)


def test_tolerance_is_for_quadrature_only():
    with pytest.raises(ValueError, match="tolerance is for the quadrature estimator"):
        tv.transmittance(smooth_medium(), rays(4), "ratio_tracking", tolerance=1e-3)


def test_with_lights_the_shadow_rays_take_the_chosen_step():
    # The step render marches with (camera and shadow rays alike) is tolerance_step's, whatever step_size says.
    grid = tv.DenseGrid(blob_medium().density, BOUNDS, albedo=0.7)
    lights, batch = [tv.DirectionalLight([0.3, 0.2, -1.0], 2.0)], rays(200)
    step = tv.tolerance_step(grid, batch, 1e-3, lights=lights, background=0.2, shadow="exact")
    expected = tv.render(grid, batch, step, lights=lights, background=0.2, shadow="exact")
    for step_size in (0.01, 0.2):
        got = tv.render(grid, batch, step_size, lights=lights, background=0.2, shadow="exact", tolerance=1e-3)
        assert torch.equal(got.radiance, expected.radiance)
