"""``render`` / ``VolumeRenderer``: rays through a medium, to radiance and transmittance.

The pipeline (docs/design.md §3), each step a function of :mod:`torchvol.march.functional`:

    clip rays to the box -> place the intervals that touch occupied cells, up to early
    termination (:mod:`torchvol.march.placement`) -> look up the medium -> light (single
    scattering, :mod:`torchvol.march.scattering`) -> integrate (:mod:`torchvol.march.quadrature`)
    -> add the background

run per chunk of rays by :func:`torchvol.march.integrate.integrate_rays`. Skipping only drops
intervals where the medium is exactly 0, so the answer is that of marching every step.
Early termination drops what lies behind a point where a lower bound of the
transmittance is below ``stop_transmittance``; the radiance error this admits is at most
``stop_transmittance`` times the radiance that could arrive from behind that point
(background plus emission), and the transmittance error at most ``stop_transmittance``.
Rays that miss the box get no samples and T = 1.
"""
import functools
from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor, nn

from ..core.checks import check_positive_number
from ..core.grid import preparing_fields, reuse_prepared_fields
from ..core.lights import Light
from ..core.medium import Medium, scatters
from ..core.phase import PhaseFunction
from ..core.policy import DEFAULT_POLICY, PlacementPolicy
from ..core.rays import Rays
from ..ops import ray_box_intersect
from ..ops.rules import QuadratureRule, as_rule
from .checks import check_lights, check_medium_and_rays, flat_background, scene_channels
from .integrate import integrate_rays
from .scattering import InScattering, check_shadow
from .settings import DEFAULT_MAX_SAMPLES, DEFAULT_STOP_TRANSMITTANCE, MarchSettings
from .tolerance import ToleranceSteps, check_tolerance, choose_steps
from .tracking import MajorantGrid

__all__ = [
    "render",
    "tolerance_step",
    "tolerance_steps",
    "ToleranceSteps",
    "VolumeRenderer",
    "RenderOutput",
    "DEFAULT_MAX_SAMPLES",
    "DEFAULT_STOP_TRANSMITTANCE",
]


class RenderOutput(NamedTuple):
    """What :func:`render` returns for rays of batch shape `(...)`.

    Attributes:
        radiance: `(..., C)` radiance reaching the ray origin, background included.
        transmittance: `(...)` T = exp(-τ) through the whole volume.
        optical_depth: `(...)` τ = ∫ σ_t along the ray inside the box.
        depth: `(...)` expected distance of the first interaction, Σ_k w_k t_k with
            w_k the interaction probability of interval k and t_k its midpoint
            (not normalised: divide by ``opacity`` for the depth of opaque matter).
    """

    radiance: Tensor
    transmittance: Tensor
    optical_depth: Tensor
    depth: Tensor

    @property
    def opacity(self) -> Tensor:
        """`(...)` 1 - T, computed as -expm1(-τ) (accurate for thin media)."""
        return -torch.expm1(-self.optical_depth)


def _prepared_under_tolerance(render_fn):
    """``render`` with ``tolerance=`` runs within :func:`~torchvol.reuse_prepared_fields`: its pilot
    marches and the answer share one channels-last copy of the fields."""

    @functools.wraps(render_fn)
    def wrapper(*args, tolerance=None, **kwargs):
        if tolerance is None or preparing_fields():
            return render_fn(*args, tolerance=tolerance, **kwargs)
        with reuse_prepared_fields():
            return render_fn(*args, tolerance=tolerance, **kwargs)

    return wrapper


@_prepared_under_tolerance
def render(
    grid: Medium,
    rays: Rays,
    step_size: float = 0.01,
    lights: Sequence[Light] = (),
    phase: Optional[PhaseFunction] = None,
    background: Union[Tensor, float, Sequence[float], None] = None,
    *,
    quadrature: "str | QuadratureRule" = "midpoint",
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
    majorant: Optional[MajorantGrid] = None,
    shadow: "str | Sequence[str]" = "auto",
    shadow_step: Optional[float] = None,
    light_volume_spacing: Optional[float] = None,
    validate: bool = True,
    policy: PlacementPolicy = DEFAULT_POLICY,
    tolerance: Optional[float] = None,
) -> RenderOutput:
    """Render rays through a medium: absorption, emission, single scattering and background.

    Solves (docs/physics.md (3)–(5), with the incident light from the lights)
    ``L = T(0, d) L_bg + ∫_0^d T(0, s) L_s(s) ds``, ``L_s = L_e + σ_s Σ p E T_light``,
    with the rays clipped to the grid's box. Single scattering is computed only
    when there are lights and the albedo is non-zero; otherwise none of its cost
    is paid. Differentiable with respect to every tensor of ``grid`` (through the
    camera and the shadow paths), the lights' power, the phase parameter, the
    background, and the ray origins and directions (sample placement itself is
    not differentiated).

    Args:
        grid: the medium: a :class:`DenseGrid`, or any :class:`~torchvol.Medium` (an object
            with ``bounds``, ``channels``, ``emission_mode`` and ``sample(points,
            directions)``; one without ``bounds_grid`` is marched without skipping unless
            ``majorant`` is an :class:`OccupancyGrid` of it).
        rays: rays of batch shape `(...)`.
        step_size: interval length in world units, > 0. Homogeneous media are exact at
            any step; otherwise the error falls as step² (midpoint, trapezoid; Simpson: the
            transmittance as step⁴, the emitted radiance as step²).
        lights: :class:`DirectionalLight` / :class:`PointLight` sources for single scattering.
        phase: phase function (:class:`Isotropic` if None).
        background: radiance entering from behind: a number, `(C,)` or `(..., C)`;
            None for black.
        quadrature: ``"midpoint"`` (default), ``"trapezoid"``, ``"simpson"`` or ``"left"``, or
            any :class:`~torchvol.ops.rules.QuadratureRule` (see :mod:`torchvol.ops.rules`).
        max_samples: at most this many field lookups per chunk of rays; lower it
            to save memory. It bounds the backward's memory too: a march of several
            chunks marches each again in the backward (``policy.recompute_chunks_in_backward``)
            instead of keeping every chunk's intermediates (all but the first and the last),
            so forward+backward memory is three chunks' plus per-ray state at any number of
            rays. Default :data:`DEFAULT_MAX_SAMPLES`.
        skip_empty: drop the intervals in coarse cells where the field is exactly 0
            (when at least ``policy.skip_min_empty_fraction`` = 10 % of the cells are empty,
            ``policy.skip_min_empty_fraction_with_gradient`` = 80 % where the skipped
            intervals' gradients are restored; with fewer, skipping costs more than it saves
            and every step is marched).
            Neither values nor gradients change: the skipped intervals' derivatives
            (not 0: raising a zero density dims what lies behind) are restored in the
            backward without looking anything up (:mod:`torchvol.march.skipped`), so a grid of
            zeros gets the full march's gradient. Skipping that drops gradients is an
            opt-in by name: pass an :class:`OccupancyGrid` as ``majorant``.
        stop_transmittance: stop a ray once a lower bound of its transmittance is
            below this ε (0 never stops); the radiance error is at most ε times
            the radiance that could arrive from behind the stop, the transmittance
            error at most ε. Gradients are bounded alike: per ray of length ℓ in the
            box and per channel, the L1 norm over grid values of the error of ∂L/∂σ is
            at most 2 ε ℓ (L_bg + ℓ max L_s + max ∂L_s/∂σ), of ∂L/∂L_e at most ε ℓ, of
            ∂T/∂σ at most 2 ε ℓ (docs/physics.md; ``tests/march/test_skipped.py`` checks it).
            Default :data:`DEFAULT_STOP_TRANSMITTANCE`. Applies to shadow rays too.
        majorant: a :class:`MajorantGrid` of ``grid`` to reuse across renders of an
            unchanged grid (it is rebuilt here if the grid's density or emission changed
            since: a new tensor, or the same one modified in place); or an
            :class:`OccupancyGrid` the training loop owns (its empty cells are treated as
            empty and get no gradient). By default one is built for each call (a pooling
            pass over the density, small next to the march).
        shadow: how shadow transmittance is computed, one of ``"auto"``, ``"exact"``,
            ``"volume"`` (see :mod:`torchvol.march.scattering`), or a sequence of them, one per light.
        shadow_step: step of shadow rays (default ``step_size``).
        light_volume_spacing: lattice spacing of light transmittance volumes, world
            units (default: the grid's smallest cell, or 1/64 of the box's smallest
            side if finer, but not below the shadow step).
        validate: check that ``background`` is finite (reads it); pass ``False`` in
            validated hot loops. Non-finite values that get past validation (here or with
            ``DenseGrid(..., validate=False)``) propagate: a NaN density or emission makes
            the radiance of every ray that crosses it NaN, never a silent 0.
        policy: the march's tuning constants (:class:`~torchvol.march.placement.PlacementPolicy`):
            when skipping, fusing and ray reordering pay; time only.
        tolerance: the relative RMS radiance error ε the caller accepts, instead of a step:
            ``step_size`` is then ignored and the step chosen from pilot marches of a few
            rays (:mod:`torchvol.march.tolerance`; :func:`tolerance_steps` gives the same steps without
            rendering). With lights, the shadows get a resolution of their own (shadow step and
            light-volume spacing, each light's shadow method decided first), unless
            ``shadow_step`` or ``light_volume_spacing`` is given: then shadow rays take the given
            step (or the camera's), light volumes the given spacing (or the default).

    Returns:
        :class:`RenderOutput` with radiance `(..., C)` (C from emission, albedo,
        lights or background, else 1), transmittance, optical_depth and depth `(...)`.

    Example:
        >>> from torchvol import DenseGrid
        >>> grid = DenseGrid(torch.full((8, 8, 8), 2.0), [[-1.0, -1, -1], [1, 1, 1]])
        >>> rays = Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]))
        >>> out = render(grid, rays, step_size=0.3, background=1.0)
        >>> torch.allclose(out.transmittance, torch.exp(torch.tensor([-4.0])))
        True
    """
    check_medium_and_rays(grid, rays)
    march = MarchSettings.checked(step_size, quadrature, max_samples, skip_empty, stop_transmittance, majorant, policy)
    lights = check_lights(lights, phase)
    shadow = check_shadow(shadow, len(lights))
    shadow_step = None if shadow_step is None else check_positive_number("shadow_step", shadow_step)
    if light_volume_spacing is not None:
        light_volume_spacing = check_positive_number("light_volume_spacing", light_volume_spacing)
    batch = rays.shape
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    scattering = bool(lights) and scatters(grid)
    channels = scene_channels(grid, lights, scattering)
    background = flat_background(background, batch, rays.origins, channels, validate)
    n_channels = channels or (background.shape[-1] if background is not None else 1)

    if tolerance is not None:  # the steps from pilot marches (torchvol.march.tolerance)
        chosen = choose_steps(grid, origins, directions, tolerance, scattering, background, dict(
            lights=lights, phase=phase, quadrature=quadrature, max_samples=max_samples, skip_empty=skip_empty,
            stop_transmittance=stop_transmittance, majorant=majorant, shadow=shadow, shadow_step=shadow_step,
            light_volume_spacing=light_volume_spacing, validate=False, policy=policy), render)
        march = march.replace(step=chosen.step)
        if scattering:
            shadow_step, light_volume_spacing, shadow = chosen.shadow_step, chosen.light_volume_spacing, chosen.shadow
    scatter, clipped = None, None
    if scattering:  # the lights' in-scattered radiance at the camera's nodes
        shadow_march = march if shadow_step is None else march.replace(step=shadow_step)
        clipped = t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
        camera_samples = int(torch.ceil((t_far - t_near) / march.step).sum()) * march.rule.size
        scatter = InScattering(grid, lights, phase, _shadow_march(grid, shadow_march), shadow, camera_samples,
                               shadow_march.step, light_volume_spacing)
    emitted, optical_depth, depth = integrate_rays(grid, origins, directions, march, emission=grid.channels is not None,
                                                   scatter=scatter, clipped=clipped)
    if emitted is None:
        emitted = origins.new_zeros(origins.shape[0], n_channels)
    emitted = emitted.expand(-1, n_channels)
    transmittance = torch.exp(-optical_depth)
    radiance = emitted if background is None else emitted + transmittance[:, None] * background
    return RenderOutput(
        radiance.reshape(*batch, n_channels),
        transmittance.reshape(batch),
        optical_depth.reshape(batch),
        depth.reshape(batch),
    )


def _shadow_march(grid, settings: MarchSettings):
    """``(points (P, 3), directions to the light (P, 3), distance (P,)) -> τ (P,)``: shadow rays."""

    def shadow_optical_depth(points: Tensor, towards_light: Tensor, distance: Tensor) -> Tensor:
        return integrate_rays(grid, points, towards_light, settings, emission=False, t_max=distance,
                              optical_depth_only=True)[1]

    return shadow_optical_depth


def tolerance_steps(
    grid: Medium, rays: Rays, tolerance: float, lights: Sequence[Light] = (), phase: Optional[PhaseFunction] = None,
    background: Union[Tensor, float, Sequence[float], None] = None, **settings,
) -> ToleranceSteps:
    """The steps ``render(grid, rays, lights=lights, phase=phase, background=background,
    tolerance=tolerance, **settings)`` marches with (deterministic: the same arguments give the
    same steps; see :mod:`torchvol.march.tolerance`): ``render(grid, rays, s.step, lights, phase,
    background, shadow_step=s.shadow_step, light_volume_spacing=s.light_volume_spacing,
    shadow=s.shadow, **settings)`` is the same render.

    Example:
        >>> from torchvol import DenseGrid, DirectionalLight
        >>> grid = DenseGrid(torch.full((4, 4, 4), 2.0), [[-1.0, -1, -1], [1, 1, 1]], albedo=0.5)
        >>> rays = Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]))
        >>> tolerance_steps(grid, rays, 1e-3).step  # a homogeneous medium is exact at any step: the largest
        0.5
        >>> sun = DirectionalLight([0.0, 1, 0], 1.0)
        >>> tolerance_steps(grid, rays, 1e-3, lights=[sun]).shadow  # one ray: its shadow rays cost less than a lattice
        ('exact',)
        >>> many = Rays(torch.tensor([[0.0, 0, -3]]).expand(256, 3), torch.tensor([[0.0, 0, 1]]).expand(256, 3))
        >>> tolerance_steps(grid, many, 1e-3, lights=[sun]).shadow
        ('volume',)
    """
    check_medium_and_rays(grid, rays)
    as_rule(settings.get("quadrature", "midpoint"))  # (ValueError for an unknown rule)
    lights = check_lights(lights, phase)
    settings["shadow"] = check_shadow(settings.get("shadow", "auto"), len(lights))
    scattering = bool(lights) and scatters(grid)
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    flat = flat_background(background, rays.shape, rays.origins, scene_channels(grid, lights, scattering))
    settings = dict(settings, lights=lights, phase=phase, validate=False)
    with reuse_prepared_fields():
        return choose_steps(grid, origins, directions, tolerance, scattering, flat, settings, render)


def tolerance_step(
    grid: Medium, rays: Rays, tolerance: float, lights: Sequence[Light] = (), phase: Optional[PhaseFunction] = None,
    background: Union[Tensor, float, Sequence[float], None] = None, **settings,
) -> float:
    """The camera step ``render(grid, rays, lights=lights, phase=phase, background=background,
    tolerance=tolerance, **settings)`` marches with: :func:`tolerance_steps`'s ``step``.

    Example:
        >>> from torchvol import DenseGrid
        >>> grid = DenseGrid(torch.full((4, 4, 4), 2.0), [[-1.0, -1, -1], [1, 1, 1]])
        >>> rays = Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]))
        >>> tolerance_step(grid, rays, 1e-3)  # a homogeneous medium is exact at any step: the largest
        0.5
    """
    return tolerance_steps(grid, rays, tolerance, lights, phase, background, **settings).step


class VolumeRenderer(nn.Module):
    """The ``nn.Module`` twin of :func:`render`: holds the settings, renders in ``forward``.

    Args:
        step_size, quadrature, max_samples, skip_empty, stop_transmittance, shadow,
            shadow_step, policy, tolerance, light_volume_spacing: see :func:`render`.
        background: default background radiance (see :func:`render`); a
            ``forward`` argument overrides it.

    Example:
        >>> renderer = VolumeRenderer(step_size=0.05)
        >>> from torchvol import DenseGrid
        >>> grid = DenseGrid(torch.ones(4, 4, 4), [[0.0, 0, 0], [1, 1, 1]])
        >>> renderer(grid, Rays(torch.tensor([[0.5, 0.5, -1]]), torch.tensor([[0.0, 0, 1]]))).transmittance
        tensor([0.3679])
    """

    def __init__(
        self,
        step_size: float = 0.01,
        quadrature: str = "midpoint",
        max_samples: int = DEFAULT_MAX_SAMPLES,
        background: Union[Tensor, float, Sequence[float], None] = None,
        skip_empty: bool = True,
        stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
        shadow: str = "auto",
        shadow_step: Optional[float] = None,
        policy: PlacementPolicy = DEFAULT_POLICY,
        tolerance: Optional[float] = None,
        light_volume_spacing: Optional[float] = None,
    ):
        super().__init__()
        self.tolerance = None if tolerance is None else check_tolerance(tolerance)
        self.light_volume_spacing = light_volume_spacing
        self.shadow = check_shadow(shadow, 0) if isinstance(shadow, str) else tuple(shadow)
        self.shadow_step = shadow_step
        self.step_size = MarchSettings.checked(step_size, quadrature, max_samples, skip_empty, stop_transmittance,
                                               policy=policy).step
        self.policy = policy
        self.quadrature = quadrature
        self.max_samples = max_samples
        self.background = background
        self.skip_empty = skip_empty
        self.stop_transmittance = stop_transmittance

    def forward(
        self, grid: Medium, rays: Rays, lights: Sequence = (), phase=None, background=None,
        majorant: Optional[MajorantGrid] = None,
    ) -> RenderOutput:
        return render(
            grid,
            rays,
            self.step_size,
            lights,
            phase,
            self.background if background is None else background,
            quadrature=self.quadrature,
            max_samples=self.max_samples,
            skip_empty=self.skip_empty,
            stop_transmittance=self.stop_transmittance,
            majorant=majorant,
            shadow=self.shadow,
            shadow_step=self.shadow_step,
            policy=self.policy,
            tolerance=self.tolerance,
            light_volume_spacing=self.light_volume_spacing,
        )

    def extra_repr(self) -> str:
        return (
            f"step_size={self.step_size}, quadrature={self.quadrature!r}, max_samples={self.max_samples}, "
            f"skip_empty={self.skip_empty}, stop_transmittance={self.stop_transmittance}, shadow={self.shadow!r}"
            + ("" if self.tolerance is None else f", tolerance={self.tolerance}")
        )
