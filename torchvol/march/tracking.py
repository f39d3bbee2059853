"""Coarse grids for tracking: occupancy, majorant and minorant of a medium.

A coarse cell covers ``cell_size`` fine cells per axis. Its majorant (minorant)
is the maximum (minimum) of the trilinear density over the whole cell: the
field there is a convex combination of the fine values in the cell's
*footprint* (the fine cells of the cell plus one ring around it, border
clamped), so max/min over the footprint are exact bounds — conservative, never
violated by the field the renderer looks up (pbrt-v4's majorant grid is the
same idea). A cell is occupied where the majorant is above ``threshold``, or
where emission is non-zero in ``"source"`` mode (emission there needs no density).

The grids are derived state: :meth:`MajorantGrid.update` rebuilds them in place
(two pooling ops over the density grid), and the renderer rebuilds a
``MajorantGrid`` it is given whenever the grid's density or emission changed since
(:meth:`MajorantGrid.ensure_current`: the tensors' identity and version counters),
so stale bounds are never used. :class:`OccupancyGrid` is the opt-in for
training-time skipping: an occupancy the training loop owns and refreshes
(:meth:`MajorantGrid.maybe_update` every step rebuilds it every N steps), whose
empty cells are treated as empty and get no gradient.
"""
import math
import weakref
from typing import Optional, Tuple

import torch
from torch import Tensor

from ..core.medium import field_sampler, has_bounds_grid, view_dependent, voxel_fields
from ..ops import footprint_bounds, window_reduce

__all__ = ["MajorantGrid", "OccupancyGrid", "footprint_max", "footprint_min"]


def footprint_max(volume: Tensor, cell_size: int) -> Tensor:
    """Majorant per coarse cell of a cell-centred trilinear `(D, H, W)` field (no gradient)."""
    return footprint_bounds(volume.detach(), cell_size)[0]


def footprint_min(volume: Tensor, cell_size: int) -> Tensor:
    """Minorant per coarse cell of a cell-centred trilinear `(D, H, W)` field (no gradient)."""
    return footprint_bounds(volume.detach(), cell_size)[1]


class MajorantGrid:
    """Occupancy, majorant and minorant of a ``DenseGrid`` on a coarse grid.

    Args:
        grid: the medium to bound: one with :meth:`~torchvol.Medium.bounds_grid` (a :class:`~torchvol.DenseGrid`).
        cell_size: fine cells per coarse cell along each axis. The default 2 (a 128³
            grid gets a 64³ coarse grid) skips tightly: the interval walk costs the
            same at any coarse resolution, only the pooling pass grows.
        threshold: cells whose density majorant is <= this are empty (0: only
            cells where the density is exactly 0; skipping is then exact in values and
            gradients; above 0, cells at or below it are treated as empty and get no gradient).
        update_every: :meth:`maybe_update` rebuilds every this many calls.

    Attributes:
        majorant, minorant: `(Dc, Hc, Wc)` bounds of the density over each coarse cell.
        occupancy: bool `(Dc, Hc, Wc)`.
        lo: `(3,)` corner of the coarse grid (the box's minimum corner).
        cell: `(3,)` coarse cell size in world units (x, y, z).

    Example:
        >>> from torchvol import DenseGrid
        >>> density = torch.zeros(16, 16, 16); density[4:6, 4:6, 4:6] = 1.0
        >>> tracker = MajorantGrid(DenseGrid(density, [[0.0, 0, 0], [1, 1, 1]]), cell_size=4)
        >>> tracker.occupancy.shape, int(tracker.occupancy.sum())
        (torch.Size([4, 4, 4]), 8)
    """

    def __init__(self, grid, cell_size: int = 2, threshold: float = 0.0, update_every: int = 16):
        if isinstance(cell_size, bool) or not isinstance(cell_size, int) or cell_size < 1:
            raise ValueError(f"cell_size must be an int >= 1, got {cell_size!r}")
        if not (threshold >= 0):
            raise ValueError(f"threshold must be >= 0, got {threshold!r}")
        if isinstance(update_every, bool) or not isinstance(update_every, int) or update_every < 1:
            raise ValueError(f"update_every must be an int >= 1, got {update_every!r}")
        self.cell_size = cell_size
        self.threshold = float(threshold)
        self._built_from = None  # (weak references to, and versions of) the tensors bounded
        self.update_every = update_every
        self._calls = 0
        self.update(grid)

    @torch.no_grad()
    def update(self, grid) -> "MajorantGrid":
        """Rebuild every bound from the medium's current values (call after changing the density)."""
        if not has_bounds_grid(grid):
            raise TypeError(
                f"MajorantGrid needs a medium with bounds_grid(cell_size, threshold) (a DenseGrid has it); "
                f"{type(grid).__name__} has none: pass an OccupancyGrid(medium, resolution=...) to skip for it"
            )
        self._built_from = _fingerprint(grid)
        bounds = grid.bounds_grid(self.cell_size, self.threshold)
        self._set(grid, bounds.majorant, bounds.minorant, bounds.occupancy, bounds.cell, bounds.all_occupied)
        return self

    def _set(self, grid, majorant: Tensor, minorant: Tensor, occupancy: Tensor, cell: Tensor,
             all_occupied: Optional[bool] = None) -> None:
        self.majorant, self.minorant, self.occupancy = majorant, minorant, occupancy
        # Nothing to skip anywhere (a host read, unless the medium knew).
        self.all_occupied = bool(occupancy.all()) if all_occupied is None else all_occupied
        self._pooled = {}  # interval-window poolings of these grids, by (what, span)
        self.box = grid.bounds.detach().clone()
        self.lo = self.box[0]
        self.cell = cell
        self.resolution = _layout(grid, majorant)

    def maybe_update(self, grid) -> bool:
        """Count a call and rebuild on every ``update_every``-th one; returns whether it rebuilt."""
        self._calls += 1
        if self._calls % self.update_every == 0:
            self.update(grid)
            return True
        return False

    @torch.no_grad()
    def violations(self, grid) -> int:
        """Coarse cells where the grid's current density leaves [minorant, majorant] (reads the data).

        Costs one rebuild's pooling; 0 means every bound still holds.
        """
        self.check_compatible(grid)
        bounds = grid.bounds_grid(self.cell_size, self.threshold)
        majorant, minorant = bounds.majorant, bounds.minorant
        above, below = majorant > self.majorant, minorant < self.minorant
        return int((above | below).sum())

    @property
    def occupied_fraction(self) -> float:
        """Fraction of coarse cells that are occupied (reads the data)."""
        return float(self.occupancy.float().mean())

    @property
    def skips_exactly(self) -> bool:
        """Whether skipping with this grid is exact in values and gradients: threshold 0 (only
        exactly-zero cells are empty), bounds kept current (see :meth:`ensure_current`)."""
        return self.threshold == 0

    def is_current(self, grid) -> bool:
        """Whether this was built from ``grid``'s present density and emission: the same tensors,
        not modified in place since (their version counters). Reads no data. (Writes that bypass
        the version counter, ``tensor.data[...] = ...``, and tensors a medium holds as plain
        attributes rather than parameters or buffers are not seen: call :meth:`update` then.)"""
        if not self._built_from:
            return False
        fields = _fields(grid)
        if len(fields) != len(self._built_from):
            return False
        for (ref, version), tensor in zip(self._built_from, fields):
            if (ref is None) != (tensor is None):
                return False
            if tensor is not None and (ref() is not tensor or version != _version(tensor)):
                return False
        return True

    def ensure_current(self, grid) -> "MajorantGrid":
        """Check that this fits ``grid`` (:meth:`check_compatible`) and rebuild it (:meth:`update`)
        if the grid's density or emission changed since it was built — a new tensor, or the
        same one modified in place (an optimizer step): stale bounds are never used. The
        renderer calls this on every use."""
        self.check_compatible(grid)
        if not self.is_current(grid):
            self.update(grid)
        return self

    def check_compatible(self, grid) -> None:
        """ValueError if this was built for a grid of another resolution or box."""
        layout = _layout(grid, self.majorant)
        if layout != self.resolution or not torch.equal(grid.bounds.detach(), self.box):
            raise ValueError(
                f"majorant grid was built for resolution {self.resolution} in the box {self.box.tolist()}, "
                f"got a grid of resolution {layout} in the box {grid.bounds.detach().tolist()}"
            )

    def pooled(self, what: str, step: float, margin: float) -> Tensor:
        """``"occupancy"`` (any) or ``"minorant"`` (min) over the cells an interval of
        ``step`` (end points widened by ``margin``) can touch, cached while that grid is
        unchanged. An interval shorter than a coarse cell spans at most 2 cells per axis,
        so the windows are 2 wide; longer steps widen them."""
        span = self._span(step, margin)
        if what not in ("occupancy", "minorant"):
            raise ValueError(f"what must be 'occupancy' or 'minorant', got {what!r}")
        source = getattr(self, what)
        # Valid while the attribute is the same tensor, unmodified in place. Inference-mode
        # tensors have no version counter: their poolings are not cached.
        version = None if source.is_inference() else source._version
        cached = self._pooled.get((what, span))
        if cached is None or cached[0] is not source or version is None or cached[1] != version:
            if what == "occupancy":
                pooled = window_reduce(source, span, True)
                summary = float(pooled.float().mean())  # the occupied fraction (a host read, once)
            else:
                pooled, summary = window_reduce(source, span, False), None
            cached = (source, version, pooled, summary)
            self._pooled[(what, span)] = cached
        return cached[2]

    def pooled_groups(self, step: float, margin: float, every: int) -> Tensor:
        """``pooled("occupancy", step, margin)`` pooled once more over the windows of ``every``
        intervals: false where a whole group of intervals can skip at once (cached with it)."""
        base = self.pooled("occupancy", step, margin)
        key = ("groups", self._span(step, margin), self._span(every * step, margin))
        cached = self._pooled.get(key)
        if cached is None or cached[0] is not base:  # rebuilt with its base
            cached = (base, window_reduce(base, key[2], True))
            self._pooled[key] = cached
        return cached[1]

    def coarse_majorant(self, cells: int) -> Tuple[Tensor, Tensor]:
        """The majorant over blocks of ``k = ceil(max(Dc, Hc, Wc) / cells)`` coarse cells per axis
        (about ``cells`` blocks along the longest axis) and the block size `(3,)` in world units,
        cached while the majorant is unchanged. Each block's value is the density's maximum
        over the block's footprint, as :func:`footprint_max` at ``k * cell_size`` would give."""
        k = max(1, -(-max(self.majorant.shape) // cells))
        key = ("coarse", k)
        cached = self._pooled.get(key)
        if cached is None or cached[0] is not self.majorant:  # rebuilt with the majorant
            blocks = window_reduce(self.majorant, k - 1, True)[::k, ::k, ::k].contiguous()
            cached = (self.majorant, blocks, self.cell * k)
            self._pooled[key] = cached
        return cached[1], cached[2]

    def _span(self, step: float, margin: float) -> int:
        """Coarse cells past its first that an interval of ``step`` (widened by ``margin``) can reach."""
        return int(math.ceil((step + 2 * margin) / float(self.cell.min())))

    def pooled_occupied_fraction(self, step: float, margin: float) -> float:
        """Fraction of the cells occupied in ``pooled("occupancy", step, margin)``, cached with it."""
        self.pooled("occupancy", step, margin)
        span = self._span(step, margin)
        return self._pooled[("occupancy", span)][3]


def _fields(grid) -> tuple:
    """The tensors a majorant grid is derived from: a voxel grid's density and emission (or
    None); a module's parameters and buffers; else none (never current: rebuilt on each use)."""
    fields = voxel_fields(grid)
    if fields is not None:
        return fields
    if isinstance(grid, torch.nn.Module):
        return tuple(grid.parameters()) + tuple(grid.buffers())
    return ()


def _layout(grid, majorant: Tensor) -> tuple:
    """What a majorant grid must match besides the corner: a voxel grid's resolution, else the
    coarse shape."""
    fields = voxel_fields(grid)
    return tuple(fields[0].shape) if fields is not None else tuple(majorant.shape)


def _version(tensor: Tensor) -> Optional[int]:
    """The in-place version counter (inference tensors have none: they cannot change later)."""
    return None if tensor.is_inference() else tensor._version


def _fingerprint(grid) -> tuple:
    """(weak reference, version) of each of the grid's fields, for :meth:`MajorantGrid.is_current`
    (a weak reference: a freed tensor's address may be reused by a new one)."""
    return tuple((None, None) if t is None else (weakref.ref(t), _version(t)) for t in _fields(grid))


class OccupancyGrid(MajorantGrid):
    """An occupancy the training loop owns: training-time skipping, by name (nerfacc style).

    **Cells marked empty are treated as empty and get no gradient.** The grid is
    built from the density at construction and at every :meth:`update` (or every
    ``update_every``-th :meth:`maybe_update`): cells whose density majorant is at or
    below ``threshold`` are empty until the next update, whatever the density does
    meanwhile. The renderer never rebuilds it (a :class:`MajorantGrid` it rebuilds
    when the density changed) and adds no gradient for what it skips, so matter can
    only grow where the occupancy says there may be some: refresh it as the fit goes
    (e.g. every 16 steps), with a small threshold. With an occupancy grid a ray does
    not stop early (early termination needs bounds of the current density).

    A medium without :meth:`~torchvol.Medium.bounds_grid` (an MLP, a hash grid) gets an
    *estimated* occupancy: its fields are looked up at ``samples_per_cell`` jittered
    points in each of ``resolution`` cells per axis (uniform in the cell, a random view
    direction each for a view-dependent medium), and a cell is occupied where some lookup has
    density above ``threshold`` (or, in ``"source"`` mode, emission above it in absolute value). That is an estimate, not a bound: thin matter between the
    points can be missed, which is the caller's trade (more points, a lower threshold).
    Such a grid drives skipping only (the tracking estimators need true bounds).

    Args:
        grid: the medium to derive the occupancy from.
        threshold: cells whose density majorant is <= this are empty (default 0.01).
        cell_size, update_every: as :class:`MajorantGrid` (``cell_size`` for media with bounds).
        resolution: coarse cells per axis of an estimated occupancy (an int or (x, y, z) counts).
        samples_per_cell: lookups per cell of an estimated occupancy, at uniform random points.
        seed: of those points (each update draws new ones).

    Example:
        >>> from torchvol import DenseGrid
        >>> density = torch.zeros(8, 8, 8); density[2:4, 2:4, 2:4] = 1.0
        >>> occupancy = OccupancyGrid(DenseGrid(density, [[0.0, 0, 0], [1, 1, 1]]), threshold=0.01)
        >>> int(occupancy.occupancy.sum()), occupancy.skips_exactly
        (27, False)
    """

    def __init__(self, grid, threshold: float = 0.01, cell_size: int = 2, update_every: int = 16,
                 resolution=32, samples_per_cell: int = 8, seed: int = 0):
        counts = (resolution,) * 3 if isinstance(resolution, int) and not isinstance(resolution, bool) else resolution
        if not (isinstance(counts, (tuple, list)) and len(counts) == 3
                and all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in counts)):
            raise ValueError(f"resolution must be an int >= 1 or three of them (x, y, z), got {resolution!r}")
        if isinstance(samples_per_cell, bool) or not isinstance(samples_per_cell, int) or samples_per_cell < 1:
            raise ValueError(f"samples_per_cell must be an int >= 1, got {samples_per_cell!r}")
        self.estimate_resolution = tuple(counts)
        self.samples_per_cell = samples_per_cell
        self._generator = torch.Generator().manual_seed(seed)
        super().__init__(grid, cell_size=cell_size, threshold=threshold, update_every=update_every)

    @torch.no_grad()
    def update(self, grid) -> "OccupancyGrid":
        """Rebuild the occupancy from the medium's current fields."""
        self.estimated = not has_bounds_grid(grid)
        if self.estimated:
            self._built_from = _fingerprint(grid)
            occupancy, cell = self._estimate(grid)
            zeros = torch.zeros(occupancy.shape, dtype=grid.bounds.dtype, device=grid.bounds.device)
            self._set(grid, zeros, zeros, occupancy, cell)
            return self
        super().update(grid)
        self.minorant = torch.zeros_like(self.minorant)  # no stops from bounds of an older density
        return self

    def _estimate(self, grid) -> Tuple[Tensor, Tensor]:
        """(occupancy `(Dc, Hc, Wc)`, cell `(3,)`) from lookups at jittered points of each cell."""
        bounds = grid.bounds.detach()
        nx, ny, nz = self.estimate_resolution
        counts = bounds.new_tensor([nx, ny, nz])
        cell = (bounds[1] - bounds[0]) / counts
        axes = [torch.arange(n, dtype=bounds.dtype, device=bounds.device) for n in (nz, ny, nx)]
        corner = torch.stack(torch.meshgrid(*axes, indexing="ij")[::-1], dim=-1).reshape(-1, 1, 3)  # (x, y, z)
        jitter = torch.rand((corner.shape[0], self.samples_per_cell, 3), generator=self._generator, dtype=bounds.dtype)
        points = (bounds[0] + (corner + jitter.to(bounds.device)) * cell).reshape(-1, 3)
        sample = field_sampler(grid, emission=grid.emission_mode == "source" and grid.channels is not None)
        directions = None
        if view_dependent(grid):  # emission may depend on it: a random direction per point
            directions = torch.randn(points.shape, generator=self._generator, dtype=points.dtype).to(points.device)
            directions = torch.nn.functional.normalize(directions, dim=-1)
        occupied = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        for lo in range(0, points.shape[0], 1 << 18):
            hi = lo + (1 << 18)
            density, emission = sample(points[lo:hi], None if directions is None else directions[lo:hi])
            hit = ~(density.reshape(-1) <= self.threshold)
            if emission is not None:
                hit |= ~(emission.abs().amax(dim=-1) <= self.threshold)
            occupied[lo:hi] = hit
        return occupied.reshape(nz, ny, nx, -1).any(dim=-1), cell

    @property
    def skips_exactly(self) -> bool:
        return False

    def ensure_current(self, grid) -> "OccupancyGrid":
        """Only :meth:`check_compatible`: the training loop decides when to update."""
        self.check_compatible(grid)
        return self
