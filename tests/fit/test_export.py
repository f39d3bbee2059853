"""torchvol.fit.export: Mitsuba 3 ``gridvolume`` (.vol) files, written and read back, and read by Mitsuba.

The first tests need only numpy: the exact bytes of the format, round trips, bad input, and
atomic writes. The Mitsuba tests load the written file in Mitsuba 3 (``scalar_rgb``) and check
that it sees the same field torchvol sees, point by point and in a rendered transmittance
image; they are skipped where Mitsuba is not installed (failed under TORCHVOL_REQUIRE_MITSUBA=1,
as the other Mitsuba tests, through ``conftest.skip_module_unless_mitsuba``, called per test
here so that the tests above still run without Mitsuba).
"""

import errno
import os
import re
import stat
import struct
import tempfile

import numpy as np
import pytest
import torch

import mitsuba_reference
import torchvol as tv
from conftest import skip_module_unless_mitsuba
from torchvol.fit.export import VOL_HEADER, VOL_HEADER_SIZE, read_mitsuba_vol, write_grid_vol, write_mitsuba_vol

BOUNDS = np.array([[-0.7, -0.5, -0.3], [0.9, 0.6, 0.5]])  # non-unit, non-cubic, off-centre


def distinct_volume(shape, seed=0):
    """Values that differ at every index (any transposition or reordering changes them)."""
    generator = np.random.default_rng(seed)
    return (np.arange(np.prod(shape)).reshape(shape) + generator.random(shape)).astype(np.float32)


def lumpy_density(shape=(8, 10, 12), seed=0):
    """A smooth, lumpy, non-cubic extinction field (max ~4.4) with an empty corner (12 % zeros)."""
    generator = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in shape), indexing="ij")
    density = (1.5 + 1.2 * np.sin(2.5 * x + 0.5) * np.cos(2 * y - 0.3)
               + 2.0 * np.exp(-4 * ((x - 0.3) ** 2 + (y + 0.2) ** 2 + (z - 0.1) ** 2)) + 0.3 * generator.random(shape))
    density[(x < -0.4) & (z > 0.2)] = 0.0
    return np.clip(density, 0.0, None)


def listing(folder):
    return sorted(os.listdir(folder))


# --------------------------------------------------------------------------------------------
# the format
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(3, 4, 5), (2, 3, 4, 5), (1, 1, 1), (6, 1, 2, 7)], ids=str)
def test_header_bytes_layout_and_round_trip(tmp_path, shape):
    volume = distinct_volume(shape)
    path = tmp_path / "grid.vol"
    write_mitsuba_vol(path, volume, BOUNDS)
    C, D, H, W = (1,) + shape if len(shape) == 3 else shape
    raw = path.read_bytes()
    assert len(raw) == 48 + 4 * C * D * H * W == os.path.getsize(path)
    assert VOL_HEADER_SIZE == 48
    assert raw[:3] == b"VOL"
    assert raw[3] == 3  # uint8 version
    assert struct.unpack("<i", raw[4:8]) == (1,)  # float32 encoding
    assert struct.unpack("<3i", raw[8:20]) == (W, H, D)  # xres, yres, zres
    assert struct.unpack("<i", raw[20:24]) == (C,)
    np.testing.assert_array_equal(struct.unpack("<6f", raw[24:48]), BOUNDS.astype(np.float32).reshape(-1))
    assert struct.unpack(VOL_HEADER, raw[:48])[:7] == (b"VOL", 3, 1, W, H, D, C)
    data = np.frombuffer(raw[48:], dtype="<f4")
    full = volume.reshape(C, D, H, W)
    for c in range(C):
        for z in range(D):
            for y in range(H):
                for x in range(W):
                    assert data[((z * H + y) * W + x) * C + c] == full[c, z, y, x]

    again, bounds = read_mitsuba_vol(path)
    assert again.shape == (C, D, H, W) and again.dtype == np.float32 and again.flags.c_contiguous
    np.testing.assert_array_equal(again, full)
    assert bounds.shape == (2, 3) and bounds.dtype == np.float32
    np.testing.assert_array_equal(bounds, BOUNDS.astype(np.float32))


def test_tensors_and_other_dtypes_write_the_same_file(tmp_path):
    volume = distinct_volume((2, 3, 4, 5)).astype(np.float64)
    write_mitsuba_vol(tmp_path / "numpy.vol", volume, BOUNDS)
    tensor = torch.tensor(volume, requires_grad=True)  # detached for writing
    write_mitsuba_vol(str(tmp_path / "torch.vol"), tensor, torch.tensor(BOUNDS))
    write_mitsuba_vol(tmp_path / "list-bounds.vol", tensor.float(), BOUNDS.tolist())
    first = (tmp_path / "numpy.vol").read_bytes()
    assert (tmp_path / "torch.vol").read_bytes() == first == (tmp_path / "list-bounds.vol").read_bytes()

    integers = np.arange(60).reshape(3, 4, 5)
    write_mitsuba_vol(tmp_path / "int.vol", integers, BOUNDS)
    np.testing.assert_array_equal(read_mitsuba_vol(tmp_path / "int.vol")[0][0], integers)
    strided = torch.tensor(distinct_volume((5, 4, 3))).permute(2, 1, 0)  # non-contiguous (3, 4, 5)
    write_mitsuba_vol(tmp_path / "strided.vol", strided, BOUNDS)
    np.testing.assert_array_equal(read_mitsuba_vol(tmp_path / "strided.vol")[0][0], strided.numpy())


def test_write_grid_vol_writes_density_and_bounds(tmp_path):
    density = torch.nn.Parameter(torch.tensor(lumpy_density(), dtype=torch.float64))
    grid = tv.DenseGrid(density, torch.tensor(BOUNDS), emission=torch.rand(3, 8, 10, 12, dtype=torch.float64))
    write_grid_vol(tmp_path / "grid.vol", grid)
    volume, bounds = read_mitsuba_vol(tmp_path / "grid.vol")
    assert volume.shape == (1, 8, 10, 12)
    np.testing.assert_array_equal(volume[0], density.detach().numpy().astype(np.float32))
    np.testing.assert_array_equal(bounds, BOUNDS.astype(np.float32))
    with pytest.raises(TypeError, match="grid must be a torchvol.DenseGrid, got Tensor"):
        write_grid_vol(tmp_path / "bad.vol", density.detach())


def test_permissions_are_those_of_a_new_file_or_of_the_replaced_one(tmp_path):
    path = tmp_path / "grid.vol"
    write_mitsuba_vol(path, np.ones((2, 2, 2)), BOUNDS)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~umask  # not mkstemp's 0o600
    os.chmod(path, 0o640)
    write_mitsuba_vol(path, np.zeros((2, 2, 2)), BOUNDS)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "volume, bounds, error, message",
    [
        (np.ones((4, 5)), BOUNDS, ValueError, r"volume must have shape \(D, H, W\) or \(C, D, H, W\).*got \(4, 5\)"),
        (np.ones((1, 2, 3, 4, 5)), BOUNDS, ValueError, r"volume must have shape .*got \(1, 2, 3, 4, 5\)"),
        (np.ones((0, 4, 5)), BOUNDS, ValueError, r"every size >= 1, got \(0, 4, 5\)"),
        (np.ones((3, 0, 4, 5)), BOUNDS, ValueError, r"every size >= 1, got \(3, 0, 4, 5\)"),
        (np.array([[[1.0, np.nan]]]), BOUNDS, ValueError, r"volume must be finite .*1 NaN/inf entries.*\(1, 1, 1, 2\)"),
        (torch.tensor([[[np.inf, -np.inf]]]), BOUNDS, ValueError, r"volume must be finite .*2 NaN/inf"),
        (np.full((1, 1, 2), 1e39), BOUNDS, ValueError, r"volume must be finite \(in float32\)"),  # float32 overflow
        ([[[1.0]]], BOUNDS, TypeError, r"volume must be a torch.Tensor or a numpy.ndarray, got list"),
        (torch.ones(2, 2, 2, dtype=torch.bool), BOUNDS, TypeError,
         r"volume must hold real numbers, got dtype torch.bool"),
        (np.ones((2, 2, 2), dtype=complex), BOUNDS, TypeError, r"volume must hold real numbers, got dtype complex128"),
        (np.ones((2, 2, 2)), BOUNDS.T, ValueError, r"bounds must have shape \(2, 3\).*got \(3, 2\)"),
        (np.ones((2, 2, 2)), [0.0, 0, 0, 1, 1, 1], ValueError, r"bounds must have shape \(2, 3\).*got \(6,\)"),
        (np.ones((2, 2, 2)), [[0.0, 0, 0], [1, 0, 1]], ValueError,
         r"bounds must have min < max.*max \[1.0, 0.0, 1.0\]"),
        (np.ones((2, 2, 2)), [[0.0, 0, np.nan], [1, 1, 1]], ValueError, r"bounds must be finite"),
        (np.ones((2, 2, 2)), "box", TypeError, r"bounds must be a tensor, an array or a sequence of numbers, got str"),
    ],
    ids=["2d", "5d", "empty", "empty-channels", "nan", "inf", "float32-overflow", "list", "bool", "complex",
         "bounds-transposed", "bounds-flat", "bounds-empty-box", "bounds-nan", "bounds-str"],
)
def test_bad_input_is_refused_and_writes_nothing(tmp_path, volume, bounds, error, message):
    with pytest.raises(error, match=message):
        write_mitsuba_vol(tmp_path / "grid.vol", volume, bounds)
    assert listing(tmp_path) == []


def _header(width=5, height=4, depth=3, channels=1, magic=b"VOL", version=3, encoding=1):
    return struct.pack(VOL_HEADER, magic, version, encoding, width, height, depth, channels, 0, 0, 0, 1, 1, 1)


@pytest.mark.parametrize(
    "content, message",
    [
        (_header(magic=b"VOX") + bytes(240), r"is not a Mitsuba .vol file: it starts with b'VOX'"),
        (_header(version=2) + bytes(240), r"is a .vol file of version 2; only version 3"),
        (_header(encoding=2) + bytes(240), r"has encoding 2; only 1 \(float32\)"),
        (_header(channels=0), r"channels=0; all must be >= 1"),
        (_header() + bytes(236), r"has 284 bytes, but its header .* needs 48 \+ 4 \* 60 = 288"),
        (_header() + bytes(244), r"has 292 bytes"),
        (b"VOL\x03" + bytes(6), r"it has 10 bytes, less than the 48-byte header"),
    ],
    ids=["magic", "version", "encoding", "no-channels", "truncated", "too-long", "short-header"],
)
def test_bad_files_are_refused_by_name(tmp_path, content, message):
    path = tmp_path / "bad.vol"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + message):
        read_mitsuba_vol(path)


# --------------------------------------------------------------------------------------------
# atomic writes
# --------------------------------------------------------------------------------------------


class _FailingFile:
    """A binary file that writes its first ``limit`` bytes, then raises ``error`` (a full disk)."""

    def __init__(self, file, limit, error):
        self.file, self.limit, self.error, self.written = file, limit, error, 0

    def write(self, data):
        data = bytes(data)
        room = self.limit - self.written
        if len(data) > room:
            self.file.write(data[:room])
            self.file.flush()
            self.written += room
            raise self.error
        self.written += len(data)
        return self.file.write(data)

    def __getattr__(self, name):
        return getattr(self.file, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()


@pytest.mark.parametrize("where", ["data-write", "interrupt", "fsync", "replace"])
def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch, where):
    path = tmp_path / "grid.vol"
    write_mitsuba_vol(path, np.ones((3, 4, 5)), BOUNDS)
    old = path.read_bytes()
    temporaries = []

    real_mkstemp, real_fdopen, real_replace = tempfile.mkstemp, os.fdopen, os.replace

    def mkstemp(*args, **kwargs):
        handle, name = real_mkstemp(*args, **kwargs)
        temporaries.append(name)
        return handle, name

    def fdopen(fd, *args, **kwargs):
        file = real_fdopen(fd, *args, **kwargs)
        if where in ("data-write", "interrupt"):
            error = OSError(errno.ENOSPC, "No space left on device") if where == "data-write" else KeyboardInterrupt()
            return _FailingFile(file, VOL_HEADER_SIZE + 100, error)  # the header and part of the data
        return file

    def fail(*args, **kwargs):
        raise OSError(errno.EIO, f"simulated {where} failure")

    def replace(source, target):
        assert os.path.getsize(source) == 48 + 4 * 2 * 3 * 4 * 5  # complete, but never renamed
        fail()

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "fdopen", fdopen)
    if where == "fsync":
        monkeypatch.setattr(os, "fsync", fail)
    if where == "replace":
        monkeypatch.setattr(os, "replace", replace)

    expected = KeyboardInterrupt if where == "interrupt" else OSError
    with pytest.raises(expected):
        write_mitsuba_vol(path, np.zeros((2, 3, 4, 5)), BOUNDS)
    monkeypatch.undo()
    assert os.replace is real_replace and tempfile.mkstemp is real_mkstemp
    assert len(temporaries) == 1 and os.path.dirname(temporaries[0]) == str(tmp_path)  # written beside the target
    assert listing(tmp_path) == ["grid.vol"]  # the temporary is gone
    assert path.read_bytes() == old
    write_mitsuba_vol(path, np.zeros((2, 3, 4, 5)), BOUNDS)  # and a later write works
    assert listing(tmp_path) == ["grid.vol"] and read_mitsuba_vol(path)[0].shape == (2, 3, 4, 5)


# --------------------------------------------------------------------------------------------
# Mitsuba 3 reads the same field
# --------------------------------------------------------------------------------------------


@pytest.fixture
def mi():
    """Mitsuba with the ``scalar_rgb`` variant set (the project's helper), or the test is skipped."""
    skip_module_unless_mitsuba()  # outside module scope it skips (or fails) just the test
    return mitsuba_reference._mitsuba()


@pytest.mark.parametrize("channels", [1, 3])
def test_same_bytes_as_mitsubas_own_writer_and_reader(tmp_path, mi, channels):
    volume = distinct_volume((channels, 3, 4, 5))
    ours, theirs = tmp_path / "ours.vol", tmp_path / "theirs.vol"
    mi.VolumeGrid(np.ascontiguousarray(np.moveaxis(volume, 0, -1))).write(str(theirs))  # Mitsuba writes a unit box
    write_mitsuba_vol(ours, volume, [[0.0, 0, 0], [1, 1, 1]])
    assert ours.read_bytes() == theirs.read_bytes()

    write_mitsuba_vol(ours, volume, BOUNDS)
    grid = mi.VolumeGrid(str(ours))
    assert list(grid.size()) == [5, 4, 3] and grid.channel_count() == channels  # (xres, yres, zres)
    np.testing.assert_array_equal(np.array(grid).reshape(3, 4, 5, channels), np.moveaxis(volume, 0, -1))


def _mitsuba_eval(volume, points, channels):
    """Mitsuba's ``Volume.eval_1`` (one channel) or ``eval`` (RGB) at world points `(N, 3)` -> `(N, channels)`."""
    mi = mitsuba_reference._mitsuba()
    it = mi.Interaction3f()
    values = np.empty((len(points), channels))
    for n, point in enumerate(points):
        it.p = mi.Point3f(*map(float, point))
        values[n] = volume.eval_1(it) if channels == 1 else list(volume.eval(it))
    return values


def _points_in_box(bounds, n=300, seed=1):
    """Random points in the box, plus its 8 corners (where only the border values count)."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    corners = np.array([[hi[a] if (c >> a) & 1 else lo[a] for a in range(3)] for c in range(8)])
    return np.concatenate([np.clip(lo + np.random.default_rng(seed).random((n, 3)) * (hi - lo), lo, hi), corners])


@pytest.mark.parametrize("placement", ["use_grid_bbox", "to_world"])
@pytest.mark.parametrize("channels", [1, 3])
def test_mitsuba_gridvolume_evaluates_the_same_field(tmp_path, mi, channels, placement):
    density = torch.tensor(lumpy_density())  # (D, H, W) = (8, 10, 12): x has 12 cells
    noise = torch.rand(8, 10, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    emission = torch.stack([density, 0.5 * density.flip(0), noise])
    grid = tv.DenseGrid(density, torch.tensor(BOUNDS), emission=emission)
    path = tmp_path / "field.vol"
    write_mitsuba_vol(path, density if channels == 1 else emission, BOUNDS)
    lo, hi = BOUNDS
    where = ({"use_grid_bbox": True} if placement == "use_grid_bbox"
             else {"to_world": mitsuba_reference._transform(lo, hi - lo)})
    volume = mi.load_dict({"type": "gridvolume", "filename": str(path), **where})
    np.testing.assert_allclose([list(volume.bbox().min), list(volume.bbox().max)], BOUNDS, rtol=1e-6)

    points = _points_in_box(BOUNDS)  # in torchvol's box (Mitsuba's float32 box differs by ~1e-8)
    theirs = _mitsuba_eval(volume, points, channels)
    fields = grid.lookup(torch.from_numpy(points))
    ours = (fields.density[:, None] if channels == 1 else fields.emission).numpy()
    assert (ours == 0).any() and (theirs[ours == 0] == 0).all()  # the empty corner is empty in both
    # Mitsuba interpolates in float32 (measured: at most 6e-6 relative where the value is not 0, and
    # 3e-7 of the largest value in absolute terms).
    scale = np.abs(ours).max()
    np.testing.assert_allclose(theirs, ours, rtol=1e-5, atol=1e-5 * scale)


def test_mitsuba_ignores_the_files_bounding_box_by_default(tmp_path, mi):
    """Mitsuba 3.9.1: ``{"type": "gridvolume", "filename": ...}`` puts the grid on the unit cube
    [0, 1]^3 whatever box the file holds (only ``use_grid_bbox: True`` or ``to_world`` moves it).
    Pinned here so that a Mitsuba that starts honouring the file's box is noticed."""
    density = torch.tensor(lumpy_density())
    grid = tv.DenseGrid(density, torch.tensor(BOUNDS))
    path = tmp_path / "density.vol"
    write_grid_vol(path, grid)
    volume = mi.load_dict({"type": "gridvolume", "filename": str(path)})
    assert [list(volume.bbox().min), list(volume.bbox().max)] == [[0, 0, 0], [1, 1, 1]]
    unit = _points_in_box(([0.0, 0, 0], [1.0, 1, 1]), n=100, seed=2)
    lo, hi = BOUNDS
    ours = grid.lookup(torch.from_numpy(np.clip(lo + unit * (hi - lo), lo, hi))).density.numpy()[:, None]
    np.testing.assert_allclose(_mitsuba_eval(volume, unit, 1), ours, rtol=1e-5, atol=1e-5 * ours.max())


CAMERA = {"origin": (0.6, -3.2, 1.4), "target": (0.1, 0.05, 0.1), "up": (0.0, 0.0, 1.0), "fov": 30.0,
          "width": 8, "height": 8}


def test_mitsuba_renders_the_same_transmittance(tmp_path, mi):
    """A .vol file written by ``write_grid_vol`` as the extinction of a Mitsuba medium gives the
    transmittance image torchvol renders for the same camera rays, within Mitsuba's noise.

    Mitsuba: ``volpath``, a ``heterogeneous`` medium of albedo 0 (``sigma_t`` = the file, placed
    by its own box through ``use_grid_bbox``) inside a ``null``-BSDF ``cube`` spanning the box,
    a white ``constant`` environment, 8x8 pixels x 4096 spp (box filter). Its pixel is the mean of
    spp independent samples of a value in [0, 1] whose mean is the pixel's transmittance p (delta
    tracking with albedo 0: a sample is 1 if it escapes, 0 if it collides — Mitsuba's image is
    measured to be in steps of 1/spp), so its standard error is at most sqrt(p (1 - p) / spp)
    (< 0.8 %), exactly that for delta tracking. torchvol: ``render(..., background=1)`` averaged
    over 16x16 of Mitsuba's own camera rays per pixel (``mitsuba_reference.camera_rays``),
    whose pixel-integration error (4e-4 at most, at the box's silhouette: 16x16 against 32x32)
    and step error (2e-6: step 0.005 against 0.001) are far below that noise.

    Could fail if: the file's layout or box is wrong (an axis order or a unit-cube box gives
    z^2 in the thousands); Mitsuba changes how it places or interpolates a gridvolume, or its
    estimator stops being unbiased; torchvol's optical depth is off by more than ~2 % (the
    summed-residual check: scaling torchvol's density by 1.02 or 0.98 moves it by +4.4 / -4.5);
    or by chance (the seed is fixed, so not at random: the same image each run; a fresh seed
    fails one of the checks with probability ~1e-4).
    """
    density = torch.tensor(lumpy_density())
    grid = tv.DenseGrid(density, torch.tensor(BOUNDS))
    path = tmp_path / "sigma_t.vol"
    write_grid_vol(path, grid)

    spp, lo, hi = 4096, BOUNDS[0], BOUNDS[1]
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volpath"},
        "sensor": mitsuba_reference._sensor_dict(CAMERA, spp),
        "medium": {
            "type": "heterogeneous",
            "sigma_t": {"type": "gridvolume", "filename": str(path), "use_grid_bbox": True},
            "albedo": 0.0,
            "scale": 1.0,
            "has_spectral_extinction": False,
        },
        "box": {
            "type": "cube",
            "to_world": mitsuba_reference._transform((lo + hi) / 2, (hi - lo) / 2),  # cube spans [-1, 1]^3
            "bsdf": {"type": "null"},
            "interior": {"type": "ref", "id": "medium"},
        },
        "environment": {"type": "constant", "radiance": 1.0},
    })
    image = np.array(mi.render(scene, spp=spp, seed=0), dtype=np.float64)  # (8, 8, 3), all channels equal
    assert image.shape == (8, 8, 3) and np.ptp(image, axis=-1).max() == 0
    theirs = image[..., 0]

    origins, directions = mitsuba_reference.camera_rays(CAMERA, 16)  # (8, 8, 256, 3)
    rays = tv.Rays(torch.from_numpy(origins), torch.from_numpy(directions))
    ours = tv.render(grid, rays, step_size=0.005, background=1.0).radiance[..., 0].mean(dim=2).numpy()

    seen = ours < 1.0  # pixels with some medium in them (here 45 of 64)
    assert seen.sum() > 30 and ours.min() < 0.1  # a real test: dense and thin pixels alike
    # Pixels whose rays all miss the box or cross only the empty corner: exactly 1 in both.
    np.testing.assert_array_equal(theirs[~seen], 1.0)
    se = np.sqrt(ours[seen] * (1 - ours[seen]) / spp)
    z = (theirs[seen] - ours[seen]) / se
    # Measured, seed 0: mean z^2 0.98, max |z| 1.9, summed -1.2 (largest |difference| 0.012, se <= 0.0078);
    # other seeds (3, 6, ..., 15): mean z^2 0.86 - 1.19, max |z| <= 2.9, summed within +-2.4.
    assert np.mean(z**2) < 2.0, np.mean(z**2)  # ~1 when the only difference is Mitsuba's noise
    assert np.abs(z).max() < 5.0, np.abs(z).max()
    total = (theirs[seen] - ours[seen]).sum() / np.sqrt((se**2).sum())
    assert abs(total) < 4.0, total  # no bias: a 2 % error in optical depth moves this by ~4.5
