"""Joint chance constraints through individual ones: Boole's inequality and risk allocation (Section 2.1).

P{g_i <= 0 for all i} >= 1 - p  is implied by  P{g_i <= 0} >= 1 - p_i  with  sum_i p_i = p.
"""

from __future__ import annotations

import numpy as np
from scipy import optimize, special

from .._checks import InputError, as_int, as_vector, check_probability


def uniform_allocation(p: float, r: int) -> np.ndarray:
    """p_i = p / r for r individual constraints."""
    p = check_probability("p", p)
    return np.full(as_int("r", r, minimum=1), p / r)


def required_risk(margins, stds, rule: str = "gaussian") -> np.ndarray:
    """Smallest individual risk p_i that the margin m_i = h_i - g_i' x_bar admits, per constraint.

    ``gaussian``: p_i = 1 - N(m_i / s_i); ``cantelli``: p_i = s_i^2 / (s_i^2 + m_i^2) for m_i >= 0.
    """
    m = as_vector("margins", margins)
    s = as_vector("stds", stds, m.size)
    if np.any(s <= 0):
        raise InputError("stds", "must be > 0")
    if rule == "gaussian":
        return special.ndtr(-m / s)
    if rule == "cantelli":
        return np.where(m >= 0, s * s / (s * s + np.maximum(m, 0) ** 2), 1.0)
    raise InputError("rule", f"unknown rule {rule!r}; one of gaussian, cantelli")


def optimal_allocation(margins, stds, p: float, rule: str = "gaussian") -> np.ndarray | None:
    """A risk allocation with sum p_i = p that makes every individual constraint hold, or ``None``.

    Feasible exactly when the required risks sum to at most p (the envelope of Fig. 2.6); the
    slack p - sum is then shared in proportion to the required risks, which keeps the ratios
    p_i / required_i equal (the most balanced allocation).
    """
    p = check_probability("p", p)
    need = required_risk(margins, stds, rule)
    total = float(need.sum())
    if total > p:
        return None
    if total == 0:
        return np.full(need.size, p / need.size)
    return need * (p / total)


def joint_probability_gaussian(means, stds) -> float:
    """P{z_i >= 0 for all i} for independent z_i ~ N(mean_i, std_i^2)."""
    m = as_vector("means", means)
    s = as_vector("stds", stds, m.size)
    if np.any(s <= 0):
        raise InputError("stds", "must be > 0 (standard deviations)")
    return float(np.prod(special.ndtr(m / s)))


def allocation_envelope_gaussian(p: float, points: int = 50) -> np.ndarray:
    """Boundary of the union, over all allocations p_x + p_y = p, of the individual-constraint regions.

    For x ~ N(x_bar, 1), y ~ N(y_bar, 1) and P{x >= 0, y >= 0} >= 1 - p: the corner of the rectangle
    for allocation (p_x, p - p_x) is (N^{-1}(1 - p_x), N^{-1}(1 - p + p_x)). Returns shape (points, 2).
    """
    p = check_probability("p", p)
    px = np.linspace(0, p, points + 2)[1:-1]
    return np.column_stack([-special.ndtri(px), -special.ndtri(p - px)])


def joint_boundary_gaussian(p: float, x: np.ndarray) -> np.ndarray:
    """y_bar on the boundary N(x_bar) N(y_bar) = 1 - p of the exact joint region, for each x_bar."""
    p = check_probability("p", p)
    x = np.asarray(x, dtype=float)
    ratio = (1 - p) / special.ndtr(x)
    out = np.full(x.shape, np.nan)
    ok = ratio < 1
    out[ok] = special.ndtri(ratio[ok])
    return out


def diagonal_point_joint(p: float) -> float:
    """s with N(s)^2 = 1 - p: where the exact joint boundary crosses x_bar = y_bar."""
    p = check_probability("p", p)
    return float(optimize.brentq(lambda s: special.ndtr(s) ** 2 - (1 - p), -10, 10))
