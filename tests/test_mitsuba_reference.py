"""Self-checks of the Mitsuba 3 single-scattering reference harness (tests/mitsuba_reference.py).

These check the harness's conventions against independent numpy code; they do not involve
torchvol.  Skipped when mitsuba is not installed (failed under TORCHVOL_REQUIRE_MITSUBA=1, as in CI).  Sizes are tiny (a few x 10^5 samples).
"""

import numpy as np
import pytest

from conftest import skip_module_unless_mitsuba

skip_module_unless_mitsuba()
import mitsuba as mi  # noqa: E402
import mitsuba_reference as mr  # noqa: E402

BOUNDS = np.array([[-1.0, -0.5, -0.75], [1.0, 0.5, 1.25]])


# --------------------------------------------------------------------------------------------
# independent numpy reference
# --------------------------------------------------------------------------------------------


def trilinear_cell_centred(density, bounds, points):
    """sigma_t at world points: density[k, j, i] at cell centres, clamped to the border cells."""
    density = np.asarray(density, np.float64)
    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    res = np.array(density.shape[::-1])  # (W, H, D) = cells along (x, y, z)
    u = (np.asarray(points, np.float64) - lo) / (hi - lo) * res - 0.5
    u = np.clip(u, 0.0, res - 1)
    i0 = np.clip(np.floor(u).astype(np.int64), 0, np.maximum(res - 2, 0))
    f = u - i0
    i1 = np.minimum(i0 + 1, res - 1)
    out = np.zeros(u.shape[:-1])
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                w = (np.where(dx, f[..., 0], 1 - f[..., 0]) * np.where(dy, f[..., 1], 1 - f[..., 1])
                     * np.where(dz, f[..., 2], 1 - f[..., 2]))
                ix = np.where(dx, i1[..., 0], i0[..., 0])
                iy = np.where(dy, i1[..., 1], i0[..., 1])
                iz = np.where(dz, i1[..., 2], i0[..., 2])
                out += w * density[iz, iy, ix]
    return out


def slab(origins, directions, lo, hi):
    """Entry/exit distances (t0 <= t1, t0 >= 0) of rays with the box; t1 < t0 for a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / directions
        a = (lo - origins) * inv
        b = (hi - origins) * inv
    t0 = np.nanmax(np.minimum(a, b), axis=-1)
    t1 = np.nanmin(np.maximum(a, b), axis=-1)
    return np.maximum(t0, 0.0), t1


def hg(g, cos_theta):
    """Henyey-Greenstein with cos_theta = cos(light travel direction, scattered direction)."""
    return (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * cos_theta) ** 1.5)


def numpy_single_scattering(density, bounds, albedo, light, g, origins, directions, n_cam=96, n_light=48):
    """Single-scattered radiance along each ray by nested midpoint quadrature.  Returns (..., 3)."""
    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    o = origins.reshape(-1, 3)
    d = directions.reshape(-1, 3)
    t0, t1 = slab(o, d, lo, hi)
    length = np.clip(t1 - t0, 0, None)
    dt = length / n_cam
    t = t0[:, None] + (np.arange(n_cam) + 0.5)[None, :] * dt[:, None]  # (R, n_cam)
    x = o[:, None, :] + t[..., None] * d[:, None, :]
    sigma = trilinear_cell_centred(density, bounds, x)
    tau = np.cumsum(sigma, axis=1) * dt[:, None] - 0.5 * sigma * dt[:, None]
    t_cam = np.exp(-tau)

    if light["type"] == "directional":
        w = np.asarray(light["direction"], np.float64)
        w = w / np.linalg.norm(w)
        to_light = np.broadcast_to(-w, x.shape)
        travel = np.broadcast_to(w, x.shape)
        _, s_exit = slab(x.reshape(-1, 3), to_light.reshape(-1, 3), lo, hi)
        s_max = np.clip(s_exit, 0, None).reshape(x.shape[:-1])
        power = np.asarray(light["irradiance"], np.float64) * np.ones(3)
        falloff = np.ones(x.shape[:-1])
    else:
        p = np.asarray(light["position"], np.float64)
        v = p - x
        r = np.linalg.norm(v, axis=-1)
        to_light = v / r[..., None]
        travel = -to_light
        _, s_exit = slab(x.reshape(-1, 3), to_light.reshape(-1, 3), lo, hi)
        s_max = np.minimum(np.clip(s_exit, 0, None).reshape(x.shape[:-1]), r)
        power = np.asarray(light["intensity"], np.float64) * np.ones(3)
        falloff = 1.0 / r**2
    ds = s_max / n_light
    s = (np.arange(n_light) + 0.5) * ds[..., None]  # (R, n_cam, n_light)
    y = x[:, :, None, :] + s[..., None] * to_light[:, :, None, :]
    tau_light = trilinear_cell_centred(density, bounds, y).sum(axis=-1) * ds
    cos_theta = np.sum(travel * -d[:, None, :], axis=-1)
    integrand = sigma * t_cam * np.exp(-tau_light) * falloff * hg(g, cos_theta)
    radiance = (integrand * dt[:, None]).sum(axis=1)
    out = radiance[:, None] * power[None, :] * np.asarray(albedo, np.float64) * np.ones(3)
    return out.reshape(origins.shape[:-1] + (3,))


def interaction(p):
    it = mi.Interaction3f()
    it.p = mi.Point3f(*map(float, p))
    return it


def smooth_density(shape=(5, 6, 7)):
    D, H, W = shape
    k, j, i = np.meshgrid(np.arange(D), np.arange(H), np.arange(W), indexing="ij")
    return 0.6 + 1.2 * (i / (W - 1)) + 0.5 * np.sin(1.3 * j + 0.4) * np.cos(0.9 * k) ** 2


# --------------------------------------------------------------------------------------------
# (1) grid lookup convention, zero outside the box
# --------------------------------------------------------------------------------------------


def test_gridvolume_eval_matches_cell_centred_trilinear():
    density = smooth_density((3, 4, 5)) + np.random.default_rng(1).uniform(0, 0.5, (3, 4, 5))
    medium = mi.load_dict(mr.scene_dict(density, BOUNDS, 0.5, {"type": "point", "position": (0, 0, 3), "intensity": 1},
                                        0.0, {"origin": (0, -5, 0), "target": (0, 0, 0), "up": (0, 0, 1), "fov": 30,
                                              "width": 4, "height": 4})["medium"]["sigma_t"])
    lo, hi = BOUNDS
    rng = np.random.default_rng(0)
    points = [lo + rng.uniform(0, 1, 3) * (hi - lo) for _ in range(20)]
    eps = 1e-5
    for axis in range(3):  # points just inside / on each face, and at the corners
        for side, value in ((0, lo[axis] + eps), (1, hi[axis] - eps), (0, lo[axis]), (1, hi[axis])):
            p = lo + rng.uniform(0, 1, 3) * (hi - lo)
            p[axis] = value
            points.append(p)
    points += [lo, hi, lo + eps, hi - eps]
    # cell centres reproduce the data exactly (x = last axis)
    cell = (hi - lo) / np.array(density.shape[::-1])
    for (k, j, i) in [(0, 0, 0), (2, 3, 4), (1, 2, 0), (0, 3, 2)]:
        points.append(lo + (np.array([i, j, k]) + 0.5) * cell)
    points = np.array(points)
    got = np.array([medium.eval_1(interaction(p)) for p in points])
    np.testing.assert_allclose(got, trilinear_cell_centred(density, BOUNDS, points), rtol=2e-6, atol=2e-6)
    for idx, (k, j, i) in enumerate([(0, 0, 0), (2, 3, 4), (1, 2, 0), (0, 3, 2)]):
        assert got[len(points) - 4 + idx] == pytest.approx(density[k, j, i], rel=1e-6)
    # an axis-order mistake would be visible: the data are not symmetric under x <-> z
    assert not np.allclose(trilinear_cell_centred(density, BOUNDS, points),
                           trilinear_cell_centred(density.transpose(2, 1, 0), BOUNDS, points), atol=1e-3)


def test_medium_is_zero_outside_the_box():
    # The box sits in the right part of the image; the left columns' rays miss it by a margin.
    camera = {"origin": (-1.5, -6.0, 0.25), "target": (-1.5, 0.0, 0.25), "up": (0, 0, 1), "fov": 40,
              "width": 16, "height": 16}
    density = np.full((2, 3, 4), 3.0)
    light = {"type": "directional", "direction": (0.3, 0.2, -1.0), "irradiance": 2.0}
    image = mr.render_single_scattering(density, BOUNDS, 0.9, light, 0.2, camera, spp=64, seed=3)
    # dense film positions over each pixel, including its border
    fine = 9
    u = np.linspace(0, 1, fine)
    x = (np.arange(16)[:, None] + u[None, :]) / 16  # (W, fine)
    y = (np.arange(16)[:, None] + u[None, :]) / 16  # (H, fine)
    pos = np.empty((16, 16, fine, fine, 2))
    pos[..., 0] = x[None, :, None, :]
    pos[..., 1] = y[:, None, :, None]
    o, d = mr.film_rays(camera, pos.reshape(16, 16, fine * fine, 2))
    t0, t1 = slab(o, d, BOUNDS[0] - 0.05, BOUNDS[1] + 0.05)  # miss even a slightly enlarged box
    miss = (t1 < t0).all(axis=-1)
    hit = (slab(o, d, BOUNDS[0], BOUNDS[1])[1] > slab(o, d, BOUNDS[0], BOUNDS[1])[0] + 0.1).all(axis=-1)
    assert miss.sum() >= 40 and hit.sum() >= 20
    assert np.all(image[miss] == 0.0)
    assert np.all(image[hit] > 0.0)
    # the clamped grid lookup itself is non-zero outside the box: the zero comes from the medium's
    # bounding box and the null-BSDF cube it is the interior of
    volume = mi.load_dict(mr.scene_dict(density, BOUNDS, 0.9, light, 0.2, camera)["medium"]["sigma_t"])
    assert volume.eval_1(interaction((-3.0, 0.0, 0.25))) == pytest.approx(3.0)


# --------------------------------------------------------------------------------------------
# (2) camera rays
# --------------------------------------------------------------------------------------------


def test_camera_rays_centre_orientation_and_fov():
    origin, target, up = np.array([0.3, -4.0, 1.5]), np.array([0.1, 0.2, 0.0]), np.array([0.0, 0.2, 1.0])
    camera = {"origin": origin, "target": target, "up": up, "fov": 35.0, "width": 15, "height": 9}
    o, d = mr.camera_rays(camera, 1)
    assert o.shape == d.shape == (9, 15, 1, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    forward = (target - origin) / np.linalg.norm(target - origin)
    # centre pixel's central ray (film position (0.5, 0.5)) goes through the target
    oc, dc = o[4, 7, 0], d[4, 7, 0]
    np.testing.assert_allclose(dc, forward, atol=1e-6)
    closest = oc + np.dot(target - oc, dc) * dc
    np.testing.assert_allclose(closest, target, atol=1e-5)
    # origins lie on the near plane (near_clip 0.01 along the optical axis)
    np.testing.assert_allclose(((o - origin) @ forward), 0.01, rtol=1e-4)
    # row 0 = top (towards up), column 0 = left (towards cross(up, forward))
    up_perp = up - np.dot(up, forward) * forward
    right = np.cross(forward, up_perp)
    assert np.all(d[0, :, 0] @ up_perp > 0) and np.all(d[-1, :, 0] @ up_perp < 0)
    assert np.all(d[:, 0, 0] @ right < 0) and np.all(d[:, -1, 0] @ right > 0)
    assert np.all(np.diff(d[:, 7, 0] @ up_perp) < 0) and np.all(np.diff(d[4, :, 0] @ right) > 0)
    # horizontal fov between the left and right film edges, vertical extent from the aspect
    _, edges = mr.film_rays(camera, np.array([[0.0, 0.5], [1.0, 0.5], [0.5, 0.0], [0.5, 1.0]]))
    fov = np.degrees(np.arccos(np.clip(edges[0] @ edges[1], -1, 1)))
    assert fov == pytest.approx(35.0, abs=1e-4)
    tan_y = np.tan(np.arccos(np.clip(edges[2] @ forward, -1, 1)))
    assert tan_y == pytest.approx(np.tan(np.radians(35.0) / 2) * 9 / 15, rel=1e-5)
    # stratified samples: S = n^2, sample a*n+b at ((col + (b+.5)/n)/W, (row + (a+.5)/n)/H)
    o3, d3 = mr.camera_rays(camera, 3)
    assert d3.shape == (9, 15, 9, 3)
    np.testing.assert_allclose(d3[4, 7, 4], dc, atol=1e-6)  # middle sample = pixel centre
    _, expect = mr.film_rays(camera, np.array([[(7 + 2.5 / 3) / 15, (4 + 0.5 / 3) / 9]]))
    np.testing.assert_allclose(d3[4, 7, 2], expect[0], atol=1e-7)


# --------------------------------------------------------------------------------------------
# (3) noise estimate, linearity in the light
# --------------------------------------------------------------------------------------------

TOP_LIGHT = {"type": "directional", "direction": (0.0, 0.0, -1.0), "irradiance": 1.5}
SIDE_CAMERA = {"origin": (0.0, -5.0, 1.0), "target": (0.0, 0.0, 0.25), "up": (0, 0, 1), "fov": 30,
               "width": 16, "height": 16}


def test_noise_estimate_and_linearity_homogeneous_box_lit_from_above():
    density = np.full((3, 4, 5), 1.2)
    args = (density, BOUNDS, 0.8, TOP_LIGHT, 0.3, SIDE_CAMERA)
    mean, se = mr.noise_estimate(*args, spp=64, seeds=(0, 1, 2, 3))
    assert mean.shape == se.shape == (16, 16, 3)
    lit = mean[..., 0] > 0
    assert lit.sum() > 100 and np.all(se[lit] > 0)
    # grey medium and light: the three channels are identical
    np.testing.assert_array_equal(mean[..., 0], mean[..., 2])
    # independent renders scatter around the mean as the standard error says: for a fifth seed,
    # var(x - mean) = sigma^2 (1 + 1/4) with sigma^2 = 4 se^2 -> E[(x - mean)^2] = 5 se^2
    x = mr.render_single_scattering(*args, spp=64, seed=4)
    ratio = np.mean((x - mean)[lit, 0] ** 2) / np.mean(5 * se[lit, 0] ** 2)
    assert 0.6 < ratio < 1.6, ratio
    # the default two-seed estimate: renders differ, and agree within their noise
    m2, se2 = mr.noise_estimate(*args, spp=64)
    a = mr.render_single_scattering(*args, spp=64, seed=0)
    b = mr.render_single_scattering(*args, spp=64, seed=1)
    assert not np.array_equal(a, b)
    np.testing.assert_allclose(m2, (a + b) / 2, rtol=1e-12)
    np.testing.assert_allclose(se2, np.abs(a - b) / 2, rtol=1e-12, atol=1e-15)
    z2 = np.mean(((a - b)[lit, 0]) ** 2 / (4 * se[lit, 0] ** 2 * 2))  # vs the 4-seed noise level
    assert 0.6 < z2 < 1.6, z2
    # same seed -> identical image; doubling the irradiance doubles it (same random numbers)
    np.testing.assert_array_equal(mr.render_single_scattering(*args, spp=64, seed=0), a)
    bright = dict(TOP_LIGHT, irradiance=3.0)
    a2 = mr.render_single_scattering(density, BOUNDS, 0.8, bright, 0.3, SIDE_CAMERA, spp=64, seed=0)
    np.testing.assert_allclose(a2, 2 * a, rtol=1e-6, atol=0)
    # "direction" is where the light travels: lit from above, the top of the box (upper image rows)
    # is brighter than its bottom; a light travelling upwards reverses that
    assert mean[3:6, 3:13, 0].mean() > 2 * mean[10:13, 3:13, 0].mean()
    upwards = dict(TOP_LIGHT, direction=(0.0, 0.0, 1.0))
    c = mr.render_single_scattering(density, BOUNDS, 0.8, upwards, 0.3, SIDE_CAMERA, spp=64, seed=0)
    assert c[10:13, 3:13, 0].mean() > 2 * c[3:6, 3:13, 0].mean()
    # an RGB irradiance scales the channels independently
    rgb = dict(TOP_LIGHT, irradiance=(1.5, 3.0, 0.75))
    argb = mr.render_single_scattering(density, BOUNDS, 0.8, rgb, 0.3, SIDE_CAMERA, spp=64, seed=0)
    np.testing.assert_allclose(argb, a * np.array([1.0, 2.0, 0.5]), rtol=1e-6, atol=0)


# --------------------------------------------------------------------------------------------
# (4) end to end: Mitsuba vs numpy single scattering along the harness's camera rays
# --------------------------------------------------------------------------------------------

FRONT_CAMERA = {"origin": (0.1, -4.0, 0.3), "target": (0.0, 0.0, 0.25), "up": (0, 0, 1), "fov": 14,
                "width": 8, "height": 8}  # the box fills the whole image: no silhouette pixels


@pytest.mark.parametrize("case", ["homogeneous-directional", "heterogeneous-point"])
def test_matches_numpy_single_scattering(case):
    if case == "homogeneous-directional":
        density = np.full((2, 2, 2), 0.9)
        light = {"type": "directional", "direction": (0.5, 0.6, -1.0), "irradiance": (1.0, 2.0, 0.5)}
        albedo, g = (0.9, 0.6, 0.3), 0.6  # strong forward scattering, light towards the camera side
    else:
        density = 1.5 * smooth_density()
        light = {"type": "point", "position": (1.6, -1.2, 2.0), "intensity": 6.0}
        albedo, g = 0.7, -0.4
    o, d = mr.camera_rays(FRONT_CAMERA, 3)
    reference = numpy_single_scattering(density, BOUNDS, albedo, light, g, o, d, n_cam=64, n_light=32).mean(axis=2)
    assert np.all(reference > 0)
    mean, se = mr.noise_estimate(density, BOUNDS, albedo, light, g, FRONT_CAMERA, spp=512, seeds=range(8))
    # The per-pixel se has only 7 degrees of freedom (heavy-tailed z); the relative noise is nearly
    # uniform over this image, so pool it over the pixels (448 dof).  The quadrature error of the
    # numpy reference (3x3 rays per pixel, 64 x 32 midpoint steps) is < 0.1 %.
    rel_se = np.sqrt(np.mean((se / reference) ** 2, axis=(0, 1)))
    z = (mean / reference - 1) / np.sqrt(rel_se**2 + 1e-3**2)
    rel_sum = mean.sum(axis=(0, 1)) / reference.sum(axis=(0, 1)) - 1
    assert np.mean(z**2) < 1.6, np.mean(z**2)
    assert np.abs(z).max() < 4.5, np.abs(z).max()
    assert np.all(np.abs(rel_sum) < 4 * rel_se / 8 + 1e-3), (rel_sum, rel_se)
