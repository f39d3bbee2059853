"""``torchvol.ops.trilinear``: the grid lookup and its backward against ``grid_sample``."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.trilinear import trilinear_torch

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


@needs_extension
@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (5, 4, 3, 1), (6, 7, 5, 3)])
def test_trilinear_cpp_matches_grid_sample_twin_values_and_gradients(dtype, shape):
    generator = torch.Generator().manual_seed(sum(shape))
    volume = torch.rand(shape, generator=generator, dtype=dtype).requires_grad_()
    # Points inside, on and beyond the border (clamped), as the renderer's rounding can give.
    points = (torch.rand(500, 3, generator=generator, dtype=dtype) * 1.4 - 0.2).requires_grad_()
    origin = torch.tensor([0.05, -0.1, 0.02], dtype=dtype)
    scale = torch.tensor([shape[2] - 1, shape[1] - 1, shape[0] - 1], dtype=dtype).clamp_min(1) * 1.1
    ours = torch.ops.torchvol.trilinear(volume, points, origin, scale)
    twin = trilinear_torch(volume, points, origin, scale)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(ours, twin, **tol)
    weights = torch.rand(ours.shape, generator=generator, dtype=dtype)
    grads = torch.autograd.grad((ours * weights).sum(), (volume, points))
    twin_grads = torch.autograd.grad((twin * weights).sum(), (volume, points))
    torch.testing.assert_close(grads[0], twin_grads[0], **tol)
    torch.testing.assert_close(grads[1], twin_grads[1], **tol)
    # A non-contiguous volume gives the same values.
    strided = volume.detach().permute(3, 0, 1, 2).contiguous().permute(1, 2, 3, 0)
    torch.testing.assert_close(torch.ops.torchvol.trilinear(strided, points.detach(), origin, scale), ours.detach())


@needs_extension
def test_trilinear_volume_gradient_by_slabs_matches_twin_and_is_thread_independent():
    """Many points: the volume gradient is scattered by z-slabs, one task each (points
    crossing slab cuts, clamped ones and points bunched in z included): equal to the
    grid_sample twin's, and bitwise the same on 1 and 2 threads."""
    g = torch.Generator().manual_seed(4)
    volume = torch.rand(9, 6, 7, 2, generator=g, dtype=torch.float64)
    points = torch.rand(30000, 3, generator=g, dtype=torch.float64) * 1.4 - 0.2
    points[:10000, 2] = points[:10000, 2] * 0.1 + 0.6  # most points in a few z cells
    origin, scale = torch.zeros(3, dtype=torch.float64), torch.tensor([6.0, 5.0, 8.0], dtype=torch.float64)
    grad = torch.rand(30000, 2, generator=g, dtype=torch.float64)
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append(torch.ops.torchvol.trilinear_backward(grad, volume, points, origin, scale, True, True))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])
    leaf = volume.clone().requires_grad_()
    (trilinear_torch(leaf, points, origin, scale) * grad).sum().backward()
    torch.testing.assert_close(results[1][0], leaf.grad, rtol=1e-12, atol=1e-12)


@needs_extension
def test_large_volume_gradients_reuse_their_memory_zeroed():
    """Volume gradients of 4 MB and more come from recycled memory (cpp_ext/recycled.h): a second
    backward after the first's gradient died gets the same memory, zeroed (points in a corner only,
    so stale values elsewhere would show), in the layout of the volume (channels-first too)."""
    g = torch.Generator().manual_seed(5)
    origin, scale = torch.zeros(3), torch.full((3,), 63.0)
    for volume in (torch.rand(64, 64, 64, 4, generator=g),
                   torch.rand(4, 64, 64, 64, generator=g).permute(1, 2, 3, 0)):
        everywhere = torch.rand(100000, 3, generator=g)
        corner = torch.rand(500, 3, generator=g) * 0.1
        first, _ = torch.ops.torchvol.trilinear_backward(torch.rand(100000, 4, generator=g), volume, everywhere,
                                                         origin, scale, True, False)
        assert first.stride() == volume.stride() and bool((first != 0).float().mean() > 0.5)
        address = first.data_ptr()
        del first
        grad = torch.rand(500, 4, generator=g)
        second, _ = torch.ops.torchvol.trilinear_backward(grad, volume, corner, origin, scale, True, False)
        assert second.data_ptr() == address and second.stride() == volume.stride()
        leaf = volume.clone().requires_grad_()
        (trilinear_torch(leaf, corner, origin, scale) * grad).sum().backward()
        torch.testing.assert_close(second, leaf.grad, rtol=1e-5, atol=1e-6)
        assert int((second != 0).sum()) < 0.01 * second.numel()


@needs_extension
def test_trilinear_reads_channels_first_grids_in_place():
    """A (C, D, H, W) grid permuted to (D, H, W, C) is read with its strides: same values
    and gradients as a contiguous copy, the volume gradient in the volume's layout."""
    g = torch.Generator().manual_seed(2)
    volume = torch.rand(3, 5, 4, 6, generator=g, dtype=torch.float64)
    points = torch.rand(40, 3, generator=g, dtype=torch.float64) * 1.2 - 0.1
    origin, scale = torch.zeros(3, dtype=torch.float64), torch.tensor([5.0, 3.0, 4.0], dtype=torch.float64)
    strided = volume.clone().requires_grad_()
    view = strided.permute(1, 2, 3, 0)
    assert not view.is_contiguous()
    copy = view.detach().contiguous().requires_grad_()
    weights = torch.rand(40, 3, generator=g, dtype=torch.float64)
    a = torch.ops.torchvol.trilinear(view, points, origin, scale)
    b = torch.ops.torchvol.trilinear(copy, points, origin, scale)
    assert torch.equal(a, b)
    (a * weights).sum().backward()
    (b * weights).sum().backward()
    torch.testing.assert_close(strided.grad.permute(1, 2, 3, 0), copy.grad, rtol=0, atol=1e-15)
    torch.library.opcheck(torch.ops.torchvol.trilinear.default, (view, points, origin, scale),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    sliced = volume.permute(1, 2, 3, 0)[:, 1:3]  # not a dense permutation: copied inside
    torch.testing.assert_close(torch.ops.torchvol.trilinear(sliced, points, origin, scale),
                               trilinear_torch(sliced, points, origin, scale))


@needs_extension
def test_trilinear_gradcheck_and_opcheck():
    generator = torch.Generator().manual_seed(9)
    volume = torch.rand(4, 3, 5, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    # Away from cell faces (the field has kinks there) and inside the grid (the border clamps).
    points = (torch.rand(40, 3, generator=generator, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    origin = torch.zeros(3, dtype=torch.float64)
    scale = torch.tensor([4.0, 2.0, 3.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda v, p: torch.ops.torchvol.trilinear(v, p, origin, scale), (volume, points))
    torch.library.opcheck(torch.ops.torchvol.trilinear.default, (volume, points, origin, scale),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


@needs_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_four_channel_lanes_sum_as_the_scalar_path(dtype):
    """The 4-channel lookup (both x corners of a (z, y) pair in one 8-lane multiply-add) sums in
    the scalar path's order: each channel looked up alone (1 channel, scalar) and the 4 channels
    strided (channels-first, st.c > 1: scalar) give its bits; border cells (x at the last index,
    where both x corners are one) included."""
    g = torch.Generator().manual_seed(5)
    volume = torch.rand(6, 5, 7, 4, generator=g, dtype=dtype) * 10 - 3
    points = torch.rand(5000, 3, generator=g, dtype=dtype) * 1.3 - 0.15  # some past every face
    origin, scale = torch.zeros(3, dtype=dtype), torch.tensor([7.0, 5.0, 6.0], dtype=dtype)
    lanes = torch.ops.torchvol.trilinear(volume, points, origin, scale)
    strided = torch.ops.torchvol.trilinear(volume.permute(3, 0, 1, 2).contiguous().permute(1, 2, 3, 0), points,
                                           origin, scale)
    assert torch.equal(lanes, strided)
    for c in range(4):
        alone = torch.ops.torchvol.trilinear(volume[..., c:c + 1].contiguous(), points, origin, scale)
        assert torch.equal(lanes[:, c:c + 1], alone)
