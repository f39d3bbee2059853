"""Empty-space skipping and early termination (``cpp_ext/intervals.cpp``): ``occupied_intervals``,
the kept fixed-step intervals of each ray, packed."""
from typing import Optional, Tuple

import torch
from torch import Tensor

from ._ext import has_extension
from ._dispatch import use_cpp
from .segmented import segment_ids


def occupied_intervals_torch(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    path_length: Tensor,
    occupancy: Tensor,
    minorant: Tensor,
    grid_lo: Tensor,
    inv_cell: Tensor,
    step: float,
    margin: float,
    stop_optical_depth: float,
    lookup_every: int = 1,
    group_occupancy: Optional[Tensor] = None,
    max_elements: int = 1 << 22,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Pure-torch twin of ``torch.ops.torchvol.occupied_intervals`` (same semantics, same numbers).

    Each ray's path of length L inside the box is cut into intervals
    ``[k step, min((k + 1) step, L)]`` from its entry point ``origins + t_near * directions``.
    Interval k is kept when ``occupancy[i]`` is true at ``i``, the per-axis minimum of
    the coarse-cell indices ``floor((entry - grid_lo) * inv_cell + s * directions * inv_cell)``
    of its two end points s widened by ``margin`` (the grids
    are pooled so that this one cell stands for every cell the interval can touch).
    Along each ray the kept intervals' ``minorant[i] * length`` is summed; the ray
    stops after the interval where the sum reaches ``stop_optical_depth``.

    Args:
        origins, directions: `(R, 3)`.
        t_near, path_length: `(R,)` box entry and length inside the box.
        occupancy: pooled occupancy, bool `(Dc, Hc, Wc)`.
        minorant: pooled lower bound of the density, `(Dc, Hc, Wc)`.
        grid_lo: `(3,)` world position of the coarse grid's corner (x, y, z).
        inv_cell: `(3,)` inverse coarse cell size per axis.
        step: interval length; margin: widening of the end points (world units);
        stop_optical_depth: early termination threshold (``inf`` never stops).
        lookup_every: G > 1 without ``group_occupancy`` needs ``occupancy`` true everywhere:
            the bound is then summed per group of G intervals (the walk at step ``G * step``,
            with ``minorant`` pooled for it), and a ray keeps its first
            ``min(ceil(L / step), G * groups kept)`` intervals.
        group_occupancy: ``occupancy`` pooled once more over the windows of G intervals
            (bool, its shape): the C++ walk passes groups empty there with one lookup; the
            kept intervals are those of ``lookup_every=1`` (this twin computes them so).
        max_elements: rays are processed in chunks of about this many intervals.

    Returns:
        ``(ray_index (M,), interval_index (M,), offsets (R + 1,))``, int64; ray r's
        intervals are ``offsets[r]:offsets[r + 1]``, in order along the ray.
    """
    n_rays = origins.shape[0]
    if group_occupancy is not None:
        lookup_every = 1  # groups only speed up the C++ walk: the same intervals
    elif lookup_every > 1 and not bool(occupancy.all()):
        raise ValueError("occupied_intervals: lookup_every > 1 needs an occupancy that is true everywhere, "
                         "or a group_occupancy")
    if lookup_every > 1:
        _, _, group_offsets = occupied_intervals_torch(
            origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell, step * lookup_every,
            margin, stop_optical_depth, 1, None, max_elements,
        )
        n_per_ray = torch.ceil(path_length / step).to(torch.int64).clamp_min(0)
        counts = torch.minimum(n_per_ray, group_offsets.diff() * lookup_every)
        offsets = torch.cat([counts.new_zeros(1), torch.cumsum(counts, dim=0)])
        ray_index = segment_ids(offsets)
        return ray_index, torch.arange(ray_index.shape[0], device=origins.device) - offsets[:-1][ray_index], offsets
    dims = torch.tensor(occupancy.shape[::-1], device=origins.device)  # (W, H, D): x, y, z
    n_per_ray = torch.ceil(path_length / step).to(torch.int64).clamp_min(0)
    n_max = int(n_per_ray.max()) if n_rays else 0
    rays_per_chunk = max(1, max_elements // max(n_max, 1))
    ray_parts, interval_parts, count_parts = [], [], []
    k = torch.arange(n_max, device=origins.device)
    start = k.to(origins.dtype) * step
    for lo in range(0, n_rays, rays_per_chunk):
        sl = slice(lo, lo + rays_per_chunk)
        length = path_length[sl, None]
        delta = (length - start).clamp(min=0.0, max=step)
        entry = origins[sl] + t_near[sl, None] * directions[sl]
        # Coarse-cell coordinate along the ray, linear in s: u(s) = (entry - lo) / cell + s * direction / cell.
        u0 = ((entry - grid_lo) * inv_cell)[:, None, :]
        du = (directions[sl] * inv_cell)[:, None, :]

        def cell(s):
            index = torch.floor(u0 + s[..., None] * du)
            return torch.minimum(torch.maximum(index, torch.zeros_like(index)), (dims - 1).to(index.dtype)).long()

        index = torch.minimum(cell(start - margin), cell(start + delta + margin))
        flat = (index[..., 2] * dims[1] + index[..., 1]) * dims[0] + index[..., 0]
        keep = (k < n_per_ray[sl, None]) & occupancy.reshape(-1)[flat]
        bound = torch.where(keep, minorant.reshape(-1)[flat].double() * delta.double(), 0.0)
        before = torch.cumsum(bound, dim=1) - bound  # lower bound of τ before each interval
        # Kept up to the first interval whose bound before it reaches the stop (as the C++ walk,
        # which returns there: a NaN bound later on, never >= the stop, keeps nothing after it).
        keep &= torch.cumsum(before >= stop_optical_depth, dim=1) == 0
        rows, cols = torch.nonzero(keep, as_tuple=True)
        ray_parts.append(rows + lo)
        interval_parts.append(cols)
        count_parts.append(keep.sum(dim=1))
    if not ray_parts:
        empty = torch.zeros(0, dtype=torch.int64, device=origins.device)
        return empty, empty, torch.zeros(1, dtype=torch.int64, device=origins.device)
    counts = torch.cat(count_parts)
    offsets = torch.cat([counts.new_zeros(1), torch.cumsum(counts, dim=0)])
    return torch.cat(ray_parts), torch.cat(interval_parts), offsets


if has_extension():

    @torch.library.register_fake("torchvol::occupied_intervals")
    def _occupied_intervals_fake(origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell,
                                 step, margin, stop_optical_depth, lookup_every=1, group_occupancy=None,
                                 ray_index=True, interval_index=True):
        # A dynamic size only where an output has it: an unused one fails under
        # capture_dynamic_output_shape_ops (PendingUnbackedSymbolNotFound).
        n_kept = torch.library.get_ctx().new_dynamic_size() if (ray_index or interval_index) else 0
        rays = origins.new_empty(n_kept if ray_index else 0, dtype=torch.int64)
        intervals = origins.new_empty(n_kept if interval_index else 0, dtype=torch.int64)
        return rays, intervals, origins.new_empty(origins.shape[0] + 1, dtype=torch.int64)


def occupied_intervals(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    path_length: Tensor,
    occupancy: Tensor,
    minorant: Tensor,
    grid_lo: Tensor,
    inv_cell: Tensor,
    step: float,
    margin: float,
    stop_optical_depth: float,
    lookup_every: int = 1,
    group_occupancy: Optional[Tensor] = None,
    ray_index: bool = True,
    interval_index: bool = True,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Kept intervals of each ray, packed: the C++ op on CPU, its torch twin elsewhere.

    See :func:`occupied_intervals_torch` for the semantics. No gradients (it only
    decides where samples go). ``ray_index=False`` returns an empty first output (the
    C++ op then does not write it: an int64 per interval, the offsets tell the same).
    ``interval_index=False`` returns an empty second output; it needs an ``occupancy``
    true everywhere, where each ray keeps its first intervals (k = 0, 1, ... up to its
    count in the offsets: :func:`~torchvol.ops.segmented.interval_nodes` takes None for them).
    """
    args = [t.detach() for t in (origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell)]
    if use_cpp(origins, dtypes=None):
        return torch.ops.torchvol.occupied_intervals(
            *args, float(step), float(margin), float(stop_optical_depth), int(lookup_every), group_occupancy,
            bool(ray_index), bool(interval_index),
        )
    if not interval_index and not bool(occupancy.all()):
        raise ValueError("occupied_intervals: interval_index=False needs an occupancy that is true everywhere")
    rays, intervals, offsets = occupied_intervals_torch(
        *args, step, margin, stop_optical_depth, lookup_every, group_occupancy
    )
    return (rays if ray_index else rays.new_empty(0)), (intervals if interval_index else intervals.new_empty(0)), offsets
