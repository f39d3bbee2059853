"""``torchvol.ops.stack_channels``: density and emission as one channels-last volume, C++ against
the twin (bit for bit), its gradient, its errors."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.stack import stack_channels, stack_channels_into, stack_channels_torch

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def fields(channels, dtype=torch.float32, shape=(5, 7, 9), seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g, dtype=dtype), torch.rand((channels, *shape), generator=g, dtype=dtype)


@needs_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("channels", [1, 2, 3, 5])
def test_stack_matches_twin_bitwise(dtype, channels):
    density, emission = fields(channels, dtype)
    ours = torch.ops.torchvol.stack_channels(density, emission)
    assert ours.shape == (5, 7, 9, 1 + channels) and ours.is_contiguous()
    assert torch.equal(ours, stack_channels_torch(density, emission))
    assert torch.equal(stack_channels(density, emission), ours)


@needs_extension
def test_stack_of_strided_inputs_and_many_threads():
    # Non-contiguous inputs (a channels-last emission, a transposed density) and a volume large
    # enough to be split between threads give the twin's tensor.
    density, emission = fields(3, shape=(40, 48, 64))
    emission = emission.permute(1, 2, 3, 0).contiguous().permute(3, 0, 1, 2)
    density_t = density.transpose(0, 2).contiguous().transpose(0, 2)
    assert torch.equal(torch.ops.torchvol.stack_channels(density_t, emission), stack_channels_torch(density, emission))


@needs_extension
def test_stack_gradient_and_opcheck():
    density, emission = fields(3, torch.float64)
    density.requires_grad_(True)
    emission.requires_grad_(True)
    assert torch.autograd.gradcheck(stack_channels, (density, emission))
    weights = torch.rand(5, 7, 9, 4, dtype=torch.float64)
    (stack_channels(density, emission) * weights).sum().backward()
    torch.testing.assert_close(density.grad, weights[..., 0], rtol=0, atol=0)
    torch.testing.assert_close(emission.grad, weights[..., 1:].permute(3, 0, 1, 2), rtol=0, atol=0)
    torch.library.opcheck(torch.ops.torchvol.stack_channels, (density.detach(), emission.detach()))


@needs_extension
def test_stack_errors_name_the_arguments():
    density, emission = fields(3)
    with pytest.raises(RuntimeError, match="density must have shape"):
        torch.ops.torchvol.stack_channels(density[0], emission)
    with pytest.raises(RuntimeError, match="emission must have shape"):
        torch.ops.torchvol.stack_channels(density, emission[:, 1:])
    with pytest.raises(RuntimeError, match="one dtype"):
        torch.ops.torchvol.stack_channels(density, emission.double())
    # Mixed dtypes through the wrapper: the twin's promotion, as torch.cat does.
    assert stack_channels(density, emission.double()).dtype == torch.float64


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_stack_into_writes_the_same_volume(dtype):
    density, emission = fields(3, dtype)
    out = torch.full((5, 7, 9, 4), float("nan"), dtype=dtype)
    assert stack_channels_into(density, emission, out) is out
    assert torch.equal(out, stack_channels_torch(density, emission))
    if tv.has_extension():
        torch.library.opcheck(torch.ops.torchvol.stack_channels_into, (density, emission, out.clone()))


def test_stack_into_errors_name_the_arguments():
    density, emission = fields(3)
    with pytest.raises(ValueError, match=r"out must be a contiguous torch.float32 tensor of shape \(5, 7, 9, 4\)"):
        stack_channels_into(density, emission, torch.empty(5, 7, 9, 3))
    with pytest.raises(ValueError, match="not contiguous"):
        stack_channels_into(density, emission, torch.empty(4, 5, 7, 9).permute(1, 2, 3, 0))
    with pytest.raises(ValueError, match="out must be"):
        stack_channels_into(density, emission, torch.empty(5, 7, 9, 4, dtype=torch.float64))
    if tv.has_extension():
        with pytest.raises(RuntimeError, match="stack_channels_into: out must be"):
            torch.ops.torchvol.stack_channels_into(density, emission, torch.empty(5, 7, 9, 3))
