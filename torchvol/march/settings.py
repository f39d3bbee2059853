"""``MarchSettings``: how one march samples its rays, validated once.

``render``, ``transmittance`` and the shadow rays of single scattering take their keywords
(step, quadrature rule, chunk size, skipping, early termination, a majorant grid, the policy)
as one :class:`MarchSettings`, which the march (:mod:`torchvol.march.integrate`) reads.
"""
import dataclasses
from typing import Optional

from ..core.checks import check_positive_number
from ..core.policy import DEFAULT_POLICY, PlacementPolicy
from ..ops.rules import QuadratureRule, as_rule
from .tracking import MajorantGrid

__all__ = ["MarchSettings", "DEFAULT_MAX_SAMPLES", "DEFAULT_STOP_TRANSMITTANCE"]

#: Default cap on field lookups per chunk of rays (about a million): with 4 channels in float32,
#: each chunk's intermediates take about a hundred MB with autograd; larger chunks pay page
#: faults, smaller ones the dense volume gradient each chunk's backward zeroes
#: (benchmarks/results/placement_policy.md, "Chunks").
DEFAULT_MAX_SAMPLES = 1 << 20

#: Default early-termination threshold on the transmittance (0 disables it).
DEFAULT_STOP_TRANSMITTANCE = 1e-5


@dataclasses.dataclass(frozen=True)
class MarchSettings:
    """How a march samples its rays (see :func:`torchvol.render` for each).

    Attributes:
        step: interval length in world units, > 0.
        rule: the quadrature rule of each interval.
        max_samples: at most this many field lookups per chunk of rays.
        skip_empty: drop the intervals in coarse cells where the medium is exactly 0.
        stop_transmittance: stop a ray once a lower bound of its transmittance is below this (0: never).
        majorant: a :class:`~torchvol.MajorantGrid` or :class:`~torchvol.OccupancyGrid` of the
            medium, or None (built per march where skipping or a stop can act).
        policy: the tuning constants.
    """

    step: float
    rule: QuadratureRule
    max_samples: int = DEFAULT_MAX_SAMPLES
    skip_empty: bool = True
    stop_transmittance: float = 0.0
    majorant: Optional[MajorantGrid] = None
    policy: PlacementPolicy = DEFAULT_POLICY

    @classmethod
    def checked(cls, step_size, quadrature="midpoint", max_samples=DEFAULT_MAX_SAMPLES, skip_empty=True,
                stop_transmittance=0.0, majorant=None, policy=DEFAULT_POLICY) -> "MarchSettings":
        """The settings of these arguments, or TypeError / ValueError naming the bad one."""
        if not isinstance(policy, PlacementPolicy):
            raise TypeError(f"policy must be a torchvol.PlacementPolicy, got {type(policy).__name__}")
        step = check_positive_number("step_size", step_size)
        rule = as_rule(quadrature)  # ValueError for an unknown rule
        if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
            raise ValueError(f"max_samples must be an int >= 1, got {max_samples!r}")
        if isinstance(stop_transmittance, bool) or not isinstance(stop_transmittance, (int, float)) or not (
            0 <= stop_transmittance < 1
        ):
            raise ValueError(f"stop_transmittance must be a number in [0, 1), got {stop_transmittance!r}")
        if majorant is not None and not isinstance(majorant, MajorantGrid):
            raise TypeError(f"majorant must be a torchvol.MajorantGrid or None, got {type(majorant).__name__}")
        return cls(step, rule, max_samples, bool(skip_empty), float(stop_transmittance), majorant, policy)

    def replace(self, **changes) -> "MarchSettings":
        """A copy with ``changes`` (unchecked: for values derived from checked ones)."""
        return dataclasses.replace(self, **changes)
