"""``torchvol.ops.light_coordinates``: light-space coordinates of points, C++ against the twin."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.light_space import light_coordinates, light_coordinates_torch
from torchvol.march.scattering import _orthonormal_frame

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def case(dtype, n=5000, seed=0):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1
    frame = _orthonormal_frame(torch.nn.functional.normalize(torch.tensor([0.4, 0.3, -1.0], dtype=dtype), dim=0))
    return points, frame, torch.tensor([0.6, -1.5, 1.8], dtype=dtype)


@needs_extension
@pytest.mark.parametrize("kind", ["directional", "point"])
def test_light_coordinates_match_twin(dtype, kind):
    points, frame, origin = case(dtype)
    origin = None if kind == "directional" else origin
    ours = torch.ops.torchvol.light_coordinates(points, frame, origin)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(ours, light_coordinates_torch(points, frame, origin), **tol)
    torch.testing.assert_close(light_coordinates(points, frame, origin), ours, rtol=0, atol=0)


@needs_extension
def test_light_coordinates_floor_depth_and_keep_gradients():
    points, frame, origin = case(torch.float64, n=4)
    behind = origin - 0.5 * frame[2]  # q·w < 0: floored at the smallest normal, as the twin does
    points = torch.cat([points, behind[None]])
    torch.testing.assert_close(torch.ops.torchvol.light_coordinates(points, frame, origin),
                               light_coordinates_torch(points, frame, origin), rtol=1e-13, atol=0)
    leaf = points.clone().requires_grad_(True)
    out = light_coordinates(leaf[:4], frame, origin)  # gradients asked: the twin, differentiable
    assert out.requires_grad
    (grad,) = torch.autograd.grad(out.sum(), leaf)
    assert torch.isfinite(grad).all()


@needs_extension
def test_light_coordinates_errors_and_opcheck():
    points, frame, origin = case(torch.float64, n=8)
    with pytest.raises(RuntimeError, match="points must have shape"):
        torch.ops.torchvol.light_coordinates(points[:, :2], frame, None)
    with pytest.raises(RuntimeError, match="frame must have shape"):
        torch.ops.torchvol.light_coordinates(points, frame[:2], None)
    with pytest.raises(RuntimeError, match="share a dtype"):
        torch.ops.torchvol.light_coordinates(points, frame.float(), None)
    torch.library.opcheck(torch.ops.torchvol.light_coordinates.default, (points, frame, origin),
                          test_utils=("test_schema", "test_faketensor"))
