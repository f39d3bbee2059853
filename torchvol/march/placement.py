"""Where a march looks: the kept intervals of each ray, and the policy that picks the walk.

Intervals are the fixed steps of a full march from each ray's box entry; skipping
only drops intervals in coarse cells where the field is exactly 0 (the medium's
:meth:`~torchvol.Medium.bounds_grid`), so the answer is that of marching every step.
Early termination drops what lies behind a point where a lower bound of the
transmittance is below ``stop_transmittance``. The thresholds that choose between the walks
are fields of :class:`~torchvol.PlacementPolicy`; none changes a value beyond early
termination's bound.
"""
import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from ..core.medium import has_bounds_grid, voxel_cell, voxel_fields
from ..core.policy import DEFAULT_POLICY, PlacementPolicy
from ..ops import footprint_bounds, occupied_intervals, optical_depth_reaches
from ..ops._dispatch import use_cpp
from .tracking import MajorantGrid

__all__ = ["PackedIntervals", "IntervalWalk", "place_intervals", "choose_walk"]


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
    and, where every coarse cell is occupied and only early termination can act, the same
    walk over the minorant alone, which keeps each ray's intervals up to its stop. Before that
    search (and, without a given ``majorant``, before building one when the density is > 0
    everywhere) a voxel grid's optical depth along each ray is bounded from above on a grid of
    about ``stop_check_cells`` cells per axis: if none can reach the stop, no ray would stop and
    the full march is the same answer, without the search. Without a given ``majorant``, a march
    of fewer samples than ``small_march_samples_per_cell`` of a voxel grid's cells marches every
    step (no grid could pay for itself), and so does one without a stop whose density is > 0
    everywhere (its minimum: one pass; nothing to skip).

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
    """The walk :func:`place_intervals` takes for flat rays `(R, 3)` with box entry ``t_near`` and
    length ``path_length`` `(R,)` in the box (see there for the choice), as the arguments of
    :func:`~torchvol.ops.occupied_intervals` (which the fused march, :func:`~torchvol.ops.march_rays`,
    takes too). Where the march will
    restore the skipped intervals' gradients (``restores_gradients``), skipping needs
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
        threshold = stop_optical_depth / (1.0 + 1e-4)  # (lowered by a margin for the walk's rounding)
        if not use_cpp(origins, dtypes=None):
            # The torch twin's lockstep walk costs more than the search it could save: only the
            # global maximum is checked (either way the answer is the same; this picks the path).
            return path_length.numel() > 0 and float(path_length.max()) * float(bound.max()) >= threshold
        return bool(optical_depth_reaches(origins, directions, t_near, path_length, bound, bounds[0], cell,
                                          threshold).any())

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
            if stop_optical_depth == math.inf:  # skipping alone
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
        majorant = MajorantGrid(medium)
    else:
        majorant.ensure_current(medium)
    # Widen intervals by a small fraction of a coarse cell against rounding in the cell lookup.
    margin = 1e-3 * float(majorant.cell.min())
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
        everywhere = torch.ones_like(majorant.occupancy)  # (only the stop acts)
        return IntervalWalk(everywhere, majorant.pooled("minorant", step, margin), grid_lo, inv_cell, margin,
                            stop_optical_depth, prefixes=True)
    # Without a stop the minorant is not read: the unpooled one has the right shape.
    minorant = majorant.pooled("minorant", step, margin) if stop_optical_depth < math.inf else majorant.minorant
    per_group = max(1, int(policy.skip_group_cells * float(majorant.cell.min()) // step))
    groups = majorant.pooled_groups(step, margin, per_group) if per_group > 1 else None
    return IntervalWalk(occupancy, minorant, grid_lo, inv_cell, margin, stop_optical_depth, lookup_every=per_group,
                        group_occupancy=groups, occupied_fraction=majorant.pooled_occupied_fraction(step, margin))
