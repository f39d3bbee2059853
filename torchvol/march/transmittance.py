"""``transmittance``: T = exp(-∫ σ_t) along rays through the whole volume (docs/physics.md (1)–(2)).

Estimators:

``"quadrature"``
    Deterministic: the same numbers as ``render(...).transmittance``.
``"ratio_tracking"`` (Cramer 1978; Novák et al. 2014)
    Tentative collisions x_i of a Poisson process with the majorant μ̄ as rate;
    T̂ = Π_i (1 - σ(x_i)/μ̄(x_i)). Unbiased, differentiable in σ; for a
    homogeneous medium Var = T² (exp(∫ σ²/μ̄) - 1).
``"delta_tracking"`` (Woodcock et al. 1965)
    The same collisions, each real with probability σ/μ̄; T̂ = 1 if none is real,
    else 0. Unbiased, Var = T (1 - T); not differentiable (it is 0 or 1). The
    tracker does not look densities up, so the walk does not stop at the first
    real collision: delta tracking costs what ratio tracking costs here, and is
    offered as the classic binary estimator, not as the cheap one.
``"residual_ratio_tracking"`` (Novák et al. 2014)
    A control density σ_c per coarse cell (mid-range of its bounds) is
    integrated exactly; ratio tracking handles the residual with the residual
    majorant μ̄_r = (max - min) / 2: T̂ = exp(-∫σ_c) Π_i (1 - (σ(x_i) - σ_c)/μ̄_r).
    Zero variance where the medium is homogeneous.

The collisions come from the C++ tracker (``torchvol.ops.sample_collisions``)
walking the coarse grid of a :class:`~torchvol.MajorantGrid`; densities are
looked up in torch at those points. A density above its majorant (a majorant
grid left stale while the density changed) is detected and raises, rather than
silently biasing the estimate: a given majorant grid is checked against the
grid's bounds, and every collision against its cell's majorant.
"""
from typing import Optional

import torch
from torch import Tensor

from ..core.medium import Medium, field_sampler, has_bounds_grid, view_dependent
from ..ops import ray_box_intersect, sample_collisions
from ..ops.random import ray_key, seed_from, uniform53
from ..core.rays import Rays
from ..core.policy import DEFAULT_POLICY, PlacementPolicy
from .checks import check_medium_and_rays
from .integrate import integrate_rays
from .settings import DEFAULT_MAX_SAMPLES, MarchSettings
from .tolerance import check_tolerance, rule_order, step_for_tolerance
from .tracking import MajorantGrid

__all__ = ["transmittance", "ESTIMATORS"]

ESTIMATORS = ("quadrature", "ratio_tracking", "delta_tracking", "residual_ratio_tracking")

# Relative slack when checking densities against majorants (rounding in the lookups).
_MAJORANT_SLACK = 1e-5
# Seed offset of delta tracking's accept/reject stream.
_ACCEPT_STREAM = 0x9E3779B9


def _tracking_estimate(grid: Medium, origins: Tensor, directions: Tensor, estimator: str,
                       majorant: MajorantGrid, seed: int):
    """One tracking estimate per flat ray `(R,)`, and the number of density lookups per ray `(R,)`."""
    t_near, t_far = ray_box_intersect(origins, directions, grid.bounds)
    if estimator == "residual_ratio_tracking":
        control = 0.5 * (majorant.majorant + majorant.minorant)
        rate = 0.5 * (majorant.majorant - majorant.minorant)
    else:
        control = torch.zeros_like(majorant.majorant)
        rate = majorant.majorant
    collisions = sample_collisions(origins, directions, t_near, t_far, rate, control, majorant.lo, majorant.cell, seed)
    n_rays = origins.shape[0]
    points = origins[collisions.ray_index] + collisions.t[:, None] * directions[collisions.ray_index]
    along = directions.index_select(0, collisions.ray_index) if view_dependent(grid) else None
    density, _ = field_sampler(grid, emission=False)(points, along)
    residual = density - collisions.control
    if bool((residual.abs() > collisions.rate * (1 + _MAJORANT_SLACK) + _MAJORANT_SLACK).any()):
        bad = int((residual.abs() > collisions.rate * (1 + _MAJORANT_SLACK) + _MAJORANT_SLACK).sum())
        raise ValueError(
            f"density exceeds its majorant at {bad} of {residual.numel()} collisions: the MajorantGrid is stale; "
            "call majorant.update(grid) after changing the density"
        )
    if estimator == "delta_tracking":
        # Each tentative collision is real with probability σ/μ̄, from the ray's own
        # counter-based stream (a second stream: the tracker used the first).
        ordinal = torch.arange(density.shape[0], device=density.device) - collisions.offsets[collisions.ray_index]
        u = uniform53(ray_key(seed ^ _ACCEPT_STREAM, collisions.ray_index), ordinal).to(density.dtype)
        real = (u * collisions.rate < density.detach()).to(torch.int64)
        any_real = torch.zeros(n_rays, dtype=torch.int64, device=origins.device).index_add(0, collisions.ray_index, real)
        estimate = (any_real == 0).to(origins.dtype)
    else:
        weights = 1.0 - residual / collisions.rate
        estimate = torch.ones(n_rays, dtype=weights.dtype, device=weights.device)
        estimate = estimate.scatter_reduce(0, collisions.ray_index, weights, reduce="prod", include_self=True)
        estimate = estimate * torch.exp(-collisions.control_optical_depth)
    lookups = collisions.offsets[1:] - collisions.offsets[:-1]
    return estimate, lookups


def transmittance(
    grid: Medium,
    rays: Rays,
    estimator: str = "quadrature",
    step_size: float = 0.01,
    *,
    quadrature: str = "midpoint",
    max_samples: int = DEFAULT_MAX_SAMPLES,
    skip_empty: bool = True,
    stop_transmittance: float = 0.0,
    majorant: Optional[MajorantGrid] = None,
    generator: Optional[torch.Generator] = None,
    seed: Optional[int] = None,
    return_lookups: bool = False,
    check_majorant: bool = True,
    policy: PlacementPolicy = DEFAULT_POLICY,
    tolerance: Optional[float] = None,
):
    """One transmittance estimate per ray, through the grid's box.

    Args:
        grid: the medium.
        rays: rays of batch shape `(...)`.
        estimator: one of ``ESTIMATORS`` (see :mod:`torchvol.march.transmittance`):
            ``"quadrature"`` (deterministic, default), ``"ratio_tracking"``,
            ``"delta_tracking"``, ``"residual_ratio_tracking"`` (random, one sample per ray).
        step_size: interval length for quadrature, > 0.
        quadrature, max_samples, skip_empty, stop_transmittance: quadrature settings,
            see :func:`torchvol.render`; early termination is off by default here.
        majorant: the :class:`MajorantGrid` whose coarse cells the trackers walk (and
            whose occupancy quadrature skips); built from ``grid`` when None.
        generator: draws the seed of the tracking estimators (torch's global
            generator when None); seed: the seed itself, for reproducible runs.
        return_lookups: also return the number of density lookups per ray `(...)`
            (tracking estimators only).
        check_majorant: verify that a given ``majorant`` still bounds the density
            (costs about what building one costs). With False only the collision points are checked,
            so density that grew in a cell the majorant calls empty (no
            collisions there) goes unnoticed.
        policy: the march's tuning constants (see :func:`~torchvol.render`).
        tolerance: ``"quadrature"`` only: the relative RMS error of T the caller accepts, instead
            of ``step_size`` (:mod:`torchvol.march.tolerance`).

    Returns:
        `(...)` estimates (in [0, 1] except for residual ratio tracking, whose
        weights may exceed 1), differentiable with respect to density for
        quadrature and (residual) ratio tracking; with ``return_lookups``, a
        pair ``(estimate, lookups)``.

    Example:
        >>> from torchvol import DenseGrid
        >>> grid = DenseGrid(torch.full((2, 2, 2), 0.5), [[0.0, 0, 0], [1, 1, 1]])
        >>> transmittance(grid, Rays(torch.tensor([[-1.0, 0.5, 0.5]]), torch.tensor([[1.0, 0, 0]])))
        tensor([0.6065])
        >>> transmittance(grid, Rays(torch.tensor([[-1.0, 0.5, 0.5]]), torch.tensor([[1.0, 0, 0]])),
        ...               "residual_ratio_tracking", seed=0)
        tensor([0.6065])
    """
    check_medium_and_rays(grid, rays)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    settings = MarchSettings.checked(step_size, quadrature, max_samples, skip_empty, stop_transmittance, majorant,
                                     policy)
    step = settings.step
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    if tolerance is not None and estimator != "quadrature":
        raise ValueError(f"tolerance is for the quadrature estimator, got estimator={estimator!r}")
    if estimator == "quadrature":
        if return_lookups:
            raise ValueError("return_lookups is for the tracking estimators")
        def march(o: Tensor, d: Tensor, h: float) -> Tensor:
            _, optical_depth, _ = integrate_rays(grid, o, d, settings.replace(step=h), emission=False,
                                                 optical_depth_only=True)
            return torch.exp(-optical_depth)

        if tolerance is not None:
            step = step_for_tolerance(grid, origins, directions, check_tolerance(tolerance),
                                      rule_order(settings.rule, emission=False),
                                      lambda index, h: march(origins[index], directions[index], h),
                                      lambda index: origins.new_ones(len(index)), policy)  # (misses: T = 1)
        return march(origins, directions, step).reshape(rays.shape)
    if majorant is None and not has_bounds_grid(grid):
        raise TypeError(f"tracking estimators need bounds of the density: a medium with bounds_grid (a DenseGrid), "
                        f"or a MajorantGrid passed as majorant; {type(grid).__name__} has neither")
    if getattr(majorant, "estimated", False):
        raise ValueError("tracking estimators need bounds of the density; an OccupancyGrid estimated by lookups "
                         "is not one")
    if majorant is None:
        majorant = MajorantGrid(grid)
    elif check_majorant:
        stale = majorant.violations(grid)
        if stale:
            raise ValueError(
                f"density exceeds its majorant in {stale} coarse cells: the MajorantGrid is stale; "
                "call majorant.update(grid) after changing the density"
            )
    estimate, lookups = _tracking_estimate(grid, origins, directions, estimator, majorant, seed_from(generator, seed))
    estimate = estimate.reshape(rays.shape)
    return (estimate, lookups.reshape(rays.shape)) if return_lookups else estimate
