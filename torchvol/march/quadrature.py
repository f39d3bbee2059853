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

Rules (``QUADRATURES``, :mod:`torchvol.ops.rules`: each a :class:`~torchvol.ops.rules.QuadratureRule`
of node fractions and weights):
    ``"midpoint"``: σ̄, L̄ at the interval midpoint (N lookups per ray), second order.
    ``"trapezoid"``: mean of the values at the interval ends (N + 1 lookups), second order.
    ``"left"``: value at the interval start (N lookups), first order: the
        classic ray-marching rule, kept as a baseline.
    ``"simpson"``: (σ(start) + 4 σ(mid) + σ(end)) / 6 (2N + 1 lookups): the optical depth and
        transmittance are fourth order; the emitted radiance stays second order (the exact
        per-interval compositing of constants ignores how T and L_e co-vary inside an interval).
"""
from torch import Tensor

# The steps' torch maths and the C++ ops that fuse them are torchvol.ops' (with their twins, fake
# kernels and autograd formulas: the twins are these steps), and this module's names too.
from ..ops.composite import Composite, composite, composite_rays, composite_rays_torch, exprel_neg, interval_emission
from ..ops.rules import QUADRATURES, RULES, QuadratureRule, as_rule
from ..ops.segmented import Intervals, interval_geometry, interval_nodes, interval_nodes_torch

__all__ = [
    "QUADRATURES",
    "RULES",
    "QuadratureRule",
    "as_rule",
    "Composite",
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


def interval_means(values: Tensor, rule: "str | QuadratureRule | None" = None) -> Tensor:
    """Per-interval constant from node values: `(M, K, ...)` -> `(M, ...)`, weighted by the rule
    (:meth:`~torchvol.ops.rules.QuadratureRule.means`); ``rule`` may be left out only for one node
    per interval (a mean of several nodes depends on the rule's weights)."""
    if rule is None:
        if values.shape[1] != 1:
            raise ValueError(f"interval_means of {values.shape[1]} nodes per interval needs the rule (its weights)")
        return values[:, 0]
    return as_rule(rule).means(values)
