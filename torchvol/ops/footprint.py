"""Coarse bounds of a trilinear field (``cpp_ext/footprint.cpp``): ``footprint_bounds`` (majorant
and minorant per coarse cell), ``occupied_voxels`` (the fine cells an occupancy grid keeps) and
``window_reduce`` (the pooling of such grids over windows of cells)."""
import math
from typing import Tuple

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import FLOATS_AND_BOOL, use_cpp


def _footprint_pool_axis(x: Tensor, axis: int, s: int, reduce_max: bool) -> Tensor:
    """Footprint reduction along one axis: length n -> ceil(n / s) (see :func:`footprint_bounds_torch`)."""
    n = x.shape[axis]
    n_coarse = math.ceil(n / s)
    if n_coarse * s > n:  # pad the last block with the border value (clamping)
        edge = x.narrow(axis, n - 1, 1)
        x = torch.cat([x, edge.expand(*x.shape[:axis], n_coarse * s - n, *x.shape[axis + 1 :])], dim=axis)
    blocks = x.unflatten(axis, (n_coarse, s))
    pairwise = torch.maximum if reduce_max else torch.minimum
    inner = blocks.select(axis + 1, 0)
    for i in range(1, s):  # elementwise over strided views: vectorised, unlike amax over a strided dim
        inner = pairwise(inner, blocks.select(axis + 1, i))
    first, last = blocks.select(axis + 1, 0), blocks.select(axis + 1, s - 1)
    # The fine centre just before the block (clamped at 0) and just after it (clamped at n - 1).
    before = torch.cat([first.narrow(axis, 0, 1), last.narrow(axis, 0, n_coarse - 1)], dim=axis)
    after = torch.cat([first.narrow(axis, 1, n_coarse - 1), last.narrow(axis, n_coarse - 1, 1)], dim=axis)
    return pairwise(inner, pairwise(before, after))


def footprint_bounds_torch(volume: Tensor, cell_size: int) -> Tuple[Tensor, Tensor]:
    """Pure-torch twin of ``torch.ops.torchvol.footprint_bounds``.

    1-D picture: fine centres at (i + 0.5) Δ; coarse cell c spans [c s Δ, (c + 1) s Δ],
    where the trilinear field uses fine indices c s - 1 ... (c + 1) s (clamped to the
    grid): the cell's own block of s values and one neighbour on each side. A max
    over a box is separable, so it runs along one axis at a time, as reshapes and
    elementwise reductions.

    Args:
        volume: `(D, H, W)` cell-centred values.
        cell_size: fine cells per coarse cell along each axis, >= 1.

    Returns:
        (max, min), each `(ceil(D / s), ceil(H / s), ceil(W / s))`.
    """
    bounds = []
    for reduce_max in (True, False):
        x = volume
        for axis in range(3):
            x = _footprint_pool_axis(x, axis, cell_size, reduce_max)
        bounds.append(x)
    return bounds[0], bounds[1]


if has_extension():

    @torch.library.register_fake("torchvol::footprint_bounds")
    def _footprint_bounds_fake(volume, cell_size):
        shape = [-(-n // cell_size) for n in volume.shape]
        return volume.new_empty(shape), volume.new_empty(shape)


def footprint_bounds(volume: Tensor, cell_size: int) -> Tuple[Tensor, Tensor]:
    """Majorant and minorant of a trilinear `(D, H, W)` field per coarse cell (no gradient;
    bool volumes: any and all): the C++ op on CPU (both at once, one coarse z-slab at a
    time), its torch twin elsewhere."""
    volume = volume.detach()
    if use_cpp(volume, dtypes=FLOATS_AND_BOOL):
        return torch.ops.torchvol.footprint_bounds(volume, int(cell_size))
    return footprint_bounds_torch(volume, cell_size)


def occupied_voxels_torch(density: Tensor, emission: Tensor, threshold: float) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.occupied_voxels``: where density `(D, H, W)` >
    threshold or any channel of emission `(C, D, H, W)` is non-zero, bool `(D, H, W)`."""
    return (density > threshold) | (emission != 0).any(dim=0)


if has_extension():

    @torch.library.register_fake("torchvol::occupied_voxels")
    def _occupied_voxels_fake(density, emission, threshold):
        return torch.empty_like(density, dtype=torch.bool, memory_format=torch.contiguous_format)


def occupied_voxels(density: Tensor, emission: Tensor, threshold: float) -> Tensor:
    """Bool `(D, H, W)`: density > threshold or some emission channel non-zero (no gradient);
    the C++ op on CPU (one pass), its twin elsewhere."""
    density, emission = density.detach(), emission.detach()
    if use_cpp(density):
        return torch.ops.torchvol.occupied_voxels(density, emission, float(threshold))
    return occupied_voxels_torch(density, emission, threshold)


def window_reduce_torch(volume: Tensor, span: int, take_max: bool) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.window_reduce``: ``out[i] = max`` (or min)
    of ``volume[i : i + span + 1]`` per axis of a `(D, H, W)` grid, truncated at the end
    (bool grids: any)."""
    if volume.dtype == torch.bool:
        if not take_max:
            raise ValueError("window_reduce: bool volumes take the max (any)")
        reduce = torch.logical_or
    else:
        reduce = torch.maximum if take_max else torch.minimum
    x = volume
    for axis in range(3):  # separable: one axis at a time
        n = x.shape[axis]
        out = x
        for shift in range(1, min(span, n - 1) + 1):
            # Shifted by `shift`, the tail repeating values already in its window.
            shifted = torch.cat([x.narrow(axis, shift, n - shift), x.narrow(axis, n - shift, shift)], dim=axis)
            out = reduce(out, shifted)
        x = out
    return x if x is not volume else x.clone()


if has_extension():

    @torch.library.register_fake("torchvol::window_reduce")
    def _window_reduce_fake(volume, span, take_max):
        return torch.empty_like(volume, memory_format=torch.contiguous_format)


def window_reduce(volume: Tensor, span: int, take_max: bool) -> Tensor:
    """Max (``take_max``) or min of a `(D, H, W)` grid over windows of ``span + 1`` cells per
    axis, starting at each cell (see :func:`window_reduce_torch`); the C++ op on CPU."""
    if use_cpp(volume, dtypes=FLOATS_AND_BOOL):
        return torch.ops.torchvol.window_reduce(volume, span, take_max)
    return window_reduce_torch(volume, span, take_max)
