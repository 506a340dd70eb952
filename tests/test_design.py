"""Chapter 3 offline design: closed forms, invariance, persistence, boundary errors."""

import numpy as np
import pytest

from stochmpc import ChanceConstraint, LinearSystem, PSMPCDesign, design_psmpc, make_noise


def test_lq_gain_and_lyapunov_closed_forms(academic):
    system, noise, cons = academic
    d = design_psmpc(system, noise, cons, 1.0, 1.0, 5, tightening="gaussian")
    np.testing.assert_allclose(-d.K, [[1.041, 1.047]], atol=5e-4)          # thesis §4.2.1
    Phi = d.Phi
    np.testing.assert_allclose(Phi.T @ d.S @ Phi - d.S, -(d.Q + d.K.T @ d.R @ d.K), atol=1e-9)   # (3.15)
    np.testing.assert_allclose(Phi @ d.Xbar @ Phi.T + noise.cov, d.Xbar, atol=1e-12)               # (3.23)


def test_tightening_table_is_gaussian_closed_form(academic):
    system, noise, cons = academic
    d = design_psmpc(system, make_noise("gaussian", noise.cov), cons, 1.0, 1.0, 5, tightening="gaussian")
    g = cons[0].a
    for J in (1, 2, 3):
        X = d.covariance(J)
        assert d.state_rhs[J, 0] == pytest.approx(0.5 - 0.8416212335729143 * np.sqrt(g @ X @ g))


def test_terminal_set_invariant_and_admissible_by_sampling(double_integrator):
    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 10, tightening="cantelli")
    Xf = d.terminal_set
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (4000, 4)) * [5, 3.5, 1.5, 1.5]
    inside = [p for p in pts if Xf.contains(p)]
    assert len(inside) > 50
    fx = d.state_bounds - np.sqrt(np.einsum("ri,ij,rj->r", d.state_rows, d.Xbar, d.state_rows)) * 3.0  # f(0.1) = 3
    for p in inside:
        assert Xf.contains(d.Phi @ p, tol=1e-7)                                 # (3.22)
        assert np.all(d.state_rows @ p <= fx + 1e-7)                            # (3.25a), nonlinear form


def test_linearised_terminal_conditions(double_integrator):
    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 10, variant="optimised", tightening="cantelli", epsilon=0.2)
    b, xmax, f = d.state_rows[0], d.state_bounds[0], 3.0
    rhs = 0.9 * xmax - f * f / (0.4 * xmax) * (b @ d.Xbar @ b)               # (3.25a)
    assert d.terminal_set.support(b) <= rhs + 1e-7


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_design_round_trip_without_pickle(academic, tmp_path, suffix):
    system, noise, cons = academic
    d = design_psmpc(system, noise, cons, 1.0, 1.0, 5, tightening="quantile")
    path = tmp_path / f"design{suffix}"
    d.save(path)
    e = PSMPCDesign.load(path)
    for name in ("K", "S", "Xbar", "state_rhs", "terminal_H", "terminal_h", "jv"):
        np.testing.assert_array_equal(getattr(d, name), getattr(e, name))
    assert "Theorem 1" in str(e)
    with pytest.raises(ValueError):
        d.K[0, 0] = 1.0          # immutable


def test_unstabilisable_pair_is_rejected():
    system = LinearSystem([[1.2, 0], [0, 0.5]], [[0.0], [1.0]])
    with pytest.raises(ValueError, match="^B: \\(A, B\\) is not stabilisable"):
        design_psmpc(system, make_noise("gaussian", np.eye(2)), [ChanceConstraint("state", [1, 0], 1, 0.1)], 1, 1, 5)


def test_bad_probability_and_covariance_are_named():
    with pytest.raises(ValueError, match="^p: must lie in \\(0, 1\\)"):
        ChanceConstraint("state", [1.0], 1.0, 1.2)
    with pytest.raises(ValueError, match="^cov: must be positive semidefinite"):
        make_noise("gaussian", [[1.0, 2.0], [2.0, 1.0]])


def test_tightening_that_leaves_no_terminal_set(academic):
    system, noise, _ = academic
    cons = [ChanceConstraint("state", [1.0, 0.1364], 0.05, 0.01)]
    with pytest.raises(ValueError, match="^constraints\\[0\\]\\.p: .*no terminal set"):
        design_psmpc(system, make_noise("gaussian", noise.cov), cons, 1.0, 1.0, 5, tightening="cantelli")


def test_optimised_variant_refuses_quantiles(academic):
    system, noise, cons = academic
    with pytest.raises(ValueError, match="^tightening: "):
        design_psmpc(system, noise, cons, 1.0, 1.0, 5, variant="optimised", tightening="quantile")


def test_theorem1_certificate_fields(double_integrator):
    system, noise, cons = double_integrator
    cert = design_psmpc(system, noise, cons, 1e-3, 1.0, 10, tightening="cantelli").theorem1()
    assert cert["holds"] == (cert["lhs"] < cert["rhs"])
    assert cert["bound_mean_square"] == pytest.approx(cert["lhs"])
