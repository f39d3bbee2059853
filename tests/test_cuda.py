"""CUDA against CPU: every op, a render of each kind and its gradients (docs/design.md §4).

On a CUDA device every op runs its torch twin (the C++ kernels are CPU only,
:mod:`torchvol.ops._dispatch`); on the CPU the C++ op runs where the extension is built. The two
are compared in float64, to rounding: the same semantics on both devices. Skipped only where no
CUDA device is present (the one skip CI allows, tests/conftest.py); ``benchmarks/device_check.py``
runs this file on a GPU machine.
"""
import os

import pytest
import torch

import torchvol as tv
from torchvol import ops

from conftest import ALLOWED_SKIP, random_rays

#: The device compared with the CPU (``TORCHVOL_TEST_DEVICE=cpu`` runs this file's code against
#: itself, to check the tests where no GPU is).
DEVICE = os.environ.get("TORCHVOL_TEST_DEVICE", "cuda")
pytestmark = pytest.mark.skipif(DEVICE.startswith("cuda") and not torch.cuda.is_available(), reason=ALLOWED_SKIP)

BOUNDS = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
RTOL, ATOL = 1e-10, 1e-12


def to(device, values):
    """``values`` (a tensor, or nested tuples / lists of them) moved to ``device``."""
    if isinstance(values, torch.Tensor):
        return values.to(device)
    if isinstance(values, (tuple, list)):
        return type(values)(to(device, v) for v in values)
    return values


def assert_same(cpu, cuda, name=""):
    """Tensors (or nested tuples of them) equal to rounding; integer and bool ones exactly."""
    if isinstance(cpu, torch.Tensor):
        got = cuda.cpu()
        if cpu.dtype.is_floating_point:
            torch.testing.assert_close(got, cpu, rtol=RTOL, atol=ATOL, msg=name)
        else:
            assert torch.equal(got, cpu), name
        return
    if cpu is None:
        assert cuda is None, name
        return
    assert len(cpu) == len(cuda), name
    for i, (a, b) in enumerate(zip(cpu, cuda)):
        assert_same(a, b, f"{name}[{i}]")


def op_cases():
    """(name, function, float64 CPU arguments) of every op with a twin."""
    g = torch.Generator().manual_seed(0)
    origins, directions = random_rays(300, g, spread=2.0)
    bounds = torch.tensor(BOUNDS, dtype=torch.float64)
    t_near, t_far = ops.ray_box_intersect(origins, directions, bounds)
    length = (t_far - t_near).clamp_min(0)
    walk = (origins, directions, t_near, length)
    occupancy = torch.rand(8, 8, 8, generator=g) > 0.4
    minorant = torch.rand(8, 8, 8, generator=g, dtype=torch.float64) * 3
    cell = torch.full((3,), 0.25, dtype=torch.float64)
    volume = torch.rand(12, 10, 14, 4, generator=g, dtype=torch.float64)
    points = torch.rand(500, 3, generator=g, dtype=torch.float64) * 2.2 - 1.1
    origin, scale = torch.full((3,), -1.0, dtype=torch.float64), torch.tensor([6.5, 4.5, 5.5], dtype=torch.float64)
    offsets = torch.tensor([0, 3, 3, 10, 16])
    values = torch.rand(16, 3, generator=g, dtype=torch.float64)
    density = torch.rand(10, 12, 14, generator=g, dtype=torch.float64)
    density[:, :4] = 0
    return [
        ("ray_box_intersect", ops.ray_box_intersect, (origins, directions, bounds)),
        ("ray_order_keys", ops.ray_order_keys, (*walk, bounds, 5)),
        ("occupied_intervals", ops.occupied_intervals,
         (*walk, occupancy, minorant, bounds[0], 1 / cell, 0.02, 1e-4, 3.0)),
        ("sample_collisions", ops.sample_collisions, (*walk[:3], t_near + length, minorant, minorant * 0.5, bounds[0],
                                                      cell, 7)),
        ("trilinear", ops.trilinear, (volume, points, origin, scale)),
        ("footprint_bounds", ops.footprint_bounds, (density, 3)),
        ("occupied_voxels", ops.occupied_voxels, (density, torch.zeros(3, 10, 12, 14, dtype=torch.float64), 0.0)),
        ("window_reduce", ops.window_reduce, (density, 2, True)),
        ("segmented_cumsum", ops.segmented_cumsum, (values[:, 0], offsets)),
        ("segmented_sum", ops.segmented_sum, (values, offsets)),
        ("segment_broadcast", ops.segment_broadcast, (torch.rand(4, 3, generator=g, dtype=torch.float64), offsets)),
        ("stack_channels", ops.stack_channels, (density, torch.rand(3, 10, 12, 14, generator=g, dtype=torch.float64))),
        ("total_variation_3d", ops.total_variation_3d, (density,)),
    ]


@pytest.mark.parametrize("name, function, args", op_cases(), ids=[c[0] for c in op_cases()])
def test_op_on_cuda_matches_cpu(name, function, args):
    assert_same(function(*args), function(*to(DEVICE, args)), name)


@pytest.mark.parametrize("name", ["trilinear", "total_variation_3d", "segmented_sum", "stack_channels"])
def test_op_gradient_on_cuda_matches_cpu(name):
    _, function, args = next(c for c in op_cases() if c[0] == name)

    def grads(device):
        leaves = [a.to(device).requires_grad_() if isinstance(a, torch.Tensor) and a.dtype.is_floating_point
                  and a.dim() > 1 else to(device, a) for a in args]
        out = function(*leaves)
        out = torch.cat([o.reshape(-1) for o in out]) if isinstance(out, (tuple, list)) else out
        weights = torch.linspace(0.5, 1.5, out.numel(), dtype=out.dtype, device=out.device).reshape(out.shape)
        wrt = [a for a in leaves if isinstance(a, torch.Tensor) and a.requires_grad]
        return torch.autograd.grad((out * weights).sum(), wrt)

    assert_same(grads("cpu"), grads(DEVICE), name)


def scene(kind: str, device, dtype=torch.float64):
    """(grid, rays, render keywords, leaves) of a small scene of each kind on ``device``."""
    g = torch.Generator().manual_seed(1)
    z = torch.linspace(-1, 1, 12, dtype=dtype)
    zz, yy, xx = torch.meshgrid(z, z, z, indexing="ij")
    r2 = xx**2 + yy**2 + zz**2
    density = (3.0 * torch.exp(-3 * r2) * (r2 < 0.8)).to(device).requires_grad_()
    emission = None
    albedo = None
    lights = []
    if kind in ("emission", "scattering"):
        emission = (torch.rand(3, 12, 12, 12, generator=g, dtype=dtype) * (r2 < 0.8)).to(device).requires_grad_()
    if kind == "scattering":
        albedo = 0.7
        lights = [tv.DirectionalLight(torch.tensor([0.3, -0.2, -1.0], dtype=dtype, device=device), 2.0),
                  tv.PointLight(torch.tensor([0.5, 3.0, 0.2], dtype=dtype, device=device), 6.0)]
    grid = tv.DenseGrid(density, torch.tensor(BOUNDS, dtype=dtype, device=device), emission=emission, albedo=albedo)
    origins, directions = random_rays(400, torch.Generator().manual_seed(2), spread=2.0)
    rays = tv.Rays(origins.to(device, dtype), directions.to(device, dtype))
    phase = tv.HenyeyGreenstein(0.4) if kind == "scattering" else None
    leaves = [density] + ([emission] if emission is not None else [])
    return grid, rays, dict(lights=lights, phase=phase, background=0.3), leaves


@pytest.mark.parametrize("kind", ["absorption", "emission", "scattering"])
@pytest.mark.parametrize("settings", [{}, {"skip_empty": False, "stop_transmittance": 0.0}],
                         ids=["defaults", "full march"])
def test_render_and_its_gradients_on_cuda_match_cpu(kind, settings):
    def run(device):
        grid, rays, kwargs, leaves = scene(kind, device)
        out = tv.render(grid, rays, 0.05, **kwargs, **settings)
        loss = out.radiance.sum() + out.transmittance.sum() + 0.1 * out.depth.sum()
        return tuple(out) + torch.autograd.grad(loss, leaves)

    assert_same(run("cpu"), run(DEVICE), kind)


@pytest.mark.parametrize("estimator", tv.ESTIMATORS)
def test_transmittance_estimators_on_cuda_match_cpu(estimator):
    # Counter-based random numbers (torchvol.ops.random): the same draws on either device.
    def run(device):
        grid, rays, _, _ = scene("absorption", device)
        return tv.transmittance(grid, rays, estimator, step_size=0.05, seed=3)

    assert_same(run("cpu"), run(DEVICE), estimator)


def test_tolerance_chooses_the_same_step_on_cuda():
    def run(device):
        grid, rays, kwargs, _ = scene("emission", device)
        return tv.tolerance_steps(grid, rays, 1e-2, background=kwargs["background"])

    assert run("cpu") == run(DEVICE)
