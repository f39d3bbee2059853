"""Steps from a stated error: ``render(..., tolerance=ε)`` and :func:`step_for_tolerance`.

The caller states the error it accepts instead of a step: ε is the relative RMS error of the
batch — the RMS over rays (and channels) of the radiance error, divided by the RMS of the
converged radiance (for ``transmittance``, the same of T). The step is chosen by Richardson
extrapolation on a pilot subset of the rays (at most ``PILOT_RAYS``, spread over the batch), coarse
to fine: they are marched at three steps h, h/2, h/4 (h = ``START_CELLS`` cells of a voxel medium,
else as many 1/32 of the box), the error at the finest step f is estimated from the last two
(``e ≈ ‖L(2f) − L(f)‖ / (2^p − 1)`` with p the rule's order for what is measured: the optical
depth's for the transmittance, at most 2 for radiance with emission or lights, docs/physics.md),
and the step follows from the error's power law, ``h* = f (ε / e)^(1/p)``. While h* lies below f/2
(it would be extrapolated far down) or the changes shrink by less than half the rate p predicts
(not yet asymptotic), one more march at f/2 refines it, down to a quarter cell. A homogeneous
medium (e = 0 to rounding) gets the largest step the model allows. Rays that miss the box have no
error but count in the batch's RMS with the value they have without a march (the background,
T = 1). The pilot costs three marches of ``PILOT_RAYS`` rays at 4, 2 and 1 cells where ε needs
no finer step than half a cell (one more per halving below), within one
:func:`~torchvol.reuse_prepared_fields` context with the answer.

With lights (single scattering) the camera march and the shadows (shadow rays, light volumes)
get each their own resolution, so that shadows are no finer than the image's error requires
(:func:`steps_for_tolerance`): the camera's error is estimated as above with the shadows held at
a fine resolution, the shadows' by coarsening them 2x and 4x (shadow step and light-volume
spacing together) with the camera held at the finest pilot step, and each pass gets ε/√2
(errors of the two passes add in quadrature when they are unrelated). The shadow method of each light ("volume" or
"exact") is decided first, for the whole batch, and held: the pilot measures the error of the
method the answer uses. Five pilot marches at least then, light volumes shared between them
(:func:`torchvol.reuse_prepared_fields`).

This chooses one step per batch (and one shadow resolution), which is exact to state and to
test; the answer's error lies within 2x of ε on smooth and sparse scenes and with lights
(tests/march/test_tolerance.py). Why not a step per coarse cell: ``benchmarks/results/step_bound.md``.
"""
import dataclasses
import math
from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

from ..core.medium import finest_cell

__all__ = ["step_for_tolerance", "steps_for_tolerance", "pilot_step", "rule_order", "relative_rms", "check_tolerance", "pilot_policy", "PILOT_RAYS"]

#: Rays of the pilot marches (spread evenly over the rays that meet the box).
PILOT_RAYS = 512

#: The pilot's first step, in voxels of a voxel medium (else in 1/32 of the box's longest side).
START_CELLS = 4

#: The chosen step aims at this fraction of ε (the pilot's estimate scatters a little).
SAFETY = 0.8

#: The largest step, as a fraction of the box's longest side (a homogeneous medium is exact at any step).
MAX_STEP_FRACTION = 0.25

#: The finest shadow resolution :func:`steps_for_tolerance` chooses, as a fraction of its pilot's finest
#: (light volumes grow with the cube of their resolution).
MIN_SHADOW_SCALE = 0.5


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


def pilot_step(medium, largest: bool = False) -> float:
    """The pilot's first step h: one cell of a voxel medium, else 1/32 of the box's longest side
    (``largest``: the largest step any tolerance gets, ``MAX_STEP_FRACTION`` of that side)."""
    extent = float((medium.bounds.detach()[1] - medium.bounds.detach()[0]).max())
    if largest:
        return MAX_STEP_FRACTION * extent
    cell = finest_cell(medium)
    return cell if cell is not None else extent / 32


class _Pilot:
    """The pilot of a batch: its steps (from ``START_CELLS`` cells of a voxel medium, or as many
    1/32 of the box, down to a quarter of that unit), the largest step, the rays it marches
    (``pick``, spread over those that meet the box) and the batch's RMS of the values (from the
    finest values of ``pick`` and a few rays that miss)."""

    def __init__(self, medium, origins: Tensor, directions: Tensor):
        bounds = medium.bounds.detach()
        self.extent = float((bounds[1] - bounds[0]).max())
        unit = pilot_step(medium)
        self.largest = pilot_step(medium, largest=True)
        self.start, self.finest = min(START_CELLS * unit, self.largest), unit / 4
        # Rays that meet the box, evenly spread (deterministic); those that miss have no error
        # but count in the batch's RMS, so a few of them give their share of the scale.
        meets = _meets_box(origins, directions, bounds)
        hit = torch.nonzero(meets).reshape(-1)
        self.pick = None if hit.numel() == 0 else _spread(hit, PILOT_RAYS)
        self.miss = torch.nonzero(~meets).reshape(-1)
        self.hit_share = hit.numel() / max(meets.numel(), 1)

    def miss_scale2(self, march_miss: Callable[[Tensor], Tensor]) -> float:
        """The share of the rays that miss the box in the batch's mean square value."""
        if not self.miss.numel():
            return 0.0
        return (1 - self.hit_share) * _mean_square(march_miss(_spread(self.miss, PILOT_RAYS)))

    def error(self, coarse: Tensor, mid: Tensor, fine: Tensor, scale2: float, order: float) -> float:
        """Richardson: the relative RMS error left at the finest of three resolutions 2x apart (0 where
        the values do not change: exact there)."""
        change2 = self.hit_share * _mean_square(mid - fine)
        if change2 == 0 or _mean_square(coarse - mid) == 0:
            return 0.0
        return (change2 / max(scale2, 1e-300)) ** 0.5 / (2.0 ** float(order) - 1.0)

    def step(self, finest: float, error: float, budget: float, order: float) -> float:
        """The step at which the error at ``finest`` becomes ``budget`` (power law), within the limits."""
        if error == 0:
            return self.largest  # (a homogeneous medium)
        step = finest * (budget / error) ** (1.0 / float(order))
        return float(min(max(step, self.extent * 1e-6), self.largest))

    def converge(self, march: Callable[[float], Tensor], scale2_miss: float, budget: float, order: float):
        """Marches ``pick`` at ``start``, ``start / 2``, ``start / 4`` and halves on while the
        step for ``budget`` lies below half the finest marched (it would be extrapolated far
        down) or the changes do not shrink by at least half the rate ``order`` predicts (not
        yet asymptotic), down to ``finest``. Returns (step, finest step marched, its values,
        the batch's mean square value)."""
        h = self.start
        values = [march(h), march(h / 2), march(h / 4)]
        h /= 4
        while True:
            scale2 = self.hit_share * _mean_square(values[-1]) + scale2_miss
            error = self.error(*values[-3:], scale2, order)
            step = self.step(h, error, budget, order)
            shrink2 = _mean_square(values[-3] - values[-2]) / max(_mean_square(values[-2] - values[-1]), 1e-300)
            asymptotic = error == 0 or shrink2 >= 4.0 ** float(order) / 4
            if (step >= h / 2 and asymptotic) or h / 2 < self.finest * (1 - 1e-9):
                return step, h, values[-1], scale2
            h /= 2
            values.append(march(h))


@torch.no_grad()
def step_for_tolerance(
    medium, origins: Tensor, directions: Tensor, tolerance: float, order: float,
    march: Callable[[Tensor, float], Tensor], miss: Optional[Callable[[Tensor], Tensor]] = None,
) -> float:
    """The step at which ``march`` reaches relative RMS error ``tolerance`` on these rays.

    Args:
        medium: the medium (its box; its voxels' size where it has them).
        origins, directions: `(R, 3)` flat rays (the pilot is drawn from them).
        tolerance: ε in (0, 1).
        order: the convergence order of what ``march`` returns.
        march: ``(ray indices (R',), step) -> values`` of those rays (radiance `(R', C)` or
            transmittance `(R',)`).
        miss: ``(ray indices) -> values`` of rays that miss the box, known without a march (the
            background, T = 1); None: ``march`` at the first step.

    Returns:
        The step (world units), deterministic for the same arguments.
    """
    pilot = _Pilot(medium, origins, directions)
    if pilot.pick is None:
        return pilot.largest
    miss_values = miss if miss is not None else (lambda rays: march(rays, pilot.start))
    step, _, _, _ = pilot.converge(lambda h: march(pilot.pick, h), pilot.miss_scale2(miss_values),
                                   SAFETY * tolerance, order)
    return step


@torch.no_grad()
def steps_for_tolerance(
    medium, origins: Tensor, directions: Tensor, tolerance: float, order: float, shadow_order: float,
    march: Callable[[Tensor, float, float], Tensor], largest_shadow_scale: float = math.inf,
    miss: Optional[Callable[[Tensor], Tensor]] = None,
) -> Tuple[float, float]:
    """The camera step and the shadow resolution at which ``march`` reaches relative RMS error
    ``tolerance`` on these rays, each pass with ε/√2 (see the module).

    Args:
        medium, origins, directions, tolerance: as :func:`step_for_tolerance`.
        order, shadow_order: the convergence orders in the camera step and in the shadow resolution.
        march: ``(ray indices, step, shadow scale m) -> radiance`` with the shadows at m times the
            pilot's finest shadow resolution (m = 1, 2, 4 here).
        largest_shadow_scale: the largest m to return.
        miss: as :func:`step_for_tolerance`'s.

    Returns:
        (step, m): the camera step and the shadow scale to render with.
    """
    pilot = _Pilot(medium, origins, directions)
    if pilot.pick is None:
        return pilot.largest, min(largest_shadow_scale, pilot.largest / pilot.finest)
    budget = SAFETY * tolerance / math.sqrt(2.0)
    miss_values = miss if miss is not None else (lambda rays: march(rays, pilot.start, 1.0))
    step, h, fine, scale2 = pilot.converge(lambda h: march(pilot.pick, h, 1.0), pilot.miss_scale2(miss_values),
                                           budget, order)
    shadow4, shadow2 = (march(pilot.pick, h, m) for m in (4.0, 2.0))
    shadow_error = pilot.error(shadow4, shadow2, fine, scale2, shadow_order)
    scale = largest_shadow_scale if shadow_error == 0 else (budget / shadow_error) ** (1.0 / float(shadow_order))
    return step, float(min(max(scale, MIN_SHADOW_SCALE), largest_shadow_scale))


def _spread(index: Tensor, n: int) -> Tensor:
    """At most ``n`` entries of ``index``, evenly spread."""
    return index[torch.linspace(0, index.numel() - 1, min(n, index.numel())).round().long()]


def _mean_square(values: Tensor) -> float:
    return float(values.double().pow(2).mean())


def _meets_box(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tensor:
    """bool `(R,)`: whether each ray meets the box ahead of its origin."""
    from ..ops import ray_box_intersect

    t_near, t_far = ray_box_intersect(origins, directions, bounds)
    return t_far > t_near


def rule_order(rule, emission: bool) -> float:
    """The order to assume: the rule's for the optical depth, at most 2 where emission (or
    in-scattered light) is integrated (docs/physics.md)."""
    return float(min(rule.order, 2) if emission else rule.order)

