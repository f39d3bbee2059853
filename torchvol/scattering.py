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
    The optical depth to the light is marched once per render from every node
    of a vertex-centred grid over the box (nodes on the box faces too: the
    *light transmittance volume*), then interpolated trilinearly at the camera
    samples and exponentiated. Shared by every camera sample; its error comes
    from interpolating τ between nodes (second order in the node spacing where
    τ is smooth, larger at shadow edges) and is measured against ``"exact"`` in
    tests and benchmarks.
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

__all__ = ["SHADOW_MODES", "InScattering", "grid_nodes", "light_optical_depth_volume"]

SHADOW_MODES = ("auto", "exact", "volume")


def grid_nodes(bounds: Tensor, resolution) -> Tensor:
    """Vertex-centred nodes of a `(D, H, W)` grid spanning ``bounds``, faces included -> `(D, H, W, 3)`."""
    D, H, W = resolution
    axes = [torch.linspace(float(bounds[0, a]), float(bounds[1, a]), n, dtype=bounds.dtype, device=bounds.device)
            for a, n in enumerate((W, H, D))]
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
        volume_resolution: `(D, H, W)` nodes of light transmittance volumes (default: the
            grid's resolution + 1 per axis, so nodes sit on the density grid's cell corners).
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
        resolution = _volume_resolution(grid, volume_resolution)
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
                tau = _trilinear(volume[None], self.grid.bounds, points, vertex_centred=True)[0]
            term = (self.phase(cos_theta) * torch.exp(-tau))[:, None] * illumination.irradiance
            total = term if total is None else total + term
        return self.albedo(points) * total


def _volume_resolution(grid: DenseGrid, resolution) -> tuple:
    if resolution is None:
        return tuple(n + 1 for n in grid.density.shape)
    resolution = tuple(int(n) for n in resolution)
    if len(resolution) != 3 or min(resolution) < 2:
        raise ValueError(f"light_volume_resolution must be 3 ints >= 2, got {resolution}")
    return resolution


def light_optical_depth_volume(
    grid: DenseGrid,
    light: Light,
    shadow_optical_depth: Callable[[Tensor, Tensor, Tensor], Tensor],
    resolution=None,
) -> Tensor:
    """Optical depth from every node of a vertex-centred grid over the box to the light, `(D, H, W)`.

    Differentiable with respect to the density (the shadow rays are marched with
    torch lookups).
    """
    resolution = _volume_resolution(grid, resolution)
    nodes = grid_nodes(grid.bounds.detach(), resolution).reshape(-1, 3)
    illumination = light.illuminate(nodes)
    tau = shadow_optical_depth(nodes, -illumination.propagation, illumination.distance)
    return tau.reshape(resolution)
