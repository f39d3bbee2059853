"""``render`` / ``VolumeRenderer``: rays through a medium, to radiance and transmittance.

The pipeline, one call per arrow of DESIGN.md §4:

    clip rays to the box -> keep the intervals that touch occupied cells, up to
    early termination -> look up fields -> integrate -> add background

Intervals are the fixed steps of a full march from each ray's box entry;
skipping only drops intervals in coarse cells where the field is exactly 0, so
the answer is that of marching every step. Early termination drops what lies
behind a point where a lower bound of the transmittance is below
``stop_transmittance``; the radiance error this admits is at most
``stop_transmittance`` times the radiance that could arrive from behind that
point (background plus emission), and the transmittance error at most
``stop_transmittance``. Rays that miss the box get no samples and T = 1.
Samples are processed in chunks of at most ``max_samples`` field lookups, so
batches larger than memory allows at once work.
"""
import math
from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor, nn

from ._checks import as_floating_tensor, check_positive_number, check_same_float_dtype
from .grid import DenseGrid
from .ops import occupied_intervals, ray_box_intersect
from .quadrature import QUADRATURES, composite, interval_geometry, interval_means
from .rays import Rays
from .tracking import MajorantGrid

__all__ = [
    "render",
    "VolumeRenderer",
    "RenderOutput",
    "integrate_rays",
    "DEFAULT_MAX_SAMPLES",
    "DEFAULT_STOP_TRANSMITTANCE",
]

#: Default cap on field lookups per chunk (about 4 million): with 4 channels in
#: float32, each chunk's intermediates take a few hundred MB with autograd.
DEFAULT_MAX_SAMPLES = 1 << 22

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


def check_march_settings(
    step_size, quadrature: str, max_samples, stop_transmittance=0.0, majorant: Optional[MajorantGrid] = None
) -> float:
    """Validate the marching settings shared by render and transmittance; returns the step."""
    step = check_positive_number("step_size", step_size)
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature must be one of {QUADRATURES}, got {quadrature!r}")
    if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
        raise ValueError(f"max_samples must be an int >= 1, got {max_samples!r}")
    if isinstance(stop_transmittance, bool) or not isinstance(stop_transmittance, (int, float)) or not (
        0 <= stop_transmittance < 1
    ):
        raise ValueError(f"stop_transmittance must be a number in [0, 1), got {stop_transmittance!r}")
    if majorant is not None and not isinstance(majorant, MajorantGrid):
        raise TypeError(f"majorant must be a torchvol.MajorantGrid or None, got {type(majorant).__name__}")
    return step


def _tracking_grids(grid, step: float, skip_empty: bool, stop_transmittance: float, majorant: Optional[MajorantGrid]):
    """(occupancy, minorant, grid_lo, inv_cell, margin, stop_optical_depth) for ``occupied_intervals``."""
    stop_optical_depth = -math.log(stop_transmittance) if stop_transmittance > 0 else math.inf
    # A full march (one cell, always occupied) when nothing is to be skipped, or when the
    # field is a function that no majorant grid bounds.
    no_bounds = majorant is None and not isinstance(grid, DenseGrid)
    if no_bounds or (not skip_empty and stop_optical_depth == math.inf):
        bounds = grid.bounds.detach()
        occupancy = torch.ones(1, 1, 1, dtype=torch.bool, device=bounds.device)
        return occupancy, bounds.new_zeros(1, 1, 1), bounds[0], 1.0 / (bounds[1] - bounds[0]), 0.0, math.inf
    if majorant is None:
        majorant = MajorantGrid(grid)
    else:
        majorant.check_compatible(grid)
    # Widen intervals by a small fraction of a coarse cell against rounding in the cell lookup.
    margin = 1e-3 * float(majorant.cell.min())
    occupancy, minorant = majorant.interval_lookup(step, margin, skip_empty)
    return occupancy, minorant, majorant.lo, 1.0 / majorant.cell, margin, stop_optical_depth


def integrate_rays(
    grid,
    origins: Tensor,
    directions: Tensor,
    step: float,
    quadrature: str,
    emission: bool,
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
    majorant: Optional[MajorantGrid] = None,
):
    """Clip flat rays `(R, 3)` to the box, place and look up the kept intervals, integrate.

    Returns:
        (emitted `(R, C)` or None, optical_depth `(R,)`, depth `(R,)`); rays that
        miss the box get zeros without any sample.
    """
    t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
    path_length = t_far - t_near
    occupancy, minorant, grid_lo, inv_cell, margin, stop = _tracking_grids(
        grid, step, skip_empty, stop_transmittance, majorant
    )
    ray_index, interval_index, offsets = occupied_intervals(
        origins, directions, t_near, path_length, occupancy, minorant, grid_lo, inv_cell, step, margin, stop
    )
    sample = grid.sampler(emission=emission)
    emission_mode = getattr(grid, "emission_mode", "source")
    n_rays = origins.shape[0]
    budget = max(1, max_samples // (2 if quadrature == "trapezoid" else 1))  # intervals per chunk
    offsets_host = offsets.cpu()
    emitted, optical_depth, depth = [], [], []
    r0 = 0
    while True:
        # The longest run of whole rays whose intervals fit the budget (at least one ray).
        r1 = int(torch.searchsorted(offsets_host, offsets_host[r0] + budget, right=True)) - 1
        r1 = min(max(r1, r0 + 1), n_rays)
        lo, hi = int(offsets_host[r0]), int(offsets_host[r1])
        rays = ray_index[lo:hi] - r0
        ray_slice = slice(r0, r1)
        o, d, t0, length = origins[ray_slice], directions[ray_slice], t_near[ray_slice], path_length[ray_slice]
        intervals = interval_geometry(interval_index[lo:hi], length[rays], step, quadrature)
        # Positions relative to the box entry (DESIGN.md §6): entry + s * direction.
        entry = (o + t0[:, None] * d)[rays]
        points = entry[:, None, :] + intervals.nodes[..., None] * d[rays, None, :]
        density, emission_values = sample(points.reshape(-1, 3))
        density = interval_means(density.reshape(intervals.nodes.shape))
        if emission_values is not None:
            emission_values = interval_means(emission_values.reshape(*intervals.nodes.shape, emission_values.shape[-1]))
        result = composite(density, intervals.length, rays, offsets[r0 : r1 + 1] - lo, emission_values, emission_mode)
        midpoints = t0[rays] + intervals.start + 0.5 * intervals.length
        emitted.append(result.emitted)
        optical_depth.append(result.optical_depth)
        depth.append(result.optical_depth.new_zeros(r1 - r0).index_add(0, rays, result.weights * midpoints))
        r0 = r1
        if r0 >= n_rays:
            break
    emitted = None if emitted[0] is None else torch.cat(emitted)
    return emitted, torch.cat(optical_depth), torch.cat(depth)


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
    skip_empty: bool = True,
    stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
    majorant: Optional[MajorantGrid] = None,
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
        skip_empty: drop the intervals in coarse cells where the field is exactly 0
            (the answer does not change; see :class:`MajorantGrid`).
        stop_transmittance: stop a ray once a lower bound of its transmittance is
            below this (0 never stops); the radiance error is at most this times
            the radiance that could arrive from behind the stop. Default
            :data:`DEFAULT_STOP_TRANSMITTANCE`.
        majorant: a :class:`MajorantGrid` of ``grid`` to reuse (e.g. rebuilt every N
            training steps); by default one is built for each call (a pooling
            pass over the density, small next to the march).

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
    step = check_march_settings(step_size, quadrature, max_samples, stop_transmittance, majorant)
    if len(tuple(lights)) or phase is not None:
        raise NotImplementedError("single scattering (lights, phase) is not implemented yet")

    batch = rays.shape
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    channels = getattr(grid, "channels", None)
    background = _background(background, batch, rays.origins, channels)
    n_channels = channels or (background.shape[-1] if background is not None else 1)
    emitted, optical_depth, depth = integrate_rays(
        grid, origins, directions, step, quadrature, channels is not None, max_samples, skip_empty,
        stop_transmittance, majorant,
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
        step_size, quadrature, max_samples, skip_empty, stop_transmittance: see :func:`render`.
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
        skip_empty: bool = True,
        stop_transmittance: float = DEFAULT_STOP_TRANSMITTANCE,
    ):
        super().__init__()
        self.step_size = check_march_settings(step_size, quadrature, max_samples, stop_transmittance)
        self.quadrature = quadrature
        self.max_samples = max_samples
        self.background = background
        self.skip_empty = skip_empty
        self.stop_transmittance = stop_transmittance

    def forward(
        self, grid: DenseGrid, rays: Rays, lights: Sequence = (), phase=None, background=None,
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
        )

    def extra_repr(self) -> str:
        return (
            f"step_size={self.step_size}, quadrature={self.quadrature!r}, max_samples={self.max_samples}, "
            f"skip_empty={self.skip_empty}, stop_transmittance={self.stop_transmittance}"
        )
