"""The factor f(1-p) of the analytic tightenings (2.23), (2.28)."""

from __future__ import annotations

import numpy as np
from scipy import special

from .._checks import InputError, check_probability

RULES = ("gaussian", "cantelli", "quantile")


def f_gaussian(p: float) -> float:
    """N^{-1}(1 - p): exact for Gaussian noise, (2.23)."""
    p = check_probability("p", p)
    return float(-special.ndtri(p))


def f_cantelli(p: float) -> float:
    """sqrt((1 - p) / p): valid for any distribution with known variance, (2.28) via Lemma 1."""
    p = check_probability("p", p)
    return float(np.sqrt((1.0 - p) / p))


def f_factor(rule: str, p: float) -> float:
    """f(1-p) for the ``gaussian`` or ``cantelli`` rule."""
    if rule == "gaussian":
        return f_gaussian(p)
    if rule == "cantelli":
        return f_cantelli(p)
    raise InputError("tightening", f"rule {rule!r} has no scalar factor f(1-p); use 'gaussian' or 'cantelli'")
