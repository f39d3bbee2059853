"""The built-in demo: a procedural absorbing volume photographed from a ring of cameras.

``torchvol demo-data DIR`` writes it as a dataset folder (:mod:`torchvol.fit.dataset`'s
format, so it doubles as an example of the format); ``torchvol fit`` without DATA fits
it. The volume — three Gaussian blobs and a tilted torus in the box [-1, 1]³, peaks 3 to
8 per unit length — only absorbs: each pixel is the transmittance along its ray times a
coloured background, ``T · (1.0, 0.9, 0.8)`` (so the three channels carry the same
transmittance at different scales). The images are rendered by torchvol at a step of a
quarter cell of the 64³ truth, where the quadrature error (~1e-6) is far below the
16-bit quantisation of the PNGs.
"""
import math
from typing import Dict, Tuple, Union

import os
import torch
from torch import Tensor

from ..core.cameras import orbit_cameras
from ..core.grid import DenseGrid
from ..core.rays import rays_from_pinhole
from ..march.render import render

__all__ = ["procedural_density", "demo_splits", "write_demo_dataset", "DEMO_BOUNDS", "DEMO_BACKGROUND"]

#: The box of the demo volume, `[[xmin, ymin, zmin], [xmax, ymax, zmax]]`.
DEMO_BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
#: Radiance behind the demo volume.
DEMO_BACKGROUND = (1.0, 0.9, 0.8)
#: Every HOLDOUT_EVERY-th camera of the ring goes to the test split.
HOLDOUT_EVERY = 6


def procedural_density(size: int) -> Tensor:
    """A `(size, size, size)` density on the cells of ``DEMO_BOUNDS``: three blobs and a tilted torus.

    Everything is smooth and fades out well inside the box, so a coarser fitted
    grid can represent it and nothing is cut off at the faces. Peaks are 3 to 8
    per unit length, so transmittances through it span about 0.05 to 1.

    Example:
        >>> procedural_density(8).shape
        torch.Size([8, 8, 8])
    """
    centres = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2.0 - 1.0  # cell centres in [-1, 1]
    z, y, x = torch.meshgrid(centres, centres, centres, indexing="ij")  # density[k, j, i]: x on the last axis
    points = torch.stack([x, y, z], dim=-1)

    density = torch.zeros(size, size, size)
    blobs = (  # (centre, standard deviation, peak density)
        ((0.30, 0.25, 0.15), 0.14, 5.0),
        ((-0.35, -0.30, -0.15), 0.20, 3.5),
        ((0.05, -0.40, 0.40), 0.09, 7.0),
    )
    for centre, sigma, peak in blobs:
        r2 = (points - torch.tensor(centre)).square().sum(dim=-1)
        density += peak * torch.exp(-0.5 * r2 / sigma**2)

    # A torus of major radius 0.6 in the plane tilted 30 degrees about x: density
    # falls off as a Gaussian of the distance to its core circle.
    tilt = math.radians(30.0)
    rotate_x = torch.tensor(
        [[1.0, 0.0, 0.0], [0.0, math.cos(tilt), -math.sin(tilt)], [0.0, math.sin(tilt), math.cos(tilt)]]
    )
    local = points @ rotate_x  # world -> torus frame (row vectors, so this applies the inverse rotation)
    in_plane = torch.linalg.vector_norm(local[..., :2], dim=-1)
    ring_distance = torch.sqrt((in_plane - 0.6).square() + local[..., 2].square())
    density += 3.0 * torch.exp(-0.5 * (ring_distance / 0.06).square())
    return density


def ring_cameras(n_views: int, image_size: int, phase: float = 0.0) -> Tuple[Tensor, Tensor]:
    """Intrinsics `(V, 3, 3)` and OpenCV camera-to-world `(V, 4, 4)` of the demo's ring:
    radius 3 at height 0.6, framing a sphere of radius 0.95 (:func:`torchvol.orbit_cameras`)."""
    return orbit_cameras(n_views, image_size, radius=3.0, height=0.6, framed_radius=0.95, phase=phase)


@torch.no_grad()
def demo_splits(
    views: int = 24, image_size: int = 64, truth_resolution: int = 64
) -> Dict[str, Tuple[Tensor, Tensor, Tensor]]:
    """The demo's views: ``{"train": (K, cam_to_world, images), "test": ...}``.

    Args:
        views: cameras on the ring; every ``HOLDOUT_EVERY``-th (0, 6, ...) is a test view.
        image_size: image height and width in pixels.
        truth_resolution: cells per side of the procedural density.

    Returns:
        Per split: K `(V, 3, 3)`, OpenCV camera-to-world `(V, 4, 4)`, linear images `(V, H, W, 3)`.
    """
    if views < 2:
        raise ValueError(f"views must be at least 2 (one test view, one training view), got {views}")
    for name, value in (("image_size", image_size), ("truth_resolution", truth_resolution)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    grid = DenseGrid(procedural_density(truth_resolution), DEMO_BOUNDS)
    K, cam_to_world = ring_cameras(views, image_size)
    rays = rays_from_pinhole(K, cam_to_world, image_size, image_size)
    step = 0.25 * 2.0 / truth_resolution
    images = render(grid, rays, step, background=torch.tensor(DEMO_BACKGROUND)).radiance
    test = torch.arange(views) % HOLDOUT_EVERY == 0
    return {
        "train": (K[~test], cam_to_world[~test], images[~test]),
        "test": (K[test], cam_to_world[test], images[test]),
    }


def demo_physics():
    """The demo's :class:`torchvol.fit.dataset.Physics`: absorption in ``DEMO_BOUNDS`` over ``DEMO_BACKGROUND``."""
    from .dataset import physics_from_json

    return physics_from_json(
        {"bounds": [list(DEMO_BOUNDS[0]), list(DEMO_BOUNDS[1])], "model": "absorption",
         "background": list(DEMO_BACKGROUND)},
        channels=3, where="the built-in demo",
    )


def write_demo_dataset(folder: Union[str, "os.PathLike"], views: int = 24, image_size: int = 64,
                       truth_resolution: int = 64) -> None:
    """Write the demo (:func:`demo_splits`) to ``folder`` as a dataset (16-bit PNGs and
    ``transforms_{train,test}.json``, :mod:`torchvol.fit.dataset`)."""
    from .dataset import write_dataset

    write_dataset(folder, demo_splits(views, image_size, truth_resolution), demo_physics(), bit_depth=16)
