"""Exact gradients of the intervals that empty-space skipping drops.

Skipping drops the intervals whose every quadrature node lies where density and
emission are exactly 0 (docs/physics.md, "Skipping"). Their values are 0, so the
radiance does not change, but their derivatives are not: raising σ there dims
everything behind, raising L_e adds light. For interval k of a ray (length δ_k,
midpoint distance t_k) at σ = 0 and L = 0, the exact per-interval integral of
:mod:`torchvol.march.quadrature` gives, to first order (docs/physics.md, eq. G1–G4):

    ∂τ / ∂σ_k   = δ_k
    ∂E / ∂σ_k   = δ_k (T_k u_k − B_k)       (per channel)
    ∂D / ∂σ_k   = δ_k (T_k t_k − D_k)
    ∂E / ∂L_e,k = δ_k T_k                   (``"source"`` mode)

where τ, E, D are the ray's optical depth, emitted radiance and depth sum,
T_k the transmittance before k, B_k and D_k the emitted radiance and the depth
sum of what lies behind k, and u_k = ∂L̄/∂σ (the colour in ``"color"`` mode, the
in-scattered ρ Σ p E T_light with lights; 0 otherwise). T_k, B_k and D_k are
the same over a whole empty stretch: nothing between its ends changes them. A
node's share of σ̄ is its weight in the rule (1 / nodes per interval for the uniform
rules), and each node's derivative reaches the grid through the trilinear weights of
its lookup.

:class:`SkippedIntervals` does this without any lookup in the forward pass (only
color mode and scattering, which need u_k, look up the colour / in-scattering at
the skipped nodes, and only in the backward): its forward returns zeros that the
renderer adds to its outputs; its backward enumerates the skipped intervals in
chunks, forms the derivatives above from the kept intervals' scans and the
incoming gradients, and scatters them to the grid (the adjoint of the trilinear
lookup). The gradients are then those of the full march, to rounding.

Early termination drops a ray's intervals behind its stop, which are not empty:
they are left out (their gradient, like their value, is bounded by
``stop_transmittance``; see :func:`torchvol.render`). A ray whose transmittance
stays above ``stop_transmittance`` cannot have stopped (the walk's bound is below
its optical depth), so its trailing empty intervals are restored too.
"""
import math
from typing import Callable, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ..ops._dispatch import use_cpp
from ..ops.skipped import skipped_coefficients, skipped_nodes, skipped_splat, skipped_values, splat
from ..core.grid import index_map
from ..core.medium import field_sampler, view_dependent, voxel_fields
from .quadrature import as_rule

__all__ = ["SkippedIntervals", "splat"]


class _Kept(NamedTuple):
    """A chunk's kept intervals as the backward needs them: σ̄ `(M,)`, δ `(M,)`, midpoint distance
    `(M,)` or None, source L̄ `(M, C)` or None, and the rays' optical depth `(R,)`."""

    density: Tensor
    length: Tensor
    midpoint: Optional[Tensor]
    source: Optional[Tensor]
    optical_depth: Tensor


class SkippedIntervals:
    """The derivatives of the skipped intervals of one chunk of a march (see the module docstring).

    Built by :func:`~torchvol.march.render.integrate_rays` for each chunk of rays whose kept
    intervals it looks up; :meth:`outputs` takes those kept intervals and returns the
    zeros whose backward is the skipped intervals' derivatives. The kept intervals are
    saved for the backward as autograd saves tensors (``save_for_backward``), so a chunk
    recomputed in the backward (``torch.utils.checkpoint``) holds none of them meanwhile.

    Args:
        grid: a voxel-grid medium (:meth:`~torchvol.Medium.voxel_fields`: its density, emission and
            index map), e.g. a :class:`~torchvol.DenseGrid`.
        origins, directions: `(R, 3)` the chunk's rays as marched (after any reordering).
        t_near, path_length: `(R,)` box entry and length in the box.
        interval_index, offsets: the chunk's kept intervals, packed (see ``occupied_intervals``).
        step, quadrature: the march's step and rule.
        stop_transmittance: the early-termination threshold (0: none).
        emission_mode: the grid's.
        scatter: the in-scattering callback of the render, or None.
        max_samples: the backward enumerates about twice this many skipped nodes at once at most
            (a skipped node holds less than a kept sample: see :meth:`backward`).
        optical_depth_only: the march computes the optical depth alone (shadow rays).
    """

    def __init__(self, grid, origins, directions, t_near, path_length, interval_index, offsets, step, quadrature,
                 stop_transmittance, emission_mode, scatter, max_samples, optical_depth_only):
        self.grid = grid
        self.voxels = voxel_fields(grid)  # (density (D, H, W), emission (C, D, H, W) or None)
        self.rays = tuple(t.detach() for t in (origins, directions, t_near, path_length))
        self.interval_index, self.offsets = interval_index, offsets
        self.step, self.rule = step, as_rule(quadrature)
        self.stop_transmittance = stop_transmittance
        self.emission_mode = emission_mode
        self.scatter = scatter
        self.max_samples = max_samples
        self.optical_depth_only = optical_depth_only

    @staticmethod
    def fields_needing_grad(grid, emission_mode: str) -> Tuple[bool, bool]:
        """(density, emission): which grid tensors would get a skipped interval's gradient."""
        if not torch.is_grad_enabled():
            return False, False
        density, emission = voxel_fields(grid)
        return (bool(density.requires_grad),
                emission is not None and emission_mode == "source" and bool(emission.requires_grad))

    def outputs(self, density: Tensor, length: Tensor, midpoint: Optional[Tensor], source: Optional[Tensor],
                optical_depth: Tensor) -> Tuple[Optional[Tensor], Tensor, Tensor]:
        """Zeros (emitted `(R, C)` or None, optical depth `(R,)`, depth `(R,)`) to add to the chunk's
        outputs, from its kept intervals (σ̄, δ, midpoint distance or None, source L̄ or None)
        and their optical depth per ray: the zeros' backward carries the skipped intervals'
        gradients."""
        grid_density, grid_emission = self.voxels
        grid_emission = grid_emission if grid_emission is not None else grid_density.new_zeros(0)
        self.channels = None if source is None else source.shape[1]
        self.present = (True, True, midpoint is not None, source is not None, True)
        none = grid_density.new_zeros(0)  # (stands for an absent tensor among the saved ones)
        kept = [t.detach() if t is not None else none for t in (density, length, midpoint, source, optical_depth)]
        emitted, tau, depth = _SkippedGradient.apply(self, grid_density, grid_emission, *kept)
        return (None if self.channels is None else emitted), tau, depth

    # ---------------------------------------------------------------- backward

    def backward(self, kept: _Kept, grad_emitted: Optional[Tensor], grad_tau: Tensor, grad_depth: Tensor,
                 want_density: bool, want_emission: bool) -> Tuple[Optional[Tensor], Optional[Tensor]]:
        origins, directions, t_near, path_length = self.rays
        grid = self.grid
        voxel_density, voxel_emission = self.voxels
        origin, scale = index_map(grid.bounds, voxel_density.shape)
        # (The gradients of a sum arrive expanded, stride 0, where gathers are ~50x slower.)
        grad_tau, grad_depth = grad_tau.contiguous(), grad_depth.contiguous()
        grad_emitted = None if grad_emitted is None else grad_emitted.contiguous()
        if grad_emitted is not None and kept.source is None:
            grad_emitted = None  # nothing emitted anywhere: B = 0 and no channels
        # Per stretch: ∂/∂σ̄_k = δ_k (along + slope t_k) (eq. G1–G3), ∂/∂L̄_k = δ_k T g_E (eq. G4).
        stop = -math.log(self.stop_transmittance) if self.stop_transmittance > 0 else math.inf
        dtype = kept.density.dtype
        slots = skipped_coefficients(
            kept.density, kept.length, kept.midpoint, kept.source, kept.optical_depth, self.interval_index,
            self.offsets, path_length.to(dtype), grad_tau.to(dtype), grad_depth.to(dtype),
            None if grad_emitted is None else grad_emitted.to(dtype), self.step, stop, self.emission_mode == "color",
            self.optical_depth_only)
        start, size, slot_ray, along = slots.start, slots.size, slots.ray, slots.along
        slope, transmittance = slots.slope, slots.transmittance
        nodes_per_interval = self.rule.size
        needs_u = grad_emitted is not None and (
            self.scatter is not None or (self.emission_mode == "color" and voxel_emission is not None))
        state = dict(
            origin=origin, scale=scale, along=along, slope=slope, transmittance=transmittance, start=start,
            size=size, grad_emitted=grad_emitted, nodes_per_interval=nodes_per_interval, needs_u=needs_u,
            sample=field_sampler(grid, emission=True) if needs_u and self.emission_mode == "color" else None,
            volume_shape=tuple(voxel_density.shape),
            want_density=want_density, want_emission=want_emission,
        )
        if not needs_u and use_cpp(origins, voxel_density):
            # One pass, nothing per node in memory (torchvol.ops.skipped_splat).
            dtype = voxel_density.dtype
            emitting = want_emission and grad_emitted is not None
            if (want_density or emitting) and bool(size.any()):
                state["scattered"] = skipped_splat(
                    *(t.to(dtype) for t in (origins, directions, t_near, path_length)), start, size, slot_ray,
                    along.to(dtype), None if slope is None else slope.to(dtype),
                    transmittance.to(dtype) if emitting else None, grad_emitted.to(dtype) if emitting else None,
                    self.step, self.rule, voxel_density.shape, origin.to(dtype), scale.to(dtype), want_density)
        else:
            self._backward_chunks(state, slot_ray)
        # (D, H, W, 1 + C): density's column, then emission's; None where nothing was skipped.
        scattered = state.get("scattered")
        grad_density = grad_emission = None
        if scattered is not None:
            c = 0
            if want_density:
                grad_density = scattered[..., 0]
                c = 1
            if want_emission and scattered.shape[3] > c:
                grad_emission = scattered[..., c:].permute(3, 0, 1, 2)
        return grad_density, grad_emission

    def _backward_chunks(self, state: dict, slot_ray: Tensor) -> None:
        """The torch path of :meth:`backward`: chunks of whole rays with at most about ``max_samples``
        skipped nodes each."""
        origins = self.rays[0]
        n_rays = origins.shape[0]
        size = state["size"]
        # (Ray r's slots are offsets[r] + r ... offsets[r + 1] + r: the running sum at its first slot.)
        running = torch.cat([size.new_zeros(1), torch.cumsum(size, 0)])
        ends = running[self.offsets + torch.arange(n_rays + 1, device=size.device)].cpu()
        # (A skipped node holds ~70 bytes here against the forward's ~100 per sample with autograd:
        # chunks of twice as many nodes take about the forward's memory, and pay half as many
        # zero-filled gradient volumes.)
        budget = max(1, 2 * self.max_samples // state["nodes_per_interval"])
        r0 = 0
        while r0 < n_rays:
            r1 = int(torch.searchsorted(ends, ends[r0] + budget, right=True)) - 1
            r1 = min(max(r1, r0 + 1), n_rays)
            if ends[r1] > ends[r0]:
                self._backward_rays(int(self.offsets[r0]) + r0, int(self.offsets[r1]) + r1, state, slot_ray)
            r0 = r1

    def _backward_rays(self, s0: int, s1: int, state: dict, slot_ray: Tensor) -> None:
        """Add the gradients of the skipped intervals of slots ``s0:s1`` (whole rays) to the gradient volumes."""
        origins, directions, t_near, path_length = self.rays
        n_nodes = state["nodes_per_interval"]
        nodes = skipped_nodes(origins, directions, t_near, path_length, state["start"][s0:s1], state["size"][s0:s1],
                              slot_ray[s0:s1], self.step, self.rule)
        slots = slice(s0, s1)
        grad_emitted = state["grad_emitted"]
        emitting = state["want_emission"] and grad_emitted is not None
        transmittance = state["transmittance"]
        columns = skipped_values(nodes, state["along"][slots], None if state["slope"] is None else state["slope"][slots],
                                 transmittance[slots] if emitting else None, grad_emitted if emitting else None,
                                 self.rule.weights, state["want_density"])
        if state["want_density"] and state["needs_u"]:
            # ∂L̄/∂σ at each node, (N, K, C), times T δ and the incoming gradient: the density's share
            # through the in-scattering or colour (a node's share of σ̄ is its weight in the rule).
            u = self._source_slope(nodes.points.reshape(-1, 3), nodes.points.shape[:2], directions, nodes.ray,
                                   state["sample"])
            g = grad_emitted.index_select(0, nodes.ray)
            share = (g[:, None, :] * u).sum(-1) * (transmittance.index_select(0, nodes.slot + s0) * nodes.length)[:, None]
            columns[0] = columns[0] + share * share.new_tensor(self.rule.weights)
        if not columns:
            return
        # One scatter for all fields (a (D, H, W, 1 + C) gradient: the lookup's stacked layout).
        values = torch.cat([c.reshape(c.shape[0] * n_nodes, -1) for c in columns], dim=1)
        like = state.get("like")
        if like is None or like.shape[3] != values.shape[1]:  # (its values are not read)
            like = state["like"] = values.new_empty((*state["volume_shape"], values.shape[1]))
        scattered = splat(values, nodes.points.reshape(-1, 3), like, state["origin"], state["scale"])
        total = state.get("scattered")
        state["scattered"] = scattered if total is None else total.add_(scattered)

    def _source_slope(self, points: Tensor, node_shape, directions: Tensor, ray: Tensor,
                      sample: Optional[Callable]) -> Tensor:
        """∂L̄/∂σ at each node of the skipped intervals, `(S, K, C)`: the in-scattered radiance
        (per node in ``"source"`` mode, where L̄ = mean(L_e + σ S)), plus the colour, both as
        interval means in ``"color"`` mode (L̄ = c̄ + S̄ there, and σ̄ multiplies it)."""
        n_intervals, n_nodes = node_shape
        slope = None
        ray_of_point = ray if n_nodes == 1 else ray.repeat_interleave(n_nodes)
        if self.scatter is not None:
            slope = self.scatter(points, directions, ray_of_point).reshape(n_intervals, n_nodes, -1)
        if self.emission_mode == "color":
            if sample is not None:
                view = directions.index_select(0, ray_of_point) if view_dependent(self.grid) else None
                colour = sample(points, view)[1].reshape(n_intervals, n_nodes, -1)
                slope = colour if slope is None else slope + colour
            slope = self.rule.means(slope)[:, None].expand(-1, n_nodes, -1)
        return slope


class _SkippedGradient(torch.autograd.Function):
    """Zeros forward; the skipped intervals' derivatives backward (see :class:`SkippedIntervals`)."""

    @staticmethod
    def forward(ctx, plan: SkippedIntervals, density: Tensor, emission: Tensor, *kept: Tensor):
        ctx.plan = plan
        ctx.save_for_backward(*kept)
        n_rays = plan.rays[0].shape[0]
        zeros = density.new_zeros(n_rays)
        return density.new_zeros(n_rays, plan.channels or 1), zeros, zeros.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_emitted, grad_tau, grad_depth):
        plan = ctx.plan
        saved = ctx.saved_tensors  # (once: a recomputed chunk unpacks each saved tensor once)
        kept = _Kept(*(t if present else None for t, present in zip(saved, plan.present)))
        want_density, want_emission = ctx.needs_input_grad[1], ctx.needs_input_grad[2]
        if plan.channels is None:
            grad_emitted = None
        grad_density, grad_emission = plan.backward(
            kept, grad_emitted, grad_tau, grad_depth, want_density,
            want_emission and plan.voxels[1] is not None and plan.emission_mode == "source",
        )
        return (None, grad_density, grad_emission) + (None,) * len(saved)
