"""Independent single-scattering reference renderer built on Mitsuba 3 (helper module, not a test file).

This module builds a Mitsuba 3 scene (``scalar_rgb`` variant, integrator ``volpath`` with
``max_depth=2``) for a heterogeneous participating medium in an axis-aligned box, renders it,
and exposes the exact camera rays Mitsuba's sensor generates, so that another renderer's
single scattering can be compared against it pixel by pixel.

Requires ``pip install mitsuba`` (tested with mitsuba 3.9.1 / drjit 1.5.0).  Everything degrades
to :func:`available` returning ``False`` when it is not installed.

Conventions (each was checked against Mitsuba 3.9.1, see ``tests/test_mitsuba_reference.py``)
-----------------------------------------------------------------------------------------------
Medium
    ``density[k, j, i]`` (shape ``(D, H, W)``, x along the last axis) is the extinction
    sigma_t at the centre of cell ``(i, j, k)`` of the box ``bounds = [[xmin, ymin, zmin],
    [xmax, ymax, zmax]]``, trilinearly interpolated between cell centres and clamped to the
    border cells inside the box.  This is exactly Mitsuba's ``gridvolume``: its data tensor is
    ``(Z, Y, X, C)`` (C-order ``data[((z*yres + y)*xres + x)*C + c]``), it lives on the unit
    cube ``[0, 1]^3`` with texel centres at ``(i + 0.5) / res`` (a ``dr::Texture3f`` with
    linear filtering and ``clamp`` wrap mode), and ``to_world`` maps that unit cube into the
    world, so ``to_world = translate(lo) @ scale(hi - lo)``.  (``cube`` shapes, in contrast,
    span ``[-1, 1]^3``: their ``to_world`` is ``translate((lo + hi) / 2) @ scale((hi - lo) / 2)``.)
    The grid is stored in float32.  The lookup clamps outside the box too; the medium is zero
    outside the box because (a) the ``heterogeneous`` medium only samples interactions within
    the bounding box of its sigma_t volume and (b) it is attached as the ``interior`` of a
    ``cube`` with a ``null`` BSDF covering the same box.  Nothing else is in the scene; the
    background is black.
Albedo / phase
    Constant albedo (scalar or RGB triple), ``sigma_s = albedo * sigma_t``.  ``g == 0`` uses
    ``isotropic``, otherwise ``hg``.  Mitsuba's ``hg`` evaluates
    ``(1 - g^2) / (4 pi (1 + g^2 + 2 g dot(wo, wi))^1.5)`` with ``wi = -ray.d`` pointing *back*
    along the incoming ray, so g > 0 is forward scattering, the same sign as the usual
    ``p(cos) = (1 - g^2) / (4 pi (1 + g^2 - 2 g cos)^1.5)`` with cos the cosine between the
    light's travel direction and the scattered direction (towards the camera: ``-ray.d``).
Lights
    ``{"type": "directional", "direction": d, "irradiance": E}``: ``d`` is the direction the
    light *travels* (Mitsuba's convention too), E is the irradiance on a plane perpendicular
    to d.  ``{"type": "point", "position": p, "intensity": I}``: E = I / r^2.  E and I may be
    scalars or RGB triples (used as-is in ``scalar_rgb``; no spectral upsampling).
Camera / pixels
    ``camera = {"origin", "target", "up", "fov", "width", "height"}``; ``fov`` is the
    *horizontal* field of view in degrees (``fov_axis="x"``), the sensor is
    ``perspective`` with ``to_world = look_at(origin, target, up)``.  Optional key
    ``"near_clip"`` (Mitsuba's default 0.01): Mitsuba starts each camera ray on the near plane,
    ``ray.o = origin + near_clip / cos(angle to the optical axis) * ray.d``;
    :func:`camera_rays` returns those exact origins (nothing lies between the camera and the
    near plane unless the camera is inside the box, which is supported: the sensor then gets
    the medium, and the render starts at the near plane too).  Image row 0 is the top of the
    image (rays pointing towards ``up``), column 0 is the left (towards ``cross(up,
    forward)``); the film position ``(x, y) in [0, 1]^2`` maps to pixel ``(row, col) =
    (floor(y * H), floor(x * W))``.  Mitsuba's sampling integrator uses
    ``position_sample = (pixel + U[0,1)^2) / film_size``, and with the ``box`` reconstruction
    filter each sample lands only in its own pixel with weight 1, so a pixel value is the plain
    average of its spp samples = the box-filtered pixel integral.  Sampler: ``independent``.
Single scattering
    ``volpath`` increments the depth at every real scattering event in the medium (null
    collisions and the ``null`` boundary do not count) and only does next-event estimation
    while ``depth < max_depth``: with ``max_depth=2`` the result is camera ray -> exactly one
    scattering event -> light (delta lights cannot be hit by the continued path).  Both the
    camera transmittance and the shadow-ray transmittance are unbiased (delta / ratio tracking
    against the global majorant ``max(density)``).
Seeds
    In scalar mode Mitsuba seeds pixel ``i`` of image block ``b`` with
    ``seed * W * H + b * block_size^2 + i``; for images that are not a multiple of the block
    size these ranges overlap between consecutive seeds.  The ``seed`` passed here is therefore
    multiplied by a stride so that different seeds always give independent renders (same seed
    -> bitwise identical image on the same machine / thread count).

Timings (this machine: 2 CPU cores shared with other jobs, load average ~4; scalar_rgb, 2 threads)
------------------------------------------------------------------------------------------------
Measured 1.3 - 2.1 s per megasample (1e6 camera samples = pixels x spp) when every camera ray
crosses the box (optical depths 0.3 - 10; higher density costs more null collisions), ~0.8 - 1.2
s per megasample for an image where about half the rays miss the box; i.e. roughly 0.5 - 1e6
samples per second.  Scene construction ~1 ms; :func:`camera_rays` ~9 us per ray.  Example:
16x16 pixels x 1024 spp = 0.26 Msamples ~ 0.4 s.
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import numpy as np

_VARIANT = "scalar_rgb"
_mi = None


_IMPORT_ERROR = None


def available() -> bool:
    """True when mitsuba is importable and the ``scalar_rgb`` variant can be set."""
    global _IMPORT_ERROR
    try:
        _mitsuba()
    except Exception as error:  # ImportError, or a wheel without the scalar_rgb variant
        _IMPORT_ERROR = f"{type(error).__name__}: {error}"
        return False
    return True


def import_error() -> str:
    """Why :func:`available` said False (empty if it did not)."""
    return _IMPORT_ERROR or ""


def _mitsuba():
    global _mi
    if _mi is None:
        import mitsuba as mi

        mi.set_variant(_VARIANT)
        _mi = mi
    elif _mi.variant() != _VARIANT:  # someone else switched variants in this process
        _mi.set_variant(_VARIANT)
    return _mi


# --------------------------------------------------------------------------------------------
# scene construction
# --------------------------------------------------------------------------------------------


def _vec3(name: str, value) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return v


def _spectrum(name: str, value):
    """A scalar or RGB triple as a Mitsuba dict value (float or {'type': 'rgb'})."""
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size == 1:
        return float(v[0])
    if v.size == 3:
        return {"type": "rgb", "value": [float(c) for c in v]}
    raise ValueError(f"{name} must be a scalar or an RGB triple, got {value!r}")


def _bounds(bounds) -> Tuple[np.ndarray, np.ndarray]:
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.all(b[1] > b[0]):
        raise ValueError(f"bounds must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min, got {bounds!r}")
    return b[0], b[1]


def _transform(translate: np.ndarray, scale: np.ndarray):
    mi = _mitsuba()
    T = mi.ScalarTransform4f()
    return T.translate(mi.ScalarPoint3f(*map(float, translate))) @ T.scale(mi.ScalarPoint3f(*map(float, scale)))


def _sensor_dict(camera: dict, spp: int = 1, medium_ref: bool = False) -> dict:
    mi = _mitsuba()
    origin = _vec3("camera origin", camera["origin"])
    target = _vec3("camera target", camera["target"])
    up = _vec3("camera up", camera["up"])
    width, height = int(camera["width"]), int(camera["height"])
    fov = float(camera["fov"])
    if width < 1 or height < 1 or not 0 < fov < 180:
        raise ValueError(f"bad camera {camera!r}")
    forward = target - origin
    if np.linalg.norm(np.cross(forward, up)) <= 1e-12 * np.linalg.norm(forward) * np.linalg.norm(up):
        raise ValueError("camera up must not be parallel to target - origin")
    sensor = {
        "type": "perspective",
        "fov": fov,
        "fov_axis": "x",
        "near_clip": float(camera.get("near_clip", 0.01)),
        "far_clip": float(camera.get("far_clip", 1e4)),
        "to_world": mi.ScalarTransform4f().look_at(
            origin=[float(c) for c in origin], target=[float(c) for c in target], up=[float(c) for c in up]
        ),
        "film": {
            "type": "hdrfilm",
            "width": width,
            "height": height,
            "pixel_format": "rgb",
            "component_format": "float32",
            "rfilter": {"type": "box"},
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }
    if medium_ref:
        sensor["medium"] = {"type": "ref", "id": "medium"}
    return sensor


def scene_dict(density: np.ndarray, bounds, albedo, light: dict, g: float, camera: dict, spp: int = 1,
               max_depth: int = 2) -> dict:
    """The Mitsuba scene dictionary used by :func:`render_single_scattering` (for inspection)."""
    mi = _mitsuba()
    lo, hi = _bounds(bounds)
    density = np.asarray(density, dtype=np.float64)
    if density.ndim != 3 or min(density.shape) < 1:
        raise ValueError(f"density must have shape (D, H, W), got {density.shape}")
    if not np.all(np.isfinite(density)) or (density < 0).any():
        raise ValueError("density must be finite and non-negative")
    g = float(g)
    if not -1 < g < 1:
        raise ValueError(f"g must be in (-1, 1), got {g}")

    grid = mi.VolumeGrid(np.ascontiguousarray(density[..., None], dtype=np.float32))
    phase = {"type": "isotropic"} if g == 0 else {"type": "hg", "g": g}
    medium = {
        "type": "heterogeneous",
        "sigma_t": {"type": "gridvolume", "grid": grid, "to_world": _transform(lo, hi - lo)},
        "albedo": _spectrum("albedo", albedo),
        "scale": 1.0,
        # sigma_t is the same in all channels: use the grey-extinction code path.
        "has_spectral_extinction": False,
        "phase": phase,
    }

    kind = light.get("type")
    if kind == "directional":
        emitter = {"type": "directional", "direction": [float(c) for c in _vec3("light direction", light["direction"])],
                   "irradiance": _spectrum("irradiance", light["irradiance"])}
    elif kind == "point":
        emitter = {"type": "point", "position": [float(c) for c in _vec3("light position", light["position"])],
                   "intensity": _spectrum("intensity", light["intensity"])}
    else:
        raise ValueError(f"light type must be 'directional' or 'point', got {kind!r}")

    origin = _vec3("camera origin", camera["origin"])
    inside = bool(np.all(origin > lo) and np.all(origin < hi))
    return {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth), "rr_depth": 1000},
        "sensor": _sensor_dict(camera, spp, medium_ref=inside),
        "medium": medium,  # top-level key = object id, referenced below
        "box": {
            "type": "cube",
            "to_world": _transform((lo + hi) / 2, (hi - lo) / 2),
            "bsdf": {"type": "null"},
            "interior": {"type": "ref", "id": "medium"},
        },
        "light": emitter,
    }


def _seed_stride(width: int, height: int) -> int:
    # Scalar Mitsuba uses per-pixel RNG seeds seed*W*H + block_id*bs^2 + i with bs <= 32 and the
    # blocks covering a (W + bs) x (H + bs) area at most: make the ranges of different seeds disjoint.
    return -(-((width + 32) * (height + 32)) // (width * height))


def _mitsuba_seed(seed: int, width: int, height: int) -> int:
    s = int(seed) * _seed_stride(width, height)
    if s < 0 or (s + 2) * width * height >= 2**32:
        raise ValueError(f"seed {seed} too large for a {width}x{height} image")
    return s


def render_single_scattering(density: np.ndarray, bounds, albedo, light: dict, g: float, camera: dict, spp: int,
                             seed: int = 0, max_depth: int = 2) -> np.ndarray:
    """Render the single-scattered radiance with Mitsuba 3 (``volpath``, ``max_depth=2``).

    Returns the image as Mitsuba computes it, ``(H, W, 3)`` float64, row 0 = top.  Each pixel
    is the average of ``spp`` independent samples at uniformly distributed film positions
    inside the pixel (box filter).  ``max_depth`` is only exposed for diagnostics (3 = up to
    double scattering, ...).
    """
    mi = _mitsuba()
    spp = int(spp)
    if spp < 1:
        raise ValueError("spp must be >= 1")
    width, height = int(camera["width"]), int(camera["height"])
    scene = mi.load_dict(scene_dict(density, bounds, albedo, light, g, camera, spp, max_depth))
    if float(np.max(density)) == 0.0:  # zero majorant: nothing scatters
        return np.zeros((height, width, 3))
    image = mi.render(scene, spp=spp, seed=_mitsuba_seed(seed, width, height))
    image = np.array(image, dtype=np.float64)
    assert image.shape == (height, width, 3), image.shape
    return image


def film_rays(camera: dict, positions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Mitsuba's camera rays for arbitrary film positions ``(..., 2)`` = ``(x, y)`` in ``[0, 1]^2``.

    ``(0, 0)`` is the top-left corner of the image, ``(1, 1)`` the bottom-right; pixel
    ``(row, col)`` covers ``[col / W, (col + 1) / W) x [row / H, (row + 1) / H)``.  Uses
    ``sensor.sample_ray(time=0, wavelength_sample=0.5, position_sample, aperture_sample=(0.5,
    0.5))``.  Returns ``origins, directions`` of shape ``(..., 3)`` float64 (unit directions,
    renormalised in float64; Mitsuba itself works in float32).
    """
    mi = _mitsuba()
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape[-1:] != (2,):
        raise ValueError(f"positions must have shape (..., 2), got {positions.shape}")
    sensor = mi.load_dict(_sensor_dict(camera))
    flat = positions.reshape(-1, 2)
    origins = np.empty((flat.shape[0], 3))
    directions = np.empty((flat.shape[0], 3))
    aperture = mi.Point2f(0.5, 0.5)
    for n, (x, y) in enumerate(flat):
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(float(x), float(y)), aperture)
        origins[n] = [ray.o[0], ray.o[1], ray.o[2]]
        directions[n] = [ray.d[0], ray.d[1], ray.d[2]]
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    shape = positions.shape[:-1] + (3,)
    return origins.reshape(shape), directions.reshape(shape)


def camera_rays(camera: dict, samples_per_axis: int) -> Tuple[np.ndarray, np.ndarray]:
    """The rays Mitsuba's sensor generates at stratified film positions inside each pixel.

    Returns ``origins, directions``, each ``(H, W, S, 3)`` float64 with ``S =
    samples_per_axis**2``; sample ``s = a * n + b`` of pixel ``(row, col)`` uses film position
    ``((col + (b + 0.5) / n) / W, (row + (a + 0.5) / n) / H)`` (see :func:`film_rays`).
    Directions are unit; origins lie on Mitsuba's near plane.  Averaging a renderer's radiance
    over the S rays of a pixel approximates Mitsuba's box-filtered pixel value (midpoint rule,
    error O(1/n^2) where the image is smooth; pixels cut by the box silhouette converge slower).
    """
    n = int(samples_per_axis)
    if n < 1:
        raise ValueError("samples_per_axis must be >= 1")
    width, height = int(camera["width"]), int(camera["height"])
    offsets = (np.arange(n) + 0.5) / n
    y = (np.arange(height)[:, None] + offsets[None, :]) / height  # (H, n): row, a
    x = (np.arange(width)[:, None] + offsets[None, :]) / width  # (W, n): col, b
    positions = np.empty((height, width, n, n, 2))
    positions[..., 0] = x[None, :, None, :]
    positions[..., 1] = y[:, None, :, None]
    origins, directions = film_rays(camera, positions.reshape(height, width, n * n, 2))
    return origins, directions


def noise_estimate(density: np.ndarray, bounds, albedo, light: dict, g: float, camera: dict, spp: int,
                   seeds: Sequence[int] = (0, 1), max_depth: int = 2) -> Tuple[np.ndarray, np.ndarray]:
    """Render once per seed (``spp`` samples each) and return ``(mean_image, standard_error)``.

    ``standard_error`` is the per-pixel sample standard deviation over the renders divided
    by ``sqrt(len(seeds))``: an unbiased-variance estimate of the Monte Carlo standard error
    of ``mean_image``.  With the default two seeds it has a single degree of freedom per pixel
    (``|a - b| / 2``), so it is a very rough per-pixel number: pool it over pixels (e.g. compare
    ``mean(((x - mean) / se)^2)``) or pass more seeds.
    """
    seeds = list(seeds)
    if len(seeds) < 2 or len(set(seeds)) != len(seeds):
        raise ValueError("noise_estimate needs at least two distinct seeds")
    images = np.stack([render_single_scattering(density, bounds, albedo, light, g, camera, spp, seed=s,
                                                max_depth=max_depth) for s in seeds])
    mean = images.mean(axis=0)
    se = images.std(axis=0, ddof=1) / math.sqrt(len(seeds))
    return mean, se
