"""Quadrature of the absorption–emission integral along rays, in small steps.

Each function does one step and returns its intermediates (the nerfacc
``volrend`` pattern), on a packed layout: the kept intervals of all rays in one
flat array, ray r's intervals at ``offsets[r]:offsets[r + 1]`` in order along
the ray, ``ray_index`` naming each interval's ray. Per-ray scans are segmented
(``torchvol.ops.segmented_cumsum``), never one scan across rays.

The integral (docs/physics.md (3)) over a ray inside the box:

    L = T(0, d) L_bg + ∫_0^d T(0, s) L_e(s) ds,    T(a, b) = exp(-∫_a^b σ_t).

The ray is cut into intervals of length ``step`` from where it enters the box,
the last one ending exactly at the exit. In each interval σ_t and L_e are
replaced by constants σ̄, L̄ (the rule decides which), and the interval is then
integrated *exactly*:

    τ_k = σ̄_k δ_k,   T_k = exp(-Σ_{j<k} τ_j),
    ∫ over interval k of T L_e = T_k L̄_k δ_k (1 - e^{-τ_k}) / τ_k.

So a homogeneous medium is integrated exactly at any step, and the local
error of the symmetric rules is O(δ³): second order overall.

The C++ ops that fuse these steps, ``interval_nodes`` (the nodes of packed intervals) and
``composite_rays`` (compositing and the depth sum in one pass), live in
:mod:`torchvol.ops.segmented` and :mod:`torchvol.ops.composite` with their torch twins,
and are importable from here too.

Rules (``QUADRATURES``, :mod:`torchvol.rules`: each a :class:`~torchvol.rules.QuadratureRule`
of node fractions and weights):
    ``"midpoint"``: σ̄, L̄ at the interval midpoint (N lookups per ray), second order.
    ``"trapezoid"``: mean of the values at the interval ends (N + 1 lookups), second order.
    ``"left"``: value at the interval start (N lookups), first order: the
        classic ray-marching rule, kept as a baseline.
    ``"simpson"``: (σ(start) + 4 σ(mid) + σ(end)) / 6 (2N + 1 lookups): the optical depth and
        transmittance are fourth order; the emitted radiance stays second order (the exact
        per-interval compositing of constants ignores how T and L_e co-vary inside an interval).
"""
import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor

# The fused ops over these steps are torchvol.ops' (with their twins, fake kernels and autograd
# formulas), and this module's names too.
from .ops.composite import composite_rays, composite_rays_torch
from .ops.segmented import interval_nodes, interval_nodes_torch, segmented_cumsum, segmented_sum
from .rules import QUADRATURES, RULES, QuadratureRule, as_rule

__all__ = [
    "QUADRATURES",
    "RULES",
    "QuadratureRule",
    "as_rule",
    "Intervals",
    "interval_geometry",
    "interval_nodes",
    "interval_nodes_torch",
    "interval_means",
    "interval_emission",
    "composite",
    "composite_rays",
    "composite_rays_torch",
    "exprel_neg",
]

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
        rule: a :class:`~torchvol.rules.QuadratureRule` or the name of one (``QUADRATURES``).
    """
    fractions = path_length.new_tensor(as_rule(rule).nodes)
    start = interval_index.to(path_length.dtype) * step
    length = (path_length - start).clamp(min=0.0, max=step)
    nodes = start[:, None] + fractions * length[:, None]
    return Intervals(start, length, nodes)


def interval_means(values: Tensor, rule: "str | QuadratureRule | None" = None) -> Tensor:
    """Per-interval constant from node values: `(M, K, ...)` -> `(M, ...)`, weighted by the rule
    (:meth:`~torchvol.rules.QuadratureRule.means`); ``rule`` may be left out only for one node
    per interval (a mean of several nodes depends on the rule's weights)."""
    if rule is None:
        if values.shape[1] != 1:
            raise ValueError(f"interval_means of {values.shape[1]} nodes per interval needs the rule (its weights)")
        return values[:, 0]
    return as_rule(rule).means(values)


def exprel_neg(x: Tensor) -> Tensor:
    """(1 - exp(-x)) / x for x >= 0, finite with finite gradients at x = 0.

    ``-expm1(-x) / x`` is accurate in value, but autograd's quotient-rule
    derivative cancels catastrophically for small x, so below 1e-2 a Taylor
    series (7 terms, error < 1e-17) is used; the other branch is evaluated at a
    safe x there so no NaN reaches the backward of ``torch.where``.
    """
    small = x < 1e-2
    x_safe = torch.where(small, torch.ones_like(x), x)
    direct = -torch.expm1(-x_safe) / x_safe
    # Σ_{n=0}^{6} (-x)^n / (n + 1)!  by Horner's rule.
    series = torch.full_like(x, 1.0 / math.factorial(7))
    for n in range(5, -1, -1):
        series = 1.0 / math.factorial(n + 1) - x * series
    return torch.where(small, series, direct)


class Composite(NamedTuple):
    """Result of :func:`composite` for `R` rays and `M` packed intervals.

    Attributes:
        emitted: ∫ T L_e ds per ray `(R, C)`, or None without emission.
        optical_depth: τ along each ray `(R,)`.
        transmittance_before: T at the start of each interval `(M,)`.
        weights: probability of an interaction in each interval, T_k (1 - e^{-τ_k}) `(M,)`.
    """

    emitted: Optional[Tensor]
    optical_depth: Tensor
    transmittance_before: Tensor
    weights: Tensor


def composite(
    density: Tensor,
    length: Tensor,
    offsets: Tensor,
    emission: Optional[Tensor] = None,
    emission_mode: str = "source",
) -> Composite:
    """Integrate piecewise-constant σ̄ (and L̄) exactly over each interval and sum along rays.

    Transmittance is exp of the exclusive per-ray cumulative optical depth, scanned
    and summed in float64 (docs/design.md §5): never a product of (1 - α).

    Args:
        density: σ̄ per interval `(M,)`.
        length: δ per interval `(M,)`.
        offsets: `(R + 1,)` per-ray starts in the packed arrays.
        emission: L̄ per interval `(M, C)` or None.
        emission_mode: ``"source"``: emission is L_e per unit length; ``"color"``:
            the source is σ̄·c with c = emission.
    """
    tau = density * length  # optical depth of each interval
    # Both scans accumulate in float64 inside (docs/design.md §5) and round once.
    before = segmented_cumsum(tau, offsets)
    transmittance_before = torch.exp(-before)
    optical_depth = segmented_sum(tau, offsets)
    weights = transmittance_before * -torch.expm1(-tau)
    emitted = None
    if emission is not None:
        per_interval = interval_emission(transmittance_before, weights, tau, length, emission, emission_mode)
        emitted = segmented_sum(per_interval, offsets)
    return Composite(emitted, optical_depth, transmittance_before, weights)


def interval_emission(transmittance_before: Tensor, weights: Tensor, tau: Tensor, length: Tensor,
                      emission: Tensor, emission_mode: str = "source") -> Tensor:
    """Each interval's emitted radiance seen from the ray origin, `(M, C)` (docs/physics.md (9), (10)):
    T_k L̄_k δ_k (1 - e^{-τ_k}) / τ_k (``"source"``, finite as τ -> 0) or w_k c̄_k (``"color"``),
    from T before each interval, the weights w `(M,)`, τ `(M,)`, δ `(M,)` and L̄ or c̄ `(M, C)`."""
    if emission_mode == "color":
        return weights[:, None] * emission
    return (transmittance_before * length * exprel_neg(tau))[:, None] * emission
