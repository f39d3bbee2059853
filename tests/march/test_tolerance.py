"""render / transmittance with ``tolerance=ε``: the achieved relative RMS error stays within 2x of ε,
against converged references (float64, steps far below the chosen ones), on the scenes of the other
tests and on scenes the step rule never saw (an analytic field, a sparse blob grid, lights)."""
import pytest
import torch

import torchvol as tv
from conftest import random_rays
from torchvol.march.tolerance import relative_rms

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


def light_of(kind):
    return tv.DirectionalLight([0.3, 0.2, -1.0], 2.0) if kind == "directional" else tv.PointLight([0.2, 0.3, 2.5], 8.0)


@pytest.mark.parametrize("light", ["directional", "point"])
@pytest.mark.parametrize("shadow", ["exact", "volume", "auto"])
def test_render_with_lights_reaches_the_tolerance(light, shadow):
    """Shadow rays and light volumes alike (the pilot measures the method the answer uses: a light
    volume's error is its own, not the shadow rays')."""
    grid = blob_medium()
    grid = tv.DenseGrid(grid.density, BOUNDS, albedo=0.7)
    lights = [light_of(light)]
    batch = rays(600)
    reference = tv.render(grid, batch, 0.001, lights=lights, background=0.2, shadow="exact")
    for tolerance in (1e-2, 1e-3):
        out = tv.render(grid, batch, tolerance=tolerance, lights=lights, background=0.2, shadow=shadow)
        achieved = relative_rms(out.radiance, reference.radiance)
        assert tolerance / 8 < achieved < 2 * tolerance, (light, shadow, achieved / tolerance)


def test_shadows_are_no_finer_than_the_image_needs():
    """An optically thin, smooth medium: the shadows' error is small, so their resolution is coarser
    than the camera's (each pass gets the accuracy the image needs), and the image still reaches ε."""
    n = 16
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2 - 1
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    density = 0.2 + 0.15 * torch.sin(3 * x) * torch.cos(2 * y + z)
    grid = tv.DenseGrid(density, BOUNDS, albedo=0.9)
    lights, batch = [light_of("point")], rays(600)
    reference = tv.render(grid, batch, 0.001, lights=lights, background=0.2, shadow="exact")
    for shadow in ("exact", "volume"):
        steps = tv.tolerance_steps(grid, batch, 1e-3, lights=lights, background=0.2, shadow=shadow)
        assert steps.shadow == (shadow,)
        assert (steps.shadow_step if shadow == "exact" else steps.light_volume_spacing) > steps.step
        out = tv.render(grid, batch, tolerance=1e-3, lights=lights, background=0.2, shadow=shadow)
        assert 1e-3 / 8 < relative_rms(out.radiance, reference.radiance) < 2e-3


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


@pytest.mark.parametrize("given", [{}, {"shadow_step": 0.05}, {"light_volume_spacing": 0.1}])
def test_with_lights_render_marches_with_tolerance_steps(given):
    """render(tolerance=) is the render at tolerance_steps' steps, whatever step_size says; a given
    shadow_step or light_volume_spacing is kept (the camera's step then is the only one chosen)."""
    grid = tv.DenseGrid(blob_medium().density, BOUNDS, albedo=0.7)
    lights, batch = [tv.DirectionalLight([0.3, 0.2, -1.0], 2.0), light_of("point")], rays(200)
    steps = tv.tolerance_steps(grid, batch, 1e-3, lights=lights, background=0.2, **given)
    assert steps.step == tv.tolerance_step(grid, batch, 1e-3, lights=lights, background=0.2, **given)
    if given:
        assert steps.shadow == "auto"
        assert steps.shadow_step == given.get("shadow_step", steps.step)
        if "light_volume_spacing" in given:
            assert steps.light_volume_spacing == given["light_volume_spacing"]
    else:
        assert isinstance(steps.shadow, tuple) and set(steps.shadow) <= {"exact", "volume"}
    expected = tv.render(grid, batch, steps.step, lights=lights, background=0.2, shadow=steps.shadow,
                         shadow_step=steps.shadow_step, light_volume_spacing=steps.light_volume_spacing)
    for step_size in (0.01, 0.2):
        got = tv.render(grid, batch, step_size, lights=lights, background=0.2, tolerance=1e-3, **given)
        assert torch.equal(got.radiance, expected.radiance)


def test_shadow_modes_per_light_and_their_errors():
    grid = tv.DenseGrid(blob_medium().density, BOUNDS, albedo=0.7)
    lights, batch = [light_of("directional"), light_of("point")], rays(50)
    mixed = tv.render(grid, batch, 0.05, lights=lights, shadow=("volume", "exact")).radiance
    parts = [tv.render(grid, batch, 0.05, lights=[light], shadow=mode).radiance
             for light, mode in zip(lights, ("volume", "exact"))]
    torch.testing.assert_close(mixed, parts[0] + parts[1], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"one of \('auto', 'exact', 'volume'\) per light \(2\)"):
        tv.render(grid, batch, 0.05, lights=lights, shadow=("exact",))
    with pytest.raises(ValueError, match="shadow must be one of"):
        tv.render(grid, batch, 0.05, lights=lights, shadow="soft")
    with pytest.raises(TypeError, match="shadow must be one of"):
        tv.render(grid, batch, 0.05, lights=lights, shadow=3)


def _power_law_march(steps, coefficient, extra=lambda h: 0.0):
    """A march whose value is 1 + c h^2 (+ extra(h)) on every ray, noting the steps it was asked for."""
    def march(index, h):
        steps.append(h)
        return torch.full((len(index), 1), 1.0 + coefficient * h * h + extra(h), dtype=torch.float64)

    return march


def test_the_pilot_goes_from_coarse_to_fine_only_as_far_as_the_tolerance_needs():
    """Richardson on a pure power law (order 2): the step meets the budget exactly; a loose ε
    marches 4, 2 and 1 cells only, a tight one halves on until the step is no more than 2x below
    the finest marched, and changes that do not shrink at the predicted rate refine as well."""
    from torchvol.march.tolerance import step_for_tolerance

    SAFETY = tv.PlacementPolicy().tolerance_safety

    grid = smooth_medium()  # 16³ over [-1, 1]³: cells of 0.125
    batch = rays(64)
    origins, directions = batch.origins.reshape(-1, 3), batch.directions.reshape(-1, 3)
    cell, c = 0.125, 0.01
    t_near, t_far = tv.ops.ray_box_intersect(origins, directions, grid.bounds)
    hit_share = float((t_far > t_near).double().mean())  # (rays that miss have no error)
    for tolerance, finest in ((1e-3, cell), (1e-6, cell / 4)):
        steps = []
        step = step_for_tolerance(grid, origins, directions, tolerance, 2, _power_law_march(steps, c),
                                  lambda index: torch.ones(len(index), 1, dtype=torch.float64))
        assert steps[:3] == [4 * cell, 2 * cell, cell] and min(steps) == pytest.approx(finest)
        assert hit_share ** 0.5 * c * step ** 2 == pytest.approx(SAFETY * tolerance, rel=1e-3)  # (values ~1)
        assert step >= min(steps) / 2 or min(steps) == pytest.approx(cell / 4)
    # Changes that shrink slower than order 2 predicts (a √h term): refined down to a quarter cell.
    steps = []
    step_for_tolerance(grid, origins, directions, 1e-2, 2, _power_law_march(steps, 0.0, extra=lambda h: 0.05 * h ** 0.5))
    assert min(steps) == pytest.approx(cell / 4)
