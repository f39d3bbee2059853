import pytest
import torch

import torchvol as tv


def test_directions_are_normalised_and_shape_kept(dtype):
    origins = torch.zeros(2, 5, 3, dtype=dtype)
    directions = torch.randn(2, 5, 3, dtype=dtype) * 7
    rays = tv.Rays(origins, directions)
    assert rays.shape == (2, 5)
    torch.testing.assert_close(rays.directions.norm(dim=-1), torch.ones(2, 5, dtype=dtype))
    torch.testing.assert_close(rays.directions * directions.norm(dim=-1, keepdim=True), directions)
    assert rays[0].shape == (5,) and rays.reshape(-1).shape == (10,)


def test_rays_keep_gradients():
    origins = torch.zeros(3, 3, requires_grad=True)
    directions = torch.randn(3, 3, requires_grad=True)
    rays = tv.Rays(origins, directions)
    (rays.origins.sum() + rays.directions[:, 0].sum()).backward()
    assert origins.grad is not None and directions.grad is not None


@pytest.mark.parametrize(
    "origins, directions, error, message",
    [
        ([[0.0, 0, 0]], torch.ones(1, 3), TypeError, "origins must be a torch.Tensor"),
        (torch.zeros(1, 3, dtype=torch.int64), torch.ones(1, 3), TypeError, "origins must be a floating-point"),
        (torch.zeros(4, 2), torch.ones(4, 2), ValueError, r"origins must have shape \(\.\.\., 3\), got \(4, 2\)"),
        (torch.zeros(4, 3), torch.ones(5, 3), ValueError, r"directions must have shape \(4, 3\).*got \(5, 3\)"),
        (torch.zeros(2, 3), torch.ones(2, 3, dtype=torch.float64), TypeError, "directions has dtype torch.float64"),
        (torch.tensor([[float("nan"), 0, 0]]), torch.ones(1, 3), ValueError, r"origins must be finite.*\(1, 3\)"),
        (torch.zeros(1, 3), torch.tensor([[float("inf"), 0, 0]]), ValueError, "directions must be finite"),
        (torch.zeros(2, 3), torch.tensor([[0.0, 0, 0], [1, 0, 0]]), ValueError, r"directions must be non-zero, got 1"),
    ],
)
def test_bad_rays_raise(origins, directions, error, message):
    with pytest.raises(error, match=message):
        tv.Rays(origins, directions)


def test_empty_batch():
    rays = tv.Rays(torch.zeros(0, 3), torch.zeros(0, 3))
    assert rays.shape == (0,)


def look_at(eye, target=(0.0, 0.0, 0.0), dtype=torch.float64):
    """OpenCV camera-to-world: z towards the target, y down (world z up)."""
    eye, target = torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype)
    z = torch.nn.functional.normalize(target - eye, dim=0)
    x = torch.nn.functional.normalize(torch.linalg.cross(z, torch.tensor([0.0, 0, 1], dtype=dtype)), dim=0)
    y = torch.linalg.cross(z, x)
    c2w = torch.eye(4, dtype=dtype)
    c2w[:3, :3] = torch.stack([x, y, z], dim=1)
    c2w[:3, 3] = eye
    return c2w


def test_pinhole_rays_project_back_to_their_pixel_centres():
    K = torch.tensor([[50.0, 0, 16.3], [0, 45.0, 11.8], [0, 0, 1]], dtype=torch.float64)
    c2w = look_at((3.0, -1.0, 0.5))
    height, width = 24, 32
    rays = tv.rays_from_pinhole(K, c2w, height, width)
    assert rays.shape == (height, width)
    points = rays.origins + 2.5 * rays.directions  # any point on each ray
    w2c = torch.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    assert bool((cam[..., 2] > 0).all())  # z forward
    pix = cam @ K.T
    uv = pix[..., :2] / pix[..., 2:]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(uv, torch.stack([u + 0.5, v + 0.5], dim=-1))
    # x right, y down: the ray of the right-most pixel has a larger camera x, the bottom one a larger y.
    d_cam = rays.directions @ w2c[:3, :3].T
    assert d_cam[0, -1, 0] > d_cam[0, 0, 0] and d_cam[-1, 0, 1] > d_cam[0, 0, 1]


def test_pinhole_batched_over_cameras_and_kornia_camera():
    kornia = pytest.importorskip("kornia")
    from kornia.geometry.camera import PinholeCamera

    K3 = torch.tensor([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]], dtype=torch.float64)
    c2w = torch.stack([look_at((3.0, 0, 0)), look_at((0, 3.0, 1.0))])
    batched = tv.rays_from_pinhole(K3.expand(2, 3, 3), c2w, 12, 16)
    assert batched.shape == (2, 12, 16)
    single = tv.rays_from_pinhole(K3, c2w[1], 12, 16)
    torch.testing.assert_close(batched.directions[1], single.directions)
    K4 = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    K4[:, :3, :3] = K3
    camera = PinholeCamera(
        K4, torch.linalg.inv(c2w), torch.full((2,), 12.0, dtype=torch.float64), torch.full((2,), 16.0, dtype=torch.float64)
    )
    from_kornia = tv.rays_from_pinhole(camera)
    torch.testing.assert_close(from_kornia.origins, batched.origins)
    torch.testing.assert_close(from_kornia.directions, batched.directions)
    # kornia's own unprojection of pixel centres agrees with ours.
    uv = torch.tensor([[[3.5, 7.5]]], dtype=torch.float64).expand(2, 1, 2)
    world = camera.unproject(uv, torch.ones(2, 1, 1, dtype=torch.float64))
    direction = torch.nn.functional.normalize(world - c2w[:, None, :3, 3], dim=-1)
    torch.testing.assert_close(direction[:, 0], batched.directions[:, 7, 3])


@pytest.mark.parametrize(
    "args, error, message",
    [
        ((torch.eye(4), torch.eye(4), 2, 2), ValueError, r"K must have shape \(\.\.\., 3, 3\), got \(4, 4\)"),
        ((torch.eye(3), torch.eye(3), 2, 2), ValueError, r"cam_to_world must have shape \(\.\.\., 4, 4\).*got \(3, 3\)"),
        ((torch.eye(3), torch.eye(4), 2.0, 2), TypeError, "height must be an int"),
        ((torch.eye(3), torch.eye(4), 2, -1), ValueError, "width must be >= 0"),
        ((torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(3, 4, 4), 2, 2), ValueError, r"do not broadcast"),
        ((torch.eye(3), torch.eye(4, dtype=torch.float64), 2, 2), TypeError, "cam_to_world has dtype"),
    ],
)
def test_bad_pinhole_raises(args, error, message):
    with pytest.raises(error, match=message):
        tv.rays_from_pinhole(*args)
