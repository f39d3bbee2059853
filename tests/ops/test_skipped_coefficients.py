"""``torchvol.ops.skipped_coefficients``: the slots of a chunk's skipped intervals and their
coefficients from its kept intervals, against its twin and against the definitions."""
import math

import pytest
import torch

import torchvol as tv
from torchvol.ops.skipped import skipped_coefficients, skipped_coefficients_torch

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


def kept_case(dtype, n_rays=30, channels=3, seed=0, step=0.1):
    """Rays of 0 to 12 kept intervals (some none), at increasing indices with gaps, with σ̄ (some
    large, so that some rays are dark), δ, midpoints, sources, and incoming gradients."""
    g = torch.Generator().manual_seed(seed)
    path_length = torch.rand(n_rays, generator=g, dtype=dtype) * 3.0
    n_full = torch.ceil(path_length / step).long()
    counts = torch.randint(0, 13, (n_rays,), generator=g)
    counts[::5] = 0
    kept = []
    for r in range(n_rays):
        n = min(int(counts[r]), int(n_full[r]))
        counts[r] = n
        kept.append(torch.randperm(int(n_full[r]), generator=g)[:n].sort().values)
    interval_index = torch.cat(kept) if kept else torch.zeros(0, dtype=torch.long)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
    m = int(offsets[-1])
    density = torch.rand(m, generator=g, dtype=dtype) * 4.0
    density[::3] = 0.0  # kept but empty at its nodes' mean (an exact 0 interval: τ = 0)
    length = torch.full((m,), step, dtype=dtype)
    midpoint = torch.rand(m, generator=g, dtype=dtype) * 3 + 1
    source = torch.rand(m, channels, generator=g, dtype=dtype)
    optical_depth = torch.zeros(n_rays, dtype=dtype).index_add(0, torch.repeat_interleave(torch.arange(n_rays), counts),
                                                                density * length)
    grads = dict(grad_tau=torch.randn(n_rays, generator=g, dtype=dtype),
                 grad_depth=torch.randn(n_rays, generator=g, dtype=dtype),
                 grad_emitted=torch.randn(n_rays, channels, generator=g, dtype=dtype))
    return dict(density=density, length=length, midpoint=midpoint, source=source, optical_depth=optical_depth,
                interval_index=interval_index, offsets=offsets, path_length=path_length, **grads), step


def call(fn, case, step, stop=math.inf, color=False, optical_depth_only=False, emission=True):
    c = case
    return fn(c["density"], c["length"], None if optical_depth_only else c["midpoint"],
              c["source"] if emission else None, c["optical_depth"], c["interval_index"], c["offsets"],
              c["path_length"], c["grad_tau"], None if optical_depth_only else c["grad_depth"],
              c["grad_emitted"] if emission else None, step, stop, color, optical_depth_only)


@needs_extension
@pytest.mark.parametrize("parts", ["source", "color", "no_emission", "optical_depth_only", "stop"])
def test_skipped_coefficients_match_twin(dtype, parts):
    case, step = kept_case(dtype)
    kw = dict(color=parts == "color", optical_depth_only=parts == "optical_depth_only",
              emission=parts not in ("no_emission",), stop=1.5 if parts == "stop" else math.inf)
    ours, twin = call(skipped_coefficients, case, step, **kw), call(skipped_coefficients_torch, case, step, **kw)
    for name in ("start", "size", "ray"):
        assert torch.equal(getattr(ours, name), getattr(twin, name)), name
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    for name in ("along", "slope", "transmittance"):
        a, b = getattr(ours, name), getattr(twin, name)
        if parts == "optical_depth_only" and name != "along":
            assert a is None and b is None
        else:
            torch.testing.assert_close(a, b, **tol)
    if parts == "stop":  # a dark ray has no trailing stretch; the test has some of each
        offsets = case["offsets"]
        ends = offsets[1:] + torch.arange(offsets.shape[0] - 1)
        dark = case["optical_depth"] >= 1.5
        assert dark.any() and (~dark).any()
        assert not ours.size[ends][dark].any()


@needs_extension
def test_skipped_coefficients_follow_the_definitions():
    """Slot by slot in float64: the stretch before each kept interval and after the last, T the
    transmittance before it, D and B the depth sum and emitted radiance of what lies behind."""
    case, step = kept_case(torch.float64, n_rays=12)
    ours = call(skipped_coefficients, case, step)
    offsets, k = case["offsets"].tolist(), case["interval_index"].tolist()
    s_bar, delta, mid, src = case["density"], case["length"], case["midpoint"], case["source"]
    for r in range(len(offsets) - 1):
        first, last = offsets[r], offsets[r + 1]
        n_full = math.ceil(float(case["path_length"][r]) / step)
        previous = -1
        for j in range(last - first + 1):
            slot = first + r + j
            end = first + j if j < last - first else None
            start = previous + 1
            size = (k[end] if end is not None else n_full) - start
            tau = s_bar[first:first + j] * delta[first:first + j]
            T = math.exp(-float(tau.sum()))
            behind_d = behind_e = 0.0
            before = float(tau.sum())
            for i in range(first + j, last):
                ti = float(s_bar[i] * delta[i])
                Ti = math.exp(-before)
                w = Ti * -math.expm1(-ti)
                behind_d += w * float(mid[i])
                factor = Ti * float(delta[i]) * (-math.expm1(-ti) / ti if ti > 0 else 1.0)
                behind_e += factor * float((src[i] * case["grad_emitted"][r]).sum())
                before += ti
            along = float(case["grad_tau"][r]) - float(case["grad_depth"][r]) * behind_d - behind_e
            assert (int(ours.start[slot]), int(ours.size[slot]), int(ours.ray[slot])) == (start, size, r)
            assert math.isclose(float(ours.transmittance[slot]), T, rel_tol=1e-13)
            assert math.isclose(float(ours.slope[slot]), float(case["grad_depth"][r]) * T, rel_tol=1e-13)
            assert math.isclose(float(ours.along[slot]), along, rel_tol=1e-12, abs_tol=1e-13)
            if end is not None:
                previous = k[end]


@needs_extension
def test_skipped_coefficients_thread_independent_and_empty():
    case, step = kept_case(torch.float64, n_rays=4000, seed=3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = call(skipped_coefficients, case, step)
        torch.set_num_threads(2)
        two = call(skipped_coefficients, case, step)
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(one, two))
    none = {name: t[:0] if name not in ("offsets",) else t[:1] for name, t in case.items()}
    empty = call(skipped_coefficients, none, step)
    assert all(t.shape == (0,) for t in empty)


@needs_extension
def test_skipped_coefficients_errors_name_the_argument():
    case, step = kept_case(torch.float64)
    bad = dict(case, interval_index=case["interval_index"].flip(0))
    with pytest.raises(RuntimeError, match="interval_index must increase"):
        call(skipped_coefficients, bad, step)
    with pytest.raises(RuntimeError, match="grad_tau must have shape"):
        call(skipped_coefficients, dict(case, grad_tau=case["grad_tau"][:-1]), step)
    with pytest.raises(RuntimeError, match="source must have shape"):
        call(skipped_coefficients, dict(case, source=case["source"][:-1]), step)
    with pytest.raises(ValueError, match="midpoint and grad_depth"):
        skipped_coefficients(case["density"], case["length"], None, None, case["optical_depth"],
                             case["interval_index"], case["offsets"], case["path_length"], case["grad_tau"], None,
                             None, step)


@needs_extension
def test_skipped_coefficients_opcheck():
    case, step = kept_case(torch.float64, n_rays=8)
    c = case
    torch.library.opcheck(
        torch.ops.torchvol.skipped_coefficients.default,
        (c["density"], c["length"], c["midpoint"], c["source"], c["optical_depth"], c["interval_index"], c["offsets"],
         c["path_length"], c["grad_tau"], c["grad_depth"], c["grad_emitted"], step, math.inf, False, False),
        test_utils=("test_schema", "test_faketensor"))


@needs_extension
def test_skipped_coefficients_read_strided_columns():
    """σ̄ and L̄ as columns of one stacked lookup (how the march has them): the values of contiguous copies."""
    case, step = kept_case(torch.float32)
    stacked = torch.cat([case["density"][:, None], case["source"]], dim=1)
    strided = dict(case, density=stacked[:, 0], source=stacked[:, 1:])
    assert not strided["density"].is_contiguous() and not strided["source"].is_contiguous()
    ours, plain = call(skipped_coefficients, strided, step), call(skipped_coefficients, case, step)
    assert all(torch.equal(a, b) for a, b in zip(ours, plain))
