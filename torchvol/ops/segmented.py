"""Per-ray operations on packed samples (``cpp_ext/segmented.cpp``).

Packed layout: the samples (or intervals) of all rays in one flat array, ray r's at
``offsets[r]:offsets[r + 1]``. Here: the scans, sums and broadcasts along rays
(``segmented_cumsum``, ``segmented_sum``, ``segment_broadcast``; differentiable, each the
other's backward where they are transposes), sample positions (``ray_points``, with its own
backward op) and the geometry of packed intervals (``interval_nodes``, not differentiable
in the C++ op: the twin runs where rays carry gradients; ``interval_geometry``, its torch maths).
"""
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ._ext import has_extension
from .rules import QuadratureRule, as_rule
from ._dispatch import use_cpp


def accumulation_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """Accumulator of scans and sums over samples: float64 (for float32 inputs too), where the device has it."""
    return dtype if device.type == "mps" else torch.float64


def segment_ids(offsets: Tensor, total: Optional[int] = None) -> Tensor:
    """`(M,)` int64: the segment of each row of a packed array with ``offsets`` `(R + 1,)`
    (M = ``offsets[-1]``; pass it as ``total`` if known, which saves a host read on GPUs)."""
    counts = offsets[1:] - offsets[:-1]
    return torch.repeat_interleave(torch.arange(counts.shape[0], device=offsets.device), counts, output_size=total)


# ``segment_ids`` under another name, for the functions whose argument of that name shadows it.
_segment_ids_of = segment_ids


# --------------------------------------------------------------------------
# Segmented scans and sums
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


if has_extension():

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


def segmented_cumsum(values: Tensor, offsets: Tensor, reverse: bool = False) -> Tensor:
    """Exclusive per-segment cumulative sum (differentiable): the C++ op on CPU, its twin elsewhere."""
    if use_cpp(values, dtypes=None):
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


if has_extension():

    @torch.library.register_fake("torchvol::segmented_sum")
    def _segmented_sum_fake(values, offsets):
        return values.new_empty((offsets.shape[0] - 1, *values.shape[1:]))

    def _segmented_sum_setup(ctx, inputs, output):
        ctx.save_for_backward(inputs[1])
        ctx.n_values = inputs[0].shape[0]

    def _segmented_sum_backward(ctx, grad):
        # Every value of a segment receives that segment's gradient.
        (offsets,) = ctx.saved_tensors
        # (The values' count, known here, spares torch.compile a dynamic output size.)
        return torch.ops.torchvol.segment_broadcast(grad.contiguous(), offsets, ctx.n_values), None

    torch.library.register_autograd("torchvol::segmented_sum", _segmented_sum_backward, setup_context=_segmented_sum_setup)


def segmented_sum(values: Tensor, offsets: Tensor) -> Tensor:
    """Per-segment sums of packed values (differentiable): the C++ op on CPU, its twin elsewhere."""
    if use_cpp(values, dtypes=None):
        return torch.ops.torchvol.segmented_sum(values, offsets)
    return segmented_sum_torch(values, offsets)


# --------------------------------------------------------------------------
# Per-ray values gathered to the packed samples
# --------------------------------------------------------------------------


def segment_broadcast_torch(values: Tensor, offsets: Tensor, segment_ids: Optional[Tensor] = None) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.segment_broadcast``: segment r's value repeated
    over ``[offsets[r], offsets[r + 1])``, `(R, ...)` -> `(M, ...)` (differentiable). With
    ``segment_ids`` `(M,)` (the segment of each output row) it gathers with them instead
    (``index_select``: no host read of the output size on GPUs)."""
    if segment_ids is not None:
        return values.index_select(0, segment_ids)
    counts = offsets[1:] - offsets[:-1]
    return torch.repeat_interleave(values, counts, dim=0, output_size=int(offsets[-1]))


if has_extension():

    @torch.library.register_fake("torchvol::segment_broadcast")
    def _segment_broadcast_fake(values, offsets, total=None):
        n = total if total is not None else torch.library.get_ctx().new_dynamic_size()
        return values.new_empty((n, *values.shape[1:]))

    def _segment_broadcast_setup(ctx, inputs, output):
        ctx.save_for_backward(inputs[1])

    def _segment_broadcast_backward(ctx, grad):
        (offsets,) = ctx.saved_tensors
        return torch.ops.torchvol.segmented_sum(grad.contiguous(), offsets), None, None

    torch.library.register_autograd(
        "torchvol::segment_broadcast", _segment_broadcast_backward, setup_context=_segment_broadcast_setup
    )


def segment_broadcast(values: Tensor, offsets: Tensor, segment_ids: Optional[Tensor] = None) -> Tensor:
    """Per-segment values `(R,)` or `(R, C)` repeated over their segments -> `(M,)` / `(M, C)`
    (differentiable; the backward is :func:`segmented_sum`): the C++ op on CPU, its twin elsewhere.
    The renderer gathers per-ray quantities to its packed samples with it.

    Args:
        segment_ids: optional `(M,)` segment of each output row, for the twin (see
            :func:`segment_broadcast_torch`).
    """
    if use_cpp(values):
        return torch.ops.torchvol.segment_broadcast(values, offsets)
    return segment_broadcast_torch(values, offsets, segment_ids)


def ray_points_torch(base: Tensor, directions: Tensor, offsets: Tensor, distances: Tensor,
                     segment_ids: Optional[Tensor] = None) -> Tensor:
    """Pure-torch twin of ``torch.ops.torchvol.ray_points``: ``base[r] + distances[m, k] *
    directions[r]`` for the rows m of segment r, `(M, K, 3)` (differentiable)."""
    return (segment_broadcast(base, offsets, segment_ids)[:, None, :]
            + distances[..., None] * segment_broadcast(directions, offsets, segment_ids)[:, None, :])


if has_extension():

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


def ray_points(base: Tensor, directions: Tensor, offsets: Tensor, distances: Tensor,
               segment_ids: Optional[Tensor] = None) -> Tensor:
    """Points at ``distances`` `(M, K)` along rays `(R, 3)` (origins ``base``, ``directions``)
    whose rows are packed by ``offsets`` -> `(M, K, 3)`, differentiable in all three: the C++
    op on CPU (no per-sample copies of the rays), its twin elsewhere (see
    :func:`segment_broadcast` for ``segment_ids``)."""
    if use_cpp(distances) and base.dtype == distances.dtype and directions.dtype == distances.dtype:
        return torch.ops.torchvol.ray_points(base, directions, offsets, distances)
    return ray_points_torch(base, directions, offsets, distances, segment_ids)


# --------------------------------------------------------------------------
# Geometry of packed intervals
# --------------------------------------------------------------------------
class Intervals(NamedTuple):
    """Packed intervals, distances measured from each ray's box entry.

    Attributes:
        start: interval starts `(M,)`.
        length: interval lengths δ `(M,)`, > 0.
        nodes: where the fields are looked up: `(M, K)`, the rule's K nodes per interval.
    """

    start: Tensor
    length: Tensor
    nodes: Tensor


def interval_geometry(interval_index: Tensor, path_length: Tensor, step: float,
                      rule: "str | QuadratureRule") -> Intervals:
    """Start, length and quadrature nodes of interval k of rays of length ``path_length``.

    Interval k is ``[k step, min((k + 1) step, L)]`` from the box entry. Its length
    is taken as ``L - k step`` directly, so float32 does not lose a short last
    step to large t values (docs/design.md §5). Node j is ``start + f_j length`` with
    f_j the rule's node fractions.

    Args:
        interval_index: k per interval `(M,)`, int64.
        path_length: L of each interval's ray `(M,)`.
        step: interval length > 0.
        rule: a :class:`~torchvol.ops.rules.QuadratureRule` or the name of one (``QUADRATURES``).
    """
    fractions = path_length.new_tensor(as_rule(rule).nodes)
    start = interval_index.to(path_length.dtype) * step
    length = (path_length - start).clamp(min=0.0, max=step)
    nodes = start[:, None] + fractions * length[:, None]
    return Intervals(start, length, nodes)



def interval_nodes_torch(
    interval_index: Optional[Tensor],
    offsets: Tensor,
    path_length: Tensor,
    t_near: Optional[Tensor],
    step: float,
    rule: "str | QuadratureRule",
    segment_ids: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    """Pure-torch twin of ``torch.ops.torchvol.interval_nodes``:
    :func:`interval_geometry` of packed intervals and their midpoints'
    distance from the ray origin.

    Args:
        interval_index: k per interval `(M,)`, or None where each ray's intervals are its
            first ones (k = m - offsets[r]); offsets: `(R + 1,)` per-ray starts.
        path_length: `(R,)` each ray's length in the box; t_near: `(R,)` its box entry, or None.
        step, rule: as :func:`interval_geometry`.
        segment_ids: optional `(M,)` ray of each interval, to gather with (no host sync on GPUs).

    Returns:
        (length `(M,)`, nodes `(M, K)` from the box entry, midpoint `(M,)` = t_near + start +
        length / 2, or None without ``t_near``).
    """
    if interval_index is None:
        ids = segment_ids if segment_ids is not None else _segment_ids_of(offsets)
        interval_index = torch.arange(ids.shape[0], device=offsets.device) - offsets[:-1][ids]
    intervals = interval_geometry(interval_index, segment_broadcast_torch(path_length, offsets, segment_ids), step, rule)
    if t_near is None:
        return intervals.length, intervals.nodes, None
    midpoint = segment_broadcast_torch(t_near, offsets, segment_ids) + intervals.start + 0.5 * intervals.length
    return intervals.length, intervals.nodes, midpoint


if has_extension():

    @torch.library.register_fake("torchvol::interval_nodes")
    def _interval_nodes_fake(interval_index, offsets, path_length, t_near, step, fractions):
        m = interval_index.shape[0] if interval_index is not None else torch.library.get_ctx().new_dynamic_size()
        k = len(fractions)
        return (path_length.new_empty(m), path_length.new_empty((m, k)),
                path_length.new_empty(m if t_near is not None else 0))


def interval_nodes(
    interval_index: Optional[Tensor],
    offsets: Tensor,
    path_length: Tensor,
    t_near: Optional[Tensor],
    step: float,
    rule: "str | QuadratureRule",
    segment_ids: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    """Lengths, lookup nodes and midpoint distances of packed intervals: the C++ op on CPU, one
    pass, without gradient; :func:`interval_nodes_torch` elsewhere, and where ``path_length`` or
    ``t_near`` carry gradients (rays that do: the interval placement itself is not differentiated,
    but the last interval ends at the box exit and every node moves with the entry)."""
    rule = as_rule(rule)
    if torch.is_grad_enabled() and (path_length.requires_grad or (t_near is not None and t_near.requires_grad)):
        # Rays that carry gradients: the last interval's length and every midpoint distance
        # move with the box entry and exit (the twin is differentiable in both).
        return interval_nodes_torch(interval_index, offsets, path_length, t_near, step, rule, segment_ids)
    path_length = path_length.detach()
    t_near = None if t_near is None else t_near.detach()
    if use_cpp(path_length):
        length, nodes, midpoint = torch.ops.torchvol.interval_nodes(interval_index, offsets, path_length, t_near,
                                                                    float(step), list(rule.nodes))
        return length, nodes, (None if t_near is None else midpoint)
    return interval_nodes_torch(interval_index, offsets, path_length, t_near, step, rule, segment_ids)
