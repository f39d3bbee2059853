"""Light sources for single scattering: what a point x of the medium receives.

``DirectionalLight(direction, irradiance)``: ``direction`` is where the light
travels; E = irradiance (on a plane perpendicular to it), from infinitely far.
``PointLight(position, intensity)``: E = I / r² at distance r.
Both are ``nn.Module``s; tensors passed as ``nn.Parameter`` are registered
(gradients flow to the light's power either way).
"""
from typing import NamedTuple, Union

import torch
from torch import Tensor, nn

from .checks import as_floating_tensor, check_finite, check_nonnegative, check_shape

__all__ = ["Light", "DirectionalLight", "PointLight", "Illumination"]


class Illumination(NamedTuple):
    """What points `(P,)` receive from one light.

    Attributes:
        propagation: `(P, 3)` unit direction the light travels at each point.
        distance: `(P,)` distance to the light (inf for a directional light): shadow rays end there.
        irradiance: `(P, C)` E before attenuation by the medium.
    """

    propagation: Tensor
    distance: Tensor
    irradiance: Tensor


def _power(name: str, value, like_name: str) -> Tensor:
    power = as_floating_tensor(name, value)
    power = power.reshape(1) if power.dim() == 0 else power
    check_shape(name, power, "() or (C,)", power.dim() == 1 and power.shape[0] > 0)
    check_finite(name, power)
    check_nonnegative(name, power)
    return power


def _vector(name: str, value) -> Tensor:
    vector = as_floating_tensor(name, value)
    check_shape(name, vector, "(3,)", vector.shape == (3,))
    check_finite(name, vector)
    return vector


class Light(nn.Module):
    """Base class: ``illuminate(points (P, 3)) -> Illumination``."""

    def _keep(self, name: str, value: Tensor) -> None:
        if isinstance(value, nn.Parameter):
            self.register_parameter(name, value)
        else:
            self.register_buffer(name, value)

    @property
    def channels(self) -> int:
        raise NotImplementedError

    def illuminate(self, points: Tensor) -> Illumination:  # pragma: no cover - abstract
        raise NotImplementedError


class DirectionalLight(Light):
    """Parallel light from infinitely far away.

    Args:
        direction: `(3,)` the direction the light travels (normalised here).
        irradiance: E, a number or `(C,)`, >= 0.

    Example:
        >>> light = DirectionalLight([0.0, 0.0, -2.0], [1.0, 2.0, 3.0])
        >>> light.illuminate(torch.zeros(1, 3)).propagation
        tensor([[ 0.,  0., -1.]])
    """

    def __init__(self, direction, irradiance: Union[Tensor, float] = 1.0):
        super().__init__()
        direction = _vector("direction", direction)
        norm = torch.linalg.vector_norm(direction)
        if not bool(norm > 0):
            raise ValueError("direction must be a non-zero vector, got (0, 0, 0)")
        self.register_buffer("direction", direction / norm)
        self._keep("irradiance", _power("irradiance", irradiance, "direction"))

    @property
    def channels(self) -> int:
        return self.irradiance.shape[0]

    def illuminate(self, points: Tensor) -> Illumination:
        n = points.shape[0]
        propagation = self.direction.to(points).expand(n, 3)
        distance = torch.full((n,), float("inf"), dtype=points.dtype, device=points.device)
        return Illumination(propagation, distance, self.irradiance.to(points.dtype).expand(n, -1))


class PointLight(Light):
    """An isotropic point source.

    Args:
        position: `(3,)` world position (inside or outside the volume).
        intensity: I, a number or `(C,)`, >= 0; E = I / r².

    Example:
        >>> PointLight([0.0, 0.0, 2.0], 4.0).illuminate(torch.zeros(1, 3)).irradiance
        tensor([[1.]])
    """

    def __init__(self, position, intensity: Union[Tensor, float] = 1.0):
        super().__init__()
        self.register_buffer("position", _vector("position", position))
        self._keep("intensity", _power("intensity", intensity, "position"))

    @property
    def channels(self) -> int:
        return self.intensity.shape[0]

    def illuminate(self, points: Tensor) -> Illumination:
        offset = points - self.position.to(points)
        r2 = (offset * offset).sum(dim=-1)
        # A sample exactly on the light would see E = inf; a floor keeps values finite there.
        r2 = r2.clamp_min(torch.finfo(points.dtype).eps)
        distance = r2.sqrt()
        propagation = offset / distance[:, None]
        return Illumination(propagation, distance, self.intensity.to(points.dtype) / r2[:, None])
