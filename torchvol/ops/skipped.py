"""The skipped intervals' gradient volume (``cpp_ext/skipped.cpp``): ``skipped_splat``, the
nodes of the intervals that empty-space skipping dropped, given their derivative coefficients
and scattered to the grid in one pass, nothing per node kept in memory.

Its twin, :func:`skipped_splat_torch`, materialises the nodes (:func:`skipped_nodes`), their
values (:func:`skipped_values`) and splats them (:func:`splat`, the adjoint of the trilinear
lookup); :mod:`torchvol.skipped` uses those pieces itself where it needs more per node than
the op computes (the in-scattering or colour at the skipped nodes), in chunks.
"""
from typing import List, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from .._ext import has_extension
from ..rules import as_rule
from ._dispatch import FLOATS, use_cpp
from .trilinear import trilinear_torch

__all__ = ["SkippedNodes", "skipped_nodes", "skipped_values", "splat", "skipped_splat", "skipped_splat_torch"]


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
    placed as :func:`~torchvol.quadrature.interval_nodes` places a march's intervals (``step``,
    the ``rule``'s node fractions)."""
    from ..quadrature import interval_geometry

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
    """The gradient volume of skipped intervals (:mod:`torchvol.skipped`), without gradient.

    Args:
        origins, directions: `(R, 3)` rays; t_near, path_length: `(R,)` box entry and length.
        start, size, slot_ray: `(S,)` int64 slots: slot s holds intervals ``start[s] ..
            start[s] + size[s] - 1`` of ray ``slot_ray[s]`` (interval k: ``[k step, min((k + 1) step,
            L)]`` from the entry, nodes at the ``rule``'s fractions).
        along, slope: `(S,)` the density derivative per unit length at an interval of midpoint
            distance m is ``along + slope m`` (slope None: 0).
        transmittance: `(S,)` and grad_emitted: `(R, C)`, or both None: the emission derivative
            per unit length is ``grad_emitted[ray] transmittance``.
        step, rule: the march's (a :class:`~torchvol.rules.QuadratureRule` or its name).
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
