"""Exact quantile tightening (2.22): the (1-p)-quantile of a sum of independent scalar terms.

``g' E_i w`` is a weighted sum of independent scalars (per time step and, for product
families, per noise component). Its distribution is a multivariate convolution (2.22); we
compute it on a lattice x_k = k h:

1. each term c Z is rounded to the nearest lattice point, its cell masses computed exactly
   from the CDF (no sampling); tail mass outside the computed range is put on the top cell;
2. the lattice masses of the sum are the circular convolution of the terms' masses (FFT);
3. the quantile of the lattice sum q_hat is read off its CDF.

Rounding moves each term by at most h/2, so the true sum Y satisfies |Y - Y_hat| <= n h / 2.
Hence ``q_hat + n h / 2`` is a guaranteed upper bound of the exact quantile (conservative, as a
tightening must be), and it exceeds it by at most ``(n + 1) h``: the ``error_bound`` we report.
Gaussian-only sums are done in closed form (2.23).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special

from .._checks import InputError, as_int, as_scalar
from ..noise import NormalLaw, ScalarLaw

Term = tuple[float, ScalarLaw]

DEFAULT_POINTS = 2**16
TAIL_EPS = 1e-9


@dataclass(frozen=True)
class QuantileResult:
    """An upper bound ``value`` of the quantile, at most ``error_bound`` above the exact one."""

    value: float
    error_bound: float


def _std(terms: list[Term]) -> float:
    return float(np.sqrt(sum(c * c * law.std**2 for c, law in terms)))


def _all_gaussian(terms: list[Term]) -> bool:
    return all(isinstance(law, NormalLaw) for _, law in terms)


class LatticeSum:
    """Running distribution of a sum of independent terms on one fixed lattice.

    Parameters
    ----------
    sizing_terms : list of (coef, ScalarLaw)
        The largest sum that will be formed; it fixes the lattice range.
    points : int
        Lattice size M (power of two).
    """

    def __init__(self, sizing_terms: list[Term], points: int = DEFAULT_POINTS):
        std = _std(sizing_terms)
        support = sum(abs(c) * law.half_support for c, law in sizing_terms)
        widest = max((abs(c) * law.tail_point(TAIL_EPS) for c, law in sizing_terms), default=0.0)
        half = min(support, max(14.0 * std, 1.5 * widest)) if sizing_terms else 1.0
        half = max(half, 1e-300)
        self.points = points
        self.h = 2.05 * half / points
        self.n_terms = 0
        self._spectrum = np.ones(points // 2 + 1, dtype=complex)

    def add(self, terms: list[Term]) -> None:
        """Convolve ``terms`` into the running sum."""
        for c, law in terms:
            if c == 0.0 or law.std == 0.0:
                continue
            self._spectrum *= np.fft.rfft(self._term_masses(c, law))
            self.n_terms += 1

    def _term_masses(self, c: float, law: ScalarLaw) -> np.ndarray:
        if c < 0:
            c, law = -c, law.negated()
        h, M = self.h, self.points
        reach = min(c * law.tail_point(TAIL_EPS), 0.49 * M * h)
        K = int(np.ceil(reach / h)) + 1
        k = np.arange(-K, K + 1)
        cdf = law.cdf(np.concatenate([[(k[0] - 0.5) * h], (k + 0.5) * h]) / c)
        masses = np.diff(cdf)
        masses[0] += cdf[0]                # mass below the range (zero for bounded laws)
        masses[-1] += 1.0 - cdf[-1]        # mass above the range: moved up, conservatively
        out = np.zeros(M)
        np.add.at(out, k % M, masses)
        return out

    def cdf_on_lattice(self) -> tuple[np.ndarray, np.ndarray]:
        """Lattice points (ascending) and the CDF of the lattice sum there."""
        M = self.points
        masses = np.fft.irfft(self._spectrum, n=M)
        masses = np.roll(np.clip(masses, 0.0, None), M // 2)
        x = (np.arange(M) - M // 2) * self.h
        cdf = np.cumsum(masses)
        return x, cdf / cdf[-1]

    def quantile(self, level: float) -> QuantileResult:
        """Upper bound of the ``level``-quantile of the current sum, (2.22)."""
        if self.n_terms == 0:
            return QuantileResult(0.0, 0.0)
        x, cdf = self.cdf_on_lattice()
        idx = int(np.searchsorted(cdf, level - 1e-12, side="left"))
        q_hat = x[min(idx, x.size - 1)]
        slack = 0.5 * self.n_terms * self.h
        return QuantileResult(float(q_hat + slack), float((self.n_terms + 1) * self.h))


def sum_quantile(terms: list[Term], level: float, points: int = DEFAULT_POINTS) -> QuantileResult:
    """``level``-quantile of sum_j c_j Z_j for independent Z_j, (2.22).

    Closed form (2.23) when every term is Gaussian; otherwise the lattice convolution
    described in the module docstring, returned as a conservative upper bound.
    """
    level = as_scalar("level", level)
    if not 0.0 < level < 1.0:
        raise InputError("level", f"must lie in (0, 1), got {level:g}")
    points = as_int("points", points, minimum=2)
    terms = [(c, law) for c, law in terms if c != 0.0 and law.std > 0.0]
    if not terms:
        return QuantileResult(0.0, 0.0)
    if _all_gaussian(terms):
        return QuantileResult(_std(terms) * float(special.ndtri(level)), 0.0)
    lattice = LatticeSum(terms, points)
    lattice.add(terms)
    return lattice.quantile(level)


def cumulative_quantiles(step_terms: list[list[Term]], level: float,
                         points: int = DEFAULT_POINTS) -> np.ndarray:
    """Quantiles of the partial sums: entry J is the ``level``-quantile of the first J steps' terms.

    Entry 0 is 0 (no noise yet). Used for the tightening tables of fixed-gain p-SMPC, where
    the error after J steps is sum_{i<J} Phi^i Bw w_i.
    """
    level = as_scalar("level", level)
    if not 0.0 < level < 1.0:
        raise InputError("level", f"must lie in (0, 1), got {level:g}")
    out = np.zeros(len(step_terms) + 1)
    flat = [t for terms in step_terms for t in terms if t[0] != 0.0 and t[1].std > 0.0]
    if not flat:
        return out
    if _all_gaussian(flat):
        var = np.cumsum([sum(c * c * law.std**2 for c, law in terms) for terms in step_terms])
        out[1:] = np.sqrt(var) * float(special.ndtri(level))
        return out
    lattice = LatticeSum(flat, points)
    for J, terms in enumerate(step_terms, start=1):
        lattice.add(terms)
        out[J] = lattice.quantile(level).value
    return out
