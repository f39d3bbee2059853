"""The fused march without gradient (``cpp_ext/march.cpp``): ``march_rays``, each ray's kept
intervals walked, looked up and composited in one pass, nothing packed in between.

Its twin is the unfused march of :func:`torchvol.march.integrate.integrate_rays` (placement, nodes,
lookup, compositing: :mod:`~torchvol.ops.intervals`, :mod:`~torchvol.ops.segmented`,
:mod:`~torchvol.ops.trilinear`, :mod:`~torchvol.ops.composite`), which calls this op where
nothing needs a gradient and gives the same values (``tests/ops/test_march.py``).
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp

if has_extension():

    @torch.library.register_fake("torchvol::march_rays")
    def _march_rays_fake(origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell, step,
                         margin, stop_optical_depth, lookup_every, group_occupancy, volume, volume_origin, volume_scale,
                         fractions, weights, emission, color, optical_depth_only):
        rays = origins.shape[0]
        channels = volume.shape[3] - 1 if emission and not optical_depth_only else 0
        return (origins.new_empty((rays, channels)), origins.new_empty(rays),
                origins.new_empty(0 if optical_depth_only else rays))


def march_rays(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, occupancy: Tensor, minorant: Tensor,
    grid_lo: Tensor, inv_cell: Tensor, step: float, margin: float, stop_optical_depth: float, lookup_every: int,
    group_occupancy: Optional[Tensor], volume: Tensor, volume_origin: Tensor, volume_scale: Tensor, rule,
    emission_mode: str = "source", optical_depth_only: bool = False,
) -> Tuple[Optional[Tensor], Tensor, Optional[Tensor]]:
    """Emitted radiance, optical depth and depth of rays `(R, 3)` marched in one C++ pass per ray,
    without gradient (CPU, float32 / float64, the extension loaded: see :func:`use_cpp`).

    Args:
        origins .. group_occupancy: the rays and the walk, as :func:`~torchvol.ops.occupied_intervals`
            takes them (``t_near``, ``path_length`` `(R,)` from the clip): the same intervals are kept.
        volume: `(D, H, W, 1 + C)` channels-last fields, density first then C emission channels
            (C = 0: none), looked up as :func:`~torchvol.ops.trilinear` does with ``volume_origin``,
            ``volume_scale`` `(3,)`.
        rule: a :class:`~torchvol.ops.rules.QuadratureRule`: its node fractions and weights.
        emission_mode: ``"source"`` or ``"color"`` (docs/physics.md (9), (10)).
        optical_depth_only: the optical depth alone (emission not looked up).

    Returns:
        (emitted `(R, C)` or None where C = 0 or ``optical_depth_only``, optical_depth `(R,)`,
        depth `(R,)` = Σ_k w_k m_k or None where ``optical_depth_only``), the values of the
        unfused march.
    """
    if not use_cpp(origins, volume):
        raise RuntimeError("march_rays needs the C++ extension and CPU float32 / float64 tensors; the unfused "
                           "march (torchvol.march.integrate.integrate_rays with PlacementPolicy(fuse_without_grad=False)) "
                           "gives the same values anywhere")
    if emission_mode not in ("source", "color"):
        raise ValueError(f"emission_mode must be 'source' or 'color', got {emission_mode!r}")
    tensors = [t.detach() for t in (origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell)]
    emitted, optical_depth, depth = torch.ops.torchvol.march_rays(
        *tensors, float(step), float(margin), float(stop_optical_depth), int(lookup_every), group_occupancy,
        volume.detach(), volume_origin.detach(), volume_scale.detach(), list(rule.nodes), list(rule.weights),
        volume.shape[3] > 1, emission_mode == "color", bool(optical_depth_only),
    )
    if optical_depth_only:
        return None, optical_depth, None
    return (emitted if emitted.shape[1] > 0 else None), optical_depth, depth
