"""Deterministic reformulations of P{g' x_{t+i} <= h} >= 1 - p, Section 2.2.3 and (3.9)-(3.13).

Each function returns the tightening q_i(1-p) of (2.20): the constraint on the nominal
prediction is g' x_bar_{t+i} <= h - q_i. The error is e_{t+i} = E_i w_t (2.11).
"""

from __future__ import annotations

import numpy as np

from .._checks import InputError, as_matrix, as_scalar, as_vector, check_probability
from ..noise import NoiseModel
from .ffunc import f_factor
from .quantile import QuantileResult, sum_quantile


def _weights(g: np.ndarray, E_i: np.ndarray, noise: NoiseModel) -> np.ndarray:
    g = as_vector("g", np.ravel(g) if isinstance(g, np.ndarray) else g, limit=None)
    E_i = as_matrix("E_i", np.atleast_2d(E_i) if isinstance(E_i, np.ndarray) else E_i, limit=None)
    if E_i.shape[0] != g.size:
        raise InputError("E_i", f"must have {g.size} rows to match g, has {E_i.shape[0]}")
    if not isinstance(noise, NoiseModel):
        raise InputError("noise", "must be a noise model (stochmpc.make_noise)")
    if E_i.shape[1] % noise.dim:
        raise InputError("E_i", f"must have a multiple of the noise's {noise.dim} columns (one block per step), "
                         f"has {E_i.shape[1]}")
    return E_i.T @ g


def worst_case_tightening(g, E_i, noise: NoiseModel) -> float:
    """max over w in W^N of g' E_i w, (2.21); finite only for bounded noise."""
    v = _weights(g, E_i, noise)
    bounds = np.tile(noise.component_bounds(), v.size // noise.dim)
    if np.any(np.isinf(bounds[v != 0])):
        raise InputError("noise", f"worst-case tightening (2.21) needs bounded noise; {noise.kind} is unbounded")
    return float(np.abs(v) @ bounds)


def variance_of(g, E_i, noise: NoiseModel) -> float:
    """g' E_i diag(W, ..., W) E_i' g."""
    v = _weights(g, E_i, noise).reshape(-1, noise.dim)
    return float(np.einsum("ki,ij,kj->", v, noise.cov, v))


def gaussian_tightening(g, E_i, noise: NoiseModel, p: float) -> float:
    """sqrt(g' E_i W E_i' g) N^{-1}(1-p), (2.23): exact for Gaussian noise."""
    return float(np.sqrt(variance_of(g, E_i, noise))) * f_factor("gaussian", p)


def cantelli_tightening(g, E_i, noise: NoiseModel, p: float) -> float:
    """sqrt(g' E_i W E_i' g) sqrt((1-p)/p), (2.28): valid for any distribution."""
    return float(np.sqrt(variance_of(g, E_i, noise))) * f_factor("cantelli", p)


def quantile_terms(g, E_i, noise: NoiseModel) -> list:
    """g' E_i w as independent scalar terms (one block of n_w weights per time step)."""
    v = _weights(g, E_i, noise).reshape(-1, noise.dim)
    return [t for row in v if np.any(row) for t in noise.projection_terms(row)]


def quantile_tightening_result(g, E_i, noise: NoiseModel, p: float) -> QuantileResult:
    """(2.22) with its accuracy: an upper bound at most ``error_bound`` above the exact quantile."""
    p = check_probability("p", p)
    return sum_quantile(quantile_terms(g, E_i, noise), 1.0 - p)


def quantile_tightening(g, E_i, noise: NoiseModel, p: float) -> float:
    """argmin q s.t. P{g' E_i w <= q} = 1 - p, (2.22), computed by lattice convolution."""
    return quantile_tightening_result(g, E_i, noise, p).value


def tightening(rule: str, g, E_i, noise: NoiseModel, p: float) -> float:
    """Dispatch on ``rule``: ``gaussian`` (2.23), ``cantelli`` (2.28), ``quantile`` (2.22), ``worst-case`` (2.21)."""
    if rule == "gaussian":
        return gaussian_tightening(g, E_i, noise, p)
    if rule == "cantelli":
        return cantelli_tightening(g, E_i, noise, p)
    if rule == "quantile":
        return quantile_tightening(g, E_i, noise, p)
    if rule == "worst-case":
        return worst_case_tightening(g, E_i, noise)
    raise InputError("tightening", f"unknown rule {rule!r}; one of gaussian, cantelli, quantile, worst-case")


def linearised_bound(bound: float, f: float, epsilon: float) -> tuple[float, float]:
    """Linear form (3.10)/(3.13) of b' x_bar <= x_max - f sqrt(b' X b).

    By sqrt(v) f <= (eps x_max)/2 + f^2 v / (2 eps x_max) (arithmetic-geometric mean), the
    constraint is implied by b' x_bar <= (1 - eps/2) x_max - f^2 / (2 eps x_max) * b' X b.
    Returns ``(offset, slope)``: rhs = offset - slope * (b' X b).
    """
    bound = as_scalar("bound", bound)
    f = as_scalar("f", f, nonnegative=True)
    epsilon = as_scalar("epsilon", epsilon)
    if bound <= 0:
        raise InputError("bound", f"the linearisation (3.10) needs a bound > 0 (origin inside), got {bound:g}")
    if not 0 < epsilon <= 1:
        raise InputError("epsilon", f"must lie in (0, 1], got {epsilon:g}")
    return (1.0 - 0.5 * epsilon) * bound, f * f / (2.0 * epsilon * bound)
