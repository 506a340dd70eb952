"""Sets: H-polytopes and invariant sets (terminal sets of Chapter 3, RPI sets for robust MPC)."""

from .invariant import (
    EmptyTerminalSet,
    is_positively_invariant,
    is_robust_positively_invariant,
    maximal_positive_invariant,
    maximal_robust_positive_invariant,
    mrpi_outer_approximation,
)
from .polytope import Polytope

__all__ = ["Polytope", "EmptyTerminalSet", "maximal_positive_invariant", "maximal_robust_positive_invariant",
           "is_positively_invariant", "is_robust_positively_invariant",
           "mrpi_outer_approximation"]
