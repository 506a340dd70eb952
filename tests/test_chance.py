"""Chapter 2 toolkit: closed forms and Monte Carlo checks of the tightenings."""

import numpy as np
import pytest
from scipy import stats

from stochmpc.chance import (
    cantelli_tightening,
    disturbance_feedback_error_maps,
    f_cantelli,
    f_gaussian,
    open_loop_error_maps,
    optimal_allocation,
    quantile_tightening_result,
    scenario_sample_size,
    state_feedback_error_maps,
    sum_quantile,
    theta_from_state_feedback,
    violation_confidence,
    worst_case_tightening,
)
from stochmpc.experiments.chapter2 import corrected_236, threshold_231
from stochmpc.noise import make_noise


def test_f_factors_closed_form():
    assert f_gaussian(0.2) == pytest.approx(0.8416212335729143)
    assert f_cantelli(0.2) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="^p: must lie in"):
        f_cantelli(1.0)


def test_uniform_quantile_closed_form():
    noise = make_noise("uniform", [[1 / 3]])          # U[-1, 1]
    res = sum_quantile(noise.projection_terms(np.array([1.0])), 0.8)
    assert 0.6 <= res.value <= 0.6 + res.error_bound


def test_sum_of_two_uniforms_is_triangular():
    noise = make_noise("uniform", np.eye(2) / 3)
    res = sum_quantile(noise.projection_terms(np.array([1.0, 1.0])), 0.9)
    exact = 2 - np.sqrt(2 * 4 * 0.1)   # triangular on [-2, 2]: P(Y > q) = (2 - q)^2 / 8
    assert exact <= res.value <= exact + res.error_bound


def test_gaussian_sum_is_closed_form():
    noise = make_noise("gaussian", [[2.0]])
    E = open_loop_error_maps([[0.5]], [[1.0]], 4)[3]
    res = quantile_tightening_result([1.0], E, noise, 0.1)
    var = 2.0 * sum(0.25**i for i in range(4))
    assert res.value == pytest.approx(np.sqrt(var) * stats.norm.ppf(0.9), rel=1e-12)


@pytest.mark.parametrize("dist,kw", [("truncated-gaussian", {"bound": 0.25}), ("triangular", {}),
                                     ("student-t", {"df": 4}), ("uniform", {})])
def test_quantile_tightening_matches_monte_carlo(dist, kw):
    noise = make_noise(dist, np.diag([0.01, 0.02]), **kw)
    A, B, Bw = np.array([[0.9, 0.3], [0.0, 0.7]]), np.array([[0.0], [1.0]]), np.eye(2)
    E = state_feedback_error_maps(A, B, Bw, [[-0.1, -0.4]], 6)[5]
    g, p = np.array([1.0, 0.5]), 0.1
    res = quantile_tightening_result(g, E, noise, p)
    rng = np.random.default_rng(1)
    w = noise.sample(rng, 400_000 * 6).reshape(400_000, 12)
    y = w @ (E.T @ g)
    assert np.mean(y > res.value) <= p + 0.003          # conservative
    assert np.mean(y > res.value - 0.01 * y.std()) >= p - 0.003   # and tight


def test_worst_case_and_cantelli_bound_the_quantile():
    noise = make_noise("truncated-gaussian", [[1e-2]], bound=0.5)
    for E in state_feedback_error_maps([[0.6]], [[1.0]], [[1.0]], [[-0.3]], 10):
        q = quantile_tightening_result([1.0], E, noise, 0.2).value
        assert q <= cantelli_tightening([1.0], E, noise, 0.2) <= worst_case_tightening([1.0], E, noise)


def test_worst_case_needs_bounded_noise():
    with pytest.raises(ValueError, match="^noise: worst-case tightening"):
        worst_case_tightening([1.0], np.eye(1), make_noise("gaussian", [[1.0]]))


def test_disturbance_feedback_reproduces_state_feedback():
    A, B, Bw, K = np.array([[1.2, 0.5], [0, 0.8]]), np.array([[0.0], [1.0]]), np.eye(2), np.array([[-0.5, -1.0]])
    sf = state_feedback_error_maps(A, B, Bw, K, 6)
    df = disturbance_feedback_error_maps(A, B, Bw, theta_from_state_feedback(A, B, Bw, K, 6), 6)
    np.testing.assert_allclose(sf, df, atol=1e-12)


def test_open_loop_error_map_blocks():
    E = open_loop_error_maps([[2.0]], [[1.0]], 3)
    np.testing.assert_allclose(E[2], [[4.0, 2.0, 1.0]])


def test_threshold_231_matches_thesis_and_corrected_formula():
    for b, thesis in ((3, 0.0172), (18, 0.0029), (25, 0.0021)):
        assert threshold_231(b) == pytest.approx(corrected_236(0.9, b), rel=1e-6)
        assert round(threshold_231(b), 4) == thesis


def test_risk_allocation_feasible_iff_required_risks_fit():
    alloc = optimal_allocation([1.0, 1.0], [1.0, 1.0], 0.5)
    assert alloc.sum() == pytest.approx(0.5)
    assert optimal_allocation([0.1, 0.1], [1.0, 1.0], 0.5) is None


def test_scenario_sample_size_is_minimal():
    N = scenario_sample_size(5, 0.2, 1e-6)
    assert violation_confidence(N, 5, 0.2) <= 1e-6 < violation_confidence(N - 1, 5, 0.2)
