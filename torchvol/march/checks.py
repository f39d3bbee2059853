"""Validation of the renderer's arguments: the medium and rays, the lights and phase, the
background and the radiance channels a scene implies. Each error names the argument and the
shapes it got; the march's own settings are checked by :class:`~torchvol.march.settings.MarchSettings`.
"""
from typing import Optional, Sequence

import torch
from torch import Tensor

from ..core.checks import as_floating_tensor, check_finite, check_same_float_dtype
from ..core.lights import Light
from ..core.medium import albedo_channels, check_medium
from ..core.phase import PhaseFunction
from ..core.rays import Rays

__all__ = ["check_medium_and_rays", "check_lights", "flat_background", "scene_channels"]


def check_medium_and_rays(grid, rays) -> None:
    """TypeError unless ``grid`` is a medium (:class:`~torchvol.Medium`) and ``rays`` are Rays of its dtype."""
    check_medium(grid)
    if not isinstance(rays, Rays):
        raise TypeError(f"rays must be a torchvol.Rays, got {type(rays).__name__}")
    check_same_float_dtype(("grid.bounds", "rays.origins"), (grid.bounds, rays.origins))


def check_lights(lights, phase) -> list:
    """The lights as a list, or TypeError; phase must be a PhaseFunction or None."""
    if isinstance(lights, Light):
        lights = [lights]
    try:
        lights = list(lights)
    except TypeError:
        raise TypeError(f"lights must be a sequence of torchvol lights, got {type(lights).__name__}") from None
    for i, light in enumerate(lights):
        if not isinstance(light, Light):
            raise TypeError(f"lights[{i}] must be a DirectionalLight or PointLight, got {type(light).__name__}")
    if phase is not None and not isinstance(phase, PhaseFunction):
        raise TypeError(f"phase must be a torchvol phase function (Isotropic, HenyeyGreenstein, ...), got {type(phase).__name__}")
    return lights


def scene_channels(grid, lights: Sequence[Light], scattering: bool) -> Optional[int]:
    """The radiance channel count the scene implies (None if nothing sets one), or ValueError."""
    counts = {}
    if grid.channels is not None:
        counts["emission"] = grid.channels
    if scattering:
        albedo = albedo_channels(grid)
        if albedo is not None:
            counts["albedo"] = albedo
        for i, light in enumerate(lights):
            counts[f"lights[{i}]"] = light.channels
    n = max(counts.values()) if counts else None  # (no default=: torch.compile cannot trace it)
    bad = {name: c for name, c in counts.items() if c not in (1, n)}
    if bad:
        raise ValueError(f"channel counts must be 1 or one common C, got {counts}")
    return n


def flat_background(
    background, batch_shape: torch.Size, like: Tensor, channels: Optional[int], validate: bool = True
) -> Optional[Tensor]:
    """Background radiance (a number, `(C,)` or `(..., C)`) broadcast to `(R, C)`, or None;
    ValueError for NaN / inf entries where ``validate``."""
    if background is None:
        return None
    background = as_floating_tensor("background", background, like=like)
    check_same_float_dtype(("rays", "background"), (like, background))
    if validate:
        check_finite("background", background)
    background = background.reshape(1) if background.dim() == 0 else background
    n_channels = channels if channels is not None else background.shape[-1]
    try:
        return torch.broadcast_to(background, (*batch_shape, n_channels)).reshape(-1, n_channels)
    except RuntimeError:
        want = "C" if channels is None else str(channels)
        raise ValueError(
            f"background must broadcast to the ray batch shape {tuple(batch_shape)} with {want} channels: "
            f"a number, ({want},) or {(*batch_shape, want)}; got {tuple(background.shape)}"
        ) from None
