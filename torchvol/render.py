"""``render`` / ``VolumeRenderer``: rays through a medium, to radiance and transmittance.

The pipeline, one call per arrow of docs/design.md §3:

    clip rays to the box -> keep the intervals that touch occupied cells, up to
    early termination -> look up fields -> integrate -> add background

Intervals are the fixed steps of a full march from each ray's box entry;
skipping only drops intervals in coarse cells where the field is exactly 0, so
the answer is that of marching every step. Early termination drops what lies
behind a point where a lower bound of the transmittance is below
``stop_transmittance``; the radiance error this admits is at most
``stop_transmittance`` times the radiance that could arrive from behind that
point (background plus emission), and the transmittance error at most
``stop_transmittance``. Rays that miss the box get no samples and T = 1.
Samples are processed in chunks of at most ``max_samples`` field lookups, so
batches larger than memory allows at once work, in the backward too (each chunk is
recomputed there, ``RECOMPUTE_CHUNKS_IN_BACKWARD``). A batch of rays in no coherent
order (a random training batch) is marched in one, for the cache's sake, and its
results are put back in the caller's order (``SORT_RAYS_MEAN_GAP``).
"""
import functools
import inspect
import math
from typing import Callable, NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from ._checks import as_floating_tensor, check_finite, check_positive_number, check_same_float_dtype
from ._ext import has_extension
from .grid import DenseGrid
from .ops import (
    footprint_bounds,
    occupied_intervals,
    optical_depth_reaches,
    ray_box_intersect,
    ray_box_intersect_torch,
    ray_end_points,
    ray_order_keys,
    ray_points,
    segment_ids,
    segmented_sum,
)
from .quadrature import QUADRATURES, composite_rays, interval_means, interval_nodes
from .rays import Rays
from .lights import Light
from .phase import PhaseFunction
from .scattering import SHADOW_MODES, InScattering
from .skipped import SkippedIntervals
from .tracking import MajorantGrid

__all__ = [
    "render",
    "VolumeRenderer",
    "RenderOutput",
    "integrate_rays",
    "DEFAULT_MAX_SAMPLES",
    "DEFAULT_STOP_TRANSMITTANCE",
]

#: Default cap on field lookups per chunk (about a million): with 4 channels in
#: float32, each chunk's intermediates take about a hundred MB with autograd. A
#: compromise on CPU (128³ grid with 3 emission channels, 4.5M lookups, 2 threads,
#: forward / forward + backward ms: 2^19 154 / 506, 2^20 159 / 460, 2^21 167 / 437,
#: 2^22 181 / 466): larger chunks pay page faults (glibc maps each array over 32 MB
#: afresh and the kernel zero-fills every page of it on first touch), smaller ones the
#: dense volume gradient every chunk's backward zeroes and autograd adds up.
DEFAULT_MAX_SAMPLES = 1 << 20

#: Whether a march of several chunks recomputes each chunk in the backward (torch.utils.checkpoint)
#: instead of keeping every chunk's sample intermediates: backward memory then stays that of one
#: chunk plus per-ray state, like the forward's, for ~30 % more fwd+bwd time at 256² rays
#: (benchmarks/bench_memory.py measures both). Tests switch it off to compare.
RECOMPUTE_CHUNKS_IN_BACKWARD = True

#: Default early-termination threshold on the transmittance (0 disables it).
DEFAULT_STOP_TRANSMITTANCE = 1e-5


class RenderOutput(NamedTuple):
    """What :func:`render` returns for rays of batch shape `(...)`.

    Attributes:
        radiance: `(..., C)` radiance reaching the ray origin, background included.
        transmittance: `(...)` T = exp(-τ) through the whole volume.
        optical_depth: `(...)` τ = ∫ σ_t along the ray inside the box.
        depth: `(...)` expected distance of the first interaction, Σ_k w_k t_k with
            w_k the interaction probability of interval k and t_k its midpoint
            (not normalised: divide by ``opacity`` for the depth of opaque matter).
    """

    radiance: Tensor
    transmittance: Tensor
    optical_depth: Tensor
    depth: Tensor

    @property
    def opacity(self) -> Tensor:
        """`(...)` 1 - T, computed as -expm1(-τ) (accurate for thin media)."""
        return -torch.expm1(-self.optical_depth)


def _background(
    background, batch_shape: torch.Size, like: Tensor, channels: Optional[int], validate: bool = True
) -> Optional[Tensor]:
    """Background radiance (a number, `(C,)` or `(..., C)`) broadcast to `(R, C)`, or None;
    ValueError for NaN / inf entries where ``validate``."""
    if background is None:
        return None
    background = as_floating_tensor("background", background, like=like)
    check_same_float_dtype(("rays", "background"), (like, background))
    if validate:
        check_finite("background", background)
    background = background.reshape(1) if background.dim() == 0 else background
    n_channels = channels if channels is not None else background.shape[-1]
    try:
        return torch.broadcast_to(background, (*batch_shape, n_channels)).reshape(-1, n_channels)
    except RuntimeError:
        want = "C" if channels is None else str(channels)
        raise ValueError(
            f"background must broadcast to the ray batch shape {tuple(batch_shape)} with {want} channels: "
            f"a number, ({want},) or {(*batch_shape, want)}; got {tuple(background.shape)}"
        ) from None


def check_grid_and_rays(grid, rays) -> None:
    """TypeError unless ``grid`` is a medium and ``rays`` are Rays of its dtype and device."""
    if not isinstance(grid, DenseGrid) and not (hasattr(grid, "sampler") and hasattr(grid, "bounds")):
        raise TypeError(
            f"grid must be a torchvol.DenseGrid (or provide .bounds, .sampler(), .emission_mode, .channels), "
            f"got {type(grid).__name__}"
        )
    if not isinstance(rays, Rays):
        raise TypeError(f"rays must be a torchvol.Rays, got {type(rays).__name__}")
    check_same_float_dtype(("grid.bounds", "rays.origins"), (grid.bounds, rays.origins))


def check_march_settings(
    step_size, quadrature: str, max_samples, stop_transmittance=0.0, majorant: Optional[MajorantGrid] = None
) -> float:
    """Validate the marching settings shared by render and transmittance; returns the step."""
    step = check_positive_number("step_size", step_size)
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
    if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
        raise ValueError(f"max_samples must be an int >= 1, got {max_samples!r}")
    if isinstance(stop_transmittance, bool) or not isinstance(stop_transmittance, (int, float)) or not (
        0 <= stop_transmittance < 1
    ):
        raise ValueError(f"stop_transmittance must be a number in [0, 1), got {stop_transmittance!r}")
    if majorant is not None and not isinstance(majorant, MajorantGrid):
        raise TypeError(f"majorant must be a torchvol.MajorantGrid or None, got {type(majorant).__name__}")
    return step


#: Empty-space skipping runs only where at least this fraction of the (pooled) coarse
#: cells is empty. The per-interval walk costs about a tenth of what a kept interval
#: costs downstream (bench_tracking.py: ~6 vs ~85 ns per interval on 2 CPU cores),
#: so with fewer empty cells the full march is faster, and gives the same values.
SKIP_MIN_EMPTY_FRACTION = 0.1

#: The skipping walk passes empty stretches of about this many coarse cells with one
#: lookup (an occupancy pooled over groups of intervals); the kept intervals are the same.
SKIP_GROUP_CELLS = 4

#: On fully occupied grids early termination searches each ray's stop in blocks of
#: about this many coarse cells (one minorant lookup per block): the stop comes at
#: most one block after the per-interval walk's. Larger blocks make the search
#: cheaper (~3 ms for 65536 rays on a 64³ coarse grid at 2, ~1.5 at 4) but cost up
#: to a block of extra samples (~85 ns each) on every ray that does terminate.
STOP_SEARCH_BLOCK_CELLS = 2

#: Before searching where rays stop, render bounds each ray's optical depth from above
#: on a grid of about this many cells along the longest axis (the density's maximum over
#: each cell's footprint): if no ray can reach the stop, nothing can terminate early
#: and every step is marched, without the search or (when nothing can be skipped either)
#: a majorant grid. At 8, a 128³ grid costs ~0.5 ms to bound and ~1 ms per 65536 rays to
#: walk (bench_tracking.py's dense scene: bounds 9.9 against the stop's 11.5; 16.0 at 4).
STOP_CHECK_CELLS = 8

#: Without a given ``majorant``, render builds none (nor bounds the density for the stop)
#: when the march has fewer samples than this fraction of the grid's cells: pooling the
#: grid costs ~2-3 ns per cell, a sample ~10-25 ns forward, so skipping every sample
#: could not pay for the build (a 64³ grid: ~0.9 ms of a 2 ms render of 36 rays). Every
#: step is marched then, which is exact (early termination only ever drops error).
SMALL_MARCH_SAMPLES_PER_CELL = 1.0 / 8

#: Rays are reordered (and their results put back) when consecutive rays' paths are on
#: average farther apart than this fraction of the box (per axis, entry and exit points):
#: then lookups of consecutive rays share no cached cells. Shuffled 256² camera rays through
#: a 128³ grid with 3 emission channels (bench_quadrature.py): forward 261 -> 155 ms, forward
#: + backward 638 -> 424 ms; rays in image order (~0.008 apart) are left as they are.
SORT_RAYS_MEAN_GAP = 1.0 / 16

#: ... and only for grids of at least this many bytes (density and emission): lookups into
#: smaller ones hit the cache in any order (one thread, 262144 lookups and their backward,
#: random against sorted rays: 48³ 1.08x, 64³ 1.26x, 96³ 1.35x, 128³ 1.71x faster sorted;
#: sorting 4096 rays costs ~0.8 ms, more than it saved at 48³ in examples/fit_density.py).
SORT_RAYS_MIN_GRID_BYTES = 1 << 20


@functools.lru_cache(maxsize=None)
def _sampler_takes_expected_points(grid_type: type) -> bool:
    """Whether ``grid_type.sampler`` accepts the ``expected_points`` hint (DenseGrid's does; a
    subclass may override it with the older ``sampler(emission)``); once per class."""
    return "expected_points" in inspect.signature(grid_type.sampler).parameters


def place_intervals(
    grid,
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    path_length: Tensor,
    step: float,
    skip_empty: bool,
    stop_transmittance: float,
    majorant: Optional[MajorantGrid],
    ray_index: bool = True,
):
    """The kept intervals of flat rays, packed: ``(ray_index, interval_index, offsets)``
    (``ray_index`` empty unless asked for: the offsets tell the same; ``interval_index``
    None where every ray keeps its first intervals, k = 0, 1, ..., which a full march
    and an early-terminated one on a fully occupied grid do: not written then).

    Chooses the walk: a full march when nothing can be skipped or stopped (or the
    field is a function no majorant grid bounds, or fewer than
    ``SKIP_MIN_EMPTY_FRACTION`` of the coarse cells are empty); the per-interval walk of
    :func:`~torchvol.ops.occupied_intervals` over the pooled occupancy and minorant;
    and, where every coarse cell is occupied and only early termination can act,
    a walk in blocks of about ``STOP_SEARCH_BLOCK_CELLS`` coarse cells that finds where each ray stops
    (the minorant pooled over a block bounds each of its intervals, so the stop
    comes at or after the per-interval walk's, within the same error bound),
    then a full march up to there. Before that search (and, without a given
    ``majorant``, before building one when the density is > 0 everywhere) each ray's
    optical depth is bounded from above on a grid of about ``STOP_CHECK_CELLS`` cells
    per axis: if none can reach the stop, no ray would stop and the full march is the
    same answer, without the search. The same grid's minimum tells, without a majorant
    grid, that the density is > 0 everywhere (nothing to skip); without a stop, the
    density's own minimum does (one pass, no bounds).
    """
    stop_optical_depth = -math.log(stop_transmittance) if stop_transmittance > 0 else math.inf
    bounds = grid.bounds.detach()
    origins, directions, t_near, path_length = (x.detach() for x in (origins, directions, t_near, path_length))

    def prefixes(placed):  # (every ray keeps its first intervals: no interval_index)
        return placed[0], None, placed[2]

    def full_march(length: Tensor):
        occupancy = torch.ones(1, 1, 1, dtype=torch.bool, device=bounds.device)
        return prefixes(occupied_intervals(
            origins, directions, t_near, length, occupancy, bounds.new_zeros(1, 1, 1), bounds[0],
            1.0 / (bounds[1] - bounds[0]), step, 0.0, math.inf, ray_index=ray_index, interval_index=False,
        ))

    def stop_reachable(bound: Tensor, cell: Tensor) -> bool:
        """Whether some ray's optical depth may reach the stop, with ``bound`` a majorant per cell."""
        # (The threshold lowered by a margin for the walk's rounding.)
        threshold = stop_optical_depth / (1.0 + 1e-4)
        if not (has_extension() and origins.device.type == "cpu"):
            # The torch twin's lockstep walk costs more than the search it could save: only
            # the global maximum is checked (either way the answer is the same; this picks the path).
            return path_length.numel() > 0 and float(path_length.max()) * float(bound.max()) >= threshold
        reaches = optical_depth_reaches(origins, directions, t_near, path_length, bound, bounds[0], cell, threshold)
        return bool(reaches.any())

    no_bounds = majorant is None and not isinstance(grid, DenseGrid)
    if no_bounds or (not skip_empty and stop_optical_depth == math.inf):
        return full_march(path_length)
    checked = False  # whether stop_reachable has answered True
    coarse = None  # (majorant per block, block size): the grid stop_reachable walks
    if majorant is None:
        density = grid.density.detach()
        if float(path_length.sum()) < step * SMALL_MARCH_SAMPLES_PER_CELL * density.numel():
            return full_march(path_length)  # too few samples for any grid to pay
        if stop_optical_depth == math.inf:  # skipping alone (skip_empty: see above)
            if float(density.min()) > 0:
                return full_march(path_length)  # density > 0 everywhere: nothing to skip
        else:
            # Before building a majorant grid, bounds on a much coarser one: if nothing can
            # be skipped (density > 0 everywhere, or skipping off) and no ray can stop, the
            # full march is the answer.
            block = max(1, -(-max(density.shape) // STOP_CHECK_CELLS))
            bound, floor = footprint_bounds(density, block)
            coarse = (bound, grid.cell_size * block)
            if not skip_empty or float(floor.min()) > 0:
                if not stop_reachable(*coarse):
                    return full_march(path_length)
                checked = True
        majorant = MajorantGrid(grid)
    else:
        majorant.ensure_current(grid)
    # Widen intervals by a small fraction of a coarse cell against rounding in the cell lookup.
    margin = 1e-3 * float(majorant.cell.min())
    grid_lo, inv_cell = majorant.lo, 1.0 / majorant.cell
    occupancy = None
    if skip_empty and not majorant.all_occupied:
        occupancy = majorant.pooled("occupancy", step, margin)
        # (With a threshold > 0 skipping changes values, so it is not switched off.)
        if majorant.threshold == 0 and majorant.pooled_occupied_fraction(step, margin) > 1.0 - SKIP_MIN_EMPTY_FRACTION:
            occupancy = None  # too little to skip: the walk would cost more than it saves
    if occupancy is None:  # nothing (worth) skipping
        if stop_optical_depth == math.inf:
            return full_march(path_length)
        if not checked and not stop_reachable(*(coarse or majorant.coarse_majorant(STOP_CHECK_CELLS))):
            return full_march(path_length)
        per_block = max(1, int(STOP_SEARCH_BLOCK_CELLS * float(majorant.cell.min()) // step))
        block = per_block * step
        everywhere = torch.ones_like(majorant.occupancy)
        return prefixes(occupied_intervals(
            origins, directions, t_near, path_length, everywhere, majorant.pooled("minorant", block, margin), grid_lo,
            inv_cell, step, margin, stop_optical_depth, lookup_every=per_block, ray_index=ray_index,
            interval_index=False,
        ))
    # Without a stop the minorant is not read: the unpooled one has the right shape.
    minorant = majorant.pooled("minorant", step, margin) if stop_optical_depth < math.inf else majorant.minorant
    per_group = max(1, int(SKIP_GROUP_CELLS * float(majorant.cell.min()) // step))
    groups = majorant.pooled_groups(step, margin, per_group) if per_group > 1 else None
    return occupied_intervals(
        origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell, step, margin,
        stop_optical_depth, lookup_every=per_group, group_occupancy=groups, ray_index=ray_index,
    )


def integrate_rays(
    grid,
    origins: Tensor,
    directions: Tensor,
    step: float,
    quadrature: str,
    emission: bool,
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
    majorant: Optional[MajorantGrid] = None,
    t_max: Optional[Tensor] = None,
    scatter: Optional[Callable[[Tensor, Tensor, Tensor], Tensor]] = None,
    optical_depth_only: bool = False,
    clipped: Optional[Tuple[Tensor, Tensor]] = None,
):
    """Clip flat rays `(R, 3)` to the box, place and look up the kept intervals, integrate.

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
    t_near, t_far = ray_box_intersect(origins, directions, grid.bounds) if clipped is None else clipped
    if torch.is_grad_enabled() and (origins.requires_grad or directions.requires_grad):
        # Moving a ray moves where it enters and leaves the box: those terms too. The op's values,
        # the differentiable twin's gradients (its slab test divides by 1 on parallel axes).
        near, far = ray_box_intersect_torch(origins, directions, grid.bounds.detach())
        t_near, t_far = t_near + (near - near.detach()), t_far + (far - far.detach())
    if t_max is not None:
        t_far = torch.minimum(t_far, t_max.detach())
    path_length = (t_far - t_near).clamp_min(0.0)
    # Rays in no particular order (random training batches) are marched in a coherent one,
    # where the grid is too large for the cache to hold it anyway.
    big = isinstance(grid, DenseGrid) and _grid_bytes(grid) >= SORT_RAYS_MIN_GRID_BYTES
    order = _coherent_order(origins, directions, t_near, path_length, grid.bounds) if big else None
    if order is not None:
        origins, directions, t_near, path_length = (x[order] for x in (origins, directions, t_near, path_length))
    _, interval_index, offsets = place_intervals(
        grid, origins, directions, t_near, path_length, step, skip_empty, stop_transmittance, majorant,
        ray_index=False,
    )
    # The ray of each interval, per chunk, where something needs it: the torch twins gather
    # with it (no host syncs on GPUs) and the in-scattering callback takes it.
    need_ray_ids = scatter is not None or not (has_extension() and origins.device.type == "cpu")
    nodes_per_interval = 2 if quadrature == "trapezoid" else 1
    offsets_host = offsets.cpu()
    expected = int(offsets_host[-1]) * nodes_per_interval
    if isinstance(grid, DenseGrid) and _sampler_takes_expected_points(type(grid)):
        sample = grid.sampler(emission=emission, expected_points=expected)  # it picks the layout for this many
    else:  # duck-typed fields, or subclasses with their own sampler(emission)
        sample = grid.sampler(emission=emission)
    emission_mode = getattr(grid, "emission_mode", "source")
    n_rays = origins.shape[0]
    budget = max(1, max_samples // nodes_per_interval)  # intervals per chunk

    # Skipped intervals still have derivatives (torchvol.skipped): restored in the backward
    # unless the march keeps every ray's first intervals (nothing empty was dropped then) or
    # the caller's occupancy treats its empty cells as empty by name.
    exact_skipping = majorant is None or majorant.skips_exactly
    restore_skipped = (interval_index is not None and isinstance(grid, DenseGrid) and exact_skipping
                       and any(SkippedIntervals.fields_needing_grad(grid, emission_mode)))

    def march(r0: int, r1: int) -> Tuple[Optional[Tensor], Tensor, Optional[Tensor]]:
        """(emitted `(R', C)` or None, optical depth `(R',)`, depth `(R',)` or None) of rays r0:r1."""
        lo, hi = int(offsets_host[r0]), int(offsets_host[r1])
        chunk_offsets = offsets[r0 : r1 + 1] - lo
        rays = segment_ids(chunk_offsets, hi - lo) if need_ray_ids else None
        o, d, t0, length = origins[r0:r1], directions[r0:r1], t_near[r0:r1], path_length[r0:r1]
        # Lengths, nodes and (for the depth) midpoint distances of the chunk's intervals.
        chunk_index = None if interval_index is None else interval_index[lo:hi]  # None: each ray's first
        lengths, nodes, midpoints = interval_nodes(
            chunk_index, chunk_offsets, length, None if optical_depth_only else t0, step, quadrature, rays
        )
        # Positions relative to the box entry (docs/design.md §5): entry + s * direction.
        points = ray_points(o + t0[:, None] * d, d, chunk_offsets, nodes, rays).reshape(-1, 3)
        density, emission_values = sample(points)
        if scatter is not None:
            ray_of_point = rays if nodes_per_interval == 1 else rays.repeat_interleave(nodes_per_interval)
            scattered = scatter(points, d, ray_of_point)
            scattered = scattered if emission_mode == "color" else density[:, None] * scattered
            emission_values = scattered if emission_values is None else emission_values + scattered
        density = interval_means(density.reshape(nodes.shape))
        if emission_values is not None:
            emission_values = interval_means(emission_values.reshape(*nodes.shape, emission_values.shape[-1]))
        if optical_depth_only:  # shadow rays and transmittance: no scan, no weights
            chunk_emitted, chunk_depth = None, None
            chunk_optical_depth = segmented_sum(density * lengths, chunk_offsets)
        else:
            chunk_emitted, chunk_optical_depth, chunk_depth = composite_rays(
                density, lengths, midpoints, chunk_offsets, emission_values, emission_mode
            )
        if restore_skipped:
            plan = SkippedIntervals(
                grid, o, d, t0, length, chunk_index, chunk_offsets, step, quadrature, stop_transmittance,
                emission_mode, scatter, max_samples, optical_depth_only,
            )
            extra_emitted, extra_tau, extra_depth = plan.outputs(
                density, lengths, midpoints, None if optical_depth_only else emission_values, chunk_optical_depth
            )
            chunk_optical_depth = chunk_optical_depth + extra_tau
            if not optical_depth_only:
                chunk_depth = chunk_depth + extra_depth
                chunk_emitted = None if chunk_emitted is None else chunk_emitted + extra_emitted
        return chunk_emitted, chunk_optical_depth, chunk_depth

    # Chunks: the longest runs of whole rays whose intervals fit the budget (at least one ray each).
    chunks = []
    r0 = 0
    while True:
        r1 = int(torch.searchsorted(offsets_host, offsets_host[r0] + budget, right=True)) - 1
        r1 = min(max(r1, r0 + 1), n_rays)
        chunks.append((r0, r1))
        r0 = r1
        if r0 >= n_rays:
            break
    # With several chunks and a backward to come, each chunk is marched again in the backward
    # instead of keeping its samples' intermediates until then: memory stays that of a few chunks
    # (plus per-ray outputs) whatever the number of rays (benchmarks/bench_memory.py). The first
    # chunk is marched plainly and tells whether there is a graph at all (nothing may require
    # grad); the last is kept too: its backward runs first, so recomputing it would save nothing.
    parts = []
    for i, (r0, r1) in enumerate(chunks):
        recompute = (RECOMPUTE_CHUNKS_IN_BACKWARD and 0 < i < len(chunks) - 1 and torch.is_grad_enabled()
                     and parts[0][1].requires_grad)
        parts.append(checkpoint(march, r0, r1, use_reentrant=False) if recompute else march(r0, r1))
    if order is not None:
        inverse = torch.empty_like(order).scatter_(0, order, torch.arange(order.shape[0], device=order.device))
        back = lambda values: torch.cat(values)[inverse]  # noqa: E731
    else:
        back = torch.cat
    emitted, optical_depth, depth = zip(*parts)
    return (None if emitted[0] is None else back(emitted)), back(optical_depth), \
        (None if depth[0] is None else back(depth))


def _grid_bytes(grid: DenseGrid) -> int:
    """Bytes of the fields a lookup reads: density and emission."""
    channels = 1 + (grid.emission.shape[0] if grid.emission is not None else 0)
    return grid.density.numel() * channels * grid.density.element_size()


#: Bits per coordinate of the sort key (six coordinates: the entry and exit points), and
#: how many leading rays judge whether the batch is already coherent.
_SORT_BITS = 5
_SORT_CHECK_RAYS = 4096


def _coherent_order(
    origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, bounds: Tensor
) -> Optional[Tensor]:
    """`(R,)` permutation that puts rays with nearby paths through the box next to each other
    (a Morton order of their entry and exit points: two segments whose end points are close are
    close everywhere), or None where consecutive rays already are (judged on the first
    ``_SORT_CHECK_RAYS``; see ``SORT_RAYS_MEAN_GAP``). Rays that miss go last."""
    bounds = bounds.detach()
    origins, directions, t_near, path_length = (x.detach() for x in (origins, directions, t_near, path_length))
    n = _SORT_CHECK_RAYS
    head = ray_end_points(origins[:n], directions[:n], t_near[:n], path_length[:n], bounds)
    head = head[path_length[:n] > 0]
    if head.shape[0] < 2 or float((head[1:] - head[:-1]).abs().mean()) <= SORT_RAYS_MEAN_GAP:
        return None
    key = ray_order_keys(origins, directions, t_near, path_length, bounds, _SORT_BITS)
    return torch.argsort(key, stable=True)


def _scene_channels(grid, lights: Sequence[Light], scattering: bool) -> Optional[int]:
    """The radiance channel count the scene implies (None if nothing sets one), or ValueError."""
    counts = {}
    if getattr(grid, "channels", None) is not None:
        counts["emission"] = grid.channels
    if scattering:
        if grid.albedo.dim() > 0:
            counts["albedo"] = grid.albedo.shape[0]
        for i, light in enumerate(lights):
            counts[f"lights[{i}]"] = light.channels
    n = max(counts.values(), default=None)
    bad = {name: c for name, c in counts.items() if c not in (1, n)}
    if bad:
        raise ValueError(f"channel counts must be 1 or one common C, got {counts}")
    return n


def render(
    grid: DenseGrid,
    rays: Rays,
    step_size: float = 0.01,
    lights: Sequence[Light] = (),
    phase: Optional[PhaseFunction] = None,
    background: Union[Tensor, float, Sequence[float], None] = None,
    *,
    quadrature: str = "midpoint",
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
    majorant: Optional[MajorantGrid] = None,
    shadow: str = "auto",
    shadow_step: Optional[float] = None,
    light_volume_spacing: Optional[float] = None,
    validate: bool = True,
) -> RenderOutput:
    """Render rays through a medium: absorption, emission, single scattering and background.

    Solves (docs/physics.md (3)–(5), with the incident light from the lights)
    ``L = T(0, d) L_bg + ∫_0^d T(0, s) L_s(s) ds``, ``L_s = L_e + σ_s Σ p E T_light``,
    with the rays clipped to the grid's box. Single scattering is computed only
    when there are lights and the albedo is non-zero; otherwise none of its cost
    is paid. Differentiable with respect to every tensor of ``grid`` (through the
    camera and the shadow paths), the lights' power, the phase parameter, the
    background, and the ray origins and directions (sample placement itself is
    not differentiated).

    Args:
        grid: the medium (a :class:`DenseGrid`, or any object with ``bounds``,
            ``channels``, ``emission_mode`` and ``sampler(emission)``, which is then
            marched without skipping).
        rays: rays of batch shape `(...)`.
        step_size: interval length in world units, > 0. Homogeneous media are exact at
            any step; otherwise the error falls as step² (midpoint, trapezoid).
        lights: :class:`DirectionalLight` / :class:`PointLight` sources for single scattering.
        phase: phase function (:class:`Isotropic` if None).
        background: radiance entering from behind: a number, `(C,)` or `(..., C)`;
            None for black.
        quadrature: ``"midpoint"`` (default), ``"trapezoid"`` or ``"left"``
            (see :mod:`torchvol.quadrature`).
        max_samples: at most this many field lookups per chunk of rays; lower it
            to save memory. It bounds the backward's memory too: a march of several
            chunks marches each again in the backward (``RECOMPUTE_CHUNKS_IN_BACKWARD``)
            instead of keeping every chunk's intermediates (all but the first and the last),
            so forward+backward memory is three chunks' plus per-ray state at any number of
            rays. Default
            :data:`DEFAULT_MAX_SAMPLES`.
        skip_empty: drop the intervals in coarse cells where the field is exactly 0
            (when at least ``SKIP_MIN_EMPTY_FRACTION`` = 10 % of the cells are empty;
            with fewer, skipping costs more than it saves and every step is marched; so it
            is, without a given ``majorant``, for marches of fewer samples than
            ``SMALL_MARCH_SAMPLES_PER_CELL`` = 1/8 of the grid's cells).
            Neither values nor gradients change: the skipped intervals' derivatives
            (not 0: raising a zero density dims what lies behind) are restored in the
            backward without looking anything up (:mod:`torchvol.skipped`), so a grid of
            zeros gets the full march's gradient. Skipping that drops gradients is an
            opt-in by name: pass an :class:`OccupancyGrid` as ``majorant``.
        stop_transmittance: stop a ray once a lower bound of its transmittance is
            below this ε (0 never stops); the radiance error is at most ε times
            the radiance that could arrive from behind the stop, the transmittance
            error at most ε. Gradients are bounded alike: per ray of length ℓ in the
            box and per channel, the L1 norm over grid values of the error of ∂L/∂σ is
            at most 2 ε ℓ (L_bg + ℓ max L_s + max ∂L_s/∂σ), of ∂L/∂L_e at most ε ℓ, of
            ∂T/∂σ at most 2 ε ℓ (docs/physics.md; ``tests/test_skipped.py`` checks it).
            Default :data:`DEFAULT_STOP_TRANSMITTANCE`. Applies to shadow rays too.
        majorant: a :class:`MajorantGrid` of ``grid`` to reuse across renders of an
            unchanged grid (it is rebuilt here if the grid's density or emission changed
            since: a new tensor, or the same one modified in place); or an
            :class:`OccupancyGrid` the training loop owns (its empty cells are treated as
            empty and get no gradient). By default one is built for each call (a pooling
            pass over the density, small next to the march).
        shadow: how shadow transmittance is computed, one of ``"auto"``, ``"exact"``,
            ``"volume"`` (see :mod:`torchvol.scattering`).
        shadow_step: step of shadow rays (default ``step_size``).
        light_volume_spacing: lattice spacing of light transmittance volumes, world
            units (default: the grid's smallest cell, or 1/64 of the box's smallest
            side if finer, but not below the shadow step).
        validate: check that ``background`` is finite (reads it); pass ``False`` in
            validated hot loops. Non-finite values that get past validation (here or with
            ``DenseGrid(..., validate=False)``) propagate: a NaN density or emission makes
            the radiance of every ray that crosses it NaN, never a silent 0.

    Returns:
        :class:`RenderOutput` with radiance `(..., C)` (C from emission, albedo,
        lights or background, else 1), transmittance, optical_depth and depth `(...)`.

    Example:
        >>> grid = DenseGrid(torch.full((8, 8, 8), 2.0), [[-1.0, -1, -1], [1, 1, 1]])
        >>> rays = Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]))
        >>> out = render(grid, rays, step_size=0.3, background=1.0)
        >>> torch.allclose(out.transmittance, torch.exp(torch.tensor([-4.0])))
        True
    """
    check_grid_and_rays(grid, rays)
    step = check_march_settings(step_size, quadrature, max_samples, stop_transmittance, majorant)
    lights = check_lights(lights, phase)
    if shadow not in SHADOW_MODES:
        raise ValueError(f"shadow must be one of {SHADOW_MODES}, got {shadow!r}")
    shadow_step = step if shadow_step is None else check_positive_number("shadow_step", shadow_step)

    batch = rays.shape
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    scattering = bool(lights) and isinstance(grid, DenseGrid) and grid.scatters
    channels = _scene_channels(grid, lights, scattering)
    background = _background(background, batch, rays.origins, channels, validate)
    n_channels = channels or (background.shape[-1] if background is not None else 1)
    scatter, clipped = None, None
    if scattering:
        if majorant is None and (skip_empty or stop_transmittance > 0):
            majorant = MajorantGrid(grid)  # shared by the camera and all shadow rays

        def shadow_optical_depth(points: Tensor, towards_light: Tensor, distance: Tensor) -> Tensor:
            return integrate_rays(
                grid, points, towards_light, shadow_step, quadrature, False, max_samples, skip_empty,
                stop_transmittance, majorant, t_max=distance, optical_depth_only=True,
            )[1]

        clipped = t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
        camera_samples = int(torch.ceil((t_far - t_near) / step).sum()) * (2 if quadrature == "trapezoid" else 1)
        if light_volume_spacing is not None:
            light_volume_spacing = check_positive_number("light_volume_spacing", light_volume_spacing)
        scatter = InScattering(
            grid, lights, phase, shadow_optical_depth, shadow, camera_samples, shadow_step, light_volume_spacing
        )
    emitted, optical_depth, depth = integrate_rays(
        grid, origins, directions, step, quadrature, getattr(grid, "channels", None) is not None, max_samples,
        skip_empty, stop_transmittance, majorant, scatter=scatter, clipped=clipped,
    )
    if emitted is None:
        emitted = origins.new_zeros(origins.shape[0], n_channels)
    emitted = emitted.expand(-1, n_channels)
    transmittance = torch.exp(-optical_depth)
    radiance = emitted if background is None else emitted + transmittance[:, None] * background
    return RenderOutput(
        radiance.reshape(*batch, n_channels),
        transmittance.reshape(batch),
        optical_depth.reshape(batch),
        depth.reshape(batch),
    )


def check_lights(lights, phase) -> list:
    """The lights as a list, or TypeError; phase must be a PhaseFunction or None."""
    if isinstance(lights, Light):
        lights = [lights]
    try:
        lights = list(lights)
    except TypeError:
        raise TypeError(f"lights must be a sequence of torchvol lights, got {type(lights).__name__}") from None
    for i, light in enumerate(lights):
        if not isinstance(light, Light):
            raise TypeError(f"lights[{i}] must be a DirectionalLight or PointLight, got {type(light).__name__}")
    if phase is not None and not isinstance(phase, PhaseFunction):
        raise TypeError(f"phase must be a torchvol phase function (Isotropic, HenyeyGreenstein, ...), got {type(phase).__name__}")
    return lights


class VolumeRenderer(nn.Module):
    """The ``nn.Module`` twin of :func:`render`: holds the settings, renders in ``forward``.

    Args:
        step_size, quadrature, max_samples, skip_empty, stop_transmittance, shadow,
            shadow_step: see :func:`render`.
        background: default background radiance (see :func:`render`); a
            ``forward`` argument overrides it.

    Example:
        >>> renderer = VolumeRenderer(step_size=0.05)
        >>> grid = DenseGrid(torch.ones(4, 4, 4), [[0.0, 0, 0], [1, 1, 1]])
        >>> renderer(grid, Rays(torch.tensor([[0.5, 0.5, -1]]), torch.tensor([[0.0, 0, 1]]))).transmittance
        tensor([0.3679])
    """

    def __init__(
        self,
        step_size: float = 0.01,
        quadrature: str = "midpoint",
        max_samples: int = DEFAULT_MAX_SAMPLES,
        background: Union[Tensor, float, Sequence[float], None] = None,
        skip_empty: bool = True,
        stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
        shadow: str = "auto",
        shadow_step: Optional[float] = None,
    ):
        super().__init__()
        if shadow not in SHADOW_MODES:
            raise ValueError(f"shadow must be one of {SHADOW_MODES}, got {shadow!r}")
        self.shadow = shadow
        self.shadow_step = shadow_step
        self.step_size = check_march_settings(step_size, quadrature, max_samples, stop_transmittance)
        self.quadrature = quadrature
        self.max_samples = max_samples
        self.background = background
        self.skip_empty = skip_empty
        self.stop_transmittance = stop_transmittance

    def forward(
        self, grid: DenseGrid, rays: Rays, lights: Sequence = (), phase=None, background=None,
        majorant: Optional[MajorantGrid] = None,
    ) -> RenderOutput:
        return render(
            grid,
            rays,
            self.step_size,
            lights,
            phase,
            self.background if background is None else background,
            quadrature=self.quadrature,
            max_samples=self.max_samples,
            skip_empty=self.skip_empty,
            stop_transmittance=self.stop_transmittance,
            majorant=majorant,
            shadow=self.shadow,
            shadow_step=self.shadow_step,
        )

    def extra_repr(self) -> str:
        return (
            f"step_size={self.step_size}, quadrature={self.quadrature!r}, max_samples={self.max_samples}, "
            f"skip_empty={self.skip_empty}, stop_transmittance={self.stop_transmittance}, shadow={self.shadow!r}"
        )
