"""Quadrature rules: where in each interval the fields are looked up, and how the lookups
are weighted into the interval's constant σ̄, L̄ (docs/physics.md (8)).

A rule is data — node fractions in [0, 1] of the interval and weights summing to 1 — that
the C++ op ``interval_nodes`` and its torch twin take as it is, and that the compositing,
the skipped-interval gradients and the cost estimates read; nothing else knows a rule by
name. Adding a rule is one entry of ``RULES``.

``order`` is the convergence order of the optical depth (so of the transmittance and of
what the background contributes) in the step: the error of the rule's mean of a smooth σ
over an interval of length δ is O(δ^(order + 1)). The emitted radiance is composited exactly
for fields *constant* in each interval (docs/physics.md (9)–(10)), which is second order
whatever the rule (it ignores how T and L_e co-vary inside an interval), so its order is
``min(order, 2)``.
"""
import dataclasses
import math
from typing import Dict, Tuple, Union

from torch import Tensor

__all__ = ["QuadratureRule", "RULES", "QUADRATURES", "as_rule"]


@dataclasses.dataclass(frozen=True)
class QuadratureRule:
    """Nodes and weights of a rule within one interval.

    Attributes:
        name: what ``render(..., quadrature=name)`` calls it.
        nodes: K fractions of the interval in [0, 1], increasing (0: its start, 1: its end).
        weights: K weights >= 0 summing to 1: σ̄ = Σ_j w_j σ(start + nodes[j] δ).
        order: the convergence order of the optical depth (see the module).

    Example:
        >>> rule = RULES["simpson"]
        >>> rule.nodes, rule.order
        ((0.0, 0.5, 1.0), 4)
    """

    name: str
    nodes: Tuple[float, ...]
    weights: Tuple[float, ...]
    order: int

    def __post_init__(self):
        if len(self.nodes) < 1 or len(self.nodes) != len(self.weights):
            raise ValueError(f"rule {self.name!r}: nodes and weights must be as many, >= 1; "
                             f"got {len(self.nodes)} and {len(self.weights)}")
        if any(not 0.0 <= f <= 1.0 for f in self.nodes) or list(self.nodes) != sorted(self.nodes):
            raise ValueError(f"rule {self.name!r}: nodes must be increasing fractions in [0, 1], got {self.nodes}")
        if any(w < 0 for w in self.weights) or not math.isclose(sum(self.weights), 1.0, rel_tol=0, abs_tol=1e-12):
            raise ValueError(f"rule {self.name!r}: weights must be >= 0 and sum to 1, got {self.weights}")

    @property
    def size(self) -> int:
        """K, the lookups per interval."""
        return len(self.nodes)

    @property
    def uniform(self) -> bool:
        """Whether every node weighs the same (σ̄ is then the nodes' mean)."""
        return all(w == self.weights[0] for w in self.weights)

    def means(self, values: Tensor) -> Tensor:
        """Per-interval constants from node values: `(M, K, ...)` -> `(M, ...)`."""
        if self.size == 1:
            return values[:, 0]
        if self.uniform:
            return values.mean(dim=1)
        weights = values.new_tensor(self.weights).reshape(1, -1, *([1] * (values.dim() - 2)))
        return (values * weights).sum(dim=1)


#: The rules, by name. ``"left"`` is the classic first-order ray-marching rule, kept as a baseline.
RULES: Dict[str, QuadratureRule] = {
    rule.name: rule
    for rule in (
        QuadratureRule("midpoint", (0.5,), (1.0,), 2),
        QuadratureRule("trapezoid", (0.0, 1.0), (0.5, 0.5), 2),
        QuadratureRule("left", (0.0,), (1.0,), 1),
        QuadratureRule("simpson", (0.0, 0.5, 1.0), (1 / 6, 4 / 6, 1 / 6), 4),
    )
}

#: The names ``render(..., quadrature=...)`` accepts.
QUADRATURES = tuple(RULES)


def as_rule(quadrature: Union[str, QuadratureRule]) -> QuadratureRule:
    """The rule a ``quadrature`` argument names (or is); ValueError for an unknown name."""
    if isinstance(quadrature, QuadratureRule):
        return quadrature
    rule = RULES.get(quadrature) if isinstance(quadrature, str) else None
    if rule is None:
        raise ValueError(f"quadrature must be one of {QUADRATURES} or a QuadratureRule, got {quadrature!r}")
    return rule
