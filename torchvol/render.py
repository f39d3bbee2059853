"""``render`` / ``VolumeRenderer``: rays through a medium, to radiance and transmittance.

The pipeline, one call per arrow of DESIGN.md §4:

    clip rays to the box  ->  place intervals  ->  look up fields  ->  integrate  ->  add background

Rays that miss the box are dropped before any sample is placed (they cost
nothing and get T = 1); the rest are marched in chunks of at most
``max_samples`` field lookups, so batches larger than memory allows at once work.
"""
import math
from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor, nn

from ._checks import as_floating_tensor, check_positive_number, check_same_float_dtype
from .grid import DenseGrid
from .ops import ray_box_intersect
from .quadrature import QUADRATURES, composite, interval_means, place_intervals
from .rays import Rays

__all__ = ["render", "VolumeRenderer", "RenderOutput", "DEFAULT_MAX_SAMPLES", "integrate_rays"]

#: Default cap on field lookups per chunk (about 2**22): with 4 channels in
#: float32, each chunk's intermediates take a few hundred MB with autograd.
DEFAULT_MAX_SAMPLES = 1 << 22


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


def _background(background, batch_shape: torch.Size, like: Tensor, channels: Optional[int]) -> Optional[Tensor]:
    """Background radiance (a number, `(C,)` or `(..., C)`) broadcast to `(R, C)`, or None."""
    if background is None:
        return None
    background = as_floating_tensor("background", background, like=like)
    check_same_float_dtype(("rays", "background"), (like, background))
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
    """TypeError unless ``grid`` is a medium and ``rays`` are Rays of its dtype and device."""
    if not isinstance(grid, DenseGrid) and not (hasattr(grid, "sampler") and hasattr(grid, "bounds")):
        raise TypeError(
            f"grid must be a torchvol.DenseGrid (or provide .bounds, .sampler(), .emission_mode, .channels), "
            f"got {type(grid).__name__}"
        )
    if not isinstance(rays, Rays):
        raise TypeError(f"rays must be a torchvol.Rays, got {type(rays).__name__}")
    check_same_float_dtype(("grid.bounds", "rays.origins"), (grid.bounds, rays.origins))


def check_march_settings(step_size, quadrature: str, max_samples) -> float:
    """Validate the marching settings shared by render and transmittance; returns the step."""
    step = check_positive_number("step_size", step_size)
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
    if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
        raise ValueError(f"max_samples must be an int >= 1, got {max_samples!r}")
    return step


def _march(sample, emission_mode: str, origins: Tensor, directions: Tensor, t_near: Tensor, path_length: Tensor,
           step: float, quadrature: str, max_samples: int):
    """Integrate along flat rays `(R, 3)` that hit the box, entering at ``t_near`` for ``path_length``.

    Returns (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)`).
    """
    n_intervals = max(1, int(math.ceil(float(path_length.max()) / step)))
    rays_per_chunk = max(1, max_samples // (n_intervals + 1))
    emitted, optical_depth, depth = [], [], []
    for lo in range(0, origins.shape[0], rays_per_chunk):
        sl = slice(lo, lo + rays_per_chunk)
        intervals = place_intervals(path_length[sl], step, quadrature)
        # Positions relative to the box entry (DESIGN.md §6): entry + s * direction.
        entry = origins[sl] + t_near[sl, None] * directions[sl]
        points = entry[:, None, :] + intervals.nodes[..., None] * directions[sl, None, :]
        density, emission = sample(points.reshape(-1, 3))
        n_rays, n_nodes = intervals.nodes.shape
        density = interval_means(density.reshape(n_rays, n_nodes), quadrature)
        if emission is not None:
            emission = interval_means(emission.reshape(n_rays, n_nodes, -1), quadrature)
        result = composite(density, intervals.length, emission, emission_mode)
        midpoints = t_near[sl, None] + intervals.start + 0.5 * intervals.length
        emitted.append(result.emitted)
        optical_depth.append(result.optical_depth)
        depth.append((result.weights * midpoints).sum(dim=1))
    emitted = None if emitted[0] is None else torch.cat(emitted)
    return emitted, torch.cat(optical_depth), torch.cat(depth)


def integrate_rays(grid, origins: Tensor, directions: Tensor, step: float, quadrature: str, max_samples: int,
                   emission: bool):
    """Clip flat rays `(R, 3)` to the box, march those that hit, and scatter back.

    Rays that miss get zero optical depth, emission and depth without any sample.

    Returns:
        (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)`).
    """
    t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
    hit = torch.nonzero(t_far > t_near).squeeze(1)
    optical_depth = origins.new_zeros(origins.shape[0])
    depth = origins.new_zeros(origins.shape[0])
    emitted = origins.new_zeros(origins.shape[0], grid.channels) if emission else None
    if hit.numel():
        e_hit, tau_hit, depth_hit = _march(
            grid.sampler(emission=emission), getattr(grid, "emission_mode", "source"), origins[hit],
            directions[hit], t_near[hit], (t_far - t_near)[hit], step, quadrature, max_samples,
        )
        optical_depth = optical_depth.index_copy(0, hit, tau_hit)
        depth = depth.index_copy(0, hit, depth_hit)
        if emitted is not None:
            emitted = emitted.index_copy(0, hit, e_hit)
    return emitted, optical_depth, depth


def render(
    grid: DenseGrid,
    rays: Rays,
    step_size: float = 0.01,
    lights: Sequence = (),
    phase=None,
    background: Union[Tensor, float, Sequence[float], None] = None,
    *,
    quadrature: str = "midpoint",
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> RenderOutput:
    """Render rays through a medium: absorption, emission and background.

    Solves the absorption–emission equation (seed eq. 二.9/二.10):
    ``L = T(0, d) L_bg + ∫_0^d T(0, s) L_e(s) ds``, with the rays clipped to the
    grid's box. Differentiable with respect to every tensor of ``grid``, the
    background, and the ray origins and directions (the sample placement itself
    is not differentiated).

    Args:
        grid: the medium (a :class:`DenseGrid`).
        rays: rays of batch shape `(...)`.
        step_size: interval length in world units, > 0. Homogeneous media are exact at
            any step; otherwise the error falls as step² (midpoint, trapezoid).
        lights: light sources for single scattering (not yet supported: must be empty).
        phase: phase function for single scattering (not yet supported: must be None).
        background: radiance entering from behind: a number, `(C,)` or `(..., C)`;
            None for black.
        quadrature: ``"midpoint"`` (default), ``"trapezoid"`` or ``"left"``
            (see :mod:`torchvol.quadrature`).
        max_samples: at most this many field lookups per chunk of rays; lower it
            to save memory. Default :data:`DEFAULT_MAX_SAMPLES`.

    Returns:
        :class:`RenderOutput` with radiance `(..., C)` (C = emission channels, else
        background channels, else 1), transmittance, optical_depth and depth `(...)`.

    Example:
        >>> grid = DenseGrid(torch.full((8, 8, 8), 2.0), [[-1.0, -1, -1], [1, 1, 1]])
        >>> rays = Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]))
        >>> out = render(grid, rays, step_size=0.3, background=1.0)
        >>> torch.allclose(out.transmittance, torch.exp(torch.tensor([-4.0])))
        True
    """
    check_grid_and_rays(grid, rays)
    step = check_march_settings(step_size, quadrature, max_samples)
    if len(tuple(lights)) or phase is not None:
        raise NotImplementedError("single scattering (lights, phase) is not implemented yet")

    batch = rays.shape
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    channels = getattr(grid, "channels", None)
    background = _background(background, batch, rays.origins, channels)
    n_channels = channels or (background.shape[-1] if background is not None else 1)
    emitted, optical_depth, depth = integrate_rays(
        grid, origins, directions, step, quadrature, max_samples, emission=channels is not None
    )
    if emitted is None:
        emitted = origins.new_zeros(origins.shape[0], n_channels)
    transmittance = torch.exp(-optical_depth)
    radiance = emitted if background is None else emitted + transmittance[:, None] * background
    return RenderOutput(
        radiance.reshape(*batch, n_channels),
        transmittance.reshape(batch),
        optical_depth.reshape(batch),
        depth.reshape(batch),
    )


class VolumeRenderer(nn.Module):
    """The ``nn.Module`` twin of :func:`render`: holds the settings, renders in ``forward``.

    Args:
        step_size: see :func:`render`.
        quadrature: see :func:`render`.
        max_samples: see :func:`render`.
        background: default background radiance (see :func:`render`); a
            ``forward`` argument overrides it.

    Example:
        >>> renderer = VolumeRenderer(step_size=0.05)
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
    ):
        super().__init__()
        self.step_size = check_march_settings(step_size, quadrature, max_samples)
        self.quadrature = quadrature
        self.max_samples = max_samples
        self.background = background

    def forward(self, grid: DenseGrid, rays: Rays, lights: Sequence = (), phase=None, background=None) -> RenderOutput:
        return render(
            grid,
            rays,
            self.step_size,
            lights,
            phase,
            self.background if background is None else background,
            quadrature=self.quadrature,
            max_samples=self.max_samples,
        )

    def extra_repr(self) -> str:
        return f"step_size={self.step_size}, quadrature={self.quadrature!r}, max_samples={self.max_samples}"
