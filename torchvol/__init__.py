"""torchvol: differentiable volume rendering of the radiative transfer equation in PyTorch.

Public contract (docs/design.md §2)::

    rays = tv.Rays(origins, directions)
    grid = tv.DenseGrid(density, bounds, emission=None, albedo=None)   # or any tv.Medium
    out = tv.render(grid, rays, step_size=0.01, lights=(), phase=None, background=None)
    out.radiance, out.transmittance
"""
from ._ext import has_extension
from .cameras import look_at, orbit_cameras
from .grid import DenseGrid, reuse_prepared_fields
from .medium import FieldBounds, Fields, Medium
from .lights import DirectionalLight, Light, PointLight
from .phase import HenyeyGreenstein, Isotropic, PhaseFunction, Rayleigh
from .rules import QUADRATURES, QuadratureRule
from .rays import Rays, rays_from_pinhole
from .march import DEFAULT_MAX_SAMPLES
from .placement import PlacementPolicy
from .render import (
    DEFAULT_STOP_TRANSMITTANCE, RenderOutput, ToleranceSteps, VolumeRenderer, render, tolerance_step, tolerance_steps,
)
from .tracking import MajorantGrid, OccupancyGrid
from .transmittance import ESTIMATORS, transmittance
from . import functional, ops, skipped  # noqa: F401  (tv.functional, tv.ops, tv.skipped)

__all__ = [
    "Rays",
    "rays_from_pinhole",
    "DenseGrid",
    "reuse_prepared_fields",
    "Medium",
    "Fields",
    "FieldBounds",
    "PlacementPolicy",
    "render",
    "tolerance_step",
    "tolerance_steps",
    "ToleranceSteps",
    "VolumeRenderer",
    "RenderOutput",
    "transmittance",
    "DirectionalLight",
    "PointLight",
    "Light",
    "Isotropic",
    "HenyeyGreenstein",
    "Rayleigh",
    "PhaseFunction",
    "ESTIMATORS",
    "QUADRATURES",
    "QuadratureRule",
    "DEFAULT_MAX_SAMPLES",
    "DEFAULT_STOP_TRANSMITTANCE",
    "MajorantGrid",
    "OccupancyGrid",
    "has_extension",
    "look_at",
    "orbit_cameras",
]
__version__ = "0.1.0"
