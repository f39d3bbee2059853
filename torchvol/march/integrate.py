"""The march: clip flat rays to the box, place intervals, then per chunk of rays look up,
light and integrate (``integrate_rays``, what ``render``, ``transmittance`` and shadow rays
share).

Samples are processed in chunks of at most ``max_samples`` field lookups, so batches
larger than memory allows at once work, in the backward too (each chunk is recomputed
there, ``PlacementPolicy.recompute_chunks_in_backward``). A batch of rays in no coherent
order (a random training batch) is marched in one, for the cache's sake, and its results
are put back in the caller's order (``PlacementPolicy.sort_rays_mean_gap``).
"""
import contextlib
import math
from typing import Callable, List, Optional, Tuple

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .functional import clip_rays, interval_points
from ..core.grid import index_map, preparing_fields, stacked_scratch
from ..core.medium import field_sampler, view_dependent, voxel_fields
from ..ops import march_rays, ray_end_points, ray_order_keys, segment_ids, segmented_sum
from ..ops._dispatch import use_cpp
from .placement import DEFAULT_POLICY, PlacementPolicy, choose_walk, place_intervals
from .quadrature import QuadratureRule, as_rule, composite_rays, interval_nodes
from .skipped import SkippedIntervals
from .tracking import MajorantGrid

__all__ = ["integrate_rays", "DEFAULT_MAX_SAMPLES", "chunk_bounds", "coherent_order", "fused_march_applies"]

#: Default cap on field lookups per chunk (about a million): with 4 channels in
#: float32, each chunk's intermediates take about a hundred MB with autograd. A
#: compromise on CPU (128³ grid with 3 emission channels, 4.5M lookups, 2 threads,
#: forward / forward + backward ms: 2^19 154 / 506, 2^20 159 / 460, 2^21 167 / 437,
#: 2^22 181 / 466): larger chunks pay page faults (glibc maps each array over 32 MB
#: afresh and the kernel zero-fills every page of it on first touch), smaller ones the
#: dense volume gradient every chunk's backward zeroes and autograd adds up.
DEFAULT_MAX_SAMPLES = 1 << 20


def integrate_rays(
    grid,
    origins: Tensor,
    directions: Tensor,
    step: float,
    quadrature: "str | QuadratureRule",
    emission: bool,
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = 0.0,
    majorant: Optional[MajorantGrid] = None,
    t_max: Optional[Tensor] = None,
    scatter: Optional[Callable[[Tensor, Tensor, Tensor], Tensor]] = None,
    optical_depth_only: bool = False,
    clipped: Optional[Tuple[Tensor, Tensor]] = None,
    policy: PlacementPolicy = DEFAULT_POLICY,
):
    """Clip flat rays `(R, 3)` to the box of medium ``grid``, place and look up the kept intervals,
    integrate.

    Args:
        t_max: `(R,)` rays end there if sooner than the box exit (shadow rays to a point light).
        scatter: ``(points (P, 3), ray directions (R', 3), ray of each point (P,)) -> (P, C)``,
            ρ Σ p E T_light at the quadrature nodes of a chunk of R' rays (the rays travel
            along the directions; the view direction is its opposite); the source gains σ_t
            times it (``"color"`` mode: the colour gains it).
        optical_depth_only: compute only the optical depth (emitted and depth are None).
        clipped: ``ray_box_intersect(origins, directions, grid.bounds)`` if the caller has it.

    Returns:
        (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)`); rays that
        miss the box get zeros without any sample.
    """
    t_near, path_length = clip_rays(origins, directions, grid.bounds, t_max, clipped)
    voxels = voxel_fields(grid)
    rule = as_rule(quadrature)
    # Nothing to differentiate: one C++ pass per ray (torchvol.ops.march_rays), the same values
    # without the packed samples (see fused_march_applies).
    fused = policy.fuse_without_grad and scatter is None and fused_march_applies(
        grid, voxels, rule, (origins, directions, t_near, path_length, grid.bounds))
    # The fused op reads density and emission stacked channels-last (as DenseGrid.sampler does).
    stacks = emission and voxels is not None and voxels[1] is not None and not optical_depth_only
    walk = None  # (the same for both paths, and for the rays in any order)
    if fused and stacks and not preparing_fields():
        # A render of few lookups per voxel costs less unfused than stacking the fields for the
        # fused op (PlacementPolicy.fuse_min_lookups_per_voxel): the same values, bit for bit.
        # Its lookups: the full march's, times the share of (pooled) coarse cells it keeps.
        walk = choose_walk(grid, origins, directions, t_near, path_length, step, skip_empty, stop_transmittance,
                           majorant, policy)
        lookups = float(torch.ceil(path_length.clamp_min(0) / step).sum()) * rule.size * walk.occupied_fraction
        fused = lookups >= policy.fuse_min_lookups_per_voxel * voxels[0].numel()
    # Rays in no particular order (random training batches) are marched in a coherent one,
    # where the grid is too large for the cache to hold it anyway.
    big = _lookup_bytes(grid, voxels) >= policy.sort_rays_min_grid_bytes
    order = coherent_order(origins, directions, t_near, path_length, grid.bounds, policy) if big else None
    if order is not None:
        origins, directions, t_near, path_length = (x[order] for x in (origins, directions, t_near, path_length))
    back = _in_callers_order(order)
    if fused:
        if walk is None:
            walk = choose_walk(grid, origins, directions, t_near, path_length, step, skip_empty, stop_transmittance,
                               majorant, policy)
        density, emission_grid = voxels
        # (The stacked copy in a buffer kept with the density and refilled: no fresh pages.)
        with stacked_scratch(density, emission_grid) if stacks else contextlib.nullcontext(density[..., None]) \
                as volume:
            emitted, optical_depth, depth = march_rays(
                origins, directions, t_near, path_length, walk.occupancy, walk.minorant, walk.grid_lo, walk.inv_cell,
                step, walk.margin, walk.stop_optical_depth, walk.lookup_every, walk.group_occupancy, volume,
                *index_map(grid.bounds, density.shape), rule, grid.emission_mode, optical_depth_only,
            )
        return (None if emitted is None else back([emitted])), back([optical_depth]), \
            (None if depth is None else back([depth]))
    # Skipped intervals still have derivatives (torchvol.march.skipped): restored in the backward
    # unless the march keeps every ray's first intervals (nothing empty was dropped then) or
    # the caller's occupancy treats its empty cells as empty by name. Only a voxel grid's are
    # restored: a medium's own bounds promise zero derivatives where it says empty.
    emission_mode = grid.emission_mode
    exact_skipping = majorant is None or majorant.skips_exactly
    restores = voxels is not None and exact_skipping and any(SkippedIntervals.fields_needing_grad(grid, emission_mode))
    placed = place_intervals(grid, origins, directions, t_near, path_length, step, skip_empty, stop_transmittance,
                             majorant, ray_index=False, policy=policy, walk=walk, restores_gradients=restores)
    # The ray of each interval, per chunk, where something needs it: the torch twins gather
    # with it (no host syncs on GPUs), the in-scattering callback takes it, and so does a
    # view-dependent medium (the direction of each point).
    directional = view_dependent(grid)
    need_ray_ids = scatter is not None or directional or not use_cpp(origins, dtypes=None)
    nodes_per_interval = rule.size
    offsets_host = placed.offsets.cpu()
    sample = field_sampler(grid, emission, expected_points=int(offsets_host[-1]) * nodes_per_interval)
    restore_skipped = placed.interval_index is not None and restores

    def march(r0: int, r1: int) -> Tuple[Optional[Tensor], Tensor, Optional[Tensor]]:
        """(emitted `(R', C)` or None, optical depth `(R',)`, depth `(R',)` or None) of rays r0:r1."""
        lo, hi = int(offsets_host[r0]), int(offsets_host[r1])
        chunk = placed.rays(r0, r1, lo, hi)
        rays = segment_ids(chunk.offsets, hi - lo) if need_ray_ids else None
        o, d = origins[r0:r1], directions[r0:r1]
        # Lengths, nodes and (for the depth) midpoint distances of the chunk's intervals.
        lengths, nodes, midpoints = interval_nodes(
            chunk.interval_index, chunk.offsets, chunk.path_length, None if optical_depth_only else chunk.t_near,
            step, rule, rays,
        )
        points = interval_points(o, d, chunk, nodes, rays)
        ray_of_point = None
        if rays is not None:
            ray_of_point = rays if nodes_per_interval == 1 else rays.repeat_interleave(nodes_per_interval)
        density, emission_values = sample(points, d.index_select(0, ray_of_point) if directional else None)
        if scatter is not None:
            scattered = scatter(points, d, ray_of_point)
            scattered = scattered if emission_mode == "color" else density[:, None] * scattered
            emission_values = scattered if emission_values is None else emission_values + scattered
        density = rule.means(density.reshape(nodes.shape))
        if emission_values is not None:
            emission_values = rule.means(emission_values.reshape(*nodes.shape, emission_values.shape[-1]))
        if optical_depth_only:  # shadow rays and transmittance: no scan, no weights
            chunk_emitted, chunk_depth = None, None
            chunk_optical_depth = segmented_sum(density * lengths, chunk.offsets)
        else:
            chunk_emitted, chunk_optical_depth, chunk_depth = composite_rays(
                density, lengths, midpoints, chunk.offsets, emission_values, emission_mode
            )
        if restore_skipped:
            plan = SkippedIntervals(
                grid, o, d, chunk.t_near, chunk.path_length, chunk.interval_index, chunk.offsets, step, rule,
                stop_transmittance, emission_mode, scatter, max_samples, optical_depth_only,
            )
            extra_emitted, extra_tau, extra_depth = plan.outputs(
                density, lengths, midpoints, None if optical_depth_only else emission_values, chunk_optical_depth
            )
            chunk_optical_depth = chunk_optical_depth + extra_tau
            if not optical_depth_only:
                chunk_depth = chunk_depth + extra_depth
                chunk_emitted = None if chunk_emitted is None else chunk_emitted + extra_emitted
        return chunk_emitted, chunk_optical_depth, chunk_depth

    # With several chunks and a backward to come, each chunk is marched again in the backward
    # instead of keeping its samples' intermediates until then: memory stays that of a few chunks
    # (plus per-ray outputs) whatever the number of rays (benchmarks/bench_memory.py). The first
    # chunk is marched plainly, to see whether there is a graph at all (nothing may require
    # grad); the last is kept too: its backward runs first, so recomputing it would save nothing.
    chunks = chunk_bounds(offsets_host, max(1, max_samples // nodes_per_interval))
    parts = []
    for i, (r0, r1) in enumerate(chunks):
        recompute = (policy.recompute_chunks_in_backward and 0 < i < len(chunks) - 1 and torch.is_grad_enabled()
                     and parts[0][1].requires_grad)
        parts.append(checkpoint(march, r0, r1, use_reentrant=False) if recompute else march(r0, r1))
    emitted, optical_depth, depth = zip(*parts)
    return (None if emitted[0] is None else back(emitted)), back(optical_depth), \
        (None if depth[0] is None else back(depth))


def fused_march_applies(grid, voxels, rule: QuadratureRule, tensors: Tuple[Tensor, ...]) -> bool:
    """Whether a march (without in-scattering) of medium ``grid`` may run fused
    (:func:`torchvol.ops.march_rays`, which gives the unfused march's values): nothing needs a
    gradient (grad mode off, or none of ``tensors`` (rays, their clip, bounds) nor the fields
    requires one), the medium is a voxel grid (``voxel_fields``) whose lookups do not depend on
    the direction and are its own (no ``sampler`` from a subclass of the class that defines
    ``voxel_fields``: such prepared lookups, counting or changing them, are what a march uses),
    the rule has at most 4 nodes (torch sums up to 4 in node order, as the op does: the same
    means), and everything is on the CPU in one float dtype with the extension."""
    if voxels is None or view_dependent(grid) or rule.size > 4:
        return False
    if callable(getattr(grid, "sampler", None)) and _defined_in(grid, "sampler") is not _defined_in(grid, "voxel_fields"):
        return False
    tensors = tensors + (voxels[0],) + (() if voxels[1] is None else (voxels[1],))
    grad = torch.is_grad_enabled()
    for tensor in tensors:
        if (grad and tensor.requires_grad) or tensor.dtype != tensors[0].dtype:
            return False
    return use_cpp(*tensors)


def _defined_in(medium, name: str):
    """The class of ``medium`` whose own attributes hold ``name`` (None: an instance attribute, or none)."""
    if name in getattr(medium, "__dict__", {}):
        return None
    return next((cls for cls in type(medium).__mro__ if name in vars(cls)), None)


def _in_callers_order(order: Optional[Tensor]) -> Callable[[List[Tensor]], Tensor]:
    """``back(parts)``: per-ray results of the marched rays (parts of them, in order) concatenated
    and put back in the caller's order (``order``: the marched order, or None: the same)."""
    if order is None:
        return torch.cat
    inverse = torch.empty_like(order).scatter_(0, order, torch.arange(order.shape[0], device=order.device))
    return lambda values: torch.cat(values)[inverse]


def chunk_bounds(offsets_host: Tensor, budget: int) -> List[Tuple[int, int]]:
    """Chunks ``(r0, r1)`` of rays: the longest runs of whole rays whose intervals fit ``budget``
    (at least one ray each), from the host copy of the packed ``offsets`` `(R + 1,)`."""
    n_rays = offsets_host.shape[0] - 1
    chunks = []
    r0 = 0
    while True:
        r1 = int(torch.searchsorted(offsets_host, offsets_host[r0] + budget, right=True)) - 1
        r1 = min(max(r1, r0 + 1), n_rays)
        chunks.append((r0, r1))
        r0 = r1
        if r0 >= n_rays:
            break
    return chunks


def _lookup_bytes(grid, voxels) -> int:
    """Bytes of the data the medium's lookups read: a voxel grid's density and emission, else what
    the medium says (``lookup_bytes``, :class:`~torchvol.Medium`), else 0 (never reordered)."""
    if voxels is None:
        return int(getattr(grid, "lookup_bytes", 0))
    density, emission = voxels
    channels = 1 + (emission.shape[0] if emission is not None else 0)
    return density.numel() * channels * density.element_size()


#: Bits per coordinate of the sort key (six coordinates: the entry and exit points), and
#: how many leading rays judge whether the batch is already coherent.
_SORT_BITS = 5
_SORT_CHECK_RAYS = 4096


def coherent_order(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor,
    policy: PlacementPolicy = DEFAULT_POLICY,
) -> Optional[Tensor]:
    """`(R,)` permutation that puts rays with nearby paths through the box next to each other
    (a Morton order of their entry and exit points: two segments whose end points are close are
    close everywhere), or None where consecutive rays already are (judged on the first
    ``_SORT_CHECK_RAYS``; see ``PlacementPolicy.sort_rays_mean_gap``). Rays that miss go last."""
    if policy.sort_rays_mean_gap == math.inf:  # (never reordered: the pilot marches of a tolerance)
        return None
    bounds = bounds.detach()
    origins, directions, t_near, path_length = (x.detach() for x in (origins, directions, t_near, path_length))
    n = _SORT_CHECK_RAYS
    head = ray_end_points(origins[:n], directions[:n], t_near[:n], path_length[:n], bounds)
    head = head[path_length[:n] > 0]
    if head.shape[0] < 2 or float((head[1:] - head[:-1]).abs().mean()) <= policy.sort_rays_mean_gap:
        return None
    key = ray_order_keys(origins, directions, t_near, path_length, bounds, _SORT_BITS)
    return torch.argsort(key, stable=True)
