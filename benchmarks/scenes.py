"""The scenes several benchmarks render, so that they stay the same in all of them.

* **Absorption-emission** in the box [-1, 1]³ (``BOUNDS``, background ``BACKGROUND``):
  :func:`make_fields` (the smooth 128³ medium of ``bench_quadrature.py``; ``bench_tracking.py``,
  ``bench_memory.py``, ``bench_peer.py``), :func:`sparse_fields` (compact blobs;
  ``bench_tracking.py``, ``bench_peer.py``), :func:`make_rays` (one pinhole camera), and the
  forward / forward+backward renders all of them time (:func:`fwd`, :func:`fwd_bwd`).
"""
import math

import torch

import torchvol as tv
from torchvol.ops import ray_box_intersect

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
