"""Steps from a stated error: ``render(..., tolerance=ε)`` and :func:`step_for_tolerance`.

The caller states the error it accepts instead of a step: ε is the relative RMS error of the
batch — the RMS over rays (and channels) of the radiance error, divided by the RMS of the
converged radiance (for ``transmittance``, the same of T). The step is chosen by Richardson
extrapolation on a pilot subset of the rays (at most ``PILOT_RAYS``, spread over the batch):
they are marched at three steps h, h/2, h/4 (h = one cell of a voxel medium, else 1/32 of the
box), the error at h/4 is estimated from the last two (``e ≈ ‖L(h/2) − L(h/4)‖ / (2^p − 1)``
with p the rule's order for what is measured: the optical depth's for the transmittance, at
most 2 for radiance with emission or lights, docs/physics.md), and the step follows from the
error's power law, ``h* = (h/4) (ε / e)^(1/p)``. A homogeneous medium (e = 0 to rounding) gets
the largest step the model allows. Rays that miss the box have no error but count in the
batch's RMS: their share is taken from a few of them. The pilot marches ``PILOT_RAYS`` rays
at h, h/2 and h/4 (7 times the lookups of one march at h) and as many misses, which cost none.

This chooses one step per batch, which is exact to state and to test; the answer's error lies
within 2x of ε on smooth and sparse scenes (tests/test_tolerance.py). Choosing steps per coarse
cell, from the bounds of the field there, is the next lever (fewer samples where the field is
smooth or the ray is already dark).
"""
import dataclasses
import math
from typing import Callable

import torch
from torch import Tensor

from .medium import finest_cell

__all__ = ["step_for_tolerance", "rule_order", "relative_rms", "check_tolerance", "pilot_policy", "PILOT_RAYS"]

#: Rays of the pilot marches (spread evenly over the rays that meet the box).
PILOT_RAYS = 512

#: The chosen step aims at this fraction of ε (the pilot's estimate scatters a little).
SAFETY = 0.8

#: The largest step, as a fraction of the box's longest side (a homogeneous medium is exact at any step).
MAX_STEP_FRACTION = 0.25


def pilot_policy(policy):
    """``policy`` for the pilot marches: their rays, spread over the batch, are never reordered."""
    return dataclasses.replace(policy, sort_rays_mean_gap=math.inf)


def check_tolerance(tolerance) -> float:
    """ε as a float, or ValueError / TypeError naming ``tolerance``."""
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)):
        raise TypeError(f"tolerance must be a number in (0, 1), got {type(tolerance).__name__}")
    if not (0 < tolerance < 1):
        raise ValueError(f"tolerance must be a number in (0, 1), got {tolerance!r}")
    return float(tolerance)


def relative_rms(value: Tensor, reference: Tensor) -> float:
    """RMS of ``value - reference`` over every entry, divided by the RMS of ``reference`` (0 / 0 = 0)."""
    scale = float(reference.double().pow(2).mean().sqrt())
    error = float((value.double() - reference.double()).pow(2).mean().sqrt())
    return 0.0 if error == 0 else error / max(scale, 1e-300)


@torch.no_grad()
def step_for_tolerance(
    medium, origins: Tensor, directions: Tensor, tolerance: float, order: float,
    march: Callable[[Tensor, float], Tensor],
) -> float:
    """The step at which ``march`` reaches relative RMS error ``tolerance`` on these rays.

    Args:
        medium: the medium (its box; its voxels' size where it has them).
        origins, directions: `(R, 3)` flat rays (the pilot is drawn from them).
        tolerance: ε in (0, 1).
        order: the convergence order of what ``march`` returns.
        march: ``(ray indices (R',), step) -> values`` of those rays (radiance `(R', C)` or
            transmittance `(R',)`).

    Returns:
        The step (world units), deterministic for the same arguments.
    """
    bounds = medium.bounds.detach()
    extent = float((bounds[1] - bounds[0]).max())
    cell = finest_cell(medium)
    h = cell if cell is not None else extent / 32
    largest = MAX_STEP_FRACTION * extent
    # The pilot: rays that meet the box, evenly spread (deterministic); those that miss have no
    # error but count in the batch's RMS, so a few of them give their share of the scale.
    meets = _meets_box(origins, directions, bounds)
    hit = torch.nonzero(meets).reshape(-1)
    if hit.numel() == 0:
        return largest
    pick = _spread(hit, PILOT_RAYS)
    coarse, mid, fine = (march(pick, h / scale) for scale in (1, 2, 4))
    miss = torch.nonzero(~meets).reshape(-1)
    hit_share = hit.numel() / meets.numel()
    scale2 = hit_share * _mean_square(fine)
    if miss.numel():
        scale2 += (1 - hit_share) * _mean_square(march(_spread(miss, PILOT_RAYS), h))
    p = float(order)
    change2 = hit_share * _mean_square(mid - fine)
    if change2 == 0 or _mean_square(coarse - mid) == 0:
        return largest  # (exact at these steps: a homogeneous medium)
    # Richardson: the error left at h / 4, relative to the batch's RMS.
    error = (change2 / max(scale2, 1e-300)) ** 0.5 / (2.0 ** p - 1.0)
    step = (h / 4) * (SAFETY * tolerance / error) ** (1.0 / p)
    return float(min(max(step, extent * 1e-6), largest))


def _spread(index: Tensor, n: int) -> Tensor:
    """At most ``n`` entries of ``index``, evenly spread."""
    return index[torch.linspace(0, index.numel() - 1, min(n, index.numel())).round().long()]


def _mean_square(values: Tensor) -> float:
    return float(values.double().pow(2).mean())


def _meets_box(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tensor:
    """bool `(R,)`: whether each ray meets the box ahead of its origin."""
    from .ops import ray_box_intersect

    t_near, t_far = ray_box_intersect(origins, directions, bounds)
    return t_far > t_near


def rule_order(rule, emission: bool) -> float:
    """The order to assume: the rule's for the optical depth, at most 2 where emission (or
    in-scattered light) is integrated (docs/physics.md)."""
    return float(min(rule.order, 2) if emission else rule.order)

