"""Rays and cameras: ``Rays``, ``rays_from_pinhole`` (OpenCV pinhole, or a kornia ``PinholeCamera``)."""
from typing import Optional

import torch
from torch import Tensor

from .checks import check_finite, check_floating_tensor, check_same_float_dtype, check_shape

__all__ = ["Rays", "rays_from_pinhole"]


class Rays:
    """A batch of rays x(t) = origin + t * direction, t in world units.

    Args:
        origins: ray origins, `(..., 3)`.
        directions: ray directions, `(..., 3)`, same shape; normalised here to unit length.
        validate: check that both are finite and no direction is zero (reads the data;
            pass ``False`` in hot loops whose rays are known good).

    Attributes:
        origins: `(..., 3)`.
        directions: unit directions, `(..., 3)`.
        shape: the batch shape `(...)`.

    Example:
        >>> rays = Rays(torch.zeros(2, 3), torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]))
        >>> rays.shape, rays.directions[0]
        (torch.Size([2]), tensor([0., 0., 1.]))
    """

    def __init__(self, origins: Tensor, directions: Tensor, validate: bool = True):
        check_floating_tensor("origins", origins)
        check_floating_tensor("directions", directions)
        check_shape("origins", origins, "(..., 3)", origins.dim() >= 1 and origins.shape[-1] == 3)
        check_shape(
            "directions", directions, f"{tuple(origins.shape)} like origins", directions.shape == origins.shape
        )
        check_same_float_dtype(("origins", "directions"), (origins, directions))
        norm = torch.linalg.vector_norm(directions, dim=-1, keepdim=True)
        if validate:
            check_finite("origins", origins)
            check_finite("directions", directions)
            if directions.numel() and not bool((norm > 0).all()):
                bad = int((norm == 0).sum())
                raise ValueError(
                    f"directions must be non-zero, got {bad} zero vectors in a tensor of shape {tuple(directions.shape)}"
                )
        self.origins = origins
        self.directions = directions / norm

    @property
    def shape(self) -> torch.Size:
        """The batch shape `(...)`."""
        return self.origins.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.origins.dtype

    @property
    def device(self) -> torch.device:
        return self.origins.device

    def reshape(self, *shape: int) -> "Rays":
        """The same rays with batch shape ``shape``."""
        return Rays._trusted(self.origins.reshape(*shape, 3), self.directions.reshape(*shape, 3))

    def __getitem__(self, index) -> "Rays":
        """Index the batch dimensions, e.g. ``rays[0]`` or ``rays[mask]``."""
        return Rays._trusted(self.origins[index], self.directions[index])

    def to(self, *args, **kwargs) -> "Rays":
        """Rays moved/cast like ``Tensor.to``."""
        return Rays._trusted(self.origins.to(*args, **kwargs), self.directions.to(*args, **kwargs))

    def __repr__(self) -> str:
        return f"Rays(shape={tuple(self.shape)}, dtype={self.dtype}, device={self.device})"

    @classmethod
    def _trusted(cls, origins: Tensor, unit_directions: Tensor) -> "Rays":
        """Wrap tensors already checked and normalised (no copy, no checks)."""
        rays = cls.__new__(cls)
        rays.origins, rays.directions = origins, unit_directions
        return rays


def _camera_parts(camera):
    """(K, cam_to_world, height, width) of a kornia ``PinholeCamera``."""
    K = camera.intrinsics[..., :3, :3]
    cam_to_world = torch.linalg.inv(camera.extrinsics)  # kornia extrinsics map world -> camera
    height, width = int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0])
    if not (bool((camera.height == height).all()) and bool((camera.width == width).all())):
        raise ValueError("camera: all cameras of a batch must share one image size (height, width)")
    return K, cam_to_world, height, width


def rays_from_pinhole(
    K,
    cam_to_world: Optional[Tensor] = None,
    height: Optional[int] = None,
    width: Optional[int] = None,
) -> Rays:
    """Rays through the pixel centres of pinhole cameras (OpenCV: x right, y down, z forward).

    Pixel (v, u) is centred at image coordinates (u + 0.5, v + 0.5); its ray leaves
    the camera centre along ``R @ K^-1 [u + 0.5, v + 0.5, 1]``.

    Args:
        K: intrinsics `(..., 3, 3)` (fx, fy, cx, cy in pixels), or a
            ``kornia.geometry.camera.PinholeCamera`` (then leave the other arguments out).
        cam_to_world: camera-to-world transforms `(..., 4, 4)` or `(..., 3, 4)`,
            batch dims broadcast with ``K``'s.
        height: image height H in pixels.
        width: image width W in pixels.

    Returns:
        Rays of shape `(..., H, W)`.

    Example:
        >>> K = torch.tensor([[2.0, 0, 1], [0, 2, 1], [0, 0, 1]])
        >>> rays = rays_from_pinhole(K, torch.eye(4), 2, 2)
        >>> rays.shape, rays.origins[0, 0]
        (torch.Size([2, 2]), tensor([0., 0., 0.]))
    """
    if hasattr(K, "intrinsics") and hasattr(K, "extrinsics"):
        if cam_to_world is not None or height is not None or width is not None:
            raise TypeError("rays_from_pinhole: with a PinholeCamera, pass no cam_to_world, height or width")
        K, cam_to_world, height, width = _camera_parts(K)
    check_floating_tensor("K", K)
    check_floating_tensor("cam_to_world", cam_to_world)
    check_shape("K", K, "(..., 3, 3)", K.dim() >= 2 and K.shape[-2:] == (3, 3))
    check_shape(
        "cam_to_world",
        cam_to_world,
        "(..., 4, 4) or (..., 3, 4)",
        cam_to_world.dim() >= 2 and cam_to_world.shape[-1] == 4 and cam_to_world.shape[-2] in (3, 4),
    )
    check_same_float_dtype(("K", "cam_to_world"), (K, cam_to_world))
    for name, size in (("height", height), ("width", width)):
        if isinstance(size, bool) or not isinstance(size, int):
            raise TypeError(f"{name} must be an int, got {type(size).__name__}")
        if size < 0:
            raise ValueError(f"{name} must be >= 0, got {size}")
    try:
        batch = torch.broadcast_shapes(K.shape[:-2], cam_to_world.shape[:-2])
    except RuntimeError as error:
        raise ValueError(
            f"K batch shape {tuple(K.shape[:-2])} and cam_to_world batch shape "
            f"{tuple(cam_to_world.shape[:-2])} do not broadcast"
        ) from error
    u = torch.arange(width, dtype=K.dtype, device=K.device) + 0.5
    v = torch.arange(height, dtype=K.dtype, device=K.device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pixels = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (H, W, 3)
    K_inv = torch.linalg.inv(K)[..., None, None, :, :]  # (..., 1, 1, 3, 3)
    rotation = cam_to_world[..., None, None, :3, :3]
    d_cam = (K_inv @ pixels[..., None])  # (..., H, W, 3, 1)
    directions = (rotation @ d_cam)[..., 0]
    origins = cam_to_world[..., None, None, :3, 3].expand(*batch, height, width, 3)
    directions = directions.expand(*batch, height, width, 3)
    return Rays(origins, directions)
