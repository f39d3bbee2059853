"""One channels-last volume from density and emission (``cpp_ext/stack.cpp``): ``stack_channels``,
the `(D, H, W, 1 + C)` volume that one trilinear lookup of every field reads."""
import torch
from torch import Tensor

from .._ext import has_extension
from ._dispatch import use_cpp


def stack_channels_torch(density: Tensor, emission: Tensor) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.stack_channels`` (see :func:`stack_channels`);
    differentiable."""
    return torch.cat([density[..., None], emission.permute(1, 2, 3, 0)], dim=-1)


if has_extension():

    @torch.library.register_fake("torchvol::stack_channels")
    def _stack_channels_fake(density, emission):
        return density.new_empty((*density.shape, 1 + emission.shape[0]))

    def _stack_channels_backward(ctx, grad):
        # The slices of the gradient, as torch.cat's backward gives them (views, no copy).
        return grad[..., 0], grad[..., 1:].permute(3, 0, 1, 2)

    torch.library.register_autograd("torchvol::stack_channels", _stack_channels_backward)


def stack_channels(density: Tensor, emission: Tensor) -> Tensor:
    """Density `(D, H, W)` and emission `(C, D, H, W)` as one volume `(D, H, W, 1 + C)`, each voxel's
    channels side by side: ``out[..., 0] = density``, ``out[..., 1 + c] = emission[c]`` (the same
    tensor as :func:`stack_channels_torch`, bit for bit; differentiable). The C++ op on CPU (one
    pass over the voxels, parallel; ``torch.cat`` of the permuted emission reads it strided and is
    several times slower), the twin elsewhere."""
    if use_cpp(density, emission) and density.dtype == emission.dtype:
        return torch.ops.torchvol.stack_channels(density, emission)
    return stack_channels_torch(density, emission)
