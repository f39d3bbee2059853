"""Single scattering: the in-scattered source from the lights (docs/physics.md (4)–(5)).

    L_s(x, ω) = L_e(x) + σ_s(x) Σ_lights p(cos θ) E_light(x) T_light(x)

with σ_s = ρ σ_t, cos θ = dot(light propagation, -ω), and T_light the
transmittance from x to the light along a shadow ray. The renderer adds
``σ_t · ρ Σ p E T_light`` to the source at every quadrature node.

Shadow transmittance, per light:

``"exact"``
    One shadow ray per camera sample, marched with the renderer's tracking
    (empty-space skipping, early termination at ``stop_transmittance``).
``"volume"``
    A *light transmittance volume* in light space (:class:`LightSpaceVolume`),
    computed once per render and shared by every camera sample: a lattice of
    shadow rays ``light_volume_spacing`` apart — parallel for a directional
    light, from the light through a perspective grid for a point light outside
    the box — is marched through the box (one ray gives the optical depth at
    every depth along it), giving τ on a regular (across, across, depth) grid;
    camera samples interpolate it trilinearly and exponentiate. It costs lattice
    rays x depth samples lookups instead of one shadow ray per camera sample;
    its error is that of interpolating τ (second order in the spacing where τ
    is smooth, larger at shadow edges) and is measured against ``"exact"`` in
    tests and benchmarks. Point lights inside or next to the box (see
    :meth:`LightSpaceVolume.supports`) use ``"exact"``.
``"auto"`` (default)
    ``"volume"`` for a light when its lattice has fewer nodes than exact shadow
    rays would take lookups, else ``"exact"``.

``shadow`` may also be a sequence of these modes, one per light. Within
:func:`torchvol.reuse_prepared_fields`, renders that need no gradient reuse a light volume
of the same grid (unmodified), light geometry and spacing instead of marching it anew (the
pilot marches of ``render(..., tolerance=)`` share theirs so).
"""
import math
import weakref
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from ..core.grid import prepared_cache
from ..core.medium import Medium, albedo_sampler, field_sampler, view_dependent, voxel_cell, voxel_fields
from ..ops import ray_box_intersect, trilinear
from ..ops.light_space import light_coordinates
from ..core.lights import DirectionalLight, Light, PointLight
from ..core.phase import Isotropic, PhaseFunction

__all__ = ["SHADOW_MODES", "InScattering", "LightSpaceVolume", "check_shadow", "default_volume_spacing"]

SHADOW_MODES = ("auto", "exact", "volume")


def check_shadow(shadow, n_lights: int):
    """``shadow`` as given (a mode) or as a tuple of modes, one per light; ValueError / TypeError
    naming ``shadow`` otherwise."""
    if isinstance(shadow, str):
        if shadow not in SHADOW_MODES:
            raise ValueError(f"shadow must be one of {SHADOW_MODES} or a sequence of them, one per light, got "
                             f"{shadow!r}")
        return shadow
    if not isinstance(shadow, Sequence):
        raise TypeError(f"shadow must be one of {SHADOW_MODES} or a sequence of them, got {type(shadow).__name__}")
    modes = tuple(shadow)
    if len(modes) != n_lights or any(m not in SHADOW_MODES for m in modes):
        raise ValueError(f"shadow as a sequence must hold one of {SHADOW_MODES} per light ({n_lights}), got "
                         f"{modes!r}")
    return modes


def default_volume_spacing(grid: Medium, shadow_step: float) -> float:
    """Light-volume spacing unless given: as fine as the grid (or 1/64 of the box's smallest side
    for coarse grids and media of no grid), but no finer than the shadow step: below it the
    lattice costs more and the camera march dominates the error."""
    box = (grid.bounds[1] - grid.bounds[0]).detach().min() / 64
    cell = voxel_cell(grid)
    return max(shadow_step, float(box if cell is None else torch.minimum(cell.min(), box)))  # (one host read)


def _orthonormal_frame(axis: Tensor) -> Tensor:
    """`(3, 3)` rows u, v, axis: a right-handed orthonormal frame around a unit ``axis``."""
    helper = torch.zeros_like(axis)
    helper[int(torch.argmin(axis.abs()))] = 1.0
    u = torch.nn.functional.normalize(torch.linalg.cross(axis, helper), dim=0)
    return torch.stack([u, torch.linalg.cross(axis, u), axis])


#: A point light's lattice covers the box from outside within a cone of this half-angle
#: (degrees) around the direction to the box centre; closer or inside lights use exact shadows.
MAX_CONE_HALF_ANGLE = 75.0


class LightSpaceVolume:
    """Optical depth to a light on a lattice of shadow rays over the box, built once per render.

    Lattice ray (i, j) runs from the light's side through the box; τ at depth node
    k is the optical depth from where the ray entered the box to depth t_k (0
    before the box), integrated per depth interval (clipped to the box) with the
    midpoint rule; a point interpolates τ trilinearly in the lattice coordinates.

    * :class:`DirectionalLight`: parallel rays; coordinates (u, v) across the beam
      and w along it, nodes ``spacing`` apart on every axis.
    * :class:`PointLight` outside the box: rays from the light through a regular grid
      (X, Y) = (u / w, v / w) on the plane one unit in front of it (the light's
      frame, w towards the box centre: a perspective lattice), and depth = distance
      r to the light. The angular step makes neighbouring rays ``spacing`` apart
      at the far side of the box (closer nearer the light); depth nodes are
      ``spacing`` apart. The box must lie within ``MAX_CONE_HALF_ANGLE`` of the
      axis (see :meth:`supports`).

    Args:
        grid: the medium.
        light: a :class:`DirectionalLight` or a :class:`PointLight` it ``supports``.
        spacing: lattice spacing across the beam and along it, world units.
        sample: the medium's density lookup ``(points (P, 3), directions (P, 3)) -> (density (P,), _)``;
            None defers the march to :meth:`build` (``nodes`` is known before).
        max_samples: lookups per chunk of lattice rays.
    """

    def __init__(self, grid: Medium, light: Light, spacing: float, sample=None, max_samples: int = 1 << 22):
        if not self.supports(grid, light):
            raise ValueError(
                f"LightSpaceVolume: a point light must lie outside the box, which must fit a cone of half-angle "
                f"{MAX_CONE_HALF_ANGLE} degrees from it; got the light at {light.position.tolist()}"
            )
        self.bounds = bounds = grid.bounds.detach()
        dtype = bounds.dtype
        corners = _corners(bounds)
        self.directional = isinstance(light, DirectionalLight)
        if self.directional:
            self.frame = _orthonormal_frame(light.direction.to(dtype))
            self.origin = None
            coordinates = corners @ self.frame.T  # (u, v, w)
        else:
            self.origin = light.position.to(dtype)
            self.frame = _orthonormal_frame(torch.nn.functional.normalize(bounds.mean(dim=0) - self.origin, dim=0))
            coordinates = self.light_coordinates(corners)  # (X, Y, r); r's range fixed below
        self.lo, self.hi = coordinates.amin(dim=0), coordinates.amax(dim=0)
        if self.directional:
            steps = [spacing] * 3
        else:
            nearest = torch.minimum(torch.maximum(self.origin, bounds[0]), bounds[1])
            self.lo[2] = torch.linalg.vector_norm(nearest - self.origin)  # the box's nearest point
            angular = spacing / float(self.hi[2])  # rays `spacing` apart at the farthest corner
            steps = [angular, angular, spacing]
        extent = (self.hi - self.lo).tolist()
        self.shape = tuple(max(2, int(math.ceil(e / h)) + 1) for e, h in zip(extent, steps))  # nodes per axis
        self.spacing = spacing
        # Node (i, j, k) sits at lo + index * (hi - lo) / (n - 1): the lattice's index map.
        nodes = torch.tensor(self.shape, dtype=dtype, device=bounds.device)
        self.index_scale = (nodes - 1) / (self.hi - self.lo)
        self.optical_depth_volume = None
        if sample is not None:
            self.build(sample, max_samples)

    @staticmethod
    def supports(grid, light: Light) -> bool:
        """Whether a lattice can cover the box for this light (directional: always)."""
        if isinstance(light, DirectionalLight):
            return True
        if not isinstance(light, PointLight):
            return False
        bounds = grid.bounds.detach()
        position = light.position.to(bounds.dtype)
        offsets = _corners(bounds) - position
        axis = torch.nn.functional.normalize(bounds.mean(dim=0) - position, dim=0)
        cosines = (offsets @ axis) / torch.linalg.vector_norm(offsets, dim=-1).clamp_min(1e-30)
        return bool(cosines.min() > math.cos(math.radians(MAX_CONE_HALF_ANGLE)))

    @property
    def nodes(self) -> int:
        """Lattice nodes: an upper bound of the density lookups of :meth:`build`."""
        return math.prod(self.shape)

    def light_coordinates(self, points: Tensor) -> Tensor:
        """Lattice coordinates `(P, 3)` of points `(P, 3)`: (u, v, w) or (X, Y, r)
        (:func:`torchvol.ops.light_space.light_coordinates`)."""
        return light_coordinates(points, self.frame, None if self.directional else self.origin)

    def build(self, sample, max_samples: int = 1 << 22) -> "LightSpaceVolume":
        """March the lattice rays with ``sample`` (see the class); returns self."""
        bounds, dtype, device = self.bounds, self.bounds.dtype, self.bounds.device
        axes = [torch.linspace(float(self.lo[a]), float(self.hi[a]), n, dtype=dtype, device=device)
                for a, n in enumerate(self.shape)]
        n_u, n_v, n_w = self.shape
        vv, uu = torch.meshgrid(axes[1], axes[0], indexing="ij")
        u, v, w = self.frame
        if self.directional:
            depth = axes[2] - self.lo[2]  # node depths from the start plane w = lo, (n_w,)
            origins = (uu[..., None] * u + vv[..., None] * v + self.lo[2] * w).reshape(-1, 3)  # (n_v * n_u, 3)
            directions = w.expand_as(origins)
        else:
            depth = axes[2]  # distances from the light
            directions = torch.nn.functional.normalize(uu[..., None] * u + vv[..., None] * v + w, dim=-1).reshape(-1, 3)
            origins = self.origin.expand_as(directions)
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
            along = directions[sl].index_select(0, rows)
            density, _ = sample(origins[sl].index_select(0, rows) + mid[:, None] * along, along)
            tau = torch.zeros(length.shape, dtype=torch.float64, device=device)
            tau = tau.index_put((rows, cols), (density * length[rows, cols]).double())
            cumulative = torch.cat([tau.new_zeros(tau.shape[0], 1), torch.cumsum(tau, dim=1)], dim=1)
            tau_nodes.append(cumulative.to(dtype))
        # (n_w, n_v, n_u): depth along D, v along H, u along W (contiguous, for trilinear).
        self.optical_depth_volume = torch.cat(tau_nodes).reshape(n_v, n_u, n_w).permute(2, 0, 1).contiguous()
        return self

    def optical_depth(self, points: Tensor) -> Tensor:
        """τ from each point `(P, 3)` in the box to the light, interpolated on the lattice -> `(P,)`."""
        if self.optical_depth_volume is None:
            raise RuntimeError("LightSpaceVolume.optical_depth before build(sample)")
        values = trilinear(self.optical_depth_volume[..., None], self.light_coordinates(points), self.lo,
                           self.index_scale)
        return values.reshape(-1)


def _corners(bounds: Tensor) -> Tensor:
    """The 8 corners `(8, 3)` of a box `(2, 3)`."""
    return torch.stack(
        [torch.stack([bounds[i, 0], bounds[j, 1], bounds[k, 2]]) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    )


def _built(grid: Medium, light: Light, volume: "LightSpaceVolume", sample) -> "LightSpaceVolume":
    """``volume`` built; within :func:`torchvol.reuse_prepared_fields`, where no gradient flows, the
    one built before for the same voxel density (the same tensor, unmodified), box, light geometry
    and spacing instead."""
    voxels = voxel_fields(grid)
    density = None if voxels is None else voxels[0]
    cache = prepared_cache(density) if density is not None else None
    if cache is None:
        return volume.build(sample)
    spacing = volume.spacing
    where = light.direction if isinstance(light, DirectionalLight) else light.position
    key = ("light volume", id(density), density._version, tuple(grid.bounds.detach().reshape(-1).tolist()),
           type(light).__name__, tuple(where.detach().reshape(-1).tolist()), float(spacing), density.dtype)
    hit = cache.get(key)
    if hit is not None and hit[0]() is density:
        return hit[1]
    cache[key] = (weakref.ref(density), volume.build(sample))
    return volume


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
        shadow: one of ``SHADOW_MODES``, or one per light (:func:`check_shadow`).
        camera_samples: how many camera samples the render will look up (for ``"auto"``).
        shadow_step: the step of exact shadow rays (for ``"auto"``'s cost estimate).
        volume_spacing: lattice spacing of light volumes (default: the grid's smallest
            cell size, or 1/64 of the box's smallest side if that is finer, but not below
            the shadow step).
    """

    def __init__(
        self,
        grid: Medium,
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
        self.albedo = albedo_sampler(grid)
        self.view_dependent = view_dependent(grid)
        if volume_spacing is None:
            volume_spacing = default_volume_spacing(grid, shadow_step)
        planned = self._plan(grid, self.lights, shadow, camera_samples, shadow_step, volume_spacing)
        self.modes = tuple("exact" if volume is None else "volume" for volume in planned)
        sample = None
        self.volumes = []
        for light, volume in zip(self.lights, planned):
            if volume is not None:
                sample = sample or field_sampler(grid, emission=False)
                volume = _built(grid, light, volume, sample)
            self.volumes.append(volume)

    @staticmethod
    def resolve_modes(grid: Medium, lights: Sequence[Light], shadow, camera_samples: int, shadow_step: float,
                      volume_spacing: float) -> tuple:
        """``"volume"`` or ``"exact"`` per light: what ``shadow`` (a mode, or one per light) takes
        for a render of ``camera_samples`` lookups with these steps (see the module)."""
        planned = InScattering._plan(grid, lights, shadow, camera_samples, shadow_step, volume_spacing)
        return tuple("exact" if volume is None else "volume" for volume in planned)

    @staticmethod
    def _plan(grid, lights, shadow, camera_samples, shadow_step, volume_spacing) -> list:
        """Per light, its (unbuilt) :class:`LightSpaceVolume` where it takes one, else None (exact)."""
        modes = (shadow,) * len(lights) if isinstance(shadow, str) else tuple(shadow)
        extent = (grid.bounds[1] - grid.bounds[0]).detach()
        # Lookups each way: exact shadows march a shadow ray per camera sample (about half the box
        # on average) through the full tracker; a lattice looks up at most its nodes, once.
        mean_shadow_length = 0.5 * float(extent.mean())
        exact_cost = camera_samples * (mean_shadow_length / shadow_step + 1)
        planned = []
        for light, mode in zip(lights, modes):
            volume = None
            if mode != "exact" and LightSpaceVolume.supports(grid, light):
                volume = LightSpaceVolume(grid, light, volume_spacing)
                if mode != "volume" and volume.nodes >= exact_cost:
                    volume = None
            planned.append(volume)
        return planned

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
                distance, propagation = None, light.direction.to(points)  # (3,): one for every point
            else:
                illumination = light.illuminate(points)
                view = ray_directions.index_select(0, ray_of_point)
                phase = self.phase(-torch.linalg.vecdot(illumination.propagation, view))
                irradiance, distance = illumination.irradiance, illumination.distance
                propagation = illumination.propagation
            if volume is None:
                if distance is None:
                    distance = torch.full_like(phase, math.inf)
                # (Negated before it is expanded: a direction per point only where there is one.)
                tau = self.shadow_optical_depth(points, (-propagation).expand_as(points), distance)
            else:
                tau = volume.optical_depth(points)
            term = (phase * torch.exp(-tau))[:, None] * irradiance
            total = term if total is None else total + term
        view = ray_directions.index_select(0, ray_of_point) if self.view_dependent else None
        return self.albedo(points, view) * total
