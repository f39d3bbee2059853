import math

import pytest
import torch

from torchvol.quadrature import QUADRATURES, composite, exprel_neg, interval_means, place_intervals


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
    lengths = torch.tensor([0.0, 0.05, 1.0, 2.37, 0.1], dtype=torch.float64)
    step = 0.1
    intervals = place_intervals(lengths, step, rule)
    n = math.ceil(2.37 / step)
    assert intervals.length.shape == (5, n)
    torch.testing.assert_close(intervals.length.sum(dim=1), lengths)
    assert bool((intervals.length <= step).all()) and bool((intervals.length >= 0).all())
    assert bool((intervals.nodes <= lengths[:, None] + 1e-15).all())
    if rule == "trapezoid":
        assert intervals.nodes.shape == (5, n + 1)
        torch.testing.assert_close(intervals.nodes[:, -1], lengths)


def test_bad_rule_raises():
    with pytest.raises(ValueError, match="quadrature must be one of"):
        place_intervals(torch.ones(2), 0.1, "simpson")


def test_interval_means():
    values = torch.tensor([[1.0, 3.0, 7.0]])
    torch.testing.assert_close(interval_means(values, "trapezoid"), torch.tensor([[2.0, 5.0]]))
    assert interval_means(values, "midpoint") is values


def test_composite_piecewise_constant_is_exact():
    # Two intervals: (σ=1, δ=0.5, L_e=2) then (σ=3, δ=0.25, L_e=5); exact integral by hand.
    density = torch.tensor([[1.0, 3.0]], dtype=torch.float64)
    length = torch.tensor([[0.5, 0.25]], dtype=torch.float64)
    emission = torch.tensor([[[2.0], [5.0]]], dtype=torch.float64)
    result = composite(density, length, emission)
    t1 = math.exp(-0.5)
    expected = 2.0 * (1 - t1) + t1 * 5.0 / 3.0 * (1 - math.exp(-0.75))
    assert result.emitted.item() == pytest.approx(expected, rel=1e-14)
    assert result.optical_depth.item() == pytest.approx(1.25, rel=1e-15)
    torch.testing.assert_close(result.transmittance_before, torch.tensor([[1.0, t1]], dtype=torch.float64))
    torch.testing.assert_close(result.weights.sum(), torch.tensor(1 - math.exp(-1.25), dtype=torch.float64))
    color = composite(density, length, emission, "color")
    expected_color = 2.0 * (1 - t1) + t1 * 5.0 * (1 - math.exp(-0.75))
    assert color.emitted.item() == pytest.approx(expected_color, rel=1e-14)


def test_float32_optical_depth_accumulates_in_float64():
    n = 200_000
    density = torch.full((1, n), 0.1, dtype=torch.float32)
    length = torch.full((1, n), 1e-3, dtype=torch.float32)
    result = composite(density, length)
    exact = n * float(torch.tensor(0.1, dtype=torch.float32) * torch.tensor(1e-3, dtype=torch.float32))
    assert abs(result.optical_depth.item() - exact) / exact < 1e-6
