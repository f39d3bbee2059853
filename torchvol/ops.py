"""Python wrappers of the C++ ops (``torch.ops.torchvol.*``) and their torch twins.

Most ops here are discrete and non-differentiable (tracking decisions), and values
that carry gradients are computed by torch ops on what they return. Some are fused
and carry gradients through formulas registered here: ``segmented_cumsum`` /
``segmented_sum`` / ``segment_broadcast`` (scans, sums and broadcasts of packed
samples), ``trilinear`` (the grid lookup, with its own backward op: ``grid_sample``
on CPU runs on one thread for a single volume) and ``composite_rays`` (compositing
along rays, with its own backward op; its wrapper and twin are in
:mod:`torchvol.quadrature`, next to the torch compositing they fuse). Every op has a pure-torch reference with the same semantics, used where
the extension is not loaded or the tensors live on a device the C++ kernels do
not cover, and tested against it.
"""
import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ._ext import has_extension

__all__ = [
    "ray_box_intersect",
    "ray_box_intersect_torch",
    "ray_end_points",
    "ray_order_keys",
    "ray_order_keys_torch",
    "occupied_intervals",
    "occupied_intervals_torch",
    "segmented_cumsum",
    "segmented_cumsum_torch",
    "segmented_sum",
    "segment_broadcast",
    "segment_broadcast_torch",
    "segment_ids",
    "ray_points",
    "ray_points_torch",
    "segmented_sum_torch",
    "trilinear",
    "trilinear_torch",
    "footprint_bounds",
    "footprint_bounds_torch",
    "occupied_voxels",
    "occupied_voxels_torch",
    "window_reduce",
    "window_reduce_torch",
    "Collisions",
    "sample_collisions",
    "sample_collisions_torch",
    "optical_depth_reaches",
    "optical_depth_reaches_torch",
]


def accumulation_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """Accumulator of scans and sums over samples: float64 (for float32 inputs too), where the device has it."""
    return dtype if device.type == "mps" else torch.float64


def ray_box_intersect_torch(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tuple[Tensor, Tensor]:
    """Pure-torch slab test of rays against an axis-aligned box.

    Args:
        origins: ray origins, `(N, 3)`.
        directions: ray directions, `(N, 3)` (need not be unit length; t is in their units).
        bounds: `(2, 3)`, rows `[xmin, ymin, zmin]` and `[xmax, ymax, zmax]`.

    Returns:
        `(t_near, t_far)`, each `(N,)`: the ray is inside the box for t in
        `[t_near, t_far]`; `t_near >= 0` (rays starting inside begin at 0); both
        are 0 for rays that miss. Differentiable with respect to origins and directions:
        each is (plane − o_a) / ω_a of the face the ray crosses (0 for a start inside or a miss).
    """
    lo, hi = bounds[0], bounds[1]
    parallel = directions.detach() == 0
    # Parallel axes divide by 1 (their slab is decided below): no inf, so no NaN in the backward.
    inv = 1.0 / torch.where(parallel, torch.ones_like(directions), directions)
    ta, tb = (lo - origins) * inv, (hi - origins) * inv
    t0, t1 = torch.minimum(ta, tb), torch.maximum(ta, tb)
    # Parallel to a slab: inside it for every t, or never (avoids 0 * inf = NaN).
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(t0, float("inf"))
    t0 = torch.where(parallel, torch.where(inside, -inf, inf), t0)
    t1 = torch.where(parallel, torch.where(inside, inf, -inf), t1)
    t_near = t0.amax(dim=-1).clamp_min(0)
    t_far = t1.amin(dim=-1)
    hit = t_far > t_near
    zero = torch.zeros_like(t_near)
    return torch.where(hit, t_near, zero), torch.where(hit, t_far, zero)


if has_extension():

    @torch.library.register_fake("torchvol::ray_box_intersect")
    def _ray_box_intersect_fake(origins, directions, bounds):
        torch._check(origins.dim() == 2 and origins.shape[1] == 3)
        n_rays = origins.shape[0]
        return origins.new_empty(n_rays), origins.new_empty(n_rays)


def ray_box_intersect(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tuple[Tensor, Tensor]:
    """Clip rays to an axis-aligned box: the C++ op on CPU, its torch twin elsewhere.

    Same arguments and results as :func:`ray_box_intersect_torch`. The result
    carries no gradient (it only places samples).

    Example:
        >>> o = torch.tensor([[-2.0, 0.0, 0.0]]); d = torch.tensor([[1.0, 0.0, 0.0]])
        >>> b = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
        >>> ray_box_intersect(o, d, b)
        (tensor([1.]), tensor([3.]))
    """
    origins, directions, bounds = origins.detach(), directions.detach(), bounds.detach()
    if has_extension() and origins.device.type == "cpu":
        return torch.ops.torchvol.ray_box_intersect(origins, directions, bounds)
    return ray_box_intersect_torch(origins, directions, bounds)


# --------------------------------------------------------------------------
# Ray order: sort keys by where rays cross the box
# --------------------------------------------------------------------------


def ray_end_points(origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor) -> Tensor:
    """`(R, 6)` each ray's entry point ``origins + t_near * directions`` and exit point
    (``path_length`` further), in box units (0 at ``bounds[0]``, 1 at ``bounds[1]``)."""
    lo, size = bounds[0].repeat(2), (bounds[1] - bounds[0]).repeat(2)
    entry = origins + t_near[:, None] * directions
    return (torch.cat([entry, entry + path_length[:, None] * directions], dim=1) - lo) / size


def ray_order_keys_torch(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor, bits: int
) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.ray_order_keys``: `(R,)` int64 sort keys.

    The 6-D Morton code of each ray's entry point ``origins + t_near * directions`` and exit
    point (``path_length`` further) in box units, each coordinate quantised to ``bits``
    bits (truncated, clamped to ``[0, 2^bits - 1]``, NaN as 0; entry x, y, z, exit x, y, z
    take bit offsets 0 .. 5 of every 6): rays with close end points get close keys. Rays
    whose ``path_length`` is not > 0 get ``1 << (6 * bits)``, after all others.
    """
    levels = 1 << bits
    scaled = ray_end_points(origins, directions, t_near, path_length, bounds) * levels
    q = torch.where(scaled > 0, scaled, torch.zeros_like(scaled)).clamp(max=levels - 1).long()
    key = torch.zeros(q.shape[0], dtype=torch.int64, device=q.device)
    for j in range(bits):
        for axis in range(6):
            key |= ((q[:, axis] >> j) & 1) << (6 * j + axis)
    return torch.where(path_length > 0, key, torch.full_like(key, 1 << (6 * bits)))


if has_extension():

    @torch.library.register_fake("torchvol::ray_order_keys")
    def _ray_order_keys_fake(origins, directions, t_near, path_length, bounds, bits):
        return origins.new_empty(origins.shape[0], dtype=torch.int64)


def ray_order_keys(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor, bits: int
) -> Tensor:
    """Sort keys `(R,)` of rays by where they cross the box (see :func:`ray_order_keys_torch`):
    the C++ op on CPU (one pass; 65536 rays: ~0.9 ms, the twin's chain of tensor ops ~7.6 ms),
    the twin elsewhere. Everything is taken in ``origins``' dtype. Carries no gradient."""
    args = tuple(t.detach().to(origins.dtype) for t in (origins, directions, t_near, path_length, bounds))
    if has_extension() and origins.device.type == "cpu" and origins.dtype in (torch.float32, torch.float64):
        return torch.ops.torchvol.ray_order_keys(*args, bits)
    return ray_order_keys_torch(*args, bits)


# --------------------------------------------------------------------------
# Empty-space skipping and early termination: occupied_intervals
# --------------------------------------------------------------------------


def segment_ids(offsets: Tensor, total: Optional[int] = None) -> Tensor:
    """`(M,)` int64: the segment of each row of a packed array with ``offsets`` `(R + 1,)`
    (M = ``offsets[-1]``; pass it as ``total`` if known, which saves a host read on GPUs)."""
    counts = offsets[1:] - offsets[:-1]
    return torch.repeat_interleave(torch.arange(counts.shape[0], device=offsets.device), counts, output_size=total)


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
    count in the offsets: :func:`~torchvol.quadrature.interval_nodes` takes None for them).
    """
    args = [t.detach() for t in (origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell)]
    if has_extension() and origins.device.type == "cpu":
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


# --------------------------------------------------------------------------
# Trilinear lookup
# --------------------------------------------------------------------------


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


def trilinear(volume: Tensor, points: Tensor, origin: Tensor, scale: Tensor) -> Tensor:
    """Trilinear lookup `(D, H, W, C)` x points `(P, 3)` -> `(P, C)` (see :func:`trilinear_torch`):
    the C++ op on CPU (parallel over points, with its own backward), its twin elsewhere."""
    if has_extension() and points.device.type == "cpu" and volume.dtype in (torch.float32, torch.float64):
        return torch.ops.torchvol.trilinear(volume, points, origin.detach(), scale.detach())
    return trilinear_torch(volume, points, origin, scale)


# --------------------------------------------------------------------------
# Coarse bounds of a trilinear field
# --------------------------------------------------------------------------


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


def footprint_bounds(volume: Tensor, cell_size: int) -> Tuple[Tensor, Tensor]:
    """Majorant and minorant of a trilinear `(D, H, W)` field per coarse cell (no gradient;
    bool volumes: any and all): the C++ op on CPU (both at once, one coarse z-slab at a
    time), its torch twin elsewhere."""
    volume = volume.detach()
    if has_extension() and volume.device.type == "cpu" and volume.dtype in (torch.float32, torch.float64, torch.bool):
        return torch.ops.torchvol.footprint_bounds(volume, int(cell_size))
    return footprint_bounds_torch(volume, cell_size)


def occupied_voxels_torch(density: Tensor, emission: Tensor, threshold: float) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.occupied_voxels``: where density `(D, H, W)` >
    threshold or any channel of emission `(C, D, H, W)` is non-zero, bool `(D, H, W)`."""
    return (density > threshold) | (emission != 0).any(dim=0)


def occupied_voxels(density: Tensor, emission: Tensor, threshold: float) -> Tensor:
    """Bool `(D, H, W)`: density > threshold or some emission channel non-zero (no gradient);
    the C++ op on CPU (one pass), its twin elsewhere."""
    density, emission = density.detach(), emission.detach()
    if has_extension() and density.device.type == "cpu" and density.dtype in (torch.float32, torch.float64):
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


def window_reduce(volume: Tensor, span: int, take_max: bool) -> Tensor:
    """Max (``take_max``) or min of a `(D, H, W)` grid over windows of ``span + 1`` cells per
    axis, starting at each cell (see :func:`window_reduce_torch`); the C++ op on CPU."""
    if has_extension() and volume.device.type == "cpu" and volume.dtype in (torch.float32, torch.float64, torch.bool):
        return torch.ops.torchvol.window_reduce(volume, span, take_max)
    return window_reduce_torch(volume, span, take_max)


# --------------------------------------------------------------------------
# Segmented scans over packed samples
# --------------------------------------------------------------------------


def segmented_cumsum_torch(values: Tensor, offsets: Tensor, reverse: bool = False) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.segmented_cumsum``.

    Exclusive cumulative sum of ``values`` within each segment
    ``[offsets[r], offsets[r + 1])``, accumulated in float64 (each segment in its
    own row of a padded matrix, so no scan runs across segments).

    Args:
        values: packed values `(M,)`.
        offsets: int64 `(R + 1,)`, from 0 to M.
        reverse: sum from the segment's end instead (the backward of the forward scan).

    Returns:
        `(M,)`, dtype of ``values``; differentiable.
    """
    counts = offsets[1:] - offsets[:-1]
    n_segments = counts.shape[0]
    if values.numel() == 0:
        return values.clone()
    segment = segment_ids(offsets, values.shape[0])
    position = torch.arange(values.shape[0], device=values.device) - offsets[:-1][segment]
    if reverse:
        position = counts[segment] - 1 - position
    width = int(counts.max())
    acc = accumulation_dtype(values.dtype, values.device)
    padded = values.new_zeros(n_segments, width, dtype=acc).index_put((segment, position), values.to(acc))
    exclusive = torch.cumsum(padded, dim=1) - padded
    return exclusive[segment, position].to(values.dtype)


def segmented_cumsum(values: Tensor, offsets: Tensor, reverse: bool = False) -> Tensor:
    """Exclusive per-segment cumulative sum (differentiable): the C++ op on CPU, its twin elsewhere."""
    if has_extension() and values.device.type == "cpu":
        return torch.ops.torchvol.segmented_cumsum(values, offsets, reverse)
    return segmented_cumsum_torch(values, offsets, reverse)


def segmented_sum_torch(values: Tensor, offsets: Tensor) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.segmented_sum``: per-segment sums, float64 accumulation.

    Args:
        values: packed `(M,)` or `(M, C)`.
        offsets: int64 `(R + 1,)`, from 0 to M.

    Returns:
        `(R,)` or `(R, C)`, dtype of ``values``; differentiable.
    """
    counts = offsets[1:] - offsets[:-1]
    segment = segment_ids(offsets, values.shape[0])
    acc = accumulation_dtype(values.dtype, values.device)
    total = values.new_zeros((counts.shape[0], *values.shape[1:]), dtype=acc)
    return total.index_add(0, segment, values.to(acc)).to(values.dtype)


def segmented_sum(values: Tensor, offsets: Tensor) -> Tensor:
    """Per-segment sums of packed values (differentiable): the C++ op on CPU, its twin elsewhere."""
    if has_extension() and values.device.type == "cpu":
        return torch.ops.torchvol.segmented_sum(values, offsets)
    return segmented_sum_torch(values, offsets)


def segment_broadcast_torch(values: Tensor, offsets: Tensor, segment_ids: Optional[Tensor] = None) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.segment_broadcast``: segment r's value repeated
    over ``[offsets[r], offsets[r + 1])``, `(R, ...)` -> `(M, ...)` (differentiable). With
    ``segment_ids`` `(M,)` (the segment of each output row) it gathers with them instead
    (``index_select``: no host read of the output size on GPUs)."""
    if segment_ids is not None:
        return values.index_select(0, segment_ids)
    counts = offsets[1:] - offsets[:-1]
    return torch.repeat_interleave(values, counts, dim=0, output_size=int(offsets[-1]))


def segment_broadcast(values: Tensor, offsets: Tensor, segment_ids: Optional[Tensor] = None) -> Tensor:
    """Per-segment values `(R,)` or `(R, C)` repeated over their segments -> `(M,)` / `(M, C)`
    (differentiable; the backward is :func:`segmented_sum`): the C++ op on CPU, its twin elsewhere.
    The renderer gathers per-ray quantities to its packed samples with it.

    Args:
        segment_ids: optional `(M,)` segment of each output row, for the twin (see
            :func:`segment_broadcast_torch`).
    """
    if has_extension() and values.device.type == "cpu" and values.dtype in (torch.float32, torch.float64):
        return torch.ops.torchvol.segment_broadcast(values, offsets)
    return segment_broadcast_torch(values, offsets, segment_ids)


def ray_points_torch(base: Tensor, directions: Tensor, offsets: Tensor, distances: Tensor,
                     segment_ids: Optional[Tensor] = None) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.ray_points``: ``base[r] + distances[m, k] *
    directions[r]`` for the rows m of segment r, `(M, K, 3)` (differentiable)."""
    return (segment_broadcast(base, offsets, segment_ids)[:, None, :]
            + distances[..., None] * segment_broadcast(directions, offsets, segment_ids)[:, None, :])


def ray_points(base: Tensor, directions: Tensor, offsets: Tensor, distances: Tensor,
               segment_ids: Optional[Tensor] = None) -> Tensor:
    """Points at ``distances`` `(M, K)` along rays `(R, 3)` (origins ``base``, ``directions``)
    whose rows are packed by ``offsets`` -> `(M, K, 3)`, differentiable in all three: the C++
    op on CPU (no per-sample copies of the rays), its twin elsewhere (see
    :func:`segment_broadcast` for ``segment_ids``)."""
    if (has_extension() and distances.device.type == "cpu" and distances.dtype in (torch.float32, torch.float64)
            and base.dtype == distances.dtype and directions.dtype == distances.dtype):
        return torch.ops.torchvol.ray_points(base, directions, offsets, distances)
    return ray_points_torch(base, directions, offsets, distances, segment_ids)


if has_extension():

    @torch.library.register_fake("torchvol::segment_broadcast")
    def _segment_broadcast_fake(values, offsets):
        n = torch.library.get_ctx().new_dynamic_size()
        return values.new_empty((n, *values.shape[1:]))

    def _segment_broadcast_setup(ctx, inputs, output):
        ctx.save_for_backward(inputs[1])

    def _segment_broadcast_backward(ctx, grad):
        (offsets,) = ctx.saved_tensors
        return torch.ops.torchvol.segmented_sum(grad.contiguous(), offsets), None

    torch.library.register_autograd(
        "torchvol::segment_broadcast", _segment_broadcast_backward, setup_context=_segment_broadcast_setup
    )

    @torch.library.register_fake("torchvol::ray_points")
    def _ray_points_fake(base, directions, offsets, distances):
        return distances.new_empty((distances.shape[0], distances.shape[1], 3))

    @torch.library.register_fake("torchvol::ray_points_backward")
    def _ray_points_backward_fake(grad, directions, offsets, distances):
        return directions.new_empty(directions.shape), directions.new_empty(directions.shape), torch.empty_like(
            distances, memory_format=torch.contiguous_format)

    def _ray_points_setup(ctx, inputs, output):
        base, directions, offsets, distances = inputs
        ctx.save_for_backward(directions, offsets, distances)

    def _ray_points_backward(ctx, grad):
        # First order only: the backward op itself is not differentiable.
        directions, offsets, distances = ctx.saved_tensors
        grad_base, grad_directions, grad_distances = torch.ops.torchvol.ray_points_backward(
            grad.contiguous(), directions, offsets, distances
        )
        need = ctx.needs_input_grad
        return (grad_base if need[0] else None, grad_directions if need[1] else None, None,
                grad_distances if need[3] else None)

    torch.library.register_autograd("torchvol::ray_points", _ray_points_backward, setup_context=_ray_points_setup)

    @torch.library.register_fake("torchvol::segmented_sum")
    def _segmented_sum_fake(values, offsets):
        return values.new_empty((offsets.shape[0] - 1, *values.shape[1:]))

    def _segmented_sum_setup(ctx, inputs, output):
        ctx.save_for_backward(inputs[1])
        ctx.n_values = inputs[0].shape[0]

    def _segmented_sum_backward(ctx, grad):
        # Every value of a segment receives that segment's gradient.
        (offsets,) = ctx.saved_tensors
        return torch.ops.torchvol.segment_broadcast(grad.contiguous(), offsets), None

    torch.library.register_autograd("torchvol::segmented_sum", _segmented_sum_backward, setup_context=_segmented_sum_setup)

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

    @torch.library.register_fake("torchvol::interval_nodes")
    def _interval_nodes_fake(interval_index, offsets, path_length, t_near, step, rule):
        m = interval_index.shape[0] if interval_index is not None else torch.library.get_ctx().new_dynamic_size()
        k = 2 if rule == "trapezoid" else 1
        return (path_length.new_empty(m), path_length.new_empty((m, k)),
                path_length.new_empty(m if t_near is not None else 0))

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

    @torch.library.register_fake("torchvol::window_reduce")
    def _window_reduce_fake(volume, span, take_max):
        return torch.empty_like(volume, memory_format=torch.contiguous_format)

    @torch.library.register_fake("torchvol::occupied_voxels")
    def _occupied_voxels_fake(density, emission, threshold):
        return torch.empty_like(density, dtype=torch.bool, memory_format=torch.contiguous_format)

    @torch.library.register_fake("torchvol::footprint_bounds")
    def _footprint_bounds_fake(volume, cell_size):
        shape = [-(-n // cell_size) for n in volume.shape]
        return volume.new_empty(shape), volume.new_empty(shape)

    @torch.library.register_fake("torchvol::segmented_cumsum")
    def _segmented_cumsum_fake(values, offsets, reverse=False):
        return torch.empty_like(values)

    def _segmented_cumsum_setup(ctx, inputs, output):
        ctx.save_for_backward(inputs[1])
        ctx.reverse = inputs[2] if len(inputs) > 2 else False

    def _segmented_cumsum_backward(ctx, grad):
        # d/dv_i of Σ_{j<i} v_j over the segment: every later output sees v_i.
        (offsets,) = ctx.saved_tensors
        return torch.ops.torchvol.segmented_cumsum(grad.contiguous(), offsets, not ctx.reverse), None, None

    torch.library.register_autograd(
        "torchvol::segmented_cumsum", _segmented_cumsum_backward, setup_context=_segmented_cumsum_setup
    )


# --------------------------------------------------------------------------
# Tentative collisions for delta / ratio / residual ratio tracking
# --------------------------------------------------------------------------


class Collisions(NamedTuple):
    """Packed tentative collisions along rays (see :func:`sample_collisions`).

    Attributes:
        ray_index: `(M,)` int64, sorted, the collisions of ray r in order along it.
        t: `(M,)` distance along the ray.
        rate: `(M,)` the majorant (rate) of the cell where it happened.
        control: `(M,)` the control density of that cell.
        offsets: `(R + 1,)` per-ray starts.
        control_optical_depth: `(R,)` ∫ control along the ray through the box.
    """

    ray_index: Tensor
    t: Tensor
    rate: Tensor
    control: Tensor
    offsets: Tensor
    control_optical_depth: Tensor


def sample_collisions_torch(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    t_far: Tensor,
    rate: Tensor,
    control: Tensor,
    grid_lo: Tensor,
    cell: Tensor,
    seed: int,
) -> Collisions:
    """Pure-torch twin of ``torch.ops.torchvol.sample_collisions``: the same walk, the same random numbers.

    All rays advance in lockstep, one event (a collision or a cell crossing) per
    iteration, with the Amanatides–Woo DDA over the coarse grid. The distance to
    the next collision is an Exp(1) optical distance consumed at rate
    ``rate[cell]`` across cells, one random number per collision.

    Args:
        origins, directions: `(R, 3)`; t_near, t_far: `(R,)` the ray's span in the box.
        rate: majorant per coarse cell `(Dc, Hc, Wc)`, >= 0.
        control: control density per coarse cell, same shape (zeros for plain ratio tracking).
        grid_lo: `(3,)` coarse grid corner; cell: `(3,)` coarse cell size (x, y, z).
        seed: 32-bit seed.
    """
    from .random import ray_key, uniform53

    dtype, device = origins.dtype, origins.device
    n_rays = origins.shape[0]
    dims = torch.tensor(rate.shape[::-1], device=device)  # (W, H, D)
    length = t_far - t_near
    entry = origins + t_near[:, None] * directions
    idx = torch.floor((entry - grid_lo) / cell)
    idx = torch.minimum(torch.maximum(idx, torch.zeros_like(idx)), (dims - 1).to(dtype)).long()
    positive, negative = directions > 0, directions < 0
    inf = torch.full_like(entry, float("inf"))
    boundary = grid_lo + (idx + positive.long()).to(dtype) * cell
    s_next = torch.where(positive | negative, (boundary - entry) / directions, inf)
    s_delta = torch.where(positive, cell / directions, torch.where(negative, -cell / directions, inf))
    step = positive.long() - negative.long()
    key = ray_key(seed, torch.arange(n_rays, device=device))
    draw = torch.zeros(n_rays, dtype=torch.int64, device=device)
    budget = torch.full((n_rays,), -1.0, dtype=torch.float64, device=device)  # Exp(1) optical distance left
    s = torch.zeros_like(length)
    x = torch.zeros_like(length)  # position of the flight within the current cell
    control_depth = torch.zeros(n_rays, dtype=torch.float64, device=device)
    active = length > 0
    records, iteration = [], 0
    rate_flat, control_flat = rate.reshape(-1), control.reshape(-1)
    rows = torch.arange(n_rays, device=device)
    while bool(active.any()):
        axis = torch.argmin(s_next, dim=1)  # first minimum, like the C++ comparisons
        s_exit = torch.minimum(s_next[rows, axis], length)
        flat = (idx[:, 2] * dims[1] + idx[:, 1]) * dims[0] + idx[:, 0]
        mu, sigma_c = rate_flat[flat], control_flat[flat]
        flying = active & (mu > 0)
        fresh = flying & (budget < 0)
        budget = torch.where(fresh, -torch.log1p(-uniform53(key, draw)), budget)
        draw = draw + fresh.long()
        need = mu.double() * (s_exit - x).double()
        collide = flying & (budget < need)
        x = torch.where(collide, x + (budget / mu.double()).to(dtype), x)
        if bool(collide.any()):
            r = rows[collide]
            records.append((r, t_near[r] + x[r], mu[r], sigma_c[r], torch.full_like(r, iteration)))
        leave = active & ~collide  # the flight passed the cell exit (or no flights here)
        budget = torch.where(collide, -1.0, torch.where(leave & flying, budget - need, budget))
        control_depth = control_depth + torch.where(leave & (s_exit > s), sigma_c.double() * (s_exit - s).double(), 0.0)
        # Leave the cell: advance along the crossing axis.
        s = torch.where(leave, s_exit, s)
        x = torch.where(leave, s_exit, x)
        onehot = torch.nn.functional.one_hot(axis, 3).bool() & leave[:, None]
        idx = idx + onehot.long() * step
        s_next = torch.where(onehot, s_next + s_delta, s_next)
        outside = ((idx < 0) | (idx >= dims)).any(dim=1)
        active = active & ~(leave & ((s >= length) | outside))
        idx = torch.minimum(torch.maximum(idx, torch.zeros_like(idx)), dims - 1)
        iteration += 1
    counts = torch.zeros(n_rays, dtype=torch.int64, device=device)
    if records:
        ray_index, t, mu, sigma_c, order = (torch.cat(parts) for parts in zip(*records))
        sort = torch.argsort(ray_index * (iteration + 1) + order)
        ray_index, t, mu, sigma_c = ray_index[sort], t[sort], mu[sort], sigma_c[sort]
        counts = torch.bincount(ray_index, minlength=n_rays)
    else:
        ray_index = torch.zeros(0, dtype=torch.int64, device=device)
        t = mu = sigma_c = torch.zeros(0, dtype=dtype, device=device)
    offsets = torch.cat([counts.new_zeros(1), torch.cumsum(counts, dim=0)])
    return Collisions(ray_index, t, mu, sigma_c, offsets, control_depth.to(dtype))


def sample_collisions(
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    t_far: Tensor,
    rate: Tensor,
    control: Tensor,
    grid_lo: Tensor,
    cell: Tensor,
    seed: int,
) -> Collisions:
    """Tentative collisions along rays: the C++ op on CPU, its torch twin elsewhere (no gradients)."""
    args = [a.detach() for a in (origins, directions, t_near, t_far, rate, control, grid_lo, cell)]
    if has_extension() and origins.device.type == "cpu":
        return Collisions(*torch.ops.torchvol.sample_collisions(*args, int(seed) & 0xFFFFFFFF))
    return sample_collisions_torch(*args, int(seed) & 0xFFFFFFFF)


if has_extension():

    @torch.library.register_fake("torchvol::sample_collisions")
    def _sample_collisions_fake(origins, directions, t_near, t_far, rate, control, grid_lo, cell, seed):
        n = torch.library.get_ctx().new_dynamic_size()
        n_rays = origins.shape[0]
        return (
            origins.new_empty(n, dtype=torch.int64),
            origins.new_empty(n),
            origins.new_empty(n),
            origins.new_empty(n),
            origins.new_empty(n_rays + 1, dtype=torch.int64),
            origins.new_empty(n_rays),
        )


# --------------------------------------------------------------------------
# Optical-depth bounds along rays (render's early-termination check)
# --------------------------------------------------------------------------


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
    if has_extension() and origins.device.type == "cpu":
        return torch.ops.torchvol.optical_depth_reaches(*args, float(threshold))
    return optical_depth_reaches_torch(*args, float(threshold))


if has_extension():

    @torch.library.register_fake("torchvol::optical_depth_reaches")
    def _optical_depth_reaches_fake(origins, directions, t_near, path_length, bound, grid_lo, cell, threshold):
        return origins.new_empty(origins.shape[0], dtype=torch.bool)
