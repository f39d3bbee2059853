"""The medium protocol: what ``render``, ``transmittance``, the estimators and single
scattering need of a participating medium — and nothing more.

Any object with these members is a medium (:class:`Medium`, a ``typing.Protocol``;
:class:`~torchvol.DenseGrid` is one, so is a small ``nn.Module`` with an MLP)::

    bounds:         (2, 3) tensor, the box [[xmin, ymin, zmin], [xmax, ymax, zmax]];
                    every field is 0 outside it (rays are clipped to it)
    channels:       C of the emission, or None for a medium without emission
    emission_mode:  "source" (emission is L_e per unit length) or "color" (the source is σ_t c)
    sample(points (P, 3), directions (P, 3) or None) -> Fields
                    density (P,) >= 0, emission (P, C) or None, albedo (P, C') or None,
                    at points inside the box; ``directions`` are the unit directions of
                    travel of the rays the points lie on (None where the medium says it
                    is not ``view_dependent``). Density and albedo must not depend on the
                    direction (the transfer equation's σ_t is isotropic); emission may:
                    that is view-dependent colour.

Optional members, each a capability the renderer uses where present:

``view_dependent`` (bool, default True)
    False: ``sample`` ignores ``directions``, and may receive None for them (no per-point gather).
``scatters`` (bool, default False)
    Whether lights matter: ``sample`` returns an albedo (ρ = σ_s / σ_t in [0, 1]).
``albedo_channels`` (int or None)
    C' of the albedo, to check it against the lights' and emission's channels up front (without
    it, one lookup at the box's centre tells).
``bounds_grid(cell_size, threshold) -> FieldBounds``
    Conservative bounds of the density over coarse cells: what empty-space skipping,
    early termination's search and the tracking estimators (delta / ratio tracking)
    walk. A cell marked empty promises that density and (``"source"``) emission are
    exactly 0 there *and so are their derivatives*, unless the medium is a voxel grid
    (below), whose skipped derivatives torchvol restores; a medium without it is
    marched without skipping, or skips through an :class:`~torchvol.OccupancyGrid` the
    caller owns (which treats its empty cells as empty by name, gradients included).
``sampler(emission, expected_points) -> (points (P, 3) -> (density (P,), emission (P, C) or None))``
    Prepared lookups for a medium that is not view-dependent: called once per march (a render's
    camera march, its light volumes, the skipped gradients' backward, the trackers; e.g. to
    stack fields into one volume), the function it returns once per chunk.
``albedo_sampler() -> (points (P, 3) -> albedo (P, C'))``
    Prepared albedo lookups (a medium that scatters); without it the albedo comes from ``sample``.
``lookup_bytes`` (int, default 0)
    How much data the lookups read (a hash table's size, say): an incoherent batch of rays
    (a random training batch) is marched in a coherent order where this is at least
    ``PlacementPolicy.sort_rays_min_grid_bytes`` (voxel grids: their density and emission).
``voxel_fields() -> (density (D, H, W), emission (C, D, H, W) or None)``
    The medium's density and emission are the cell-centred trilinear interpolation of
    these tensors over ``bounds`` (docs/design.md §1). It lets skipping restore the
    derivatives of skipped zero voxels exactly (:mod:`torchvol.march.skipped`), bound the
    density cheaply before building a majorant grid, and size light volumes.

The helpers below are how torchvol reads a medium: they supply the defaults, so the
rest of the package never asks for a concrete class.
"""
from typing import Callable, NamedTuple, Optional, Protocol, Tuple, runtime_checkable

import torch
from torch import Tensor

__all__ = ["Medium", "Fields", "FieldBounds", "check_medium"]


class Fields(NamedTuple):
    """Fields looked up at points `(...)`: density `(...)`, emission and albedo `(..., C)` or None."""

    density: Tensor
    emission: Optional[Tensor]
    albedo: Optional[Tensor]


class FieldBounds(NamedTuple):
    """What :meth:`Medium.bounds_grid` returns: bounds of the density over a coarse grid
    of the box, cells `(Dc, Hc, Wc)` (z, y, x), corner at ``bounds[0]``.

    Attributes:
        majorant: `(Dc, Hc, Wc)` an upper bound of the density over each cell.
        minorant: `(Dc, Hc, Wc)` a lower bound (0 where none is known: no early stop from it).
        occupancy: bool `(Dc, Hc, Wc)`, False where the cell may be skipped (see the module).
        cell: `(3,)` size of one coarse cell in world units (x, y, z).
        all_occupied: whether every cell is occupied, where the medium knows it already
            (None: torchvol reads it from ``occupancy``).
    """

    majorant: Tensor
    minorant: Tensor
    occupancy: Tensor
    cell: Tensor
    all_occupied: Optional[bool] = None


@runtime_checkable
class Medium(Protocol):
    """A participating medium: what torchvol renders (see the module for the optional members).

    Example:
        >>> import torchvol as tv
        >>> class Fog:
        ...     bounds = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
        ...     channels, emission_mode, view_dependent = None, "source", False
        ...     def sample(self, points, directions):
        ...         return tv.Fields(torch.full(points.shape[:1], 0.5), None, None)
        >>> rays = tv.Rays(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 1]]))
        >>> isinstance(Fog(), tv.Medium), tv.render(Fog(), rays, 0.1).transmittance
        (True, tensor([0.3679]))
    """

    bounds: Tensor
    channels: Optional[int]
    emission_mode: str

    def sample(self, points: Tensor, directions: Optional[Tensor]) -> Fields:
        ...


_REQUIRED = ("bounds", "channels", "emission_mode", "sample")


def check_medium(medium, name: str = "grid") -> None:
    """TypeError / ValueError naming what is wrong unless ``medium`` follows the :class:`Medium`
    protocol: the required members, ``bounds`` a floating `(2, 3)` tensor, ``emission_mode``."""
    missing = [member for member in _REQUIRED if not hasattr(medium, member)]
    if not missing and not callable(medium.sample):
        missing = ["a callable .sample"]
    if missing:
        raise TypeError(
            f"{name} must be a torchvol medium (a DenseGrid, or an object with .bounds (2, 3) tensor, "
            f".channels, .emission_mode and .sample(points, directions)); {type(medium).__name__} lacks {missing}"
        )
    bounds = medium.bounds
    if not isinstance(bounds, Tensor) or not bounds.is_floating_point() or tuple(bounds.shape) != (2, 3):
        what = f"{tuple(bounds.shape)} {bounds.dtype}" if isinstance(bounds, Tensor) else type(bounds).__name__
        raise TypeError(f"{name}.bounds must be a floating (2, 3) tensor [[xmin, ymin, zmin], [xmax, ymax, zmax]], "
                        f"got {what}")
    if medium.emission_mode not in ("source", "color"):
        raise ValueError(f"{name}.emission_mode must be 'source' or 'color', got {medium.emission_mode!r}")


def view_dependent(medium) -> bool:
    """Whether ``medium.sample`` reads the directions (default True)."""
    return bool(getattr(medium, "view_dependent", True))


def scatters(medium) -> bool:
    """Whether lights matter for ``medium`` (default False)."""
    return bool(getattr(medium, "scatters", False))


def albedo_channels(medium) -> Optional[int]:
    """C' of the albedo of a medium that scatters: what it says (``albedo_channels``), else what
    ``sample`` returns at the box's centre (one lookup); None for a single-channel albedo."""
    if hasattr(medium, "albedo_channels"):
        return medium.albedo_channels
    if not scatters(medium):
        return None
    bounds = medium.bounds.detach()
    centre = bounds.mean(dim=0, keepdim=True)
    albedo = albedo_sampler(medium)(centre, torch.tensor([[0.0, 0.0, 1.0]], dtype=bounds.dtype, device=bounds.device))
    return None if albedo.shape[-1] == 1 else int(albedo.shape[-1])


def has_bounds_grid(medium) -> bool:
    """Whether the medium can bound its density on a coarse grid (:meth:`Medium.bounds_grid`)."""
    return callable(getattr(medium, "bounds_grid", None))


def voxel_fields(medium) -> Optional[Tuple[Tensor, Optional[Tensor]]]:
    """(density `(D, H, W)`, emission `(C, D, H, W)` or None) of a voxel-grid medium, else None."""
    fields = getattr(medium, "voxel_fields", None)
    return fields() if callable(fields) else None


SampleFn = Callable[[Tensor, Optional[Tensor]], Tuple[Tensor, Optional[Tensor]]]


def field_sampler(medium, emission: bool, expected_points: Optional[int] = None) -> SampleFn:
    """``sample(points (P, 3), directions (P, 3) or None) -> (density (P,), emission (P, C) or None)``
    for one render: the medium's prepared ``sampler`` where it has one and is not
    view-dependent, else its ``sample``. ``directions`` may be None unless
    :func:`view_dependent`."""
    prepared = getattr(medium, "sampler", None)
    if callable(prepared) and not view_dependent(medium):
        lookup = prepared(emission=emission, expected_points=expected_points)
        return lambda points, directions: lookup(points)

    def sample(points: Tensor, directions: Optional[Tensor]) -> Tuple[Tensor, Optional[Tensor]]:
        fields = medium.sample(points, directions)
        values = None
        if emission and fields.emission is not None:
            values = fields.emission if fields.emission.dim() == 2 else fields.emission.reshape(-1, 1)  # (P,): one
            if values.shape[1] not in (1, medium.channels):
                raise ValueError(f"{type(medium).__name__}.sample() returned emission of shape "
                                 f"{tuple(fields.emission.shape)}; expected ({points.shape[0]}, {medium.channels})")
        return fields.density.reshape(-1), values

    return sample


def albedo_sampler(medium) -> Callable[[Tensor, Optional[Tensor]], Tensor]:
    """``albedo(points (P, 3), directions (P, 3) or None) -> (P, C')`` of a medium that scatters
    (a medium's own ``albedo_sampler`` where it has one: :class:`~torchvol.DenseGrid` looks the
    albedo up alone)."""
    own = getattr(medium, "albedo_sampler", None)
    if callable(own):
        lookup = own()
        return lambda points, directions: lookup(points)

    def albedo(points: Tensor, directions: Optional[Tensor]) -> Tensor:
        value = medium.sample(points, directions).albedo
        if value is None:
            raise ValueError(f"{type(medium).__name__}.scatters is True but sample() returned no albedo")
        return value if value.dim() == 2 else value.reshape(-1, 1)  # (P, C'); (P,) is one channel

    return albedo


def voxel_cell(medium) -> Optional[Tensor]:
    """`(3,)` voxel size (x, y, z) in world units, detached, of a voxel-grid medium, else None."""
    fields = voxel_fields(medium)
    if fields is None:
        return None
    bounds = medium.bounds.detach()
    return (bounds[1] - bounds[0]) / bounds.new_tensor(fields[0].shape[::-1])


def finest_cell(medium) -> Optional[float]:
    """The smallest voxel side of a voxel-grid medium (world units), else None."""
    cell = voxel_cell(medium)
    return None if cell is None else float(cell.min())
