"""``torchvol.ops.footprint``: coarse bounds of a trilinear field, occupied voxels and window pooling."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.footprint import footprint_bounds_torch, occupied_voxels_torch, window_reduce_torch

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


@needs_extension
def test_occupied_voxels_cpp_matches_twin(dtype):
    generator = torch.Generator().manual_seed(4)
    density = torch.rand(5, 6, 7, generator=generator, dtype=dtype) * (torch.rand(5, 6, 7, generator=generator) > 0.5)
    emission = torch.randn(3, 5, 6, 7, generator=generator, dtype=dtype) * (torch.rand(3, 5, 6, 7, generator=generator) > 0.9)
    emission[:, :2] = 0.0
    emission[1, 0, 0, 0] = -0.5  # negative emission is non-zero too
    emission[2, 0, 0, 1] = float("nan")  # so is NaN (it must not be skipped out of sight)
    density[0, 1, 0] = float("nan")  # NaN density is not above the threshold
    for threshold in (0.0, 0.5):
        got = torch.ops.torchvol.occupied_voxels(density, emission, threshold)
        assert torch.equal(got, occupied_voxels_torch(density, emission, threshold))
        assert 0 < int(got.sum()) < got.numel()
    torch.library.opcheck(torch.ops.torchvol.occupied_voxels.default, (density, emission, 0.0),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1), (7, 5, 3), (16, 9, 12), (2, 33, 4)])
@pytest.mark.parametrize("cell_size", [1, 2, 3, 4])
def test_footprint_bounds_cpp_matches_torch_twin(dtype, shape, cell_size):
    volume = torch.rand(shape, generator=torch.Generator().manual_seed(sum(shape) + cell_size), dtype=dtype)
    volume[volume < 0.3] = 0.0  # ties and zeros, as in sparse media
    ours = torch.ops.torchvol.footprint_bounds(volume, cell_size)
    twin = footprint_bounds_torch(volume, cell_size)
    assert torch.equal(ours[0], twin[0]) and torch.equal(ours[1], twin[1])
    # A non-contiguous input gives the same answer.
    flipped = volume.transpose(0, 2).contiguous().transpose(0, 2)
    assert torch.equal(torch.ops.torchvol.footprint_bounds(flipped, cell_size)[0], ours[0])
    # Bool masks pool as any / all, like the max / min of their 0/1 values.
    mask = volume > 0
    any_, all_ = torch.ops.torchvol.footprint_bounds(mask, cell_size)
    assert any_.dtype == torch.bool and torch.equal(any_, ours[0] > 0) and torch.equal(all_, ours[1] > 0)
    assert all(torch.equal(a, b) for a, b in zip(footprint_bounds_torch(mask, cell_size), (any_, all_)))
    torch.library.opcheck(torch.ops.torchvol.footprint_bounds.default, (volume, cell_size),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1), (7, 5, 3), (16, 9, 12), (2, 33, 4)])
@pytest.mark.parametrize("span", [0, 1, 2, 5, 40])
def test_window_reduce_cpp_matches_torch_twin_and_definition(shape, span):
    g = torch.Generator().manual_seed(sum(shape) + span)
    volume = torch.rand(shape, generator=g, dtype=torch.float64)
    volume[volume < 0.3] = 0.0
    for vol, take_max in [(volume, True), (volume, False), (volume.float(), True), (volume > 0.8, True)]:
        ours = torch.ops.torchvol.window_reduce(vol, span, take_max)
        assert ours.dtype == vol.dtype and ours.shape == vol.shape
        assert torch.equal(ours, window_reduce_torch(vol, span, take_max))
        # The definition, at one cell: the reduction over the window starting there.
        d, h, w = (n // 2 for n in shape)
        window = vol[d : d + span + 1, h : h + span + 1, w : w + span + 1]
        expected = window.any() if vol.dtype == torch.bool else (window.max() if take_max else window.min())
        assert ours[d, h, w] == expected
        torch.library.opcheck(torch.ops.torchvol.window_reduce.default, (vol, span, take_max),
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    flipped = volume.transpose(0, 2).contiguous().transpose(0, 2)
    assert torch.equal(torch.ops.torchvol.window_reduce(flipped, span, False), window_reduce_torch(volume, span, False))
    with pytest.raises(RuntimeError, match="bool volumes take the max"):
        torch.ops.torchvol.window_reduce(volume > 0.5, span, False)
