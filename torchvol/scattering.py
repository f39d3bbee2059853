"""Single scattering: the in-scattered source from the lights (seed eq. 二.18, DESIGN.md §1).

    L_s(x, ω) = L_e(x) + σ_s(x) Σ_lights p(cos θ) E_light(x) T_light(x)

with σ_s = ρ σ_t, cos θ = dot(light propagation, -ω), and T_light the
transmittance from x to the light along a shadow ray. The renderer adds
``σ_t · ρ Σ p E T_light`` to the source at every quadrature node.

Shadow transmittance, per light:

``"exact"``
    One shadow ray per camera sample, marched with the renderer's tracking
    (empty-space skipping, early termination at ``stop_transmittance``).
``"volume"`` (directional lights)
    A *light transmittance volume* in light space, computed once per render and
    shared by every camera sample: a lattice of parallel shadow rays with
    spacing ``light_volume_spacing`` across the beam is marched through the box
    along the light (one ray gives the optical depth at every depth along it),
    giving τ on a regular (u, v, depth) grid; camera samples interpolate it
    trilinearly and exponentiate. It costs lattice rays x depth samples lookups
    instead of one shadow ray per camera sample; its error is that of
    interpolating τ (second order in the spacing where τ is smooth, larger at
    shadow edges) and is measured against ``"exact"`` in tests and benchmarks.
    Point lights always use ``"exact"``.
``"auto"`` (default)
    ``"volume"`` for a directional light when it needs fewer lookups than exact
    shadow rays would, else ``"exact"``.
"""
import math
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from .grid import DenseGrid
from .ops import ray_box_intersect
from .lights import DirectionalLight, Light, PointLight
from .phase import Isotropic, PhaseFunction

__all__ = ["SHADOW_MODES", "InScattering", "LightSpaceVolume"]

SHADOW_MODES = ("auto", "exact", "volume")


class LightSpaceVolume:
    """Optical depth to a directional light on a light-aligned lattice over the box.

    Axes: u, v across the beam, w along it (the light's travel direction). The
    lattice spans the box's extent in (u, v, w); lattice ray (i, j) starts on the
    plane w = w_min and runs along w through the box; τ at depth node k is the
    optical depth from where it entered the box to depth w_k (0 before the box),
    integrated per depth interval (clipped to the box) with the midpoint rule.

    Args:
        grid: the medium.
        light: a :class:`DirectionalLight`.
        spacing: lattice spacing across the beam and along it, world units.
        sample: the grid's density lookup ``points (P, 3) -> (density (P,), _)``.
        max_samples: lookups per chunk of lattice rays.
    """

    def __init__(self, grid: DenseGrid, light: DirectionalLight, spacing: float, sample, max_samples: int = 1 << 22):
        bounds = grid.bounds.detach()
        dtype, device = bounds.dtype, bounds.device
        w = light.direction.to(dtype)
        helper = torch.zeros(3, dtype=dtype, device=device)
        helper[int(torch.argmin(w.abs()))] = 1.0
        u = torch.nn.functional.normalize(torch.linalg.cross(w, helper), dim=0)
        v = torch.linalg.cross(w, u)
        self.frame = torch.stack([u, v, w])  # rows: u, v, w
        corners = torch.stack(
            [torch.stack([bounds[i, 0], bounds[j, 1], bounds[k, 2]]) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        )
        light_space = corners @ self.frame.T  # (8, 3)
        self.lo, self.hi = light_space.amin(dim=0), light_space.amax(dim=0)
        extent = (self.hi - self.lo).tolist()
        self.shape = tuple(max(2, int(math.ceil(e / spacing)) + 1) for e in extent)  # nodes along u, v, w
        n_u, n_v, n_w = self.shape
        axes = [torch.linspace(float(self.lo[a]), float(self.hi[a]), n, dtype=dtype, device=device)
                for a, n in enumerate(self.shape)]
        depth = axes[2] - self.lo[2]  # node depths from the start plane, (n_w,)
        vv, uu = torch.meshgrid(axes[1], axes[0], indexing="ij")
        origins = (uu[..., None] * u + vv[..., None] * v + self.lo[2] * w).reshape(-1, 3)  # (n_v * n_u, 3)
        directions = w.expand_as(origins)
        t_in, t_out = ray_box_intersect(origins, directions, bounds)
        rays_per_chunk = max(1, max_samples // (n_w - 1))
        tau_nodes = []
        for start in range(0, origins.shape[0], rays_per_chunk):
            sl = slice(start, start + rays_per_chunk)
            lo = torch.maximum(depth[:-1], t_in[sl, None])  # depth intervals clipped to the box
            hi = torch.minimum(depth[1:], t_out[sl, None])
            length = (hi - lo).clamp_min(0.0)
            rows, cols = torch.nonzero(length > 0, as_tuple=True)
            mid = 0.5 * (lo[rows, cols] + hi[rows, cols])
            density, _ = sample(origins[sl][rows] + mid[:, None] * w)
            tau = torch.zeros(length.shape, dtype=torch.float64, device=device)
            tau = tau.index_put((rows, cols), (density * length[rows, cols]).double())
            cumulative = torch.cat([tau.new_zeros(tau.shape[0], 1), torch.cumsum(tau, dim=1)], dim=1)
            tau_nodes.append(cumulative.to(dtype))
        # (n_w, n_v, n_u): depth along D, v along H, u along W for grid_sample.
        self.optical_depth_volume = torch.cat(tau_nodes).reshape(n_v, n_u, n_w).permute(2, 0, 1)

    def optical_depth(self, points: Tensor) -> Tensor:
        """τ from each point `(P, 3)` to the light, interpolated on the lattice -> `(P,)`."""
        # (u, v, w) of the points mapped to [-1, 1] per axis: one matrix-vector product per
        # axis (a (P, 3) x (3, 3) matmul is several times slower on CPU).
        scale = 2.0 / (self.hi - self.lo)
        coords = torch.stack(
            [torch.addmv(-1.0 - self.lo[a] * scale[a], points, self.frame[a] * scale[a]) for a in range(3)], dim=-1
        )
        values = torch.nn.functional.grid_sample(
            self.optical_depth_volume[None, None], coords.reshape(1, 1, 1, -1, 3), mode="bilinear",
            padding_mode="border", align_corners=True,
        )
        return values.reshape(-1)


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
        shadow_step: the step of exact shadow rays (for ``"auto"``'s cost estimate).
        volume_spacing: lattice spacing of light volumes (default: the grid's smallest
            cell size, or 1/64 of the box's smallest side if that is finer, but not below
            the shadow step).
    """

    def __init__(
        self,
        grid: DenseGrid,
        lights: Sequence[Light],
        phase: Optional[PhaseFunction],
        shadow_optical_depth: Callable[[Tensor, Tensor, Tensor], Tensor],
        shadow: str = "auto",
        camera_samples: int = 0,
        shadow_step: float = 0.01,
        volume_spacing: Optional[float] = None,
    ):
        self.grid = grid
        self.lights = list(lights)
        self.phase = Isotropic() if phase is None else phase
        self.shadow_optical_depth = shadow_optical_depth
        self.albedo = grid.albedo_sampler()
        extent = (grid.bounds[1] - grid.bounds[0]).detach()
        if volume_spacing is None:
            # As fine as the grid (or 1/64 of the box for coarse grids), but no finer than the
            # shadow step: below it the lattice costs more and the camera march dominates the error.
            cell = extent / torch.tensor(grid.density.shape[::-1], dtype=extent.dtype, device=extent.device)
            volume_spacing = max(shadow_step, min(float(cell.min()), float(extent.min()) / 64))
        # Lookups each way: exact shadows march a shadow ray per camera sample (about half the box
        # on average) through the full tracker; the lattice looks up its nodes inside the box once.
        mean_shadow_length = 0.5 * float(extent.mean())
        exact_cost = camera_samples * (mean_shadow_length / shadow_step + 1)
        volume_cost = float(extent.prod()) / volume_spacing**3
        self.volumes = []
        for light in self.lights:
            directional = isinstance(light, DirectionalLight)
            use_volume = directional and (shadow == "volume" or (shadow == "auto" and volume_cost < exact_cost))
            sample = grid.sampler(emission=False)
            self.volumes.append(LightSpaceVolume(grid, light, volume_spacing, sample) if use_volume else None)

    def __call__(self, points: Tensor, ray_directions: Tensor, ray_of_point: Tensor) -> Tensor:
        """ρ Σ_lights p E T_light at points `(P, 3)` on rays travelling along unit
        ``ray_directions`` `(R, 3)`, point i on ray ``ray_of_point[i]`` -> `(P, C)`.

        The radiance scattered towards the camera travels against the ray, so
        cos θ = -dot(propagation, ray direction) (1: forward scattering). For a
        directional light it is one per ray: the phase function is evaluated per ray
        and gathered.
        """
        total = None
        for light, volume in zip(self.lights, self.volumes):
            if isinstance(light, DirectionalLight):
                cos_theta = -(ray_directions @ light.direction.to(ray_directions))  # (R,)
                phase = self.phase(cos_theta).index_select(0, ray_of_point)
                irradiance = light.irradiance.to(points.dtype)[None]  # (1, C)
                distance = None
                towards_light = -light.direction.to(points).expand_as(points)
            else:
                illumination = light.illuminate(points)
                view = ray_directions.index_select(0, ray_of_point)
                phase = self.phase(-torch.linalg.vecdot(illumination.propagation, view))
                irradiance, distance = illumination.irradiance, illumination.distance
                towards_light = -illumination.propagation
            if volume is None:
                if distance is None:
                    distance = torch.full_like(phase, math.inf)
                tau = self.shadow_optical_depth(points, towards_light, distance)
            else:
                tau = volume.optical_depth(points)
            term = (phase * torch.exp(-tau))[:, None] * irradiance
            total = term if total is None else total + term
        return self.albedo(points) * total
