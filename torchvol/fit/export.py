"""Export grids to Mitsuba 3's ``gridvolume`` binary format (``.vol``), and read them back.

The format (Mitsuba 3, ``src/volumes/grid.cpp``; the same as Mitsuba 0.6's) is little-endian:

=========  ===========================================================================
bytes      content
=========  ===========================================================================
0-2        ASCII ``V``, ``O``, ``L``
3          uint8 file format version: 3
4-7        int32 encoding: 1 (float32; the only one Mitsuba reads)
8-19       int32 ``xres``, ``yres``, ``zres``: cells along x, y, z (W, H, D)
20-23      int32 ``channels`` (Mitsuba's ``gridvolume`` evaluates 1, 3 or 6)
24-47      float32 bounding box ``xmin, ymin, zmin, xmax, ymax, zmax``
48-        float32 data, ``data[((z * yres + y) * xres + x) * channels + c]``: x fastest,
           then y, then z, channels interleaved innermost
=========  ===========================================================================

so a file is ``48 + 4 * C * D * H * W`` bytes. torchvol's grids (docs/design.md §1) have the
same convention as ``gridvolume``: ``density[k, j, i]`` `(D, H, W)` is the value at the centre
of cell (i, j, k), x along the last axis, channels first: ``volume[c, k, j, i]`` `(C, D, H, W)`
is written as ``data[((k * H + j) * W + i) * C + c]``.

**The bounding box in the file is not used by Mitsuba by default.** A ``gridvolume`` loaded
with ``{"type": "gridvolume", "filename": ...}`` lives on the unit cube ``[0, 1]^3`` (then
``to_world``), whatever the file's box says (checked with Mitsuba 3.9.1); pass
``"use_grid_bbox": True`` to place it in the file's box, or ``"to_world":
translate(lo) @ scale(hi - lo)``.

Example:
    >>> import os, tempfile, torch
    >>> path = os.path.join(tempfile.mkdtemp(), "density.vol")
    >>> density = torch.rand(3, 4, 5)                        # (D, H, W): x has 5 cells
    >>> write_mitsuba_vol(path, density, [[-1.0, -1, -1], [1, 1, 1]])
    >>> volume, bounds = read_mitsuba_vol(path)
    >>> volume.shape, os.path.getsize(path) == 48 + 4 * 3 * 4 * 5
    ((1, 3, 4, 5), True)
"""
import os
import struct
from typing import Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from ..core.io import atomic_open
from ..core.grid import DenseGrid

__all__ = ["write_mitsuba_vol", "read_mitsuba_vol", "write_grid_vol", "VOL_HEADER", "VOL_HEADER_SIZE"]

PathLike = Union[str, "os.PathLike[str]"]
ArrayLike = Union[Tensor, np.ndarray]

#: ``struct`` layout of the 48-byte header: magic, version, encoding, xres, yres, zres,
#: channels, xmin, ymin, zmin, xmax, ymax, zmax (little-endian, no padding).
VOL_HEADER = "<3sBi3ii6f"
VOL_HEADER_SIZE = struct.calcsize(VOL_HEADER)  # 48
_MAGIC = b"VOL"
_VERSION = 3
_ENCODING_FLOAT32 = 1
_INT32_MAX = 2**31 - 1


def _as_numpy(name: str, value: object) -> np.ndarray:
    """A tensor (detached, to CPU) or numpy array as a numpy array of real numbers; TypeError otherwise."""
    if isinstance(value, Tensor):
        if value.is_complex() or value.dtype == torch.bool:
            raise TypeError(f"{name} must hold real numbers, got dtype {value.dtype}")
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise TypeError(f"{name} must hold real numbers, got dtype {value.dtype}")
        return value
    raise TypeError(f"{name} must be a torch.Tensor or a numpy.ndarray, got {type(value).__name__}")


def _as_bounds(bounds: object) -> np.ndarray:
    """``bounds`` `(2, 3)` as float32 numpy, finite, min < max; TypeError / ValueError otherwise."""
    if isinstance(bounds, (Tensor, np.ndarray)):
        array = _as_numpy("bounds", bounds)
    else:
        try:
            array = np.asarray(bounds, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise TypeError(f"bounds must be a tensor, an array or a sequence of numbers, "
                            f"got {type(bounds).__name__}") from error
    if array.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3): [[xmin, ymin, zmin], [xmax, ymax, zmax]], "
                         f"got {tuple(array.shape)}")
    array = array.astype(np.float32)  # the file holds float32: check what it will hold
    if not np.isfinite(array).all():
        raise ValueError(f"bounds must be finite (in float32), got {array.tolist()}")
    if not (array[0] < array[1]).all():
        raise ValueError(f"bounds must have min < max on every axis (in float32), "
                         f"got min {array[0].tolist()} max {array[1].tolist()}")
    return array


def write_mitsuba_vol(path: PathLike, volume: ArrayLike, bounds: Union[ArrayLike, Sequence[Sequence[float]]]) -> None:
    """Write ``volume`` in Mitsuba 3's ``gridvolume`` binary format (see the module docstring).

    The file is written atomically: to a temporary file in the same folder, then renamed
    over ``path``, so a reader sees the old file or the new one, never half of one; on any
    error the temporary file is removed and an existing ``path`` is left as it was. The new
    file gets the permissions of the file it replaces, or those of a newly created file.

    Args:
        path: the ``.vol`` file to write.
        volume: a ``torch.Tensor`` (detached and copied to the CPU) or ``numpy.ndarray`` of
            real numbers, `(D, H, W)` (one channel: ``volume[k, j, i]``, x along the last
            axis, as ``DenseGrid.density``) or `(C, D, H, W)` (channels first, as
            ``DenseGrid.emission``). Stored as float32; every value must be finite in float32.
            Mitsuba's ``gridvolume`` evaluates grids of 1, 3 or 6 channels.
        bounds: the box, `(2, 3)`: `[[xmin, ymin, zmin], [xmax, ymax, zmax]]`, min < max,
            finite (stored as float32).

    Raises:
        TypeError: ``volume`` is not a tensor or array of real numbers, or ``bounds`` is not numeric.
        ValueError: ``volume`` is not `(D, H, W)` or `(C, D, H, W)` with every size >= 1, has
            NaN / inf values (or values beyond float32's range); ``bounds`` is not `(2, 3)`,
            finite, with min < max.

    Example:
        >>> import os, tempfile, torch
        >>> path = os.path.join(tempfile.mkdtemp(), "emission.vol")
        >>> write_mitsuba_vol(path, torch.rand(3, 8, 8, 8), [[0.0, 0, 0], [2, 1, 1]])  # (C, D, H, W)
        >>> os.path.getsize(path)
        6192
    """
    array = _as_numpy("volume", volume)
    if array.ndim not in (3, 4) or min(array.shape) < 1:
        raise ValueError(f"volume must have shape (D, H, W) or (C, D, H, W) with every size >= 1, "
                         f"got {tuple(array.shape)}")
    if array.ndim == 3:
        array = array[None]
    if max(array.shape) > _INT32_MAX or array.size * 4 > np.iinfo(np.int64).max - VOL_HEADER_SIZE:
        raise ValueError(f"volume of shape {tuple(array.shape)} is too large for the .vol format (int32 sizes)")
    box = _as_bounds(bounds)
    with np.errstate(over="ignore", invalid="ignore"):
        data = np.ascontiguousarray(np.moveaxis(array, 0, -1), dtype="<f4")  # (D, H, W, C), x before c
    if not np.isfinite(data).all():
        bad = int((~np.isfinite(data)).sum())
        raise ValueError(f"volume must be finite (in float32), got {bad} NaN/inf entries in a volume of shape "
                         f"{tuple(array.shape)}")
    channels, depth, height, width = array.shape
    header = struct.pack(VOL_HEADER, _MAGIC, _VERSION, _ENCODING_FLOAT32, width, height, depth, channels,
                         *box[0].tolist(), *box[1].tolist())

    with atomic_open(path) as file:
        file.write(header)
        file.write(memoryview(data).cast("B"))


def read_mitsuba_vol(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read a Mitsuba ``gridvolume`` file (version 3, float32 encoding).

    Args:
        path: the ``.vol`` file.

    Returns:
        ``(volume, bounds)``: ``volume`` `(C, D, H, W)` float32 (``volume[c, k, j, i]``, x along
        the last axis: ``volume[0]`` is a ``DenseGrid`` density for a one-channel file) and
        ``bounds`` `(2, 3)` float32 `[[xmin, ymin, zmin], [xmax, ymax, zmax]]` as stored.

    Raises:
        ValueError: the file (named in the message) does not start with ``VOL``, is not version 3
            or float32-encoded, has non-positive sizes, or its size is not
            ``48 + 4 * C * D * H * W`` bytes.

    Example:
        >>> import os, tempfile, numpy as np
        >>> path = os.path.join(tempfile.mkdtemp(), "grid.vol")
        >>> write_mitsuba_vol(path, np.arange(24.0).reshape(2, 3, 4), [[0, 0, 0], [4, 3, 2]])
        >>> volume, bounds = read_mitsuba_vol(path)
        >>> float(volume[0, 1, 2, 3]), volume.dtype, bounds[1].tolist()
        (23.0, dtype('float32'), [4.0, 3.0, 2.0])
    """
    name = os.fspath(path)
    with open(name, "rb") as file:
        header = file.read(VOL_HEADER_SIZE)
        if len(header) < VOL_HEADER_SIZE:
            raise ValueError(f"{name} is not a Mitsuba .vol file: it has {len(header)} bytes, "
                             f"less than the {VOL_HEADER_SIZE}-byte header")
        magic, version, encoding, width, height, depth, channels, *box = struct.unpack(VOL_HEADER, header)
        if magic != _MAGIC:
            raise ValueError(f"{name} is not a Mitsuba .vol file: it starts with {magic!r}, not {_MAGIC!r}")
        if version != _VERSION:
            raise ValueError(f"{name} is a .vol file of version {version}; only version {_VERSION} is read")
        if encoding != _ENCODING_FLOAT32:
            raise ValueError(f"{name} has encoding {encoding}; only {_ENCODING_FLOAT32} (float32) is read")
        if min(width, height, depth, channels) < 1:
            raise ValueError(f"{name} has sizes xres={width}, yres={height}, zres={depth}, channels={channels}; "
                             f"all must be >= 1")
        count = channels * depth * height * width
        expected = VOL_HEADER_SIZE + 4 * count
        actual = os.fstat(file.fileno()).st_size
        if actual != expected:
            raise ValueError(f"{name} has {actual} bytes, but its header (xres={width}, yres={height}, "
                             f"zres={depth}, channels={channels}) needs {VOL_HEADER_SIZE} + 4 * {count} = {expected}")
        data = np.frombuffer(file.read(4 * count), dtype="<f4")
    if data.size != count:  # the file changed while it was read
        raise ValueError(f"{name} ended after {VOL_HEADER_SIZE + 4 * data.size} bytes, expected {expected}")
    volume = np.ascontiguousarray(np.moveaxis(data.reshape(depth, height, width, channels), -1, 0), dtype=np.float32)
    return volume, np.asarray(box, dtype=np.float32).reshape(2, 3)


def write_grid_vol(path: PathLike, grid: DenseGrid) -> None:
    """Write a ``DenseGrid``'s density (detached, on the CPU, float32) in its bounds as a ``.vol`` file.

    Load it in Mitsuba 3 with ``{"type": "gridvolume", "filename": path, "use_grid_bbox": True}``
    (without ``use_grid_bbox`` Mitsuba ignores the box in the file and puts the grid on the
    unit cube; see the module docstring), e.g. as the ``sigma_t`` of a ``heterogeneous`` medium.

    Args:
        path: the ``.vol`` file to write (atomically, see :func:`write_mitsuba_vol`).
        grid: a :class:`torchvol.DenseGrid`; its ``density`` `(D, H, W)` and ``bounds`` `(2, 3)`.

    Raises:
        TypeError: ``grid`` is not a ``DenseGrid``.
        ValueError: as :func:`write_mitsuba_vol` (e.g. a density beyond float32's range).
    """
    if not isinstance(grid, DenseGrid):
        raise TypeError(f"grid must be a torchvol.DenseGrid, got {type(grid).__name__}")
    density = grid.density.detach().to(device="cpu", dtype=torch.float32)
    write_mitsuba_vol(path, density, grid.bounds.detach().to(device="cpu", dtype=torch.float32))
