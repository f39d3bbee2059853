"""``torchvol.ops.skipped_splat``: the skipped intervals' gradient volume in one pass, against its twin."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.skipped import skipped_splat, skipped_splat_torch
from torchvol.ops.rules import RULES

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def slots_case(dtype, n_rays=40, n_slots=120, channels=3, seed=0, shape=(9, 7, 8)):
    """Random rays through a box, stretches of their intervals (some empty, some past the path's
    end, where δ = 0), and coefficients."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.rand(n_rays, 3, generator=g, dtype=dtype) * 2 - 1 + torch.tensor([0, 0, -2.5], dtype=dtype)
    directions = torch.nn.functional.normalize(torch.tensor([0, 0, 1.0], dtype=dtype)
                                               + 0.4 * torch.randn(n_rays, 3, generator=g, dtype=dtype), dim=1)
    t_near = torch.rand(n_rays, generator=g, dtype=dtype) + 1.0
    path_length = torch.rand(n_rays, generator=g, dtype=dtype) * 2.5
    step = 0.05
    slot_ray = torch.randint(0, n_rays, (n_slots,), generator=g).sort().values
    n_full = torch.ceil(path_length / step).long()
    start = (torch.rand(n_slots, generator=g, dtype=torch.float64) * (n_full[slot_ray] + 2).double()).long()
    size = torch.randint(0, 12, (n_slots,), generator=g)
    size[::7] = 0
    coefficients = dict(
        along=torch.randn(n_slots, generator=g, dtype=dtype),
        slope=torch.randn(n_slots, generator=g, dtype=dtype),
        transmittance=torch.rand(n_slots, generator=g, dtype=dtype),
        grad_emitted=torch.randn(n_rays, channels, generator=g, dtype=dtype),
    )
    volume_origin = torch.tensor([-1.0, -1.0, -1.0], dtype=dtype)
    volume_scale = (torch.tensor([shape[2], shape[1], shape[0]], dtype=dtype) - 1) / 2
    rays = (origins, directions, t_near, path_length, start, size, slot_ray)
    return rays, coefficients, step, shape, volume_origin, volume_scale


@needs_extension
@pytest.mark.parametrize("rule", ["midpoint", "trapezoid", "simpson"])
@pytest.mark.parametrize("parts", ["all", "no_slope", "density_only", "emission_only", "one_channel"])
def test_skipped_splat_matches_twin(dtype, rule, parts):
    channels = 1 if parts == "one_channel" else 3
    rays, c, step, shape, vo, vs = slots_case(dtype, channels=channels)
    slope = None if parts == "no_slope" else c["slope"]
    emitting = parts not in ("density_only",)
    transmittance = c["transmittance"] if emitting else None
    grad_emitted = c["grad_emitted"] if emitting else None
    density = parts != "emission_only"
    args = (*rays, c["along"], slope, transmittance, grad_emitted, step, RULES[rule], shape, vo, vs, density)
    ours = skipped_splat(*args)
    twin = skipped_splat_torch(*args)
    assert ours.shape == (*shape, (1 if density else 0) + (channels if emitting else 0))
    assert float(twin.abs().max()) > 0
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ours, twin, **tol)


@needs_extension
def test_skipped_splat_is_thread_independent_and_handles_no_slots():
    """Enough nodes for several z-slabs: bitwise the same on 1 and 2 threads; no slots, or slots of
    size 0 only, give zeros."""
    rays, c, step, shape, vo, vs = slots_case(torch.float64, n_rays=300, n_slots=3000, shape=(20, 6, 5))
    args = (*rays, c["along"], c["slope"], c["transmittance"], c["grad_emitted"], step, RULES["midpoint"], shape,
            vo, vs, True)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = skipped_splat(*args)
        torch.set_num_threads(2)
        two = skipped_splat(*args)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, two)
    torch.testing.assert_close(one, skipped_splat_torch(*args), rtol=1e-12, atol=1e-12)
    empty = [t[:0] for t in rays[4:]]
    none = skipped_splat(*rays[:4], *empty, c["along"][:0], None, None, None, step, RULES["midpoint"], shape, vo, vs,
                         True)
    assert none.shape == (*shape, 1) and not none.any()
    zero_size = torch.zeros_like(rays[5])
    assert not skipped_splat(*rays[:5], zero_size, *rays[6:], c["along"], None, None, None, step,
                             RULES["midpoint"], shape, vo, vs, True).any()


@needs_extension
def test_skipped_splat_errors_name_the_argument():
    rays, c, step, shape, vo, vs = slots_case(torch.float64)
    base = [*rays, c["along"], None, None, None, step, RULES["midpoint"], shape, vo, vs, True]
    bad_size = list(base)
    bad_size[5] = rays[5][:-1]
    with pytest.raises(RuntimeError, match="start, size and slot_ray"):
        skipped_splat(*bad_size)
    bad_ray = list(base)
    bad_ray[6] = rays[6] + 1000
    with pytest.raises(RuntimeError, match="ray 10"):
        skipped_splat(*bad_ray)
    nothing = list(base)
    nothing[-1] = False
    for splat in (skipped_splat, skipped_splat_torch):
        with pytest.raises(ValueError, match="nothing to scatter"):
            splat(*nothing)


@needs_extension
def test_skipped_splat_opcheck():
    rays, c, step, shape, vo, vs = slots_case(torch.float64, n_rays=8, n_slots=20)
    torch.library.opcheck(
        torch.ops.torchvol.skipped_splat.default,
        (*rays, c["along"], c["slope"], c["transmittance"], c["grad_emitted"], step, [0.5], [1.0], list(shape), vo,
         vs, True),
        test_utils=("test_schema", "test_faketensor"))
