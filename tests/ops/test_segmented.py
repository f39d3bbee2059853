"""``torchvol.ops.segmented``: scans, sums and broadcasts of packed samples, sample positions and
the geometry of packed intervals, the C++ ops against their twins."""
import pytest
import torch

import torchvol as tv
from torchvol.ops.segmented import (
    interval_nodes,
    interval_nodes_torch,
    ray_points,
    ray_points_torch,
    segment_broadcast,
    segment_broadcast_torch,
    segmented_cumsum,
    segmented_cumsum_torch,
    segmented_sum,
    segmented_sum_torch,
)
from torchvol.ops.rules import QUADRATURES, RULES

needs_extension = pytest.mark.skipif(not tv.has_extension(), reason="torchvol._C not built")


@needs_extension
def test_segmented_cumsum_cpp_matches_twin_opcheck_and_gradcheck(dtype):
    generator = torch.Generator().manual_seed(3)
    counts = torch.randint(0, 9, (40,), generator=generator)
    counts[5] = 0
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
    values = torch.rand(int(counts.sum()), generator=generator, dtype=dtype)
    for reverse in (False, True):
        torch.testing.assert_close(
            torch.ops.torchvol.segmented_cumsum(values, offsets, reverse), segmented_cumsum_torch(values, offsets, reverse)
        )
    v64 = values.double().requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.segmented_cumsum.default, (v64, offsets, False))
    assert torch.autograd.gradcheck(lambda v: segmented_cumsum(v, offsets), (v64,))
    assert torch.autograd.gradcheck(lambda v: segmented_cumsum_torch(v, offsets), (v64,))


def random_segments(seed: int, n: int = 30):
    """(generator, counts (n,), offsets (n + 1,)) of packed segments of 0..6 values, the first empty."""
    generator = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 7, (n,), generator=generator)
    counts[0] = 0
    return generator, counts, torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])


@needs_extension
@pytest.mark.parametrize("channels", [None, 3])
def test_segmented_sum_cpp_matches_twin_opcheck_and_gradcheck(dtype, channels):
    generator, counts, offsets = random_segments(4)
    shape = (int(counts.sum()),) if channels is None else (int(counts.sum()), channels)
    values = torch.rand(shape, generator=generator, dtype=dtype)
    got = torch.ops.torchvol.segmented_sum(values, offsets)
    torch.testing.assert_close(got, segmented_sum_torch(values, offsets))
    assert got.shape == (30,) + shape[1:] and bool((got[0] == 0).all())
    v64 = values.double().requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.segmented_sum.default, (v64, offsets))
    assert torch.autograd.gradcheck(lambda v: segmented_sum(v, offsets), (v64,))


@needs_extension
@pytest.mark.parametrize("channels", [None, 3])
def test_segment_broadcast_cpp_matches_twin_opcheck_and_gradcheck(dtype, channels):
    generator, counts, offsets = random_segments(5)
    shape = (30,) if channels is None else (30, channels)
    values = torch.rand(shape, generator=generator, dtype=dtype)
    got = torch.ops.torchvol.segment_broadcast(values, offsets)
    assert torch.equal(got, segment_broadcast_torch(values, offsets))
    assert got.shape == (int(counts.sum()),) + shape[1:]
    v64 = values.double().requires_grad_()
    torch.library.opcheck(torch.ops.torchvol.segment_broadcast.default, (v64, offsets))
    assert torch.autograd.gradcheck(lambda v: segment_broadcast(v, offsets), (v64,))
    # With segment ids the twin path gathers (no output-size sync on GPUs): the same values.
    ids = torch.repeat_interleave(torch.arange(30), counts)
    assert torch.equal(segment_broadcast_torch(values, offsets), values.index_select(0, ids))
    # Its backward is segmented_sum and the other way round: second derivatives too.
    assert torch.autograd.gradgradcheck(lambda v: segment_broadcast(v, offsets), (v64,))
    m64 = torch.rand(int(counts.sum()), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradgradcheck(lambda v: segmented_sum(v, offsets), (m64,))


@needs_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("nodes", [1, 2])
def test_ray_points_cpp_matches_twin_opcheck_and_gradcheck(dtype, nodes):
    g = torch.Generator().manual_seed(nodes)
    counts = torch.tensor([0, 3, 1, 0, 7, 2])
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
    base, directions = (torch.randn(len(counts), 3, generator=g, dtype=dtype) for _ in range(2))
    distances = torch.rand(int(counts.sum()), nodes, generator=g, dtype=dtype)
    ours = ray_points(base, directions, offsets, distances)
    twin = ray_points_torch(base, directions, offsets, distances)
    assert ours.shape == (int(counts.sum()), nodes, 3)
    torch.testing.assert_close(ours, twin, rtol=0, atol=0)
    leaves = [x.clone().requires_grad_() for x in (base, directions, distances)]
    weights = torch.randn(ours.shape, generator=g, dtype=dtype)
    (ray_points(leaves[0], leaves[1], offsets, leaves[2]) * weights).sum().backward()
    twin_leaves = [x.clone().requires_grad_() for x in (base, directions, distances)]
    (ray_points_torch(twin_leaves[0], twin_leaves[1], offsets, twin_leaves[2]) * weights).sum().backward()
    for a, b in zip(leaves, twin_leaves):
        torch.testing.assert_close(a.grad, b.grad)
    torch.library.opcheck(torch.ops.torchvol.ray_points.default, (leaves[0], leaves[1], offsets, leaves[2]))
    if dtype == torch.float64:
        assert torch.autograd.gradcheck(lambda b, d, s: ray_points(b, d, offsets, s), leaves)


def test_segmented_cumsum_is_per_segment_not_global():
    # A huge first segment must not cost the later ones their precision (float32, scanned in float64).
    values = torch.cat([torch.full((1000,), 1e6), torch.full((3,), 1e-3)]).float()
    offsets = torch.tensor([0, 1000, 1003])
    for scan in (segmented_cumsum, segmented_cumsum_torch):
        out = scan(values, offsets)
        torch.testing.assert_close(out[-3:], torch.tensor([0.0, 1e-3, 2e-3]), rtol=1e-6, atol=0)
    for total in (segmented_sum, segmented_sum_torch):
        torch.testing.assert_close(total(values, offsets), torch.tensor([1e9, 3e-3]), rtol=1e-6, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("rule", QUADRATURES)
@pytest.mark.parametrize("with_midpoint", [True, False])
def test_interval_nodes_cpp_matches_twin_bitwise(dtype, rule, with_midpoint):
    # Packed intervals as skipping leaves them (gaps in k, rays with none, a short last step).
    generator = torch.Generator().manual_seed(3)
    step = 0.037
    path_length = (torch.rand(50, generator=generator, dtype=torch.float64) * 2).to(dtype)
    path_length[::7] = 0.0
    n_per_ray = torch.ceil(path_length.double() / step).long()
    kept = [torch.nonzero(torch.rand(int(n), generator=generator) > 0.3).squeeze(1) for n in n_per_ray]
    interval_index = torch.cat(kept)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(torch.tensor([len(k) for k in kept]), 0)])
    t_near = (torch.rand(50, generator=generator, dtype=torch.float64) * 3 + 1).to(dtype) if with_midpoint else None
    want = interval_nodes_torch(interval_index, offsets, path_length, t_near, step, rule)
    ids = torch.repeat_interleave(torch.arange(50), offsets.diff())
    by_ids = interval_nodes_torch(interval_index, offsets, path_length, t_near, step, rule, segment_ids=ids)
    got = interval_nodes(interval_index, offsets, path_length, t_near, step, rule)
    assert (got[2] is None) == (want[2] is None) == (by_ids[2] is None) == (not with_midpoint)
    for g, b, w in zip(got, by_ids, want):
        if w is not None:
            assert g.dtype == dtype and torch.equal(g, w) and torch.equal(b, w)
    lengths = want[0]
    assert bool((lengths > 0).all()) and bool((lengths <= step * (1 + 1e-6)).all())
    # Against the definition, written out in float64 per interval (not the helper the twin
    # calls): interval k of a ray of length L is [k step, min((k + 1) step, L)], node j at
    # start + f_j length, the midpoint distance t_near + start + length / 2.
    atol = 2e-6 if dtype == torch.float32 else 1e-13  # (distances up to ~6: float32 rounds at ~4e-7)
    fractions = RULES[rule].nodes
    for m in range(0, len(interval_index), 7):
        k, r = int(interval_index[m]), int(ids[m])
        L = float(path_length[r])
        start, end = k * step, min((k + 1) * step, L)
        assert float(lengths[m]) == pytest.approx(end - start, abs=atol)
        for j, f in enumerate(fractions):
            assert float(want[1][m, j]) == pytest.approx(start + f * (end - start), abs=atol)
        if with_midpoint:
            assert float(want[2][m]) == pytest.approx(float(t_near[r]) + (start + end) / 2, abs=atol)
    if tv.has_extension():
        args = (interval_index, offsets, path_length, t_near, step, list(RULES[rule].nodes))
        torch.library.opcheck(torch.ops.torchvol.interval_nodes.default, args,
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
        for bad in ([], [0.5, 1.5]):  # the op takes a rule as data: its node fractions
            with pytest.raises(RuntimeError, match="at least one node|must lie in"):
                torch.ops.torchvol.interval_nodes(interval_index, offsets, path_length, t_near, step, bad)
    with pytest.raises(ValueError, match="quadrature must be one of"):
        interval_nodes(interval_index, offsets, path_length, t_near, step, "gauss")
    # interval_index None: each ray's first intervals (a full march, or one stopped early on
    # a fully occupied grid), the same numbers as that index written out.
    prefix_counts = torch.minimum(n_per_ray, offsets.diff() + 3)
    prefix_offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(prefix_counts, 0)])
    prefix_ids = torch.repeat_interleave(torch.arange(50), prefix_counts)
    prefix_index = torch.arange(len(prefix_ids)) - prefix_offsets[:-1][prefix_ids]
    want = interval_nodes_torch(prefix_index, prefix_offsets, path_length, t_near, step, rule)
    for got in (interval_nodes(None, prefix_offsets, path_length, t_near, step, rule),
                interval_nodes_torch(None, prefix_offsets, path_length, t_near, step, rule),
                interval_nodes_torch(None, prefix_offsets, path_length, t_near, step, rule, segment_ids=prefix_ids)):
        for g, w in zip(got, want):
            assert (g is None) == (w is None) and (w is None or torch.equal(g, w))
    if tv.has_extension():
        args = (None, prefix_offsets, path_length, t_near, step, list(RULES[rule].nodes))
        torch.library.opcheck(torch.ops.torchvol.interval_nodes.default, args,
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
