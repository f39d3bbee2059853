"""``torchvol.ops.ray_box``: clipping rays to the box, the C++ op against its twin and a closed form."""
import numpy as np
import pytest
import torch

import torchvol as tv
from torchvol.ops.ray_box import ray_box_intersect, ray_box_intersect_torch

from conftest import box_path_length, random_rays, special_rays

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def test_torch_twin_matches_closed_form(dtype):
    generator = torch.Generator().manual_seed(1)
    origins, directions = random_rays(2000, generator, spread=2.0, axis_aligned=12)
    origins = torch.cat([origins, special_rays(torch.float64)[0]])
    directions = torch.nn.functional.normalize(torch.cat([directions, special_rays(torch.float64)[1]]), dim=-1)
    bounds = torch.tensor(BOX, dtype=dtype)
    t_near, t_far = ray_box_intersect_torch(origins.to(dtype), directions.to(dtype), bounds)
    expected = box_path_length(origins.numpy(), directions.numpy(), np.array(BOX[0]), np.array(BOX[1]))
    np.testing.assert_allclose((t_far - t_near).double().numpy(), expected, rtol=1e-5, atol=1e-5)
    hit = expected > 0
    assert 0.1 < hit.mean() < 0.9  # both kinds present
    assert bool((t_near >= 0).all()) and bool((t_far >= t_near).all())
    assert bool((t_near[~torch.from_numpy(hit)] == 0).all())
    expected_special = [(2.0, 4.0), (2.0, 4.0), (0.0, 0.0), (0.0, None), (0.0, 0.0), (0.0, 12**0.5), (12**0.5 / 2, 1.5 * 12**0.5), (4.0, 6.0)]
    near_s, far_s = t_near[-8:], t_far[-8:]
    for r, (near, far) in enumerate(expected_special):
        assert float(near_s[r]) == pytest.approx(near, abs=1e-6), r
        if far is not None:
            assert float(far_s[r]) == pytest.approx(far, abs=1e-5), r


@needs_extension
def test_cpp_op_matches_torch_twin(dtype):
    generator = torch.Generator().manual_seed(2)
    origins, directions = random_rays(5000, generator, axis_aligned=30)
    so, sd = special_rays(torch.float64)
    origins = torch.cat([origins, so]).to(dtype)
    directions = torch.cat([directions, sd]).to(dtype)
    bounds = torch.tensor([[-1.0, -0.5, 0.0], [1.0, 1.5, 3.0]], dtype=dtype)
    got = torch.ops.torchvol.ray_box_intersect(origins, directions, bounds)
    want = ray_box_intersect_torch(origins, directions, bounds)
    for g, w in zip(got, want):
        assert g.dtype == dtype
        torch.testing.assert_close(g, w, rtol=0, atol=0)


@needs_extension
def test_opcheck():
    generator = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        origins, directions = random_rays(64, generator, axis_aligned=6)
        bounds = torch.tensor(BOX, dtype=dtype)
        torch.library.opcheck(torch.ops.torchvol.ray_box_intersect.default, (origins.to(dtype), directions.to(dtype), bounds))


@needs_extension
@pytest.mark.parametrize(
    "args, message",
    [
        ((torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(2, 3)), r"origins must have shape \(N, 3\)"),
        ((torch.zeros(4, 3), torch.zeros(5, 3), torch.zeros(2, 3)), "directions must have the shape of origins"),
        ((torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(3, 3)), r"bounds must have shape \(2, 3\)"),
        ((torch.zeros(4, 3), torch.zeros(4, 3).double(), torch.zeros(2, 3)), "must share a dtype"),
    ],
)
def test_cpp_op_checks_its_inputs(args, message):
    with pytest.raises(RuntimeError, match=message):
        torch.ops.torchvol.ray_box_intersect(*args)


def test_wrapper_returns_no_gradient():
    origins = torch.tensor([[-2.0, 0, 0]], requires_grad=True)
    t_near, t_far = ray_box_intersect(origins, torch.tensor([[1.0, 0, 0]]), torch.tensor(BOX))
    assert not t_near.requires_grad and not t_far.requires_grad
