"""``DenseGrid``: density, emission and albedo on a cell-centred grid in a box.

Convention (docs/design.md §1, that of Mitsuba 3's ``gridvolume``): ``density[k, j, i]``
is the value at the centre of cell (i, j, k) of ``bounds``, x along the last axis;
trilinear between centres; inside the box, positions past the outer centres take
the border cell's value; outside the box every field is 0. This is
``F.grid_sample(..., align_corners=False, padding_mode="border")`` inside the box.
"""
import contextlib
import contextvars
import json
import os
import threading
import weakref
from typing import Callable, Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from .checks import (
    as_floating_tensor,
    check_finite,
    check_floating_tensor,
    check_nonnegative,
    check_same_float_dtype,
    check_shape,
)
from .io import atomic_open
from .medium import FieldBounds, Fields, voxel_cell
from .policy import DEFAULT_POLICY
from ..ops import footprint_bounds, occupied_voxels, stack_channels, stack_channels_into, trilinear

__all__ = ["DenseGrid", "Fields", "EMISSION_MODES", "reuse_prepared_fields"]

#: How ``emission`` enters the transfer equation:
#: ``"source"``: L_e is a source per unit length (docs/physics.md (3)), the default;
#: ``"color"``: the source is σ_t·c with c = emission (NeRF / PyTorch3D "colour").
EMISSION_MODES = ("source", "color")

Sampler = Callable[[Tensor], Tuple[Tensor, Optional[Tensor]]]


#: Version of the ``.npz`` layout written by :meth:`DenseGrid.save`.
_FORMAT_VERSION = 1

class DenseGrid(nn.Module):
    """A participating medium on a dense grid: extinction, emission, albedo.

    A :class:`~torchvol.Medium` with every optional member: prepared lookups
    (:meth:`sampler`), coarse bounds (:meth:`bounds_grid`) and voxel fields
    (:meth:`voxel_fields`, which make skipping exact in gradients too); not view-dependent.

    The module keeps the tensors it is given (no copy), so gradients flow back
    through them: ``DenseGrid(F.softplus(raw), bounds)`` built inside a training
    step trains ``raw``. Tensors passed as ``nn.Parameter`` are registered as
    parameters, others as buffers.

    Args:
        density: extinction σ_t = σ_a + σ_s per unit length, `(D, H, W)`, >= 0.
        bounds: the box, `(2, 3)`: `[[xmin, ymin, zmin], [xmax, ymax, zmax]]`, min < max.
        emission: `(C, D, H, W)`, how it enters is set by ``emission_mode``; None for none.
        albedo: single-scattering albedo ρ = σ_s / σ_t in [0, 1]: a number, `(C,)` or
            `(C, D, H, W)`; None for a purely absorbing medium.
        emission_mode: ``"source"`` (default): ``emission`` is L_e, radiance emitted per
            unit length (docs/physics.md (3)); ``"color"``: the source is σ_t·c with
            c = ``emission`` (NeRF / PyTorch3D).
        validate: check values (finite, non-negative, bounds min < max), which reads the data; pass
            ``False`` when building a grid from known-good tensors every training step.

    Example:
        >>> grid = DenseGrid(torch.ones(4, 4, 4), [[-1.0, -1, -1], [1, 1, 1]])
        >>> grid.lookup(torch.tensor([[0.0, 0, 0], [2.0, 0, 0]])).density
        tensor([1., 0.])
    """

    def __init__(
        self,
        density: Tensor,
        bounds: Union[Tensor, list, tuple],
        emission: Optional[Tensor] = None,
        albedo: Union[Tensor, float, None] = None,
        emission_mode: str = "source",
        validate: bool = True,
    ):
        super().__init__()
        check_floating_tensor("density", density)
        check_shape("density", density, "(D, H, W)", density.dim() == 3 and min(density.shape) > 0)
        bounds = as_floating_tensor("bounds", bounds, like=density)
        check_shape("bounds", bounds, "(2, 3)", bounds.shape == (2, 3))
        check_same_float_dtype(("density", "bounds"), (density, bounds))
        if emission_mode not in EMISSION_MODES:
            raise ValueError(f"emission_mode must be one of {EMISSION_MODES}, got {emission_mode!r}")
        spatial = tuple(density.shape)
        if emission is not None:
            check_floating_tensor("emission", emission)
            check_shape(
                "emission", emission, f"(C, {', '.join(map(str, spatial))}) to match density",
                emission.dim() == 4 and tuple(emission.shape[1:]) == spatial and emission.shape[0] > 0,
            )
            check_same_float_dtype(("density", "emission"), (density, emission))
        if albedo is not None:
            albedo = as_floating_tensor("albedo", albedo, like=density)
            check_shape(
                "albedo", albedo, f"(), (C,) or (C, {', '.join(map(str, spatial))})",
                albedo.dim() in (0, 1) or (albedo.dim() == 4 and tuple(albedo.shape[1:]) == spatial),
            )
            check_same_float_dtype(("density", "albedo"), (density, albedo))
        if validate:  # value checks read the data (host syncs): skipped with validate=False
            check_finite("bounds", bounds)
            if not bool((bounds[0] < bounds[1]).all()):
                raise ValueError(
                    f"bounds must have min < max on every axis, got min {bounds[0].tolist()} max {bounds[1].tolist()}"
                )
            check_nonnegative("density", density)
            check_finite("density", density)
            if emission is not None:
                check_finite("emission", emission)
            if albedo is not None:
                check_finite("albedo", albedo)
                if not bool(((albedo >= 0) & (albedo <= 1)).all()):
                    raise ValueError(f"albedo must lie in [0, 1], got values outside it (shape {tuple(albedo.shape)})")
        self.emission_mode = emission_mode
        self._keep("density", density)
        self._keep("emission", emission)
        self._keep("albedo", albedo)
        self.register_buffer("bounds", bounds)

    def _keep(self, name: str, value: Optional[Tensor]) -> None:
        if isinstance(value, nn.Parameter):
            self.register_parameter(name, value)
        else:
            self.register_buffer(name, value)

    #: The fields do not depend on the direction of the rays (:class:`~torchvol.Medium`).
    view_dependent = False

    @property
    def resolution(self) -> Tuple[int, int, int]:
        """`(D, H, W)`."""
        return tuple(self.density.shape)

    @property
    def cell_size(self) -> Tensor:
        """`(3,)` size of one grid cell in world units (x, y, z), detached."""
        return voxel_cell(self)

    @property
    def channels(self) -> Optional[int]:
        """C of ``emission``, or None without emission."""
        return None if self.emission is None else self.emission.shape[0]

    @property
    def albedo_channels(self) -> Optional[int]:
        """C of a per-channel ``albedo`` (`(C,)` or `(C, D, H, W)`), or None (none, or a number)."""
        return None if self.albedo is None or self.albedo.dim() == 0 else self.albedo.shape[0]

    def voxel_fields(self) -> Tuple[Tensor, Optional[Tensor]]:
        """(density `(D, H, W)`, emission `(C, D, H, W)` or None): the fields are their
        cell-centred trilinear interpolation (:class:`~torchvol.Medium`)."""
        return self.density, self.emission

    def sample(self, points: Tensor, directions: Optional[Tensor] = None) -> Fields:
        """Fields at points `(P, 3)` inside the box (the :class:`~torchvol.Medium` lookup;
        ``directions`` are ignored): density `(P,)`, emission `(P, C)` or None, albedo `(P, C)`
        or None. :meth:`lookup` takes points anywhere. (The layout for this many points: a few
        are looked up in place, without the channels-last copy a render's many lookups pay for.)"""
        density, emission = self.sampler(expected_points=points.shape[0])(points)
        albedo = None if self.albedo is None else self.albedo_sampler()(points)
        return Fields(density, emission, albedo)

    @torch.no_grad()
    def bounds_grid(self, cell_size: int = 2, threshold: float = 0.0) -> FieldBounds:
        """Bounds of the trilinear density over coarse cells of ``cell_size`` voxels per axis.

        The field in a coarse cell is a convex combination of the voxels of the cell's
        *footprint* (its voxels plus one ring, border clamped), so their max / min bound it
        exactly. A cell is occupied where the majorant is above ``threshold`` (NaN counts as
        occupied), or where some voxel of the footprint emits in ``"source"`` mode.
        """
        density = self.density.detach()
        majorant, minorant = footprint_bounds(density, cell_size)
        occupied = ~(majorant <= threshold)
        all_occupied = bool(occupied.all())
        # Emission can only add cells where the density leaves some empty (none in dense media).
        # The majorant is above the threshold where some voxel of the footprint is, so both come
        # from one mask of the voxels, pooled like the majorant (any).
        if self.emission is not None and self.emission_mode == "source" and not all_occupied:
            voxels = occupied_voxels(density, self.emission.detach(), threshold)
            occupied = footprint_bounds(voxels, cell_size)[0]
            all_occupied = bool(occupied.all())
        return FieldBounds(majorant, minorant, occupied, self.cell_size * cell_size, all_occupied)

    def extra_repr(self) -> str:
        return (
            f"resolution={self.resolution}, channels={self.channels}, emission_mode={self.emission_mode!r}, "
            f"albedo={'none' if self.albedo is None else tuple(self.albedo.shape)}, "
            f"bounds={self.bounds.tolist()}, dtype={self.density.dtype}"
        )

    def save(self, path: Union[str, "os.PathLike"], metadata: Optional[dict] = None) -> None:
        """Write the grid to ``path`` as an ``.npz`` (numpy arrays; no pickled objects).

        Holds ``density`` `(D, H, W)`, ``bounds`` `(2, 3)`, ``emission`` `(C, D, H, W)` and
        ``albedo`` where present, ``emission_mode``, the torchvol version and a format
        version, and ``metadata`` (anything JSON can hold, e.g. the physics a fit used;
        read back by :meth:`load_metadata`). Written atomically (a temporary file in the
        same folder, then renamed), so a reader never sees half a file. ``torch.save(grid)``
        does not round-trip under ``torch.load``'s ``weights_only`` default; this does,
        with :meth:`load`.

        Example:
            >>> import tempfile, os
            >>> grid = DenseGrid(torch.rand(4, 5, 6), [[-1.0, -1, -1], [1, 1, 1]], emission=torch.rand(3, 4, 5, 6))
            >>> path = os.path.join(tempfile.mkdtemp(), "grid.npz")
            >>> grid.save(path, metadata={"model": "emission"})
            >>> again = DenseGrid.load(path)
            >>> torch.equal(again.density, grid.density), torch.equal(again.emission, grid.emission)
            (True, True)
            >>> DenseGrid.load_metadata(path)["model"]
            'emission'
        """
        from .version import __version__

        arrays = {
            "format": np.array(_FORMAT_VERSION),
            "density": self.density.detach().cpu().numpy(),
            "bounds": self.bounds.detach().cpu().numpy(),
            "emission_mode": np.array(self.emission_mode),
            "torchvol_version": np.array(__version__),
            "metadata": np.array(json.dumps(metadata if metadata is not None else {})),
        }
        for name in ("emission", "albedo"):
            value = getattr(self, name)
            if value is not None:
                arrays[name] = value.detach().cpu().numpy()
        with atomic_open(path) as file:
            np.savez(file, **arrays)

    @staticmethod
    def load_metadata(path: Union[str, "os.PathLike"]) -> dict:
        """The ``metadata`` dict a :meth:`save` stored in ``path`` (``{}`` if none), with
        ``"torchvol_version"`` added when the file records it."""
        with np.load(os.fspath(path), allow_pickle=False) as data:
            metadata = json.loads(str(data["metadata"])) if "metadata" in data.files else {}
            if "torchvol_version" in data.files:
                metadata["torchvol_version"] = str(data["torchvol_version"])
        return metadata

    @classmethod
    def load(cls, path: Union[str, "os.PathLike"], device: Union[str, torch.device, None] = None,
             requires_grad: bool = False) -> "DenseGrid":
        """Read a grid written by :meth:`save` (validated like any new grid).

        Args:
            path: the ``.npz`` file.
            device: where to put the tensors (default: CPU).
            requires_grad: make density (and emission, albedo grids) ``nn.Parameter`` s, to fit
                them further.

        Raises:
            ValueError: the file is not a torchvol grid (names the missing array) or of a newer format.
        """
        with np.load(os.fspath(path), allow_pickle=False) as data:
            names = set(data.files)
            for required in ("format", "density", "bounds", "emission_mode"):
                if required not in names:
                    raise ValueError(f"{os.fspath(path)} is not a torchvol grid: it has no {required!r} array "
                                     f"(arrays: {sorted(names)})")
            version = int(data["format"])
            if version > _FORMAT_VERSION:
                raise ValueError(f"{os.fspath(path)} is format {version}; this torchvol reads up to {_FORMAT_VERSION}")
            tensors = {name: torch.from_numpy(data[name].copy()).to(device) for name in
                       ("density", "bounds", "emission", "albedo") if name in names}
            emission_mode = str(data["emission_mode"])
        if requires_grad:
            for name in ("density", "emission", "albedo"):
                if name in tensors and (name != "albedo" or tensors[name].dim() == 4):
                    tensors[name] = nn.Parameter(tensors[name])
        return cls(tensors["density"], tensors["bounds"], emission=tensors.get("emission"),
                   albedo=tensors.get("albedo"), emission_mode=emission_mode)

    def sampler(self, emission: bool = True, expected_points: Optional[int] = None) -> Sampler:
        """A function ``points -> (density, emission)`` for points known to lie in the box.

        The renderer calls this once per render. With emission, the fields are stacked
        channels-last into one volume so that each lookup is a single
        :func:`torchvol.ops.trilinear` reading each corner's channels together — unless
        ``expected_points`` says the render looks up fewer than
        ``DEFAULT_POLICY.stack_min_points_per_cell`` points per grid cell, where building that volume
        costs more than it saves and density and emission are looked up in place. Points
        past the box faces (rounding) take the border value; callers clip to the box first.

        Args:
            emission: also look up emission (when the grid has it).
            expected_points: how many points the render will look up in all (None: many).

        Returns:
            ``sample(points (P, 3)) -> (density (P,), emission (P, C) or None)``.
        """
        with_emission = emission and self.emission is not None
        origin, scale = index_map(self.bounds, self.density.shape)
        stack = with_emission and (
            expected_points is None or expected_points >= DEFAULT_POLICY.stack_min_points_per_cell * self.density.numel()
        )
        if stack:
            volume = stack_channels_last(self.density, self.emission)
        else:
            volume = self.density[..., None]  # a view
        emission_view = self.emission.permute(1, 2, 3, 0) if with_emission and not stack else None  # no copy

        def sample(points: Tensor) -> Tuple[Tensor, Optional[Tensor]]:
            values = trilinear(volume, points, origin, scale)  # (P, 1) or (P, 1 + C)
            if emission_view is not None:
                return values.reshape(-1), trilinear(emission_view, points, origin, scale)
            if not with_emission:
                return values.reshape(-1), None
            density, emitted = values.split([1, values.shape[1] - 1], dim=1)  # one backward (a cat)
            return density.reshape(-1), emitted

        return sample

    def albedo_sampler(self) -> Optional[Callable[[Tensor], Tensor]]:
        """A function ``points (P, 3) -> albedo (P, C)`` for points in the box (C = 1 for a
        scalar albedo), or None for a grid without albedo."""
        albedo, bounds = self.albedo, self.bounds
        if albedo is None:
            return None
        if albedo.dim() == 4:
            volume = albedo.permute(1, 2, 3, 0).contiguous()  # (D, H, W, C)
            origin, scale = index_map(bounds, albedo.shape[1:])
            return lambda points: trilinear(volume, points, origin, scale)
        per_channel = albedo.reshape(1, -1)
        return lambda points: per_channel.expand(points.shape[0], -1)

    @property
    def scatters(self) -> bool:
        """Whether lights matter: an albedo that is non-zero somewhere (reads the data) or
        requires grad (an albedo of zeros being fitted still gets its gradient)."""
        if self.albedo is None:
            return False
        return self.albedo.requires_grad or bool((self.albedo.detach() != 0).any())

    def lookup(self, points: Tensor) -> Fields:
        """Fields at arbitrary points; 0 outside the box.

        Args:
            points: `(..., 3)` world positions.

        Returns:
            :class:`Fields` with density `(...)`, emission `(..., C)` or None,
            albedo `(..., C)` (C = 1 for a scalar albedo) or None.
        """
        check_floating_tensor("points", points)
        check_shape("points", points, "(..., 3)", points.dim() >= 1 and points.shape[-1] == 3)
        batch = points.shape[:-1]
        flat = points.reshape(-1, 3)
        inside = ((flat >= self.bounds[0]) & (flat <= self.bounds[1])).all(dim=-1)
        density, emission, albedo = self.sample(flat)
        zero = torch.zeros((), dtype=density.dtype, device=density.device)
        density = torch.where(inside, density, zero).reshape(batch)
        if emission is not None:
            emission = torch.where(inside[:, None], emission, zero).reshape(*batch, -1)
        if albedo is not None:
            albedo = torch.where(inside[:, None], albedo, zero).reshape(*batch, -1)
        return Fields(density, emission, albedo)


#: The channels-last copies kept while :func:`reuse_prepared_fields` is active (else None).
_PREPARED: contextvars.ContextVar = contextvars.ContextVar("torchvol_prepared_fields", default=None)


@contextlib.contextmanager
def reuse_prepared_fields():
    """Within this context, renders of unchanged grids that need no gradient reuse the channels-last
    copy of density and emission they look up (:func:`stack_channels_last`) instead of making it anew
    each render: evaluation loops, turntables, ``render(..., tolerance=)``'s pilot marches. A copy is
    reused while both tensors are the same objects, unmodified in place (version counters). The
    first copy of a grid is written into its :func:`stacked_scratch` buffer (no fresh pages), which
    the context holds until it is left; further copies (after in-place changes, or while another
    thread holds the buffer) are fresh ones (each (1 + C) x the density's bytes), freed on leaving
    the outermost context. What a render within the context looks up through (a grid's
    ``sampler``) is valid until the context is left: the buffer is refilled afterwards.

    Example:
        >>> import torchvol as tv
        >>> grid = tv.DenseGrid(torch.rand(8, 8, 8), [[-1.0, -1, -1], [1, 1, 1]], emission=torch.rand(3, 8, 8, 8))
        >>> with tv.reuse_prepared_fields():
        ...     stack_channels_last(grid.density, grid.emission) is stack_channels_last(grid.density, grid.emission)
        True
    """
    token = _PREPARED.set(_PreparedFields()) if _PREPARED.get() is None else None
    try:
        yield
    finally:
        if token is not None:
            prepared = _PREPARED.get()
            _PREPARED.reset(token)
            for lock in prepared.held:
                lock.release()


class _PreparedFields(dict):
    """What :func:`reuse_prepared_fields` keeps (entries by key) and the locks of the
    :func:`stacked_scratch` buffers its copies were written into (``held``, released on leaving)."""

    def __init__(self):
        super().__init__()
        self.held = []


def preparing_fields() -> bool:
    """Whether a :func:`reuse_prepared_fields` context is active."""
    return _PREPARED.get() is not None


def prepared_cache(*tensors: Tensor) -> Optional[dict]:
    """The dict of :func:`reuse_prepared_fields` where it is active and no gradient flows through
    ``tensors`` (what is kept there is built without one), else None. Entries key on ``id`` and
    version counters of the tensors they were built from, and keep a weak reference to check ids."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return None
    if any(t.is_inference() for t in tensors):
        return None  # (no version counter to tell a change)
    return _PREPARED.get()


def _version(tensor: Tensor):
    return None if tensor.is_inference() else tensor._version


def stack_channels_last(density: Tensor, emission: Tensor) -> Tensor:
    """`(D, H, W, 1 + C)`: density `(D, H, W)` and emission `(C, D, H, W)` in one volume, each voxel's
    channels together (what one trilinear lookup of every field reads; differentiable). Reused
    within :func:`reuse_prepared_fields` where no gradient flows through it."""
    # (The gradient check first: torch.compile traces training steps without reading the context.)
    differentiable = torch.is_grad_enabled() and (density.requires_grad or emission.requires_grad)
    cache = None if differentiable else _PREPARED.get()
    if cache is None:
        return stack_channels(density, emission)
    key = (id(density), id(emission))
    versions = (_version(density), _version(emission))
    hit = cache.get(key)
    if hit is not None and hit[0]() is density and hit[1]() is emission and hit[2] == versions:
        return hit[3]
    claimed = _claim_scratch(density, emission)  # (a kept buffer: no fresh pages)
    with torch.no_grad():
        if claimed is None:
            volume = stack_channels(density, emission)
        else:
            cache.held.append(claimed[0])
            volume = stack_channels_into(density, emission, claimed[1])
    cache[key] = (weakref.ref(density), weakref.ref(emission), versions, volume)
    return volume


#: Buffers of :func:`stacked_scratch`: id(density) -> (weak reference to it, lock, buffer).
_SCRATCH: dict = {}
_SCRATCH_LOCK = threading.Lock()


@contextlib.contextmanager
def stacked_scratch(density: Tensor, emission: Tensor):
    """Yields :func:`stack_channels_last` of density `(D, H, W)` and emission `(C, D, H, W)` for a
    use that ends with the context (the fused march reads it, nothing keeps it), where no
    gradient flows through them: written into a buffer kept while ``density`` lives and refilled
    on every entry, so it is never stale (the same bits as a fresh copy). A fresh buffer of a large
    grid costs several times the copy in page faults (docs/design.md §6). The buffer is freed with
    ``density``.
    With gradients, or while another thread (or a :func:`reuse_prepared_fields` context) holds the
    buffer, the copy is :func:`stack_channels_last`'s, and within such a context it is the
    context's."""
    differentiable = torch.is_grad_enabled() and (density.requires_grad or emission.requires_grad)
    claimed = None if differentiable or preparing_fields() else _claim_scratch(density, emission)
    if claimed is None:
        yield stack_channels_last(density, emission)
        return
    lock, buffer = claimed
    try:
        yield stack_channels_into(density, emission, buffer)
    finally:
        lock.release()


def _claim_scratch(density: Tensor, emission: Tensor) -> Optional[Tuple[threading.Lock, Tensor]]:
    """The kept buffer of ``density`` for :func:`stacked_scratch` (made on first use) and its lock,
    acquired: the caller releases it. None where dtypes differ or another thread holds it."""
    if density.dtype != emission.dtype:
        return None
    shape = (*density.shape, 1 + emission.shape[0])
    key = id(density)
    with _SCRATCH_LOCK:
        entry = _SCRATCH.get(key)
        if entry is None or entry[0]() is not density or entry[2].shape != shape or \
                entry[2].dtype != density.dtype or entry[2].device != density.device:
            def forget(ref, key=key):
                with _SCRATCH_LOCK:
                    if _SCRATCH.get(key, (None,))[0] is ref:
                        del _SCRATCH[key]

            entry = (weakref.ref(density, forget), threading.Lock(), density.new_empty(shape))
            _SCRATCH[key] = entry
    _, lock, buffer = entry
    return (lock, buffer) if lock.acquire(blocking=False) else None


def index_map(bounds: Tensor, shape) -> Tuple[Tensor, Tensor]:
    """(origin, scale) `(3,)` with cell-centre index ``(p - origin) * scale`` per axis (x, y, z)
    for a `(D, H, W)` grid over ``bounds``: index i at the centre of cell i (see the module)."""
    bounds = bounds.detach()
    n = torch.tensor(tuple(shape)[::-1], dtype=bounds.dtype, device=bounds.device)  # (W, H, D)
    scale = n / (bounds[1] - bounds[0])
    return bounds[0] + 0.5 / scale, scale
