"""Scenario sample sizes, (2.30)-(2.31), with the sample-removal condition of Campi and Garatti (2011)."""

from __future__ import annotations

import math

from scipy import special, stats

from .._checks import InputError, as_int, as_scalar, check_probability


def _check_beta(beta: float) -> float:
    beta = as_scalar("beta", beta)
    if not 0 < beta < 1:
        raise InputError("beta", f"must lie in (0, 1), got {beta:g}")
    return beta


def violation_confidence(n_samples: int, d: int, p: float, removed: int = 0) -> float:
    """Probability bound that the scenario solution violates with probability > p.

    Without removal this is the binomial tail sum_{i=0}^{d-1} C(N, i) p^i (1-p)^{N-i} of the
    scenario theory ([20]); (2.30) in the thesis prints the index range and the inequality
    sign differently (a typo: the confidence condition is that this tail be <= beta). With
    ``removed`` = k discarded constraints it is C(k+d-1, k) sum_{i=0}^{k+d-1} C(N, i) p^i (1-p)^{N-i}.
    """
    N = as_int("n_samples", n_samples, minimum=1)
    d = as_int("d", d, minimum=1)
    k = as_int("removed", removed, minimum=0)
    p = check_probability("p", p)
    tail = float(stats.binom.cdf(k + d - 1, N, p))
    return float(special.comb(k + d - 1, k, exact=False)) * tail


def scenario_sample_size(d: int, p: float, beta: float, removed: int = 0) -> int:
    """Smallest N with ``violation_confidence(N, d, p, removed) <= beta`` (exact form of (2.30))."""
    d = as_int("d", d, minimum=1)
    p = check_probability("p", p)
    beta = _check_beta(beta)
    lo, hi = 1, max(2, sample_size_bound(d + removed, p, beta))
    while violation_confidence(hi, d, p, removed) > beta:
        hi *= 2
    while lo < hi:
        mid = (lo + hi) // 2
        if violation_confidence(mid, d, p, removed) <= beta:
            hi = mid
        else:
            lo = mid + 1
    return lo


def sample_size_bound(d: int, p: float, beta: float) -> int:
    """Explicit sufficient N without removal: (d + 1 + ln(1/beta) + sqrt(2 (d + 1) ln(1/beta))) / p, (2.31)."""
    d = as_int("d", d, minimum=1)
    p = check_probability("p", p)
    beta = _check_beta(beta)
    L = math.log(1 / beta)
    return math.ceil((d + 1 + L + math.sqrt(2 * (d + 1) * L)) / p)
