"""The fused compositing op (``torch.ops.torchvol.composite_rays``) against its torch twin."""
import math

import pytest
import torch

import torchvol as tv
from torchvol.ops.composite import composite_rays, composite_rays_torch

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def packed(dtype, counts=(0, 1, 5, 40, 3, 0, 17), channels=3, seed=0):
    """Random packed intervals: thin and opaque ones, zero densities, rays without intervals."""
    g = torch.Generator().manual_seed(seed)
    m = sum(counts)
    density = torch.rand(m, generator=g, dtype=dtype) * 4.0
    density[::7] = 0.0  # exactly empty intervals (tau = 0: the series branch)
    density[3::11] = 1e-6  # tau ~ 1e-8
    density[5::13] = 300.0  # opaque
    length = torch.rand(m, generator=g, dtype=dtype) * 0.1 + 1e-3
    midpoint = torch.rand(m, generator=g, dtype=dtype) * 3.0
    emission = torch.rand(m, channels, generator=g, dtype=dtype)
    offsets = torch.zeros(len(counts) + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(torch.tensor(counts), 0)
    return density, length, midpoint, offsets, emission


@needs_extension
@pytest.mark.parametrize("mode", ["source", "color"])
@pytest.mark.parametrize("with_emission", [True, False])
def test_values_match_the_twin(mode, with_emission):
    for dtype, tol in [(torch.float64, 1e-13), (torch.float32, 2e-6)]:
        density, length, midpoint, offsets, emission = packed(dtype)
        emission = emission if with_emission else None
        fused = composite_rays(density, length, midpoint, offsets, emission, mode)
        twin = composite_rays_torch(density, length, midpoint, offsets, emission, mode)
        for a, b in zip(fused, twin):
            if b is None:
                assert a is None
                continue
            assert a.dtype == dtype and a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=tol, atol=tol)


@needs_extension
@pytest.mark.parametrize("mode", ["source", "color"])
def test_gradients_match_the_twin_and_gradcheck(mode):
    inputs = packed(torch.float64, counts=(0, 1, 4, 9, 0, 6), channels=2)
    density, length, midpoint, offsets, emission = inputs

    def run(fn, *leaves):
        d, l, m, e = (x.detach().clone().requires_grad_() for x in leaves)
        emitted, tau, depth = fn(d, l, m, offsets, e, mode)
        weights = torch.linspace(0.3, 1.7, emitted.numel(), dtype=torch.float64).reshape(emitted.shape)
        loss = (emitted * weights).sum() + (tau * tau.new_tensor(0.37)).sum() + (depth * depth).sum()
        loss.backward()
        return [x.grad for x in (d, l, m, e)]

    fused = run(composite_rays, density, length, midpoint, emission)
    twin = run(composite_rays_torch, density, length, midpoint, emission)
    for a, b in zip(fused, twin):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12)
    # gradcheck away from the opaque intervals, where finite differences of exp(-300 ...) say nothing.
    density = density.clamp(max=5.0)
    leaves = [x.detach().clone().requires_grad_() for x in (density, length, midpoint, emission)]
    assert torch.autograd.gradcheck(
        lambda d, l, m, e: composite_rays(d, l, m, offsets, e, mode), leaves, eps=1e-7, atol=1e-8
    )


@needs_extension
@pytest.mark.parametrize("channels", [1, 3, 4, 5, 17])
@pytest.mark.parametrize("mode", ["source", "color"])
def test_every_channel_count_matches_the_twin(channels, mode):
    # 1, 3 and 4 channels have their own compiled loops; 5 and 17 take the generic one (17: heap sums).
    density, length, midpoint, offsets, emission = packed(torch.float64, channels=channels)

    def run(fn):
        d, e = density.clone().requires_grad_(), emission.clone().requires_grad_()
        emitted, tau, depth = fn(d, length, midpoint, offsets, e, mode)
        weights = torch.linspace(0.3, 1.7, emitted.numel(), dtype=torch.float64).reshape(emitted.shape)
        ((emitted * weights).sum() + tau.sum() + depth.sum()).backward()
        return emitted, tau, depth, d.grad, e.grad

    for a, b in zip(run(composite_rays), run(composite_rays_torch)):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12)


@needs_extension
def test_strided_density_and_emission_views():
    """Columns of one stacked lookup (what the grid sampler returns) are read in place."""
    density, length, midpoint, offsets, emission = packed(torch.float64)
    stacked = torch.cat([density[:, None], emission], dim=1).requires_grad_()
    fused = composite_rays(stacked[:, 0], length, midpoint, offsets, stacked[:, 1:])
    (fused[0].sum() + fused[2].sum()).backward()
    twin_stacked = stacked.detach().clone().requires_grad_()
    twin = composite_rays_torch(twin_stacked[:, 0], length, midpoint, offsets, twin_stacked[:, 1:])
    (twin[0].sum() + twin[2].sum()).backward()
    for a, b in zip(fused, twin):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(stacked.grad, twin_stacked.grad, rtol=1e-11, atol=1e-12)
    transposed = emission.t().contiguous().t()  # column-major emission
    torch.testing.assert_close(composite_rays(density, length, midpoint, offsets, transposed)[0],
                               composite_rays(density, length, midpoint, offsets, emission)[0], rtol=0, atol=0)


@needs_extension
def test_unused_outputs_and_partial_gradients():
    density, length, midpoint, offsets, emission = packed(torch.float64)
    d = density.clone().requires_grad_()
    emitted, _, _ = composite_rays(d, length, midpoint, offsets, emission)
    emitted.sum().backward()  # only one output used; only density asks for a gradient
    d2 = density.clone().requires_grad_()
    composite_rays_torch(d2, length, midpoint, offsets, emission)[0].sum().backward()
    torch.testing.assert_close(d.grad, d2.grad, rtol=1e-11, atol=1e-12)
    # The backward op leaves out the length and midpoint gradients unless asked for them.
    grads = [torch.rand(offsets.shape[0] - 1, 3, dtype=torch.float64), torch.rand(offsets.shape[0] - 1, dtype=torch.float64),
             torch.rand(offsets.shape[0] - 1, dtype=torch.float64)]
    every = torch.ops.torchvol.composite_rays_backward(*grads, density, length, midpoint, offsets, emission, False)
    some = torch.ops.torchvol.composite_rays_backward(*grads, density, length, midpoint, offsets, emission, False,
                                                      False, False)
    assert some[1].shape == some[2].shape == (0,)
    assert torch.equal(some[0], every[0]) and torch.equal(some[3], every[3])


@needs_extension
def test_opcheck():
    for dtype in (torch.float32, torch.float64):
        density, length, midpoint, offsets, emission = packed(dtype, channels=2)
        for emi, color in [(emission, False), (emission, True), (None, False)]:
            args = [density.requires_grad_(), length, midpoint, offsets, emi, color]
            torch.library.opcheck(torch.ops.torchvol.composite_rays.default, args)


@needs_extension
def test_float32_long_rays_against_float64():
    """Float32 (polynomial exponentials) stays within float32 rounding of the float64 answer,
    through optical depths from 1e-9 to 80 on one ray of 4000 intervals."""
    g = torch.Generator().manual_seed(3)
    m = 4000
    density = torch.cat([torch.full((100,), 1e-7, dtype=torch.float64), torch.rand(m - 100, generator=g, dtype=torch.float64) * 20])
    length = torch.full((m,), 1e-3, dtype=torch.float64)
    midpoint = torch.arange(m, dtype=torch.float64) * 1e-3
    emission = torch.rand(m, 2, generator=g, dtype=torch.float64)
    offsets = torch.tensor([0, 50, m])
    reference = composite_rays_torch(density, length, midpoint, offsets, emission)
    single = composite_rays(*(x.float() for x in (density, length, midpoint)), offsets, emission.float())
    for a, b in zip(single, reference):
        torch.testing.assert_close(a.double(), b, rtol=2e-5, atol=0)


@needs_extension
def test_float32_exponentials_across_their_range():
    """One interval per ray with tau from -80 (negative densities of an unvalidated grid)
    to 1e4: emitted = -expm1(-tau) / sigma in color mode, as std::exp has it (float64)."""
    tau = torch.cat([-torch.logspace(-6, math.log10(80), 200), torch.zeros(1), torch.logspace(-9, 4, 400)])
    tau = tau.to(torch.float64)
    length = torch.ones_like(tau)
    offsets = torch.arange(len(tau) + 1)
    emission = torch.ones(len(tau), 1, dtype=torch.float64)
    ref = composite_rays_torch(tau, length, length * 0.5, offsets, emission, "color")
    single = composite_rays(tau.float(), length.float(), (length * 0.5).float(), offsets, emission.float(), "color")
    torch.testing.assert_close(single[0].double(), ref[0], rtol=3e-7, atol=1e-30)
    torch.testing.assert_close(single[2].double(), ref[2], rtol=3e-7, atol=1e-30)
    # A second interval sees T = exp(-tau) of the first.
    pair = torch.stack([tau, torch.full_like(tau, 0.5)], dim=1).reshape(-1)
    offsets2 = torch.arange(len(tau) + 1) * 2
    ones = torch.ones_like(pair)
    ref2 = composite_rays_torch(pair, ones, ones, offsets2, ones[:, None], "color")[0]
    got2 = composite_rays(pair.float(), ones.float(), ones.float(), offsets2, ones[:, None].float(), "color")[0]
    finite = ref2.abs() < 1e37  # float32 clamps e^-tau at tau = -87 (std::exp overflows at -88.7)
    scale = 1.0 + torch.exp(-tau)  # the size of the two terms (they cancel for tau < 0)
    error = (got2.double()[:, 0] - ref2[:, 0]).abs() / scale
    assert float(error[finite[:, 0]].max()) < 1e-6


def test_thin_media_and_empty_rays_stay_finite():
    """tau -> 0 gives emitted -> T L δ and finite gradients; rays without intervals give zeros."""
    length = torch.full((4,), 0.25, dtype=torch.float64)
    midpoint = torch.tensor([0.125, 0.375, 0.625, 0.875], dtype=torch.float64)
    offsets = torch.tensor([0, 0, 4, 4])
    emission = torch.ones(4, 1, dtype=torch.float64)
    density = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    emitted, tau, depth = composite_rays(density, length, midpoint, offsets, emission)
    assert emitted[:, 0].tolist() == [0.0, 1.0, 0.0] and tau.tolist() == [0.0, 0.0, 0.0]
    assert depth.tolist() == [0.0, 0.0, 0.0]
    emitted.sum().backward()
    assert torch.isfinite(density.grad).all()
    # d emitted / d sigma_k = -δ_k (Σ_{j>k} δ_j + δ_k / 2) at sigma = 0
    expected = -0.25 * torch.tensor([0.875, 0.625, 0.375, 0.125], dtype=torch.float64)
    torch.testing.assert_close(density.grad, expected, rtol=1e-12, atol=1e-14)


def test_bad_mode():
    density, length, midpoint, offsets, emission = packed(torch.float64)
    with pytest.raises(ValueError, match="emission_mode"):
        composite_rays(density, length, midpoint, offsets, emission, "radiance")
