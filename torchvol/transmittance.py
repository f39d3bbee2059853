"""``transmittance``: T = exp(-∫ σ_t) along rays through the whole volume (seed eq. 二.4)."""
from typing import Optional

import torch
from torch import Tensor

from .grid import DenseGrid
from .rays import Rays
from .tracking import MajorantGrid
from .render import DEFAULT_MAX_SAMPLES, check_grid_and_rays, check_march_settings, integrate_rays

__all__ = ["transmittance", "ESTIMATORS"]

ESTIMATORS = ("quadrature",)


def transmittance(
    grid: DenseGrid,
    rays: Rays,
    estimator: str = "quadrature",
    step_size: float = 0.01,
    *,
    quadrature: str = "midpoint",
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = 0.0,
    majorant: Optional[MajorantGrid] = None,
) -> Tensor:
    """One transmittance estimate per ray, through the grid's box.

    Args:
        grid: the medium.
        rays: rays of batch shape `(...)`.
        estimator: ``"quadrature"``: deterministic, the same numbers as
            ``render(...).transmittance`` with the same step and rule.
        step_size: interval length for quadrature, > 0.
        quadrature: rule, see :func:`torchvol.render`.
        max_samples: field lookups per chunk, see :func:`torchvol.render`.
        skip_empty, stop_transmittance, majorant: see :func:`torchvol.render`; early
            termination is off by default here (T itself is the answer).

    Returns:
        `(...)` transmittance in [0, 1], differentiable with respect to density.

    Example:
        >>> grid = DenseGrid(torch.full((2, 2, 2), 0.5), [[0.0, 0, 0], [1, 1, 1]])
        >>> transmittance(grid, Rays(torch.tensor([[-1.0, 0.5, 0.5]]), torch.tensor([[1.0, 0, 0]])))
        tensor([0.6065])
    """
    check_grid_and_rays(grid, rays)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    step = check_march_settings(step_size, quadrature, max_samples, stop_transmittance, majorant)
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    _, optical_depth, _ = integrate_rays(
        grid, origins, directions, step, quadrature, False, max_samples, skip_empty, stop_transmittance, majorant
    )
    return torch.exp(-optical_depth).reshape(rays.shape)
