"""Noise models and the plant: the covariance promised is the covariance drawn; Hautus test."""

import numpy as np
import pytest

from stochmpc import LinearSystem, make_noise
from stochmpc.noise import truncated_normal_sigma


@pytest.mark.parametrize("dist,kw", [("gaussian", {}), ("uniform", {}), ("triangular", {}),
                                     ("truncated-gaussian", {"bound": 0.5}), ("student-t", {"df": 6})])
def test_sample_covariance_is_cov(dist, kw):
    cov = np.diag([0.02, 0.05])
    if dist in ("gaussian", "student-t"):
        cov = np.array([[0.02, 0.01], [0.01, 0.05]])
    noise = make_noise(dist, cov, **kw)
    w = noise.sample(np.random.default_rng(0), 400_000)
    np.testing.assert_allclose(np.cov(w.T), cov, rtol=0.03, atol=2e-4)
    assert np.all(np.abs(w.mean(axis=0)) < 3e-3)
    if np.isfinite(noise.bound):
        assert np.abs(w).max() <= noise.bound + 1e-12


def test_truncated_sigma_gives_the_requested_variance():
    sigma = truncated_normal_sigma(1 / 144, 0.2236)
    noise = make_noise("truncated-gaussian", [[1 / 144]], bound=0.2236)
    assert sigma > 1 / 12
    assert noise.laws[0].std ** 2 == pytest.approx(1 / 144, rel=1e-10)


def test_inconsistent_and_impossible_noise_is_named():
    with pytest.raises(ValueError, match="^bound: 0.9 is inconsistent with cov for uniform noise"):
        make_noise("uniform", [[1 / 3]], bound=0.9)
    with pytest.raises(ValueError, match="^bound: a truncated Gaussian"):
        make_noise("truncated-gaussian", [[1.0]], bound=1.0)
    with pytest.raises(ValueError, match="^cov: must be diagonal for triangular noise"):
        make_noise("triangular", [[1.0, 0.1], [0.1, 1.0]])
    with pytest.raises(ValueError, match="^df: must be > 2"):
        make_noise("student-t", [[1.0]], df=2)


def test_empirical_noise_is_centred_and_resampled():
    samples = np.random.default_rng(0).exponential(1.0, (500, 1))
    noise = make_noise("empirical", samples=samples)
    w = noise.sample(np.random.default_rng(1), 10)
    assert set(np.round(w.ravel(), 12)) <= set(np.round(noise.samples.ravel(), 12))
    assert abs(noise.samples.mean()) < 1e-12


def test_hautus_stabilisability():
    assert LinearSystem([[1.2, 0], [0, 0.5]], [[1.0], [0.0]]).is_stabilisable()
    assert not LinearSystem([[1.2, 0], [0, 0.5]], [[0.0], [1.0]]).is_stabilisable()
    with pytest.raises(ValueError, match="^B: must have 2 row"):
        LinearSystem([[1.0, 0], [0, 1.0]], [[1.0]])


def test_a_python_control_state_space_is_a_linear_system():
    control = pytest.importorskip("control")
    import stochmpc as sm

    A, B = [[1.6, 1.1], [-0.7, 1.2]], [[1.0], [1.0]]
    ss = control.ss(A, B, [[1.0, 0.0]], [[0.0]], 0.5)
    plant = sm.as_linear_system(ss)
    assert plant.dt == 0.5 and plant.C.shape == (1, 2)
    noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    ours = sm.design_psmpc(sm.LinearSystem(A, B), noise, cons, Q=1.0, R=1.0, N=5)
    theirs = sm.design_psmpc(ss, noise, cons, Q=1.0, R=1.0, N=5)
    np.testing.assert_array_equal(ours.K, theirs.K)
    np.testing.assert_array_equal(ours.terminal_H, theirs.terminal_H)
    with pytest.raises(ValueError, match="^system: is a continuous-time"):
        sm.design_nominal(control.ss(A, B, [[1.0, 0.0]], [[0.0]]), cons, 1.0, 1.0, 5)
    with pytest.raises(ValueError, match="^system.D: direct feedthrough"):
        sm.as_linear_system(control.ss(A, B, [[1.0, 0.0]], [[1.0]], 0.5))
    with pytest.raises(ValueError, match="^system: must be a LinearSystem or a discrete-time python-control"):
        sm.design_nominal("plant", cons, 1.0, 1.0, 5)
