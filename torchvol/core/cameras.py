"""Camera poses for examples, tests and benchmarks (OpenCV convention: x right, y down, z forward)."""
import math
from typing import Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["look_at", "orbit_cameras"]

Vector = Union[Tensor, Sequence[float]]


def look_at(eye: Vector, target: Vector = (0.0, 0.0, 0.0), up: Vector = (0.0, 0.0, 1.0), dtype=None) -> Tensor:
    """Camera-to-world `(4, 4)` of a camera at ``eye`` looking at ``target``.

    The camera's z column is the viewing direction and its y column points away
    from ``up`` (image rows run downwards).

    Example:
        >>> look_at([0.0, -3.0, 0.0])[:3, 2]  # looks along +y towards the origin
        tensor([0., 1., 0.])
    """
    dtype = dtype or (eye.dtype if isinstance(eye, Tensor) else torch.get_default_dtype())
    eye, target, up = (torch.as_tensor(x, dtype=dtype) for x in (eye, target, up))
    forward = F.normalize(target - eye, dim=0)
    right = F.normalize(torch.linalg.cross(forward, up), dim=0)
    down = torch.linalg.cross(forward, right)
    cam_to_world = torch.eye(4, dtype=dtype)
    cam_to_world[:3, :3] = torch.stack([right, down, forward], dim=1)
    cam_to_world[:3, 3] = eye
    return cam_to_world


def orbit_cameras(
    n_views: int, resolution: int, radius: float = 3.0, height: float = 0.6, framed_radius: float = 0.95,
    phase: float = 0.0, dtype=None,
) -> Tuple[Tensor, Tensor]:
    """Cameras evenly spaced on a horizontal ring, looking at the origin.

    Args:
        n_views: number of cameras V.
        resolution: square image size in pixels.
        radius: ring radius; height: ring height above z = 0.
        framed_radius: the focal length frames a sphere of this radius about the origin.
        phase: turns the ring by this fraction of the spacing between cameras.

    Returns:
        ``(K (V, 3, 3), cam_to_world (V, 4, 4))`` for :func:`torchvol.rays_from_pinhole`.

    Example:
        >>> K, poses = orbit_cameras(4, 32)
        >>> K.shape, poses.shape
        (torch.Size([4, 3, 3]), torch.Size([4, 4, 4]))
    """
    dtype = dtype or torch.get_default_dtype()
    distance = math.hypot(radius, height)
    focal = 0.5 * resolution / math.tan(math.asin(min(framed_radius / distance, 1.0)))
    K = torch.tensor([[focal, 0.0, 0.5 * resolution], [0.0, focal, 0.5 * resolution], [0.0, 0.0, 1.0]], dtype=dtype)
    poses = []
    for view in range(n_views):
        angle = 2.0 * math.pi * (view + phase) / n_views
        poses.append(look_at([radius * math.cos(angle), radius * math.sin(angle), height], dtype=dtype))
    return K.expand(n_views, 3, 3), torch.stack(poses)
