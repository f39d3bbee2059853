"""Single scattering: the in-scattered source from the lights (seed eq. 二.18, DESIGN.md §1).

    L_s(x, ω) = L_e(x) + σ_s(x) Σ_lights p(cos θ) E_light(x) T_light(x)

with σ_s = ρ σ_t, cos θ = dot(light propagation, -ω), and T_light the
transmittance from x to the light along a shadow ray. The renderer adds
``σ_t · ρ Σ p E T_light`` to the source at every quadrature node.

Shadow transmittance, per light:

``"exact"``
    One shadow ray per camera sample, marched with the renderer's tracking
    (empty-space skipping, early termination at ``stop_transmittance``).
``"volume"``
    The optical depth to the light is marched once per render from every cell
    centre of a grid over the box (the *light transmittance volume*), then
    interpolated trilinearly at the camera samples and exponentiated. Shared by
    every camera sample; its error comes from interpolating τ between cell
    centres (second order in the cell size where τ is smooth, larger at shadow
    edges) and is measured against ``"exact"`` in tests and benchmarks.
``"auto"`` (default)
    ``"volume"`` when it needs fewer shadow rays than the camera has samples
    (a directional light and a large image), else ``"exact"``.
"""
import math
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from .grid import DenseGrid, _trilinear
from .lights import DirectionalLight, Light, PointLight
from .phase import Isotropic, PhaseFunction

__all__ = ["SHADOW_MODES", "InScattering", "cell_centres", "light_optical_depth_volume"]

SHADOW_MODES = ("auto", "exact", "volume")


def cell_centres(bounds: Tensor, resolution) -> Tensor:
    """World positions of the cell centres of a `(D, H, W)` grid in ``bounds`` -> `(D, H, W, 3)`."""
    D, H, W = resolution
    axes = [
        bounds[0, a] + (torch.arange(n, dtype=bounds.dtype, device=bounds.device) + 0.5) * (bounds[1, a] - bounds[0, a]) / n
        for a, n in enumerate((W, H, D))
    ]
    z, y, x = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return torch.stack([x, y, z], dim=-1)


class InScattering:
    """The in-scattered radiance ρ Σ p E T_light at points, for one render.

    Built once per render (light volumes are marched here); called at every
    chunk of quadrature nodes.

    Args:
        grid: the medium (its albedo and density).
        lights: the light sources.
        phase: phase function (isotropic if None).
        shadow_optical_depth: ``(origins (P, 3), directions (P, 3), t_max (P,)) -> τ (P,)``,
            the renderer's march along shadow rays.
        shadow: one of ``SHADOW_MODES``.
        camera_samples: how many camera samples the render will look up (for ``"auto"``).
        volume_resolution: `(D, H, W)` of light transmittance volumes (default: the grid's).
    """

    def __init__(
        self,
        grid: DenseGrid,
        lights: Sequence[Light],
        phase: Optional[PhaseFunction],
        shadow_optical_depth: Callable[[Tensor, Tensor, Tensor], Tensor],
        shadow: str = "auto",
        camera_samples: int = 0,
        volume_resolution=None,
    ):
        self.grid = grid
        self.lights = list(lights)
        self.phase = Isotropic() if phase is None else phase
        self.shadow_optical_depth = shadow_optical_depth
        self.albedo = grid.albedo_sampler()
        resolution = tuple(volume_resolution) if volume_resolution is not None else tuple(grid.density.shape)
        n_voxels = math.prod(resolution)
        self.volumes = []
        for light in self.lights:
            use_volume = shadow == "volume" or (
                shadow == "auto" and isinstance(light, DirectionalLight) and n_voxels < camera_samples
            )
            self.volumes.append(light_optical_depth_volume(grid, light, shadow_optical_depth, resolution) if use_volume else None)

    def __call__(self, points: Tensor, view_directions: Tensor) -> Tensor:
        """ρ Σ_lights p E T_light at points `(P, 3)` seen along unit ``view_directions`` `(P, 3)` -> `(P, C)`."""
        total = None
        for light, volume in zip(self.lights, self.volumes):
            illumination = light.illuminate(points)
            cos_theta = -(illumination.propagation * view_directions).sum(dim=-1)
            if volume is None:
                tau = self.shadow_optical_depth(points, -illumination.propagation, illumination.distance)
            else:
                tau = _trilinear(volume[None], self.grid.bounds, points)[0]
            term = (self.phase(cos_theta) * torch.exp(-tau))[:, None] * illumination.irradiance
            total = term if total is None else total + term
        return self.albedo(points) * total


def light_optical_depth_volume(
    grid: DenseGrid,
    light: Light,
    shadow_optical_depth: Callable[[Tensor, Tensor, Tensor], Tensor],
    resolution=None,
) -> Tensor:
    """Optical depth from every cell centre of a grid over the box to the light, `(D, H, W)`.

    Differentiable with respect to the density (the shadow rays are marched with
    torch lookups).
    """
    resolution = tuple(resolution) if resolution is not None else tuple(grid.density.shape)
    centres = cell_centres(grid.bounds.detach(), resolution).reshape(-1, 3)
    illumination = light.illuminate(centres)
    tau = shadow_optical_depth(centres, -illumination.propagation, illumination.distance)
    return tau.reshape(resolution)
