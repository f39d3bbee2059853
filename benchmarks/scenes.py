"""The scenes several benchmarks render, so that they stay the same in all of them.

* **Absorption-emission** in the box [-1, 1]³ (``BOUNDS``, background ``BACKGROUND``):
  :func:`make_fields` (the smooth 128³ medium of ``bench_quadrature.py``; ``bench_tracking.py``,
  ``bench_memory.py``, ``bench_peer.py``), :func:`sparse_fields` (compact blobs;
  ``bench_tracking.py``, ``bench_peer.py``), :func:`make_rays` (one pinhole camera), and the
  forward / forward+backward renders they time (:func:`fwd`, :func:`fwd_bwd`), and the frozen
  peer's on the same work (:func:`peer_jobs`).
* **Single scattering** in the box of ``tests/march/test_scattering_mitsuba.py``
  (``SCATTERING_BOUNDS``; ``bench_scattering.py``, ``bench_peer.py``): :func:`scattering_density`,
  :func:`scattering_camera`, :func:`pinhole_rays` (the numpy twin of Mitsuba's sensor), the
  lights ``LIGHTS`` (:func:`tv_light`), :func:`render_image` and the float64
  :func:`scattering_reference`, errors by :func:`rel_rmse` (methods compared at ``TARGET``;
  ``PLAIN``, the plain march's settings); Mitsuba 3 on the same scene, timed to ``TARGET`` by
  its noise law (:func:`bench_mitsuba`; ``bench_scattering.py``, ``bench_peer.py``).
"""
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import torchvol as tv
from harness import step_label, sync
from torchvol.ops import ray_box_intersect

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
try:
    import mitsuba_reference
except ImportError:  # the tests folder is not there (an installed torchvol without its sources)
    mitsuba_reference = None

# --------------------------------------------------------------------------- absorption-emission

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
BACKGROUND = 1.0


def cell_centres(n: int, device) -> tuple:
    """(x, y, z) float64 `(n, n, n)`: the cell centres of an n³ grid in [-1, 1]³, field[k, j, i] at (x_i, y_j, z_k)."""
    c = (torch.arange(n, dtype=torch.float64, device=device) + 0.5) * (2.0 / n) - 1.0
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    return x, y, z


def _uniform(gen):
    """uniform(lo, hi, *shape): a list of float64 uniform draws from ``gen``."""
    def uniform(lo, hi, *shape):
        return (lo + (hi - lo) * torch.rand(*shape, generator=gen, dtype=torch.float64)).tolist()

    return uniform


def make_fields(n: int, device) -> tuple:
    """Smooth heterogeneous density `(n, n, n)` (max ~10) and nonnegative emission `(3, n, n, n)`, float32.

    Built in float64 and rounded once to float32; the reference casts these
    float32 values back to float64, so every render sees the same field.
    """
    dt = torch.float64
    x, y, z = cell_centres(n, device)
    uniform = _uniform(torch.Generator().manual_seed(1234))

    # Low-frequency sinusoidal texture in [0.2, 1.8].
    density = 1.0 + 0.8 * torch.sin(1.5 * math.pi * x + 0.4) * torch.cos(1.2 * math.pi * y + 0.3) * torch.sin(
        1.3 * math.pi * z + 0.7
    )
    # Gaussian blobs.
    centres = torch.tensor(uniform(-0.6, 0.6, 8, 3), dtype=dt)
    for (cx, cy, cz), s, a in zip(centres.tolist(), uniform(0.12, 0.3, 8), uniform(2.0, 6.0, 8)):
        density = density + a * torch.exp(-((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) / (2 * s * s))
    density = density * (10.0 / float(density.max()))  # peak density 10 per unit length

    emission = []
    for ch in range(3):
        fx, fy, fz, ph = uniform(0.5, 1.5, 4)
        wave = 0.5 * (1 + torch.sin(math.pi * (fx * x + ph)) * torch.cos(math.pi * (fy * y - ph)) * torch.cos(math.pi * fz * z))
        (ex, ey, ez), = uniform(-0.5, 0.5, 1, 3)
        blob = torch.exp(-((x - ex) ** 2 + (y - ey) ** 2 + (z - ez) ** 2) / (2 * 0.3**2))
        emission.append(1.5 * wave + 4.0 * blob)
    emission = torch.stack(emission)
    return density.float().contiguous(), emission.float().contiguous()


def sparse_fields(n: int, device, n_blobs: int = 10, seed: int = 7) -> tuple:
    """A few compact blobs (exactly 0 outside radius R in [0.08, 0.2]) of peak density 50–400 (some opaque), emission on the same support."""
    x, y, z = cell_centres(n, device)
    uniform = _uniform(torch.Generator().manual_seed(seed))
    density = torch.zeros_like(x)
    emission = torch.zeros(3, *x.shape, dtype=torch.float64, device=device)
    for (cx, cy, cz), radius, peak, colour in zip(
        uniform(-0.7, 0.7, n_blobs, 3), uniform(0.08, 0.2, n_blobs), uniform(50.0, 400.0, n_blobs),
        uniform(0.5, 5.0, n_blobs, 3),
    ):
        r2 = ((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) / radius**2
        bump = (1.0 - r2).clamp_min(0.0) ** 2  # C¹, compact support
        density = density + peak * bump
        for ch in range(3):
            emission[ch] += colour[ch] * bump
    return density.float().contiguous(), emission.float().contiguous()


#: Rays per chunk of the peer's absorption-emission march (:func:`peer_jobs`).
PEER_CHUNK = 8192


def peer_jobs(density, emission, rays, step, chunk=PEER_CHUNK):
    """The frozen peer (``peer.py``) on the rays and fields of :func:`fwd` / :func:`fwd_bwd`: (fwd, fwd_bwd,
    lookups per hit ray). fwd() -> (radiance `(R, C)`, transmittance `(R,)`) without gradient; fwd_bwd()
    -> (∂σ, ∂L_e) of radiance.sum(), each chunk's backward before the next (its own leaves)."""
    from peer import clip_to_box, in_chunks, peer_render

    bounds = torch.tensor(BOUNDS, dtype=density.dtype, device=density.device)
    background = torch.full((emission.shape[0],), BACKGROUND, dtype=density.dtype, device=density.device)
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    d_leaf, e_leaf = density.clone().requires_grad_(True), emission.clone().requires_grad_(True)

    def peer_fwd():
        with torch.no_grad():
            return in_chunks(peer_render, origins, directions, chunk, density, emission, bounds, step, background)

    def peer_fwd_bwd():
        d_leaf.grad = e_leaf.grad = None
        in_chunks(peer_render, origins, directions, chunk, d_leaf, e_leaf, bounds, step, background,
                  loss=lambda radiance, transmittance: radiance.sum())
        return d_leaf.grad, e_leaf.grad

    # Its lookups: every chunk marches S = ceil(longest path / step) samples on each of its rays.
    t_near, t_far = clip_to_box(origins, directions, bounds)
    length = (t_far - t_near).clamp_min(0)
    samples = sum(int(c.numel()) * max(1, math.ceil(float(c.max()) / step)) for c in length.split(chunk))
    return peer_fwd, peer_fwd_bwd, samples / max(1, int((length > 0).sum()))


def make_rays(width: int, device, dtype=torch.float32) -> tv.Rays:
    """One pinhole camera at distance 3 from the centre, off-axis, whose view covers the box."""
    dt = torch.float64
    eye = torch.tensor([1.4, -1.1, -2.4], dtype=dt)
    eye = eye * (3.0 / eye.norm())
    forward = -eye / eye.norm()
    up = torch.tensor([0.0, 1.0, 0.0], dtype=dt)
    down = -(up - (up @ forward) * forward)
    down = down / down.norm()  # camera y (OpenCV: down)
    right = torch.linalg.cross(down, forward)  # camera x, so that x × y = z
    cam_to_world = torch.eye(4, dtype=dt)
    cam_to_world[:3, 0], cam_to_world[:3, 1], cam_to_world[:3, 2], cam_to_world[:3, 3] = right, down, forward, eye
    # From this eye the box's corners project to |x/z| <= 0.595, |y/z| <= 0.684: tan(half fov) = 0.70
    # frames the whole box with a small margin (about 40 % of the rays hit it).
    f = (width / 2) / 0.70
    K = torch.tensor([[f, 0, width / 2], [0, f, width / 2], [0, 0, 1]], dtype=dt)
    return tv.rays_from_pinhole(K.to(device, dtype), cam_to_world.to(device, dtype), width, width)


def hit_mask(rays, bounds) -> tuple:
    """(whether each ray, flattened, hits the box, its path length in the box)."""
    t_near, t_far = ray_box_intersect(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3), bounds)
    return t_far > t_near, (t_far - t_near).clamp_min(0.0)


def fwd(grid, rays, step, **kw):
    """``tv.render`` under ``torch.no_grad``, background ``BACKGROUND``."""
    with torch.no_grad():
        return tv.render(grid, rays, step, background=BACKGROUND, **kw)


def fwd_bwd(density, emission, rays, step, **kw):
    """DenseGrid(density, emission leaves) + ``tv.render`` + ``radiance.sum().backward()``, the
    leaves' gradients cleared first."""
    density.grad = emission.grad = None
    grid = tv.DenseGrid(density, BOUNDS, emission=emission, validate=False)
    out = tv.render(grid, rays, step, background=BACKGROUND, **kw)
    out.radiance.sum().backward()
    return out


# --------------------------------------------------------------------------- single scattering

SCATTERING_BOUNDS = [[-1.0, -0.8, -0.6], [1.0, 0.8, 1.0]]
SCATTERING_CAMERA = {"origin": (0.5, -4.0, 1.6), "target": (0.0, 0.0, 0.2), "up": (0.0, 0.0, 1.0), "fov": 40.0}
ALBEDO = 0.8
G = 0.5
PEAK_DENSITY = 10.0
LIGHTS = {
    "directional": {"type": "directional", "direction": (0.4, 0.3, -1.0), "irradiance": 3.0},
    "point": {"type": "point", "position": (0.6, -1.5, 1.8), "intensity": 8.0},
}
TARGET = 0.01  # the error at which methods are compared
PLAIN = dict(shadow="exact", skip_empty=False, stop_transmittance=0.0)  # the plain march: one shadow ray a sample


def scattering_density(n: int) -> np.ndarray:
    """`(n, n, n)` σ_t (float32 values, as float64) on the cell centres of SCATTERING_BOUNDS: lumps with empty
    space, peak 10.

    Gaussian blobs times (1 + 0.6 × noise), noise = five octaves (wavenumber 3 × 2^o, amplitude
    0.6^o) of four plane waves each with random directions and phases, minus 0.35 and clipped at 0:
    about half of the cells are exactly 0. Rounded once to float32, so that every renderer (float32,
    float64, Mitsuba's float32 grid) sees the same values.
    """
    lo, hi = np.array(SCATTERING_BOUNDS[0]), np.array(SCATTERING_BOUNDS[1])
    c = [lo[a] + (np.arange(n) + 0.5) / n * (hi[a] - lo[a]) for a in range(3)]
    z, y, x = np.meshgrid(c[2], c[1], c[0], indexing="ij")  # density[k, j, i] is at (x_i, y_j, z_k)
    rng = np.random.default_rng(3)
    noise = np.zeros_like(x)
    for octave in range(5):
        k = 3.0 * 2**octave
        for _ in range(4):
            v = rng.normal(size=3)
            v /= np.linalg.norm(v)
            noise += 0.6**octave * np.sin(k * (v[0] * x + v[1] * y + v[2] * z) + rng.uniform(0, 2 * np.pi))
    noise /= 2.0
    rng = np.random.default_rng(103)
    blobs = np.zeros_like(x)
    for _ in range(5):
        cx, cy, cz = rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.7)
        s = rng.uniform(0.25, 0.45)
        blobs += np.exp(-((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) / (2 * s * s))
    density = np.clip(blobs * (1.0 + 0.6 * noise) - 0.35, 0.0, None)
    density *= PEAK_DENSITY / density.max()
    return density.astype(np.float32).astype(np.float64)


def scattering_camera(width: int) -> dict:
    """The sensor of ``tests/march/test_scattering_mitsuba.py`` with square images ``width`` wide."""
    return dict(SCATTERING_CAMERA, width=width, height=width)


def pinhole_rays(cam: dict, samples_per_axis: int):
    """Mitsuba's perspective-sensor rays (fov along x, origins on the near plane) in numpy: the fallback
    of ``mitsuba_reference.camera_rays`` without Mitsuba (they agree to 1e-7), same layout (H, W, S, 3)."""
    origin, target, up = (np.asarray(cam[k], dtype=np.float64) for k in ("origin", "target", "up"))
    width, height, n = int(cam["width"]), int(cam["height"]), int(samples_per_axis)
    forward = (target - origin) / np.linalg.norm(target - origin)
    left = np.cross(up, forward)
    left /= np.linalg.norm(left)
    up = np.cross(forward, left)
    tan_x = math.tan(math.radians(cam["fov"]) / 2)
    tan_y = tan_x * height / width
    offsets = (np.arange(n) + 0.5) / n
    fx = (np.arange(width)[:, None] + offsets[None, :]) / width  # (W, n)
    fy = (np.arange(height)[:, None] + offsets[None, :]) / height  # (H, n)
    fx = np.broadcast_to(fx[None, :, None, :], (height, width, n, n)).reshape(height, width, n * n)
    fy = np.broadcast_to(fy[:, None, :, None], (height, width, n, n)).reshape(height, width, n * n)
    d = ((1 - 2 * fx) * tan_x)[..., None] * left + ((1 - 2 * fy) * tan_y)[..., None] * up + forward
    origins = origin + cam.get("near_clip", 0.01) * d  # camera-space z of d is 1
    return origins, d / np.linalg.norm(d, axis=-1, keepdims=True)


def tv_light(spec: dict, dtype, device):
    """The torchvol light of a ``LIGHTS`` entry."""
    as_t = lambda v: torch.as_tensor(v, dtype=dtype, device=device)  # noqa: E731
    if spec["type"] == "directional":
        return tv.DirectionalLight(as_t(spec["direction"]), as_t(spec["irradiance"]))
    return tv.PointLight(as_t(spec["position"]), as_t(spec["intensity"]))


def render_image(grid, rays, step, light, phase, max_samples=tv.DEFAULT_MAX_SAMPLES, **kw) -> torch.Tensor:
    """Per-pixel mean radiance `(H, W)` of rays `(H, W, S)` (one channel)."""
    with torch.no_grad():
        out = tv.render(grid, rays, step, lights=[light], phase=phase, max_samples=max_samples, **kw)
    return out.radiance[..., 0].mean(dim=2)


def to_numpy(image: torch.Tensor) -> np.ndarray:
    return image.detach().double().cpu().numpy()


def rel_rmse(image, ref) -> float:
    """RMS(image − ref) / RMS(ref) over all pixels, both `(H, W)` float64 numpy."""
    return float(np.sqrt(np.mean((image - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


def scattering_reference(grid64, rays64, step, light64, phase, max_samples, device, what: str):
    """Float64, exact shadows, no early termination (skipping on: exact) at ``step``: (image, seconds)."""
    sync(device)
    t0 = time.perf_counter()
    image = to_numpy(render_image(grid64, rays64, step, light64, phase, max_samples, shadow="exact",
                                  stop_transmittance=0.0))
    sync(device)
    seconds = time.perf_counter() - t0
    print(f"  reference {what} step {step_label(step)}: {seconds:.1f} s", flush=True)
    return image, seconds


def bench_mitsuba(density, light_spec, width, spps, ref, ref_label):
    """Mitsuba at each spp, two seeds: time, RMSE against ``ref`` (or None), two-seed noise; fits."""
    cam = scattering_camera(width)
    ref_rms = float(np.sqrt(np.mean(ref**2)))
    rows = []
    for spp in spps:
        images, times = [], []
        for seed in (0, 1):
            t0 = time.perf_counter()
            image = mitsuba_reference.render_single_scattering(density, SCATTERING_BOUNDS, ALBEDO, light_spec, G, cam, spp,
                                                               seed=seed)
            times.append(time.perf_counter() - t0)
            images.append(image.mean(axis=2))  # grey scene: the three channels are equal
        noise = float(np.sqrt(np.mean((images[0] - images[1]) ** 2) / 2) / ref_rms)
        err = float(np.sqrt(np.mean([rel_rmse(im, ref) ** 2 for im in images])))
        rows.append(dict(spp=spp, t=statistics.median(times), times=times, noise=noise, err=err))
        print(f"  mitsuba {width}×{width} spp {spp:6d}: {statistics.median(times):7.2f} s  "
              f"noise {noise:.2e}  RMSE vs {ref_label} {err:.2e}", flush=True)
    spp = np.array([r["spp"] for r in rows], dtype=np.float64)
    noise = np.array([r["noise"] for r in rows])
    err = np.array([r["err"] for r in rows])
    t = np.array([r["t"] for r in rows])
    c_noise = float(np.sqrt(np.mean(noise**2 * spp)))  # noise = c / sqrt(spp)
    c_err = float(np.sqrt(np.mean(err**2 * spp)))
    if len(rows) >= 2:
        slope, intercept = np.polyfit(spp, t, 1, w=1.0 / np.maximum(t, 1e-9))  # relative residuals
    else:
        slope, intercept = t[0] / spp[0], 0.0
    slope = max(float(slope), 1e-12)
    intercept = max(float(intercept), 0.0)
    spp_target = (c_noise / TARGET) ** 2
    # Beyond noise: what of the RMSE against the reference the noise does not explain, at the largest spp.
    beyond = math.sqrt(max(0.0, err[-1] ** 2 - noise[-1] ** 2))
    return dict(rows=rows, c_noise=c_noise, c_err=c_err, slope=slope, intercept=intercept, spp_target=spp_target,
                t_target=intercept + slope * spp_target, extrapolated=spp_target > spp.max(),
                beyond_noise=beyond, ref_label=ref_label)
