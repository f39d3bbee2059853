"""One channels-last volume from density and emission (``cpp_ext/stack.cpp``): ``stack_channels``,
the `(D, H, W, 1 + C)` volume that one trilinear lookup of every field reads, and
``stack_channels_into``, the same volume written into a buffer the caller keeps."""
import torch
from torch import Tensor

from ._ext import has_extension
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

    @torch.library.register_fake("torchvol::stack_channels_into")
    def _stack_channels_into_fake(density, emission, out):
        return None


def stack_channels(density: Tensor, emission: Tensor) -> Tensor:
    """Density `(D, H, W)` and emission `(C, D, H, W)` as one volume `(D, H, W, 1 + C)`, each voxel's
    channels side by side: ``out[..., 0] = density``, ``out[..., 1 + c] = emission[c]`` (the same
    tensor as :func:`stack_channels_torch`, bit for bit; differentiable). The C++ op on CPU (one
    pass over the voxels, parallel; ``torch.cat`` of the permuted emission reads it strided and is
    several times slower), the twin elsewhere."""
    if use_cpp(density, emission) and density.dtype == emission.dtype:
        return torch.ops.torchvol.stack_channels(density, emission)
    return stack_channels_torch(density, emission)


def stack_channels_into(density: Tensor, emission: Tensor, out: Tensor) -> Tensor:
    """:func:`stack_channels` written into ``out`` (contiguous, `(D, H, W, 1 + C)`, the inputs'
    dtype and device), which is returned; not differentiable (the inputs' gradients do not flow
    to ``out``). The C++ op on CPU, the twin's ``copy_`` elsewhere. A buffer kept from call to
    call costs no fresh pages: on a large volume, faulting a fresh buffer's pages in costs
    several times the copy (docs/design.md §6)."""
    shape = (*density.shape, 1 + emission.shape[0]) if density.dim() == 3 and emission.dim() == 4 else None
    if shape is None or tuple(out.shape) != shape or out.dtype != density.dtype or not out.is_contiguous():
        raise ValueError(f"stack_channels_into: out must be a contiguous {density.dtype} tensor of shape "
                         f"{shape or '(D, H, W, 1 + C)'} for density {tuple(density.shape)} and emission "
                         f"{tuple(emission.shape)}, got {out.dtype} {tuple(out.shape)}"
                         f"{'' if out.is_contiguous() else ' (not contiguous)'}")
    with torch.no_grad():
        if use_cpp(density, emission, out) and density.dtype == emission.dtype:
            torch.ops.torchvol.stack_channels_into(density, emission, out)
        else:
            out.copy_(stack_channels_torch(density, emission))
    return out
