"""Compositing along rays (``cpp_ext/composite.cpp``): ``composite_rays``, the per-ray emitted
radiance, optical depth and depth of packed intervals in one pass, with its own backward op.

Its twin is :func:`torchvol.quadrature.composite` (and the depth sum), the torch compositing it
fuses: imported where it is used, since torchvol.quadrature imports this package (its
scans and sums are :mod:`torchvol.ops.segmented`'s).
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

from .._ext import has_extension
from ._dispatch import use_cpp
from .segmented import segmented_sum


def composite_rays_torch(
    density: Tensor,
    length: Tensor,
    midpoint: Tensor,
    offsets: Tensor,
    emission: Optional[Tensor] = None,
    emission_mode: str = "source",
) -> Tuple[Optional[Tensor], Tensor, Tensor]:
    """Pure-torch twin of ``torch.ops.torchvol.composite_rays``: :func:`~torchvol.quadrature.composite` and
    the depth sum.

    Returns:
        (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)` = Σ_k w_k m_k with
        ``midpoint`` m_k `(M,)` the distance of interval k's midpoint).
    """
    from ..quadrature import composite

    result = composite(density, length, offsets, emission, emission_mode)
    return result.emitted, result.optical_depth, segmented_sum(result.weights * midpoint, offsets)


if has_extension():

    @torch.library.register_fake("torchvol::composite_rays")
    def _composite_rays_fake(density, length, midpoint, offsets, emission, color):
        rays = offsets.shape[0] - 1
        channels = 0 if emission is None else emission.shape[1]
        return density.new_empty((rays, channels)), density.new_empty(rays), density.new_empty(rays)

    @torch.library.register_fake("torchvol::composite_rays_backward")
    def _composite_rays_backward_fake(grad_emitted, grad_optical_depth, grad_depth, density, length, midpoint,
                                      offsets, emission, color, length_grad=True, midpoint_grad=True):
        channels = 0 if emission is None else emission.shape[1]
        m = density.shape[0]
        return (density.new_empty(m), density.new_empty(m if length_grad else 0),
                density.new_empty(m if midpoint_grad else 0), density.new_empty((m, channels)))

    def _composite_rays_setup(ctx, inputs, output):
        density, length, midpoint, offsets, emission, color = inputs
        ctx.save_for_backward(density, length, midpoint, offsets, emission)
        ctx.color = color

    def _composite_rays_backward(ctx, grad_emitted, grad_optical_depth, grad_depth):
        # First order only: the backward op itself is not differentiable.
        density, length, midpoint, offsets, emission = ctx.saved_tensors
        rays = offsets.shape[0] - 1
        channels = 0 if emission is None else emission.shape[1]
        zeros = lambda *shape: density.new_zeros(shape)  # noqa: E731 - outputs no loss used
        need = ctx.needs_input_grad
        grads = torch.ops.torchvol.composite_rays_backward(
            zeros(rays, channels) if grad_emitted is None else grad_emitted.contiguous(),
            zeros(rays) if grad_optical_depth is None else grad_optical_depth.contiguous(),
            zeros(rays) if grad_depth is None else grad_depth.contiguous(),
            density, length, midpoint, offsets, emission, ctx.color, need[1], need[2],
        )
        grad_density, grad_length, grad_midpoint, grad_emission = (g if n else None for g, n in zip(grads, (
            need[0], need[1], need[2], need[4])))
        return grad_density, grad_length, grad_midpoint, None, grad_emission, None

    torch.library.register_autograd(
        "torchvol::composite_rays", _composite_rays_backward, setup_context=_composite_rays_setup
    )


def composite_rays(
    density: Tensor,
    length: Tensor,
    midpoint: Tensor,
    offsets: Tensor,
    emission: Optional[Tensor] = None,
    emission_mode: str = "source",
) -> Tuple[Optional[Tensor], Tensor, Tensor]:
    """Per-ray emitted radiance, optical depth and depth of packed intervals, in one fused pass.

    The same values as :func:`composite_rays_torch` (see :func:`~torchvol.quadrature.composite` for the
    arguments; ``midpoint`` `(M,)` as there), from the C++ op on CPU, which
    accumulates in float64 and has its own backward (density, length, midpoint and
    emission); the twin elsewhere. Transmittance and weights per interval are not
    materialised: use :func:`~torchvol.quadrature.composite` for those.
    """
    if emission_mode not in ("source", "color"):
        raise ValueError(f"emission_mode must be 'source' or 'color', got {emission_mode!r}")
    if use_cpp(density):
        emitted, optical_depth, depth = torch.ops.torchvol.composite_rays(
            density, length, midpoint, offsets, emission, emission_mode == "color"
        )
        return (None if emission is None else emitted), optical_depth, depth
    return composite_rays_torch(density, length, midpoint, offsets, emission, emission_mode)
