"""torchvol's single scattering against Mitsuba 3 (volpath, max_depth=2), an independent renderer.

Optional: skipped where Mitsuba is not installed (``pip install -e ".[mitsuba]"``); CI sets
TORCHVOL_REQUIRE_MITSUBA=1, under which a missing Mitsuba fails instead.
Both render the same pixels: torchvol averages its radiance over 8x8 rays per
pixel taken from Mitsuba's own sensor, Mitsuba averages random film positions
in the pixel (box filter). The Monte Carlo noise of Mitsuba's image is
estimated from several seeds, and torchvol's image must lie within it.
"""

import numpy as np
import pytest
import torch

import torchvol as tv

from conftest import skip_module_unless_mitsuba

skip_module_unless_mitsuba()
import mitsuba_reference  # noqa: E402

BOUNDS = [[-1.0, -0.8, -0.6], [1.0, 0.8, 1.0]]
CAMERA = {"origin": (0.5, -4.0, 1.6), "target": (0.0, 0.0, 0.2), "up": (0.0, 0.0, 1.0), "fov": 40.0, "width": 12, "height": 10}


def heterogeneous_density(seed=0, shape=(10, 12, 14)):
    """A smooth, lumpy medium with an empty corner, optical depths of a few units across."""
    generator = np.random.default_rng(seed)
    D, H, W = shape
    z, y, x = np.meshgrid(np.linspace(-1, 1, D), np.linspace(-1, 1, H), np.linspace(-1, 1, W), indexing="ij")
    density = 1.0 + 0.8 * np.sin(3 * x + 1.0) * np.cos(2 * y) + 2.5 * np.exp(-5 * ((x - 0.3) ** 2 + y**2 + (z + 0.2) ** 2))
    density += 0.3 * generator.random(shape)
    density[(x < -0.5) & (z > 0.4)] = 0.0
    return density


def torchvol_image(density, albedo, light, g, camera, samples_per_axis=8, step=0.01, **kwargs):
    origins, directions = mitsuba_reference.camera_rays(camera, samples_per_axis)
    rays = tv.Rays(torch.from_numpy(origins), torch.from_numpy(directions))
    grid = tv.DenseGrid(torch.from_numpy(density), BOUNDS, albedo=torch.tensor(albedo, dtype=torch.float64))
    if light["type"] == "directional":
        tv_light = tv.DirectionalLight(light["direction"], light["irradiance"])
    else:
        tv_light = tv.PointLight(light["position"], light["intensity"])
    out = tv.render(grid, rays, step, lights=[tv_light], phase=tv.HenyeyGreenstein(g), **kwargs)
    return out.radiance.mean(dim=2).numpy()  # (H, W, 3)


@pytest.mark.parametrize(
    "light, g",
    [
        ({"type": "directional", "direction": (0.4, 0.3, -1.0), "irradiance": (2.0, 1.5, 1.0)}, 0.6),  # forward
        ({"type": "directional", "direction": (-0.2, 0.9, -0.4), "irradiance": 3.0}, -0.5),  # back-scattering
        ({"type": "point", "position": (0.6, -1.5, 1.8), "intensity": (6.0, 5.0, 4.0)}, 0.4),
        ({"type": "point", "position": (0.1, 0.0, 0.3), "intensity": 1.5}, -0.3),  # light inside the medium
    ],
    ids=["directional-forward", "directional-back", "point-forward", "point-inside-back"],
)
def test_single_scattering_matches_mitsuba_within_its_noise(light, g):
    density = heterogeneous_density()
    albedo = (0.9, 0.7, 0.5)
    mean, se = mitsuba_reference.noise_estimate(density, BOUNDS, albedo, light, g, CAMERA, spp=256, seeds=range(12))
    ours = torchvol_image(density, albedo, light, g, CAMERA)
    lit = mean > 1e-3 * mean.max()
    z = (ours - mean)[lit] / np.maximum(se[lit], 1e-12)
    # Pooled over pixels, (ours - mitsuba) / se is a unit normal if the only difference is Mitsuba's noise
    # (plus the 8x8 pixel quadrature and the step, both far below it): its mean square is ~1.
    assert np.mean(z**2) < 2.0, np.mean(z**2)
    assert np.abs(z).max() < 6.0
    total_relative = (ours[lit].sum() - mean[lit].sum()) / mean[lit].sum()
    total_se = np.sqrt((se[lit] ** 2).sum()) / mean[lit].sum()
    assert abs(total_relative) < 4 * total_se + 2e-3, (total_relative, total_se)


def test_light_volume_also_matches_mitsuba():
    density = heterogeneous_density(seed=1)
    light = {"type": "directional", "direction": (0.3, -0.2, -1.0), "irradiance": 2.0}
    mean, se = mitsuba_reference.noise_estimate(density, BOUNDS, 0.8, light, 0.3, CAMERA, spp=256, seeds=range(12))
    ours = torchvol_image(density, (0.8, 0.8, 0.8), light, 0.3, CAMERA, shadow="volume", light_volume_spacing=0.05)
    lit = mean > 1e-3 * mean.max()
    z = (ours - mean)[lit] / np.maximum(se[lit], 1e-12)
    assert np.mean(z**2) < 2.0, np.mean(z**2)
