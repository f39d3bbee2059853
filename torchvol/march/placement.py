"""Where a march looks: the kept intervals of each ray, and the policy that picks the walk.

Intervals are the fixed steps of a full march from each ray's box entry; skipping
only drops intervals in coarse cells where the field is exactly 0 (the medium's
:meth:`~torchvol.Medium.bounds_grid`), so the answer is that of marching every step.
Early termination drops what lies behind a point where a lower bound of the
transmittance is below ``stop_transmittance``. :class:`PlacementPolicy` holds the
thresholds that choose between the walks; none changes a value beyond the documented
error bounds, only the time it takes.
"""
import dataclasses
import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ..core.medium import has_bounds_grid, voxel_cell, voxel_fields
from ..ops import footprint_bounds, occupied_intervals, optical_depth_reaches
from ..ops._dispatch import use_cpp
from .tracking import MajorantGrid

__all__ = ["PackedIntervals", "PlacementPolicy", "DEFAULT_POLICY", "IntervalWalk", "place_intervals", "choose_walk",
           "shared_majorant"]


@dataclasses.dataclass(frozen=True)
class PlacementPolicy:
    """The tuning constants of a march. Pass one as ``render(..., policy=...)`` to change them; the
    defaults are :data:`DEFAULT_POLICY`. They decide how an answer is computed, not what it is: the
    same values (skipping, ordering, fusing, recomputing), or within early termination's bound (where
    the stop search ends). The measurements
    behind each default are in ``benchmarks/results/placement_policy.md``.

    Attributes:
        skip_min_empty_fraction: skip empty space only where at least this fraction of the
            (pooled) coarse cells is empty: below it the walk costs more than it saves
            (bench_tracking.py).
        skip_min_empty_fraction_with_gradient: the same where the skipped intervals' gradients
            are restored in the backward (:mod:`torchvol.march.skipped`), which costs a visit per
            skipped node and a coefficient per kept interval (bench_tracking.py).
        skip_group_cells: the skipping walk passes empty stretches of about this many coarse
            cells with one lookup (the kept intervals are the same; bench_tracking.py).
        stop_search_block_cells: on fully occupied grids early termination searches each ray's
            stop in blocks of about this many coarse cells (one minorant lookup per block; the
            stop comes at most a block later; bench_tracking.py).
        stop_check_cells: before searching where rays stop, each ray's optical depth is bounded
            on a grid of about this many cells along the longest axis; if no ray can reach the
            stop, every step is marched without the search (bench_tracking.py).
        small_march_samples_per_cell: without a given ``majorant``, a march of fewer samples than
            this fraction of the grid's cells builds no majorant grid and marches every step
            (exact): the build would cost more than skipping could save (bench_tolerance.py's
            pilot marches).
        sort_rays_mean_gap: rays are reordered (their results put back) when consecutive rays'
            entry and exit points are on average farther apart than this fraction of the box, so
            that consecutive lookups share cached cells (bench_quadrature.py, shuffled rays).
        sort_rays_min_grid_bytes: ... and only for voxel grids of at least this many bytes:
            smaller ones stay in the cache in any order (examples/fit_density.py's 48³).
        recompute_chunks_in_backward: a march of several chunks recomputes each chunk in the
            backward (torch.utils.checkpoint) instead of keeping every chunk's intermediates:
            memory of one chunk, for more time (bench_memory.py).
        fuse_without_grad: a march without an autograd graph on a voxel grid without lights runs
            as one C++ pass per ray (:func:`torchvol.ops.march_rays`, the same values;
            bench_quadrature.py's ``fused`` part); False marches in chunks of packed samples.
        fuse_min_lookups_per_voxel: the fused pass reads a channels-last copy of the fields,
            refilled per render (:func:`torchvol.core.grid.stacked_scratch`); a render of fewer
            lookups per voxel than this marches unfused, looking the fields up in place (the same
            bits; renders within :func:`torchvol.reuse_prepared_fields`, and renders without
            emission, always fuse; bench_tolerance.py's scenes).
    """

    skip_min_empty_fraction: float = 0.1
    skip_min_empty_fraction_with_gradient: float = 0.8
    skip_group_cells: int = 4
    stop_search_block_cells: int = 2
    stop_check_cells: int = 8
    small_march_samples_per_cell: float = 1.0 / 8
    sort_rays_mean_gap: float = 1.0 / 16
    sort_rays_min_grid_bytes: int = 1 << 20
    recompute_chunks_in_backward: bool = True
    fuse_without_grad: bool = True
    fuse_min_lookups_per_voxel: float = 0.03


#: The policy a march uses unless told otherwise.
DEFAULT_POLICY = PlacementPolicy()


class IntervalWalk(NamedTuple):
    """Which walk a march takes: the arguments of :func:`~torchvol.ops.occupied_intervals` after
    the rays and the step (see there), as :func:`choose_walk` picks them.

    Attributes:
        prefixes: whether every ray keeps its first intervals (``occupancy`` is true everywhere:
            a full march, or one stopped early), so that no ``interval_index`` is needed.
        occupied_fraction: the share of ``occupancy``'s cells that are occupied (1 without
            skipping; the pooled grid's, which the majorant grid keeps with it).
    """

    occupancy: Tensor
    minorant: Tensor
    grid_lo: Tensor
    inv_cell: Tensor
    margin: float
    stop_optical_depth: float
    lookup_every: int = 1
    group_occupancy: Optional[Tensor] = None
    prefixes: bool = False
    occupied_fraction: float = 1.0


class PackedIntervals(NamedTuple):
    """The kept intervals of `R` rays, packed: ray r's at ``offsets[r]:offsets[r + 1]``, in order.

    Interval k of ray r is ``[k step, min((k + 1) step, path_length[r])]`` from the ray's box
    entry ``t_near[r]``: the fixed steps of a full march, of which placement keeps some.

    Attributes:
        offsets: `(R + 1,)` int64 per-ray starts; ``offsets[-1]`` = M intervals in all.
        interval_index: `(M,)` int64 k of each kept interval, or None where every ray keeps
            its first intervals (k = 0, 1, ...: a full march, or one stopped early).
        t_near: `(R,)` box entry of each ray (distance along the ray), as given to placement
            (with its gradient, where the rays carry one).
        path_length: `(R,)` length of each ray in the box (0 for a miss), likewise.
        step: the interval length.
        ray_index: `(M,)` int64 ray of each interval where asked for, else None.
    """

    offsets: Tensor
    interval_index: Optional[Tensor]
    t_near: Tensor
    path_length: Tensor
    step: float
    ray_index: Optional[Tensor] = None

    def rays(self, r0: int, r1: int, lo: Optional[int] = None, hi: Optional[int] = None) -> "PackedIntervals":
        """The intervals of rays ``r0:r1`` (offsets rebased to 0); ``lo, hi`` = ``offsets[r0], offsets[r1]``
        where the caller has them on the host."""
        lo = int(self.offsets[r0]) if lo is None else lo
        hi = int(self.offsets[r1]) if hi is None else hi
        return PackedIntervals(
            self.offsets[r0 : r1 + 1] - lo,
            None if self.interval_index is None else self.interval_index[lo:hi],
            self.t_near[r0:r1], self.path_length[r0:r1], self.step,
            None if self.ray_index is None else self.ray_index[lo:hi] - r0,
        )


def shared_majorant(medium, majorant: Optional[MajorantGrid], skip_empty: bool,
                    stop_transmittance: float) -> Tuple[Optional[MajorantGrid], bool]:
    """(majorant, skip_empty) for several marches of ``medium`` to share (a render's shadow rays,
    the pilot marches of ``tolerance=``): ``majorant`` if given; else, where skipping or a stop
    can act on a medium with bounds, one :class:`MajorantGrid` of it instead of each march
    building its own; else None. ``skip_empty`` comes back False where a voxel grid's density is
    > 0 everywhere and nothing can stop (nothing to skip: the same marches, whose walks then need
    not test the density again)."""
    if majorant is None and (skip_empty or stop_transmittance > 0) and has_bounds_grid(medium):
        voxels = voxel_fields(medium)
        if stop_transmittance == 0 and voxels is not None and float(voxels[0].detach().min()) > 0:
            return None, False  # (choose_walk's own test, once for all the marches)
        return MajorantGrid(medium), skip_empty
    return majorant, skip_empty


def place_intervals(
    medium,
    origins: Tensor,
    directions: Tensor,
    t_near: Tensor,
    path_length: Tensor,
    step: float,
    skip_empty: bool = True,
    stop_transmittance: float = 0.0,
    majorant: Optional[MajorantGrid] = None,
    ray_index: bool = True,
    policy: PlacementPolicy = DEFAULT_POLICY,
    walk: Optional[IntervalWalk] = None,
    restores_gradients: bool = False,
) -> PackedIntervals:
    """The kept intervals of flat rays `(R, 3)` with box entry ``t_near`` `(R,)` and length
    ``path_length`` `(R,)` in the box (``ray_index`` is written only where asked for: the
    offsets tell the same; ``walk``: :func:`choose_walk`'s for the same arguments, if the
    caller has it; ``restores_gradients``: the skipped intervals' gradients will be restored,
    see :func:`choose_walk`).

    Chooses the walk: a full march when nothing can be skipped or stopped (or the
    medium has no bounds and no ``majorant`` is given, or fewer than
    ``skip_min_empty_fraction`` of the coarse cells are empty); the per-interval walk of
    :func:`~torchvol.ops.occupied_intervals` over the pooled occupancy and minorant;
    and, where every coarse cell is occupied and only early termination can act,
    a walk in blocks of about ``stop_search_block_cells`` coarse cells that finds where each
    ray stops (the minorant pooled over a block bounds each of its intervals, so the stop
    comes at or after the per-interval walk's, within the same error bound), then a full
    march up to there. Before that search (and, without a given ``majorant``, before
    building one when the density is > 0 everywhere) a voxel grid's optical depth along
    each ray is bounded from above on a grid of about ``stop_check_cells`` cells per axis:
    if none can reach the stop, no ray would stop and the full march is the same answer,
    without the search. The same grid's minimum tells, without a majorant grid, that the
    density is > 0 everywhere (nothing to skip); without a stop, the density's own minimum
    does (one pass, no bounds).

    Example:
        >>> import torchvol as tv, torchvol.march.functional as F
        >>> grid = tv.DenseGrid(torch.ones(2, 2, 2), [[0.0, 0, 0], [1, 1, 1]])
        >>> o, d = torch.tensor([[0.5, 0.5, -1.0]]), torch.tensor([[0.0, 0, 1]])
        >>> packed = F.place_intervals(grid, o, d, *F.clip_rays(o, d, grid.bounds), 0.3)
        >>> packed.offsets, packed.interval_index, packed.ray_index
        (tensor([0, 4]), None, tensor([0, 0, 0, 0]))
    """
    if walk is None:
        walk = choose_walk(medium, origins, directions, t_near, path_length, step, skip_empty, stop_transmittance,
                           majorant, policy, restores_gradients)
    ray_ids, interval_index, offsets = occupied_intervals(
        origins, directions, t_near, path_length, walk.occupancy, walk.minorant, walk.grid_lo, walk.inv_cell, step,
        walk.margin, walk.stop_optical_depth, walk.lookup_every, walk.group_occupancy, ray_index=ray_index,
        interval_index=not walk.prefixes,
    )
    # (t_near and path_length as given, gradients included: interval lengths and nodes move with them)
    return PackedIntervals(offsets, None if walk.prefixes else interval_index, t_near, path_length, step,
                           ray_ids if ray_index else None)


def choose_walk(medium, origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, step: float,
                skip_empty: bool = True, stop_transmittance: float = 0.0, majorant: Optional[MajorantGrid] = None,
                policy: PlacementPolicy = DEFAULT_POLICY, restores_gradients: bool = False) -> IntervalWalk:
    """The walk :func:`place_intervals` takes for these rays (see there for the choice), as the
    arguments of :func:`~torchvol.ops.occupied_intervals` (which the fused march,
    :func:`~torchvol.ops.march_rays`, takes too). Where the march will restore the skipped
    intervals' gradients (``restores_gradients``), skipping needs
    ``policy.skip_min_empty_fraction_with_gradient`` of the coarse cells empty instead of
    ``policy.skip_min_empty_fraction``."""
    stop_optical_depth = -math.log(stop_transmittance) if stop_transmittance > 0 else math.inf
    bounds = medium.bounds.detach()
    origins, directions, t_near, path_length = (x.detach() for x in (origins, directions, t_near, path_length))

    def full_march() -> IntervalWalk:
        occupancy = torch.ones(1, 1, 1, dtype=torch.bool, device=bounds.device)
        return IntervalWalk(occupancy, bounds.new_zeros(1, 1, 1), bounds[0], 1.0 / (bounds[1] - bounds[0]), 0.0,
                            math.inf, prefixes=True)

    def stop_reachable(bound: Tensor, cell: Tensor) -> bool:
        """Whether some ray's optical depth may reach the stop, with ``bound`` a majorant per cell."""
        # (The threshold lowered by a margin for the walk's rounding.)
        threshold = stop_optical_depth / (1.0 + 1e-4)
        if not use_cpp(origins, dtypes=None):
            # The torch twin's lockstep walk costs more than the search it could save: only
            # the global maximum is checked (either way the answer is the same; this picks the path).
            return path_length.numel() > 0 and float(path_length.max()) * float(bound.max()) >= threshold
        reaches = optical_depth_reaches(origins, directions, t_near, path_length, bound, bounds[0], cell, threshold)
        return bool(reaches.any())

    if majorant is None and not has_bounds_grid(medium):
        return full_march()
    if not skip_empty and stop_optical_depth == math.inf:
        return full_march()
    checked = False  # whether stop_reachable has answered True
    coarse = None  # (majorant per block, block size): the grid stop_reachable walks
    if majorant is None:
        voxels = voxel_fields(medium)
        if voxels is not None:  # cheap bounds first: a pass over the density
            density = voxels[0].detach()
            if float(path_length.sum()) < step * policy.small_march_samples_per_cell * density.numel():
                return full_march()  # too few samples for any grid to pay
            if stop_optical_depth == math.inf:  # skipping alone (skip_empty: see above)
                if float(density.min()) > 0:
                    return full_march()  # density > 0 everywhere: nothing to skip
            else:
                # Before building a majorant grid, bounds on a much coarser one: if nothing can
                # be skipped (density > 0 everywhere, or skipping off) and no ray can stop, the
                # full march is the answer.
                block = max(1, -(-max(density.shape) // policy.stop_check_cells))
                bound, floor = footprint_bounds(density, block)
                coarse = (bound, voxel_cell(medium) * block)
                if not skip_empty or float(floor.min()) > 0:
                    if not stop_reachable(*coarse):
                        return full_march()
                    checked = True
        majorant, given = MajorantGrid(medium), False
    else:
        majorant.ensure_current(medium)
        given = True
    # Widen intervals by a small fraction of a coarse cell against rounding in the cell lookup.
    margin = 1e-3 * float(majorant.cell.min())
    # A given grid not yet pooled for this step: a small march (the pilot of tolerance=, a few
    # shadow rays) costs less in full than the pooling for skipping (small_march_samples_per_cell).
    # Only where skipping is exact, so that the values do not depend on the march's size.
    if given and skip_empty and not majorant.all_occupied and majorant.skips_exactly \
            and not majorant.is_pooled("occupancy", step, margin) \
            and float(path_length.sum()) < step * policy.small_march_samples_per_cell * majorant.cell_size ** 3 \
            * majorant.occupancy.numel():
        return full_march()  # (the test above, against the voxels its coarse cells cover; inline: a helper's
        # frame would cost torch.compile one more graph, docs/compile.md)
    grid_lo, inv_cell = majorant.lo, 1.0 / majorant.cell
    occupancy = None
    if skip_empty and not majorant.all_occupied:
        occupancy = majorant.pooled("occupancy", step, margin)
        # (With a threshold > 0 skipping changes values, so it is not switched off.)
        least_empty = policy.skip_min_empty_fraction_with_gradient if restores_gradients \
            else policy.skip_min_empty_fraction
        if majorant.threshold == 0 and majorant.pooled_occupied_fraction(step, margin) > 1.0 - least_empty:
            occupancy = None  # too little to skip: the walk would cost more than it saves
    if occupancy is None:  # nothing (worth) skipping
        if stop_optical_depth == math.inf:
            return full_march()
        if not checked and not stop_reachable(*(coarse or majorant.coarse_majorant(policy.stop_check_cells))):
            return full_march()
        per_block = max(1, int(policy.stop_search_block_cells * float(majorant.cell.min()) // step))
        block = per_block * step
        everywhere = torch.ones_like(majorant.occupancy)
        return IntervalWalk(everywhere, majorant.pooled("minorant", block, margin), grid_lo, inv_cell, margin,
                            stop_optical_depth, lookup_every=per_block, prefixes=True)
    # Without a stop the minorant is not read: the unpooled one has the right shape.
    minorant = majorant.pooled("minorant", step, margin) if stop_optical_depth < math.inf else majorant.minorant
    per_group = max(1, int(policy.skip_group_cells * float(majorant.cell.min()) // step))
    groups = majorant.pooled_groups(step, margin, per_group) if per_group > 1 else None
    return IntervalWalk(occupancy, minorant, grid_lo, inv_cell, margin, stop_optical_depth, lookup_every=per_group,
                        group_occupancy=groups, occupied_fraction=majorant.pooled_occupied_fraction(step, margin))
