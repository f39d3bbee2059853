"""Phase functions p(cos θ), normalised over the sphere (docs/physics.md (6)).

cos θ = dot(direction the light travels, direction towards the camera), so
cos θ = 1 is forward scattering (docs/physics.md). Each is an ``nn.Module`` whose
parameter (g) may be a tensor with gradients.
"""
import math
from typing import Union

import torch
from torch import Tensor, nn

__all__ = ["PhaseFunction", "Isotropic", "HenyeyGreenstein", "Rayleigh"]


class PhaseFunction(nn.Module):
    """Base class: ``phase(cos_theta) -> p``, same shape, integrating to 1 over the sphere."""

    def forward(self, cos_theta: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


class Isotropic(PhaseFunction):
    """p = 1 / (4π).

    Example:
        >>> Isotropic()(torch.tensor([0.3]))
        tensor([0.0796])
    """

    def forward(self, cos_theta: Tensor) -> Tensor:
        return torch.full_like(cos_theta, 1.0 / (4.0 * math.pi))


class HenyeyGreenstein(PhaseFunction):
    """Henyey–Greenstein: p = (1 - g²) / (4π (1 + g² - 2 g cos θ)^{3/2}), mean cosine g.

    Args:
        g: asymmetry in (-1, 1); g > 0 scatters forward. A number or a 0-dim tensor
            (gradients flow to it).

    Example:
        >>> HenyeyGreenstein(0.0)(torch.tensor([1.0])) * 4 * math.pi
        tensor([1.])
    """

    def __init__(self, g: Union[float, Tensor] = 0.0):
        super().__init__()
        if isinstance(g, Tensor):
            if g.dim() != 0 or not g.is_floating_point():
                raise ValueError(f"g must be a number or a 0-dim floating tensor, got shape {tuple(g.shape)}")
            value = float(g.detach())
        elif isinstance(g, (int, float)) and not isinstance(g, bool):
            value = float(g)
        else:
            raise TypeError(f"g must be a number or a tensor, got {type(g).__name__}")
        if not (-1.0 < value < 1.0):
            raise ValueError(f"g must satisfy |g| < 1, got {value}")
        self.g = g

    def forward(self, cos_theta: Tensor) -> Tensor:
        g = torch.as_tensor(self.g, dtype=cos_theta.dtype, device=cos_theta.device)
        denominator = (1.0 + g * g - 2.0 * g * cos_theta).clamp_min(torch.finfo(cos_theta.dtype).tiny)
        return (1.0 - g * g) / (4.0 * math.pi * denominator * denominator.sqrt())

    def extra_repr(self) -> str:
        return f"g={float(torch.as_tensor(self.g)):.4g}"


class Rayleigh(PhaseFunction):
    """Rayleigh scattering: p = 3 (1 + cos² θ) / (16 π).

    Example:
        >>> Rayleigh()(torch.tensor([0.0])) * 16 * math.pi / 3
        tensor([1.])
    """

    def forward(self, cos_theta: Tensor) -> Tensor:
        return 3.0 * (1.0 + cos_theta * cos_theta) / (16.0 * math.pi)
