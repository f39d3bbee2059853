"""Quadrature of the absorption–emission integral along rays, in small steps.

Each function does one step and returns its intermediates (the nerfacc
``volrend`` pattern), on a batched layout: `(R, N)` intervals per ray, padded
with zero-length intervals, which contribute nothing.

The integral (seed eq. 二.9/二.10, DESIGN.md §1) over a ray inside the box:

    L = T(0, d) L_bg + ∫_0^d T(0, s) L_e(s) ds,    T(a, b) = exp(-∫_a^b σ_t).

The ray is cut into intervals of length ``step`` from where it enters the box,
the last one ending exactly at the exit. In each interval σ_t and L_e are
replaced by constants σ̄, L̄ (the rule decides which), and the interval is then
integrated *exactly*:

    τ_k = σ̄_k δ_k,   T_k = exp(-Σ_{j<k} τ_j),
    ∫ over interval k of T L_e = T_k L̄_k δ_k (1 - e^{-τ_k}) / τ_k.

So a homogeneous medium is integrated exactly at any step, and the local
error of the symmetric rules is O(δ³): second order overall.

Rules (``QUADRATURES``):
    ``"midpoint"``: σ̄, L̄ at the interval midpoint (N lookups per ray), second order.
    ``"trapezoid"``: mean of the values at the interval ends (N + 1 lookups), second order.
    ``"left"``: value at the interval start (N lookups), first order: the
        classic ray-marching rule, kept as a baseline.
"""
import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

__all__ = ["QUADRATURES", "Intervals", "place_intervals", "interval_means", "composite", "exprel_neg"]

QUADRATURES = ("midpoint", "trapezoid", "left")


class Intervals(NamedTuple):
    """Intervals along each ray, distances measured from the box entry.

    Attributes:
        start: interval starts `(R, N)`.
        length: interval lengths δ `(R, N)`, 0 for padding.
        nodes: where the fields are looked up `(R, M)`, M = N (+1 for the trapezoid rule).
    """

    start: Tensor
    length: Tensor
    nodes: Tensor


def place_intervals(path_length: Tensor, step: float, rule: str, n_intervals: Optional[int] = None) -> Intervals:
    """Cut each ray's path through the box into intervals of length ``step``.

    Distances are relative to the box entry and the last interval's length is
    taken as ``path_length - k * step`` directly, so float32 does not lose the
    short last step to large t values (DESIGN.md §6).

    Args:
        path_length: `(R,)` length of each ray inside the box, >= 0.
        step: interval length > 0.
        rule: one of ``QUADRATURES``.
        n_intervals: N; default ``ceil(max(path_length) / step)`` (reads the data).

    Returns:
        :class:`Intervals` of shapes `(R, N)`, nodes `(R, N)` or `(R, N + 1)`.
    """
    if n_intervals is None:
        n_intervals = int(math.ceil(float(path_length.max()) / step)) if path_length.numel() else 0
        n_intervals = max(n_intervals, 1)
    k = torch.arange(n_intervals, dtype=path_length.dtype, device=path_length.device)
    start = k * step  # (N,)
    remaining = path_length[:, None] - start  # (R, N)
    length = remaining.clamp(min=0.0, max=step)
    start = torch.minimum(start.expand_as(remaining), path_length[:, None])
    if rule == "midpoint":
        nodes = start + 0.5 * length
    elif rule == "left":
        nodes = start
    elif rule == "trapezoid":
        nodes = torch.cat([start, path_length[:, None]], dim=1)
    else:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {rule!r}")
    return Intervals(start, length, nodes)


def interval_means(values: Tensor, rule: str) -> Tensor:
    """Per-interval constants from node values: `(R, M, ...)` -> `(R, N, ...)`."""
    if rule == "trapezoid":
        return 0.5 * (values[:, :-1] + values[:, 1:])
    return values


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


def accumulation_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """Accumulator for optical depth: float64 (also for float32 inputs), where the device has it."""
    return dtype if device.type == "mps" else torch.float64


class Composite(NamedTuple):
    """Result of :func:`composite` for `R` rays and `N` intervals.

    Attributes:
        emitted: ∫ T L_e ds `(R, C)`, or None without emission.
        optical_depth: total τ along each ray `(R,)`.
        transmittance_before: T at the start of each interval `(R, N)`.
        weights: probability of an interaction in each interval, T_k (1 - e^{-τ_k}) `(R, N)`.
    """

    emitted: Optional[Tensor]
    optical_depth: Tensor
    transmittance_before: Tensor
    weights: Tensor


def composite(
    density: Tensor, length: Tensor, emission: Optional[Tensor] = None, emission_mode: str = "source"
) -> Composite:
    """Integrate piecewise-constant σ̄ (and L̄) exactly over each interval and sum along rays.

    Transmittance is exp of the exclusive cumulative optical depth, accumulated
    in float64 (DESIGN.md §6): never a product of (1 - α).

    Args:
        density: σ̄ per interval `(R, N)`.
        length: δ per interval `(R, N)`.
        emission: L̄ per interval `(R, N, C)` or None.
        emission_mode: ``"source"``: emission is L_e per unit length; ``"color"``:
            the source is σ̄·c with c = emission.

    Returns:
        :class:`Composite`.
    """
    tau = density * length  # optical depth of each interval
    acc = accumulation_dtype(tau.dtype, tau.device)
    tau_cum = torch.cumsum(tau.to(acc), dim=-1)
    before = torch.cat([torch.zeros_like(tau_cum[:, :1]), tau_cum[:, :-1]], dim=-1)
    transmittance_before = torch.exp(-before).to(tau.dtype)
    optical_depth = tau_cum[:, -1].to(tau.dtype)
    weights = transmittance_before * -torch.expm1(-tau)
    emitted = None
    if emission is not None:
        if emission_mode == "color":
            emitted = (weights[..., None] * emission).sum(dim=1)
        else:  # T_k L̄ δ (1 - e^{-τ}) / τ, finite as τ -> 0
            emitted = ((transmittance_before * length * exprel_neg(tau))[..., None] * emission).sum(dim=1)
    return Composite(emitted, optical_depth, transmittance_before, weights)
