"""``torchvol.ops.total_variation_3d``: the fit's prior, C++ against the twin (the gradient bit for
bit, whatever the thread count), opcheck, errors. (Its value and gradient against the plain
expression, gradcheck included: tests/fit/test_fitting.py.)"""
import pytest
import torch

import torchvol as tv
from torchvol.ops.total_variation import total_variation_3d, total_variation_3d_backward_torch, total_variation_3d_torch

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def volume(shape, dtype=torch.float32, seed=0):
    # Values on a coarse lattice: many exactly equal neighbours (sign 0), as a fit's empty regions.
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=g, dtype=dtype) * 4).round() / 4


@needs_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(6, 7, 9), (3, 5, 6, 4), (1, 1, 8), (2, 1, 3), (1, 1, 1)])
def test_gradient_matches_twin_bitwise(shape, dtype):
    v = volume(shape, dtype)
    grad = torch.tensor(0.37, dtype=dtype)
    ours = torch.ops.torchvol.total_variation_3d_backward(grad, v)
    assert ours.shape == v.shape and ours.is_contiguous()
    assert torch.equal(ours, total_variation_3d_backward_torch(grad, v))
    tolerance = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(torch.ops.torchvol.total_variation_3d(v), total_variation_3d_torch(v),
                               rtol=tolerance, atol=tolerance)


@needs_extension
def test_threads_and_strided_input_change_nothing():
    v = volume((2, 40, 48, 64))
    strided = v.permute(0, 3, 1, 2).contiguous().permute(0, 2, 3, 1)  # the same values, other strides
    grad = torch.tensor(1e-4)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = (torch.ops.torchvol.total_variation_3d(v), torch.ops.torchvol.total_variation_3d_backward(grad, v))
        torch.set_num_threads(max(2, threads))
        many = (torch.ops.torchvol.total_variation_3d(strided),
                torch.ops.torchvol.total_variation_3d_backward(grad, strided))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[0], many[0]) and torch.equal(one[1], many[1])


@needs_extension
def test_opcheck_and_the_wrapper_uses_the_op():
    v = volume((4, 5, 6), torch.float64).requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.total_variation_3d, (v.detach(),))
    torch.library.opcheck(torch.ops.torchvol.total_variation_3d_backward, (torch.tensor(2.0, dtype=torch.float64),
                                                                           v.detach()))
    total_variation_3d(v).backward()
    assert torch.equal(v.grad, total_variation_3d_backward_torch(torch.tensor(1.0, dtype=torch.float64), v.detach()))


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"volume must have shape \(\.\.\., D, H, W\), got \(4, 4\)"):
        total_variation_3d(torch.zeros(4, 4))
    if tv.has_extension():
        with pytest.raises(RuntimeError, match="grad must have one element"):
            torch.ops.torchvol.total_variation_3d_backward(torch.ones(2), torch.zeros(3, 3, 3))
