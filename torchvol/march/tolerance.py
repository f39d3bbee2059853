"""Steps from a stated error: ``render(..., tolerance=ε)`` and :func:`step_for_tolerance`.

The caller states the error it accepts instead of a step: ε is the relative RMS error of the
batch — the RMS over rays (and channels) of the radiance error, divided by the RMS of the
converged radiance (for ``transmittance``, the same of T). The step is chosen by Richardson
extrapolation on a pilot subset of the rays (at most ``policy.tolerance_pilot_rays``, spread over the
batch), coarse to fine: they are marched at three steps h, h/2, h/4 (h = ``policy.tolerance_start_cells`` cells of a voxel medium,
else as many 1/32 of the box), the error at the finest step f is estimated from the last two
(``e ≈ ‖L(2f) − L(f)‖ / (2^p − 1)`` with p the rule's order for what is measured: the optical
depth's for the transmittance, at most 2 for radiance with emission or lights, docs/physics.md),
and the step follows from the error's power law, ``h* = f (ε / e)^(1/p)``. While h* lies below f/2
(it would be extrapolated far down) or the changes shrink by less than half the rate p predicts
(not yet asymptotic), one more march at f/2 refines it, down to a quarter cell. A homogeneous
medium (e = 0 to rounding) gets the largest step the model allows. Rays that miss the box have no
error but count in the batch's RMS with the value they have without a march (the background,
T = 1). The pilot costs three marches of its rays at 4, 2 and 1 cells where ε needs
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
import math
from typing import Callable, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ..core.medium import finest_cell
from ..core.policy import DEFAULT_POLICY, PlacementPolicy
from ..core.rays import Rays
from ..ops import ray_box_intersect
from ..ops.rules import as_rule
from .scattering import InScattering, LightSpaceVolume, default_volume_spacing

__all__ = ["step_for_tolerance", "steps_for_tolerance", "choose_steps", "ToleranceSteps", "pilot_step", "rule_order",
           "relative_rms", "check_tolerance"]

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


def pilot_step(medium, largest: bool = False, policy: PlacementPolicy = DEFAULT_POLICY) -> float:
    """The pilot's unit step h: one cell of a voxel medium, else 1/32 of the box's longest side
    (``largest``: the largest step any tolerance gets, ``policy.tolerance_max_step_fraction`` of that side)."""
    extent = float((medium.bounds.detach()[1] - medium.bounds.detach()[0]).max())
    if largest:
        return policy.tolerance_max_step_fraction * extent
    cell = finest_cell(medium)
    return cell if cell is not None else extent / 32


class _Pilot:
    """The pilot of a batch: its steps (from ``tolerance_start_cells`` cells of a voxel medium, or as many
    1/32 of the box, down to a quarter of that unit), the largest step, the rays it marches
    (``pick``, spread over those that meet the box) and the batch's RMS of the values (from the
    finest values of ``pick`` and a few rays that miss)."""

    def __init__(self, medium, origins: Tensor, directions: Tensor, policy: PlacementPolicy):
        bounds = medium.bounds.detach()
        self.extent = float((bounds[1] - bounds[0]).max())
        unit = pilot_step(medium)
        self.largest = pilot_step(medium, largest=True, policy=policy)
        self.start, self.finest = min(policy.tolerance_start_cells * unit, self.largest), unit / 4
        self.rays = policy.tolerance_pilot_rays
        # Rays that meet the box, evenly spread (deterministic); those that miss have no error
        # but count in the batch's RMS, so a few of them give their share of the scale.
        meets = _meets_box(origins, directions, bounds)
        hit = torch.nonzero(meets).reshape(-1)
        self.pick = None if hit.numel() == 0 else _spread(hit, self.rays)
        self.miss = torch.nonzero(~meets).reshape(-1)
        self.hit_share = hit.numel() / max(meets.numel(), 1)

    def miss_scale2(self, march_miss: Callable[[Tensor], Tensor]) -> float:
        """The share of the rays that miss the box in the batch's mean square value."""
        if not self.miss.numel():
            return 0.0
        return (1 - self.hit_share) * _mean_square(march_miss(_spread(self.miss, self.rays)))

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
    policy: PlacementPolicy = DEFAULT_POLICY,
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
        policy: the pilot's constants (``tolerance_*``).

    Returns:
        The step (world units), deterministic for the same arguments.
    """
    pilot = _Pilot(medium, origins, directions, policy)
    if pilot.pick is None:
        return pilot.largest
    miss_values = miss if miss is not None else (lambda rays: march(rays, pilot.start))
    step, _, _, _ = pilot.converge(lambda h: march(pilot.pick, h), pilot.miss_scale2(miss_values),
                                   policy.tolerance_safety * tolerance, order)
    return step


@torch.no_grad()
def steps_for_tolerance(
    medium, origins: Tensor, directions: Tensor, tolerance: float, order: float, shadow_order: float,
    march: Callable[[Tensor, float, float], Tensor], largest_shadow_scale: float = math.inf,
    miss: Optional[Callable[[Tensor], Tensor]] = None, policy: PlacementPolicy = DEFAULT_POLICY,
) -> Tuple[float, float]:
    """The camera step and the shadow resolution at which ``march`` reaches relative RMS error
    ``tolerance`` on these rays, each pass with ε/√2 (see the module).

    Args:
        medium, origins, directions, tolerance: as :func:`step_for_tolerance`.
        order, shadow_order: the convergence orders in the camera step and in the shadow resolution.
        march: ``(ray indices, step, shadow scale m) -> radiance`` with the shadows at m times the
            pilot's finest shadow resolution (m = 1, 2, 4 here).
        largest_shadow_scale: the largest m to return.
        miss, policy: as :func:`step_for_tolerance`'s.

    Returns:
        (step, m): the camera step and the shadow scale to render with.
    """
    pilot = _Pilot(medium, origins, directions, policy)
    if pilot.pick is None:
        return pilot.largest, min(largest_shadow_scale, pilot.largest / pilot.finest)
    budget = policy.tolerance_safety * tolerance / math.sqrt(2.0)
    miss_values = miss if miss is not None else (lambda rays: march(rays, pilot.start, 1.0))
    step, h, fine, scale2 = pilot.converge(lambda h: march(pilot.pick, h, 1.0), pilot.miss_scale2(miss_values),
                                           budget, order)
    shadow4, shadow2 = (march(pilot.pick, h, m) for m in (4.0, 2.0))
    shadow_error = pilot.error(shadow4, shadow2, fine, scale2, shadow_order)
    scale = largest_shadow_scale if shadow_error == 0 else (budget / shadow_error) ** (1.0 / float(shadow_order))
    return step, float(min(max(scale, policy.tolerance_min_shadow_scale), largest_shadow_scale))


def _spread(index: Tensor, n: int) -> Tensor:
    """At most ``n`` entries of ``index``, evenly spread."""
    return index[torch.linspace(0, index.numel() - 1, min(n, index.numel())).round().long()]


def _mean_square(values: Tensor) -> float:
    return float(values.double().pow(2).mean())


def _meets_box(origins: Tensor, directions: Tensor, bounds: Tensor) -> Tensor:
    """bool `(R,)`: whether each ray meets the box ahead of its origin."""
    t_near, t_far = ray_box_intersect(origins, directions, bounds)
    return t_far > t_near


def rule_order(rule, emission: bool) -> float:
    """The order to assume: the rule's for the optical depth, at most 2 where emission (or
    in-scattered light) is integrated (docs/physics.md)."""
    return float(min(rule.order, 2) if emission else rule.order)



class ToleranceSteps(NamedTuple):
    """What ``render(..., tolerance=ε)`` marches with (:func:`torchvol.tolerance_steps`).

    Attributes:
        step: the camera step.
        shadow_step: the step of shadow rays (None without scattering lights).
        light_volume_spacing: the spacing of light volumes (None without scattering lights).
        shadow: the shadow argument it renders with: with lights, each light's method
            (``"volume"`` or ``"exact"``) where the shadows got a resolution of their own, else
            as given.
    """

    step: float
    shadow_step: Optional[float] = None
    light_volume_spacing: Optional[float] = None
    shadow: "str | tuple" = "auto"


def choose_steps(grid, origins: Tensor, directions: Tensor, tolerance: float, scattering: bool,
                 background: Optional[Tensor], settings: dict, render) -> ToleranceSteps:
    """The steps of ``render(..., tolerance=)`` for flat rays `(R, 3)`: :func:`step_for_tolerance`,
    or, with scattering lights and neither ``shadow_step`` nor ``light_volume_spacing`` in
    ``settings``, :func:`steps_for_tolerance`.

    Args:
        scattering: whether the scene scatters light (lights and a non-zero albedo).
        background: `(R, C)` flat background or None.
        settings: ``render``'s keyword arguments but the step and the background (``lights``,
            ``shadow`` and ``policy`` among them).
        render: :func:`torchvol.render`, which the pilot marches call.
    """
    epsilon = check_tolerance(tolerance)
    policy = settings.get("policy", DEFAULT_POLICY)
    rule = as_rule(settings.get("quadrature", "midpoint"))
    order = rule_order(rule, emission=grid.channels is not None or scattering)

    def pilot(index: Tensor, step: float, **shadows) -> Tensor:
        rays = Rays(origins[index], directions[index], validate=False)
        return render(grid, rays, step, background=None if background is None else background[index],
                      **dict(settings, **shadows)).radiance

    def miss(index: Tensor) -> Tensor:  # (rays that miss the box see the background)
        return origins.new_zeros(len(index), 1) if background is None else background[index]

    given_step, given_spacing = settings.get("shadow_step"), settings.get("light_volume_spacing")
    if not scattering or given_step is not None or given_spacing is not None:
        step = step_for_tolerance(grid, origins, directions, epsilon, order, pilot, miss, policy)
        if not scattering:
            return ToleranceSteps(step, shadow=settings["shadow"])
        shadow_step = step if given_step is None else given_step
        spacing = default_volume_spacing(grid, shadow_step) if given_spacing is None else given_spacing
        return ToleranceSteps(step, shadow_step, spacing, settings["shadow"])
    # Each light's method, for the whole batch at the pilot's first step, is held throughout.
    lights, h = settings["lights"], pilot_step(grid)
    t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
    camera_samples = int(torch.ceil((t_far - t_near).clamp_min(0) / h).sum()) * rule.size
    modes = InScattering.resolve_modes(grid, lights, settings["shadow"], camera_samples, h,
                                       default_volume_spacing(grid, h))
    base_step = h / 4  # the pilot's finest shadow resolution: shadow rays at h / 4, volumes at their default
    base_spacing = default_volume_spacing(grid, base_step)
    # ... coarser where a light's lattice would have more than tolerance_pilot_volume_nodes nodes.
    nodes = [LightSpaceVolume(grid, light, base_spacing).nodes for light, mode in zip(lights, modes) if mode == "volume"]
    if nodes and max(nodes) > policy.tolerance_pilot_volume_nodes:
        base_spacing *= (max(nodes) / policy.tolerance_pilot_volume_nodes) ** (1 / 3)
    shadow_order = 2.0 if "volume" in modes else float(rule.order)  # (trilinear τ: second order)
    largest = pilot_step(grid, largest=True, policy=policy)

    def march(index: Tensor, step: float, scale: float) -> Tensor:
        return pilot(index, step, shadow=modes, shadow_step=scale * base_step,
                     light_volume_spacing=scale * base_spacing)

    step, scale = steps_for_tolerance(grid, origins, directions, epsilon, order, shadow_order, march,
                                      largest / max(base_step, base_spacing), miss, policy)
    return ToleranceSteps(step, scale * base_step, scale * base_spacing, modes)
