"""The skipped intervals' gradient volume (``cpp_ext/skipped.cpp``): ``skipped_splat``, the
nodes of the intervals that empty-space skipping dropped, given their derivative coefficients
and scattered to the grid in one pass, nothing per node kept in memory; and
``skipped_coefficients``, those stretches ("slots") and coefficients from a chunk's kept
intervals, one pass per ray.

Its twin, :func:`skipped_splat_torch`, materialises the nodes (:func:`skipped_nodes`), their
values (:func:`skipped_values`) and splats them (:func:`splat`, the adjoint of the trilinear
lookup); :mod:`torchvol.march.skipped` uses those pieces itself where it needs more per node than
the op computes (the in-scattering or colour at the skipped nodes), in chunks.
"""
import math
from typing import List, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from ._ext import has_extension
from .rules import as_rule
from .composite import interval_emission
from .segmented import interval_geometry, segment_ids, segmented_cumsum, segmented_sum
from ._dispatch import FLOATS, use_cpp
from .trilinear import trilinear_torch

__all__ = ["SkippedNodes", "skipped_nodes", "skipped_values", "splat", "skipped_splat", "skipped_splat_torch",
           "SkippedSlots", "skipped_coefficients", "skipped_coefficients_torch"]


def splat(values: Tensor, points: Tensor, like: Tensor, origin: Tensor, scale: Tensor) -> Tensor:
    """The adjoint of the trilinear lookup with respect to the volume: ``Σ_p values[p] w_p``.

    Args:
        values: `(P, C)` per-point values (a gradient with respect to the lookup's output).
        points: `(P, 3)` lookup positions (see :func:`torchvol.ops.trilinear_torch`).
        like: a `(D, H, W, C)` volume of the shape (and layout) of the result; not read.
        origin, scale: `(3,)` the index map of the lookup.

    Returns:
        `(D, H, W, C)`: what ``trilinear(volume, points, ...)``'s backward gives the volume.
    """
    if use_cpp(points, dtypes=None) and like.dtype in FLOATS:
        return torch.ops.torchvol.trilinear_backward(
            values.to(like.dtype).contiguous(), like, points.to(like.dtype).contiguous(), origin, scale, True, False
        )[0]
    with torch.enable_grad():
        volume = torch.zeros(like.shape, dtype=like.dtype, device=like.device, requires_grad=True)
        looked_up = trilinear_torch(volume, points.to(like.dtype), origin, scale)
        return torch.autograd.grad(looked_up, volume, values.to(like.dtype))[0]


class SkippedNodes(NamedTuple):
    """The intervals of some slots (stretches of skipped intervals), enumerated: `N` intervals
    of `K` nodes, slot by slot, each stretch in order.

    Attributes:
        slot: `(N,)` int64 slot of each interval; ray: `(N,)` int64 its ray.
        length: `(N,)` δ; midpoint: `(N,)` distance of its midpoint from the ray origin.
        points: `(N, K, 3)` its nodes.
    """

    slot: Tensor
    ray: Tensor
    length: Tensor
    midpoint: Tensor
    points: Tensor


def skipped_nodes(origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, start: Tensor,
                  size: Tensor, slot_ray: Tensor, step: float, rule) -> SkippedNodes:
    """The intervals of slots `(S,)`: slot s holds intervals ``start[s] .. start[s] + size[s] - 1``
    of ray ``slot_ray[s]`` (rays `(R, 3)`, box entry ``t_near`` and length ``path_length`` `(R,)`),
    placed as :func:`~torchvol.ops.segmented.interval_nodes` places a march's intervals (``step``,
    the ``rule``'s node fractions)."""
    n = int(size.sum())
    slot = torch.repeat_interleave(torch.arange(size.shape[0], device=size.device), size, output_size=n)
    running = torch.cumsum(size, 0) - size  # first row of each slot
    k = torch.arange(n, device=size.device) - (running - start).index_select(0, slot)
    ray = slot_ray.index_select(0, slot)
    intervals = interval_geometry(k, path_length.index_select(0, ray), step, rule)
    entry = t_near.index_select(0, ray)
    midpoint = (entry + intervals.start) + 0.5 * intervals.length
    d = directions.index_select(0, ray)
    base = origins.index_select(0, ray) + entry[:, None] * d
    points = base[:, None, :] + intervals.nodes[..., None] * d[:, None, :]
    return SkippedNodes(slot, ray, intervals.length, midpoint, points)


def skipped_values(nodes: SkippedNodes, along: Tensor, slope: Optional[Tensor], transmittance: Optional[Tensor],
                   grad_emitted: Optional[Tensor], weights: Sequence[float], density: bool) -> List[Tensor]:
    """The values :func:`skipped_splat` scatters at ``nodes``: the density column `(N, K)`
    ``w_j (along + slope m) δ`` where ``density``, then the emission columns `(N, K, C)`
    ``w_j grad_emitted[ray] (transmittance δ)`` where ``grad_emitted`` `(R, C)` is given (slot
    arrays `(S,)`; see there)."""
    w = nodes.length.new_tensor(list(weights))
    columns = []
    if density:
        coefficient = along.index_select(0, nodes.slot)
        if slope is not None:
            coefficient = torch.addcmul(coefficient, slope.index_select(0, nodes.slot), nodes.midpoint)
        columns.append((coefficient * nodes.length)[:, None] * w)
    if grad_emitted is not None:
        light = transmittance.index_select(0, nodes.slot) * nodes.length
        per_interval = grad_emitted.index_select(0, nodes.ray) * light[:, None]
        columns.append(per_interval[:, None, :] * w[None, :, None])
    return columns


def skipped_splat_torch(origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, start: Tensor,
                        size: Tensor, slot_ray: Tensor, along: Tensor, slope: Optional[Tensor],
                        transmittance: Optional[Tensor], grad_emitted: Optional[Tensor], step: float, rule,
                        volume_shape: Sequence[int], volume_origin: Tensor, volume_scale: Tensor,
                        density: bool = True) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.skipped_splat`` (see :func:`skipped_splat`)."""
    rule = as_rule(rule)
    nodes = skipped_nodes(origins, directions, t_near, path_length, start, size, slot_ray, step, rule)
    columns = skipped_values(nodes, along, slope, transmittance, grad_emitted, rule.weights, density)
    if not columns:
        raise ValueError("skipped_splat: nothing to scatter (density=False and no grad_emitted)")
    k = nodes.points.shape[1]
    values = torch.cat([c.reshape(c.shape[0] * k, -1) for c in columns], dim=1)  # (N K, density + C)
    like = values.new_empty((*volume_shape, values.shape[1]))
    return splat(values, nodes.points.reshape(-1, 3), like, volume_origin, volume_scale)


if has_extension():

    @torch.library.register_fake("torchvol::skipped_splat")
    def _skipped_splat_fake(origins, directions, t_near, path_length, start, size, slot_ray, along, slope,
                            transmittance, grad_emitted, step, fractions, weights, volume_shape, volume_origin,
                            volume_scale, density):
        channels = (1 if density else 0) + (grad_emitted.shape[1] if grad_emitted is not None else 0)
        return origins.new_empty((*volume_shape, channels))


def skipped_splat(origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor, start: Tensor,
                  size: Tensor, slot_ray: Tensor, along: Tensor, slope: Optional[Tensor],
                  transmittance: Optional[Tensor], grad_emitted: Optional[Tensor], step: float, rule,
                  volume_shape: Sequence[int], volume_origin: Tensor, volume_scale: Tensor,
                  density: bool = True) -> Tensor:
    """The gradient volume of skipped intervals (:mod:`torchvol.march.skipped`), without gradient.

    Args:
        origins, directions: `(R, 3)` rays; t_near, path_length: `(R,)` box entry and length.
        start, size, slot_ray: `(S,)` int64 slots: slot s holds intervals ``start[s] ..
            start[s] + size[s] - 1`` of ray ``slot_ray[s]`` (interval k: ``[k step, min((k + 1) step,
            L)]`` from the entry, nodes at the ``rule``'s fractions).
        along, slope: `(S,)` the density derivative per unit length at an interval of midpoint
            distance m is ``along + slope m`` (slope None: 0).
        transmittance: `(S,)` and grad_emitted: `(R, C)`, or both None: the emission derivative
            per unit length is ``grad_emitted[ray] transmittance``.
        step, rule: the march's (a :class:`~torchvol.ops.rules.QuadratureRule` or its name).
        volume_shape: `(D, H, W)`; volume_origin, volume_scale: `(3,)` the lookup's index map.
        density: whether the density column is computed.

    Returns:
        `(D, H, W, density + C)` channels-last: ``Σ`` over nodes of the node's values (times the
        rule's weight) times its trilinear weights, density first.
    """
    rule = as_rule(rule)
    if not density and grad_emitted is None:
        raise ValueError("skipped_splat: nothing to scatter (density=False and no grad_emitted)")
    floats = [origins, directions, t_near, path_length, along, volume_origin, volume_scale]
    optional = [t for t in (slope, transmittance, grad_emitted) if t is not None]
    if use_cpp(*floats, *optional) and len({t.dtype for t in floats + optional}) == 1:
        return torch.ops.torchvol.skipped_splat(
            origins, directions, t_near, path_length, start, size, slot_ray, along, slope, transmittance,
            grad_emitted, float(step), list(rule.nodes), list(rule.weights), [int(n) for n in volume_shape],
            volume_origin, volume_scale, bool(density))
    return skipped_splat_torch(origins, directions, t_near, path_length, start, size, slot_ray, along, slope,
                               transmittance, grad_emitted, step, rule, volume_shape, volume_origin, volume_scale,
                               density)


class SkippedSlots(NamedTuple):
    """The stretches of skipped intervals of a chunk and their coefficients, as
    :func:`skipped_splat` takes them: `S` = M + R slots (ray r's at ``offsets[r] + r ...
    offsets[r + 1] + r``).

    Attributes:
        start, size, ray: `(S,)` int64: slot s holds intervals ``start[s] .. start[s] + size[s] - 1``
            of ray ``ray[s]`` (size 0 where kept intervals touch).
        along: `(S,)`; slope, transmittance: `(S,)`, or None for the optical depth alone.
    """

    start: Tensor
    size: Tensor
    ray: Tensor
    along: Tensor
    slope: Optional[Tensor]
    transmittance: Optional[Tensor]


def skipped_coefficients_torch(density: Tensor, length: Tensor, midpoint: Optional[Tensor], source: Optional[Tensor],
                               optical_depth: Tensor, interval_index: Tensor, offsets: Tensor, path_length: Tensor,
                               grad_tau: Tensor, grad_depth: Optional[Tensor], grad_emitted: Optional[Tensor],
                               step: float, stop_optical_depth: float = math.inf, color: bool = False,
                               optical_depth_only: bool = False) -> SkippedSlots:
    """Pure-torch twin of ``torch.ops.torchvol.skipped_coefficients`` (see :func:`skipped_coefficients`)."""
    n_rays, n_kept = offsets.shape[0] - 1, density.shape[0]
    device = offsets.device
    # Per slot: the optical depth before it, and (below) what the kept intervals behind it emit.
    tau = density * length
    before = segmented_cumsum(tau, offsets)
    kept_ray = segment_ids(offsets, n_kept)
    position = torch.arange(n_kept, device=device)
    ray_range = torch.arange(n_rays, device=device)
    kept_slot, end_slot = position + kept_ray, offsets[1:] + ray_range
    tau_ext = tau.new_empty(n_kept + n_rays)
    tau_ext[kept_slot], tau_ext[end_slot] = before, segmented_sum(tau, offsets)
    # The stretches: before each kept interval, and after the last one to the path's end, unless
    # the ray may have stopped (what follows lies behind the stop: dropped, not empty).
    counts = offsets[1:] - offsets[:-1]
    first_of_ray = position == offsets[:-1][kept_ray]
    previous = torch.where(first_of_ray, -1, interval_index[(position - 1).clamp_min(0)])
    last = torch.where(counts > 0, interval_index[(offsets[1:] - 1).clamp(0, max(n_kept - 1, 0))], -1) \
        if n_kept else torch.full_like(counts, -1)
    n_full = torch.maximum(torch.ceil(path_length / step).to(torch.int64).clamp_min(0), last + 1)
    if math.isfinite(stop_optical_depth):
        n_full = torch.where(optical_depth >= stop_optical_depth, last + 1, n_full)
    start = torch.empty(n_kept + n_rays, dtype=torch.int64, device=device)
    size, ray = torch.empty_like(start), torch.empty_like(start)
    start[kept_slot], size[kept_slot], ray[kept_slot] = previous + 1, interval_index - previous - 1, kept_ray
    start[end_slot], size[end_slot], ray[end_slot] = last + 1, n_full - last - 1, ray_range
    along = grad_tau.to(tau.dtype)[ray]
    if optical_depth_only:
        return SkippedSlots(start, size, ray, along, None, None)
    transmittance_before = torch.exp(-before)
    weights = transmittance_before * -torch.expm1(-tau)

    def behind(values: Tensor) -> Tensor:  # Σ_{i >= j} within the ray, extended with 0
        inclusive = segmented_cumsum(values, offsets, reverse=True) + values
        out = values.new_zeros(n_kept + n_rays)
        out[kept_slot] = inclusive
        return out

    transmittance = torch.exp(-tau_ext)
    g_depth = grad_depth.to(tau.dtype)[ray]
    along = along - g_depth * behind(weights * midpoint)
    if source is not None and grad_emitted is not None:
        per_interval = interval_emission(transmittance_before, weights, tau, length, source,
                                         "color" if color else "source")
        emitted = torch.stack([behind(c) for c in per_interval.unbind(1)], dim=1)
        along = along - (grad_emitted.to(tau.dtype)[ray] * emitted).sum(-1)
    return SkippedSlots(start, size, ray, along, g_depth * transmittance, transmittance)


if has_extension():

    @torch.library.register_fake("torchvol::skipped_coefficients")
    def _skipped_coefficients_fake(density, length, midpoint, source, optical_depth, interval_index, offsets,
                                   path_length, grad_tau, grad_depth, grad_emitted, step, stop_optical_depth, color,
                                   optical_depth_only):
        n_slots = density.shape[0] + offsets.shape[0] - 1
        slots = offsets.new_empty(n_slots)
        per_slot = density.new_empty(0 if optical_depth_only else n_slots)
        return slots, slots.clone(), slots.clone(), density.new_empty(n_slots), per_slot, per_slot.clone()


def skipped_coefficients(density: Tensor, length: Tensor, midpoint: Optional[Tensor], source: Optional[Tensor],
                         optical_depth: Tensor, interval_index: Tensor, offsets: Tensor, path_length: Tensor,
                         grad_tau: Tensor, grad_depth: Optional[Tensor], grad_emitted: Optional[Tensor], step: float,
                         stop_optical_depth: float = math.inf, color: bool = False,
                         optical_depth_only: bool = False) -> SkippedSlots:
    """The slots of a chunk's skipped intervals and their coefficients (:mod:`torchvol.march.skipped`,
    eq. G1–G4 of docs/physics.md), without gradient.

    Args:
        density, length: `(M,)` the kept intervals' σ̄ and δ, packed by ``offsets`` `(R + 1,)`.
        midpoint: `(M,)` their midpoint distances; source: `(M, C)` their L̄ (or colour c̄), or None.
        optical_depth: `(R,)` each ray's optical depth (whether it may have stopped).
        interval_index: `(M,)` int64 k of each kept interval, increasing within a ray.
        path_length: `(R,)` each ray's length in the box (its last interval, ``ceil(L / step) - 1``).
        grad_tau, grad_depth: `(R,)`; grad_emitted: `(R, C)` or None: the incoming gradients.
        step: the march's step.
        stop_optical_depth: ``-log(stop_transmittance)`` (inf: no early termination): a ray at or
            past it has no trailing stretch.
        color: the emission mode is ``"color"`` (else ``"source"``).
        optical_depth_only: the march computed the optical depth alone (midpoint, source,
            grad_depth and grad_emitted are not read; no slope nor transmittance).

    Returns:
        :class:`SkippedSlots`: with T the transmittance before a stretch and D, B the depth sum and
        emitted radiance of the kept intervals behind it, ``along = g_τ − g_D D − Σ_c g_E,c B_c``,
        ``slope = g_D T``, ``transmittance = T``. The C++ op sums in double per ray and rounds
        once; its twin rounds the scans to the inputs' dtype (the same to rounding).
    """
    if not optical_depth_only and (midpoint is None or grad_depth is None):
        raise ValueError("skipped_coefficients: midpoint and grad_depth are needed unless optical_depth_only")
    floats = [t for t in (density, length, midpoint, source, optical_depth, path_length, grad_tau, grad_depth,
                          grad_emitted) if t is not None]
    if use_cpp(*floats) and len({t.dtype for t in floats}) == 1 and density.dtype in FLOATS:
        slots = torch.ops.torchvol.skipped_coefficients(
            density, length, midpoint, source, optical_depth, interval_index, offsets, path_length, grad_tau,
            grad_depth, grad_emitted, float(step), float(stop_optical_depth), bool(color), bool(optical_depth_only))
        start, size, ray, along, slope, transmittance = slots
        if optical_depth_only:
            slope = transmittance = None
        return SkippedSlots(start, size, ray, along, slope, transmittance)
    return skipped_coefficients_torch(density, length, midpoint, source, optical_depth, interval_index, offsets,
                                      path_length, grad_tau, grad_depth, grad_emitted, step, stop_optical_depth,
                                      color, optical_depth_only)
