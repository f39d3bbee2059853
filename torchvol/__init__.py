"""torchvol: differentiable volume rendering of the radiative transfer equation in PyTorch.

Public contract (docs/design.md §2)::

    rays = tv.Rays(origins, directions)
    grid = tv.DenseGrid(density, bounds, emission=None, albedo=None)   # or any tv.Medium
    out = tv.render(grid, rays, step_size=0.01, lights=(), phase=None, background=None)
    out.radiance, out.transmittance

The package in layers, each importing only those below it:

- :mod:`torchvol.ops`: the C++ ops (``torchvol._C``) with their torch twins, the quadrature
  rules and the counter-based random numbers they share.
- :mod:`torchvol.core`: rays, cameras, lights, phase functions, the medium protocol and the
  dense grid.
- :mod:`torchvol.march`: the renderer: placement, the march, skipping and its gradients,
  tracking structures, in-scattering, tolerance, transmittance estimators, ``render``.
- :mod:`torchvol.fit`: the ``torchvol`` command and fitting application: datasets, the fit,
  its plan, outputs, exports, processes, the demo.
"""
from .ops._ext import has_extension
from .core.cameras import look_at, orbit_cameras
from .core.grid import DenseGrid, reuse_prepared_fields
from .core.medium import FieldBounds, Fields, Medium
from .core.lights import DirectionalLight, Light, PointLight
from .core.phase import HenyeyGreenstein, Isotropic, PhaseFunction, Rayleigh
from .ops.rules import QUADRATURES, QuadratureRule
from .core.rays import Rays, rays_from_pinhole
from .march.integrate import DEFAULT_MAX_SAMPLES
from .core.policy import PlacementPolicy
from .march.render import (
    DEFAULT_STOP_TRANSMITTANCE, RenderOutput, ToleranceSteps, VolumeRenderer, render, tolerance_step, tolerance_steps,
)
from .march.tracking import MajorantGrid, OccupancyGrid
from .march.transmittance import ESTIMATORS, transmittance
from . import ops  # noqa: F401  (tv.ops)
from .core.version import __version__
from .march import functional, skipped  # noqa: F401  (tv.functional, tv.skipped)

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
