"""Optical-depth bounds along rays (``cpp_ext/reach.cpp``): ``optical_depth_reaches``, render's
early-termination check (can a ray's optical depth reach the stop at all?)."""
import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp
from .collisions import sample_collisions_torch


def optical_depth_reaches_torch(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    path_length: Tensor,
    bound: Tensor,
    grid_lo: Tensor,
    cell: Tensor,
    threshold: float,
) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.optical_depth_reaches``: the whole integral by the
    DDA walk of :func:`sample_collisions_torch` (no collisions drawn), compared once."""
    no_collisions = torch.zeros_like(bound)
    walk = sample_collisions_torch(
        origins, directions, t_near, t_near + path_length, no_collisions, bound, grid_lo, cell, 0
    )
    return walk.control_optical_depth >= threshold


if has_extension():

    @torch.library.register_fake("torchvol::optical_depth_reaches")
    def _optical_depth_reaches_fake(origins, directions, t_near, path_length, bound, grid_lo, cell, threshold):
        return origins.new_empty(origins.shape[0], dtype=torch.bool)


def optical_depth_reaches(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    path_length: Tensor,
    bound: Tensor,
    grid_lo: Tensor,
    cell: Tensor,
    threshold: float,
) -> Tensor:
    """`(R,)` bool: whether ∫ bound ds along each ray over ``[t_near, t_near + path_length]``
    reaches ``threshold``, with ``bound`` a piecewise-constant `(Dc, Hc, Wc)` field over cells of
    size ``cell`` `(3,)` (x, y, z) from ``grid_lo`` `(3,)` (exact per cell: a DDA walk). With
    ``bound`` a majorant of the density, False means the ray's optical depth stays below
    ``threshold``. The C++ op on CPU (each walk ends once its answer is known), its torch twin
    elsewhere; no gradients.
    """
    args = [a.detach() for a in (origins, directions, t_near, path_length, bound, grid_lo, cell)]
    if use_cpp(origins, dtypes=None):
        return torch.ops.torchvol.optical_depth_reaches(*args, float(threshold))
    return optical_depth_reaches_torch(*args, float(threshold))
