"""Trilinear lookup (``cpp_ext/trilinear.cpp``): ``trilinear``, with its own backward op
(``grid_sample`` on CPU runs on one thread for a single volume).

(``torchvol.ops.trilinear`` is the function, which shadows this module there: import from
``torchvol.ops.trilinear`` with ``from ... import``.)
"""
import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import FLOATS, use_cpp


def trilinear_torch(volume: Tensor, points: Tensor, origin: Tensor, scale: Tensor) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.trilinear`` (``grid_sample``, border padding).

    Args:
        volume: `(D, H, W, C)` values at integer positions 0 .. n - 1 per axis.
        points: `(P, 3)`; the continuous index of a point is ``(points - origin) * scale``
            per axis (x indexes W, y H, z D), clamped to [0, n - 1].
        origin, scale: `(3,)`.

    Returns:
        `(P, C)`, differentiable with respect to ``volume`` and ``points``.
    """
    sizes = torch.tensor(volume.shape[:3][::-1], dtype=points.dtype, device=points.device)  # (W, H, D)
    coords = (points - origin) * (scale * 2.0 / (sizes - 1).clamp_min(1)) - 1.0  # index 0 -> -1, n - 1 -> +1
    values = torch.nn.functional.grid_sample(
        volume.permute(3, 0, 1, 2)[None], coords.reshape(1, 1, 1, -1, 3), mode="bilinear", padding_mode="border",
        align_corners=True,
    )
    return values.reshape(volume.shape[3], -1).transpose(0, 1)


if has_extension():

    @torch.library.register_fake("torchvol::trilinear")
    def _trilinear_fake(volume, points, origin, scale):
        return volume.new_empty((points.shape[0], volume.shape[3]))

    @torch.library.register_fake("torchvol::trilinear_backward")
    def _trilinear_backward_fake(grad, volume, points, origin, scale, volume_grad, points_grad):
        # The op's volume gradient has the volume's layout where that is a dense permutation (as empty_like).
        return (torch.empty_like(volume) if volume_grad else volume.new_empty(0),
                points.new_empty(points.shape) if points_grad else points.new_empty(0))

    def _trilinear_setup(ctx, inputs, output):
        volume, points, origin, scale = inputs
        ctx.save_for_backward(volume, points, origin, scale)

    def _trilinear_backward(ctx, grad):
        # First order only: the backward op itself is not differentiable.
        volume, points, origin, scale = ctx.saved_tensors
        want_volume, want_points = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_volume, grad_points = torch.ops.torchvol.trilinear_backward(
            grad.contiguous(), volume, points, origin, scale, want_volume, want_points
        )
        return grad_volume if want_volume else None, grad_points if want_points else None, None, None

    torch.library.register_autograd("torchvol::trilinear", _trilinear_backward, setup_context=_trilinear_setup)


def trilinear(volume: Tensor, points: Tensor, origin: Tensor, scale: Tensor) -> Tensor:
    """Trilinear lookup `(D, H, W, C)` x points `(P, 3)` -> `(P, C)` (see :func:`trilinear_torch`):
    the C++ op on CPU (parallel over points, with its own backward), its twin elsewhere."""
    # The points' device and the volume's dtype decide (the op checks that the others share it).
    if use_cpp(points, dtypes=None) and volume.dtype in FLOATS:
        return torch.ops.torchvol.trilinear(volume, points, origin.detach(), scale.detach())
    return trilinear_torch(volume, points, origin, scale)
