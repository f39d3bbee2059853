"""``torchvol.march.functional``: the steps of a march, as functions on packed tensors.

``render`` is these steps (docs/design.md §3)::

    t_near, length = clip_rays(origins, directions, medium.bounds)          # (R,), (R,)
    packed = place_intervals(medium, origins, directions, t_near, length, step)
    lengths, nodes, midpoints = interval_nodes(packed, "midpoint")          # (M,), (M, K), (M,)
    points = interval_points(origins, directions, packed, nodes)            # (M K, 3)
    fields = medium.sample(points, directions[ray of each point])           # look up
    emitted, optical_depth, depth = composite_rays(                          # integrate
        interval_means(fields.density.reshape(nodes.shape), "midpoint"), lengths, midpoints,
        packed.offsets, interval_means(fields.emission.reshape(*nodes.shape, -1), "midpoint"))
    radiance = emitted + exp(-optical_depth)[:, None] * background          # background

and a user can call them to build another renderer: a different lookup, extra
per-interval outputs from :func:`composite` (weights, transmittance before each
interval), sums of anything per ray with :func:`accumulate`.

Layout (the nerfacc pattern): the kept intervals of all rays in one flat array,
ray r's at ``offsets[r]:offsets[r + 1]`` in order along the ray
(:class:`PackedIntervals`); per-ray scans and sums are segmented, never across rays.
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

from ..ops import ray_box_intersect, ray_box_intersect_torch, ray_points, segment_ids, segmented_sum
from .placement import PackedIntervals, PlacementPolicy, place_intervals
from .quadrature import Composite, composite, composite_rays, interval_means
from .quadrature import interval_nodes as _interval_nodes

__all__ = [
    "PackedIntervals",
    "PlacementPolicy",
    "clip_rays",
    "place_intervals",
    "interval_nodes",
    "interval_points",
    "interval_means",
    "composite",
    "composite_rays",
    "Composite",
    "accumulate",
    "segment_ids",
]


def clip_rays(
    origins: Tensor,
    directions: Tensor,
    bounds: Tensor,
    t_max: Optional[Tensor] = None,
    clipped: Optional[Tuple[Tensor, Tensor]] = None,
) -> Tuple[Tensor, Tensor]:
    """Where rays `(R, 3)` enter the box `(2, 3)` and how long they stay in it.

    Differentiable in the origins and directions (moving a ray moves where it enters and
    leaves the box), and not otherwise.

    Args:
        t_max: `(R,)` rays end there if sooner than the box exit (shadow rays to a point light).
        clipped: ``ray_box_intersect(origins, directions, bounds)`` if the caller has it.

    Returns:
        (t_near `(R,)`, path_length `(R,)` >= 0; 0 for rays that miss the box).

    Example:
        >>> import torchvol.march.functional as F
        >>> F.clip_rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]), torch.tensor([[-1.0] * 3, [1.0] * 3]))
        (tensor([2.]), tensor([2.]))
    """
    t_near, t_far = ray_box_intersect(origins, directions, bounds) if clipped is None else clipped
    if torch.is_grad_enabled() and (origins.requires_grad or directions.requires_grad):
        # The op's values, the differentiable twin's gradients (its slab test divides by 1 on parallel axes).
        near, far = ray_box_intersect_torch(origins, directions, bounds.detach())
        t_near, t_far = t_near + (near - near.detach()), t_far + (far - far.detach())
    if t_max is not None:
        t_far = torch.minimum(t_far, t_max.detach())
    return t_near, (t_far - t_near).clamp_min(0.0)


def interval_nodes(
    packed: PackedIntervals, quadrature: str = "midpoint", midpoints: bool = True,
    segment_ids: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    """Lengths, quadrature nodes and midpoint distances of packed intervals.

    Args:
        packed: from :func:`place_intervals`.
        quadrature: the rule (one of ``torchvol.QUADRATURES``).
        midpoints: also return each interval's midpoint distance from the ray origin (for the depth).
        segment_ids: optional `(M,)` ray of each interval, to gather with (no host sync on GPUs).

    Returns:
        (length `(M,)`, nodes `(M, K)` distances from the box entry, K per rule; midpoint `(M,)`
        or None).
    """
    return _interval_nodes(packed.interval_index, packed.offsets, packed.path_length,
                           packed.t_near if midpoints else None, packed.step, quadrature, segment_ids)


def interval_points(
    origins: Tensor, directions: Tensor, packed: PackedIntervals, nodes: Tensor, segment_ids: Optional[Tensor] = None
) -> Tensor:
    """`(M K, 3)` world positions of the nodes `(M, K)` (distances from each ray's box entry)
    of packed intervals on rays `(R, 3)`: entry + node · direction (docs/design.md §5: relative
    to the entry, so float32 keeps short steps far from the origin)."""
    base = origins + packed.t_near[:, None] * directions
    return ray_points(base, directions, packed.offsets, nodes, segment_ids).reshape(-1, 3)


def accumulate(values: Tensor, offsets: Tensor) -> Tensor:
    """Per-ray sums `(R, ...)` of packed per-interval values `(M, ...)` (``offsets`` `(R + 1,)`),
    accumulated in float64 where the device has it; differentiable."""
    return segmented_sum(values, offsets)
