"""Compositing along rays (``cpp_ext/composite.cpp``): ``composite_rays``, the per-ray emitted
radiance, optical depth and depth of packed intervals in one pass, with its own backward op.

Its twin is :func:`composite` (and the depth sum), the torch compositing it fuses, here too
with its parts (``interval_emission``, ``exprel_neg``); the scans and sums are
:mod:`torchvol.ops.segmented`'s.
"""
from typing import Optional, Tuple

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp
from .segmented import segmented_cumsum, segmented_sum


def exprel_neg(x: Tensor) -> Tensor:
    """(1 - exp(-x)) / x for x >= 0, finite with finite gradients at x = 0.

    ``-expm1(-x) / x`` is accurate in value, but autograd's quotient-rule
    derivative cancels catastrophically for small x, so below 1e-2 a Taylor
    series (7 terms, error < 1e-17) is used; the other branch is evaluated at a
    safe x there so no NaN reaches the backward of ``torch.where``.
    """
    small = x < 1e-2
    x_safe = torch.where(small, torch.ones_like(x), x)
    direct = -torch.expm1(-x_safe) / x_safe
    # Σ_{n=0}^{6} (-x)^n / (n + 1)!  by Horner's rule.
    series = torch.full_like(x, 1.0 / math.factorial(7))
    for n in range(5, -1, -1):
        series = 1.0 / math.factorial(n + 1) - x * series
    return torch.where(small, series, direct)


class Composite(NamedTuple):
    """Result of :func:`composite` for `R` rays and `M` packed intervals.

    Attributes:
        emitted: ∫ T L_e ds per ray `(R, C)`, or None without emission.
        optical_depth: τ along each ray `(R,)`.
        transmittance_before: T at the start of each interval `(M,)`.
        weights: probability of an interaction in each interval, T_k (1 - e^{-τ_k}) `(M,)`.
    """

    emitted: Optional[Tensor]
    optical_depth: Tensor
    transmittance_before: Tensor
    weights: Tensor


def composite(
    density: Tensor,
    length: Tensor,
    offsets: Tensor,
    emission: Optional[Tensor] = None,
    emission_mode: str = "source",
) -> Composite:
    """Integrate piecewise-constant σ̄ (and L̄) exactly over each interval and sum along rays.

    Transmittance is exp of the exclusive per-ray cumulative optical depth, scanned
    and summed in float64 (docs/design.md §5): never a product of (1 - α).

    Args:
        density: σ̄ per interval `(M,)`.
        length: δ per interval `(M,)`.
        offsets: `(R + 1,)` per-ray starts in the packed arrays.
        emission: L̄ per interval `(M, C)` or None.
        emission_mode: ``"source"``: emission is L_e per unit length; ``"color"``:
            the source is σ̄·c with c = emission.
    """
    tau = density * length  # optical depth of each interval
    # Both scans accumulate in float64 inside (docs/design.md §5) and round once.
    before = segmented_cumsum(tau, offsets)
    transmittance_before = torch.exp(-before)
    optical_depth = segmented_sum(tau, offsets)
    weights = transmittance_before * -torch.expm1(-tau)
    emitted = None
    if emission is not None:
        per_interval = interval_emission(transmittance_before, weights, tau, length, emission, emission_mode)
        emitted = segmented_sum(per_interval, offsets)
    return Composite(emitted, optical_depth, transmittance_before, weights)


def interval_emission(transmittance_before: Tensor, weights: Tensor, tau: Tensor, length: Tensor,
                      emission: Tensor, emission_mode: str = "source") -> Tensor:
    """Each interval's emitted radiance seen from the ray origin, `(M, C)` (docs/physics.md (9), (10)):
    T_k L̄_k δ_k (1 - e^{-τ_k}) / τ_k (``"source"``, finite as τ -> 0) or w_k c̄_k (``"color"``),
    from T before each interval, the weights w `(M,)`, τ `(M,)`, δ `(M,)` and L̄ or c̄ `(M, C)`."""
    if emission_mode == "color":
        return weights[:, None] * emission
    return (transmittance_before * length * exprel_neg(tau))[:, None] * emission


def composite_rays_torch(
    density: Tensor,
    length: Tensor,
    midpoint: Tensor,
    offsets: Tensor,
    emission: Optional[Tensor] = None,
    emission_mode: str = "source",
) -> Tuple[Optional[Tensor], Tensor, Tensor]:
    """Pure-torch twin of ``torch.ops.torchvol.composite_rays``: :func:`composite` and
    the depth sum.

    Returns:
        (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)` = Σ_k w_k m_k with
        ``midpoint`` m_k `(M,)` the distance of interval k's midpoint).
    """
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

    The same values as :func:`composite_rays_torch` (see :func:`composite` for the
    arguments; ``midpoint`` `(M,)` as there), from the C++ op on CPU, which
    accumulates in float64 and has its own backward (density, length, midpoint and
    emission); the twin elsewhere. Transmittance and weights per interval are not
    materialised: use :func:`composite` for those.
    """
    if emission_mode not in ("source", "color"):
        raise ValueError(f"emission_mode must be 'source' or 'color', got {emission_mode!r}")
    if use_cpp(density):
        emitted, optical_depth, depth = torch.ops.torchvol.composite_rays(
            density, length, midpoint, offsets, emission, emission_mode == "color"
        )
        return (None if emission is None else emitted), optical_depth, depth
    return composite_rays_torch(density, length, midpoint, offsets, emission, emission_mode)
