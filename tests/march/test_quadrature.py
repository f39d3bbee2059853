import math

import pytest
import torch

from torchvol.march.quadrature import RULES, QuadratureRule, QUADRATURES, composite, exprel_neg, interval_geometry, interval_means


def test_exprel_neg_values_and_gradients_are_finite_and_accurate():
    x = torch.tensor([0.0, 1e-300, 1e-12, 1e-6, 9.999e-3, 1e-2, 0.3, 5.0, 1e3, 1e8], dtype=torch.float64, requires_grad=True)
    y = exprel_neg(x)
    exact = [1.0 if v == 0 else -math.expm1(-v) / v for v in x.tolist()]
    torch.testing.assert_close(y, torch.tensor(exact, dtype=torch.float64), rtol=1e-15, atol=0)
    (grad,) = torch.autograd.grad(y.sum(), x)
    # d/dx (1 - e^-x)/x = (e^-x (1 + x) - 1) / x^2 -> -1/2 at 0; evaluated with mpmath-free care:
    # use the series -1/2 + x/3 - x^2/8 for small x, the closed form otherwise.
    def dexact(v):
        return -0.5 + v / 3 - v * v / 8 + v**3 / 30 if v < 1e-2 else (math.exp(-v) * (1 + v) - 1) / (v * v)
    torch.testing.assert_close(grad, torch.tensor([dexact(v) for v in x.tolist()], dtype=torch.float64), rtol=1e-9, atol=0)
    assert torch.autograd.gradcheck(exprel_neg, (torch.tensor([0.0, 1e-3, 0.5, 20.0], dtype=torch.float64, requires_grad=True),))


@pytest.mark.parametrize("rule", QUADRATURES)
def test_intervals_cover_the_path_exactly(rule):
    lengths = torch.tensor([0.05, 1.0, 2.37, 0.1], dtype=torch.float64)
    step = 0.1
    counts = torch.ceil(lengths / step).long()
    ray = torch.repeat_interleave(torch.arange(4), counts)
    k = torch.cat([torch.arange(int(n)) for n in counts])
    intervals = interval_geometry(k, lengths[ray], step, rule)
    total = torch.zeros(4, dtype=torch.float64).index_add(0, ray, intervals.length)
    torch.testing.assert_close(total, lengths)
    assert bool((intervals.length <= step).all()) and bool((intervals.length > 0).all())
    assert bool((intervals.nodes >= intervals.start[:, None]).all())
    assert bool((intervals.nodes <= (intervals.start + intervals.length)[:, None]).all())
    assert intervals.nodes.shape == (len(k), RULES[rule].size)


def test_bad_rule_raises():
    with pytest.raises(ValueError, match="quadrature must be one of"):
        interval_geometry(torch.zeros(2, dtype=torch.long), torch.ones(2), 0.1, "gauss")


def test_interval_means():
    values = torch.tensor([[1.0, 3.0], [7.0, 9.0]])
    torch.testing.assert_close(interval_means(values, "trapezoid"), torch.tensor([2.0, 8.0]))
    torch.testing.assert_close(interval_means(values[:, :1]), torch.tensor([1.0, 7.0]))
    with pytest.raises(ValueError, match="needs the rule"):
        interval_means(values)  # two nodes: their weights decide
    simpson = torch.tensor([[1.0, 4.0, 7.0], [0.0, 6.0, 0.0]])[:, :, None].expand(-1, -1, 2)
    torch.testing.assert_close(interval_means(simpson, "simpson"), torch.tensor([[4.0, 4.0], [4.0, 4.0]]))


@pytest.mark.parametrize("nodes, weights, message", [
    ((0.5,), (0.5,), "sum to 1"), ((0.7, 0.2), (0.5, 0.5), "increasing"), ((0.0, 1.5), (0.5, 0.5), r"\[0, 1\]"),
    ((0.5,), (0.5, 0.5), "as many"), ((0.0, 1.0), (1.5, -0.5), ">= 0"),
])
def test_bad_rules_raise(nodes, weights, message):
    with pytest.raises(ValueError, match=message):
        QuadratureRule("bad", nodes, weights, 1)


def test_composite_piecewise_constant_is_exact():
    # Two intervals: (σ=1, δ=0.5, L_e=2) then (σ=3, δ=0.25, L_e=5); exact integral by hand.
    # A second ray with no intervals gets zeros.
    density = torch.tensor([1.0, 3.0], dtype=torch.float64)
    length = torch.tensor([0.5, 0.25], dtype=torch.float64)
    emission = torch.tensor([[2.0], [5.0]], dtype=torch.float64)
    offsets = torch.tensor([0, 2, 2])
    result = composite(density, length, offsets, emission)
    t1 = math.exp(-0.5)
    expected = 2.0 * (1 - t1) + t1 * 5.0 / 3.0 * (1 - math.exp(-0.75))
    assert result.emitted[0].item() == pytest.approx(expected, rel=1e-14)
    assert result.optical_depth[0].item() == pytest.approx(1.25, rel=1e-15)
    assert result.emitted[1].item() == 0 and result.optical_depth[1].item() == 0
    torch.testing.assert_close(result.transmittance_before, torch.tensor([1.0, t1], dtype=torch.float64))
    torch.testing.assert_close(result.weights.sum(), torch.tensor(1 - math.exp(-1.25), dtype=torch.float64))
    color = composite(density, length, offsets, emission, "color")
    expected_color = 2.0 * (1 - t1) + t1 * 5.0 * (1 - math.exp(-0.75))
    assert color.emitted[0].item() == pytest.approx(expected_color, rel=1e-14)


def test_float32_optical_depth_accumulates_in_float64():
    n = 200_000
    density = torch.full((n,), 0.1, dtype=torch.float32)
    length = torch.full((n,), 1e-3, dtype=torch.float32)
    result = composite(density, length, torch.tensor([0, n]))
    exact = n * float(torch.tensor(0.1, dtype=torch.float32) * torch.tensor(1e-3, dtype=torch.float32))
    assert abs(result.optical_depth.item() - exact) / exact < 1e-6
