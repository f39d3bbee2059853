"""The total-variation prior of a fit (``cpp_ext/total_variation.cpp``): ``total_variation_3d``,
with its own backward op, ``total_variation_3d_accumulate_`` (its gradient added to a buffer in
one pass: what a fit step needs), and their torch twins."""
import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp


def _neighbour_differences(volume: Tensor):
    """(axis, next cell − this cell along it) for the last three axes of ``volume`` with more than one cell."""
    for axis in (-3, -2, -1):
        n = volume.shape[axis]
        if n > 1:
            yield axis, volume.narrow(axis, 1, n - 1) - volume.narrow(axis, 0, n - 1)


def total_variation_3d_torch(volume: Tensor) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.total_variation_3d`` (see :func:`total_variation_3d`);
    differentiable by autograd."""
    return sum((difference.abs().mean() for _, difference in _neighbour_differences(volume)),
               volume.new_zeros(()))


def total_variation_3d_backward_torch(grad: Tensor, volume: Tensor) -> Tensor:
    """The gradient of ``grad * total_variation_3d(volume)`` with respect to ``volume``, written into one
    volume in the order the C++ op sums it (bit for bit the same): per axis, +sign(difference) / count
    on the pair's second cell, then −sign(difference) / count on its first."""
    out = torch.zeros_like(volume, memory_format=torch.contiguous_format)
    for axis, difference in _neighbour_differences(volume):
        term = difference.sign_().mul_(grad / difference.numel())
        n = volume.shape[axis]
        out.narrow(axis, 1, n - 1).add_(term)
        out.narrow(axis, 0, n - 1).sub_(term)
    return out


class _TotalVariation3d(torch.autograd.Function):
    """The twin's expression with the gradient written into one volume: autograd's own would add each of
    the 6 slices into a fresh volume of its own."""

    @staticmethod
    def forward(ctx, volume: Tensor) -> Tensor:
        ctx.save_for_backward(volume)
        return total_variation_3d_torch(volume)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (volume,) = ctx.saved_tensors
        return total_variation_3d_backward_torch(grad, volume)


if has_extension():

    @torch.library.register_fake("torchvol::total_variation_3d")
    def _total_variation_3d_fake(volume):
        return volume.new_empty(())

    @torch.library.register_fake("torchvol::total_variation_3d_backward")
    def _total_variation_3d_backward_fake(grad, volume):
        return torch.empty_like(volume, memory_format=torch.contiguous_format)

    def _total_variation_setup(ctx, inputs, output):
        ctx.save_for_backward(inputs[0])

    def _total_variation_backward(ctx, grad):
        (volume,) = ctx.saved_tensors
        if torch.is_grad_enabled() and (grad.requires_grad or volume.requires_grad):
            # A graph of the gradient is asked for (double backward): the twin's ops, the same values.
            return total_variation_3d_backward_torch(grad, volume)
        return torch.ops.torchvol.total_variation_3d_backward(grad, volume)

    torch.library.register_autograd("torchvol::total_variation_3d", _total_variation_backward,
                                    setup_context=_total_variation_setup)

    @torch.library.register_fake("torchvol::total_variation_3d_accumulate_")
    def _total_variation_3d_accumulate_fake(out, volume, weight):
        return None


def total_variation_3d(volume: Tensor) -> Tensor:
    """Sum over the last three axes of `(..., D, H, W)` of the mean absolute difference between
    neighbouring cells along the axis (an axis of one cell adds nothing); differentiable (twice too).

    The C++ op on CPU (the value and the gradient in one pass over the volume each, in parallel;
    the gradient equal bit for bit to the twin's, the value accumulated in double), the twin
    elsewhere. Its gradient is Σ_axes ±sign(difference) / count on both cells of each pair
    (sign(0) = 0: flat regions get none).

    Example:
        >>> total_variation_3d(torch.arange(8.0).reshape(2, 2, 2))
        tensor(7.)
    """
    if volume.dim() < 3:
        raise ValueError(f"total_variation_3d: volume must have shape (..., D, H, W), got {tuple(volume.shape)}")
    if use_cpp(volume):
        return torch.ops.torchvol.total_variation_3d(volume)
    return _TotalVariation3d.apply(volume)


def total_variation_3d_accumulate_(out: Tensor, volume: Tensor, weight: float) -> Tensor:
    """Adds the gradient of ``weight * total_variation_3d(volume)`` to ``out`` (contiguous, the volume's
    shape and dtype, not the volume itself) in place, and returns ``out``: what a fit's prior adds to the
    gradient of its data term, without the value and without a volume of its own (one pass over the
    volume on CPU). Bit for bit ``out + total_variation_3d_backward_torch(weight, volume)``; no graph."""
    if (tuple(out.shape) != tuple(volume.shape) or out.dtype != volume.dtype or not out.is_contiguous()
            or out.device != volume.device):
        raise ValueError(f"total_variation_3d_accumulate_: out must be a contiguous {volume.dtype} tensor of shape "
                         f"{tuple(volume.shape)} on {volume.device}, got {out.dtype} {tuple(out.shape)} on {out.device}"
                         f"{'' if out.is_contiguous() else ' (not contiguous)'}")
    if volume.dim() < 3:
        raise ValueError(f"total_variation_3d_accumulate_: volume must have shape (..., D, H, W), got "
                         f"{tuple(volume.shape)}")
    with torch.no_grad():
        if use_cpp(volume, out):
            torch.ops.torchvol.total_variation_3d_accumulate_(out, volume, float(weight))
        else:
            out.add_(total_variation_3d_backward_torch(torch.tensor(float(weight), dtype=volume.dtype,
                                                                    device=volume.device), volume))
    return out
