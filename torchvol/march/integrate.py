"""The march: flat rays through a medium to emitted radiance, optical depth and depth.

``integrate_rays`` is what ``render``, ``transmittance`` and shadow rays share. It reads as its
pipeline: clip the rays to the box, plan the march once (:func:`plan_march`: fused or not, the
walk, the ray order, whether skipped intervals get their gradients back), then either one fused
C++ pass per ray, or place the kept intervals and, per chunk of rays (:func:`march_chunk`), look
the medium up at their nodes → light (in-scattering) → composite.

Chunks hold at most ``max_samples`` field lookups, so batches larger than memory allows at once
work, in the backward too (each chunk is recomputed there,
``PlacementPolicy.recompute_chunks_in_backward``). A batch of rays in no coherent order (a random
training batch) is marched in one, for the cache's sake, and its results are put back in the
caller's order (``PlacementPolicy.sort_rays_mean_gap``).
"""
import contextlib
from typing import Callable, List, NamedTuple, Optional, Tuple

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .functional import clip_rays, interval_points
from ..core.grid import index_map, preparing_fields, stacked_scratch
from ..core.medium import field_sampler, view_dependent, voxel_fields
from ..core.policy import DEFAULT_POLICY, PlacementPolicy
from ..ops import march_rays, ray_end_points, ray_order_keys, segment_ids, segmented_sum
from ..ops._dispatch import use_cpp
from .placement import IntervalWalk, PackedIntervals, choose_walk, place_intervals
from .quadrature import QuadratureRule, composite_rays, interval_nodes
from .settings import DEFAULT_MAX_SAMPLES, MarchSettings
from .skipped import SkippedIntervals

__all__ = ["integrate_rays", "plan_march", "MarchPlan", "march_chunk", "DEFAULT_MAX_SAMPLES", "chunk_bounds",
           "coherent_order", "fused_march_applies"]

#: ``scatter(points (P, 3), ray directions (R', 3), ray of each point (P,)) -> (P, C)``.
Scatter = Callable[[Tensor, Tensor, Optional[Tensor]], Tensor]


def integrate_rays(
    grid,
    origins: Tensor,
    directions: Tensor,
    settings: MarchSettings,
    *,
    emission: bool,
    t_max: Optional[Tensor] = None,
    scatter: Optional[Scatter] = None,
    optical_depth_only: bool = False,
    clipped: Optional[Tuple[Tensor, Tensor]] = None,
):
    """March flat rays `(R, 3)` through medium ``grid``: clip, plan, then march fused or in chunks.

    Args:
        settings: the step, rule, chunk size, skipping, stop, majorant and policy.
        emission: look up (and integrate) the medium's emission.
        t_max: `(R,)` rays end there if sooner than the box exit (shadow rays to a point light).
        scatter: ``(points (P, 3), ray directions (R', 3), ray of each point (P,)) -> (P, C)``,
            ρ Σ p E T_light at the quadrature nodes of a chunk of R' rays (the rays travel
            along the directions; the view direction is its opposite); the source gains σ_t
            times it (``"color"`` mode: the colour gains it).
        optical_depth_only: compute only the optical depth (emitted and depth are None).
        clipped: ``ray_box_intersect(origins, directions, grid.bounds)`` if the caller has it.

    Returns:
        (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)` or None); rays that
        miss the box get zeros without any sample.
    """
    t_near, path_length = clip_rays(origins, directions, grid.bounds, t_max, clipped)
    plan = plan_march(grid, (origins, directions, t_near, path_length), settings, emission, scatter,
                      optical_depth_only)
    rays = (origins, directions, t_near, path_length)
    if plan.order is not None:
        rays = tuple(x[plan.order] for x in rays)
    back = _in_callers_order(plan.order)
    if plan.fused:
        emitted, optical_depth, depth = _march_fused(grid, rays, settings, plan, optical_depth_only)
        return (None if emitted is None else back([emitted])), back([optical_depth]), \
            (None if depth is None else back([depth]))
    placed = place_intervals(grid, *rays, settings.step, settings.skip_empty, settings.stop_transmittance,
                             settings.majorant, ray_index=False, policy=settings.policy, walk=plan.walk,
                             restores_gradients=plan.restores)
    offsets_host = placed.offsets.cpu()
    sample = field_sampler(grid, emission, expected_points=int(offsets_host[-1]) * settings.rule.size)
    restore = plan.restores and placed.interval_index is not None

    def march(r0: int, r1: int):
        lo, hi = int(offsets_host[r0]), int(offsets_host[r1])
        return march_chunk(grid, rays[0][r0:r1], rays[1][r0:r1], placed.rays(r0, r1, lo, hi), hi - lo, settings,
                           sample, scatter, optical_depth_only, restore)

    # With several chunks and a backward to come, each chunk but the first and the last is marched
    # again in the backward instead of keeping its samples' intermediates until then: memory stays
    # that of a few chunks (plus per-ray outputs) whatever the number of rays (bench_memory.py). The
    # first chunk is marched plainly, to see whether there is a graph at all; the last is kept too:
    # its backward runs first, so recomputing it would save nothing.
    chunks = chunk_bounds(offsets_host, max(1, settings.max_samples // settings.rule.size))
    parts = []
    for i, (r0, r1) in enumerate(chunks):
        recompute = (settings.policy.recompute_chunks_in_backward and 0 < i < len(chunks) - 1
                     and torch.is_grad_enabled() and parts[0][1].requires_grad)
        parts.append(checkpoint(march, r0, r1, use_reentrant=False) if recompute else march(r0, r1))
    emitted, optical_depth, depth = zip(*parts)
    return (None if emitted[0] is None else back(emitted)), back(optical_depth), \
        (None if depth[0] is None else back(depth))


class MarchPlan(NamedTuple):
    """How :func:`integrate_rays` marches, decided once per call (:func:`plan_march`).

    Attributes:
        walk: the interval walk (:func:`~torchvol.march.placement.choose_walk`).
        fused: one C++ pass per ray (:func:`torchvol.ops.march_rays`), else chunks of packed samples.
        stacks: the fused pass reads density and emission from one channels-last copy.
        order: `(R,)` the order the rays are marched in (results are put back), or None: as given.
        restores: the skipped intervals' gradients are restored in the backward
            (:mod:`torchvol.march.skipped`).
    """

    walk: IntervalWalk
    fused: bool
    stacks: bool
    order: Optional[Tensor]
    restores: bool


def plan_march(grid, rays: Tuple[Tensor, Tensor, Tensor, Tensor], settings: MarchSettings, emission: bool,
               scatter: Optional[Scatter], optical_depth_only: bool) -> MarchPlan:
    """The :class:`MarchPlan` of a march of ``rays`` = (origins, directions, t_near, path_length)."""
    policy = settings.policy
    voxels = voxel_fields(grid)
    # Nothing to differentiate: one C++ pass per ray, the same values without the packed samples.
    fused = policy.fuse_without_grad and scatter is None and fused_march_applies(
        grid, voxels, settings.rule, rays + (grid.bounds,))
    # Skipped intervals still have derivatives: restored in the backward unless the march keeps
    # every ray's first intervals (nothing empty was dropped then) or the caller's occupancy
    # treats its empty cells as empty by name. Only a voxel grid's are restored: a medium's own
    # bounds promise zero derivatives where it says empty.
    # (Never where the march fuses: nothing needs a gradient there.)
    exact_skipping = settings.majorant is None or settings.majorant.skips_exactly
    restores = voxels is not None and exact_skipping and \
        any(SkippedIntervals.fields_needing_grad(grid, grid.emission_mode))
    walk = choose_walk(grid, *rays, settings.step, settings.skip_empty, settings.stop_transmittance,
                       settings.majorant, policy, restores)
    # The fused op reads density and emission stacked channels-last (as DenseGrid.sampler does).
    stacks = emission and voxels is not None and voxels[1] is not None and not optical_depth_only
    if fused and stacks and not preparing_fields():
        # A render of few lookups per voxel costs less unfused than stacking the fields for the
        # fused op (the same values, bit for bit): the full march's lookups, times the share of
        # (pooled) coarse cells the walk keeps.
        path_length = rays[3]
        lookups = float(torch.ceil(path_length.clamp_min(0) / settings.step).sum()) * settings.rule.size \
            * walk.occupied_fraction
        fused = lookups >= policy.fuse_min_lookups_per_voxel * voxels[0].numel()
    # Rays in no particular order (random training batches) are marched in a coherent one, where
    # the grid is too large for the cache to hold it anyway.
    big = _lookup_bytes(grid, voxels) >= policy.sort_rays_min_grid_bytes
    order = coherent_order(*rays, grid.bounds, policy) if big else None
    return MarchPlan(walk, fused, stacks, order, restores)


def _march_fused(grid, rays, settings: MarchSettings, plan: MarchPlan, optical_depth_only: bool):
    """(emitted, optical depth, depth) of the fused C++ march (:func:`torchvol.ops.march_rays`)."""
    density, emission_grid = voxel_fields(grid)
    walk = plan.walk
    # (The stacked copy in a buffer kept with the density and refilled: no fresh pages.)
    with stacked_scratch(density, emission_grid) if plan.stacks else contextlib.nullcontext(density[..., None]) \
            as volume:
        return march_rays(
            *rays, walk.occupancy, walk.minorant, walk.grid_lo, walk.inv_cell, settings.step, walk.margin,
            walk.stop_optical_depth, walk.lookup_every, walk.group_occupancy, volume,
            *index_map(grid.bounds, density.shape), settings.rule, grid.emission_mode, optical_depth_only,
        )


def march_chunk(grid, origins: Tensor, directions: Tensor, chunk: PackedIntervals, intervals: int,
                settings: MarchSettings, sample, scatter: Optional[Scatter], optical_depth_only: bool,
                restore_skipped: bool):
    """(emitted `(R', C)` or None, optical depth `(R',)`, depth `(R',)` or None) of one chunk of rays
    `(R', 3)` with their ``intervals`` kept intervals ``chunk``: nodes → points → look up → light → composite
    (→ the skipped intervals' gradients, where ``restore_skipped``). ``sample``:
    :func:`~torchvol.core.medium.field_sampler`'s lookup."""
    rule, emission_mode = settings.rule, grid.emission_mode
    directional = view_dependent(grid)
    # The ray of each interval, where something needs it: the torch twins gather with it (no host
    # syncs on GPUs), the in-scattering callback takes it, and so does a view-dependent medium.
    need_ray_ids = scatter is not None or directional or not use_cpp(origins, dtypes=None)
    rays = segment_ids(chunk.offsets, intervals) if need_ray_ids else None
    lengths, nodes, midpoints = interval_nodes(
        chunk.interval_index, chunk.offsets, chunk.path_length, None if optical_depth_only else chunk.t_near,
        settings.step, rule, rays,
    )
    points = interval_points(origins, directions, chunk, nodes, rays)
    ray_of_point = None if rays is None else (rays if rule.size == 1 else rays.repeat_interleave(rule.size))
    density, emission_values = sample(points, directions.index_select(0, ray_of_point) if directional else None)
    if scatter is not None:
        scattered = scatter(points, directions, ray_of_point)
        scattered = scattered if emission_mode == "color" else density[:, None] * scattered
        emission_values = scattered if emission_values is None else emission_values + scattered
    density = rule.means(density.reshape(nodes.shape))
    if emission_values is not None:
        emission_values = rule.means(emission_values.reshape(*nodes.shape, emission_values.shape[-1]))
    if optical_depth_only:  # shadow rays and transmittance: no scan, no weights
        emitted, depth = None, None
        optical_depth = segmented_sum(density * lengths, chunk.offsets)
    else:
        emitted, optical_depth, depth = composite_rays(
            density, lengths, midpoints, chunk.offsets, emission_values, emission_mode
        )
    if restore_skipped:
        skipped = SkippedIntervals(
            grid, origins, directions, chunk.t_near, chunk.path_length, chunk.interval_index, chunk.offsets,
            settings.step, rule, settings.stop_transmittance, emission_mode, scatter, settings.max_samples,
            optical_depth_only,
        )
        extra_emitted, extra_tau, extra_depth = skipped.outputs(
            density, lengths, midpoints, None if optical_depth_only else emission_values, optical_depth
        )
        optical_depth = optical_depth + extra_tau
        if not optical_depth_only:
            depth = depth + extra_depth
            emitted = None if emitted is None else emitted + extra_emitted
    return emitted, optical_depth, depth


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


def coherent_order(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor,
    policy: PlacementPolicy = DEFAULT_POLICY,
) -> Optional[Tensor]:
    """`(R,)` permutation that puts rays with nearby paths through the box next to each other
    (a Morton order of their entry and exit points: two segments whose end points are close are
    close everywhere), or None where consecutive rays already are (judged on the first
    ``policy.sort_check_rays``; see ``PlacementPolicy.sort_rays_mean_gap``) or where the batch has
    fewer than ``policy.sort_rays_min_rays``. Rays that miss go last."""
    if origins.shape[0] < policy.sort_rays_min_rays:
        return None
    bounds = bounds.detach()
    origins, directions, t_near, path_length = (x.detach() for x in (origins, directions, t_near, path_length))
    n = policy.sort_check_rays
    head = ray_end_points(origins[:n], directions[:n], t_near[:n], path_length[:n], bounds)
    head = head[path_length[:n] > 0]
    if head.shape[0] < 2 or float((head[1:] - head[:-1]).abs().mean()) <= policy.sort_rays_mean_gap:
        return None
    key = ray_order_keys(origins, directions, t_near, path_length, bounds, policy.sort_key_bits)
    return torch.argsort(key, stable=True)
