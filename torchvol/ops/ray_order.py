"""Ray order (``cpp_ext/ray_order.cpp``): sort keys of rays by where they cross the box."""
import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp
from .ray_box import ray_end_points


def ray_order_keys_torch(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor, bits: int
) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.ray_order_keys``: `(R,)` int64 sort keys.

    The 6-D Morton code of each ray's entry point ``origins + t_near * directions`` and exit
    point (``path_length`` further) in box units, each coordinate quantised to ``bits``
    bits (truncated, clamped to ``[0, 2^bits - 1]``, NaN as 0; entry x, y, z, exit x, y, z
    take bit offsets 0 .. 5 of every 6): rays with close end points get close keys. Rays
    whose ``path_length`` is not > 0 get ``1 << (6 * bits)``, after all others.
    """
    levels = 1 << bits
    scaled = ray_end_points(origins, directions, t_near, path_length, bounds) * levels
    q = torch.where(scaled > 0, scaled, torch.zeros_like(scaled)).clamp(max=levels - 1).long()
    key = torch.zeros(q.shape[0], dtype=torch.int64, device=q.device)
    for j in range(bits):
        for axis in range(6):
            key |= ((q[:, axis] >> j) & 1) << (6 * j + axis)
    return torch.where(path_length > 0, key, torch.full_like(key, 1 << (6 * bits)))


if has_extension():

    @torch.library.register_fake("torchvol::ray_order_keys")
    def _ray_order_keys_fake(origins, directions, t_near, path_length, bounds, bits):
        return origins.new_empty(origins.shape[0], dtype=torch.int64)


def ray_order_keys(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor, bits: int
) -> Tensor:
    """Sort keys `(R,)` of rays by where they cross the box (see :func:`ray_order_keys_torch`):
    the C++ op on CPU (one pass, several times faster than the twin's chain of tensor ops),
    the twin elsewhere. Everything is taken in ``origins``' dtype. Carries no gradient."""
    args = tuple(t.detach().to(origins.dtype) for t in (origins, directions, t_near, path_length, bounds))
    if use_cpp(origins):
        return torch.ops.torchvol.ray_order_keys(*args, bits)
    return ray_order_keys_torch(*args, bits)
