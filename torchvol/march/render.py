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

from ..core.checks import as_floating_tensor, check_finite, check_positive_number, check_same_float_dtype
from ..core.lights import Light
from ..core.grid import preparing_fields, reuse_prepared_fields
from .integrate import DEFAULT_MAX_SAMPLES, integrate_rays
from ..core.medium import Medium, albedo_channels, check_medium, scatters
from ..ops import ray_box_intersect
from ..core.phase import PhaseFunction
from .placement import DEFAULT_POLICY, PlacementPolicy, shared_majorant
from ..ops.rules import QuadratureRule, as_rule
from ..core.rays import Rays
from .scattering import InScattering, LightSpaceVolume, check_shadow, default_volume_spacing
from .tolerance import (
    check_tolerance, pilot_policy, pilot_step, rule_order, step_for_tolerance, steps_for_tolerance,
)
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

#: Default early-termination threshold on the transmittance (0 disables it).
DEFAULT_STOP_TRANSMITTANCE = 1e-5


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


def _background(
    background, batch_shape: torch.Size, like: Tensor, channels: Optional[int], validate: bool = True
) -> Optional[Tensor]:
    """Background radiance (a number, `(C,)` or `(..., C)`) broadcast to `(R, C)`, or None;
    ValueError for NaN / inf entries where ``validate``."""
    if background is None:
        return None
    background = as_floating_tensor("background", background, like=like)
    check_same_float_dtype(("rays", "background"), (like, background))
    if validate:
        check_finite("background", background)
    background = background.reshape(1) if background.dim() == 0 else background
    n_channels = channels if channels is not None else background.shape[-1]
    try:
        return torch.broadcast_to(background, (*batch_shape, n_channels)).reshape(-1, n_channels)
    except RuntimeError:
        want = "C" if channels is None else str(channels)
        raise ValueError(
            f"background must broadcast to the ray batch shape {tuple(batch_shape)} with {want} channels: "
            f"a number, ({want},) or {(*batch_shape, want)}; got {tuple(background.shape)}"
        ) from None


def check_grid_and_rays(grid, rays) -> None:
    """TypeError unless ``grid`` is a medium (:class:`~torchvol.Medium`) and ``rays`` are Rays of its dtype."""
    check_medium(grid)
    if not isinstance(rays, Rays):
        raise TypeError(f"rays must be a torchvol.Rays, got {type(rays).__name__}")
    check_same_float_dtype(("grid.bounds", "rays.origins"), (grid.bounds, rays.origins))


def check_march_settings(
    step_size, quadrature: "str | QuadratureRule", max_samples, stop_transmittance=0.0, majorant: Optional[MajorantGrid] = None,
    policy: PlacementPolicy = DEFAULT_POLICY,
) -> float:
    """Validate the marching settings shared by render and transmittance; returns the step."""
    if not isinstance(policy, PlacementPolicy):
        raise TypeError(f"policy must be a torchvol.PlacementPolicy, got {type(policy).__name__}")
    step = check_positive_number("step_size", step_size)
    as_rule(quadrature)  # ValueError for an unknown rule
    if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
        raise ValueError(f"max_samples must be an int >= 1, got {max_samples!r}")
    if isinstance(stop_transmittance, bool) or not isinstance(stop_transmittance, (int, float)) or not (
        0 <= stop_transmittance < 1
    ):
        raise ValueError(f"stop_transmittance must be a number in [0, 1), got {stop_transmittance!r}")
    if majorant is not None and not isinstance(majorant, MajorantGrid):
        raise TypeError(f"majorant must be a torchvol.MajorantGrid or None, got {type(majorant).__name__}")
    return step


def _scene_channels(grid, lights: Sequence[Light], scattering: bool) -> Optional[int]:
    """The radiance channel count the scene implies (None if nothing sets one), or ValueError."""
    counts = {}
    if grid.channels is not None:
        counts["emission"] = grid.channels
    if scattering:
        albedo = albedo_channels(grid)
        if albedo is not None:
            counts["albedo"] = albedo
        for i, light in enumerate(lights):
            counts[f"lights[{i}]"] = light.channels
    n = max(counts.values()) if counts else None  # (no default=: torch.compile cannot trace it)
    bad = {name: c for name, c in counts.items() if c not in (1, n)}
    if bad:
        raise ValueError(f"channel counts must be 1 or one common C, got {counts}")
    return n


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
            and every step is marched; so it is, without a given ``majorant``, for marches of
            fewer samples than ``policy.small_march_samples_per_cell`` = 1/8 of the grid's cells).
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
            when skipping, the stop search and ray reordering pay; time only.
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
    check_grid_and_rays(grid, rays)
    step = check_march_settings(step_size, quadrature, max_samples, stop_transmittance, majorant, policy)
    lights = check_lights(lights, phase)
    shadow = check_shadow(shadow, len(lights))
    given_shadow_step = None if shadow_step is None else check_positive_number("shadow_step", shadow_step)

    batch = rays.shape
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    scattering = bool(lights) and scatters(grid)
    channels = _scene_channels(grid, lights, scattering)
    background = _background(background, batch, rays.origins, channels, validate)
    n_channels = channels or (background.shape[-1] if background is not None else 1)
    if tolerance is not None or scattering:  # one majorant grid for the pilot, the camera and the shadow rays
        majorant, skip_empty = shared_majorant(grid, majorant, skip_empty, stop_transmittance)
    if tolerance is not None:
        chosen = _tolerance_steps(grid, origins, directions, tolerance, quadrature, scattering, background, dict(
            lights=lights, phase=phase, quadrature=quadrature, max_samples=max_samples, skip_empty=skip_empty,
            stop_transmittance=stop_transmittance, majorant=majorant, shadow=shadow, shadow_step=given_shadow_step,
            light_volume_spacing=light_volume_spacing, validate=False, policy=policy))
        step = chosen.step
        if scattering:
            given_shadow_step, light_volume_spacing, shadow = (chosen.shadow_step, chosen.light_volume_spacing,
                                                               chosen.shadow)
    shadow_step = step if given_shadow_step is None else given_shadow_step
    scatter, clipped = None, None
    if scattering:

        def shadow_optical_depth(points: Tensor, towards_light: Tensor, distance: Tensor) -> Tensor:
            return integrate_rays(
                grid, points, towards_light, shadow_step, quadrature, False, max_samples, skip_empty,
                stop_transmittance, majorant, t_max=distance, optical_depth_only=True, policy=policy,
            )[1]

        clipped = t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
        camera_samples = int(torch.ceil((t_far - t_near) / step).sum()) * as_rule(quadrature).size
        if light_volume_spacing is not None:
            light_volume_spacing = check_positive_number("light_volume_spacing", light_volume_spacing)
        scatter = InScattering(
            grid, lights, phase, shadow_optical_depth, shadow, camera_samples, shadow_step, light_volume_spacing
        )
    emitted, optical_depth, depth = integrate_rays(
        grid, origins, directions, step, quadrature, grid.channels is not None, max_samples,
        skip_empty, stop_transmittance, majorant, scatter=scatter, clipped=clipped, policy=policy,
    )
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


class ToleranceSteps(NamedTuple):
    """What ``render(..., tolerance=ε)`` marches with (:func:`tolerance_steps`).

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
    check_grid_and_rays(grid, rays)
    quadrature = settings.get("quadrature", "midpoint")
    as_rule(quadrature)
    lights = check_lights(lights, phase)
    settings["shadow"] = check_shadow(settings.get("shadow", "auto"), len(lights))
    scattering = bool(lights) and scatters(grid)
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    flat_background = _background(background, rays.shape, rays.origins, _scene_channels(grid, lights, scattering))
    settings = dict(settings, lights=lights, phase=phase, validate=False)
    with reuse_prepared_fields():
        return _tolerance_steps(grid, origins, directions, tolerance, quadrature, scattering, flat_background,
                                settings)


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


#: The most nodes a light volume of the pilot of ``render(..., tolerance=)`` has (see ``_tolerance_steps``).
PILOT_VOLUME_NODES = 1 << 20


def _tolerance_steps(grid, origins, directions, tolerance, quadrature, scattering, background,
                     settings) -> ToleranceSteps:
    """The steps of ``render(..., tolerance=)`` (:func:`torchvol.march.tolerance.step_for_tolerance`, or with
    scattering lights and neither ``shadow_step`` nor ``light_volume_spacing`` given,
    :func:`~torchvol.march.tolerance.steps_for_tolerance`)."""
    epsilon = check_tolerance(tolerance)
    rule = as_rule(quadrature)
    order = rule_order(rule, emission=grid.channels is not None or scattering)

    # (The pilot's few rays are never reordered: a sort would cost more than their lookups save.)
    settings = dict(settings, policy=pilot_policy(settings.get("policy", DEFAULT_POLICY)))

    def pilot(index: Tensor, step: float, **shadows) -> Tensor:
        rays = Rays(origins[index], directions[index], validate=False)
        return render(grid, rays, step, background=None if background is None else background[index],
                      **dict(settings, **shadows)).radiance

    def miss(index: Tensor) -> Tensor:  # (rays that miss the box see the background)
        return origins.new_zeros(len(index), 1) if background is None else background[index]

    given_step, given_spacing = settings.get("shadow_step"), settings.get("light_volume_spacing")
    if not scattering or given_step is not None or given_spacing is not None:
        step = step_for_tolerance(grid, origins, directions, epsilon, order, pilot, miss)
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
    # ... coarser where a light's lattice would have more than PILOT_VOLUME_NODES nodes (a point
    # light's perspective lattice at one voxel's spacing: 4.3 M nodes, 0.14 s, for a 64³ grid).
    nodes = [LightSpaceVolume(grid, light, base_spacing).nodes for light, mode in zip(lights, modes) if mode == "volume"]
    if nodes and max(nodes) > PILOT_VOLUME_NODES:
        base_spacing *= (max(nodes) / PILOT_VOLUME_NODES) ** (1 / 3)
    shadow_order = 2.0 if "volume" in modes else float(rule.order)  # (trilinear τ: second order)
    largest = pilot_step(grid, largest=True)

    def march(index: Tensor, step: float, scale: float) -> Tensor:
        return pilot(index, step, shadow=modes, shadow_step=scale * base_step,
                     light_volume_spacing=scale * base_spacing)

    step, scale = steps_for_tolerance(grid, origins, directions, epsilon, order, shadow_order, march,
                                      largest / max(base_step, base_spacing), miss)
    return ToleranceSteps(step, scale * base_step, scale * base_spacing, modes)


def check_lights(lights, phase) -> list:
    """The lights as a list, or TypeError; phase must be a PhaseFunction or None."""
    if isinstance(lights, Light):
        lights = [lights]
    try:
        lights = list(lights)
    except TypeError:
        raise TypeError(f"lights must be a sequence of torchvol lights, got {type(lights).__name__}") from None
    for i, light in enumerate(lights):
        if not isinstance(light, Light):
            raise TypeError(f"lights[{i}] must be a DirectionalLight or PointLight, got {type(light).__name__}")
    if phase is not None and not isinstance(phase, PhaseFunction):
        raise TypeError(f"phase must be a torchvol phase function (Isotropic, HenyeyGreenstein, ...), got {type(phase).__name__}")
    return lights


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
        self.step_size = check_march_settings(step_size, quadrature, max_samples, stop_transmittance, policy=policy)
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
